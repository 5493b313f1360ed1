//! The control socket's messages: newline-delimited JSON over a Unix domain
//! socket, one socket per daemon (per `service.prefix`).
//!
//! A request is one JSON object on one line:
//!
//! ```text
//! {"v": 1, "id": 7, "cmd": "set", "key": "predictor.mix", "value": 0.4}
//! ```
//!
//! and every reply carries the request's id:
//!
//! ```text
//! {"v": 1, "id": 7, "ok": true, "result": {...}}
//! {"v": 1, "id": 7, "ok": false, "error": {"code": "refused", "message": "..."}}
//! ```
//!
//! `subscribe` answers with one reply and then a stream of replies with the
//! same id and `"event": "status"` until the client disconnects. This module
//! parses and formats only (the frame and the command, mini-redis's way); the
//! daemon maps a command onto the loop, the server moves the bytes.

use crate::services::ControllerMode;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The version of these messages; a request with another `v` is refused.
pub const PROTOCOL_VERSION: u32 = 1;

/// The longest request line the server reads; a longer one is refused and
/// the connection closed.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// A real-time thread silent for longer than this is stalled (it turns at
/// least every 20 ms, waiting for a frame or not).
pub const RT_STALL_S: f64 = 0.5;

impl Status {
    /// The real-time thread has stopped turning (hung, or dead).
    pub fn rt_stalled(&self) -> bool {
        self.rt_silent_s > RT_STALL_S
    }
}

/// Environment variable naming the socket, for pwfcctl and the daemon alike.
pub const SOCKET_ENV: &str = "PWFC_SOCKET";

/// What a client asks for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Command {
    /// Everything an operator looks at ([`Status`]).
    Status,
    /// Switch integrator ↔ predictor (refused when no validated filter fits).
    Mode { mode: ControllerMode },
    /// One run-time setting, or all of them without a key.
    Get {
        #[serde(default)]
        key: Option<String>,
    },
    /// Change a run-time setting (validated as the config file is).
    Set {
        key: String,
        value: serde_json::Value,
    },
    /// Build a new filter now.
    Rebuild,
    /// Stop the automatic rebuilds (a `rebuild` still builds).
    Freeze,
    /// Resume the automatic rebuilds.
    Thaw,
    /// Write the filter in service as PATH.npy, PATH.bias.npy, PATH.json.
    SaveFilter { path: String },
    /// Validate a filter file on live POL and put it in service if it passes.
    LoadFilter { path: String },
    /// A filter a remote trainer built (`pwfcd link serve` hands it over
    /// as a file of its own): validated like `load-filter`, refused unless
    /// predictor.trainer takes remote filters; `from` names the trainer.
    OfferFilter { path: String, from: String },
    /// The link's status (`pwfcd link serve`, each half second): status
    /// shows the last.
    LinkReport { link: Box<crate::link::LinkStatus> },
    /// Hold the mirrors flat and stop integrating.
    OpenLoop,
    /// Integrate again, from the flat mirror.
    CloseLoop,
    /// Zero the integrators once (the mirror goes flat; a closed loop re-converges).
    Flatten,
    /// Status replies at `rate_hz` until the client disconnects.
    Subscribe { rate_hz: f64 },
    /// Where the subapertures and actuators are ([`crate::hardware::WfsGeometry`]):
    /// what a viewer draws the TRS's slices on.
    Geometry,
    /// Stop the daemon (exit status 0).
    Shutdown,
}

impl Command {
    /// Whether the command changes the loop (operators only) or only reads.
    pub fn changes_the_loop(&self) -> bool {
        !matches!(
            self,
            Command::Status | Command::Get { .. } | Command::Subscribe { .. } | Command::Geometry
        )
    }

