"""What a training run is: `TrainConfig` (song, method, budget, base, speed settings), validated
when it is made, so a bad value fails before any work starts.
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Union

from cantabile_core import constants as C
from cantabile_core import residual, songs
from cantabile_core.checkpoints import KINEMATIC_BASE
from cantabile_core.env import TaskConfig
from cantabile_core.protocols import METHODS, PROTOCOLS
from cantabile_core.rl.sac import SACConfig
from cantabile_core.rl.speed import LearnerOptions


class TrainError(ValueError):
    """Bad training input; the message names the problem and what is valid."""


@dataclass
class TrainConfig:
    song: str
    method: str
    out: Path
    steps: Optional[int] = None
    """environment steps; default: the protocol's budget for the method"""
    protocol: str = "cpu"
    seed: int = 0
    intensity_randomization: bool = False
    base: Optional[Union[Path, str]] = None
    """base for --method residual: a checkpoint directory, or "kinematic" (the
    score-driven pianist, rebuilt from the song rather than stored as weights)"""
    utd: int = 1
    """updates per environment step"""
    workers: int = 1
    """simulation worker processes (concurrent mode)"""
    concurrent: bool = True
    eval_every: int = 10_000
    checkpoint_every: int = 25_000
    save_every_s: float = 600.0
    """also save the resumable state at least this often (wall clock; 0 disables), so an
    interruption costs minutes of training rather than up to `checkpoint_every` steps"""
    residual_alpha: float = C.RESIDUAL_ALPHA
    residual_mask: str = "fingers"
    device: str = "auto"
    threads: Optional[int] = None
    """torch threads for the learner; None: every core (see `learner_threads`)"""
    progress: bool = True
    hide_fingering: bool = False
    """train as if the song had no fingering labels (then fingering is discovered)"""
    fingering: str = "auto"
    """labels | ot | auto (labels when the song has them, else ot)"""
    compile: str = "auto"
    """on | off | auto: torch.compile the learner's losses (auto: on a CPU with a C++
    compiler, for runs of at least COMPILE_MIN_STEPS, where the compile time pays back)"""
    bf16: str = "auto"
    """on | off | auto: bf16 autocast in the learner (auto: where the device has native
    bf16 matmuls, `hardware.native_bf16`; emulated bf16 is slower than fp32)"""
    sac: SACConfig = field(default_factory=SACConfig)
    learner: LearnerOptions = field(default_factory=LearnerOptions)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.base is not None and str(self.base) != KINEMATIC_BASE:
            self.base = Path(self.base)
        if self.method not in METHODS:
            raise TrainError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        if self.protocol not in PROTOCOLS:
            raise TrainError(f"unknown protocol {self.protocol!r}; valid: {', '.join(PROTOCOLS)}")
        if self.method == "residual" and self.base is None:
            raise TrainError("--method residual needs --base CHECKPOINT (a robopianist, e2e or rehearsal checkpoint) "
                             "or --base kinematic")
        if self.method != "residual" and self.base is not None:
            raise TrainError(f"--base is only for --method residual, not {self.method!r}")
        if self.steps is None:
            budget = PROTOCOLS[self.protocol]
            self.steps = budget["residual"] if self.method == "residual" else budget["baseline"]
        if self.steps <= 0:
            raise TrainError(f"--steps must be positive, got {self.steps}")
        if self.utd < 1:
            raise TrainError(f"--utd must be at least 1, got {self.utd}")
        if self.workers < 1:
            raise TrainError(f"--workers must be at least 1, got {self.workers}")
        for option, value in (("--eval-every", self.eval_every), ("--checkpoint-every", self.checkpoint_every)):
            if value < 1:
                raise TrainError(f"{option} must be a positive number of steps, got {value}")
        if self.save_every_s < 0:
            raise TrainError(f"--save-every-minutes must be 0 (off) or positive, got {self.save_every_s / 60:g}")
        for option in ("compile", "bf16"):
            if getattr(self, option) not in ("auto", "on", "off"):
                raise TrainError(f"--{option} must be auto, on or off, got {getattr(self, option)!r}")
        if self.threads is not None and self.threads < 1:
            raise TrainError(f"--threads must be at least 1, got {self.threads}")
        residual.action_mask([], self.residual_mask)  # validates the name

    def reward_weights(self):
        if self.method == "robopianist":
            return 0.0, 0.0
        return C.LAMBDA_VEL, C.LAMBDA_ONSET

    def task_config(self) -> TaskConfig:
        lambda_vel, lambda_onset = self.reward_weights()
        return TaskConfig(
            lambda_vel=lambda_vel,
            lambda_onset=lambda_onset,
            intensity_randomization=self.intensity_randomization,
            fingering=self.fingering,
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out"], d["base"] = str(self.out), (str(self.base) if self.base else None)
        return d

    @property
    def kinematic_base(self) -> bool:
        return self.method == "residual" and str(self.base) == KINEMATIC_BASE

    def load_song(self):
        """The song to train on (without its fingering labels under `hide_fingering`)."""
        song = songs.load(self.song)
        return song.without_fingering() if self.hide_fingering else song
