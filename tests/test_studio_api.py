"""The studio's API against a real studio (real simulation, real viser server): every bad input."""

import collections
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import shutil
import threading
import time
from pathlib import Path

import pretty_midi
import pytest
import httpx
import numpy as np
import uvicorn
from fastapi.testclient import TestClient

from cantabile_core import checkpoints, metrics, rollout, songs, video
from studio.jobs import JobError, JobManager
from studio.library import Library
from studio.server import Studio, create_app, free_port
from studio.session import MAX_SPEED, ROLL_WINDOW_STEPS, LiveSession

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio("twinkle", tmp_path_factory.mktemp("studio-data"))
    yield s
    s.close()


PORT = 8080
BASE = f"http://127.0.0.1:{PORT}"  # a Host the studio serves (studio/guard.py)


@pytest.fixture(scope="module")
def client(studio):
    return TestClient(create_app(studio, PORT), base_url=BASE)


def midi_bytes(notes=((60, 0.0, 0.5),)) -> bytes:
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for pitch, start, end in notes:
        inst.notes.append(pretty_midi.Note(velocity=70, pitch=pitch, start=start, end=end))
    pm.instruments.append(inst)
    buf = io.BytesIO()
    pm.write(buf)
    return buf.getvalue()


def test_state_and_roll(client, studio):
    time.sleep(1.0)
    state = client.get("/api/state").json()
    # Nobody has pressed Play yet: the performance waits at its first step for a viewer.
    assert state["waiting"] and state["step"] == 0 and not state["playing"]
    assert client.post("/api/control", json={"action": "play"}).json()["waiting"] is False
    assert state["song"] == "twinkle" and state["steps"] == 158
    # Twinkle's rehearsal ships (the score-driven pianist, its strikes corrected and three notes
    # moved to other fingers, no network); it refines the kinematic pianist, so it plays by
    # default (`evaluation.default_policy`), and the kinematic pianist is offered.
    assert state["policy"] == "shipped:kinematic_rehearsed" and state["has_policy"]
    offered = {p["id"]: p["label"] for p in studio.library.as_dicts("twinkle")}
    assert "kinematic" in offered and "3 notes moved to other fingers" in offered["shipped:kinematic_rehearsed"]
    # nocturne's rehearsal (plan 11) moved its hands' places for 20 chords over its three searches
    # (its config's `rehearsal.fingers`, the earlier searches' changes included)
    nocturne = {p["id"]: p["label"] for p in studio.library.as_dicts("nocturne")}["shipped:kinematic_rehearsed"]
    assert "refingered for its hands" in nocturne and "20 hand places moved" in nocturne
    roll = client.get("/api/roll").json()
    assert len(roll["notes"]) == 34 and all(n["target"] == n["written"] for n in roll["notes"])


def test_an_upload_plays_with_the_kinematic_pianist(tmp_path):
    own = Studio("twinkle", tmp_path)  # its own uploads folder, so the upload counts elsewhere hold
    client = TestClient(create_app(own, PORT), base_url=BASE)
    r = client.post("/api/upload", files={"file": ("scale.mid", midi_bytes([(60 + i, 0.4 * i, 0.4 * i + 0.3) for i in range(5)]), "audio/midi")})
    assert r.status_code == 200, r.text
    try:
        assert client.post("/api/select", json={"song": r.json()["song"]}).status_code == 200
        state = client.get("/api/state").json()
        assert state["policy"] == "kinematic" and "kinematic" in [p["id"] for p in state["policies"]]
    finally:
        own.close()