    pub fn name(&self) -> &'static str {
        match self {
            Command::Status => "status",
            Command::Mode { .. } => "mode",
            Command::Get { .. } => "get",
            Command::Set { .. } => "set",
            Command::Rebuild => "rebuild",
            Command::Freeze => "freeze",
            Command::Thaw => "thaw",
            Command::SaveFilter { .. } => "save-filter",
            Command::LoadFilter { .. } => "load-filter",
            Command::OfferFilter { .. } => "offer-filter",
            Command::LinkReport { .. } => "link-report",
            Command::OpenLoop => "open-loop",
            Command::CloseLoop => "close-loop",
            Command::Flatten => "flatten",
            Command::Subscribe { .. } => "subscribe",
            Command::Geometry => "geometry",
            Command::Shutdown => "shutdown",
        }
    }
}

/// A request: the envelope and the command.
#[derive(Clone, Debug, PartialEq)]
pub struct Request {
    pub id: u64,
    pub command: Command,
}

/// Why a reply is an error.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not JSON, not an object, or a line too long.
    Malformed,
    /// Another protocol version.
    Version,
    /// An unknown command, a missing or unknown field, a wrong type.
    BadRequest,
    /// An unknown key, a value of the wrong type or out of range.
    InvalidValue,
    /// The peer is not an operator.
    PermissionDenied,
    /// The daemon will not do it now (the reason says why).
    Refused,
    /// It tried and failed (a file, a validation).
    Failed,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub code: ErrorCode,
    pub message: String,
}

/// A reply line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    pub v: u32,
    /// The request's id (0 when the request could not be read far enough).
    pub id: u64,
    pub ok: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub event: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorReply>,
}

impl Reply {
    pub fn ok(id: u64, result: serde_json::Value) -> Reply {
        Reply {
            v: PROTOCOL_VERSION,
            id,
            ok: true,
            event: None,
            result: Some(result),
            error: None,
        }
    }

    pub fn error(id: u64, code: ErrorCode, message: impl Into<String>) -> Reply {
        Reply {
            v: PROTOCOL_VERSION,
            id,
            ok: false,
            event: None,
            result: None,
            error: Some(ErrorReply {
                code,
                message: message.into(),
            }),
        }
    }

    /// The reply as one line, newline included.
    pub fn to_line(&self) -> String {
        let mut s = serde_json::to_string(self).expect("a reply serialises");
        s.push('\n');
        s
    }
}

