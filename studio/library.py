"""What the studio can play: songs (bundled and uploaded) and policies (shipped and trained).

Requests name songs and policies by id; ids resolve only through these listings, so no
path from a request reaches the filesystem. Uploaded files are stored under the
studio's data directory with names the studio chooses.
"""

import json
import multiprocessing
import os
import re
import shutil
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

from cantabile_core import checkpoints, songs
from cantabile_core.evaluation import default_policy, method_label

REPO_ROOT = Path(__file__).resolve().parents[1]
SHIPPED_DIR = REPO_ROOT / "checkpoints"
UPLOAD_SUFFIXES = (".mid", ".musicxml", ".mxl")
MAX_UPLOAD_BYTES = 2 * 2**20  # a long piano MIDI is ~100 kB; 2 MB leaves room and stops abuse
MAX_UPLOAD_NOTES = 20_000  # the longest piano works have ~10k notes
MAX_UPLOAD_SECONDS = 15 * 60.0
PARSE_TIMEOUT_S = 60.0  # reading an upload runs in its own process, killed after this
MAX_UPLOADS = 50  # kept uploads, oldest removed first (never the one playing)
MAX_UPLOADS_BYTES = 50 * 2**20
LISTING_TTL_S = 2.0
_SAFE = re.compile(r"[^A-Za-z0-9_-]+")
UPLOAD_PREFIX = "upload:"  # an uploaded song's studio name is the prefix and its file's stem


def upload_name(stem: str) -> str:
    """The studio's name for the upload stored as `stem` (plus its suffix). A checkpoint trained on it
    records the stem (`cantabile train` is given the file's path and names the song by its stem)."""
    return UPLOAD_PREFIX + stem


def upload_stem(name: str) -> Optional[str]:
    """The stored file's stem of an uploaded song's studio name, or None for a bundled song."""
    return name[len(UPLOAD_PREFIX):] if name.startswith(UPLOAD_PREFIX) else None


class LibraryError(ValueError):
    """A request for a song or policy that does not exist or is not valid."""


class UnknownName(LibraryError):
    """A song or policy id that no listing holds (404)."""


class TooLarge(LibraryError):
    """An upload over a size, note or duration cap (413)."""


def _inspect_upload(path: str, conn) -> None:
    """In a child process: reads an upload and sends back its info, or why it is unusable."""
    try:
        if path.endswith(".mid"):  # count before building the song: a huge file is refused in seconds
            import pretty_midi

            midi = pretty_midi.PrettyMIDI(path)
            notes = sum(len(i.notes) for i in midi.instruments)
            if notes > MAX_UPLOAD_NOTES:
                conn.send(("too large", f"it has {notes:,} notes; the limit is {MAX_UPLOAD_NOTES:,}"))
                return
        info = songs.load(path).info()
        conn.send(("ok", info.to_dict()))
    except Exception as error:  # SongError, or whatever a reader raised on a file it could not make sense of
        message = str(error) if isinstance(error, songs.SongError) else f"it could not be read: {error}"
        conn.send(("bad", message))


def inspect_upload(path: Path, timeout_s: float = PARSE_TIMEOUT_S) -> dict:
    """The info of an uploaded song, read off the server's process (its event loop and the
    live performance keep running), within a time limit; LibraryError when unusable."""
    ctx = multiprocessing.get_context("spawn")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_inspect_upload, args=(str(path), send), daemon=True)
    child.start()
    send.close()
    try:
        if not receive.poll(timeout_s):
            raise TooLarge(f"reading it took longer than {timeout_s:.0f} s; the limits are "
                           f"{MAX_UPLOAD_NOTES:,} notes and {MAX_UPLOAD_SECONDS / 60:.0f} minutes")
        try:
            verdict, detail = receive.recv()
        except EOFError:
            raise LibraryError("it could not be read: the reader stopped without an answer") from None
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        receive.close()
    if verdict == "too large":
        raise TooLarge(detail)
    if verdict == "bad":
        raise LibraryError(detail)
    if detail["notes"] > MAX_UPLOAD_NOTES:
        raise TooLarge(f"it has {detail['notes']:,} notes; the limit is {MAX_UPLOAD_NOTES:,}")
    if detail["duration_s"] > MAX_UPLOAD_SECONDS:
        raise TooLarge(f"it lasts {detail['duration_s'] / 60:.1f} minutes; the limit is {MAX_UPLOAD_SECONDS / 60:.0f}")
    return detail


@dataclass(frozen=True)
class PolicyEntry:
    id: str
    label: str
    method: str
    steps: int
    source: str  # shipped | job | command line | none
    path: Optional[Path]

    @property
    def rollout_source(self):
        """What `rollout.build_policy` takes for it: a checkpoint directory, or the name of
        a policy that needs none (the kinematic pianist, or zero for no policy)."""
        if self.path is not None:
            return self.path
        return "kinematic" if self.method == "kinematic" else "zero"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["path"] = str(self.path) if self.path else None
        return d


