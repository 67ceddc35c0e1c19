"""The live performance: the policy plays the song in the real simulation, in real time.

A background thread steps the environment at the control rate times the playback speed,
streams poses into the 3D scene, and records what the page shows (realised onsets with
their targets, the commanded intensity at every step, key states for Note F1). The
intensity command set from the page is applied at the next control step: in the
look-ahead the policy sees and in the targets the piano roll and the metrics use.
"""

import bisect
import itertools
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from cantabile_core import metrics, performance as perf_io, rollout
from cantabile_core import constants as C
from cantabile_core.targets import check_intensity

from studio.library import NO_POLICY, PolicyEntry
from studio.scene import NEAR_STEPS, PianoScene, classify

_VERSIONS = itertools.count(1)  # generations and note versions, never repeated in one studio
SPEEDS = (0.25, 0.5, 1.0, 1.5, 2.0, 4.0)
ROLL_WINDOW_STEPS = 1200  # the piano roll shows at most a minute of the song around the playhead
MAX_SPEED = 0.0  # 0 = as fast as the machine allows (benchmarks)


@dataclass
class Onset:
    step: int
    key: int
    velocity: int
    target: Optional[int]
    kind: str


@dataclass
class Timing:
    """Measured by the loop: for the real-time factor and the slider-latency benchmark."""

    steps: int = 0
    busy_s: float = 0.0
    started: float = field(default_factory=time.perf_counter)
    intensity_applied: List[Dict] = field(default_factory=list)


