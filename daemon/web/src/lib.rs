//! `pwfcd web`: a browser view of a running pwfcd.
//!
//! A process of its own, like `pwfcd record`, and for the same reason: what
//! it does (HTTP, JSON, many clients, slow readers) must never share a core
//! or an allocator lock with the real-time thread, and a crash of the view
//! must not touch the loop. Its data comes only from what exists already:
//! the TRS's `PREFIX/trs/metrics` stream (every frame, aggregated here into
//! 100 ms intervals: median and max of the residual from the full stream,
//! not a sample) and the control socket (status once a second, and the
//! operator's mode switch). There is no new path into the real-time thread.
//!
//! Security: it listens on loopback unless `web.bind` says otherwise (then
//! the log warns). Everything is readable without a credential; a change
//! needs the operator credential of `web.token_file` as the `X-Pwfc-Token`
//! header, is a POST (no state changes by GET), and is refused when its
//! Origin is not this server. The change then goes through the control
//! socket, whose own rules (operators, validation) apply to this process's
//! user: the credential decides who may ask the view, the socket what the
//! view may do.

use anyhow::{anyhow, bail, Context};
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use config::Config;
use plumbing::client::Client;
use protocol::control::Command;
use protocol::services::{ControllerMode, FrameMetrics, ServiceNames, Trs};
use serde::Serialize;
use std::collections::VecDeque;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::broadcast;

/// The page and its script, in the binary: the view works offline.
const INDEX_HTML: &str = include_str!("../assets/index.html");
const APP_JS: &str = include_str!("../assets/app.js");

/// Aggregation interval of the traces.
pub const INTERVAL_MS: u64 = 100;
/// Intervals kept for a page that opens (10 minutes).
pub const KEPT_INTERVALS: usize = 6000;
/// The largest request body taken (a mode switch is a few bytes).
pub const MAX_BODY_BYTES: usize = 1024;
/// Period of the live maps (10 Hz): the newest slice of each TRS service.
pub const MAP_INTERVAL_MS: u64 = 100;
/// The camera frame is cropped to the subapertures and binned to at most
/// this many pixels across for the page.
pub const CAMERA_MAX_ACROSS: usize = 64;
/// Entries kept on the filter's timeline.
pub const TIMELINE_ENTRIES: usize = 200;

/// What `pwfcd web` is given besides the configuration.
#[derive(Clone, Debug, Default)]
pub struct WebArgs {
    /// Listen here instead of `web.bind` (port 0: any free port, logged).
    pub bind: Option<SocketAddr>,
    /// The control socket (default: the prefix's).
    pub socket: Option<PathBuf>,
    /// Stop after this many seconds (tests); None: until SIGINT/SIGTERM.
    pub seconds: Option<f64>,
}

/// One 100 ms interval of the metrics stream.
#[derive(Clone, Debug, Serialize)]
pub struct Interval {
    /// The newest frame counter in it.
    pub frame: u64,
    /// CLOCK_MONOTONIC ns of its newest frame's camera timestamp.
    pub t_ns: u64,
    pub frames: u32,
    pub residual_median_nm: f32,
    pub residual_max_nm: f32,
    /// Simulated hardware only (NaN otherwise, null in JSON).
    pub true_median_nm: Option<f32>,
    pub strehl_median: Option<f32>,
    /// The share of its frames the predictor commanded.
    pub predictor_fraction: f32,
    pub compute_p50_us: f32,
    pub compute_p99_us: f32,
    pub deadline_misses: u32,
    pub frames_lost: u64,
    pub wfs_noise_nm: Option<f32>,
}

/// Aggregates frames into [`Interval`]s by their camera timestamps.
#[derive(Default)]
pub struct Aggregator {
    start_ns: Option<u64>,
    residuals: Vec<f32>,
    truths: Vec<f32>,
    strehls: Vec<f32>,
    compute: Vec<f32>,
    predictor: u32,
    misses: u32,
    lost: u64,
    last: Option<FrameMetrics>,
}

fn median(v: &mut [f32]) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    Some(v[v.len() / 2])
}

fn quantile(v: &mut [f32], q: f64) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

impl Aggregator {
    /// Add a frame; returns the interval it closed, if it began a new one.
    pub fn push(&mut self, m: &FrameMetrics) -> Option<Interval> {
        let t = m.header.timestamp_ns;
        let closed = match self.start_ns {
            Some(s) if t >= s + INTERVAL_MS * 1_000_000 || t < s => self.close(),
            _ => None,
        };
        if self.start_ns.is_none() {
            self.start_ns = Some(t);
        }
        self.residuals.push(m.step.residual_rms_nm);
        if m.has_truth != 0 {
            self.truths.push(m.truth.residual_rms_no_tt_nm);
            self.strehls.push(m.truth.strehl_k);
        }
        self.compute.push(m.compute_latency_ns() as f32 / 1e3);
        self.predictor += (m.header.mode == ControllerMode::Predictor as u32) as u32;
        self.misses += m.deadline_missed;
        self.lost += m.frames_lost_before;
        self.last = Some(*m);
        closed
    }

