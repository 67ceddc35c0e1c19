// Cantabile Studio page: follows the studio's pushed stream (or polls its API), draws the velocity piano roll, the
// loudness strip and the job curves, and sends the controls. The 3D scene is viser's
// own page in the iframe.
"use strict";

const $ = (id) => document.getElementById(id);
const COLORS = { matched: "rgb(40,190,90)", soft: "rgb(60,120,235)", loud: "rgb(235,70,50)", early: "rgb(240,170,30)",
                 late: "rgb(240,170,30)", wrong: "rgb(160,160,160)" };
const view = { state: null, notes: [], onsets: [], generation: -1, step: 0, steps: 1, hover: null, intensityDragging: false };

async function api(path, options = {}) {
  const init = { ...options };
  if (options.json !== undefined) {
    init.method = init.method || "POST";
    init.headers = { "Content-Type": "application/json" };
    init.body = JSON.stringify(options.json);
  }
  const response = await fetch(path, init);
  const body = await response.json().catch(() => ({}));
  if (!response.ok) throw new Error(body.error || `${response.status} ${response.statusText}`);
  return body;
}

function say(text, isError = false) {
  const m = $("message");
  m.textContent = text;
  m.className = isError ? "error" : "";
}

const fmt = (v, digits = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));

function fillSelect(select, items, value) {
  const keep = JSON.stringify(items);
  if (select.dataset.items !== keep) {
    select.innerHTML = "";
    for (const item of items) {
      const option = document.createElement("option");
      option.value = item.value;
      option.textContent = item.label;
      select.appendChild(option);
    }
    select.dataset.items = keep;
  }
  if (value !== undefined && document.activeElement !== select) select.value = value;
}

// --- State ---------------------------------------------------------------------------

async function refreshState() {
  const asked = performance.now();
  const s = await api("/api/state");
  if (view.streaming && older(s, view.state)) return;  // a slow answer overtaken by a pushed state
  applyCatalog(s);
  applyState(s, asked);
}

// Whether state `s` was taken before `than`: an earlier performance (generations only grow)
// or an earlier step of the same one. A reply to a poll sent before the song finished can
// arrive after the stream has pushed the finish; showing it would rewind the page, and the
// stream pushes only changes, so nothing would put it right. (Polling puts it right at the
// next poll, and a restarted studio numbers its generations afresh, so polls are not checked.)
function older(s, than) {
  if (!than) return false;
  return s.generation < than.generation || (s.generation === than.generation && s.step < than.step);
}

function applyCatalog(s) {
  const first = view.catalog === undefined;
  view.catalog = s;
  if (first) {
    // The performance waits at step 0 for a viewer: Play once the 3D view has had a moment
    // to receive the scene, so the first visit sees the song from its first note.
    $("viewer").onload = () => setTimeout(() => { if (view.state?.waiting) control("play"); }, 1500);
    $("viewer").src = `${location.protocol}//${location.hostname}:${s.viser_port}/`;
    fillSelect($("job-method"), s.methods.map((m) => ({ value: m, label: m })), "e2e");
    [$("intensity").min, $("intensity").max] = s.intensity_range;  // the range the policies were trained on
  }
  fillChoices();
}

// The song, policy and speed choices: the catalog's items, the state's selection.
function fillChoices() {
  const c = view.catalog, s = view.state;
  if (!c) return;
  fillSelect($("song"), c.songs.map((n) => ({ value: n, label: n })), s?.song);
  fillSelect($("policy"), c.policies.map((p) => ({ value: p.id, label: p.label })), s?.policy);
  fillSelect($("speed"), c.speeds.map((v) => ({ value: String(v), label: `${v}×` })), s ? String(s.speed) : undefined);
  fillSelect($("job-base"), [{ value: "", label: "(none)" }].concat(
    c.policies.filter((p) => p.source !== "none" && !p.method.startsWith("residual")).map((p) => ({ value: p.id, label: p.label }))));
}