def test_a_rehearsal_job_on_an_upload_gives_a_policy_that_plays_it(tmp_path):
    """Upload a score, rehearse it from the page's job form, play the rehearsed pianist."""
    own = Studio("twinkle", tmp_path)
    client = TestClient(create_app(own, PORT), base_url=BASE)
    try:
        r = client.post("/api/upload", files={"file": ("scale.mid", midi_bytes([(60 + i, 0.4 * i, 0.4 * i + 0.3) for i in range(4)]), "audio/midi")})
        song = r.json()["song"]
        assert "rehearse" in client.get("/api/state").json()["methods"]
        for body, what in (({"base": "kinematic"}, "no base"), ({"intensity_randomization": True}, "no base"),
                           ({"iterations": 0}, "1..50"), ({"iterations": 51}, "1..50")):
            r = client.post("/api/jobs", json={"song": song, "method": "rehearse", **body})
            assert r.status_code == 422 and what in r.json()["error"], (body, r.json())
        r = client.post("/api/jobs", json={"song": "twinkle", "method": "e2e", "steps": 2000, "iterations": 3})
        assert r.status_code == 422 and "iterations are for a rehearsal" in r.json()["error"]
        job = client.post("/api/jobs", json={"song": song, "method": "rehearse", "iterations": 1}).json()
        wait_for(lambda: client.get(f"/api/jobs/{job['id']}").json()["status"] in ("done", "failed"), 180, "the rehearsal")
        done = client.get(f"/api/jobs/{job['id']}").json()
        assert done["status"] == "done", done
        assert len(done["curve"]) == 5 and all(row["eval/note_f1"] is not None for row in done["curve"])  # one per intensity
        assert "performance  0" in done["log_tail"]
        assert client.post("/api/select", json={"song": song, "policy": f"job:{job['id']}"}).status_code == 200
        state = client.get("/api/state").json()
        entry = next(p for p in state["policies"] if p["id"] == f"job:{job['id']}")
        assert state["policy"] == entry["id"] and "kinematic pianist, rehearsed" in entry["label"]
        assert not state.get("error")
    finally:
        own.close()


def test_unknown_song_and_policy_leave_the_performance_untouched(client):
    before = client.get("/api/state").json()
    r = client.post("/api/select", json={"song": "moonlight"})
    assert r.status_code == 404 and "unknown song 'moonlight'" in r.json()["error"] and "clair_de_lune" in r.json()["error"]
    r = client.post("/api/select", json={"policy": "shipped:../../etc"})
    assert r.status_code == 404 and "unknown policy" in r.json()["error"]
    after = client.get("/api/state").json()
    assert after["generation"] == before["generation"] and after["song"] == before["song"] and after["step"] >= before["step"]


def test_intensity_is_applied_at_the_next_control_step(client, studio):
    r = client.post("/api/intensity", json={"c": 3.0})
    assert r.status_code == 422 and "intensity must be within" in r.json()["error"]
    client.post("/api/control", json={"action": "restart"})  # the 8 s song may have ended during earlier tests
    client.post("/api/control", json={"action": "play"})
    r = client.post("/api/intensity", json={"c": 1.5})
    assert r.status_code == 200
    deadline = time.time() + 10
    while not studio.session.timing.intensity_applied and time.time() < deadline:
        time.sleep(0.05)
    applied = studio.session.timing.intensity_applied[-1]
    assert applied["c"] == 1.5 and applied["applied_step"] - applied["requested_step"] <= 1
    future = [n for n in client.get("/api/roll").json()["notes"] if n["step"] > studio.session.step]
    assert future and all(n["target"] == min(127, max(1, round(1.5 * n["written"]))) for n in future)


def test_control_validation(client):
    assert client.post("/api/control", json={"action": "dance"}).status_code == 422
    for speed in (7, 0, -1, None):  # 0 (unpaced) is for benchmarks, not the page
        r = client.post("/api/control", json={"action": "speed", "speed": speed})
        assert r.status_code == 422 and "speed must be one of 0.25, 0.5, 1.0, 1.5, 2.0, 4.0" in r.json()["error"]
    assert client.post("/api/control", json={"action": "speed", "speed": 2.0}).json()["speed"] == 2.0
    client.post("/api/control", json={"action": "speed", "speed": 1.0})