    fn close(&mut self) -> Option<Interval> {
        let last = self.last.take()?;
        let frames = self.residuals.len() as u32;
        let finite = |v: f32| v.is_finite().then_some(v);
        let interval = Interval {
            frame: last.header.frame_counter,
            t_ns: last.header.timestamp_ns,
            frames,
            residual_median_nm: median(&mut self.residuals).unwrap_or(f32::NAN),
            residual_max_nm: self.residuals.iter().cloned().fold(f32::NAN, f32::max),
            true_median_nm: median(&mut self.truths),
            strehl_median: median(&mut self.strehls),
            predictor_fraction: self.predictor as f32 / frames.max(1) as f32,
            compute_p50_us: quantile(&mut self.compute, 0.5),
            compute_p99_us: quantile(&mut self.compute, 0.99),
            deadline_misses: self.misses,
            frames_lost: self.lost,
            wfs_noise_nm: finite(last.wfs_noise_nm),
        };
        self.start_ns = None;
        self.residuals.clear();
        self.truths.clear();
        self.strehls.clear();
        self.compute.clear();
        self.predictor = 0;
        self.misses = 0;
        self.lost = 0;
        Some(interval)
    }
}

/// The newest slices of the TRS services, as the page draws them: nm at
/// each actuator (POL, residual, command), px at each slope, and the camera
/// frame binned [`CAMERA_BIN`] × [`CAMERA_BIN`] (ADU, mean).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Maps {
    /// The frame counter of each slice (they may differ by a frame).
    pub frames: MapFrames,
    pub pol_nm: Vec<f32>,
    pub residual_nm: Vec<f32>,
    pub command_nm: Vec<f32>,
    pub slopes_px: Vec<f32>,
    pub camera: Option<BinnedFrame>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct MapFrames {
    pub pol: Option<u64>,
    pub residual: Option<u64>,
    pub command: Option<u64>,
    pub slopes: Option<u64>,
    pub camera: Option<u64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct BinnedFrame {
    pub width: usize,
    pub height: usize,
    pub bin: usize,
    /// The region of the frame it shows: its top-left pixel (x, y).
    pub origin: [usize; 2],
    pub pixels: Vec<u16>,
}

/// A region of the camera frame (row-major, `stride` pixels a row):
/// top-left (x, y) and size, in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Region {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Region {
    /// The whole of a frame of `(width, height)`.
    pub fn whole(frame: (usize, usize)) -> Region {
        Region {
            x: 0,
            y: 0,
            width: frame.0,
            height: frame.1,
        }
    }

    /// The subapertures' bounding box (`pixels` a side each), within the
    /// frame; the whole frame without any.
    pub fn of_subapertures(
        origins: &[(usize, usize)],
        pixels: usize,
        frame: (usize, usize),
    ) -> Region {
        let whole = Region::whole(frame);
        let (Some(x0), Some(y0)) = (
            origins.iter().map(|o| o.0).min(),
            origins.iter().map(|o| o.1).min(),
        ) else {
            return whole;
        };
        let x1 = origins
            .iter()
            .map(|o| o.0 + pixels)
            .max()
            .unwrap_or(frame.0)
            .min(frame.0);
        let y1 = origins
            .iter()
            .map(|o| o.1 + pixels)
            .max()
            .unwrap_or(frame.1)
            .min(frame.1);
        if x1 <= x0 || y1 <= y0 {
            return whole;
        }
        Region {
            x: x0,
            y: y0,
            width: x1 - x0,
            height: y1 - y0,
        }
    }

    /// The bin that brings it to at most `across` pixels on its longer side.
    pub fn bin_for(&self, across: usize) -> usize {
        self.width.max(self.height).div_ceil(across.max(1)).max(1)
    }
}

/// A region of a camera frame binned `bin` × `bin`: the mean of each whole
/// block, row-major (a last partial block is left out).
pub fn bin_frame(pixels: &[u16], stride: usize, r: Region, bin: usize) -> BinnedFrame {
    let (w, h) = (r.width / bin, r.height / bin);
    let mut out = vec![0u16; w * h];
    for (i, o) in out.iter_mut().enumerate() {
        let (bx, by) = (i % w, i / w);
        let mut sum = 0u32;
        for y in r.y + by * bin..r.y + (by + 1) * bin {
            for x in r.x + bx * bin..r.x + (bx + 1) * bin {
                sum += pixels[y * stride + x] as u32;
            }
        }
        *o = (sum / (bin * bin) as u32) as u16;
    }
    BinnedFrame {
        width: w,
        height: h,
        bin,
        origin: [r.x, r.y],
        pixels: out,
    }
}

/// Values rounded for the page (`step` apart: 0.1 nm, 0.001 px): a third
/// of the bytes of full f32 text, below anything a colour shows.
fn rounded(v: &[f32], step: f64) -> Vec<f32> {
    // In f64, so the result is the float nearest the rounded decimal (whose
    // shortest text is that decimal).
    v.iter()
        .map(|&x| ((x as f64 / step).round() * step) as f32)
        .collect()
}

/// One line of the filter's life, from successive statuses.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TimelineEntry {
    /// Seconds since the Unix epoch when this view saw it.
    pub unix_s: f64,
    /// "swap", "rejected", "revert", "frozen", "thawed", "first".
    pub kind: &'static str,
    pub text: String,
    /// The filter's validation score (swaps).
    pub score: Option<f64>,
    pub build_seconds: Option<f64>,
}