class LiveSession:
    def __init__(self, song, policy: PolicyEntry, viser_server, intensity: float = 1.0, speed: float = 1.0,
                 playing: bool = True):
        self.song = song
        self.policy_entry = policy
        self.env, self.policy = rollout.build_policy(policy.rollout_source, song, intensity, seed=0)
        self.lock = threading.RLock()
        self.env.reset(seed=0)  # dm_control builds the final Physics on the first reset
        self.scene = PianoScene(viser_server, self.env.physics, self.env.task.piano) if viser_server is not None else None
        if self.scene is not None:  # the camera frames the keys this song plays
            self.scene.frame(np.flatnonzero(self.env.task.targets.active.any(axis=0)))
        self.speed = speed
        self.playing = playing
        self.waiting = not playing  # at step 0 until the first Play: no one has seen it start
        self.finished = False
        self.error: Optional[str] = None  # why the loop stopped, when a step raised
        self.generation = 0  # a new number on restart (unique across sessions), so the page drops stale marks
        self.timing = Timing()
        self._pending_intensity: Optional[float] = None
        self._requested_at: Optional[float] = None
        self._requested_step = 0
        self._pending_lock = threading.Lock()
        self._stop = threading.Event()
        self._on_finish: List[Callable[["LiveSession"], None]] = []
        # What the page reads, cached as (the key it was computed for, the value).
        self._notes_cache: Optional[Tuple] = None
        self._window_cache: Optional[Tuple] = None
        self._onsets_cache: Optional[Tuple] = None
        self._totals_cache: Optional[Tuple] = None
        self._reset_state()
        self._thread = threading.Thread(target=self._loop, name="cantabile-performance", daemon=True)
        self._thread.start()

    # Control (called from API threads).

    def _reset_state(self) -> None:
        with self.lock:
            self.obs = self.env.reset(seed=0)
            if self._pending_intensity is not None:
                self.env.set_intensity(self._pending_intensity)
                self.obs = self.env.observation()
                self._pending_intensity = None
            self.onsets: List[Onset] = []
            self.key_states: List[np.ndarray] = []
            # Each step's key-press F1, as it is played: the running Note F1 is their mean
            # (metrics.frame_f1, one frame at a time, so a long song's total costs no more late).
            self.frame_f1s = np.zeros(self.env.steps_per_episode)
            self.notes_version = next(_VERSIONS)  # the score notes' targets changed
            self.finished = False
            self.error = None
            self.generation = next(_VERSIONS)
            if self.scene is not None:
                self.scene.update(np.zeros(C.NUM_KEYS, dtype=bool), self.env.physics)

    def restart(self) -> None:
        self._reset_state()
        self.set_playing(True)

    def set_playing(self, playing: bool) -> None:
        if playing:
            self.waiting = False
        self.playing = playing

    def set_speed(self, speed: float) -> None:
        if speed != MAX_SPEED and speed not in SPEEDS:
            raise ValueError(f"speed {speed} is not one of {SPEEDS}")
        self.speed = speed

    def set_intensity(self, c: float) -> None:
        """Queues c for the next control step."""
        c = check_intensity(c, trained_range=True)
        with self._pending_lock:  # not the session lock: a request never waits for a control step
            self._pending_intensity = c
            self._requested_at = time.perf_counter()
            self._requested_step = self.step

    @property
    def intensity(self) -> float:
        return self._pending_intensity if self._pending_intensity is not None else self.env.task.intensity

    @property
    def step(self) -> int:
        return self.env.task.step_index

    def on_finish(self, callback: Callable[["LiveSession"], None]) -> None:
        self._on_finish.append(callback)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    # The loop.

    def _loop(self) -> None:
        import torch

        # One intra-op thread, set here: OpenMP's thread count is per calling thread, so a
        # setting made on the main thread does not reach this one. With it the performance
        # is bit-identical to the rollout `cantabile eval` scores at the same c.
        torch.set_num_threads(1)
        next_tick = time.perf_counter()
        while not self._stop.is_set():
            if not self.playing or self.finished:
                time.sleep(0.02)
                next_tick = time.perf_counter()
                continue
            begin = time.perf_counter()
            try:
                finished_now = self.advance()
            except Exception as error:  # say so on the page instead of a silently dead thread
                traceback.print_exc()
                self.error = f"the performance stopped at step {self.step}: {type(error).__name__}: {error}"
                self.playing = False
                continue
            self.timing.busy_s += time.perf_counter() - begin
            if finished_now:
                for callback in self._on_finish:
                    threading.Thread(target=callback, args=(self,), daemon=True).start()
            if self.speed != MAX_SPEED:
                next_tick += C.CONTROL_TIMESTEP / self.speed
                delay = next_tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                else:
                    time.sleep(0)  # behind: still let a waiting request take the lock between steps
                    if delay < -0.5:
                        next_tick = time.perf_counter()  # fell far behind (e.g. paused): do not race
            else:
                time.sleep(0)

    def advance(self) -> bool:
        """One control step. Returns True when this step ended the song."""
        with self.lock:
            if self.finished:
                return False
            with self._pending_lock:
                pending, requested_step, requested_at = self._pending_intensity, self._requested_step, self._requested_at
                self._pending_intensity = None
            if pending is not None:
                self.env.set_intensity(pending)
                self.obs = self.env.observation()
                self.timing.intensity_applied.append({
                    "c": pending, "requested_step": requested_step, "applied_step": self.step,
                    "latency_s": time.perf_counter() - requested_at,
                })
                self.notes_version = next(_VERSIONS)
            result = self.env.step(self.policy(self.obs))
            self.obs = result.observation
            t = self.step - 1
            _, targets = self.env.task.step_events
            struck = set()
            for key, velocity in self.env.task.step_onsets:  # every strike, as the performance records it
                target = targets.get(key) if key not in struck else None  # a re-strike in the step matches nothing
                struck.add(key)
                kind = classify(velocity, target, offset=None if target is not None else self._offset(t, key))
                self.onsets.append(Onset(t, key, velocity, target, kind))
                if self.scene is not None:
                    self.scene.light(key, kind)
            activation = self.env.task.piano.activation.copy()
            self.frame_f1s[len(self.key_states)] = metrics.frame_f1_of(self.env.task.targets.active[t], activation)
            self.key_states.append(activation)
            if self.scene is not None:
                self.scene.update(activation, self.env.physics)
            self.timing.steps += 1
            self.finished = result.terminated or result.truncated
            return self.finished

    def _offset(self, t: int, key: int) -> Optional[int]:
        """Steps from the nearest written onset of `key` within NEAR_STEPS of step t (None if none)."""
        onsets = self.env.task.targets.onset_velocity
        for distance in range(1, NEAR_STEPS + 1):
            for offset in (distance, -distance):  # late first: a late strike is the common miss
                u = t - offset
                if 0 <= u < onsets.shape[0] and onsets[u, key]:
                    return offset
        return None

    # What the page shows.

    def score_notes(self) -> List[Dict]:
        """Every score note with its written velocity and its commanded target (c at its
        step). Cached: they change only when c does (`notes_version`), not every step."""
        with self.lock:
            key = (self.notes_version, self._pending_intensity)
            if self._notes_cache is None or self._notes_cache[0] != key:
                self._notes_cache = (key, self._score_notes())
            return self._notes_cache[1]

    def roll_window(self) -> Tuple[int, int]:
        """The steps the piano roll shows: the whole song, or for a song longer than
        ROLL_WINDOW_STEPS a window that jumps on by half its width, keeping the playhead
        in its first three quarters (so the page is sent new notes every 30 s, not every step)."""
        steps, width = self.env.steps_per_episode, ROLL_WINDOW_STEPS
        if steps <= width:
            return 0, steps
        half = width // 2
        start = min(max((self.step // half) * half - half // 2, 0), steps - width)
        return start, start + width

    def window_notes(self, start: int, end: int) -> List[Dict]:
        """The score notes sounding within steps [start, end) (cached like `score_notes`)."""
        notes = self.score_notes()
        if start == 0 and end >= self.env.steps_per_episode:
            return notes
        key = (id(notes), start, end)
        if self._window_cache is None or self._window_cache[0] != key:
            self._window_cache = (key, [n for n in notes if n["step"] < end and n["end"] > start])
        return self._window_cache[1]

    def _score_onsets(self):
        """The score notes as (step, key, target) in step order, and their steps (for bisect)."""
        notes = self.score_notes()
        if self._onsets_cache is None or self._onsets_cache[0] is not notes:
            self._onsets_cache = (notes, [(n["step"], n["key"], n["target"]) for n in notes], [n["step"] for n in notes])
        return self._onsets_cache[1], self._onsets_cache[2]

    def _score_notes(self) -> List[Dict]:
        targets = self.env.task.targets
        # c of the steps played so far, then the current c for every step still to come.
        commanded = targets.commanded(list(self.env.task.performance.intensity) + [self.intensity])
        return [{"step": step, "end": end, "key": key, "pitch": key + C.MIN_MIDI_PITCH, "written": written,
                 "target": target} for (step, end, key, written), target in zip(targets.note_table.tolist(),
                                                                                 commanded.tolist())]

    def totals(self) -> Dict:
        """Running Note F1, Onset F1, Velocity MAE and Velocity F1 up to the current step
        (computed once per control step, however many pages poll)."""
        with self.lock:
            key = (self.generation, len(self.key_states), self.notes_version)
            if self._totals_cache is None or self._totals_cache[0] != key:
                self._totals_cache = (key, self._totals())
            return self._totals_cache[1]

    def _totals(self) -> Dict:
        with self.lock:
            steps = len(self.key_states)
            ref, ref_steps = self._score_onsets()
            ref = ref[: bisect.bisect_left(ref_steps, steps)]  # the notes due so far
            perf = [(o.step, o.key, o.velocity) for o in self.onsets]
            scores = metrics.onset_metrics(ref, perf)
            note_f1 = float(np.mean(self.frame_f1s[:steps])) if steps else None
        matched = [(o.target, o.velocity) for o in self.onsets if o.target is not None]
        return {
            "note_f1": note_f1, "onset_f1": scores["onset_f1"], "velocity_mae": scores["velocity_mae"],
            "velocity_f1": scores["velocity_f1"], "matched": scores["matched_onsets"],
            "executed": scores["executed_onsets"], "score_onsets": scores["score_onsets"],
            "written_loudness": float(np.mean([g for g, _ in matched])) if matched else None,
            "achieved_loudness": float(np.mean([v for _, v in matched])) if matched else None,
        }

    def state(self) -> Dict:
        return {
            "song": self.song.name, "policy": self.policy_entry.id, "policy_label": self.policy_entry.label,
            "has_policy": self.policy_entry.id != NO_POLICY.id, "step": self.step,
            "steps": self.env.steps_per_episode, "playing": self.playing, "finished": self.finished,
            "waiting": self.waiting,
            "error": self.error,
            "speed": self.speed, "intensity": self.intensity, "generation": self.generation,
            "dt": C.CONTROL_TIMESTEP,
        }

    def onsets_since(self, index: int) -> List[Dict]:
        with self.lock:
            return [o.__dict__ for o in self.onsets[index:]]

    # Performance files.

    def performance_files(self) -> Dict[str, object]:
        """MIDI and audio of the performance so far and of its reference (commanded targets)."""
        with self.lock:
            steps = len(self.key_states)
            performance = perf_io.performance_midi(self.env.task.performance, steps)
            reference = perf_io.reference_midi(self.env.task.targets, self.env.task.performance.intensity or [self.intensity])
        return {"performance_midi": performance, "reference_midi": reference, "steps": steps}