def test_uploads_are_checked(client, studio):
    r = client.post("/api/upload", files={"file": ("big.mid", b"MThd" + b"\0" * (5 * 2**20), "audio/midi")})
    assert r.status_code == 413 and "the limit is 2 MB" in r.json()["error"]
    assert "5.0 MB" in r.json()["error"] or "2.0 MB" in r.json()["error"]  # the size it read, not a made-up one
    r = client.post("/api/upload", files={"file": ("notes.txt", b"hello", "text/plain")})
    assert r.status_code == 400 and "not a MIDI file" in r.json()["error"]
    r = client.post("/api/upload", files={"file": ("empty.mid", b"", "audio/midi")})
    assert r.status_code == 400 and "empty" in r.json()["error"]
    r = client.post("/api/upload", files={"file": ("silent.mid", midi_bytes(()), "audio/midi")})
    assert r.status_code == 400 and "no notes" in r.json()["error"]
    r = client.post("/api/upload", files={"file": ("../../../evil name.mid", midi_bytes(), "audio/midi")})
    assert r.status_code == 200
    name = r.json()["song"]
    stored = list((studio.library.uploads).glob("*.mid"))
    assert len(stored) == 1 and stored[0].parent == studio.library.uploads and ".." not in stored[0].name
    assert name in client.get("/api/state").json()["songs"]
    assert not list(studio.library.uploads.parent.parent.glob("evil*"))


def test_no_request_path_reaches_the_filesystem(client):
    for path in ("/assets/../pyproject.toml", "/assets/%2e%2e%2fpyproject.toml", "/assets/..%2Fpyproject.toml",
                 "/api/audio/..%2F..%2Fetc%2Fpasswd", "/api/export/..%2Fconfig", "/api/jobs/..%2F..%2Fuploads"):
        r = client.get(path)
        assert r.status_code == 404, path
        assert "[project]" not in r.text and "root:" not in r.text
    assert client.get("/assets/app.js").status_code == 200


def test_exports_are_named_and_valid(client):
    r = client.get("/api/export/midi")
    assert r.status_code == 200 and r.content[:4] == b"MThd"
    assert 'filename="twinkle_shipped_kinematic_rehearsed_c' in r.headers["content-disposition"]  # the default policy
    r = client.get("/api/export/wav")
    assert r.status_code == 200 and r.content[:4] == b"RIFF"


def test_rendered_audio_is_seekable(client):
    number = client.post("/api/render").json()["render"]
    whole = client.get(f"/api/audio/performance.wav?render={number}")
    part = client.get(f"/api/audio/performance.wav?render={number}", headers={"Range": "bytes=100-199"})
    assert part.status_code == 206 and part.content == whole.content[100:200]
    assert client.get("/api/audio/performance.wav?render=999").status_code == 404


def test_job_input_is_validated(client):
    def job(**body):
        r = client.post("/api/jobs", json={"song": "twinkle", "method": "e2e", "steps": 2000, **body})
        assert set(r.json()) == {"error"}, r.json()  # one error shape, whatever the layer that refused
        return r

    assert job(method="ppo").status_code == 422
    for steps in (0, 1, 2, 5, 999, 11_000_001):
        r = job(steps=steps)
        assert r.status_code == 422 and "1,000..11,000,000" in r.json()["error"], steps
    for seed in (-1, 2**32, 2**63, 2**64, 10**30):
        r = job(seed=seed)
        assert r.status_code == 422 and "seed" in r.json()["error"], seed
    r = job(steps="many")
    assert r.status_code == 422 and "steps" in r.json()["error"]
    r = job(method="residual")
    assert r.status_code == 422 and "base" in r.json()["error"]
    r = job(method="residual", base="none")
    assert r.status_code == 422 and "cannot be a base" in r.json()["error"]
    r = job(song="moonlight")
    assert r.status_code == 404 and "unknown song" in r.json()["error"]
    r = client.post("/api/jobs", json={"method": "e2e", "steps": 2000})
    assert r.status_code == 422 and "song" in r.json()["error"]  # the form always names the song it trains
    for job_id in ("does-not-exist", "%2e%2e", "%2E%2E", "20261215-000000-abcd"):
        assert client.get(f"/api/jobs/{job_id}").status_code == 404, job_id
        assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 404, job_id


