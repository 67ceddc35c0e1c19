"""Cantabile: dynamics-aware bimanual robotic piano performance on RoboPianist."""

import warnings

# robopianist imports a GLFW viewer and pydub it never uses here; on a headless
# machine they only warn, so keep those warnings out of every command's output.
warnings.filterwarnings("ignore", message=".*DISPLAY environment variable.*")
warnings.filterwarnings("ignore", message=".*Couldn't find ffmpeg.*")
warnings.filterwarnings("ignore", message=".*audioop.*", category=DeprecationWarning)

__version__ = "0.1.0"