NO_POLICY = PolicyEntry("none", "no policy (hands at rest)", "none", 0, "none", None)
# The score-driven pianist: needs no checkpoint, so it plays every song, uploads included.
KINEMATIC = PolicyEntry("kinematic", "kinematic pianist (score-driven IK, no training)", "kinematic", 0, "built in", None)


class Library:
    def __init__(self, data_dir: Path, extra_checkpoint: Optional[Path] = None, shipped_dir: Path = SHIPPED_DIR):
        self.data_dir = Path(data_dir)
        self.uploads = self.data_dir / "uploads"
        self.incoming = self.uploads / ".incoming"  # uploads being read; never listed, emptied at start
        shutil.rmtree(self.incoming, ignore_errors=True)
        self.incoming.mkdir(parents=True, exist_ok=True)
        self.jobs_dir = self.data_dir / "jobs"
        self.shipped_dir = shipped_dir
        self.extra_checkpoint = extra_checkpoint
        self._listings: Dict[str, Tuple[float, List[PolicyEntry]]] = {}
        self._song_listing: Optional[Tuple[float, List[str]]] = None

    # Songs.

    def _upload_path(self, stem: str) -> Optional[Path]:
        if _SAFE.sub("", stem) != stem:
            return None
        for suffix in UPLOAD_SUFFIXES:
            path = self.uploads / f"{stem}{suffix}"
            if path.is_file():
                return path
        return None

    def song_names(self) -> List[str]:
        """The bundled songs and the uploads. Listed from the uploads directory at most every
        LISTING_TTL_S (every viewer's stream asks ten times a second), and at once after
        this library published or removed an upload."""
        now = time.monotonic()
        if self._song_listing is None or now - self._song_listing[0] > LISTING_TTL_S:
            uploaded = sorted(upload_name(p.stem) for p in self.uploads.iterdir() if p.suffix in UPLOAD_SUFFIXES)
            self._song_listing = (now, list(songs.BUNDLED) + uploaded)
        return list(self._song_listing[1])

    def load_song(self, name: str) -> songs.Song:
        if name in songs.BUNDLED:
            return songs.load(name)
        if upload_stem(name) is not None:
            path = self._upload_path(upload_stem(name))
            if path is not None:
                song = songs.load(str(path))
                return songs.Song(name, song.midi, f"uploaded {path.suffix[1:]} ({path.stem})")
        raise UnknownName(f"unknown song {name!r}; known songs: {', '.join(self.song_names())}")

    def store_upload(self, filename: str, data: bytes, keep: Optional[str] = None) -> Tuple[str, dict]:
        """Validates and stores an uploaded MIDI or MusicXML file; returns its song name and
        info. The file is read in a child process and published (renamed into the uploads)
        only once accepted; then the oldest uploads beyond the quota are removed, never
        `keep` (the song playing)."""
        if len(data) > MAX_UPLOAD_BYTES:
            raise TooLarge(f"the file is {len(data) / 2**20:.1f} MB; the limit is {MAX_UPLOAD_BYTES / 2**20:.0f} MB")
        if not data:
            raise LibraryError("the uploaded file is empty")
        suffix = Path(filename).suffix.lower()
        if data[:4] == b"MThd":
            suffix = ".mid"
        elif suffix == ".mxl" and data[:2] == b"PK":
            pass
        elif suffix in (".musicxml", ".xml") and data.lstrip()[:1] == b"<":
            suffix = ".musicxml"
        else:
            raise LibraryError(f"{filename!r} is not a MIDI file (no 'MThd' header) or MusicXML score; "
                               "upload a .mid, .musicxml or .mxl file")
        stem = (_SAFE.sub("_", Path(filename).stem)[:40] or "upload") + "-" + uuid.uuid4().hex[:6]
        incoming = self.incoming / f"{stem}{suffix}"
        incoming.write_bytes(data)
        try:
            info = inspect_upload(incoming)
        except LibraryError as error:
            incoming.unlink(missing_ok=True)
            message = str(error).replace(str(incoming), filename).replace(incoming.name, filename)
            raise type(error)(f"{filename}: {message}" if not message.startswith(filename) else message) from None
        except BaseException:
            incoming.unlink(missing_ok=True)
            raise
        os.replace(incoming, self.uploads / f"{stem}{suffix}")
        self._enforce_quota(keep)
        self._song_listing = None  # the listing changed
        return upload_name(stem), info

    def _enforce_quota(self, keep: Optional[str]) -> None:
        files = sorted((p for p in self.uploads.iterdir() if p.is_file() and p.suffix in UPLOAD_SUFFIXES),
                       key=lambda p: p.stat().st_mtime)
        kept = self._upload_path(upload_stem(keep)) if keep and upload_stem(keep) is not None else None
        total = sum(p.stat().st_size for p in files)
        for path in list(files[:-1]):  # the newest (just accepted) always stays
            if len(files) <= MAX_UPLOADS and total <= MAX_UPLOADS_BYTES:
                break
            if path == kept:
                continue
            total -= path.stat().st_size
            path.unlink(missing_ok=True)
            files.remove(path)

    # Policies.

    def policies(self, song_name: str) -> List[PolicyEntry]:
        """Every policy that can play `song_name`. Listed from configs (never weights) and
        kept for LISTING_TTL_S, so pages polling the state do not re-read the disk each time."""
        now = time.monotonic()
        cached = self._listings.get(song_name)
        if cached is None or now - cached[0] > LISTING_TTL_S:
            cached = self._listings[song_name] = (now, self._policies(song_name))
        return cached[1]

    def _policies(self, song_name: str) -> List[PolicyEntry]:
        entries = [NO_POLICY, KINEMATIC]
        song_dir = self.shipped_dir / song_name
        if song_dir.is_dir():
            for d in sorted(song_dir.iterdir()):
                entry = self._entry(f"shipped:{d.name}", d, "shipped", f"{d.name} (shipped)")
                if entry:
                    entries.append(entry)
        if self.jobs_dir.is_dir():
            for run in sorted(self.jobs_dir.glob("*/run")):
                entry = self._entry(f"job:{run.parent.name}", run, "job", f"job {run.parent.name}")
                if entry and self._config_song(run) == self.checkpoint_song_name(song_name):
                    entries.append(entry)
        if self.extra_checkpoint is not None:
            entry = self._entry("cli", self.extra_checkpoint, "command line", f"{self.extra_checkpoint.name} (--checkpoint)")
            if entry and self._config_song(self.extra_checkpoint) == self.checkpoint_song_name(song_name):
                entries.append(entry)
        return entries

    @staticmethod
    def checkpoint_song_name(song_name: str) -> str:
        """The name a checkpoint records for a studio song (uploads train under their file stem)."""
        stem = upload_stem(song_name)
        return song_name if stem is None else stem

    def train_argument(self, song_name: str) -> str:
        """What `cantabile train --song` needs for a studio song."""
        if upload_stem(song_name) is not None:
            self.load_song(song_name)  # validates
            return str(self._upload_path(upload_stem(song_name)))
        return song_name

    @staticmethod
    def _config_song(path: Path) -> Optional[str]:
        try:
            return checkpoints.read_config(path)["song"]
        except checkpoints.CheckpointError:
            return None

    @staticmethod
    def _entry(pid: str, path: Path, source: str, label: str) -> Optional[PolicyEntry]:
        if not checkpoints.is_checkpoint(path):
            return None
        try:
            config = checkpoints.read_config(path)
        except checkpoints.CheckpointError:
            return None
        method = method_label(config)
        refingered = ", refingered for its hands" if checkpoints.rehearsed_fingering(config) == "refingered" else ""
        moved = checkpoints.fingers_moved(config)
        refingered += f", {moved} note{'s' * (moved != 1)} moved to other fingers" if moved else ""
        added = checkpoints.notes_added(config)
        refingered += f", {added} note{'s' * (added != 1)} the fingering left out played" if added else ""
        places = checkpoints.places_moved(config)
        refingered += f", {places} hand place{'s' * (places != 1)} moved" if places else ""
        retimed = checkpoints.strikes_retimed(config)
        refingered += f", {retimed} strike{'s' * (retimed != 1)} moved in time" if retimed else ""
        what = (f"the kinematic pianist, rehearsed{refingered} ({config['steps']:,} simulated steps)" if config.get("rehearsal")
                else f"{method}, {config['steps']:,} steps")
        return PolicyEntry(pid, f"{label}: {what}", method, int(config["steps"]), source, path)

    def policy(self, song_name: str, policy_id: str) -> PolicyEntry:
        entries = self._policies(song_name)  # fresh: a job's checkpoint may have just appeared
        for entry in entries:
            if entry.id == policy_id:
                return entry
        valid = ", ".join(e.id for e in entries)
        raise UnknownName(f"unknown policy {policy_id!r} for {song_name}; valid: {valid}")

    def default_policy(self, song_name: str) -> PolicyEntry:
        """A checkpoint given on the command line; else, by the Note F1 on the song at c = 1
        that `scripts/results.py` measured into the song's note_f1.json, the shipped policy
        that refines the kinematic pianist (a rehearsal, a residual) with the highest, or
        where none ships, the highest of the kinematic pianist and the shipped policies
        (`evaluation.default_policy`); else the kinematic pianist, which plays every song,
        uploads included, from the first second."""
        entries = self._policies(song_name)
        for e in entries:
            if e.id == "cli":
                return e
        scores = self.note_f1(song_name)
        listed = {e.id: e for e in entries if e.id in scores}
        pick = default_policy({k: scores[k] for k in listed}, {k: e.method for k, e in listed.items()})
        return listed[pick] if pick is not None else KINEMATIC

    def note_f1(self, song_name: str) -> Dict[str, float]:
        """The measured Note F1 per policy id for a song with shipped results ({} if none)."""
        path = self.shipped_dir / song_name / checkpoints.NOTE_F1_FILE
        if not path.is_file():
            return {}
        try:
            scores = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return {}
        return {k: float(v) for k, v in scores.items() if isinstance(v, (int, float))}

    def as_dicts(self, song_name: str) -> List[Dict]:
        return [e.to_dict() | {"path": None} for e in self.policies(song_name)]
