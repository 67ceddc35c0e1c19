"""A video with sound of a performance: offscreen MuJoCo frames, the fixed-gain render, one MP4.

Frames come from MuJoCo's own `Renderer` on the CPU (`MUJOCO_GL=egl`, which Mesa's
llvmpipe answers on a machine with no GPU; `osmesa` where EGL is missing). Shadows and
reflections are off (about 7x per frame on llvmpipe) and so is multisampling (3-4x):
they add nothing a viewer needs, and RoboPianist's piano already colours a pressed key
green.

Timing: the k-th frame shows the state at time k/fps, i.e. after floor(k/fps / dt)
control steps (the state at the start of the song for k = 0), so at the default 20 fps
there is one frame per control step. The audio is the same render `cantabile rollout`
writes (`audio.render` of the performance MIDI, at the fixed gain) and starts at frame 0.
H.264 video and AAC audio are muxed by PyAV, whose wheels carry their own FFmpeg.
"""

import os
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence, Tuple

import numpy as np

from cantabile_core import audio, constants as C, performance as perf_io

DEFAULT_FPS = 20
DEFAULT_SIZE = (640, 360)
MSAA_SAMPLES = 0
DEFAULT_CAMERA = "overview"  # a free camera framing the keyboard and both hands (see `FrameRenderer`)


@dataclass(frozen=True)
class Framing:
    """A free camera in MuJoCo's terms: it looks at `lookat` from `distance`, turned by
    `azimuth` and tilted by `elevation` (degrees). Azimuth 0 looks along +x: from beyond
    the keyboard toward the player, whose hands reach in from +x, so the forearms never
    hide the fingers."""

    lookat: Tuple[float, float, float]
    distance: float
    elevation: float
    azimuth: float = 0.0

    def position(self) -> Tuple[float, float, float]:
        """Where the camera is (what viser, which takes a position and a look-at, needs)."""
        az, el = np.deg2rad(self.azimuth), np.deg2rad(self.elevation)
        forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return tuple(float(v) for v in np.asarray(self.lookat) - self.distance * forward)


OVERVIEW = Framing(lookat=(0.07, 0.0, 0.05), distance=0.9, elevation=-58.0)
"""The whole keyboard (88 keys, 1.2 m) across a 16:9 frame at MuJoCo's 45-degree fovy."""
KEYBOARD_HALF_WIDTH = 0.6  # m, what OVERVIEW's distance frames on each side of its look-at
FRAME_MARGIN = 0.1  # m beyond the outermost keys played: room for the hand playing them
FRAME_MIN_HALF_WIDTH = 0.25  # m: never so close that a hand fills the frame


def framing(key_y: Sequence[float]) -> Framing:
    """The overview narrowed to the keys a performance plays (their centres along the
    keyboard, world y): centred on them, and only as far away as frames them with a hand's
    width to spare, so the fingers are large enough to follow. No keys: the overview."""
    if len(key_y) == 0:
        return OVERVIEW
    lo, hi = float(np.min(key_y)), float(np.max(key_y))
    half = min(max((hi - lo) / 2 + FRAME_MARGIN, FRAME_MIN_HALF_WIDTH), KEYBOARD_HALF_WIDTH)
    centre = float(np.clip((lo + hi) / 2, -KEYBOARD_HALF_WIDTH + half, KEYBOARD_HALF_WIDTH - half))
    x, _, z = OVERVIEW.lookat
    return replace(OVERVIEW, lookat=(x, centre, z), distance=OVERVIEW.distance * half / KEYBOARD_HALF_WIDTH)


class VideoError(ValueError):
    """A video option that cannot be honoured."""