// `asked`: when the request that brought `s` was sent (a pushed state: when it arrived).
function applyState(s, asked = performance.now()) {
  if (view.state === null) view.firstStep = s.step;  // what a late visitor first saw (tests)
  view.state = s;
  fillChoices();
  $("job-song").textContent = s.song;
  $("no-policy").hidden = s.has_policy;
  $("progress").textContent = s.error ? `step ${s.step} / ${s.steps}: ${s.error}`
    : `step ${s.step} / ${s.steps}${s.finished ? " (finished: Play plays it again)" : s.waiting ? " (waiting for the 3D view)" : s.playing ? "" : " (paused)"}`;
  // A poll sent before the last intensity change was acknowledged carries the old c.
  if (!view.intensityDragging && asked > (view.intensitySentAt || 0)) {
    $("intensity").value = s.intensity;
    $("intensity-value").textContent = Number(s.intensity).toFixed(2);
  }
  const t = s.totals;
  $("m-note_f1").textContent = fmt(t.note_f1);
  $("m-onset_f1").textContent = fmt(t.onset_f1);
  $("m-velocity_mae").textContent = fmt(t.velocity_mae, 2);
  $("m-velocity_f1").textContent = fmt(t.velocity_f1);
  $("m-onsets").textContent = `${t.matched} matched · ${t.executed} played · ${t.score_onsets} due`;
  $("written-loudness").textContent = fmt(t.written_loudness, 1);
  $("achieved-loudness").textContent = fmt(t.achieved_loudness, 1);
  if (s.finished && view.renderedGeneration !== s.generation) {
    view.renderedGeneration = s.generation;
    loadAudio();
  }
}

async function refreshRoll() {
  const since = view.generation === view.state?.generation ? view.onsets.length : 0;
  applyRoll(await api(`/api/roll?since=${since}&generation=${view.generation}&notes_version=${view.notesVersion ?? -1}`
                      + `&window=${view.window ? view.window[0] : -1}`));
}

// An increment of the roll: onsets from index `r.since` on (a new generation starts over).
function applyRoll(r) {
  if (r.generation !== view.generation) view.onsets = [];
  view.generation = r.generation;
  if (r.notes !== null) { view.notes = r.notes; view.notesVersion = r.notes_version; view.window = r.window; }
  view.onsets = view.onsets.slice(0, r.since).concat(r.onsets);
  view.step = r.step;
  view.steps = r.steps;
  drawRoll();
  drawLoudness();
}

// The performance is pushed (Server-Sent Events, /api/stream); where the stream cannot be
// held, the page falls back to polling /api/state and /api/roll.
function follow() {
  if (!window.EventSource) return poll();
  const stream = new EventSource("/api/stream");
  let opened = false;
  const on = (name, fn) => stream.addEventListener(name, (e) => {
    try { fn(JSON.parse(e.data)); } catch (err) { say(err.message, true); }
  });
  on("catalog", applyCatalog);
  on("state", (s) => applyState(s));
  on("roll", applyRoll);
  stream.onopen = () => { opened = true; view.streaming = true; };
  stream.onerror = () => {
    view.streaming = false;
    if (!opened) { stream.close(); poll(); }  // never connected: poll instead (the browser retries a dropped one)
  };
}

function poll() {
  loop(refreshState, 300);
  loop(refreshRoll, 250);
}

// --- Piano roll ----------------------------------------------------------------------

function rollGeometry(canvas) {
  // The steps shown: the whole song, or for a long one the window the studio sent notes for.
  const [w0, w1] = view.window || [0, view.steps];
  const shown = view.onsets.filter((o) => o.step >= w0 && o.step < w1);
  const pitches = view.notes.map((n) => n.pitch).concat(shown.map((o) => o.key + 21));
  const lo = Math.min(...pitches, 60) - 2, hi = Math.max(...pitches, 72) + 2;
  const width = canvas.clientWidth, height = canvas.height;
  const x = (step) => 40 + ((step - w0) / Math.max(w1 - w0, 1)) * (width - 50);
  const rowH = (height - 20) / (hi - lo + 1);
  const y = (pitch) => 10 + (hi - pitch) * rowH;
  return { lo, hi, x, y, rowH, width, height, shown };
}

