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

from cantabile_core import constants as C, video

COLORS = {
    "matched": (40, 190, 90),
    "soft": (60, 120, 235),
    "loud": (235, 70, 50),
    "early": (240, 170, 30),
    "late": (240, 170, 30),
    "wrong": (160, 160, 160),
}
NEAR_STEPS = 2  # a key struck this many control steps from its written onset shows as early/late
LIGHT_WIDEN = 1.2  # a key light's width against its key's
LIGHT_RAISE = 0.003  # m a key light stands above its key's top
CAMERA_FOV_DEG = 45.0  # MuJoCo's default fovy, so a framing looks in the studio as in a video


def frame_camera(server: viser.ViserServer, framing: video.Framing, clients=()) -> None:
    """Points the initial camera (every new client starts from it, and "Reset View" returns
    to it) and the given clients' cameras at `framing`. (A camera set per client on
    connect loses to the pose the client sends when its own view initialises: new clients
    take the initial camera instead.)"""
    position, look_at = framing.position(), framing.lookat
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.position = position
    server.initial_camera.look_at = look_at
    server.initial_camera.fov = np.deg2rad(CAMERA_FOV_DEG)
    for client in clients:
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at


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
            # Wider than the key and standing proud of it, so a lit key shows beside and
            # between the fingers on it, and over its neighbours.
            dims = (2 * size[0] * 1.01, 2 * size[1] * LIGHT_WIDEN, 2 * size[2] + 2 * LIGHT_RAISE)
            self._boxes.append(server.scene.add_box(f"/key_lights/{k}", color=COLORS["matched"], dimensions=dims, visible=False, cast_shadow=False))
        self._lit: Dict[int, str] = {}

    def frame(self, keys) -> None:
        """Frames the keys a performance plays, with the hands playing them (`video.framing`),
        for new viewers and the ones already watching."""
        y = self.data.geom_xpos[self._key_geoms[np.asarray(keys, dtype=int)], 1] if len(keys) else []
        frame_camera(self.server, video.framing(y), self.server.get_clients().values())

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
                box.position = tuple(self.data.geom_xpos[gid] + LIGHT_RAISE * self.data.geom_xmat[gid].reshape(3, 3)[:, 2])
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, self.data.geom_xmat[gid])
                box.wxyz = tuple(quat)
                box.color = COLORS[kind]
                box.visible = True