/// What changed in the filter's life between two statuses.
pub fn timeline_entries(
    old: Option<&protocol::control::Status>,
    new: &protocol::control::Status,
    unix_s: f64,
) -> Vec<TimelineEntry> {
    let mut out = Vec::new();
    let entry = |kind, text: String| TimelineEntry {
        unix_s,
        kind,
        text,
        score: None,
        build_seconds: None,
    };
    let old_id = old.and_then(|o| o.filter.as_ref().map(|f| f.id));
    if let Some(f) = &new.filter {
        if old_id != Some(f.id) {
            let kind = if old.is_none() { "first" } else { "swap" };
            let what = if old.is_none() {
                format!("filter {} in service (seen at start)", f.id)
            } else {
                format!("filter {} in service", f.id)
            };
            out.push(TimelineEntry {
                score: Some(f.score),
                build_seconds: Some(f.build_seconds),
                ..entry(
                    kind,
                    format!(
                        "{what}: built in {:.1} s, {}, n = {}, α = {:e}{}",
                        f.build_seconds,
                        f.validation,
                        f.history,
                        f.alpha_relative,
                        new.law.chosen.as_ref().map_or(String::new(), |c| format!(
                            ", predictor g = {}, m = {}",
                            c.gain, c.mix
                        ))
                    ),
                )
            });
        }
    }
    if let Some(o) = old {
        if new.worker.rejected > o.worker.rejected {
            out.push(entry(
                "rejected",
                new.worker
                    .last_rejection
                    .clone()
                    .unwrap_or_else(|| "a build was rejected".into()),
            ));
        }
        let reverts =
            |s: &protocol::control::Status| s.supervisor.as_ref().map_or(0, |v| v.reverts);
        if reverts(new) > reverts(o) {
            out.push(entry(
                "revert",
                new.supervisor
                    .as_ref()
                    .and_then(|v| v.last_revert.clone())
                    .unwrap_or_else(|| "the supervisor put the integrator back".into()),
            ));
        }
        if new.worker.frozen != o.worker.frozen {
            out.push(if new.worker.frozen {
                entry("frozen", "rebuilds frozen".into())
            } else {
                entry("thawed", "rebuilds thawed".into())
            });
        }
    }
    out
}

/// What the handlers share.
struct Shared {
    intervals: Mutex<VecDeque<Interval>>,
    /// The newest maps as JSON (None before the first slices).
    maps: Mutex<Option<String>>,
    /// The geometry from the control socket's `geometry`, as JSON.
    geometry: Mutex<Option<serde_json::Value>>,
    timeline: Mutex<VecDeque<TimelineEntry>>,
    /// The camera frame's part the subapertures cover (from the geometry).
    camera_region: Mutex<Option<Region>>,
    /// The last status as JSON, or why there is none.
    status: Mutex<Result<serde_json::Value, String>>,
    events: broadcast::Sender<String>,
    token: Option<String>,
    prefix: String,
    socket: Option<PathBuf>,
    bound: SocketAddr,
    /// web.onoff_dir, checked at start (None: no experiment on the page).
    onoff_dir: Option<PathBuf>,
}

/// The files of an on/off experiment the page may show, and their limits.
pub const ONOFF_FILES: [(&str, &str, u64); 3] = [
    ("summary.md", "text/markdown; charset=utf-8", 256 * 1024),
    ("timeseries.png", "image/png", 8 * 1024 * 1024),
    ("histogram.png", "image/png", 8 * 1024 * 1024),
];

/// Read the operator credential: a regular file of ours (not a link), not
/// readable by others, holding 16 characters or more.
pub fn read_token(path: &std::path::Path) -> anyhow::Result<String> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(path)
        .with_context(|| {
            format!(
                "web.token_file {}: cannot open it (a link is refused)",
                path.display()
            )
        })?;
    let meta = f.metadata()?;
    if !meta.is_file() {
        bail!("web.token_file {} is not a regular file", path.display());
    }
    if meta.mode() & 0o004 != 0 {
        bail!(
            "web.token_file {} is readable by every user (mode {:o}): chmod o-r it",
            path.display(),
            meta.mode() & 0o777
        );
    }
    if meta.len() > 4096 {
        bail!(
            "web.token_file {} is larger than a credential",
            path.display()
        );
    }
    let mut text = String::new();
    use std::io::Read;
    (&f).read_to_string(&mut text)
        .with_context(|| format!("web.token_file {} is not text", path.display()))?;
    let token = text.trim().to_string();
    if token.len() < 16 || token.chars().any(|c| c.is_whitespace() || c.is_control()) {
        bail!(
            "web.token_file {} must hold one credential of 16 characters or more (e.g. `openssl rand -hex 16`)",
            path.display()
        );
    }
    Ok(token)
}

/// Equal in time independent of where they differ.
fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