/// Read one request line (without its newline). On error, the reply to send
/// (with the id, when the line had a readable one).
pub fn parse_request(line: &[u8]) -> Result<Request, Reply> {
    if line.len() > MAX_LINE_BYTES {
        return Err(Reply::error(
            0,
            ErrorCode::Malformed,
            format!(
                "request of {} bytes: the limit is {MAX_LINE_BYTES}",
                line.len()
            ),
        ));
    }
    let value: UniqueKeys = serde_json::from_slice(line).map_err(|e| {
        let message = e.to_string();
        if message.contains(DUPLICATE) {
            return Reply::error(0, ErrorCode::Malformed, message);
        }
        Reply::error(
            0,
            ErrorCode::Malformed,
            format!("not a JSON object: {e} (one JSON object per line, e.g. {{\"v\":1,\"id\":1,\"cmd\":\"status\"}})"),
        )
    })?;
    let UniqueKeys(Some(mut map)) = value else {
        return Err(Reply::error(
            0,
            ErrorCode::Malformed,
            "a request is a JSON object, e.g. {\"v\":1,\"id\":1,\"cmd\":\"status\"}",
        ));
    };
    let id = match map.remove("id") {
        Some(serde_json::Value::Number(n)) if n.as_u64().is_some() => n.as_u64().unwrap_or(0),
        Some(other) => {
            return Err(Reply::error(
                0,
                ErrorCode::BadRequest,
                format!("\"id\" must be a non-negative integer, not {other}"),
            ))
        }
        None => {
            return Err(Reply::error(
                0,
                ErrorCode::BadRequest,
                "the request has no \"id\" (a non-negative integer the reply repeats)",
            ))
        }
    };
    match map.remove("v") {
        Some(serde_json::Value::Number(n)) if n.as_u64() == Some(PROTOCOL_VERSION as u64) => {}
        Some(other) => {
            return Err(Reply::error(
                id,
                ErrorCode::Version,
                format!("protocol version {other} is not spoken here: this daemon speaks \"v\": {PROTOCOL_VERSION}"),
            ))
        }
        None => {
            return Err(Reply::error(
                id,
                ErrorCode::Version,
                format!("the request has no \"v\": this daemon speaks \"v\": {PROTOCOL_VERSION}"),
            ))
        }
    }
    let given: Vec<String> = map.keys().cloned().collect();
    let command = Command::deserialize(serde_json::Value::Object(map))
        .map_err(|e| Reply::error(id, ErrorCode::BadRequest, format!("{e}")))?;
    // serde ignores extra fields beside a command without fields: every
    // field given must be one the command has.
    if let serde_json::Value::Object(known) = serde_json::to_value(&command).unwrap_or_default() {
        if let Some(extra) = given.iter().find(|k| !known.contains_key(k.as_str())) {
            return Err(Reply::error(
                id,
                ErrorCode::BadRequest,
                format!("unknown field `{extra}` for command `{}`", command.name()),
            ));
        }
    }
    if let Command::Subscribe { rate_hz } = command {
        if !(rate_hz.is_finite() && (MIN_SUBSCRIBE_HZ..=MAX_SUBSCRIBE_HZ).contains(&rate_hz)) {
            return Err(Reply::error(
                id,
                ErrorCode::InvalidValue,
                format!("rate_hz = {rate_hz}: allowed {MIN_SUBSCRIBE_HZ} to {MAX_SUBSCRIBE_HZ} status replies a second"),
            ));
        }
    }
    Ok(Request { id, command })
}

/// What a duplicate key's error says.
const DUPLICATE: &str = "is given twice";

/// A request line's top level: an object whose keys are each given once
/// (serde_json would keep the last of two, so `{"cmd":"status","cmd":
/// "shutdown"}` would run the second), or None for any other JSON value.
struct UniqueKeys(Option<serde_json::Map<String, serde_json::Value>>);

impl<'de> Deserialize<'de> for UniqueKeys {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = UniqueKeys;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<UniqueKeys, A::Error> {
                let mut map = serde_json::Map::new();
                while let Some(key) = a.next_key::<String>()? {
                    let value: serde_json::Value = a.next_value()?;
                    if map.contains_key(&key) {
                        return Err(serde::de::Error::custom(format!(
                            "the key \"{key}\" {DUPLICATE}: give each key once"
                        )));
                    }
                    map.insert(key, value);
                }
                Ok(UniqueKeys(Some(map)))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<UniqueKeys, A::Error> {
                while a.next_element::<serde::de::IgnoredAny>()?.is_some() {}
                Ok(UniqueKeys(None))
            }
            fn visit_bool<E>(self, _: bool) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
            fn visit_i64<E>(self, _: i64) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
            fn visit_u64<E>(self, _: u64) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
            fn visit_f64<E>(self, _: f64) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
            fn visit_str<E>(self, _: &str) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
            fn visit_unit<E>(self) -> Result<UniqueKeys, E> {
                Ok(UniqueKeys(None))
            }
        }
        d.deserialize_any(Visit)
    }
}

/// The request as the line a client sends, newline included.
pub fn request_line(id: u64, command: &Command) -> String {
    let mut v = serde_json::to_value(command).expect("a command serialises");
    if let serde_json::Value::Object(map) = &mut v {
        map.insert("v".into(), PROTOCOL_VERSION.into());
        map.insert("id".into(), id.into());
    }
    let mut s = v.to_string();
    s.push('\n');
    s
}

pub const MIN_SUBSCRIBE_HZ: f64 = 0.1;
pub const MAX_SUBSCRIBE_HZ: f64 = 50.0;