function drawRoll() {
  const canvas = $("roll");
  canvas.width = canvas.clientWidth;
  const ctx = canvas.getContext("2d");
  const g = rollGeometry(canvas);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.font = "10px sans-serif";
  ctx.fillStyle = "#999";
  for (let p = Math.ceil(g.lo / 12) * 12; p <= g.hi; p += 12) {
    ctx.fillText(`C${p / 12 - 1}`, 4, g.y(p) + g.rowH);
    ctx.fillRect(38, g.y(p) + g.rowH, g.width, 0.5);
  }
  const matchedTargets = new Map(view.onsets.filter((o) => o.target !== null).map((o) => [`${o.step}:${o.key}`, o]));
  for (const n of view.notes) {
    const x0 = g.x(n.step), x1 = Math.max(g.x(n.end), x0 + 3), yy = g.y(n.pitch);
    ctx.strokeStyle = "#555";
    ctx.lineWidth = 1;
    ctx.strokeRect(x0, yy, x1 - x0, g.rowH);
    const h = (n.target / 127) * g.rowH * 3;  // target velocity as a tick above the note
    ctx.fillStyle = "#555";
    ctx.fillRect(x0, yy - h, 2, h);
    n._box = [x0, yy - h, x1, yy + g.rowH];
    n._onset = matchedTargets.get(`${n.step}:${n.key}`);
  }
  for (const o of view.onsets) o._box = null;  // off the window: no hover
  for (const o of g.shown) {
    const x0 = g.x(o.step), yy = g.y(o.key + 21);
    ctx.fillStyle = COLORS[o.kind];
    ctx.globalAlpha = 0.85;
    ctx.fillRect(x0, yy, Math.max(g.x(o.step + 3) - x0, 3), g.rowH);
    const h = (o.velocity / 127) * g.rowH * 3;
    ctx.fillRect(x0 + 3, yy - h, 2, h);
    ctx.globalAlpha = 1;
    o._box = [x0, yy - h, x0 + 6, yy + g.rowH];
  }
  ctx.strokeStyle = "#6b3fa0";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(g.x(view.step), 0);
  ctx.lineTo(g.x(view.step), canvas.height);
  ctx.stroke();
}

function runningMean(items, key, width) {
  // Mean of `key` over each item and the `width - 1` before it.
  return items.map((_, i) => {
    const window = items.slice(Math.max(0, i - width + 1), i + 1);
    return window.reduce((a, b) => a + b[key], 0) / window.length;
  });
}

function drawLoudness() {
  // The score's commanded loudness (running mean of target velocity over 8 notes) for the
  // whole song, brighter up to the playhead; the achieved loudness (running mean of the
  // realised velocity of matched notes) as a line, each matched note as a dot, and every
  // other onset (wrong key or no target) as a small grey tick at its velocity.
  const canvas = $("loudness");
  canvas.width = canvas.clientWidth;
  const ctx = canvas.getContext("2d");
  const g = rollGeometry($("roll"));
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const y = (v) => canvas.height - 8 - (v / 127) * (canvas.height - 16);
  const path = (points, color, width) => {
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.beginPath();
    points.forEach(([step, v], i) => (i === 0 ? ctx.moveTo(g.x(step), y(v)) : ctx.lineTo(g.x(step), y(v))));
    ctx.stroke();
  };
  const notes = [...view.notes].sort((a, b) => a.step - b.step);
  const written = runningMean(notes, "target", 8).map((v, i) => [notes[i].step, v]);
  path(written, "#bbb", 2);
  path(written.filter(([step]) => step <= view.step), "#555", 2);
  const matched = g.shown.filter((o) => o.target !== null);
  path(runningMean(matched, "velocity", 8).map((v, i) => [matched[i].step, v]), "#6b3fa0", 2);
  ctx.fillStyle = "#6b3fa0";
  for (const o of matched) {
    ctx.beginPath();
    ctx.arc(g.x(o.step), y(o.velocity), 2.5, 0, 2 * Math.PI);
    ctx.fill();
  }
  ctx.fillStyle = "#999";
  for (const o of g.shown.filter((o) => o.target === null)) ctx.fillRect(g.x(o.step) - 0.5, y(o.velocity) - 3, 1, 6);
  ctx.font = "10px sans-serif";
  ctx.fillStyle = "#555";
  ctx.fillText("written (commanded) loudness", 44, 12);
  ctx.fillStyle = "#6b3fa0";
  ctx.fillText("achieved loudness (matched notes)", 220, 12);
  ctx.fillStyle = "#999";
  ctx.fillText("| other onsets", 410, 12);
}

