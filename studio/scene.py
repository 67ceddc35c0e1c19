"""The 3D scene: the MuJoCo model streamed into viser, with pressed keys lit by velocity error.

Geometry and body poses come from mjviser (MuJoCo -> viser); on top of it each key has a
highlight box that shows while the key is down, coloured by how the realised velocity
compares with the target: matched (within tau), too soft, too loud, early or late (the
right key, off by a step or two), or a wrong key.
"""

from typing import Dict, Optional

import mujoco
import numpy as np
import viser

from cantabile_core import constants as C

COLORS = {
    "matched": (40, 190, 90),
    "soft": (60, 120, 235),
    "loud": (235, 70, 50),
    "early": (240, 170, 30),
    "late": (240, 170, 30),
    "wrong": (160, 160, 160),
}
NEAR_STEPS = 2  # a key struck this many control steps from its written onset shows as early/late


# From behind and above the player (the hands reach in from +x), the keyboard across the view.
CAMERA_POSITION = (0.62, 0.0, 0.78)
CAMERA_LOOK_AT = (0.08, 0.0, 0.0)


def set_initial_camera(server: viser.ViserServer) -> None:
    """The pose every new client starts from and "Reset View" returns to. (A camera set per
    client on connect loses to the pose the client sends when its own view initialises.)"""
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.position = CAMERA_POSITION
    server.initial_camera.look_at = CAMERA_LOOK_AT
    server.initial_camera.fov = np.deg2rad(55.0)


def classify(realised: Optional[int], target: Optional[int], tau: float = C.VELOCITY_F1_TOLERANCE,
             offset: Optional[int] = None) -> str:
    """matched | soft | loud for an onset on time; early | late for one `offset` steps from
    its written onset (a miss for the metrics, but the right key); wrong otherwise."""
    if target is None or realised is None:
        if offset:
            return "early" if offset < 0 else "late"
        return "wrong"
    error = realised - target
    if abs(error) <= tau:
        return "matched"
    return "soft" if error < 0 else "loud"


class PianoScene:
    def __init__(self, server: viser.ViserServer, physics, piano):
        from mjviser import ViserMujocoScene

        self.server = server
        self.physics = physics
        self.model = physics.model.ptr
        self.data = physics.data.ptr
        self.scene = ViserMujocoScene(server, self.model, num_envs=1)
        # mjviser follows the first moving body by shifting the whole scene under it; the
        # piano is fixed and the key lights are placed in world coordinates, so keep it still.
        self.scene.camera_tracking_enabled = False
        self._key_geoms = np.asarray([physics.bind(k.geom[0]).element_id for k in piano.keys])
        sizes = self.model.geom_size[self._key_geoms]
        self._boxes = []
        for k, size in enumerate(sizes):
            dims = (2 * size[0] * 1.01, 2 * size[1] * 1.05, 2 * size[2] * 1.05)
            self._boxes.append(server.scene.add_box(f"/key_lights/{k}", color=COLORS["matched"], dimensions=dims, visible=False, cast_shadow=False))
        self._lit: Dict[int, str] = {}

    def light(self, key: int, kind: str) -> None:
        self._lit[key] = kind

    def update(self, pressed: np.ndarray, physics) -> None:
        """Pushes body poses and key highlights of the current state in one message batch.

        `physics` is passed each time: dm_control replaces the Physics object on reset.
        """
        self.data = physics.data.ptr
        for key in [k for k in self._lit if not pressed[k]]:
            del self._lit[key]
            self._boxes[key].visible = False
        with self.server.atomic():
            self.scene.update_from_mjdata(self.data)
            for key, kind in self._lit.items():
                gid = self._key_geoms[key]
                box = self._boxes[key]
                box.position = tuple(self.data.geom_xpos[gid])
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, self.data.geom_xmat[gid])
                box.wxyz = tuple(quat)
                box.color = COLORS[kind]
                box.visible = True