/// The socket of the daemon on `prefix` when the configuration names none:
/// `$RUNTIME_DIRECTORY/PREFIX.sock` under systemd (`RuntimeDirectory=pwfc`
/// gives /run/pwfc), `/run/pwfc/PREFIX.sock` for root, and for anyone else
/// `$XDG_RUNTIME_DIR/pwfc/PREFIX.sock` (or `/tmp/pwfc-UID/PREFIX.sock`
/// without one). pwfcctl looks in the same places ([`candidate_sockets`]).
pub fn default_socket(prefix: &str) -> PathBuf {
    default_socket_from(prefix, &|k| std::env::var_os(k), current_uid())
}

/// Where a client looks for the daemon on `prefix`, in order: `$PWFC_SOCKET`,
/// the default for this user, then the system daemon's /run/pwfc.
pub fn candidate_sockets(prefix: &str) -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os(SOCKET_ENV) {
        v.push(PathBuf::from(p));
    }
    v.push(default_socket(prefix));
    let system = PathBuf::from("/run/pwfc").join(socket_name(prefix));
    if !v.contains(&system) {
        v.push(system);
    }
    v
}

fn socket_name(prefix: &str) -> String {
    // A prefix may hold '/', which a file name may not.
    format!("{}.sock", prefix.replace('/', "_"))
}

fn current_uid() -> u32 {
    // SAFETY: getuid has no failure mode and no memory effects.
    unsafe { libc::getuid() }
}

/// [`default_socket`] with the environment and uid given (for tests).
pub fn default_socket_from(
    prefix: &str,
    env: &dyn Fn(&str) -> Option<std::ffi::OsString>,
    uid: u32,
) -> PathBuf {
    let name = socket_name(prefix);
    if let Some(dir) = env("RUNTIME_DIRECTORY") {
        // systemd may list several, separated by ':'.
        let first = dir
            .to_string_lossy()
            .split(':')
            .next()
            .unwrap_or("")
            .to_string();
        if !first.is_empty() {
            return PathBuf::from(first).join(name);
        }
    }
    if uid == 0 {
        return PathBuf::from("/run/pwfc").join(name);
    }
    match env("XDG_RUNTIME_DIR") {
        Some(d) if !d.is_empty() => PathBuf::from(d).join("pwfc").join(name),
        _ => PathBuf::from(format!("/tmp/pwfc-{uid}")).join(name),
    }
}