function hover(event) {
  const canvas = $("roll");
  const rect = canvas.getBoundingClientRect();
  const px = event.clientX - rect.left, py = event.clientY - rect.top;
  const inside = (b) => b && px >= b[0] - 2 && px <= b[2] + 2 && py >= b[1] - 2 && py <= b[3] + 2;
  const tip = $("tooltip");
  const onset = view.onsets.find((o) => inside(o._box));
  const note = onset ? null : view.notes.find((n) => inside(n._box));
  if (!onset && !note) { tip.hidden = true; return; }
  const name = (p) => ["C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B"][p % 12] + (Math.floor(p / 12) - 1);
  if (onset) {
    tip.textContent = `${name(onset.key + 21)} (MIDI ${onset.key + 21})\nstep ${onset.step}\ntarget ${onset.target ?? "– (not in the score)"}\nrealised ${onset.velocity}\n${onset.kind}`;
  } else {
    tip.textContent = `${name(note.pitch)} (MIDI ${note.pitch})\nstep ${note.step}\ntarget ${note.target} (written ${note.written})\nrealised ${note._onset ? note._onset.velocity : "– (not played yet / missed)"}`;
  }
  tip.style.left = `${px + 12}px`;
  tip.style.top = `${py + 40}px`;
  tip.hidden = false;
}

// --- Audio ---------------------------------------------------------------------------

// The WAVs are fetched whole and played from blob URLs: /api/audio/* answers without
// range support, so an <audio> pointed at it directly cannot seek.
// Only the latest request sets the players (the automatic render at the end of a song
// and a press of "Render now" may overlap; a late older answer would reset the players).
async function loadAudio() {
  const token = (view.audioToken = (view.audioToken || 0) + 1);
  try {
    await api("/api/render", { json: {} });
    const stamp = Date.now();
    const blobs = [];
    for (const which of ["performance.wav", "reference.wav"]) {
      const response = await fetch(`/api/audio/${which}?t=${stamp}`);
      if (!response.ok) throw new Error(`${which}: ${response.status} ${response.statusText}`);
      blobs.push(await response.blob());
    }
    if (token !== view.audioToken) return;
    ["audio-performance", "audio-reference"].forEach((id, i) => {
      const el = $(id);
      if (el.dataset.blob) URL.revokeObjectURL(el.dataset.blob);
      el.dataset.blob = URL.createObjectURL(blobs[i]);
      el.src = el.dataset.blob;
    });
    say("audio rendered");
  } catch (e) { if (token === view.audioToken) say(e.message, true); }
}

// --- Video export ----------------------------------------------------------------------

async function refreshVideo() {
  const v = await api("/api/video");
  const status = $("video-status"), link = $("video-file");
  if (v.status === "running") status.textContent = v.total ? `rendering frame ${v.done} / ${v.total}` : "starting…";
  else if (v.status === "done") status.textContent = `ready (${v.video_s.toFixed(1)} s of video, made in ${v.seconds} s)`;
  else if (v.status === "failed") status.textContent = `failed: ${v.error}`;
  else status.textContent = "";
  link.hidden = v.status !== "done";
  if (v.status === "done") link.download = v.name;
  $("export-video").disabled = v.status === "running";
  return v;
}

