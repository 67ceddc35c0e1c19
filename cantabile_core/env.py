"""The Cantabile environment: RoboPianist's two-hand task with dynamics as a goal.

`CantabileTask` extends RoboPianist's `PianoWithShadowHands` (note look-ahead,
fingering observation, its note reward with original coefficients, sustain pedal) with

* a velocity-goal look-ahead: for steps t+i, i = 0..n_vel, a vector in [0,1]^88 whose
  entry k is g_cmd/127 for a score onset of key k at that step, else 0;
* onset and velocity sensing at the physics substep (`sensing`);
* a record of the realised performance (every onset with its velocity, every release);
* the velocity-fidelity and onset-coverage rewards (`rewards`), added to r_note;
* the intensity command c, fixed, randomised per episode from U[0.5, 1.5], or changed
  while an episode runs (effective from the next control step).

`CantabileEnv` is the plain numpy step API a trainer uses; `.dm_env` is the composer
environment RoboPianist offers, for anything that wants dm_env.
"""

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from dm_control.composer.observation import observable
from dm_control.rl.control import PhysicsError
from mujoco_utils import composer_utils
from robopianist.suite.tasks import piano_with_shadow_hands

from cantabile_core import constants as C
from cantabile_core import fingering, rewards, sensing, songs
from cantabile_core.targets import ScoreTargets, check_intensity, command_velocity


@dataclass
class TaskConfig:
    """Task options. Defaults are the method's; the hand options are robopianist-rl's
    published training settings."""

    lambda_vel: float = C.LAMBDA_VEL
    lambda_onset: float = C.LAMBDA_ONSET
    n_vel_lookahead: int = C.N_VEL_LOOKAHEAD
    n_note_lookahead: int = C.N_NOTE_LOOKAHEAD
    intensity: float = C.INTENSITY_DEFAULT
    intensity_randomization: bool = False
    disable_fingering_reward: bool = False
    fingering: str = "auto"
    """labels (the score's), ot (discovered by assignment, `fingering.py`), or auto:
    labels when the song has them, else ot"""
    gravity_compensation: bool = True
    reduced_action_space: bool = True
    primitive_fingertip_collisions: bool = True
    change_color_on_activation: bool = True

    def __post_init__(self) -> None:
        if self.fingering not in FINGERING_MODES:
            raise ValueError(f"unknown fingering {self.fingering!r}; valid: {', '.join(FINGERING_MODES)}")
        if self.n_vel_lookahead < 0:
            raise ValueError(f"n_vel_lookahead must be >= 0, got {self.n_vel_lookahead}")
        check_intensity(self.intensity)


FINGERING_MODES = ("auto", "labels", "ot")


@dataclass
class Performance:
    """The realised performance: executed onsets and releases on the control grid."""

    onsets: List[Tuple[int, int, int, float]] = field(default_factory=list)  # (step, key, velocity, time)
    releases: List[Tuple[int, int, float]] = field(default_factory=list)  # (step, key, time)
    sustain: List[int] = field(default_factory=list)  # pedal state after each step
    intensity: List[float] = field(default_factory=list)  # c in force at each step


def first_strikes(onsets: Sequence[Tuple[int, int]]) -> Dict[int, int]:
    """Key -> realised velocity of its first strike among `onsets` (key, velocity): a key
    struck twice in one control step counts once, as the rewards and onset matching count it."""
    pressed: Dict[int, int] = {}
    for key, velocity in onsets:
        pressed.setdefault(key, velocity)
    return pressed