/// The answer to `status`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub prefix: String,
    /// The daemon's iceoryx2 root directory (service.iceoryx2_root), which
    /// a subscriber must use too.
    #[serde(default)]
    pub iceoryx2_root: String,
    pub version: String,
    pub uptime_s: f64,
    /// The controller the operator asked for.
    pub mode_requested: Option<ControllerMode>,
    /// What produced the last command (integrator, predictor or open loop).
    pub mode_running: Option<ControllerMode>,
    /// Why the running mode differs from the requested one, if it does.
    pub mode_reason: Option<String>,
    pub loop_closed: bool,
    /// The integrator's and the predictor's laws.
    #[serde(default)]
    pub law: LawStatus,
    /// Seconds since the real-time thread last turned (it turns at least
    /// every 20 ms, frame or no frame): over [`RT_STALL_S`], it is hung.
    #[serde(default)]
    pub rt_silent_s: f64,
    pub nominal_rate_hz: f64,
    /// The hardware runs in lock-step (a frame only after the command for
    /// the one before): no deadlines, no stale frames; the rate is the
    /// hardware's pace.
    #[serde(default)]
    pub lock_step: bool,
    /// The loop over the last second (its fields appear at the top level).
    #[serde(flatten)]
    pub window: LoopWindow,
    pub deadline_misses: u64,
    pub frames_lost: u64,
    /// Of the lost frames, those the RT thread skipped after a stall of its
    /// own, as stale (realtime.stale_after_frames).
    #[serde(default)]
    pub frames_skipped: u64,
    /// Frames exposed while an older command than the latency's was still on
    /// the mirror (the hardware's report): commands that arrived late.
    #[serde(default)]
    pub late_commands: u64,
    /// Frames a newer one overtook while they waited: observed (slopes,
    /// POL, telemetry) but not commanded; the newest frame's command went
    /// out instead.
    #[serde(default)]
    pub frames_overtaken: u64,
    /// Frames commanded by the one matrix, c = K·s + b (the rest took the
    /// two products r = R·s and F₀·x: after a change of the law or the
    /// filter until its K was prepared, after lost frames, late commands).
    #[serde(default)]
    pub one_matrix_frames: u64,
    /// Frames the camera sent twice (stepped once).
    #[serde(default)]
    pub frames_repeated: u64,
    /// Frames whose timestamp could not be right (ahead of the RT thread's
    /// clock, or older than the camera buffer reaches): the receive time
    /// replaced it.
    #[serde(default)]
    pub timestamp_faults: u64,
    /// Pixels at the camera's full scale in the valid subapertures of the
    /// newest frame, and the frames so far that held any.
    #[serde(default)]
    pub saturated_pixels: u32,
    #[serde(default)]
    pub frames_saturated: u64,
    pub telemetry_dropped: u64,
    /// Samples the RT thread could not read from the camera service.
    #[serde(default)]
    pub receive_errors: u64,
    /// Filters the pipeline refused (they did not fit it).
    #[serde(default)]
    pub filters_refused: u64,
    /// The embedded simulated camera's own counts (None for a camera in
    /// another process).
    #[serde(default)]
    pub camera: Option<CameraStatus>,
    pub filter: Option<FilterStatus>,
    pub worker: WorkerStatus,
    /// The loop-health supervisor (None: supervisor.enabled = false).
    #[serde(default)]
    pub supervisor: Option<SupervisorStatus>,
    /// The running settings, key → value.
    pub settings: serde_json::Map<String, serde_json::Value>,
    /// The link to other hosts (`pwfcd link serve`), as it last reported;
    /// None when none ever reported.
    #[serde(default)]
    pub link: Option<crate::link::LinkStatus>,
}

/// What the simulated camera did after stalls of its own thread
/// (sim.after_stall): exposures made late and delivered back to back, and
/// exposures lost (beyond the grabber's ring, or all with "drop").
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraStatus {
    pub frames: u64,
    pub frames_burst: u64,
    pub frames_lost: u64,
    /// Times the mirror was flattened because the loop's commands stopped
    /// for the camera side's command timeout (a hung or killed pwfcd).
    #[serde(default)]
    pub mirror_flattened_idle: u64,
}

