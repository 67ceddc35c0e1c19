"""The studio's real page in headless Chromium: the 3D scene, the intensity slider, audio,
exports, a training job and two tabs, against a `cantabile-studio` subprocess.

Uses the system Chromium (/usr/bin/chromium) through the `playwright` package; skipped
when either is missing. One studio and one browser serve the whole module, so each test
first puts the shared live session into the state it needs (speed, intensity, restart).
Screenshots and downloads go to test-artifacts/.
"""

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import wave
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow]  # see pyproject.toml: `make test` leaves these out

sync_api = pytest.importorskip("playwright.sync_api")

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic", "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader", "--autoplay-policy=no-user-gesture-required",
]
SONG = "clair_de_lune"
DT = 0.05  # control timestep (s)

if not os.path.exists(CHROMIUM):
    pytest.skip(f"no system Chromium at {CHROMIUM}", allow_module_level=True)


def commanded(written: int, c: float) -> int:
    """clip(round(c * written), 1, 127): the commanded target the page must show."""
    return int(min(max(round(c * written), 1), 127))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout: float, interval: float = 0.25, what: str = "condition"):
    """Polls predicate() until it returns something truthy; returns that value."""
    deadline = time.monotonic() + timeout
    last_error = None
    while True:
        try:
            value = predicate()
            if value:
                return value
        except Exception as error:  # noqa: BLE001 - report the last failure on timeout
            last_error = error
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}" +
                                 (f" (last error: {last_error!r})" if last_error else ""))
        time.sleep(interval)


# --- The studio ----------------------------------------------------------------------