def test_job_ids_never_reach_a_path_they_could_not_name(tmp_path):
    """The router hands '..' through as a job id ('/api/jobs/%2e%2e'): the manager itself
    must refuse it, or `..` would name the jobs directory's parent."""
    jobs = JobManager(tmp_path / "data" / "jobs", max_running=1, poll_s=0.2)
    (tmp_path / "data" / "job.json").write_text('{"id": "..", "status": "running", "pid": null}')
    try:
        for job_id in ("..", ".", "../jobs", "x/../.."):
            with pytest.raises(JobError, match="no job"):
                jobs.get(job_id)
            with pytest.raises(JobError, match="no job"):
                jobs.cancel(job_id)
        assert json.loads((tmp_path / "data" / "job.json").read_text())["status"] == "running"  # untouched
    finally:
        jobs.close()


@pytest.mark.slow
def test_a_killed_or_stopped_job_shows_as_failed_and_survives_a_restart(tmp_path):
    jobs = JobManager(tmp_path / "jobs", max_running=1, poll_s=0.2)
    first = jobs.submit("twinkle", "e2e", 100_000, song_arg="twinkle")
    second = jobs.submit("twinkle", "e2e", 1000, song_arg="twinkle")
    assert jobs.get(first["id"])["status"] == "running" and jobs.get(second["id"])["status"] == "queued"
    pid = jobs.get(first["id"])["pid"]
    log = tmp_path / "jobs" / first["id"] / "train.log"
    deadline = time.time() + 120  # let the trainer start and write to its log (seconds under load, not a fixed 8)
    while not (log.exists() and log.read_text().strip()) and time.time() < deadline:
        time.sleep(0.2)
    assert log.read_text().strip(), "the trainer wrote nothing to its log in 120 s"
    os.killpg(pid, signal.SIGKILL)
    deadline = time.time() + 30
    while jobs.get(first["id"])["status"] == "running" and time.time() < deadline:
        time.sleep(0.2)
    failed = jobs.get(first["id"])
    assert failed["status"] == "failed" and "exited with code" in failed["error"] and failed["log_tail"]
    # the queue moves on
    deadline = time.time() + 10
    while jobs.get(second["id"])["status"] == "queued" and time.time() < deadline:
        time.sleep(0.2)
    assert jobs.get(second["id"])["status"] in ("running", "done")
    jobs.cancel(second["id"]) if jobs.get(second["id"])["status"] == "running" else None
    # SIGTERM from outside: the trainer saves and exits 0 short of its budget, which is not "done"
    third = jobs.submit("twinkle", "e2e", 100_000, song_arg="twinkle")
    metrics = tmp_path / "jobs" / third["id"] / "run" / "metrics.jsonl"
    deadline = time.time() + 120
    while not (metrics.exists() and metrics.read_text().strip()) and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(jobs.get(third["id"])["pid"], signal.SIGTERM)
    deadline = time.time() + 60
    while jobs.get(third["id"])["status"] == "running" and time.time() < deadline:
        time.sleep(0.2)
    stopped = jobs.get(third["id"])
    assert stopped["status"] == "failed" and stopped["returncode"] == 0, stopped
    assert "stopped before its 100,000 steps" in stopped["error"] and "SIGTERM" in stopped["log_tail"]
    jobs.close()
    again = JobManager(tmp_path / "jobs")
    assert {j["id"] for j in again.list()} == {first["id"], second["id"], third["id"]}
    again.close()