/// A number that JSON carries as null when it is NaN (serde_json writes
/// NaN as null), read back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The loop over a window of frames, as the telemetry thread measures it.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopWindow {
    /// Camera frame counter of the newest frame.
    pub frame: u64,
    pub frame_rate_hz: f64,
    /// Over the last `window_s` seconds.
    pub window_s: f64,
    /// NaN (JSON null) over a window without frames.
    #[serde(deserialize_with = "nan_if_null")]
    pub residual_median_nm: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub residual_std_nm: f64,
    /// The simulator's truth (absent on real hardware).
    pub true_residual_median_nm: Option<f64>,
    /// The WFS measurement noise in the residual: the white part of the
    /// POL (protocol::stat::WhiteNoise), RMS over the actuators like the
    /// residual. None before enough frames.
    #[serde(default)]
    pub noise_nm: Option<f64>,
    pub strehl_k_median: Option<f64>,
    pub compute_us: Percentiles,
    pub wake_up_us: Percentiles,
    /// The longest interval between consecutive camera frames, ms.
    #[serde(default)]
    pub interval_max_ms: f64,
    /// In the newest frame: subapertures without light (their slopes are
    /// taken as zero) and actuators at the stroke limit.
    #[serde(default)]
    pub dark_subapertures: u32,
    #[serde(default)]
    pub clipped_actuators: u32,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FilterStatus {
    pub id: u64,
    pub age_s: f64,
    pub build_seconds: f64,
    pub score: f64,
    pub history: usize,
    /// Training samples used (gaps in the POL drop the samples that cross them).
    pub training_frames: usize,
    /// Contiguous stretches of POL those samples came from.
    #[serde(default)]
    pub training_segments: usize,
    pub alpha_relative: f64,
    /// Where the build chose α itself (predictor.choose_alpha): each
    /// relative α tried and its validation score; empty for an α given.
    #[serde(default)]
    pub alpha_curve: Vec<(f64, f64)>,
    /// Where the build chose n itself (predictor.choose_history): each n
    /// tried at the chosen α and its validation score; empty for an n given.
    #[serde(default)]
    pub history_curve: Vec<(usize, f64)>,
    /// The m the filter was trained for in closed loop (None: for x_{k+τ}).
    pub trained_for_mix: Option<f64>,
    /// Whether it is right for the law in force.
    pub fits: bool,
    /// Its validation as one sentence.
    pub validation: String,
}

/// The predictor's g and m a filter's build chose by replaying the loop on
/// its held-out POL (predictor.choose_law), and what it chose among.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LawChoice {
    pub gain: f64,
    pub mix: f64,
    /// The RMS residual the loop would measure with it, nm.
    pub rms_nm: f64,
    /// The integrator (the configured law at m = 0) on the same frames, nm.
    pub integrator_rms_nm: f64,
    /// Every law tried: (g, m, RMS residual nm), in the order tried.
    pub curve: Vec<(f64, f64, f64)>,
}

impl std::fmt::Display for LawChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "g = {}, m = {} chosen by replay on the held-out POL ({:.1} nm against {:.1} nm for the integrator; {} laws tried)",
            self.gain,
            self.mix,
            self.rms_nm,
            self.integrator_rms_nm,
            self.curve.len()
        )
    }
}

/// The laws the loop runs: the integrator's gain, and the predictor's g and
/// m with where they came from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LawStatus {
    /// loop.gain: the integrator's g.
    pub integrator_gain: f64,
    pub predictor_gain: f64,
    pub predictor_mix: f64,
    /// predictor.choose_law: the predictor runs at what its filter chose.
    pub choose: bool,
    /// The choice of the filter in service, when it made one.
    pub chosen: Option<LawChoice>,
}

/// The filter worker: its POL window, its builds and rejections.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WorkerStatus {
    pub frames_held: usize,
    pub frames_needed: usize,
    pub builds: u64,
    pub rejected: u64,
    pub frozen: bool,
    pub building: bool,
    pub pol_gaps: u64,
    /// POL frames since the last gap: a build waits until they hold the
    /// validation frames.
    #[serde(default)]
    pub frames_contiguous: usize,
    pub last_rejection: Option<String>,
    /// Seconds until the window holds what a build needs, at the frame rate
    /// measured (None once it does, or before a rate is known): when the
    /// first filter is due on a slow system.
    #[serde(default)]
    pub window_full_in_s: Option<f64>,
    /// Who trains (predictor.trainer): "local", "remote" or "remote-or-local".
    #[serde(default)]
    pub trainer: String,
    /// Seconds since a remote trainer's filter was last accepted (None: never).
    #[serde(default)]
    pub remote_filter_age_s: Option<f64>,
    /// Remote filters accepted and refused.
    #[serde(default)]
    pub remote_accepted: u64,
    #[serde(default)]
    pub remote_refused: u64,
    /// With "remote-or-local": the remote trainer is silent (no filter
    /// accepted for predictor.remote_silence_s) and the local worker builds.
    #[serde(default)]
    pub local_fallback: bool,
}

