"""Cantabile: dynamics-aware bimanual robotic piano performance on RoboPianist."""

import contextlib
import ctypes.util
import os
import sys
import warnings

# Offscreen rendering (videos, Gymnasium's render) needs MuJoCo's OpenGL backend chosen
# before mujoco or dm_control is first imported: they read MUJOCO_GL once, at import. With
# no display, EGL (Mesa's llvmpipe on a CPU machine) or else OSMesa; set only when the
# library is there, since dm_control refuses to import with a named backend it lacks.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            break

# robopianist imports a GLFW viewer and pydub it never uses here; on a headless
# machine they only warn, so keep those warnings out of every command's output.
warnings.filterwarnings("ignore", message=".*DISPLAY environment variable.*")
warnings.filterwarnings("ignore", message=".*Couldn't find ffmpeg.*")
warnings.filterwarnings("ignore", message=".*audioop.*", category=DeprecationWarning)
# torch.compile's import chain touches torch.jit.script_method, which warns on every import.
warnings.filterwarnings("ignore", message=".*torch.jit.script_method.*", category=DeprecationWarning)

# pyfluidsynth prints where it found its library to stdout whenever the CI
# variable is set; that line would corrupt every `--json` output. Import it
# once here with stdout sent to stderr, so later imports find it cached.
with contextlib.redirect_stdout(sys.stderr):
    try:
        import fluidsynth  # noqa: F401
    except ImportError:  # the audio module reports a missing library itself
        pass

__version__ = "0.1.0"