async function exportVideo() {
  try { await api("/api/video", { json: { fps: Number($("video-fps").value) } }); await refreshVideo(); }
  catch (e) { say(e.message, true); }
}

// --- Jobs ----------------------------------------------------------------------------

function drawCurve(canvas, curve) {
  canvas.width = canvas.clientWidth;
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height;
  ctx.clearRect(0, 0, w, h);
  const steps = curve.map((r) => r.step);
  const maxStep = Math.max(...steps, 1);
  const series = [
    ["episode_return", "#6b3fa0", "return"],
    ["eval/note_f1", "#2e8b57", "note F1"],
    ["eval/velocity_f1", "#d2691e", "velocity F1"],
  ];
  series.forEach(([key, color, label], i) => {
    const pts = curve.filter((r) => r[key] !== null && r[key] !== undefined);
    if (!pts.length) return;
    const vals = pts.map((r) => r[key]);
    const lo = key === "episode_return" ? Math.min(...vals) : 0, hi = key === "episode_return" ? Math.max(...vals) : 1;
    ctx.strokeStyle = color;
    ctx.beginPath();
    pts.forEach((r, j) => {
      const x = 5 + (r.step / maxStep) * (w - 10), y = h - 5 - ((r[key] - lo) / Math.max(hi - lo, 1e-9)) * (h - 20);
      j === 0 ? ctx.moveTo(x, y) : ctx.lineTo(x, y);
    });
    ctx.stroke();
    ctx.fillStyle = color;
    ctx.fillText(label, 8 + i * 80, 12);
  });
}

async function refreshJobs() {
  const { jobs } = await api("/api/jobs");
  const container = $("jobs");
  const seen = new Set();
  for (const summary of jobs.slice(0, 8)) {
    seen.add(summary.id);
    let el = document.getElementById(`job-${summary.id}`);
    if (!el) {
      el = document.createElement("div");
      el.className = "job";
      el.id = `job-${summary.id}`;
      el.innerHTML = `<div><div class="status"></div><div class="info"></div><div class="buttons"></div><pre hidden></pre></div><canvas></canvas>`;
      container.appendChild(el);
    }
    const job = await api(`/api/jobs/${summary.id}`);
    const status = el.querySelector(".status");
    status.textContent = `${job.status} — ${job.method}${job.intensity_randomization ? " (intensity randomised)" : ""}`;
    status.className = `status ${job.status}`;
    el.querySelector(".info").textContent =
      `${job.song} · ${job.progress_steps.toLocaleString()} / ${job.steps.toLocaleString()} steps · ` +
      `${job.sps ? job.sps.toFixed(1) + " steps/s" : "–"} · return ${fmt(job.last_return, 1)}`;
    // Rebuilt only when they change, so a click is not lost to a poll replacing the button under the pointer.
    const buttons = el.querySelector(".buttons");
    const cancellable = job.status === "queued" || job.status === "running";
    const loadable = job.has_checkpoint && job.song === view.state.song;
    const buttonsKey = `${cancellable}:${loadable}`;
    if (buttons.dataset.key !== buttonsKey) {
      buttons.dataset.key = buttonsKey;
      buttons.innerHTML = "";
      if (cancellable) {
        const b = document.createElement("button");
        b.textContent = "Cancel";
        b.className = "cancel";
        b.onclick = async () => {
          b.disabled = true;
          try { await api(`/api/jobs/${job.id}/cancel`, { json: {} }); say(`cancelled ${job.id}`); } catch (e) { say(e.message, true); b.disabled = false; }
          refreshJobs().catch((e) => say(e.message, true));
        };
        buttons.appendChild(b);
      }
      if (loadable) {
        const b = document.createElement("button");
        b.textContent = "Load checkpoint";
        b.className = "load";
        b.onclick = () => selectPolicy(`job:${job.id}`);
        buttons.appendChild(b);
      }
    }
    const pre = el.querySelector("pre");
    pre.hidden = job.status !== "failed";
    pre.textContent = job.status === "failed" ? `${job.error || ""}\n${job.log_tail || ""}` : "";
    drawCurve(el.querySelector("canvas"), job.curve);
  }
  for (const el of [...container.children]) if (!seen.has(el.id.slice(4))) el.remove();
}