/// What the loop-health supervisor sees (rtc::supervisor).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SupervisorStatus {
    /// Its shadow integrator has settled (after start, a lost frame or a new gain).
    pub settled: bool,
    /// The predictor's RMS residual over the current window / the shadow
    /// integrator's (None before a predictor frame was judged).
    pub residual_ratio: Option<f64>,
    /// Its RMS command / the shadow integrator's, likewise.
    pub command_ratio: Option<f64>,
    /// Predictor frames in the window, of `window_frames`.
    pub window_fill: u64,
    pub window_frames: u64,
    /// Predictor frames not judged because a deadline was missed or frames
    /// were lost just before (late commands the shadow does not model).
    #[serde(default)]
    pub frames_skipped: u64,
    /// The filter taken out of service, while it is.
    pub vetoed_filter: Option<u64>,
    pub reverts: u64,
    /// The last revert as a sentence (filter, frame, reason, figures).
    pub last_revert: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_round_trips_through_its_line() {
        for c in [
            Command::Status,
            Command::Mode {
                mode: ControllerMode::Predictor,
            },
            Command::Get { key: None },
            Command::Set {
                key: "predictor.mix".into(),
                value: 0.4.into(),
            },
            Command::SaveFilter { path: "f".into() },
            Command::Subscribe { rate_hz: 2.0 },
        ] {
            let line = request_line(42, &c);
            assert!(line.ends_with('\n') && !line[..line.len() - 1].contains('\n'));
            let r = parse_request(line.trim_end().as_bytes()).unwrap();
            assert_eq!(r, Request { id: 42, command: c });
        }
    }

    #[test]
    fn bad_requests_get_the_reason_and_the_id_when_there_is_one() {
        let code = |line: &str| parse_request(line.as_bytes()).unwrap_err();
        assert_eq!(code("{").error.unwrap().code, ErrorCode::Malformed);
        assert_eq!(code("[1,2]").error.unwrap().code, ErrorCode::Malformed);
        assert_eq!(
            code(r#"{"v":1,"cmd":"status"}"#).error.unwrap().code,
            ErrorCode::BadRequest
        );
        let r = code(r#"{"v":2,"id":5,"cmd":"status"}"#);
        assert_eq!((r.id, r.error.unwrap().code), (5, ErrorCode::Version));
        let r = code(r#"{"v":1,"id":6,"cmd":"launch"}"#);
        assert_eq!((r.id, r.error.unwrap().code), (6, ErrorCode::BadRequest));
        let r = code(r#"{"v":1,"id":7,"cmd":"mode","mode":"warp"}"#);
        assert_eq!(r.error.unwrap().code, ErrorCode::BadRequest);
        let r = code(r#"{"v":1,"id":8,"cmd":"status","extra":1}"#);
        assert_eq!(r.error.unwrap().code, ErrorCode::BadRequest);
        // A key given twice is refused, whichever value would have won.
        let r = code(r#"{"v":1,"id":10,"cmd":"status","cmd":"shutdown"}"#);
        let e = r.error.unwrap();
        assert_eq!(e.code, ErrorCode::Malformed);
        assert!(
            e.message.contains("\"cmd\" is given twice"),
            "{}",
            e.message
        );
        let r = code(r#"{"v":1,"id":-1,"cmd":"status"}"#);
        assert_eq!(r.error.unwrap().code, ErrorCode::BadRequest);
        let r = code(r#"{"v":1,"id":9,"cmd":"subscribe","rate_hz":1e9}"#);
        assert_eq!(r.error.unwrap().code, ErrorCode::InvalidValue);
        let long = format!(
            "{{\"v\":1,\"id\":1,\"cmd\":\"status\",\"x\":\"{}\"}}",
            "a".repeat(MAX_LINE_BYTES)
        );
        assert_eq!(code(&long).error.unwrap().code, ErrorCode::Malformed);
    }

    #[test]
    fn the_default_socket_follows_systemd_root_and_the_user() {
        let none = |_: &str| None;
        assert_eq!(
            default_socket_from("pwfc", &none, 0),
            PathBuf::from("/run/pwfc/pwfc.sock")
        );
        assert_eq!(
            default_socket_from("a/b", &none, 1000),
            PathBuf::from("/tmp/pwfc-1000/a_b.sock")
        );
        let xdg = |k: &str| (k == "XDG_RUNTIME_DIR").then(|| "/run/user/1000".into());
        assert_eq!(
            default_socket_from("pwfc", &xdg, 1000),
            PathBuf::from("/run/user/1000/pwfc/pwfc.sock")
        );
        let unit = |k: &str| (k == "RUNTIME_DIRECTORY").then(|| "/run/pwfc:/run/other".into());
        assert_eq!(
            default_socket_from("pwfc", &unit, 998),
            PathBuf::from("/run/pwfc/pwfc.sock")
        );
    }

    /// A bounded fuzz of the parser: valid requests mutated byte by byte
    /// (flips, cuts, insertions, splices). It never panics, every error
    /// reply serialises, and whatever parses round-trips through its line.
    /// `PWFC_FUZZ_CASES=10000000 cargo test --release -p pwfc-protocol fuzz`
    /// runs longer (README, "Tests, benchmarks and long runs").
    #[test]
    fn fuzz_the_request_parser() {
        let cases: u64 = std::env::var("PWFC_FUZZ_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(50_000);
        let seeds: Vec<Vec<u8>> = [
            r#"{"v":1,"id":1,"cmd":"status"}"#,
            r#"{"v":1,"id":2,"cmd":"set","key":"predictor.mix","value":0.4}"#,
            r#"{"v":1,"id":3,"cmd":"mode","mode":"predictor"}"#,
            r#"{"v":1,"id":4,"cmd":"get","key":"loop.gain"}"#,
            r#"{"v":1,"id":5,"cmd":"subscribe","rate_hz":2}"#,
            r#"{"v":1,"id":6,"cmd":"load-filter","path":"/tmp/f"}"#,
        ]
        .iter()
        .map(|s| s.as_bytes().to_vec())
        .collect();
        let mut x = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let alphabet = b"{}[]\":,.-+eE0123456789 truefalsnulvidcmdkeyNaN\\\x00\xff";
        let mut parsed = 0u64;
        for _ in 0..cases {
            let mut line = seeds[(next() % seeds.len() as u64) as usize].clone();
            for _ in 0..1 + next() % 4 {
                let at = (next() % (line.len() as u64 + 1)) as usize;
                match next() % 4 {
                    0 if at < line.len() => {
                        line[at] = alphabet[(next() % alphabet.len() as u64) as usize]
                    }
                    1 => line.truncate(at),
                    2 => line.insert(
                        at.min(line.len()),
                        alphabet[(next() % alphabet.len() as u64) as usize],
                    ),
                    _ => {
                        let other = &seeds[(next() % seeds.len() as u64) as usize];
                        let from = (next() % other.len() as u64) as usize;
                        line.splice(
                            at.min(line.len())..at.min(line.len()),
                            other[from..].iter().copied(),
                        );
                    }
                }
            }
            match parse_request(&line) {
                Ok(r) => {
                    parsed += 1;
                    let again = parse_request(request_line(r.id, &r.command).trim_end().as_bytes());
                    assert_eq!(
                        again.as_ref().ok(),
                        Some(&r),
                        "{}",
                        String::from_utf8_lossy(&line)
                    );
                }
                Err(reply) => {
                    assert!(!reply.ok && reply.error.is_some());
                    assert!(reply.to_line().ends_with('\n'));
                }
            }
        }
        println!("{cases} mutated requests, {parsed} still parsed");
        assert!(parsed > 0, "the mutations must leave some requests valid");
    }
}