class CantabileTask(piano_with_shadow_hands.PianoWithShadowHands):
    def __init__(self, midi, config: Optional[TaskConfig] = None, **kwargs) -> None:
        self._config = config if config is not None else TaskConfig()
        self._intensity = self._config.intensity
        self._rng = np.random.RandomState(0)
        mode = self._config.fingering
        if mode == "auto":
            mode = "labels" if midi.has_fingering() else "ot"
        if mode == "labels" and not midi.has_fingering():
            raise ValueError("fingering='labels' but the song carries no fingering; use 'ot'")
        self._ot = mode == "ot" and not self._config.disable_fingering_reward
        self._ot_state = np.zeros(10)
        self._ot_reward = 0.0
        super().__init__(
            midi=midi,
            n_steps_lookahead=self._config.n_note_lookahead,
            disable_fingering_reward=self._config.disable_fingering_reward or self._ot,
            gravity_compensation=self._config.gravity_compensation,
            reduced_action_space=self._config.reduced_action_space,
            primitive_fingertip_collisions=self._config.primitive_fingertip_collisions,
            change_color_on_activation=self._config.change_color_on_activation,
            **kwargs,
        )
        self._sensor = sensing.VelocitySensingMidiModule()
        self.piano._midi_module = self._sensor  # the piano calls it after every substep
        self._targets = ScoreTargets.from_trajectory(self._notes, self._sustains)
        self._reset_dynamics_state()

    # Setup.

    def _set_rewards(self) -> None:
        super()._set_rewards()
        if self._ot:  # replaces the label-based fingering term (RoboPianist adds none here)
            self._reward_fn.add("fingering_reward", self._compute_ot_fingering_reward)
        self._reward_fn.add("velocity_reward", lambda physics: self._config.lambda_vel * self._r_vel)
        self._reward_fn.add("onset_reward", lambda physics: self._config.lambda_onset * self._r_onset)

    def _add_observables(self) -> None:
        super()._add_observables()
        velocity_goal = observable.Generic(lambda physics: self._velocity_goal)
        velocity_goal.enabled = True
        self._task_observables["velocity_goal"] = velocity_goal
        if self._ot:  # the fingering observation carries the current assignment
            assignment = observable.Generic(lambda physics: self._ot_state)
            assignment.enabled = True
            self._task_observables["fingering"] = assignment

    # Discovered fingering.

    def _fingertips(self, physics) -> np.ndarray:
        return np.concatenate([physics.bind(h.fingertip_sites).xpos for h in (self.right_hand, self.left_hand)])

    def _key_targets(self, physics, keys) -> np.ndarray:
        """Where a fingertip should be on each key: RoboPianist's point on the key's top."""
        points = []
        for key in keys:
            geom = physics.bind(self.piano.keys[key].geom[0])
            p = geom.xpos.copy()
            p[-1] += 0.5 * geom.size[2]
            p[0] += 0.35 * geom.size[0]
            points.append(p)
        return np.array(points).reshape(-1, 3)

    def _assign(self, physics, t: int):
        if t >= len(self._notes):
            return [], np.zeros(0)
        keys = sorted({note.key for note in self._notes[t]})
        tips, targets = self._fingertips(physics), self._key_targets(physics, keys)
        pairs = fingering.assign(tips, targets)
        distances = np.array([np.linalg.norm(tips[f] - targets[k]) for k, f in pairs])
        return [(keys[k], f) for k, f in pairs], distances

    def _compute_ot_fingering_reward(self, physics) -> float:
        _, distances = self._assign(physics, self._t_idx - 1)
        self._ot_reward = fingering.ot_reward(distances)
        return self._ot_reward

    def _update_ot_state(self, physics) -> None:
        pairs, _ = self._assign(physics, self._t_idx)
        state = np.zeros(10)
        for _, finger in pairs:
            state[finger] = 1.0
        self._ot_state = state

    def _reset_dynamics_state(self) -> None:
        self._r_vel = 0.0
        self._r_onset = 0.0
        self._step_onsets: List[Tuple[int, int]] = []
        self._step_targets: Dict[int, int] = {}
        self._performance = Performance()
        self._velocity_goal = np.zeros((self._config.n_vel_lookahead + 1) * C.NUM_KEYS)
        self._update_velocity_goal(0)

    # Composer hooks.

    def initialize_episode(self, physics, random_state) -> None:
        super().initialize_episode(physics, random_state)
        if self._config.intensity_randomization:
            self._intensity = float(self._rng.uniform(C.INTENSITY_MIN, C.INTENSITY_MAX))
        self._sensor.bind(physics, self.piano.joints)
        self._reset_dynamics_state()
        if self._ot:
            self._update_ot_state(physics)

    def before_step(self, physics, action, random_state) -> None:
        super().before_step(physics, action, random_state)
        self._step_intensity = self._intensity

    def after_step(self, physics, random_state) -> None:
        t = self._t_idx  # the step just taken (incremented by super)
        super().after_step(physics, random_state)
        onsets, releases = self._sensor.drain()
        self._step_onsets = [(event.key, event.velocity) for event in onsets]
        for event in onsets:
            self._performance.onsets.append((t, event.key, event.velocity, event.time))
        for event in releases:
            self._performance.releases.append((t, event.key, event.time))
        self._performance.sustain.append(int(self.piano.sustain_activation[0]))
        self._performance.intensity.append(self._step_intensity)
        self._step_targets = self._targets.onsets_at(t, self._step_intensity)
        pressed = first_strikes(self._step_onsets)
        self._r_vel = rewards.velocity_reward(pressed, self._step_targets)
        self._r_onset = rewards.onset_reward(pressed, self._step_targets)
        self._update_velocity_goal(self._t_idx)
        if self._ot:
            self._update_ot_state(physics)

    def _update_velocity_goal(self, t: int) -> None:
        """Look-ahead rows t..t+n_vel of g_cmd / 127 (zeros past the end of the song)."""
        n = self._config.n_vel_lookahead + 1
        rows = self._targets.onset_velocity[t : t + n]
        goal = np.zeros((n, C.NUM_KEYS))
        if len(rows):
            goal[: len(rows)] = command_velocity(rows, self._intensity) / C.MAX_VELOCITY
        self._velocity_goal = goal.ravel()

    # Intensity.

    @property
    def intensity(self) -> float:
        return self._intensity

    def set_intensity(self, c: float) -> None:
        """Changes c; the next control step's look-ahead and targets use it."""
        self._intensity = check_intensity(c)
        self._update_velocity_goal(self._t_idx)

    def seed(self, seed: int) -> None:
        self._rng = np.random.RandomState(seed)

    # Accessors.

    @property
    def config(self) -> TaskConfig:
        return self._config

    @property
    def targets(self) -> ScoreTargets:
        return self._targets

    @property
    def performance(self) -> Performance:
        return self._performance

    @property
    def step_index(self) -> int:
        return self._t_idx

    @property
    def step_events(self) -> Tuple[Dict[int, int], Dict[int, int]]:
        """(pressed key -> realised velocity, score onset key -> target) of the last step.
        A key struck twice in one step counts once here (its first strike), as the rewards
        and the onset matching count it; `step_onsets` has every strike."""
        return first_strikes(self._step_onsets), self._step_targets

    @property
    def step_onsets(self) -> List[Tuple[int, int]]:
        """Every (key, realised velocity) sensed in the last step, in the order struck: what
        the performance records and the listener hears, re-strikes of a bouncing key included."""
        return self._step_onsets

    @property
    def event_terms(self) -> Dict[str, float]:
        """Raw (unweighted) r_vel and r_onset of the last step (and r_ot when fingering is discovered)."""
        terms = {"r_vel": self._r_vel, "r_onset": self._r_onset}
        if self._ot:
            terms["r_ot_fingering"] = self._ot_reward
        return terms

    @property
    def fingering_mode(self) -> str:
        return "ot" if self._ot else ("labels" if not self._disable_fingering_reward else "none")


