"""What the studio can play: songs (bundled and uploaded) and policies (shipped and trained).

Requests name songs and policies by id; ids resolve only through these listings, so no
path from a request reaches the filesystem. Uploaded files are stored under the
studio's data directory with names the studio chooses.
"""

import re
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional

from cantabile_core import checkpoints, songs

REPO_ROOT = Path(__file__).resolve().parents[1]
SHIPPED_DIR = REPO_ROOT / "checkpoints"
UPLOAD_SUFFIXES = (".mid", ".musicxml", ".mxl")
MAX_UPLOAD_BYTES = 2 * 2**20  # a long piano MIDI is ~100 kB; 2 MB leaves room and stops abuse
_SAFE = re.compile(r"[^A-Za-z0-9_-]+")


class LibraryError(ValueError):
    """A request for a song or policy that does not exist or is not valid."""


@dataclass(frozen=True)
class PolicyEntry:
    id: str
    label: str
    method: str
    steps: int
    source: str  # shipped | job | command line | none
    path: Optional[Path]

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
        self.uploads.mkdir(parents=True, exist_ok=True)
        self.jobs_dir = self.data_dir / "jobs"
        self.shipped_dir = shipped_dir
        self.extra_checkpoint = extra_checkpoint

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
        uploaded = sorted(f"upload:{p.stem}" for p in self.uploads.iterdir() if p.suffix in UPLOAD_SUFFIXES)
        return list(songs.BUNDLED) + uploaded

    def load_song(self, name: str) -> songs.Song:
        if name in songs.BUNDLED:
            return songs.load(name)
        if name.startswith("upload:"):
            path = self._upload_path(name[len("upload:") :])
            if path is not None:
                song = songs.load(str(path))
                return songs.Song(name, song.midi, f"uploaded {path.suffix[1:]} ({path.stem})")
        raise LibraryError(f"unknown song {name!r}; known songs: {', '.join(self.song_names())}")

    def store_upload(self, filename: str, data: bytes) -> str:
        """Validates and stores an uploaded MIDI or MusicXML file; returns its song name."""
        if len(data) > MAX_UPLOAD_BYTES:
            raise LibraryError(f"file is {len(data)} bytes; the limit is {MAX_UPLOAD_BYTES} bytes")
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
        path = self.uploads / f"{stem}{suffix}"
        path.write_bytes(data)
        try:
            songs.load(str(path))
        except Exception as error:  # SongError, or whatever a reader raised on a file it could not make sense of
            path.unlink()
            message = str(error) if isinstance(error, songs.SongError) else f"{path.name} could not be read: {error}"
            raise LibraryError(message.replace(str(path), filename).replace(path.name, filename)) from None
        return f"upload:{stem}"

    # Policies.

    def policies(self, song_name: str) -> List[PolicyEntry]:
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
        return song_name.split(":", 1)[-1]

    def train_argument(self, song_name: str) -> str:
        """What `cantabile train --song` needs for a studio song."""
        if song_name.startswith("upload:"):
            self.load_song(song_name)  # validates
            return str(self._upload_path(song_name[len("upload:") :]))
        return song_name

    @staticmethod
    def _config_song(path: Path) -> Optional[str]:
        try:
            return checkpoints.load_checkpoint(path).config["song"]
        except checkpoints.CheckpointError:
            return None

    @staticmethod
    def _entry(pid: str, path: Path, source: str, label: str) -> Optional[PolicyEntry]:
        if not checkpoints.is_checkpoint(path):
            return None
        try:
            config = checkpoints.load_checkpoint(path).config
        except checkpoints.CheckpointError:
            return None
        from cantabile_core.evaluation import method_label

        method = method_label(config)
        return PolicyEntry(pid, f"{label}: {method}, {config['steps']:,} steps", method, int(config["steps"]), source, path)

    def policy(self, song_name: str, policy_id: str) -> PolicyEntry:
        for entry in self.policies(song_name):
            if entry.id == policy_id:
                return entry
        valid = ", ".join(e.id for e in self.policies(song_name))
        raise LibraryError(f"unknown policy {policy_id!r} for {song_name}; valid: {valid}")

    def default_policy(self, song_name: str) -> PolicyEntry:
        """A checkpoint given on the command line; else the shipped residual on the
        kinematic base where one ships; else the kinematic pianist, which plays every song
        better than the policies trained from scratch that ship (RESULTS.md)."""
        entries = self.policies(song_name)
        for preferred in ("cli", "shipped:residual_kinematic"):
            for e in entries:
                if e.id == preferred:
                    return e
        return KINEMATIC

    def as_dicts(self, song_name: str) -> List[Dict]:
        return [e.to_dict() | {"path": None} for e in self.policies(song_name)]