class StudioProcess:
    def __init__(self, proc: subprocess.Popen, url: str, output: list):
        """`url` is what the studio printed: its address and its per-launch token."""
        self.proc = proc
        self.page_url = url
        self.url = url.split("?", 1)[0].rstrip("/")
        self.token = url.split("?token=", 1)[1]
        self.output = output

    def api(self, path: str, json_body=None, timeout: float = 60):
        data = None if json_body is None else json.dumps(json_body).encode()
        headers = {"X-Cantabile-Token": self.token}
        if data is not None:
            headers["Content-Type"] = "application/json"
        request = urllib.request.Request(self.url + path, data=data, method="POST" if data is not None else "GET",
                                         headers=headers)
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return json.loads(response.read())


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("studio-data")
    port = free_port()
    script = Path(sys.executable).parent / "cantabile-studio"
    command = [str(script)] if script.exists() else [sys.executable, "-m", "studio.server"]
    command += ["--song", SONG, "--port", str(port), "--data-dir", str(data_dir)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    output, ready = [], threading.Event()
    found = {}

    def reader():
        for line in proc.stdout:
            output.append(line)
            match = re.search(r"Cantabile Studio: open (http://\S+)", line)
            if match and not ready.is_set():
                found["url"] = match.group(1)
                ready.set()

    threading.Thread(target=reader, daemon=True).start()
    deadline = time.monotonic() + 150
    while not ready.wait(0.5):
        if proc.poll() is not None or time.monotonic() > deadline:
            _stop(proc)
            pytest.fail(f"cantabile-studio did not come up (rc={proc.poll()}):\n{''.join(output[-60:])}")
    assert re.fullmatch(rf"http://127\.0\.0\.1:{port}/\?token=[\w-]{{20,}}", found["url"]), found["url"]
    server = StudioProcess(proc, found["url"], output)
    # The line is printed just before uvicorn binds the port: wait until it answers.
    try:
        wait_until(lambda: server.api("/api/state", timeout=5), 60, interval=0.2, what="the studio to answer")
    except AssertionError:
        _stop(proc)
        raise
    try:
        yield server
    finally:
        # Trainers run in their own sessions and outlive the studio: cancel them first, and
        # kill any that a failed cancel left behind (checking the pid is still our trainer).
        leftover = []
        try:
            for job in server.api("/api/jobs", timeout=10)["jobs"]:
                if job["status"] in ("queued", "running"):
                    leftover.append(job.get("pid"))
                    server.api(f"/api/jobs/{job['id']}/cancel", {}, timeout=30)
        except Exception:  # noqa: BLE001 - best effort; see below
            pass
        _stop(proc)
        for pid in filter(None, leftover):
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if b"cantabile_core.cli train" in cmdline and str(data_dir).encode() in cmdline:
                os.killpg(pid, signal.SIGKILL)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass


# --- The browser ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    with tempfile.TemporaryDirectory(prefix="cantabile-chromium-") as profile:
        with sync_api.sync_playwright() as p:
            context = p.chromium.launch_persistent_context(
                profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True,
                viewport={"width": 1280, "height": 1000}, accept_downloads=True)
            context.set_default_timeout(60_000)  # actions wait for frames, about 1 a second in software WebGL
            try:
                yield context
            finally:
                context.close()


def open_page(browser, studio):
    page = browser.new_page()
    page.errors = []
    page.on("pageerror", lambda error: page.errors.append(str(error)))
    page.goto(studio.page_url)
    page.wait_for_function("view.state !== null && view.notes.length > 0", timeout=30_000)
    return page


@pytest.fixture(scope="module")
def page(browser, studio):
    page = open_page(browser, studio)
    yield page
    page.close()


# --- Page helpers ----------------------------------------------------------------------


def set_slider(page, c: float) -> None:
    """Moves the intensity slider as a user would: a new value, then input and change events."""
    page.eval_on_selector("#intensity", """(el, v) => {
        el.value = String(v);
        el.dispatchEvent(new Event("input", { bubbles: true }));
        el.dispatchEvent(new Event("change", { bubbles: true }));
    }""", c)


def set_intensity(page, studio, c: float) -> None:
    set_slider(page, c)
    wait_until(lambda: abs(studio.api("/api/state")["intensity"] - c) < 1e-9, 30, what=f"the studio to take c={c}")
    wait_until(lambda: page.inner_text("#intensity-value") == f"{c:.2f}", 30, what=f"#intensity-value to read {c:.2f}")


def set_speed(page, studio, speed: float) -> None:
    page.select_option("#speed", str(speed) if speed != int(speed) else str(int(speed)))
    wait_until(lambda: studio.api("/api/state")["speed"] == speed, 30, what=f"speed {speed}")


def progress_step(page) -> int:
    match = re.match(r"step (\d+) / (\d+)", page.inner_text("#progress"))
    assert match, page.inner_text("#progress")
    return int(match.group(1))


def restart(page, studio) -> int:
    """Presses Restart; returns the new generation once the page has picked it up."""
    before = studio.api("/api/state")["generation"]
    page.click("#restart")
    generation = wait_until(lambda: (g := studio.api("/api/state")["generation"]) > before and g, 30, what="a restart")
    wait_until(lambda: page.evaluate("view.generation") == generation, 30, what="the page to see the restart")
    return generation


def pause(page, studio) -> None:
    page.click("#pause")
    wait_until(lambda: not studio.api("/api/state")["playing"], 30, what="pause")


def download(page, selector: str, path):
    """Clicks a download link or button as a user would; saves the file to `path` and
    returns the download (its suggested filename is what the browser would name it)."""
    with page.expect_download(timeout=90_000) as info:
        page.click(selector)
    info.value.save_as(path)
    return info.value


def save_screenshot(page, path) -> None:
    """A full-page screenshot for the test artifacts, of the tab brought to the front first.

    A screenshot waits for the tab's next compositor frame, and headless Chromium draws the
    viser scene in software: about one frame a second while the hands move on a 2-core
    machine, so a full-page capture took 6 to 26 s here (53 s once) and over 30 s in CI.
    """
    t0 = time.monotonic()
    page.bring_to_front()
    page.screenshot(path=str(path), full_page=True, timeout=120_000)
    print(f"screenshot {Path(path).name}: {time.monotonic() - t0:.1f} s")


def image_stats(image):
    """(pixel std, distinct colours, solid dark pixels) of an image.

    Solid dark pixels: darker than 90 after a 3x3 erosion, below the top tenth (the far
    edge of the ground plane). The grid lines are thin and never that dark; the piano's
    keys and the hands are: so an empty or grid-only scene has none.
    """
    from PIL import ImageFilter

    rgb = image.convert("RGB")
    pixels = np.asarray(rgb)
    colours = len(np.unique(pixels.reshape(-1, 3), axis=0))
    eroded = np.asarray(rgb.convert("L").filter(ImageFilter.MaxFilter(3)))
    solid_dark = int((eroded[rgb.height // 10:] < 90).sum())
    return float(pixels.std()), colours, solid_dark


def _rgb(png: bytes):
    from PIL import Image

    return Image.open(io.BytesIO(png)).convert("RGB")


def viewer_frame(page):
    frame = page.locator("#viewer").element_handle().content_frame()
    assert frame is not None, "the viewer iframe has no frame"
    frame.locator("canvas").first.wait_for(state="attached", timeout=60_000)
    return frame


def scene_pixels(frame):
    """What the viser 3D canvas (the largest canvas in the iframe) last drew, overlays excluded.

    viser creates its WebGL context with preserveDrawingBuffer, so toDataURL returns the frame.
    """
    import base64

    url = frame.evaluate("""() => {
        const cs = [...document.querySelectorAll("canvas")].filter((c) => c.width * c.height > 0);
        if (!cs.length) return null;
        const c = cs.reduce((a, b) => (a.width * a.height >= b.width * b.height ? a : b));
        return c.toDataURL("image/png");
    }""")
    assert url and url.startswith("data:image/png;base64,"), "no drawable canvas in the viewer"
    return _rgb(base64.b64decode(url.split(",", 1)[1]))


# --- Tests ---------------------------------------------------------------------------


def test_the_performance_waits_for_its_first_viewer(browser, studio):
    """Opened late, the page still sees the song from step 0: the studio waits for a page,
    and the page presses Play once its 3D view has loaded."""
    time.sleep(3)
    state = studio.api("/api/state")
    assert state["step"] == 0 and state["waiting"] and not state["playing"], state
    late = open_page(browser, studio)
    try:
        assert late.evaluate("view.firstStep") == 0
        wait_until(lambda: studio.api("/api/state")["step"] > 0, 90, what="the page to start the performance")
        assert not studio.api("/api/state")["waiting"]
    finally:
        late.close()


def test_a_page_on_another_origin_cannot_change_the_studio(browser, studio):
    """A page served from another local port (what a malicious site reached through the
    user's browser amounts to) tries a cross-site upload, a job start and a cancel; all are
    refused, and nothing is stored or started."""
    import http.server

    attack = f"""<!doctype html><html><body><script>
    window.results = {{}};
    async function run() {{
      const form = new FormData();
      form.append("file", new Blob([new Uint8Array([77,84,104,100,0,0,0,6,0,1,0,1,1,224,77,84,114,107,0,0,0,4,0,255,47,0])]), "x.mid");
      for (const [name, init] of [
        ["upload", {{ method: "POST", mode: "no-cors", body: form }}],
        ["job", {{ method: "POST", mode: "no-cors", headers: {{ "Content-Type": "text/plain" }},
                 body: JSON.stringify({{ song: "{SONG}", method: "e2e", steps: 2000 }}) }}],
        ["render", {{ method: "POST", mode: "no-cors" }}],
      ]) {{
        const path = {{ upload: "/api/upload", job: "/api/jobs", render: "/api/render" }}[name];
        try {{ await fetch("{studio.url}" + path, init); window.results[name] = "sent"; }}
        catch (e) {{ window.results[name] = String(e); }}
      }}
      window.done = true;
    }}
    run();
    </script></body></html>""".encode()

    class Attacker(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(attack)

        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Attacker)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    before_songs = set(studio.api("/api/state")["songs"])
    before_jobs = {j["id"] for j in studio.api("/api/jobs")["jobs"]}
    evil = browser.new_page()
    try:
        evil.goto(f"http://127.0.0.1:{server.server_address[1]}/")
        evil.wait_for_function("window.done === true", timeout=60_000)
        time.sleep(1)
        assert set(studio.api("/api/state")["songs"]) == before_songs
        assert {j["id"] for j in studio.api("/api/jobs")["jobs"]} == before_jobs
    finally:
        evil.close()
        server.shutdown()


def test_page_loads_and_scene_draws(page, studio, artifacts_dir):
    assert page.title() == "Cantabile Studio"
    assert "Cantabile" in page.inner_text("h1")
    state = studio.api("/api/state")
    assert page.get_attribute("#viewer", "src") == f"http://127.0.0.1:{state['viser_port']}/"
    assert page.input_value("#song") == SONG

    t0 = time.monotonic()
    frame = wait_until(lambda: viewer_frame(page), 60, interval=1, what="the viser canvas")
    print(f"viser canvas after {time.monotonic() - t0:.1f} s")

    def drawn():
        image = scene_pixels(frame)
        std, colours, solid = image_stats(image)
        return (std > 15 and colours > 200 and solid > 500) and (image, std, colours, solid)

    image, std, colours, solid = wait_until(drawn, 60, interval=1, what="the 3D scene to draw the piano and hands")
    print(f"scene drawn after {time.monotonic() - t0:.1f} s: std {std:.1f}, {colours} colours, {solid} solid dark px")
    image.save(artifacts_dir / "studio_scene.png")

    # Headless Chromium renders WebGL in software, and viser says so in a toast over the
    # scene; close it so the screenshots show what a user with a GPU sees.
    toast = page.frame_locator("#viewer").locator("#webgl-software-rendering")
    if toast.count():  # a DOM click: the notice is still sliding in, which stalls a pointer click
        toast.locator(".mantine-Notification-closeButton").evaluate("button => button.click()")
        wait_until(lambda: toast.count() == 0, 10, what="the WebGL notice to close")
    # The viewer element as the user sees it (viser's own overlays included).
    viewer_png = page.locator("#viewer").screenshot(path=str(artifacts_dir / "studio_viewer.png"))
    v_std, v_colours, v_solid = image_stats(_rgb(viewer_png))
    print(f"viewer screenshot: std {v_std:.1f}, {v_colours} colours, {v_solid} solid dark px")
    assert v_std > 15 and v_colours > 200 and v_solid > 500, "the viewer element looks blank"

    # The scene is live: the hands move while the policy plays.
    set_speed(page, studio, 1.0)
    restart(page, studio)
    wait_until(lambda: studio.api("/api/state")["step"] >= 20, 30, what="the performance to play")
    first, step0 = scene_pixels(frame), studio.api("/api/state")["step"]
    time.sleep(2)
    later, step1 = scene_pixels(frame), studio.api("/api/state")["step"]
    changed = float((np.asarray(later) != np.asarray(first)).any(axis=2).mean()) if later.size == first.size else 1.0
    print(f"scene pixels changed between steps {step0} and {step1}: {changed:.2%}")
    assert step1 > step0
    assert changed > 0.001, "the 3D scene did not change while the performance played"
    assert progress_step(page) > 0
    # The page follows the pushed stream: its numbers move with no polling of the API.
    # Checked before the screenshot, which can take longer than the rest of the song on a
    # loaded machine with software WebGL.
    assert page.evaluate("view.streaming") is True
    polls = []
    page.on("request", lambda r: polls.append(r.url) if "/api/state" in r.url or "/api/roll" in r.url else None)
    before = progress_step(page)
    time.sleep(2)
    assert progress_step(page) > before and not polls, f"the page polled: {polls[:3]}"
    save_screenshot(page, artifacts_dir / "studio.png")
    assert not page.errors, f"JavaScript errors on the page: {page.errors}"


def test_intensity_slider_changes_commanded_targets(page, studio):
    # Half speed, so that c changes while notes are still ahead.
    set_speed(page, studio, 0.5)
    set_intensity(page, studio, 1.0)
    restart(page, studio)
    wait_until(lambda: studio.api("/api/state")["step"] >= 40, 30, what="40 steps of play")
    c = 0.6
    step_before = studio.api("/api/state")["step"]
    set_slider(page, c)
    assert page.inner_text("#intensity-value") == "0.60"  # updates on input, before the server answers
    wait_until(lambda: abs(studio.api("/api/state")["intensity"] - c) < 1e-9, 30, what="the studio to take c")
    # c was changed during play; the checks below then run on a paused performance, so that
    # no load on the machine can play it past the notes they look at (under load in
    # session 39 it reached the song's end first: "no future note on the roll").
    pause(page, studio)

    def check(notes, step):
        future = [n for n in notes if n["step"] >= step]
        wrong = [n for n in future if n["target"] != commanded(n["written"], c)]
        return future, wrong

    # What the page holds (and draws).
    def page_updated():
        held = page.evaluate("({ step: view.step, notes: view.notes.map(n => ({ step: n.step, key: n.key, pitch: n.pitch,"
                             " written: n.written, target: n.target })) })")
        future, wrong = check(held["notes"], held["step"])
        return future and not wrong and held

    held = wait_until(page_updated, 30, what=f"the piano roll's future targets to follow c={c}")
    future, _ = check(held["notes"], held["step"])
    assert any(n["target"] != n["written"] for n in future), "c=0.6 changed no target: the check is vacuous"
    played = [n for n in held["notes"] if n["step"] < step_before]
    assert played, "no score note was due before the change"
    assert all(n["target"] == commanded(n["written"], 1.0) for n in played), "targets of played notes changed"

    # What the API says.
    roll = studio.api("/api/roll")
    future, wrong = check(roll["notes"], roll["step"])
    assert future and not wrong, f"/api/roll targets do not follow c={c}: {wrong[:5]}"
    assert roll["intensity"] == pytest.approx(c)

    # The tooltip of a future note on the roll says the same.
    page.locator("#roll").scroll_into_view_if_needed()
    box = page.locator("#roll").bounding_box()
    note = page.evaluate("""() => {
        const n = view.notes.filter((n) => n.step > view.step + 60).pop();
        return n && { step: n.step, pitch: n.pitch, box: n._box };
    }""")
    assert note, "no future note on the roll"
    x0, _, x1, y1 = note["box"]
    page.mouse.move(box["x"] + (x0 + x1) / 2, box["y"] + y1 - 2)
    wait_until(lambda: page.locator("#tooltip").is_visible(), 10, what="the roll tooltip")
    tip = page.inner_text("#tooltip")
    match = re.search(r"MIDI (\d+)\)\s+step (\d+)\s+target (\d+) \(written (\d+)\)", tip)
    assert match, f"unexpected tooltip: {tip!r}"
    pitch, step, target, written = map(int, match.groups())
    assert step > held["step"] and target == commanded(written, c), tip
    page.mouse.move(0, 0)
    assert page.inner_text("#intensity-value") == "0.60"
    assert float(page.input_value("#intensity")) == pytest.approx(c)


def _evaluated_onsets(c: float):
    """The onsets of the studio's default policy's rollout at intensity c, built where
    `cantabile rollout` builds it."""
    from cantabile_core import rollout, songs
    from studio.library import Library

    policy = Library(Path(tempfile.mkdtemp()), None).default_policy(SONG)
    env, play = rollout.build_policy(policy.path or policy.id, songs.load(SONG), c)
    result = rollout.rollout(env, play)
    return [(step, key, velocity) for step, key, velocity, _ in result.performance.onsets]


def test_velocity_response_to_intensity(page, studio, artifacts_dir):
    """Plays the song at c=0.5 and at c=1.5 (4x speed, restart in between). The studio's
    performance is the default policy's rollout at that c, onset for onset, and it plays
    its matched notes louder at 1.5."""
    set_speed(page, studio, 4.0)
    windows = {}
    try:
        for c in (0.5, 1.5):
            set_intensity(page, studio, c)
            generation = restart(page, studio)
            wait_until(lambda: page.evaluate(f"view.state.generation === {generation} && view.state.finished"), 300,
                       interval=0.5, what=f"the song to finish at c={c}")
            assert "(finished" in page.inner_text("#progress")
            roll = studio.api("/api/roll")
            assert roll["generation"] == generation and roll["step"] == roll["steps"]
            onsets = roll["onsets"]
            assert [(o["step"], o["key"], o["velocity"]) for o in onsets] == _evaluated_onsets(c), \
                f"the studio's performance at c={c} differs from the evaluated rollout"
            held = []
            if onsets:
                held = wait_until(lambda: page.evaluate(f"view.generation === {generation} && "
                                                        f"view.onsets.length === {len(onsets)} && view.onsets"),
                                  30, what="the page to hold every onset")
            assert [(o["step"], o["key"], o["velocity"]) for o in held] == \
                [(o["step"], o["key"], o["velocity"]) for o in onsets]
            matched = [o for o in onsets if o["target"] is not None]
            # Matched onsets carry the commanded target for this c.
            notes = {(n["step"], n["key"]): n for n in roll["notes"]}
            for o in matched:
                assert o["target"] == commanded(notes[(o["step"], o["key"])]["written"], c)
            achieved = np.mean([o["velocity"] for o in matched]) if matched else None
            shown = page.inner_text("#achieved-loudness")
            if matched:
                assert float(shown) == pytest.approx(achieved, abs=0.051), shown
            else:
                assert shown == "–", shown
            windows[c] = {
                "onsets": len(onsets), "matched": len(matched),
                "mean_velocity_all": float(np.mean([o["velocity"] for o in onsets])) if onsets else None,
                "mean_velocity_matched": float(achieved) if matched else None,
                "mean_target_matched": float(np.mean([o["target"] for o in matched])) if matched else None,
                "velocities": [o["velocity"] for o in onsets],
            }
    finally:
        set_speed(page, studio, 1.0)
    (artifacts_dir / "studio_velocity_response.json").write_text(json.dumps(windows, indent=2) + "\n")
    print("velocity response:", json.dumps(windows))
    low, high = windows[0.5], windows[1.5]
    assert low["matched"] and high["matched"], f"the default policy matched no onset in a window: {windows}"
    assert high["mean_velocity_matched"] > low["mean_velocity_matched"], windows


def test_a_slow_reply_does_not_rewind_a_finished_song(page, studio):
    """A reply to /api/state that is held up until the stream has pushed the song's finish
    is older than what the page shows: the page keeps the finish. (The stream sends only
    changes, so a finished song would otherwise show the stale step for good; CI once saw
    "step 455 / 748" after the finish on a loaded machine.)"""
    restart(page, studio)
    assert page.evaluate("view.streaming"), "the page is polling, not following the stream"
    # The page's next /api/state reply, taken now, is handed to it only when the test says.
    # (Not page.route: Playwright's interception holds back the stream's events too.)
    page.evaluate("""() => {
        const real = window.fetch;
        window.heldReplies = [];
        window.fetch = (url, init) => {
            if (url !== "/api/state") return real(url, init);
            window.fetch = real;
            return real(url, init).then((r) => r.clone().json().then((s) => new Promise((release) =>
                window.heldReplies.push({ state: s, release: () => release(r) }))));
        };
        void refreshState();
    }""")
    wait_until(lambda: page.evaluate("window.heldReplies.length"), 30, what="the studio to answer the page")
    early = page.evaluate("window.heldReplies[0].state")
    assert early["step"] < early["steps"] and not early["finished"], early
    set_speed(page, studio, 4.0)
    try:
        wait_until(lambda: page.evaluate(f"view.state.generation === {early['generation']} && view.state.finished"),
                   300, interval=0.5, what="the song to finish")
        page.evaluate("window.heldReplies[0].release()")
        page.wait_for_timeout(1000)  # let the late reply reach refreshState
        assert "(finished" in page.inner_text("#progress"), page.inner_text("#progress")
        assert page.evaluate("view.state.step") == early["steps"]
    finally:
        set_speed(page, studio, 1.0)


def test_audio_renders_and_plays(page, studio):
    before = page.evaluate("[document.getElementById('audio-performance').src, document.getElementById('audio-reference').src]")
    page.click("#render")
    wait_until(lambda: page.evaluate("[document.getElementById('audio-performance').src, "
                                     "document.getElementById('audio-reference').src]") != before
               and all(page.evaluate("[document.getElementById('audio-performance').src, "
                                     "document.getElementById('audio-reference').src]")), 90, interval=0.5,
               what="Render now to load new audio into both players")
    duration = wait_until(lambda: page.evaluate("""() => {
        const d = document.getElementById("audio-performance").duration;
        return Number.isFinite(d) && d > 0 && d;
    }"""), 60, interval=0.5, what="#audio-performance to load (finite duration > 0)")
    reference = wait_until(lambda: page.evaluate("""() => {
        const d = document.getElementById("audio-reference").duration;
        return Number.isFinite(d) && d > 0 && d;
    }"""), 60, interval=0.5, what="#audio-reference to load")
    steps = studio.api("/api/state")["steps"]
    assert reference >= steps * DT * 0.95, f"the reference ({reference:.1f} s) is shorter than the song"
    # The reference player can seek (a user drags its position bar).
    seek = page.evaluate("""async (to) => {
        const a = document.getElementById("audio-reference");
        a.currentTime = to;
        await new Promise((r) => setTimeout(r, 500));
        return a.currentTime;
    }""", reference / 2)
    assert seek == pytest.approx(reference / 2, abs=0.5), f"the reference player did not seek: at {seek} s"
    result = page.evaluate("""async () => {
        const a = document.getElementById("audio-performance");
        try { await a.play(); } catch (e) { return { error: String(e) }; }
        return { paused: a.paused, t: a.currentTime };
    }""")
    assert "error" not in result, result
    start = result["t"]
    # Under load (a second test worker, a training run) headless Chromium's media clock
    # was seen to start over a second late (0.00 s after 1.5 s, not paused): poll for the
    # advance instead of sampling once.
    probe = "() => { const a = document.getElementById('audio-performance'); return { paused: a.paused, t: a.currentTime, ended: a.ended }; }"
    # It was also seen (CI, session 37, beside a rehearsal) to pause the player at 0.00 s right
    # after play() resolved, and to leave it so for 15 s: the media pipeline stalled before its
    # first frame. A user would press play again, so the test does too, at most three times.
    deadline = time.monotonic() + 15
    now, replays = page.evaluate(probe), 0
    while not (now["t"] > start + 0.3 or now["ended"]) and time.monotonic() < deadline:
        time.sleep(0.25)
        now = page.evaluate(probe)
        if now["paused"] and not now["ended"] and now["t"] <= start + 0.3 and replays < 3:
            replays += 1
            page.evaluate("document.getElementById('audio-performance').play().catch(() => {})")
    page.evaluate("document.getElementById('audio-performance').pause()")
    print(f"performance audio {duration:.2f} s, reference {reference:.2f} s; playback {start:.2f} -> {now['t']:.2f} s "
          f"({replays} more presses of play)")
    # Playback must advance. Headless Chromium with no audio device was seen to pause a
    # performance with notes in it after about 2 s (6.75 s file, at 2.06 s, not ended),
    # where a silent one played on, so `paused` alone is not required to stay false.
    assert now["t"] > start + 0.3 or now["ended"], f"playback did not advance: {start} -> {now}"


def test_exports_are_valid_files(page, studio, artifacts_dir):
    import pretty_midi

    # The export is named after the c actually played: play a stretch at c = 0.75 from the start.
    set_intensity(page, studio, 0.75)
    restart(page, studio)
    wait_until(lambda: studio.api("/api/state")["step"] >= 20, 60, what="20 steps at c=0.75")
    pause(page, studio)
    onsets = studio.api("/api/roll")["onsets"]
    try:
        midi_path, wav_path = artifacts_dir / "studio_export.mid", artifacts_dir / "studio_export.wav"
        midi = download(page, "#export-midi", midi_path)
        wav = download(page, "#export-wav", wav_path)
    finally:
        page.click("#play")
    for saved, suffix in ((midi, ".mid"), (wav, ".wav")):
        name = saved.suggested_filename
        assert SONG in name and "c0.75" in name and name.endswith(suffix), name

    data = midi_path.read_bytes()
    assert data[:4] == b"MThd"
    pm = pretty_midi.PrettyMIDI(str(midi_path))
    notes = [n for inst in pm.instruments for n in inst.notes]
    assert len(notes) >= len(onsets)
    assert {o["key"] + 21 for o in onsets} <= {n.pitch for n in notes}

    data = wav_path.read_bytes()
    assert data[:4] == b"RIFF" and data[8:12] == b"WAVE"
    with wave.open(str(wav_path)) as w:
        frames, rate, channels = w.getnframes(), w.getframerate(), w.getnchannels()
    print(f"exports: {midi.suggested_filename} ({len(notes)} notes), {wav.suggested_filename} ({frames / rate:.2f} s)")
    assert frames > 0 and rate >= 8000 and channels in (1, 2)


def test_video_export_renders_the_performance_so_far(page, studio, artifacts_dir):
    """Export video replays the performance so far (song, policy, c at each step) in the
    background, shows its progress and offers the MP4, whose streams match it."""
    import av

    set_intensity(page, studio, 0.75)
    restart(page, studio)
    wait_until(lambda: studio.api("/api/state")["step"] >= 30, 60, what="30 steps at c=0.75")
    pause(page, studio)
    try:
        steps = studio.api("/api/state")["step"]
        page.select_option("#video-fps", "5")
        page.click("#export-video")
        wait_until(lambda: "rendering frame" in page.inner_text("#video-status") or
                   page.is_visible("#video-file"), 120, what="the export's progress")
        page.wait_for_selector("#video-file", state="visible", timeout=600_000)
        path = artifacts_dir / "studio_export.mp4"
        video = download(page, "#video-file", path)
    finally:
        page.click("#play")
    name = video.suggested_filename
    assert SONG in name and "c0.75" in name and name.endswith(".mp4"), name
    with av.open(str(path)) as container:
        frames = sum(1 for _ in container.decode(video=0))
        audio_s = float(container.streams.audio[0].duration * container.streams.audio[0].time_base)
    assert abs(frames / 5 - steps * DT) <= 1 / 5 + 1e-9, (frames, steps)
    assert audio_s >= steps * DT - 0.05
    print(f"video export: {name}, {frames} frames at 5 fps for {steps} steps, {audio_s:.2f} s of audio")


def test_training_job_progress_and_cancel(page, studio, artifacts_dir):
    pause(page, studio)  # leaves the CPU to the trainer
    before = {j["id"] for j in studio.api("/api/jobs")["jobs"]}
    page.select_option("#job-method", "e2e")
    page.fill("#job-steps", "3000")
    page.fill("#job-seed", "0")
    page.select_option("#job-base", "")
    started = time.monotonic()
    page.click("#job-start")
    new = wait_until(lambda: [j for j in studio.api("/api/jobs")["jobs"] if j["id"] not in before], 15,
                     what="the job to be submitted")
    assert len(new) == 1
    job = new[0]
    assert job["method"] == "e2e" and job["steps"] == 3000 and job["song"] == SONG
    row = page.locator(f"#job-{job['id']}")
    try:
        wait_until(lambda: row.locator(".status").inner_text().startswith("running"), 30,
                   what="the job row to show running")

        def progress():
            text = row.locator(".info").inner_text()
            match = re.search(r"([\d,.\s]+) / 3[,.\s]?000 steps", text)
            return match and int(re.sub(r"\D", "", match.group(1)) or 0) > 0 and text

        info = wait_until(progress, 240, interval=1, what="the job row to show progress > 0")
        print(f"job progress after {time.monotonic() - started:.0f} s: {info}")
        save_screenshot(page, artifacts_dir / "studio_job.png")
        assert studio.api(f"/api/jobs/{job['id']}")["progress_steps"] > 0
        row.locator("button.cancel").click()
        wait_until(lambda: row.locator(".status").inner_text().startswith("cancelled"), 30,
                   what="the job row to show cancelled")
    finally:
        if studio.api(f"/api/jobs/{job['id']}")["status"] in ("queued", "running"):
            studio.api(f"/api/jobs/{job['id']}/cancel", {})
        page.click("#play")
    assert studio.api(f"/api/jobs/{job['id']}")["status"] == "cancelled"
    wait_until(lambda: row.locator("button.cancel").count() == 0, 15, what="the Cancel button to go")
    pid = studio.api(f"/api/jobs/{job['id']}")["pid"]
    assert pid and not _process_running(pid), f"the trainer (pid {pid}) still runs after Cancel"


def _process_running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_two_tabs_show_the_same_performance(page, browser, studio, artifacts_dir):
    # Quarter speed: the song's 748 steps then last 150 s. While the hands move, a second tab
    # drawing the scene in software lagged the studio by over 20 s in CI (its poll loop waits
    # on the busy renderer), and at half speed the song once ended before a check.
    set_speed(page, studio, 0.25)
    generation = restart(page, studio)
    second = open_page(browser, studio)
    try:
        assert second.title() == "Cantabile Studio"
        assert second.get_attribute("#viewer", "src") == page.get_attribute("#viewer", "src")
        for p in (page, second):
            assert p.input_value("#song") == SONG
            wait_until(lambda: p.evaluate("view.generation") == generation, 30, what="both tabs on the same run")
        # Paused from the first tab: both tabs then show the one performance at the same step.
        pause(page, studio)
        # (Read afresh each poll: a step in flight when Pause arrived may still land after
        # the studio reports it stopped; one check run saw the tabs one step past it.)
        def shows_the_pause(p):
            state = studio.api("/api/state")
            return p.inner_text("#progress") == f"step {state['step']} / {state['steps']} (paused)"

        for p in (page, second):
            wait_until(lambda: shows_the_pause(p), 60, what="a tab to show the studio's paused step")
        state = studio.api("/api/state")
        assert not state["playing"] and not state["finished"] and state["generation"] == generation, state
        # (The screenshot while paused: a full-page capture of the second tab took 53 s once
        # while the hands moved.)
        save_screenshot(second, artifacts_dir / "studio_second_tab.png")
        # Played from the second tab: the studio plays on, and both counters move past the pause.
        second.click("#play")
        wait_until(lambda: studio.api("/api/state")["playing"], 30, what="play from the second tab")
        for p in (page, second):
            wait_until(lambda: progress_step(p) > state["step"], 60, what=f"a tab's counter to pass step {state['step']}")
        print(f"paused at step {state['step']}; tabs then at {[progress_step(p) for p in (page, second)]}")
        assert all(p.evaluate("view.generation") == generation for p in (page, second))
        assert not second.errors, second.errors
    finally:
        second.close()
        page.bring_to_front()
    assert not page.errors, page.errors