/// `pwfcd web`: serve until a signal (or `seconds`).
pub fn serve(cfg: &Config, a: &WebArgs) -> anyhow::Result<()> {
    let bind = match a.bind {
        Some(b) => b,
        None => cfg
            .web
            .bind_addr()
            .ok_or_else(|| anyhow!("web.bind {:?} is not an address", cfg.web.bind))?,
    };
    if !bind.ip().is_loopback() {
        tracing::warn!(%bind, "the web view listens beyond this host: anyone who reaches {bind} reads the loop (changes still need the credential)");
    }
    let token = match cfg.web.token_file.as_str() {
        "" => {
            tracing::info!("no web.token_file: the view is read-only");
            None
        }
        p => Some(read_token(std::path::Path::new(p))?),
    };
    let onoff_dir = match cfg.web.onoff_dir.as_str() {
        "" => None,
        d => {
            // Its files are served as they are: no other user may prepare them.
            plumbing::outputs::trusted_dir(std::path::Path::new(d), "web.onoff_dir")?;
            Some(PathBuf::from(d))
        }
    };
    plumbing::iox::init(&cfg.service, plumbing::iox::Role::Reader)?;
    let stop = Arc::new(AtomicBool::new(false));
    let (events, _) = broadcast::channel(256);
    let listener = std::net::TcpListener::bind(bind)
        .with_context(|| format!("cannot listen on {bind} (web.bind): is another view running?"))?;
    listener.set_nonblocking(true)?;
    let bound = listener.local_addr()?;
    let shared = Arc::new(Shared {
        intervals: Mutex::new(VecDeque::with_capacity(KEPT_INTERVALS)),
        maps: Mutex::new(None),
        geometry: Mutex::new(None),
        timeline: Mutex::new(VecDeque::with_capacity(TIMELINE_ENTRIES)),
        camera_region: Mutex::new(None),
        status: Mutex::new(Err("no status yet".into())),
        events,
        token,
        prefix: cfg.service.prefix.clone(),
        // --socket, else control.socket, else the prefix's default paths.
        socket: a.socket.clone().or_else(|| {
            (!cfg.control.socket.is_empty()).then(|| PathBuf::from(&cfg.control.socket))
        }),
        bound,
        onoff_dir,
    });
    let metrics = {
        let (cfg, shared, stop) = (cfg.clone(), shared.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-web-metrics".into())
            .spawn(move || {
                if let Err(e) = follow_metrics(&cfg, &shared, &stop) {
                    tracing::error!(error = %format!("{e:#}"), "the metrics stream stopped: the traces stop");
                }
            })?
    };
    let maps = {
        let (cfg, shared, stop) = (cfg.clone(), shared.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-web-maps".into())
            .spawn(move || {
                if let Err(e) = follow_maps(&cfg, &shared, &stop) {
                    tracing::error!(error = %format!("{e:#}"), "the TRS slices stopped: the maps stop");
                }
            })?
    };
    let status = {
        let (shared, stop) = (shared.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-web-status".into())
            .spawn(move || follow_status(&shared, &stop))?
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    tracing::info!(url = %format!("http://{bound}/"), prefix = %shared.prefix, "web view serving; SIGINT or SIGTERM stops it");
    let result = runtime.block_on(async {
        let listener = tokio::net::TcpListener::from_std(listener)?;
        let app = router(shared.clone());
        let seconds = a.seconds;
        let until = async move {
            match seconds {
                Some(s) => tokio::time::sleep(Duration::from_secs_f64(s)).await,
                None => {
                    let mut term =
                        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                            .expect("a SIGTERM handler");
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {},
                        _ = term.recv() => {},
                    }
                }
            }
        };
        // Event streams never end by themselves: a second after the stop,
        // the connections still open are closed.
        let stopping = Arc::new(tokio::sync::Notify::new());
        let told = stopping.clone();
        let server = axum::serve(listener, app).with_graceful_shutdown(async move {
            until.await;
            told.notify_one();
        });
        tokio::select! {
            r = server => r.map_err(|e| anyhow!("the web server failed: {e}")),
            _ = async {
                stopping.notified().await;
                tokio::time::sleep(Duration::from_secs(1)).await;
            } => {
                tracing::info!("event streams still open closed");
                Ok(())
            }
        }
    });
    stop.store(true, Ordering::Relaxed);
    let _ = metrics.join();
    let _ = maps.join();
    let _ = status.join();
    tracing::info!("web view stopped");
    result
}

fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/app.js", get(app_js))
        .route("/api/status", get(status))
        .route("/api/trace", get(trace))
        .route("/api/events", get(events))
        .route("/api/maps", get(maps))
        .route("/api/geometry", get(geometry))
        .route("/api/timeline", get(timeline))
        .route("/api/onoff/{file}", get(onoff))
        .route("/api/mode", post(set_mode))
        .route("/api/action", post(action))
        .route("/api/set", post(set))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(shared)
}

/// Headers every page and answer carries: no framing, no sniffing, the
/// page's own scripts only.
fn hardened(mut r: Response) -> Response {
    let h = r.headers_mut();
    h.insert(header::X_FRAME_OPTIONS, "DENY".parse().unwrap());
    h.insert(header::X_CONTENT_TYPE_OPTIONS, "nosniff".parse().unwrap());
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; frame-ancestors 'none'"
            .parse()
            .unwrap(),
    );
    h.insert(header::CACHE_CONTROL, "no-store".parse().unwrap());
    r
}

async fn index() -> Response {
    hardened(
        (
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            INDEX_HTML,
        )
            .into_response(),
    )
}

async fn app_js() -> Response {
    hardened(
        (
            [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
            APP_JS,
        )
            .into_response(),
    )
}

/// An error answer: status and a sentence that says what to fix.
fn refuse(code: StatusCode, why: impl Into<String>) -> Response {
    hardened(
        (
            code,
            Json(serde_json::json!({ "ok": false, "error": why.into() })),
        )
            .into_response(),
    )
}

async fn status(State(s): State<Arc<Shared>>) -> Response {
    match &*s.status.lock().unwrap() {
        Ok(v) => hardened(Json(v.clone()).into_response()),
        Err(e) => refuse(StatusCode::SERVICE_UNAVAILABLE, e.clone()),
    }
}

async fn trace(State(s): State<Arc<Shared>>) -> Response {
    let all: Vec<Interval> = s.intervals.lock().unwrap().iter().cloned().collect();
    hardened(Json(all).into_response())
}

async fn maps(State(s): State<Arc<Shared>>) -> Response {
    match s.maps.lock().unwrap().clone() {
        Some(m) => hardened(([(header::CONTENT_TYPE, "application/json")], m).into_response()),
        None => refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "no TRS slices yet: is the daemon running?",
        ),
    }
}

async fn geometry(State(s): State<Arc<Shared>>) -> Response {
    match s.geometry.lock().unwrap().clone() {
        Some(g) => hardened(Json(g).into_response()),
        None => refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "no geometry yet: is the daemon running?",
        ),
    }
}

