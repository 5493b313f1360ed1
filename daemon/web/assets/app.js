// pwfcd web: the live page. Plain canvas, no libraries, no build step.
"use strict";
const $ = (id) => document.getElementById(id);
const intervals = [];
const KEEP = 3000; // 5 minutes of 100 ms intervals on the trace
let lastStatus = null;

function fmt(v, digits) {
  return v === null || v === undefined || !isFinite(v) ? "–" : v.toFixed(digits);
}

function showStatus(s) {
  lastStatus = s;
  // The status's loop window is flattened into it (protocol::control::Status).
  const w = s;
  $("prefix").textContent = s.prefix || "";
  $("mode").textContent = s.mode_running || "?";
  $("residual").textContent = fmt(w.residual_median_nm, 1);
  $("rate").textContent = fmt(w.frame_rate_hz, 1);
  $("frame").textContent = w.frame !== undefined ? w.frame : "–";
  $("status").textContent = s.text || JSON.stringify(s, null, 2);
  document.body.dataset.mode = s.mode_running || "";
  document.body.dataset.statusFrame = w.frame;
}

function addInterval(i) {
  intervals.push(i);
  if (intervals.length > KEEP) intervals.shift();
  document.body.dataset.intervals = intervals.length;
  document.body.dataset.lastFrame = i.frame;
}

function draw() {
  const c = $("trace");
  const g = c.getContext("2d");
  const W = c.width, H = c.height, pad = 40;
  g.clearRect(0, 0, W, H);
  if (intervals.length < 2) { requestAnimationFrame(draw); return; }
  const t0 = intervals[0].t_ns, t1 = intervals[intervals.length - 1].t_ns;
  const span = Math.max(1, t1 - t0);
  let ymax = 0;
  for (const i of intervals) if (isFinite(i.residual_max_nm)) ymax = Math.max(ymax, i.residual_max_nm);
  ymax = ymax * 1.1 || 1;
  const x = (t) => pad + (W - pad - 10) * (t - t0) / span;
  const y = (v) => H - 20 - (H - 30) * Math.min(v, ymax) / ymax;
  // The background shaded where the predictor ran.
  g.fillStyle = "#e8f3e0";
  for (let k = 1; k < intervals.length; k++) {
    if (intervals[k].predictor_fraction > 0.5) {
      g.fillRect(x(intervals[k - 1].t_ns), 10, x(intervals[k].t_ns) - x(intervals[k - 1].t_ns) + 1, H - 30);
    }
  }
  g.strokeStyle = "#999"; g.fillStyle = "#444"; g.font = "12px sans-serif";
  for (let v = 0; v <= ymax; v += Math.max(1, Math.pow(10, Math.floor(Math.log10(ymax))))) {
    g.fillText(v.toFixed(0), 2, y(v) + 4);
    g.beginPath(); g.moveTo(pad, y(v)); g.lineTo(W - 10, y(v)); g.globalAlpha = 0.2; g.stroke(); g.globalAlpha = 1;
  }
  const line = (key, colour) => {
    g.strokeStyle = colour; g.lineWidth = 1.5; g.beginPath();
    intervals.forEach((i, k) => { const p = [x(i.t_ns), y(i[key])]; k ? g.lineTo(...p) : g.moveTo(...p); });
    g.stroke();
  };
  line("residual_max_nm", "#c8501e");
  line("residual_median_nm", "#0a8fb0");
  $("span").textContent = (span / 1e9).toFixed(0);
  requestAnimationFrame(draw);
}

async function start() {
  try {
    const r = await fetch("/api/trace");
    if (r.ok) for (const i of (await r.json()).slice(-KEEP)) addInterval(i);
  } catch (e) { /* the stream below fills it */ }
  try {
    const r = await fetch("/api/status");
    if (r.ok) showStatus(await r.json());
  } catch (e) { /* the stream's status events follow */ }
  const es = new EventSource("/api/events");
  es.addEventListener("interval", (e) => addInterval(JSON.parse(e.data)));
  es.addEventListener("status", (e) => showStatus(JSON.parse(e.data)));
  requestAnimationFrame(draw);
}

// A change: POST with the operator credential; the answer says what happened.
async function change(path, body, what) {
  $("reply").textContent = "…";
  const r = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Pwfc-Token": $("token").value },
    body: JSON.stringify(body),
  });
  const j = await r.json().catch(() => ({ error: r.statusText }));
  $("reply").textContent = r.ok ? "done: " + what : "refused: " + (j.error || r.status);
  document.body.dataset.reply = r.ok ? "ok" : "refused";
}

$("predictor").addEventListener("click", () => change("/api/mode", { mode: "predictor" }, "predictor"));
$("integrator").addEventListener("click", () => change("/api/mode", { mode: "integrator" }, "integrator"));
for (const b of document.querySelectorAll("[data-action]")) {
  b.addEventListener("click", () => change("/api/action", { action: b.dataset.action }, b.dataset.action));
}
for (const b of document.querySelectorAll("[data-set]")) {
  b.addEventListener("click", () => {
    const value = Number($(b.dataset.from).value);
    change("/api/set", { key: b.dataset.set, value }, b.dataset.set + " = " + value);
  });
}
start();