# Observation keys in the order the flat vector concatenates them.
OBSERVATION_ORDER = (
    "goal",
    "velocity_goal",
    "fingering",
    "piano/state",
    "piano/sustain_state",
    "rh_shadow_hand/joints_pos",
    "lh_shadow_hand/joints_pos",
)


@dataclass(frozen=True)
class StepResult:
    observation: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    info: Dict[str, float]


class CantabileEnv:
    """A plain numpy step API over the composer environment.

    reset(seed) -> observation; step(action) -> StepResult. The end of the song is a
    truncation (RoboPianist keeps discount 1 there), NaN in the state a termination.
    """

    def __init__(self, song: songs.Song, config: Optional[TaskConfig] = None, seed: int = 0):
        self.song = song
        self.config = config if config is not None else TaskConfig()
        midi = songs.prepare(song)
        self.task = CantabileTask(midi=midi, config=self.config)
        self.dm_env = composer_utils.Environment(
            task=self.task,
            random_state=seed,
            strip_singleton_obs_buffer_dim=True,
            legacy_step=True,
        )
        self._seed = seed
        spec = self.dm_env.observation_spec()
        self.observation_keys = tuple(k for k in OBSERVATION_ORDER if k in spec)
        missing = set(spec) - set(self.observation_keys)
        if missing:
            raise RuntimeError(f"observation keys without a place in the layout: {sorted(missing)}")
        self.observation_layout = {k: int(np.prod(spec[k].shape)) for k in self.observation_keys}
        self.observation_dim = sum(self.observation_layout.values())
        action_spec = self.dm_env.action_spec()
        self.action_low = action_spec.minimum.astype(np.float32)
        self.action_high = action_spec.maximum.astype(np.float32)
        self.action_dim = int(action_spec.shape[0])
        self.action_names = self._action_names()
        self._last_observation: Optional[np.ndarray] = None

    def _action_names(self) -> List[str]:
        names = []
        for hand in (self.task.right_hand, self.task.left_hand):
            names += [f"{hand.name}/{a.name}" for a in hand.actuators]
        return names + ["sustain"]

    @property
    def steps_per_episode(self) -> int:
        return self.task.targets.steps

    def flatten(self, observation) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k], dtype=np.float32).ravel() for k in self.observation_keys]
        )

    def reset(self, seed: Optional[int] = None) -> np.ndarray:
        if seed is not None:
            self._seed = seed
        self.dm_env.random_state.seed(self._seed)
        self.task.seed(self._seed)
        timestep = self.dm_env.reset()
        self._last_observation = self.flatten(timestep.observation)
        return self._last_observation

    def step(self, action: np.ndarray) -> StepResult:
        action = np.clip(np.asarray(action, dtype=np.float64), self.action_low, self.action_high)
        try:
            timestep = self.dm_env.step(action)
        except PhysicsError:  # NaN or divergence in the state ends the episode
            info = dict(self.task.event_terms)
            return StepResult(np.nan_to_num(self._last_observation), 0.0, True, False, info)
        observation = self.flatten(timestep.observation)
        info = dict(self.task.reward_fn.reward_terms)
        info.update(self.task.event_terms)
        if not np.all(np.isfinite(observation)):
            self._last_observation = np.nan_to_num(observation)
            return StepResult(self._last_observation, 0.0, True, False, info)
        self._last_observation = observation
        return StepResult(observation, float(timestep.reward), False, timestep.last(), info)

    def observation(self) -> np.ndarray:
        """The current observation, with the velocity look-ahead at the current c."""
        if self._last_observation is None:
            raise RuntimeError("call reset() first")
        start = 0
        for key in self.observation_keys:
            if key == "velocity_goal":
                self._last_observation[start : start + self.observation_layout[key]] = self.task._velocity_goal
            start += self.observation_layout[key]
        return self._last_observation

    def set_intensity(self, c: float) -> None:
        self.task.set_intensity(c)
        if self._last_observation is not None:
            self.observation()

    @property
    def physics(self):
        return self.dm_env.physics


def make_env(song_name: str, config: Optional[TaskConfig] = None, seed: int = 0) -> CantabileEnv:
    return CantabileEnv(songs.load(song_name), config, seed)