def use_offscreen_gl() -> None:
    """Picks an offscreen OpenGL before MuJoCo's renderer loads (EGL unless set already)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def parse_size(text: str) -> Tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise VideoError(f"--size must be WIDTHxHEIGHT, e.g. 640x360; got {text!r}") from None
    if not (16 <= width <= 3840 and 16 <= height <= 2160) or width % 2 or height % 2:
        raise VideoError(f"--size must be even numbers within 16x16..3840x2160 (H.264 needs even sides); got {text!r}")
    return width, height


class FrameRenderer:
    """Offscreen RGB frames of the env's physics from a named model camera or the overview."""

    def __init__(self, physics, size: Tuple[int, int] = DEFAULT_SIZE, camera: str = DEFAULT_CAMERA):
        use_offscreen_gl()
        import mujoco
        from mujoco.rendering.classic import gl_context

        backend = getattr(gl_context, "_MUJOCO_GL", os.environ["MUJOCO_GL"])
        if backend not in ("egl", "osmesa"):
            raise VideoError(f"offscreen rendering needs MUJOCO_GL=egl (or osmesa) when mujoco is first imported; "
                             f"it was {backend!r}: set it in the environment, or import cantabile_core before mujoco")
        self.mujoco = mujoco
        model = physics.model.ptr
        width, height = size
        # The offscreen buffer must hold the frame; the model asks for 640x480 by default.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        # No multisampling: on llvmpipe 4x MSAA (the model's default) costs 3-4x per frame.
        model.vis.quality.offsamples = MSAA_SAMPLES
        self.renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.camera = self._camera(model, camera)

    def _camera(self, model, name):
        """`name`: the overview, a model camera's name, or a `Framing`."""
        mujoco = self.mujoco
        if name == DEFAULT_CAMERA or isinstance(name, Framing):
            framing = name if isinstance(name, Framing) else OVERVIEW
            camera = mujoco.MjvCamera()
            camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            camera.lookat[:] = framing.lookat
            camera.distance = framing.distance
            camera.azimuth = framing.azimuth
            camera.elevation = framing.elevation
            return camera
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        if name not in names:
            raise VideoError(f"unknown camera {name!r}; valid: {', '.join([DEFAULT_CAMERA] + names)}")
        return name

    def render(self, physics) -> np.ndarray:
        """The current state as a (height, width, 3) uint8 frame."""
        self.renderer.update_scene(physics.data.ptr, camera=self.camera)
        return self.renderer.render()

    def segmentation(self, physics) -> np.ndarray:
        """(height, width) geom id per pixel (-1 for none): what tests use to find a key."""
        self.renderer.enable_segmentation_rendering()
        try:
            self.renderer.update_scene(physics.data.ptr, camera=self.camera)
            ids = self.renderer.render()
        finally:
            self.renderer.disable_segmentation_rendering()
        return np.where(ids[..., 1] == int(self.mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)

    def close(self) -> None:
        self.renderer.close()


def frame_steps(steps: int, fps: int) -> Iterator[int]:
    """For frame k = 0, 1, ...: the control steps taken before it (floor(k/fps / dt)),
    over the episode's duration (steps * dt)."""
    frames = int(np.floor(steps * C.CONTROL_TIMESTEP * fps + 1e-9)) + 1
    for k in range(frames):
        yield min(int(np.floor(k / fps / C.CONTROL_TIMESTEP + 1e-9)), steps)


def record(env, policy: Callable[[np.ndarray], np.ndarray], fps: int = DEFAULT_FPS, size=DEFAULT_SIZE,
           camera: str = DEFAULT_CAMERA, progress: bool = False, on_frame: Optional[Callable[[int, int], None]] = None,
           intensity_schedule: Optional[Sequence[float]] = None, steps: Optional[int] = None):
    """Plays one episode (or its first `steps`), rendering frames at `fps`; returns
    (frames, steps taken).

    `env` must be freshly built (its reset happens here). `intensity_schedule[t]` is c
    at step t, applied before that step as the studio applies the slider, so a live
    performance replays exactly; `on_frame(done, total)` reports progress."""
    if not 1 <= fps <= 120:
        raise VideoError(f"--fps must be within 1..120, got {fps}")
    obs = env.reset()
    renderer = FrameRenderer(env.physics, size, camera)
    length = env.steps_per_episode if steps is None else min(steps, env.steps_per_episode)

    def act(obs, t):
        if intensity_schedule is not None and t < len(intensity_schedule) and intensity_schedule[t] != env.task.intensity:
            env.set_intensity(float(intensity_schedule[t]))
            obs = env.observation()
        return env.step(policy(obs))

    total = len(list(frame_steps(length, fps)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="frame", desc="video")
    frames, taken, done = [], 0, False
    try:
        for k, need in enumerate(frame_steps(length, fps)):
            while taken < need and not done:
                result = act(obs, taken)
                obs, taken = result.observation, taken + 1
                done = result.terminated or result.truncated
            frames.append(renderer.render(env.physics))
            if bar is not None:
                bar.update(1)
            if on_frame is not None:
                on_frame(k + 1, total)
        while not done and taken < length:  # the audio covers the whole of it
            result = act(obs, taken)
            obs, taken = result.observation, taken + 1
            done = result.terminated or result.truncated
    finally:
        renderer.close()
        if bar is not None:
            bar.close()
    return frames, taken


def write_mp4(frames, samples: np.ndarray, path: Path, fps: int = DEFAULT_FPS,
              sample_rate: Optional[int] = None) -> None:
    """H.264 (yuv420p) frames and AAC mono audio in one MP4, written to a temporary name
    and renamed, so a kill never leaves a half-written file under `path`."""
    import av

    sample_rate = sample_rate or audio.SAMPLE_RATE
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    height, width = frames[0].shape[:2]
    with av.open(str(partial), mode="w", format="mp4") as container:
        video = container.add_stream("libx264", rate=fps)
        video.width, video.height, video.pix_fmt = width, height, "yuv420p"
        video.options = {"crf": "20", "preset": "veryfast"}
        sound = container.add_stream("aac", rate=sample_rate, layout="mono")
        for frame in frames:
            for packet in video.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in video.encode():
            container.mux(packet)
        clipped = np.clip(np.asarray(samples, dtype=np.float32), -1.0, 1.0)
        chunk = 1024
        for start in range(0, len(clipped), chunk):
            piece = clipped[start : start + chunk]
            audio_frame = av.AudioFrame.from_ndarray(piece.reshape(1, -1), format="fltp", layout="mono")
            audio_frame.sample_rate = sample_rate
            audio_frame.pts = start
            audio_frame.time_base = Fraction(1, sample_rate)
            for packet in sound.encode(audio_frame):
                container.mux(packet)
        for packet in sound.encode():
            container.mux(packet)
    os.replace(partial, path)


def performance_video(env, policy, path: Path, fps: int = DEFAULT_FPS, size=DEFAULT_SIZE,
                      camera: str = DEFAULT_CAMERA, progress: bool = False, on_frame=None,
                      intensity_schedule: Optional[Sequence[float]] = None, steps: Optional[int] = None) -> dict:
    """Plays, renders and writes the MP4 of one episode; returns what was written."""
    frames, steps = record(env, policy, fps, size, camera, progress, on_frame, intensity_schedule, steps)
    samples = audio.render(perf_io.performance_midi(env.task.performance, steps))
    write_mp4(frames, samples, path, fps)
    return {"path": str(path), "frames": len(frames), "fps": fps, "steps": steps,
            "video_s": len(frames) / fps, "audio_s": len(samples) / audio.SAMPLE_RATE}