async fn timeline(State(s): State<Arc<Shared>>) -> Response {
    let all: Vec<TimelineEntry> = s.timeline.lock().unwrap().iter().cloned().collect();
    hardened(Json(all).into_response())
}

/// A file of the on/off experiment of web.onoff_dir, read now: only the
/// names of [`ONOFF_FILES`], regular files within their limits.
async fn onoff(
    State(s): State<Arc<Shared>>,
    axum::extract::Path(file): axum::extract::Path<String>,
) -> Response {
    let Some(dir) = &s.onoff_dir else {
        return refuse(
            StatusCode::NOT_FOUND,
            "no on/off experiment: set web.onoff_dir to the --out of one",
        );
    };
    let Some(&(name, kind, limit)) = ONOFF_FILES.iter().find(|f| f.0 == file) else {
        return refuse(
            StatusCode::NOT_FOUND,
            format!(
                "{file:?} is not a file of an on/off experiment (one of {})",
                ONOFF_FILES.map(|f| f.0).join(", ")
            ),
        );
    };
    let path = dir.join(name);
    match tokio::task::spawn_blocking(move || telemetry::inputs::read_regular(&path, limit)).await {
        Ok(Ok(bytes)) => hardened(([(header::CONTENT_TYPE, kind)], bytes).into_response()),
        Ok(Err(e)) => refuse(StatusCode::NOT_FOUND, format!("{e:#}")),
        Err(e) => refuse(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn events(
    State(s): State<Arc<Shared>>,
) -> Sse<impl futures_util::Stream<Item = Result<Event, std::convert::Infallible>>> {
    use futures_util::StreamExt;
    // A slow reader lags and skips events (counted by the channel); it
    // never holds the aggregation back.
    let rx = tokio_stream::wrappers::BroadcastStream::new(s.events.subscribe());
    let stream = rx.filter_map(|m| async move {
        m.ok().map(|line| {
            let (kind, data) = line.split_once('\n').unwrap_or(("interval", &line));
            Ok(Event::default().event(kind).data(data))
        })
    });
    Sse::new(stream).keep_alive(KeepAlive::default())
}

/// What every change must carry: this view's origin (when the browser
/// says one) and the operator credential; then its JSON body.
#[allow(clippy::result_large_err)]
fn guard(s: &Shared, headers: &HeaderMap, body: &[u8]) -> Result<serde_json::Value, Response> {
    // Same origin: a page of another site cannot make a browser ask.
    if let Some(origin) = headers.get(header::ORIGIN) {
        let own = [
            format!("http://{}", s.bound),
            format!("http://localhost:{}", s.bound.port()),
        ];
        let host = headers
            .get(header::HOST)
            .and_then(|h| h.to_str().ok())
            .map(|h| format!("http://{h}"));
        let o = origin.to_str().unwrap_or("");
        if !own.iter().any(|x| x == o) && host.as_deref() != Some(o) {
            return Err(refuse(
                StatusCode::FORBIDDEN,
                format!("a request from origin {o:?} is not this view's"),
            ));
        }
    }
    let Some(token) = &s.token else {
        return Err(refuse(
            StatusCode::FORBIDDEN,
            "this view is read-only: set web.token_file to let operators change the loop",
        ));
    };
    let given = headers.get("x-pwfc-token").and_then(|v| v.to_str().ok());
    if !given.is_some_and(|g| same_secret(g, token)) {
        return Err(refuse(
            StatusCode::FORBIDDEN,
            "changes need the operator credential (web.token_file) as the X-Pwfc-Token header",
        ));
    }
    serde_json::from_slice(body).map_err(|e| {
        refuse(
            StatusCode::BAD_REQUEST,
            format!("the body is not JSON: {e}"),
        )
    })
}

/// Send one command through the control socket; the daemon's refusal
/// (its validation, said as pwfcctl says it) is a 409.
async fn forward(s: &Shared, command: Command) -> Response {
    let (prefix, socket) = (s.prefix.clone(), s.socket.clone());
    let reply = tokio::task::spawn_blocking(move || {
        let mut c = Client::connect(socket.as_deref(), &prefix, 5.0)?;
        c.call(&command)
    })
    .await;
    match reply {
        Ok(Ok(result)) => {
            hardened(Json(serde_json::json!({ "ok": true, "result": result })).into_response())
        }
        Ok(Err(e)) => refuse(StatusCode::CONFLICT, e.to_string()),
        Err(e) => refuse(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

/// A change: the guard, the body read into one control command by
/// `parse` (its refusal a 400 naming what is wrong), and the command sent.
async fn change(
    s: &Shared,
    headers: &HeaderMap,
    body: &[u8],
    parse: fn(&serde_json::Value) -> Result<Command, String>,
) -> Response {
    let v = match guard(s, headers, body) {
        Ok(v) => v,
        Err(r) => return r,
    };
    match parse(&v) {
        Ok(command) => forward(s, command).await,
        Err(why) => refuse(StatusCode::BAD_REQUEST, why),
    }
}

/// POST /api/mode {"mode": "predictor" | "integrator"} with X-Pwfc-Token.
async fn set_mode(
    State(s): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    change(&s, &headers, &body, mode_command).await
}

fn mode_command(v: &serde_json::Value) -> Result<Command, String> {
    let mode = match v.get("mode").and_then(|m| m.as_str()) {
        Some("predictor") => ControllerMode::Predictor,
        Some("integrator") => ControllerMode::Integrator,
        Some(other) => {
            return Err(format!(
                "mode {other:?} is not one: \"predictor\" or \"integrator\""
            ))
        }
        None => return Err("the body needs {\"mode\": \"predictor\" | \"integrator\"}".into()),
    };
    Ok(Command::Mode { mode })
}

/// The actions of POST /api/action, as pwfcctl names them.
const ACTIONS: [&str; 6] = [
    "rebuild",
    "freeze",
    "thaw",
    "open-loop",
    "close-loop",
    "flatten",
];

/// POST /api/action {"action": "rebuild" | "freeze" | "thaw" | "open-loop"
/// | "close-loop" | "flatten"} with X-Pwfc-Token.
async fn action(
    State(s): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    change(&s, &headers, &body, action_command).await
}

fn action_command(v: &serde_json::Value) -> Result<Command, String> {
    Ok(match v.get("action").and_then(|a| a.as_str()) {
        Some("rebuild") => Command::Rebuild,
        Some("freeze") => Command::Freeze,
        Some("thaw") => Command::Thaw,
        Some("open-loop") => Command::OpenLoop,
        Some("close-loop") => Command::CloseLoop,
        Some("flatten") => Command::Flatten,
        other => {
            return Err(format!(
                "action {:?} is not one of {}",
                other.unwrap_or(""),
                ACTIONS.join(", ")
            ))
        }
    })
}

/// POST /api/set {"key": "predictor.mix", "value": 0.4} with X-Pwfc-Token:
/// any run-time setting, validated by the daemon as `pwfcctl set` is.
async fn set(
    State(s): State<Arc<Shared>>,
    headers: HeaderMap,
    body: axum::body::Bytes,
) -> Response {
    change(&s, &headers, &body, set_command).await
}

fn set_command(v: &serde_json::Value) -> Result<Command, String> {
    let (Some(key), Some(value)) = (v.get("key").and_then(|k| k.as_str()), v.get("value")) else {
        return Err("the body needs {\"key\": \"section.name\", \"value\": …}".into());
    };
    if key.len() > 64 {
        return Err("that is not a setting's name".into());
    }
    Ok(Command::Set {
        key: key.to_string(),
        value: value.clone(),
    })
}

/// Subscribe to the metrics stream (waiting for the daemon) and aggregate.
fn follow_metrics(cfg: &Config, shared: &Shared, stop: &AtomicBool) -> anyhow::Result<()> {
    let names = ServiceNames::new(&cfg.service.prefix);
    let node = plumbing::iox::node(&format!("pwfc-web:{}:{}", names.prefix, std::process::id()))?;
    let name = names.trs(Trs::Metrics);
    let factory = loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        match plumbing::iox::open_existing::<FrameMetrics, ()>(&node, &name)? {
            Some(f) => break f,
            None => std::thread::sleep(Duration::from_millis(200)),
        }
    };
    let sub =
        plumbing::iox::subscriber(&factory, cfg.service.subscriber_buffer_frames as usize, 0)?;
    tracing::info!(service = %name, "following the metrics");
    let mut agg = Aggregator::default();
    while !stop.load(Ordering::Relaxed) {
        let mut any = false;
        while let Some(sample) = sub.receive().map_err(|e| anyhow!("metrics: {e:?}"))? {
            any = true;
            if let Some(i) = agg.push(sample.payload()) {
                let line = format!("interval\n{}", serde_json::to_string(&i)?);
                {
                    let mut kept = shared.intervals.lock().unwrap();
                    if kept.len() == KEPT_INTERVALS {
                        kept.pop_front();
                    }
                    kept.push_back(i);
                }
                let _ = shared.events.send(line);
            }
        }
        if !any {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(())
}

/// The newest slice of pol, residual, slopes and commands, and the camera
/// frame, every [`MAP_INTERVAL_MS`]: each subscriber keeps two samples
/// (the TRS overwrites the oldest: this view never holds the loop back)
/// and only the newest is read. The camera's one viewer slot may be taken:
/// the maps then go on without it.
fn follow_maps(cfg: &Config, shared: &Shared, stop: &AtomicBool) -> anyhow::Result<()> {
    use protocol::services::FrameInfo;
    use protocol::services::TelemetryHeader;
    use protocol::{CameraFrame, CommandHeader};
    let names = ServiceNames::new(&cfg.service.prefix);
    let node = plumbing::iox::node(&format!(
        "pwfc-web-maps:{}:{}",
        names.prefix,
        std::process::id()
    ))?;
    // The TRS makes its services one after another: wait for all four.
    let (pol, residual, slopes, commands) = loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let values = |t: Trs| {
            plumbing::iox::open_existing_slice::<f32, TelemetryHeader>(&node, &names.trs(t))
        };
        let opened = (
            values(Trs::Pol)?,
            values(Trs::Residual)?,
            values(Trs::Slopes)?,
            plumbing::iox::open_existing_slice::<f32, CommandHeader>(
                &node,
                &names.trs(Trs::Commands),
            )?,
        );
        if let (Some(p), Some(r), Some(s), Some(c)) = opened {
            break (
                plumbing::iox::subscriber(&p, 2, 0)?,
                plumbing::iox::subscriber(&r, 2, 0)?,
                plumbing::iox::subscriber(&s, 2, 0)?,
                plumbing::iox::subscriber(&c, 2, 0)?,
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let camera = match plumbing::iox::open_existing::<CameraFrame, FrameInfo>(
        &node,
        &names.camera_frames(),
    ) {
        Ok(Some(f)) => match plumbing::iox::subscriber(&f, 2, 0) {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::warn!(error = %format!("{e:#}"), "no camera map: the camera's viewer slot is taken");
                None
            }
        },
        _ => None,
    };
    tracing::info!(
        camera = camera.is_some(),
        "following the TRS slices for the maps"
    );
    let mut maps = Maps::default();
    while !stop.load(Ordering::Relaxed) {
        // Drain each, keeping the newest.
        macro_rules! newest {
            ($sub:expr, $frames:expr, $values:expr, $step:expr, $counter:expr) => {
                let mut last = None;
                while let Some(sample) = $sub.receive().map_err(|e| anyhow!("TRS: {e:?}"))? {
                    last = Some(sample);
                }
                if let Some(sample) = last {
                    $frames = Some($counter(sample.user_header()));
                    $values = rounded(sample.payload(), $step);
                }
            };
        }
        newest!(
            pol,
            maps.frames.pol,
            maps.pol_nm,
            0.1,
            |h: &TelemetryHeader| h.frame_counter
        );
        newest!(
            residual,
            maps.frames.residual,
            maps.residual_nm,
            0.1,
            |h: &TelemetryHeader| h.frame_counter
        );
        newest!(
            slopes,
            maps.frames.slopes,
            maps.slopes_px,
            0.001,
            |h: &TelemetryHeader| h.frame_counter
        );
        newest!(
            commands,
            maps.frames.command,
            maps.command_nm,
            0.1,
            |h: &CommandHeader| h.frame_counter
        );
        if let Some(cam) = &camera {
            let mut last = None;
            while let Some(sample) = cam.receive().map_err(|e| anyhow!("camera: {e:?}"))? {
                last = Some(sample);
            }
            if let Some(f) = last {
                let frame = f.payload();
                // The subapertures' part of the frame, once the geometry is known.
                let frame_size = (frame.width as usize, frame.height as usize);
                let region = shared
                    .camera_region
                    .lock()
                    .unwrap()
                    .unwrap_or(Region::whole(frame_size));
                // A frame its region does not fit (another size than the
                // camera announced: the loop refuses it too) is not drawn.
                let fits = frame_size.0 * frame_size.1 <= protocol::MAX_FRAME_PIXELS
                    && region.x + region.width <= frame_size.0
                    && region.y + region.height <= frame_size.1;
                if fits {
                    maps.frames.camera = Some(frame.frame_counter);
                    maps.camera = Some(bin_frame(
                        frame.image(),
                        frame_size.0,
                        region,
                        region.bin_for(CAMERA_MAX_ACROSS),
                    ));
                }
            }
        }
        if maps.frames.pol.is_some() {
            let json = serde_json::to_string(&maps)?;
            let _ = shared.events.send(format!("maps\n{json}"));
            *shared.maps.lock().unwrap() = Some(json);
        }
        std::thread::sleep(Duration::from_millis(MAP_INTERVAL_MS));
    }
    Ok(())
}

/// The daemon's status once a second, through its control socket; the
/// geometry once a connection; the filter's timeline from their differences.
fn follow_status(shared: &Shared, stop: &AtomicBool) {
    let mut client: Option<Client> = None;
    let mut previous: Option<protocol::control::Status> = None;
    while !stop.load(Ordering::Relaxed) {
        let got = (|| -> Result<serde_json::Value, String> {
            if client.is_none() {
                let mut c = Client::connect(shared.socket.as_deref(), &shared.prefix, 2.0)
                    .map_err(|e| e.to_string())?;
                let g = c.call(&Command::Geometry).map_err(|e| e.to_string())?;
                if let Ok(w) =
                    serde_json::from_value::<protocol::hardware::WfsGeometry>(g["geometry"].clone())
                {
                    *shared.camera_region.lock().unwrap() = Some(Region::of_subapertures(
                        &w.subaperture_origins,
                        w.pixels_per_subaperture,
                        (w.camera.width, w.camera.height),
                    ));
                }
                *shared.geometry.lock().unwrap() = Some(g);
                client = Some(c);
            }
            let c = client.as_mut().expect("connected above");
            let status = c.status().map_err(|e| e.to_string())?;
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64());
            let entries = timeline_entries(previous.as_ref(), &status, now);
            if !entries.is_empty() {
                let mut kept = shared.timeline.lock().unwrap();
                for e in entries {
                    if kept.len() == TIMELINE_ENTRIES {
                        kept.pop_front();
                    }
                    kept.push_back(e);
                }
            }
            let mut v = serde_json::to_value(&status).map_err(|e| e.to_string())?;
            v["text"] = serde_json::Value::String(protocol::render::table(&status));
            v["timeline"] = serde_json::to_value(&*shared.timeline.lock().unwrap())
                .map_err(|e| e.to_string())?;
            previous = Some(status);
            Ok(v)
        })();
        if got.is_err() {
            client = None;
        }
        if let Ok(v) = &got {
            let _ = shared.events.send(format!("status\n{v}"));
        }
        *shared.status.lock().unwrap() = got;
        std::thread::sleep(Duration::from_millis(1000));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(k: u64, t_ns: u64, residual: f32, mode: ControllerMode) -> FrameMetrics {
        let mut m = FrameMetrics::default();
        m.header.frame_counter = k;
        m.header.timestamp_ns = t_ns;
        m.header.mode = mode as u32;
        m.step.residual_rms_nm = residual;
        m.frame_available_ns = t_ns + 1_000;
        m.command_published_ns = t_ns + 21_000;
        m.wfs_noise_nm = f32::NAN;
        m
    }

    /// 1 kHz frames into 100 ms intervals: each holds its 100 frames, its
    /// median and max are those of the frames themselves (sorted the slow
    /// way), and the predictor's share counts its frames.
    #[test]
    fn intervals_hold_every_frame_and_their_true_median_and_max() {
        let mut agg = Aggregator::default();
        let residual = |k: u64| ((k * 7919) % 97) as f32 + 10.0;
        let mut out = Vec::new();
        for k in 0..1001u64 {
            let mode = if k % 100 < 25 {
                ControllerMode::Predictor
            } else {
                ControllerMode::Integrator
            };
            if let Some(i) = agg.push(&frame(k, 5_000_000_000 + k * 1_000_000, residual(k), mode)) {
                out.push(i);
            }
        }
        assert_eq!(out.len(), 10);
        for (n, i) in out.iter().enumerate() {
            assert_eq!(i.frames, 100);
            let mut v: Vec<f32> = (n as u64 * 100..(n as u64 + 1) * 100)
                .map(residual)
                .collect();
            v.sort_by(f32::total_cmp);
            assert_eq!(i.residual_median_nm, v[50]);
            assert_eq!(i.residual_max_nm, v[99]);
            assert_eq!(i.frame, n as u64 * 100 + 99);
            assert!((i.predictor_fraction - 0.25).abs() < 1e-6);
            assert!((i.compute_p50_us - 20.0).abs() < 1e-3);
            assert_eq!(i.true_median_nm, None);
            assert_eq!(i.wfs_noise_nm, None);
        }
    }

    /// Binning: each output pixel is the mean of its block, here of a
    /// frame whose pixel is x + 10·y (a block's mean is its centre's value).
    #[test]
    fn a_binned_frame_holds_the_mean_of_each_block() {
        let (w, h) = (240usize, 240usize);
        let pixels: Vec<u16> = (0..w * h).map(|i| (i % w + 10 * (i / w)) as u16).collect();
        let whole = Region::whole((w, h));
        assert_eq!(whole.bin_for(64), 4);
        let b = bin_frame(&pixels, w, whole, 4);
        assert_eq!((b.width, b.height, b.pixels.len()), (60, 60, 3600));
        for (i, &v) in b.pixels.iter().enumerate() {
            let (bx, by) = (i % 60, i / 60);
            // Mean of x over 4bx..4bx+4 is 4bx + 1.5; of 10y likewise: floor of the sum / 16.
            let want = ((4 * bx) as f64 + 1.5 + 10.0 * ((4 * by) as f64 + 1.5)).floor() as u16;
            assert_eq!(v, want, "block ({bx}, {by})");
        }
        // A region: the subapertures' box, its blocks from its own corner.
        let r = Region::of_subapertures(&[(80, 40), (92, 40), (80, 52)], 12, (w, h));
        assert_eq!(
            r,
            Region {
                x: 80,
                y: 40,
                width: 24,
                height: 24
            }
        );
        assert_eq!(r.bin_for(64), 1);
        let b = bin_frame(&pixels, w, r, 2);
        assert_eq!((b.width, b.height, b.origin), (12, 12, [80, 40]));
        assert_eq!(
            b.pixels[0],
            (80.0f64 + 0.5 + 10.0 * (40.0 + 0.5)).floor() as u16
        );
        assert_eq!(Region::of_subapertures(&[], 12, (w, h)), whole);
    }

    /// The timeline from successive statuses: the first filter seen, a
    /// swap, a rejection with its reason, a revert with its sentence, a
    /// freeze; nothing when nothing changed.
    #[test]
    fn the_timeline_says_what_changed_in_the_filters_life() {
        use protocol::control::{FilterStatus, Status, SupervisorStatus};
        let with = |id: u64, rejected: u64, reverts: u64, frozen: bool| Status {
            filter: Some(FilterStatus {
                id,
                score: 0.5,
                build_seconds: 2.0,
                validation: "fine".into(),
                ..Default::default()
            }),
            worker: protocol::control::WorkerStatus {
                rejected,
                last_rejection: Some("too noisy".into()),
                frozen,
                ..Default::default()
            },
            supervisor: Some(SupervisorStatus {
                reverts,
                last_revert: Some("residual ratio 1.3".into()),
                ..Default::default()
            }),
            ..Default::default()
        };
        let a = with(1, 0, 0, false);
        let first = timeline_entries(None, &a, 1.0);
        assert_eq!(first.len(), 1);
        assert_eq!((first[0].kind, first[0].score), ("first", Some(0.5)));
        assert!(timeline_entries(Some(&a), &a, 2.0).is_empty());
        let b = with(2, 1, 1, true);
        let kinds: Vec<&str> = timeline_entries(Some(&a), &b, 3.0)
            .iter()
            .map(|e| e.kind)
            .collect();
        assert_eq!(kinds, ["swap", "rejected", "revert", "frozen"]);
        let texts: Vec<String> = timeline_entries(Some(&a), &b, 3.0)
            .into_iter()
            .map(|e| e.text)
            .collect();
        assert!(texts[0].starts_with("filter 2 in service"), "{}", texts[0]);
        assert_eq!(texts[1], "too noisy");
        assert_eq!(texts[2], "residual ratio 1.3");
    }

    #[test]
    fn secrets_compare_whole() {
        assert!(same_secret("abcdefghijklmnop", "abcdefghijklmnop"));
        assert!(!same_secret("abcdefghijklmnop", "abcdefghijklmnoq"));
        assert!(!same_secret("abcdefghijklmnop", "abcdefghijklmno"));
        assert!(!same_secret("", "a"));
    }
}