def test_studio_command_rejects_bad_input(tmp_path):
    r = subprocess.run([sys.executable, "-m", "studio.server", "--song", "moonlight", "--data-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "unknown song 'moonlight'" in r.stderr and "nocturne" in r.stderr
    r = subprocess.run([sys.executable, "-m", "studio.server", "--song", "twinkle", "--checkpoint", str(tmp_path / "nope"),
                        "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "no checkpoint" in r.stderr


def test_musicxml_upload(client):
    import sys

    sys.path.insert(0, str(ROOT / "tests"))
    from test_musicxml_fingering import ATTRS, TEMPO, note, score

    xml = score([ATTRS + TEMPO + note("C", 5) + note("E", 5) + note("G", 5) + note("C", 6)]).encode()
    r = client.post("/api/upload", files={"file": ("etude.musicxml", xml, "application/xml")})
    assert r.status_code == 200, r.text
    assert r.json()["info"]["notes"] == 4 and r.json()["song"].startswith("upload:etude")
    bad = score([ATTRS + note("C", 9)]).encode()
    r = client.post("/api/upload", files={"file": ("high.musicxml", bad, "application/xml")})
    assert r.status_code == 400 and "transpose it by -12 semitones" in r.json()["error"]


def test_a_jobs_learner_leaves_the_live_performance_a_core(tmp_path, monkeypatch):
    """The studio plays on one core while jobs train: each job's learner gets its share of
    the other cores (at least one thread), passed to `cantabile train --threads`."""
    for cores, max_running, threads in ((2, 1, 1), (8, 1, 7), (8, 2, 3), (1, 1, 1)):
        monkeypatch.setattr(os, "cpu_count", lambda: cores)
        jobs = JobManager(tmp_path / f"jobs-{cores}-{max_running}", max_running=max_running)
        try:
            cmd = jobs._command({"song_arg": "twinkle", "method": "e2e", "steps": 100, "seed": 0,
                                 "intensity_randomization": False, "base": None, "id": "x"})
            assert cmd[cmd.index("--threads") + 1] == str(threads)
        finally:
            jobs.close()


def test_foreign_hosts_and_cross_site_changes_are_refused(studio):
    """DNS rebinding (a foreign Host) and cross-site writes (a foreign Origin or Referer,
    multipart and body-less POSTs included) are refused; the studio's own page and
    non-browser clients (no Origin) pass."""
    client = TestClient(create_app(studio, PORT), base_url=BASE)
    for host in ("evil.example.com", f"evil.example.com:{PORT}", "127.0.0.1:9999", f"localhost.evil.com:{PORT}", ""):
        r = client.get("/api/state", headers={"Host": host})
        assert r.status_code == 400 and "is not served here" in r.json()["error"], host
    upload = {"file": ("x.mid", midi_bytes(), "audio/midi")}
    for headers in ({"Origin": "http://evil.example.com"}, {"Origin": "null"}, {"Origin": "http://127.0.0.1:9999"},
                    {"Referer": "http://evil.example.com/attack.html"}, {"Sec-Fetch-Site": "cross-site"}):
        assert client.post("/api/control", json={"action": "pause"}, headers=headers).status_code == 403, headers
        assert client.post("/api/render", headers=headers).status_code == 403, headers
        r = client.post("/api/upload", files=upload, headers=headers)
        assert r.status_code == 403 and "only from its own page" in r.json()["error"], headers
        assert client.post("/api/jobs/20261215-000000-abcd/cancel", headers=headers).status_code == 403
    assert not any(p.suffix == ".mid" for p in studio.library.uploads.iterdir() if p.name.startswith("x-"))
    for headers in ({"Origin": BASE}, {"Origin": f"http://localhost:{PORT}"}, {"Referer": BASE + "/"}, {},
                    {"Sec-Fetch-Site": "same-origin", "Origin": BASE}):
        assert client.post("/api/control", json={"action": "play"}, headers=headers).status_code == 200, headers
    named = TestClient(create_app(studio, PORT, ["studio.lan"]), base_url=f"http://studio.lan:{PORT}")
    assert named.get("/api/state").status_code == 200  # --allow-host studio.lan


def test_uploads_are_capped_and_kept_under_a_quota(tmp_path, monkeypatch):
    from studio import library as library_module

    lib = library_module.Library(tmp_path)
    dense = midi_bytes([(40 + i % 40, 0.01 * i, 0.01 * i + 0.05) for i in range(20_001)])
    with pytest.raises(library_module.TooLarge, match="20,001 notes; the limit is 20,000"):
        lib.store_upload("dense.mid", dense)
    assert not list(lib.uploads.glob("*.mid")) and not list(lib.incoming.iterdir())  # nothing half-stored
    monkeypatch.setattr(library_module, "MAX_UPLOADS", 2)
    names = [lib.store_upload(f"song{i}.mid", midi_bytes([(60 + i, 0.0, 0.5)]))[0] for i in range(2)]
    time.sleep(0.05)
    third, info = lib.store_upload("song2.mid", midi_bytes([(64, 0.0, 0.5)]), keep=names[0])
    assert info["notes"] == 1
    # over the quota: the oldest that is not playing goes
    assert set(lib.song_names()) - set(library_module.songs.BUNDLED) == {names[0], third}


def test_a_launch_token_keeps_other_local_clients_out(studio):
    """With a token (what `cantabile-studio` always makes), a client without it gets 401,
    the page without it says where the address is; the printed URL sets a SameSite=Strict
    cookie that every later request of the page carries."""
    client = TestClient(create_app(studio, PORT, token="s3cret-token"), base_url=BASE)
    r = client.get("/api/state")
    assert r.status_code == 401 and "X-Cantabile-Token" in r.json()["error"]
    assert client.get("/api/state", headers={"X-Cantabile-Token": "wrong"}).status_code == 401
    assert client.post("/api/control", json={"action": "play"}).status_code == 401
    r = client.get("/")
    assert r.status_code == 401 and "?token=" in r.text
    assert client.get("/api/state?token=s3cret-token").status_code == 401  # only the page takes it from the URL
    assert client.get("/api/state", headers={"X-Cantabile-Token": "s3cret-token"}).status_code == 200
    r = client.get("/?token=s3cret-token")
    assert r.status_code == 200 and "Cantabile Studio" in r.text
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    assert client.get("/api/state").status_code == 200  # the cookie, as the browser sends it
    assert client.post("/api/control", json={"action": "play"}).status_code == 200


def test_video_export_input_is_checked(client):
    r = client.post("/api/video", json={"fps": 7})
    assert r.status_code == 422 and "fps must be one of 5, 10, 20" in r.json()["error"]
    assert client.get("/api/video/file").status_code == 404
    assert client.get("/api/video").json()["status"] in ("idle", "running", "done", "failed")


def test_the_live_performance_shows_every_strike_the_rollout_records():
    # The kinematic pianist (plans 7 and 8) plays the nocturne at c = 1.5 striking a key twice
    # within a control step four times (bounces, e.g. key 58 at step 343): the studio's roll
    # lists both strikes, as the performance (and so the MIDI export) does.
    song = songs.load("nocturne")
    pianist = Library(Path(tempfile.mkdtemp()), None).policy("nocturne", "kinematic")
    env, play = rollout.build_policy(pianist.rollout_source, song, 1.5)
    recorded = [(step, key, velocity) for step, key, velocity, _ in rollout.rollout(env, play).performance.onsets]
    assert max(collections.Counter((s, k) for s, k, _ in recorded).values()) > 1  # the case under test
    session = LiveSession(song, pianist, None, playing=False)
    try:
        session.set_intensity(1.5)
        session.restart()
        session.set_playing(False)  # the rest is stepped here (a step the loop took is recorded the same)
        while not session.finished:
            session.advance()
        assert [(o.step, o.key, o.velocity) for o in session.onsets] == recorded
        # The running Note F1, kept a frame at a time, is the metric over the whole episode.
        steps = len(session.key_states)
        assert session.totals()["note_f1"] == metrics.frame_f1(session.env.task.targets.active[:steps],
                                                               np.array(session.key_states))
    finally:
        session.close()


def test_the_stream_pushes_state_and_every_onset_once(studio):
    # A real server (uvicorn), as the page's EventSource reads it: state as it changes and
    # the roll as increments that, put together, are exactly the session's onsets.
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(studio, port), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 30, "uvicorn to start")
    try:
        studio.session.restart()
        events = collections.defaultdict(list)
        with httpx.stream("GET", f"http://127.0.0.1:{port}/api/stream", timeout=30) as response:
            assert response.headers["content-type"].startswith("text/event-stream")
            name = None
            for line in response.iter_lines():
                if line.startswith("event: "):
                    name = line[len("event: "):]
                elif line.startswith("data: "):
                    events[name].append(json.loads(line[len("data: "):]))
                if len(events["state"]) >= 25:
                    break
        assert events["catalog"][0]["songs"] and events["catalog"][0]["policies"]
        steps = [s["step"] for s in events["state"]]
        assert steps == sorted(steps) and steps[-1] > steps[0]  # playing, pushed as it goes
        assert "note_f1" in events["state"][-1]["totals"]
        rolls = [r for r in events["roll"] if r["generation"] == studio.session.generation]
        assert rolls[0]["notes"] and rolls[0]["since"] == 0
        onsets = []
        for r in rolls:
            assert r["since"] == len(onsets)  # each increment starts where the last ended
            onsets += r["onsets"]
        assert onsets and onsets == studio.session.onsets_since(0)[:len(onsets)]
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def wait_for(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


def test_the_camera_frames_the_keys_the_song_plays(studio):
    # Twinkle keeps to an octave and a half: the view closes in on it, every key it plays
    # inside the frame, instead of showing all 88 keys with the hands small in the middle.
    physics, piano = studio.session.env.physics, studio.session.env.task.piano
    played = np.flatnonzero(studio.session.env.task.targets.active.any(axis=0))
    y = physics.data.geom_xpos[[physics.bind(piano.keys[k].geom[0]).element_id for k in played], 1]
    camera = studio.viser.initial_camera
    framing = video.framing(y)
    assert np.allclose(camera.look_at, framing.lookat) and np.allclose(camera.position, framing.position())
    assert framing.distance < 0.6 * video.OVERVIEW.distance
    half_width = video.KEYBOARD_HALF_WIDTH * framing.distance / video.OVERVIEW.distance
    assert framing.lookat[1] - half_width < y.min() and y.max() < framing.lookat[1] + half_width
    assert np.isclose(video.framing(np.linspace(-0.6, 0.6, 88)).distance, video.OVERVIEW.distance)  # a full keyboard


def test_listing_policies_reads_no_weights(tmp_path, monkeypatch):
    # Nocturne ships five checkpoints: the state a page reads lists them all from their
    # configs, and their weights are read only when one is chosen to play.
    read = []
    real = checkpoints.load_file
    monkeypatch.setattr(checkpoints, "load_file", lambda path, *a, **k: read.append(path) or real(path, *a, **k))
    studio = Studio("nocturne", tmp_path)
    try:
        # the default policy's weights, once (nocturne's rehearsal: its corrections); none where it is the kinematic pianist
        assert len(read) == (studio.session.policy_entry.path is not None), f"the start read {read}"
        read.clear()
        client = TestClient(create_app(studio, PORT), base_url=BASE)
        policies = client.get("/api/state").json()["policies"]
        assert sum(p["source"] == "shipped" for p in policies) >= 5
        assert read == [], f"/api/state read weights: {read}"
        shipped = next(p["id"] for p in policies if p["source"] == "shipped")
        assert client.post("/api/select", json={"policy": shipped}).status_code == 200
        assert len(read) == 1  # chosen: its weights, once
    finally:
        studio.close()


def test_a_long_songs_roll_is_sent_a_window_at_a_time(tmp_path):
    # 100 s of notes: the page is sent the minute around the playhead, and new notes only
    # when the window moves on (or c changes), not the whole song on every change.
    studio = Studio("twinkle", tmp_path)
    try:
        client = TestClient(create_app(studio, PORT), base_url=BASE)
        notes = [(60 + (i % 12), 0.5 * i, 0.5 * i + 0.4) for i in range(200)]
        song = client.post("/api/upload", files={"file": ("long.mid", midi_bytes(notes), "audio/midi")}).json()["song"]
        assert client.post("/api/select", json={"song": song}).status_code == 200
        first = client.get("/api/roll").json()
        start, end = first["window"]
        assert (start, end) == (0, ROLL_WINDOW_STEPS) and first["steps"] > 1.5 * ROLL_WINDOW_STEPS
        assert first["notes"] and all(n["step"] < end for n in first["notes"])
        assert len(first["notes"]) < 0.7 * len(notes)
        again = client.get("/api/roll", params={"window": start, "notes_version": first["notes_version"],
                                                "generation": first["generation"]}).json()
        assert again["notes"] is None  # nothing changed: nothing re-sent
        studio.session.set_speed(MAX_SPEED)
        client.post("/api/control", json={"action": "play"})
        wait_for(lambda: studio.session.step >= ROLL_WINDOW_STEPS // 2 + 5, 120, "the playhead to pass half a window")
        moved = client.get("/api/roll", params={"window": start, "notes_version": first["notes_version"],
                                                "generation": first["generation"]}).json()
        new_start, new_end = moved["window"]
        assert new_start > start and new_start <= moved["step"] < new_end
        assert moved["notes"] and all(n["end"] > new_start and n["step"] < new_end for n in moved["notes"])
    finally:
        studio.close()


def test_the_default_policy_is_the_one_with_the_highest_measured_note_f1(tmp_path):
    library = Library(tmp_path, None)
    refined = ("kinematic_rehearsed", "residual_kinematic", "residual_rehearsed")
    for song in ("nocturne", "clair_de_lune", "twinkle"):  # scripts/results.py measured these into note_f1.json
        scores = library.note_f1(song)
        assert "kinematic" in set(scores) and any(k.startswith("shipped:kinematic_rehearsed") for k in scores), song
        methods = {e.id: e.method for e in library.policies(song)}
        best = max((k for k in scores if methods[k] in refined), key=scores.get)  # of those refining the pianist
        assert library.default_policy(song).id == best, song
    # twinkle's plan-8 rehearsal plays by default, though the plain pianist on plan 13 scores
    # as high on Note F1 (0.914 against 0.913): it plays the dynamics it was rehearsed for
    scores = library.note_f1("twinkle")
    assert scores["kinematic"] >= scores["shipped:kinematic_rehearsed"] - 0.005
    # where nothing refining the pianist ships, the highest of all, the plain pianist among them
    only_e2e = tmp_path / "e2e-shipped" / "nocturne"
    shutil.copytree(ROOT / "checkpoints" / "nocturne" / "e2e", only_e2e / "e2e")
    (only_e2e / "note_f1.json").write_text(json.dumps({"kinematic": 0.6, "shipped:e2e": 0.3}))
    assert Library(tmp_path, None, shipped_dir=tmp_path / "e2e-shipped").default_policy("nocturne").id == "kinematic"
    (only_e2e / "note_f1.json").write_text(json.dumps({"kinematic": 0.6, "shipped:e2e": 0.7}))
    assert Library(tmp_path, None, shipped_dir=tmp_path / "e2e-shipped").default_policy("nocturne").id == "shipped:e2e"
    nothing = Library(tmp_path, None, shipped_dir=tmp_path / "nothing-shipped")
    assert nothing.default_policy("twinkle").id == "kinematic"  # a song with no shipped checkpoints
    shipped = tmp_path / "shipped" / "nocturne"
    shipped.mkdir(parents=True)
    (shipped / "note_f1.json").write_text("not json")
    assert Library(tmp_path, None, shipped_dir=tmp_path / "shipped").default_policy("nocturne").id == "kinematic"
