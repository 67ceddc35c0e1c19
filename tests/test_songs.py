"""Songs: the bundled three, user MIDI files, the Expressive selection of PIG."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cantabile_core import songs


def test_bundled_songs_load_with_fingering():
    for name in songs.BUNDLED:
        song = songs.load(name)
        info = song.info()
        assert info.notes > 0 and info.duration_s > 0 and song.has_fingering, name


def test_a_song_without_its_fingering_keeps_its_notes():
    song = songs.load("twinkle")
    hidden = song.without_fingering()
    assert song.has_fingering and not hidden.has_fingering
    assert [(n.pitch, n.start_time, n.velocity) for n in hidden.midi.seq.notes] == \
        [(n.pitch, n.start_time, n.velocity) for n in song.midi.seq.notes]
    assert song.has_fingering  # the original is untouched


def test_clair_de_lune_is_expressive_and_fingered():
    song = songs.load("clair_de_lune")
    info = song.info()
    assert info.velocity_std >= 10, "the Expressive subset needs std >= 10"
    assert info.duration_s > 30
    fingers = {n.part for n in song.midi.seq.notes}
    assert fingers & set(range(5)) and fingers & set(range(5, 10)), "both hands"
    assert any(cc.control_number == 64 for cc in song.midi.seq.control_changes), "sustain pedal"
    targets = songs.score_targets(songs.prepare(song))
    assert targets.onset_velocity.astype(bool).sum() == len(song.midi.seq.notes)


def test_dynamics_curve_hairpin_interpolates():
    curve = songs.dynamics_curve([{"at": 0, "mark": "p"}, {"at": 10, "mark": "f"}], [{"start": 2, "end": 10, "type": "cresc"}])
    assert curve(0) == 49 and curve(2) == 49 and curve(6) == pytest.approx((49 + 96) / 2) and curve(10) == 96


def test_expressive_selection_on_synthetic_sequences():
    assert songs.is_expressive([20, 40, 60, 80])  # std 22.4
    assert not songs.is_expressive([60, 62, 64, 61])  # too flat
    assert not songs.is_expressive([4, 40, 60, 80])  # a ghost note <= 4
    assert songs.is_expressive([5, 40, 60, 80])
    assert not songs.is_expressive([])


def test_pig_raw_directory_expressive_listing(tmp_path):
    def write(name, velocities):
        lines = ["//Version: PianoFingering_v170101"]
        for i, v in enumerate(velocities):
            lines.append(f"{i} {i * 0.5:.6f} {i * 0.5 + 0.4:.6f} C4 {v} 80 0 1")
        (tmp_path / f"{name}_fingering.txt").write_text("\n".join(lines) + "\n")

    write("001-1", [20, 40, 60, 80, 30])
    write("002-1", [60, 61, 62, 60, 61])
    write("003-1", [3, 40, 60, 80, 30])
    names = sorted(s.name for s in songs.expressive_songs(tmp_path))
    assert names == ["001"]
    out = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "songs", "--expressive", "--json", "--pig-dir", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    assert [s["name"] for s in json.loads(out.stdout)] == ["001"]


def test_songs_json_keys():
    out = subprocess.run([sys.executable, "-m", "cantabile_core.cli", "songs", "--json"], capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout)
    assert {r["name"] for r in rows} >= set(songs.BUNDLED)
    assert set(rows[0]) == {"name", "duration_s", "notes", "velocity_mean", "velocity_std", "has_fingering", "source"}


def test_score_onsets_are_rising_edges_on_the_control_grid():
    from conftest import tiny_song

    # a repeated note: the second onset needs a fresh press one step after a gap
    song = tiny_song([(60, 0.0, 0.1, 50, 1), (60, 0.1, 0.2, 90, 1), (64, 0.12, 0.3, 70, 2)])
    t = songs.score_targets(song.midi)
    key = 60 - 21
    onsets = np.flatnonzero(t.onset_velocity[:, key])
    assert onsets[0] == 0 and t.onset_velocity[0, key] == 50
    assert t.onset_velocity[onsets[1], key] == 90 and onsets[1] >= 2
    assert t.onset_velocity[2, 64 - 21] == 70  # 0.12 s -> step 2
