// pwfcd web: the live page. Plain canvas, no libraries, no build step.
"use strict";
const $ = (id) => document.getElementById(id);
const intervals = [];
const KEEP = 3000; // 5 minutes of 100 ms intervals on the traces
let lastStatus = null;
let geometry = null; // the daemon's, from /api/geometry: grids for the maps
let lastMaps = null;
let mapsSeen = 0;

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
  showTimeline(s);
}

// The filter's life: the training window's fill, then builds, swaps,
// rejections and reverts, newest first.
function showTimeline(s) {
  const wk = s.worker || {};
  const fill = wk.frames_needed ? Math.min(1, wk.frames_held / wk.frames_needed) : 0;
  $("fill").style.width = (100 * fill).toFixed(1) + "%";
  $("filltext").textContent = `${wk.frames_held ?? "–"} of ${wk.frames_needed ?? "–"} POL frames` +
    ` · builds ${wk.builds ?? 0} · rejected ${wk.rejected ?? 0}` + (wk.building ? " · building…" : "") +
    (wk.frozen ? " · frozen" : "");
  const rows = (s.timeline || []).slice().reverse();
  const body = $("timeline");
  body.textContent = "";
  for (const e of rows.slice(0, 30)) {
    const tr = document.createElement("tr");
    tr.className = "t-" + e.kind;
    const when = new Date(e.unix_s * 1000).toLocaleTimeString();
    for (const v of [when, e.kind, e.score === null ? "" : e.score.toFixed(3),
      e.build_seconds === null ? "" : e.build_seconds.toFixed(1), e.text]) {
      const td = document.createElement("td");
      td.textContent = v;
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
  document.body.dataset.timeline = (s.timeline || []).length;
}

let tracesDirty = true;
function addInterval(i) {
  tracesDirty = true;
  intervals.push(i);
  if (intervals.length > KEEP) intervals.shift();
  document.body.dataset.intervals = intervals.length;
  document.body.dataset.lastFrame = i.frame;
}

// One trace: series on a left axis (and optionally a right one), the
// background shaded where the predictor ran.
function drawTrace(id, series, right) {
  const c = $(id);
  const g = c.getContext("2d");
  const W = c.width, H = c.height, pad = 44, padR = right ? 44 : 10;
  g.clearRect(0, 0, W, H);
  if (intervals.length < 2) return;
  const t0 = intervals[0].t_ns, t1 = intervals[intervals.length - 1].t_ns;
  const span = Math.max(1, t1 - t0);
  const top = (keys) => {
    let m = 0;
    for (const i of intervals) for (const k of keys) if (isFinite(i[k])) m = Math.max(m, i[k]);
    return m * 1.1 || 1;
  };
  const ymax = top(series.map((s) => s.key));
  const rmax = right ? (right.max || top(right.series.map((s) => s.key))) : 1;
  const x = (t) => pad + (W - pad - padR) * (t - t0) / span;
  const y = (v, m) => H - 20 - (H - 30) * Math.min(v, m) / m;
  g.fillStyle = "#e8f3e0";
  for (let k = 1; k < intervals.length; k++) {
    if (intervals[k].predictor_fraction > 0.5) {
      g.fillRect(x(intervals[k - 1].t_ns), 10, x(intervals[k].t_ns) - x(intervals[k - 1].t_ns) + 1, H - 30);
    }
  }
  g.strokeStyle = "#999"; g.fillStyle = "#444"; g.font = "12px sans-serif";
  const step = (m) => { const p = Math.pow(10, Math.floor(Math.log10(m))); return m / p > 5 ? p : p / 2; };
  for (let v = 0; v <= ymax; v += step(ymax)) {
    g.fillText(v >= 10 ? v.toFixed(0) : v.toFixed(1), 2, y(v, ymax) + 4);
    g.beginPath(); g.moveTo(pad, y(v, ymax)); g.lineTo(W - padR, y(v, ymax));
    g.globalAlpha = 0.2; g.stroke(); g.globalAlpha = 1;
  }
  if (right) for (let v = 0; v <= rmax + 1e-9; v += step(rmax)) g.fillText(v >= 10 ? v.toFixed(0) : v.toFixed(1), W - padR + 4, y(v, rmax) + 4);
  const line = (s, m) => {
    g.strokeStyle = s.colour; g.lineWidth = 1.5; g.setLineDash(s.dash || []); g.beginPath();
    let open = false;
    for (const i of intervals) {
      const v = i[s.key];
      if (v === null || v === undefined || !isFinite(v)) { open = false; continue; }
      const p = [x(i.t_ns), y(v, m)];
      open ? g.lineTo(...p) : g.moveTo(...p);
      open = true;
    }
    g.stroke(); g.setLineDash([]);
  };
  for (const s of series) line(s, ymax);
  if (right) for (const s of right.series) line(s, rmax);
  $("span").textContent = (span / 1e9).toFixed(0);
}

// The traces are drawn again only when an interval arrived (10 Hz), not at
// every animation frame: a busy machine keeps its CPU for the loop.
function drawTraces() {
  if (!tracesDirty) { requestAnimationFrame(drawTraces); return; }
  tracesDirty = false;
  drawTrace("trace", [
    { key: "residual_max_nm", colour: "#c8501e" },
    { key: "residual_median_nm", colour: "#0a8fb0" },
    { key: "wfs_noise_nm", colour: "#777", dash: [4, 4] },
  ]);
  drawTrace("truth", [{ key: "true_median_nm", colour: "#6a3d9a" }],
    { max: 1, series: [{ key: "strehl_median", colour: "#33a02c" }] });
  drawTrace("timing", [
    { key: "compute_p99_us", colour: "#c8501e" },
    { key: "compute_p50_us", colour: "#0a8fb0" },
  ], { series: [
    { key: "deadline_misses", colour: "#e31a1c" },
    { key: "frames_lost", colour: "#ff7f00", dash: [2, 2] },
  ] });
  requestAnimationFrame(drawTraces);
}

// ---- The maps: each value a cell of the real actuator or subaperture grid.

// Cells (column, row) of points on a regular grid, and the grid's size.
function cells(points) {
  const xs = points.map((p) => p[0]), ys = points.map((p) => p[1]);
  const pitch = (v) => {
    const u = Array.from(new Set(v.map((a) => a.toFixed(9)))).map(Number).sort((a, b) => a - b);
    let d = Infinity;
    for (let k = 1; k < u.length; k++) d = Math.min(d, u[k] - u[k - 1]);
    return isFinite(d) && d > 0 ? d : 1;
  };
  const px = pitch(xs), py = pitch(ys);
  const x0 = Math.min(...xs), y0 = Math.min(...ys);
  const at = points.map((p) => [Math.round((p[0] - x0) / px), Math.round((p[1] - y0) / py)]);
  const w = Math.max(...at.map((a) => a[0])) + 1, h = Math.max(...at.map((a) => a[1])) + 1;
  return { at, w, h };
}

let grids = null;
function makeGrids(g) {
  const geo = g.geometry;
  const act = cells(geo.actuator_positions_m);
  const sub = cells(geo.subaperture_origins);
  grids = { act, sub, frame: [g.frame_width, g.frame_height] };
  document.body.dataset.actuators = geo.actuator_positions_m.length;
}

// Diverging colour: −s blue, 0 white, +s red.
function diverging(v, s) {
  const t = Math.max(-1, Math.min(1, v / s));
  return t >= 0 ? [255, Math.round(255 * (1 - t)), Math.round(255 * (1 - t))]
    : [Math.round(255 * (1 + t)), Math.round(255 * (1 + t)), 255];
}

// Values on a grid into a canvas: one pixel a cell, scaled up unsmoothed.
function drawGridMap(id, grid, values, unit) {
  const c = $(id);
  const g = c.getContext("2d");
  if (!values || values.length !== grid.at.length) return false;
  let s = 0;
  for (const v of values) s = Math.max(s, Math.abs(v));
  s = s || 1;
  const img = new ImageData(grid.w, grid.h);
  img.data.fill(0);
  for (let k = 0; k < values.length; k++) {
    const [cx, cy] = grid.at[k];
    // Row 0 at the bottom: +y up, as on the sky.
    const o = 4 * ((grid.h - 1 - cy) * grid.w + cx);
    const [r, gg, b] = diverging(values[k], s);
    img.data[o] = r; img.data[o + 1] = gg; img.data[o + 2] = b; img.data[o + 3] = 255;
  }
  blit(g, c, img);
  $(id + "-scale").textContent = `±${s >= 10 ? s.toFixed(0) : s.toPrecision(2)} ${unit}`;
  return true;
}

// An ImageData into the canvas, scaled to fit, pixels kept square.
const scratch = document.createElement("canvas");
function blit(g, c, img) {
  scratch.width = img.width; scratch.height = img.height;
  scratch.getContext("2d").putImageData(img, 0, 0);
  g.imageSmoothingEnabled = false;
  g.fillStyle = "#eee";
  g.fillRect(0, 0, c.width, c.height);
  const k = Math.min(c.width / img.width, c.height / img.height);
  g.drawImage(scratch, (c.width - k * img.width) / 2, (c.height - k * img.height) / 2, k * img.width, k * img.height);
}

function drawCamera(frame) {
  const c = $("map-camera");
  if (!frame) { $("map-camera-scale").textContent = "no camera stream (its viewer slot is taken, or external hardware)"; return; }
  let max = 1;
  for (const v of frame.pixels) max = Math.max(max, v);
  const img = new ImageData(frame.width, frame.height);
  for (let k = 0; k < frame.pixels.length; k++) {
    const v = Math.round(255 * Math.sqrt(frame.pixels[k] / max));
    img.data[4 * k] = v; img.data[4 * k + 1] = v; img.data[4 * k + 2] = v; img.data[4 * k + 3] = 255;
  }
  blit(c.getContext("2d"), c, img);
  $("map-camera-scale").textContent = `0–${max} ADU (√), binned ${frame.bin}×${frame.bin} from (${frame.origin})`;
}

// Every map from one set of slices; returns the milliseconds it took.
function drawMaps(m) {
  if (!grids) return 0;
  const t = performance.now();
  drawGridMap("map-command", grids.act, m.command_nm, "nm");
  drawGridMap("map-pol", grids.act, m.pol_nm, "nm");
  drawGridMap("map-residual", grids.act, m.residual_nm, "nm");
  const n = grids.sub.at.length;
  if (m.slopes_px && m.slopes_px.length === 2 * n) {
    drawGridMap("map-sx", grids.sub, m.slopes_px.slice(0, n), "px");
    drawGridMap("map-sy", grids.sub, m.slopes_px.slice(n), "px");
  }
  drawCamera(m.camera);
  return performance.now() - t;
}

let pendingMaps = null;
function mapsArrived(m) {
  lastMaps = m;
  pendingMaps = m;
  mapsSeen += 1;
  document.body.dataset.maps = mapsSeen;
  document.body.dataset.mapsFrame = m.frames.pol;
}

// Draw the newest slices once per animation frame at most; the time each
// drawing takes is kept for the browser test (window.pwfcMapTimes).
window.pwfcMapTimes = [];
function mapLoop() {
  if (pendingMaps && grids) {
    const ms = drawMaps(pendingMaps);
    pendingMaps = null;
    window.pwfcMapTimes.push(ms);
    if (window.pwfcMapTimes.length > 600) window.pwfcMapTimes.shift();
    $("maptime").textContent = ms.toFixed(1);
  }
  requestAnimationFrame(mapLoop);
}
window.pwfcDrawMaps = drawMaps;
window.pwfcMakeGrids = makeGrids;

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
  es.addEventListener("status", (e) => {
    showStatus(JSON.parse(e.data));
    if (!grids) loadGeometry();
  });
  es.addEventListener("maps", (e) => mapsArrived(JSON.parse(e.data)));
  loadGeometry();
  loadOnOff();
  requestAnimationFrame(drawTraces);
  requestAnimationFrame(mapLoop);
}

// The on/off experiment of web.onoff_dir: its summary and plots, read
// again every 30 s (a new run in the same directory replaces them).
async function loadOnOff() {
  try {
    const r = await fetch("/api/onoff/summary.md");
    if (r.ok) {
      $("onoff").textContent = await r.text();
      const t = Date.now();
      $("onoff-ts").src = "/api/onoff/timeseries.png?" + t;
      $("onoff-hist").src = "/api/onoff/histogram.png?" + t;
      document.body.dataset.onoff = "shown";
    } else {
      const j = await r.json().catch(() => ({ error: r.statusText }));
      $("onoff").textContent = j.error || "no on/off experiment";
      document.body.dataset.onoff = "none";
    }
  } catch (e) { /* the next try */ }
  setTimeout(loadOnOff, 30000);
}

let asking = false;
async function loadGeometry() {
  if (grids || asking) return;
  asking = true;
  try {
    const r = await fetch("/api/geometry");
    if (r.ok) makeGrids(await r.json());
  } catch (e) { /* the next status tries again */ }
  asking = false;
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
