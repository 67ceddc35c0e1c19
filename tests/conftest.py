import json
import re
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# MUJOCO_GL: left to the package (cantabile_core/__init__.py picks EGL or OSMesa offscreen), as the product runs.
# The product runs its networks on one thread (trainer, eval, studio). Tests do the same:
# on a busy 2-core machine, OpenMP threads waiting on each other make a small network's
# thousands of kernels crawl (the point-mass test took over 20 minutes beside two runs).
torch.set_num_threads(1)


# The longest files first: with one worker per core (`make test-all`), a long file that
# starts last would run alone at the end. The Makefile passes --no-loadscope-reorder, or
# pytest-xdist would send the files with the most tests first instead (the sweep's few,
# long tests then ran alone for 20 minutes at the end).
FIRST = ("test_sweep.py", "test_studio_browser.py", "test_results.py", "test_train.py", "test_video_gym.py")


def pytest_collection_modifyitems(config, items):
    order = {name: i for i, name in enumerate(FIRST)}
    items.sort(key=lambda item: order.get(Path(str(item.fspath)).name, len(FIRST)))


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where tests leave files a person may want to look at (screenshots, renders)."""
    path = ROOT / "test-artifacts"
    path.mkdir(exist_ok=True)
    return path


def embedded() -> dict:
    """The numbers RESULTS.md embeds (written by scripts/results.py)."""
    text = (ROOT / "RESULTS.md").read_text()
    match = re.search(r"<!-- results-json\n(.*)\n-->", text, re.S)
    assert match, "RESULTS.md lost its embedded numbers; run python scripts/results.py"
    return json.loads(match.group(1))


def tiny_song(notes, name="tiny", fingering=True):
    """A Song from (pitch, start, end, velocity, finger) tuples."""
    from note_seq.protobuf import music_pb2
    from robopianist.music import midi_file

    from cantabile_core import songs

    seq = music_pb2.NoteSequence()
    for pitch, start, end, velocity, finger in notes:
        seq.notes.add(pitch=pitch, start_time=start, end_time=end, velocity=velocity, part=finger if fingering else 0)
    seq.total_time = max(n[2] for n in notes)
    return songs.Song(name, midi_file.MidiFile(seq=seq), "test")
