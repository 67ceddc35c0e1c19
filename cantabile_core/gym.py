"""The dynamics-aware task in the Gymnasium API, for the trainers that speak it
(Stable-Baselines3, CleanRL, TorchRL, Tianshou, RLlib).

    import gymnasium, cantabile_core.gym
    env = gymnasium.make("Cantabile/nocturne-v0", intensity=1.0, intensity_randomization=False, fingering="auto")

registers `Cantabile/<song>-v0` for every bundled song, and `Cantabile/Song-v0`, which
takes `song=` (a bundled name or a .mid / .musicxml / .mxl path). Each wraps one
`CantabileEnv`: the observation is the same flat float32 vector the trainer sees (same
layout and order), the action the env's 39-dimensional box, the end of the song a
truncation. `info` carries the step's reward terms and `onsets` (key -> realised MIDI
velocity) with `targets` (key -> commanded velocity of the score onsets due this step).
`render()` returns rgb_array frames from the renderer `cantabile rollout --video` uses.
"""

from typing import Any, Dict, Optional

import gymnasium
import numpy as np
from gymnasium import spaces

from cantabile_core import constants as C, songs
from cantabile_core.env import CantabileEnv, TaskConfig
from cantabile_core.video import FrameRenderer


class CantabileGymEnv(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / C.CONTROL_TIMESTEP))}

    def __init__(self, song: str, intensity: float = C.INTENSITY_DEFAULT, intensity_randomization: bool = False,
                 fingering: str = "auto", render_mode: Optional[str] = None, width: int = 640, height: int = 360,
                 camera: str = "overview"):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self._frame = (width, height, camera)
        self._renderer = None
        config = TaskConfig(intensity=intensity, intensity_randomization=intensity_randomization, fingering=fingering)
        self.env = CantabileEnv(songs.load(song), config)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.env.observation_dim,), np.float32)
        self.action_space = spaces.Box(self.env.action_low, self.env.action_high, dtype=np.float32)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        # The task's own seed (initial state, intensity draws): the given one, else the next
        # draw of this env's generator, so unseeded resets differ and seeded ones repeat.
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        obs = self.env.reset(seed=episode_seed).astype(np.float32, copy=True)
        self.close()  # dm_control may build a new Physics on reset: a new renderer for it
        return obs, {"intensity": float(self.env.task.intensity)}

    def step(self, action):
        result = self.env.step(np.asarray(action, dtype=np.float32))
        pressed, targets = self.env.task.step_events
        info = dict(result.info)
        info["onsets"], info["targets"] = dict(pressed), dict(targets)
        return (result.observation.astype(np.float32, copy=True), float(result.reward), bool(result.terminated),
                bool(result.truncated), info)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            width, height, camera = self._frame
            self._renderer = FrameRenderer(self.env.physics, (width, height), camera)
        return self._renderer.render(self.env.physics)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _register() -> None:
    for name in songs.BUNDLED:
        env_id = f"Cantabile/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=CantabileGymEnv, kwargs={"song": name},
                               max_episode_steps=None, disable_env_checker=False)
    if "Cantabile/Song-v0" not in gymnasium.registry:
        gymnasium.register(id="Cantabile/Song-v0", entry_point=CantabileGymEnv)


_register()