// --- Controls ------------------------------------------------------------------------

async function control(action, extra = {}) {
  try { await api("/api/control", { json: { action, ...extra } }); await refreshState(); } catch (e) { say(e.message, true); }
}

async function selectPolicy(policy) {
  try { await api("/api/select", { json: { policy } }); say(`playing ${policy}`); await refreshState(); }
  catch (e) { say(e.message, true); }
}

function wire() {
  $("play").onclick = () => control("play");
  $("pause").onclick = () => control("pause");
  $("restart").onclick = () => control("restart");
  $("speed").onchange = (e) => control("speed", { speed: Number(e.target.value) });
  const slider = $("intensity");
  slider.oninput = () => { view.intensityDragging = true; $("intensity-value").textContent = Number(slider.value).toFixed(2); };
  slider.onchange = async () => {
    try { await api("/api/intensity", { json: { c: Number(slider.value) } }); say(`intensity ${Number(slider.value).toFixed(2)}`); }
    catch (e) { say(e.message, true); }
    view.intensitySentAt = performance.now();
    view.intensityDragging = false;
  };
  $("policy").onchange = (e) => selectPolicy(e.target.value);
  $("song").onchange = async (e) => {
    try { await api("/api/select", { json: { song: e.target.value } }); await refreshState(); } catch (err) { say(err.message, true); }
  };
  $("render").onclick = loadAudio;
  $("export-video").onclick = exportVideo;
  $("upload").onchange = async (e) => {
    const file = e.target.files[0];
    if (!file) return;
    const form = new FormData();
    form.append("file", file);
    try {
      const r = await api("/api/upload", { method: "POST", body: form });
      say(`uploaded ${r.song}: ${r.info.notes} notes, ${r.info.duration_s.toFixed(1)} s${r.info.has_fingering ? "" : " (no fingering: fingering reward off)"}`);
      await api("/api/select", { json: { song: r.song } });
      await refreshState();
    } catch (err) { say(err.message, true); }
    e.target.value = "";
  };
  // A rehearsal has no steps, seed, randomisation or base of its own: those fields rest.
  $("job-method").onchange = () => {
    const rehearse = $("job-method").value === "rehearse";
    for (const id of ["job-steps", "job-seed", "job-ir", "job-base"]) $(id).disabled = rehearse;
    $("job-start").textContent = rehearse ? "Start rehearsal" : "Start training";
  };
  $("job-form").onsubmit = async (e) => {
    e.preventDefault();
    const body = $("job-method").value === "rehearse" ? { song: view.state.song, method: "rehearse" } : {
      song: view.state.song, method: $("job-method").value, steps: Number($("job-steps").value), seed: Number($("job-seed").value),
      intensity_randomization: $("job-ir").checked, base: $("job-base").value || null,
    };
    try { const job = await api("/api/jobs", { json: body }); say(`job ${job.id} ${job.status}`); await refreshJobs(); }
    catch (err) { say(err.message, true); }
  };
  $("roll").addEventListener("mousemove", hover);
  $("roll").addEventListener("mouseleave", () => { $("tooltip").hidden = true; });
}

async function loop(fn, ms) {
  for (;;) {
    try { await fn(); } catch (e) { say(e.message, true); }
    await new Promise((r) => setTimeout(r, ms));
  }
}

wire();
refreshState().then(() => {
  follow();
  loop(refreshJobs, 1500);
  loop(refreshVideo, 1000);
});
