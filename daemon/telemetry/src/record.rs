//! `pwfcd record`: a TRS subscriber that writes telemetry to FITS tables
//! (the default) or numpy files.
//!
//! Each service goes to `DIR/NAME.fits` (or `DIR/NAME.NNNN.fits` when the
//! files rotate), one BINTABLE row per frame with the same columns as the
//! numpy layout (`fits.getdata("pol.fits", "POL")["values_nm"]` is
//! frames × actuators: 349 on Keck-II, 2 724 at HAKA's order), headers with the loop's settings, and, once the file is
//! complete, FILTERS and GAPS tables. A FITS file is flushed at least once a
//! second (rows, NAXIS2, DATE-END and the frame range), so a recorder killed
//! with SIGKILL, or one whose disk filled, leaves every row up to its last
//! flush readable; COMPLETE = T says the recorder closed the file itself.
//! `--format npy` writes `DIR/NAME.npy` structured arrays instead
//! (`np.load("pol.npy")["values_nm"]`), complete only when the recorder
//! stops cleanly. `DIR/recording.json` says what was recorded: the files,
//! frame ranges, gaps (frames the recorder lost because it fell a whole
//! subscriber buffer behind), the prefix and the time.

use crate::fits::{self, Card};
use crate::rows::*;
use anyhow::{anyhow, Context};
use clap::ValueEnum;
use config::Config;
use plumbing::iox;
use protocol::services::FrameInfo;
use protocol::services::{FrameMetrics, ServiceNames, TelemetryHeader, Trs};
use protocol::{CameraFrame, CommandHeader};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// What `pwfcd record --service` names: one of the TRS services (the one
/// list, protocol::services::Trs), or the camera's raw frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    Trs(Trs),
    /// Raw 240×240 camera frames (PREFIX/wfs/frames: 115 kB a frame).
    Camera,
}

/// Every source, the TRS services in their list's order, then the camera.
const SOURCES: [Source; Trs::ALL.len() + 1] = {
    let mut all = [Source::Camera; Trs::ALL.len() + 1];
    let mut i = 0;
    while i < Trs::ALL.len() {
        all[i] = Source::Trs(Trs::ALL[i]);
        i += 1;
    }
    all
};

impl Source {
    /// The short name: the `--service` value and the file's stem.
    pub fn name(self) -> &'static str {
        match self {
            Source::Trs(t) => t.key(),
            Source::Camera => "camera",
        }
    }

    fn service_name(self, n: &ServiceNames) -> String {
        match self {
            Source::Trs(t) => n.trs(t),
            Source::Camera => n.camera_frames(),
        }
    }
}

impl ValueEnum for Source {
    fn value_variants<'a>() -> &'a [Self] {
        &SOURCES
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        let help = match self {
            Source::Trs(t) => t.carries(),
            Source::Camera => "raw 240×240 camera frames (PREFIX/wfs/frames: 115 kB a frame)",
        };
        Some(clap::builder::PossibleValue::new(self.name()).help(help))
    }
}

impl Serialize for Source {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// FITS binary tables (crash-safe: flushed every second).
    Fits,
    /// numpy structured arrays (complete only on a clean stop).
    Npy,
}

pub struct RecordArgs {
    pub services: Vec<Source>,
    pub format: Format,
    /// Start a new file after this many frames of a service.
    pub rotate_frames: Option<u64>,
    /// Start a new file after this many seconds.
    pub rotate_seconds: Option<f64>,
    /// Stop when no frame arrived for this many seconds.
    pub idle_timeout_s: f64,
    /// Frames (slopes and commands) in the AOT file; 0: none written.
    pub aot_frames: u64,
    pub frames: Option<u64>,
    pub seconds: Option<f64>,
    pub out: PathBuf,
    /// Ask for the publisher's recent history on connecting.
    pub history: bool,
    /// Seconds to wait for the daemon's services to appear.
    pub wait_s: f64,
    /// Replace a recording already in `out` (its files are removed first).
    pub force: bool,
}

/// The longest wait, recording or idle timeout the recorder takes: a year.
const MAX_SECONDS: f64 = 365.0 * 86400.0;
/// The shortest rotation period: one file a second.
const MIN_ROTATE_SECONDS: f64 = 1.0;

impl RecordArgs {
    /// Every argument that cannot work, with what to give instead.
    pub fn validate(&self) -> anyhow::Result<()> {
        let mut problems = Vec::new();
        let mut positive = |name: &str, v: Option<f64>| {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    problems.push(format!(
                        "{name} {v:?}: give a finite number of seconds above 0"
                    ));
                }
            }
        };
        positive("--seconds", self.seconds);
        positive("--rotate-seconds", self.rotate_seconds);
        positive("--idle-timeout", Some(self.idle_timeout_s));
        if !(self.wait_s.is_finite() && (0.0..=MAX_SECONDS).contains(&self.wait_s)) {
            problems.push(format!(
                "--wait {:?}: give a number of seconds from 0 to {MAX_SECONDS} (a year)",
                self.wait_s
            ));
        }
        for (name, v) in [
            ("--seconds", self.seconds),
            ("--idle-timeout", Some(self.idle_timeout_s)),
        ] {
            if v.is_some_and(|v| v > MAX_SECONDS) {
                problems.push(format!(
                    "{name} {:?}: at most {MAX_SECONDS} s (a year)",
                    v.unwrap_or(0.0)
                ));
            }
        }
        if let Some(r) = self.rotate_seconds {
            if r.is_finite() && !(MIN_ROTATE_SECONDS..=MAX_SECONDS).contains(&r) {
                problems.push(format!(
                    "--rotate-seconds {r:?}: give {MIN_ROTATE_SECONDS} to {MAX_SECONDS} s (a new file every second at most)"
                ));
            }
        }
        if self.frames == Some(0) {
            problems.push(
                "--frames 0: give at least 1 frame (or leave it out to record until stopped)"
                    .into(),
            );
        }
        if self.rotate_frames == Some(0) {
            problems.push("--rotate-frames 0: give at least 1 frame per file".into());
        }
        if self.services.is_empty() {
            problems.push("name at least one service to record (--service pol, ...)".into());
        }
        let mut seen = std::collections::HashSet::new();
        for s in &self.services {
            if !seen.insert(s.name()) {
                problems.push(format!("--service {} is given twice", s.name()));
            }
        }
        if self.format == Format::Npy
            && (self.rotate_frames.is_some() || self.rotate_seconds.is_some())
        {
            problems.push("--rotate-frames and --rotate-seconds need --format fits".into());
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(anyhow!("cannot record: {}", problems.join("; ")))
        }
    }
}

/// One file of a recording.
#[derive(Serialize, Default, Clone, Debug)]
pub struct FileRecord {
    pub file: String,
    pub frames: u64,
    pub first_frame: Option<u64>,
    pub last_frame: Option<u64>,
    /// Places where the frame counter jumped, and the frames missing there.
    pub gaps: u64,
    pub missing_frames: u64,
    /// The recorder closed the file itself (false: it stopped on an error).
    pub complete: bool,
}

impl FileRecord {
    /// Count frame `counter`; the gap before it, if there is one.
    fn note(&mut self, counter: u64) -> Option<Gap> {
        let gap = self.last_frame.and_then(|last| {
            (counter > last + 1).then(|| Gap {
                after_frame: last,
                missing_frames: counter - last - 1,
            })
        });
        if let Some(g) = &gap {
            self.gaps += 1;
            self.missing_frames += g.missing_frames;
        }
        self.first_frame.get_or_insert(counter);
        self.last_frame = Some(counter);
        self.frames += 1;
        gap
    }
}

/// What was recorded from one service.
#[derive(Serialize, Default, Clone, Debug)]
pub struct ServiceRecord {
    pub service: String,
    pub frames: u64,
    pub first_frame: Option<u64>,
    pub last_frame: Option<u64>,
    /// Gaps inside files and between rotated files.
    pub gaps: u64,
    pub missing_frames: u64,
    pub files: Vec<FileRecord>,
}

impl ServiceRecord {
    fn note(&mut self, counter: u64) {
        if let Some(last) = self.last_frame {
            if counter > last + 1 {
                self.gaps += 1;
                self.missing_frames += counter - last - 1;
            }
        }
        self.first_frame.get_or_insert(counter);
        self.last_frame = Some(counter);
        self.frames += 1;
    }
}

#[derive(Serialize, Clone, Copy)]
struct RecordingJson<'a> {
    pwfc_version: &'a str,
    prefix: &'a str,
    format: Format,
    started_unix_s: f64,
    seconds: f64,
    /// Why the recording ended.
    ended: &'a str,
    services: &'a [ServiceRecord],
    layout: &'a str,
}

/// One service's rows read back from its files.
struct ServiceRows {
    frames: Vec<u64>,
    /// UNIX seconds (timestamp_ns + the file's MONOUNIX).
    times: Vec<f64>,
    /// `width` values a row.
    values: Vec<f32>,
    width: usize,
}

/// One service's rows from its files in order: `column` values (the first
/// `width` of each row, or all of the first file's width where None), up
/// to `max` rows.
fn read_service(
    files: &[PathBuf],
    extname: &str,
    column: &str,
    width: Option<usize>,
    max: usize,
) -> anyhow::Result<ServiceRows> {
    let (mut frames, mut times, mut values) = (Vec::new(), Vec::new(), Vec::new());
    let mut width = width;
    for path in files {
        if frames.len() >= max {
            break;
        }
        let offset = fits::read_i64_key(path, extname, "MONOUNIX")?;
        let counters = fits::read_i64_column(path, extname, "frame_counter")?;
        let stamps = fits::read_i64_column(path, extname, "timestamp_ns")?;
        let take = counters.len().min(max - frames.len());
        let (v, repeat) = fits::read_f32_rows(path, extname, column, Some(0..take))?;
        let width = *width.get_or_insert(repeat);
        if repeat < width {
            anyhow::bail!(
                "{}: {column} holds {repeat} values a row, fewer than {width}",
                path.display()
            );
        }
        frames.extend(counters[..take].iter().map(|&c| c as u64));
        times.extend(
            stamps[..take]
                .iter()
                .map(|&t| (t as i128 + offset as i128) as f64 / 1e9),
        );
        for row in v.chunks_exact(repeat) {
            values.extend_from_slice(&row[..width]);
        }
    }
    Ok(ServiceRows {
        frames,
        times,
        values,
        width: width.unwrap_or(0),
    })
}

/// A service's FITS files in DIR, in order: NAME.fits, or NAME.0000.fits, NAME.0001.fits, …
fn service_files(dir: &Path, stem: &str) -> anyhow::Result<Vec<PathBuf>> {
    let single = dir.join(format!("{stem}.fits"));
    if single.exists() {
        return Ok(vec![single]);
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n.strip_prefix(stem)
                    .and_then(|r| r.strip_prefix('.'))
                    .and_then(|r| r.strip_suffix(".fits"))
                    .is_some_and(|d| d.len() == 4 && d.bytes().all(|b| b.is_ascii_digit()))
            })
        })
        .collect();
    files.sort();
    Ok(files)
}

/// DIR/aot.fits from the recording in DIR (complete, or cut short): the
/// system and the first `max` frames that both the slopes and the commands
/// files hold (none where either is missing); the frames written.
pub fn write_aot(cfg: &Config, dir: &Path, max: usize) -> anyhow::Result<usize> {
    plumbing::outputs::trusted_dir(dir, "pwfcd aot")?;
    let slopes = service_files(dir, Source::Trs(Trs::Slopes).name())?;
    let commands = service_files(dir, Source::Trs(Trs::Commands).name())?;
    if slopes.is_empty() && commands.is_empty() && !dir.join("recording.json").exists() {
        anyhow::bail!(
            "{} holds no FITS recording (no slopes.fits, commands.fits or recording.json): give the directory `pwfcd record` wrote",
            dir.display()
        );
    }
    // Slopes: x of every valid subaperture, then y (the count of the first row).
    let width = match slopes.first() {
        Some(path) => {
            let counts = fits::read_i64_column(path, "SLOPES", "count")?;
            counts.first().map_or(0, |&c| c as usize)
        }
        None => 0,
    };
    let mut sys = crate::aot::AotSystem {
        date_beg: String::new(),
        date_end: String::new(),
        frame_rate_hz: cfg.r#loop.frame_rate_hz,
        latency_frames: cfg.r#loop.latency_frames,
        telescope_diameter_m: match cfg.sim.pupil.shape {
            config::PupilShape::Keck => 10.95,
            config::PupilShape::Circular => cfg.sim.pupil.circular_diameter_m,
        },
        obstruction_m: match cfg.sim.pupil.shape {
            config::PupilShape::Keck => 2.6,
            config::PupilShape::Circular => cfg.sim.pupil.circular_obscuration_m,
        },
        dm_stroke_m: cfg.sim.dm.stroke_nm * 1e-9,
        actuators: cfg.sim.geometry.valid_actuators().len(),
        subapertures: width / 2,
        frame_numbers: Vec::new(),
        timestamps_s: Vec::new(),
        slopes_px: Vec::new(),
        commands_nm: Vec::new(),
    };
    if width > 0 && !commands.is_empty() {
        // Frames missing from either are left out: read a margin beyond `max`.
        let s = read_service(&slopes, "SLOPES", "values_px", Some(width), 2 * max)?;
        // The commands' width is the recorded mirror's.
        let c = read_service(&commands, "COMMANDS", "actuators_nm", None, 2 * max)?;
        let actuators = c.width;
        sys.actuators = actuators;
        // Both in frame order: walk them together.
        let (mut i, mut j) = (0, 0);
        while i < s.frames.len() && j < c.frames.len() && sys.frame_numbers.len() < max {
            match s.frames[i].cmp(&c.frames[j]) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    sys.frame_numbers.push(s.frames[i]);
                    sys.timestamps_s.push(s.times[i]);
                    sys.slopes_px
                        .extend_from_slice(&s.values[i * width..(i + 1) * width]);
                    sys.commands_nm
                        .extend_from_slice(&c.values[j * actuators..(j + 1) * actuators]);
                    i += 1;
                    j += 1;
                }
            }
        }
    }
    let date = |t: Option<&f64>| match t {
        Some(&t) => fits_date(std::time::UNIX_EPOCH + Duration::from_secs_f64(t.max(0.0))),
        None => fits_date(std::time::SystemTime::now()),
    };
    sys.date_beg = date(sys.timestamps_s.first());
    sys.date_end = date(sys.timestamps_s.last());
    crate::aot::write(&dir.join("aot.fits"), &sys)?;
    Ok(sys.frame_numbers.len())
}

/// Room kept at the end of the first recording.json (spaces, which JSON
/// ignores), so that the last one fits in place when the disk is full.
const JSON_ROOM: usize = 64 * 1024;

/// Write DIR/recording.json whole or not at all (a temporary file renamed),
/// with `room` bytes of spaces after it.
fn write_json(dir: &Path, json: &RecordingJson, room: usize) -> anyhow::Result<()> {
    let path = dir.join("recording.json");
    let mut bytes = (serde_json::to_string_pretty(json)? + "\n").into_bytes();
    if room > 0 {
        bytes.resize(bytes.len() + room - 1, b' ');
        bytes.push(b'\n');
    }
    plumbing::outputs::replace(&path, &bytes)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The last recording.json: written new, or, where that fails (a full
/// disk), over the first one in the room it kept (compact if need be).
fn write_last_json(dir: &Path, json: &RecordingJson) -> anyhow::Result<()> {
    let Err(new) = write_json(dir, json, 0) else {
        return Ok(());
    };
    let path = dir.join("recording.json");
    let pretty = serde_json::to_string_pretty(json)? + "\n";
    let compact = serde_json::to_string(json)? + "\n";
    plumbing::outputs::overwrite_in_place(&path, pretty.as_bytes())
        .or_else(|_| plumbing::outputs::overwrite_in_place(&path, compact.as_bytes()))
        .map(|()| {
            tracing::warn!(file = %path.display(), "{new:#}: recording.json rewritten in place instead");
        })
        .with_context(|| format!("{new:#}"))
}

/// What a recording in `dir` is made of: recording.json, aot.fits, and each
/// service's files (NAME.fits, NAME.NNNN.fits, NAME.npy).
fn recording_files(dir: &Path, services: &[Source]) -> anyhow::Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for name in ["recording.json", "aot.fits"] {
        let p = dir.join(name);
        if std::fs::symlink_metadata(&p).is_ok() {
            found.push(p);
        }
    }
    for s in services {
        found.extend(service_files(dir, s.name())?);
        let npy = dir.join(format!("{}.npy", s.name()));
        if std::fs::symlink_metadata(&npy).is_ok() {
            found.push(npy);
        }
    }
    Ok(found)
}

/// The UTC time of a monotonic timestamp, as FITS writes dates.
#[derive(Clone, Copy)]
struct Clock {
    unix_minus_monotonic_ns: i128,
}

impl Clock {
    fn now() -> Clock {
        let unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i128);
        Clock {
            unix_minus_monotonic_ns: unix - protocol::monotonic_ns() as i128,
        }
    }

    fn fits_date(&self, monotonic_ns: u64) -> String {
        let unix = (monotonic_ns as i128 + self.unix_minus_monotonic_ns).max(0) as u64;
        fits_date(std::time::UNIX_EPOCH + Duration::from_nanos(unix))
    }
}

/// A UTC time as FITS writes dates (YYYY-MM-DDThh:mm:ss.sss).
fn fits_date(t: std::time::SystemTime) -> String {
    humantime::format_rfc3339_millis(t)
        .to_string()
        .trim_end_matches('Z')
        .to_string()
}

impl Clock {}

/// The loop's settings for the headers: from the daemon's control socket
/// when it answers, from this process's configuration otherwise.
fn loop_cards(cfg: &Config, prefix: &str) -> Vec<Card> {
    let status = plumbing::client::Client::connect(None, prefix, 0.5)
        .ok()
        .and_then(|mut c| c.status().ok());
    let (settings, source, rate, mode) = match &status {
        Some(s) => (
            s.settings.clone(),
            "daemon",
            s.nominal_rate_hz,
            s.mode_running
                .map_or("unknown".to_string(), |m| format!("{m:?}").to_lowercase()),
        ),
        None => (
            cfg.runtime_settings()
                .into_iter()
                .filter_map(|(k, v)| Some((k.to_string(), serde_json::to_value(v).ok()?)))
                .collect(),
            "config",
            cfg.r#loop.frame_rate_hz,
            "unknown".to_string(),
        ),
    };
    let mut cards = vec![
        Card::new("FRAMERAT", rate, "[Hz] nominal loop frame rate"),
        Card::new(
            "LATENCY",
            cfg.r#loop.latency_frames,
            "[frame] loop latency (recorder's configuration)",
        ),
        Card::new("CTRLMODE", mode, "controller running when the file opened"),
        Card::new("SETSRC", source, "settings from the daemon or the config"),
    ];
    for (key, setting, comment) in [
        ("GAIN", "loop.gain", "integrator gain g"),
        ("LEAK", "loop.leak", "integrator leak"),
        ("TTGAIN", "loop.tt_gain", "tip/tilt gain"),
        ("TTLEAK", "loop.tt_leak", "tip/tilt leak"),
        ("MIX", "predictor.mix", "predictor mixing factor m"),
        ("NHIST", "predictor.history", "[frame] EOF history n"),
        (
            "TRAINLEN",
            "predictor.training_frames",
            "[frame] training length l",
        ),
        (
            "ALPHA",
            "predictor.alpha_relative",
            "EOF regularisation alpha (relative)",
        ),
        (
            "HORIZON",
            "predictor.horizon_frames",
            "[frame] prediction horizon tau",
        ),
    ] {
        let value = match settings.get(setting) {
            Some(serde_json::Value::Bool(b)) => fits::Value::Bool(*b),
            Some(v) if v.is_i64() || v.is_u64() => fits::Value::Int(v.as_i64().unwrap_or(i64::MAX)),
            Some(v) if v.is_f64() => fits::Value::Float(v.as_f64().unwrap_or(f64::NAN)),
            _ => continue,
        };
        cards.push(Card::new(key, value, comment));
    }
    cards
}

/// What every file of one service is made from.
struct FileSpec {
    dir: PathBuf,
    /// pol, residual, …
    stem: &'static str,
    /// The iceoryx2 service name.
    service: String,
    prefix: String,
    format: Format,
    rotate_frames: Option<u64>,
    rotate_seconds: Option<f64>,
    /// The unit of the values column, if the rows have one.
    values_unit: &'static str,
    clock: Clock,
}

impl FileSpec {
    fn rotating(&self) -> bool {
        self.rotate_frames.is_some() || self.rotate_seconds.is_some()
    }

    fn file_name(&self, segment: u32) -> String {
        let ext = match self.format {
            Format::Fits => "fits",
            Format::Npy => "npy",
        };
        if self.rotating() {
            format!("{}.{segment:04}.{ext}", self.stem)
        } else {
            format!("{}.{ext}", self.stem)
        }
    }

    fn header(&self, cfg: &Config, segment: u32) -> (Vec<Card>, Vec<Card>) {
        let now = self.clock.fits_date(protocol::monotonic_ns());
        let primary = vec![
            Card::new("ORIGIN", "pwfc", "predictive wavefront control"),
            Card::new("PWFCVERS", env!("CARGO_PKG_VERSION"), "pwfc version"),
            Card::new("DATE", now.as_str(), "file created (UTC)"),
        ];
        let mut table = vec![
            Card::new(
                "SERVICE",
                self.service.as_str(),
                "iceoryx2 service recorded",
            ),
            Card::new("PREFIX", self.prefix.as_str(), "pwfcd service.prefix"),
            Card::new("PWFCVERS", env!("CARGO_PKG_VERSION"), "pwfc version"),
            Card::new("TIMESYS", "UTC", "time scale of DATE-BEG, DATE-END"),
            Card::new("DATE-BEG", now.as_str(), "first frame of this file (UTC)"),
            Card::new("DATE-END", now.as_str(), "last frame of this file (UTC)"),
            Card::new(
                "SEGMENT",
                segment as i64,
                "file number in a rotating recording",
            ),
            Card::new("NFRAMES", 0i64, "frames in this file"),
            Card::new(
                "FIRSTFRM",
                -1i64,
                "frame counter of the first row (-1: none)",
            ),
            Card::new("LASTFRM", -1i64, "frame counter of the last row (-1: none)"),
            Card::new("NGAPS", 0i64, "jumps of the frame counter (table GAPS)"),
            Card::new("NMISSING", 0i64, "frames missing at those jumps"),
            Card::new("NFILTCHG", 0i64, "filter changes (table FILTERS)"),
            Card::new("COMPLETE", false, "T: closed by the recorder; F: cut short"),
            Card::new(
                "MONOUNIX",
                self.clock.unix_minus_monotonic_ns as i64,
                "[ns] UNIX time = timestamp_ns + MONOUNIX",
            ),
        ];
        if !self.values_unit.is_empty() {
            table.push(Card::new(
                "BUNIT",
                self.values_unit,
                "unit of the values column",
            ));
        }
        table.extend(loop_cards(cfg, &self.prefix));
        (primary, table)
    }
}

/// Where one service's rows go now.
enum Output<R: npyz::Serialize> {
    Npy(Writer<R>),
    Fits(fits::TableFile),
}

/// One service: its subscriber, its files, and what they hold.
struct Channel {
    record: ServiceRecord,
    sink: Box<dyn Sink>,
    last_frame_at: Instant,
}

/// One service's subscriber and writer, whatever their types.
trait Sink {
    /// Receive what is waiting (until the service holds `limit` frames) and
    /// write it; the number of frames received.
    fn drain(&mut self, record: &mut ServiceRecord, limit: u64) -> anyhow::Result<u64>;
    /// Once a second: write what waits to the file and its header.
    fn flush(&mut self) -> anyhow::Result<()>;
    /// Publishers on the service (0: the daemon is gone).
    fn publishers(&self) -> usize;
    /// Complete the current file.
    fn finish(&mut self, record: &mut ServiceRecord) -> anyhow::Result<()>;
}

/// One sample as a file row, with what the recording notes about it.
struct Received<R> {
    counter: u64,
    timestamp_ns: u64,
    /// The filter in the sample's header, for services that carry one.
    filter: Option<u64>,
    row: R,
}

/// The next sample waiting on one service, as a row (None: none waits).
type Receive<R> = Box<dyn FnMut() -> anyhow::Result<Option<Received<R>>>>;

struct Typed<R: npyz::Serialize> {
    receive: Receive<R>,
    /// Publishers on the service.
    publishers: Box<dyn Fn() -> usize>,
    /// The rows' layout in each format (their width the service's).
    columns: Vec<fits::Column>,
    dtype: npyz::DType,
    spec: FileSpec,
    cfg: Config,
    output: Option<Output<R>>,
    file: FileRecord,
    opened: Instant,
    segment: u32,
    first_timestamp_ns: Option<u64>,
    last_timestamp_ns: u64,
    filters: Vec<FilterChange>,
    gaps: Vec<Gap>,
    last_filter: Option<u64>,
}

impl<R> Typed<R>
where
    R: npyz::Serialize + fits::Row,
{
    fn open_file(&mut self) -> anyhow::Result<()> {
        let name = self.spec.file_name(self.segment);
        let path = self.spec.dir.join(&name);
        self.output = Some(match self.spec.format {
            Format::Npy => Output::Npy(writer::<R>(&path, &self.dtype)?),
            Format::Fits => {
                let (primary, table) = self.spec.header(&self.cfg, self.segment);
                Output::Fits(fits::TableFile::create(
                    &path,
                    &self.spec.stem.to_uppercase(),
                    self.columns.clone(),
                    &primary,
                    &table,
                )?)
            }
        });
        self.file = FileRecord {
            file: name,
            ..Default::default()
        };
        self.opened = Instant::now();
        self.first_timestamp_ns = None;
        self.filters.clear();
        self.gaps.clear();
        self.last_filter = None;
        Ok(())
    }

    /// The header keywords that follow the rows.
    fn progress_cards(&self) -> Vec<Card> {
        let frame = |f: Option<u64>| f.map_or(-1, |f| f as i64);
        let mut cards = vec![
            Card::new("NFRAMES", self.file.frames, "frames in this file"),
            Card::new(
                "FIRSTFRM",
                frame(self.file.first_frame),
                "frame counter of the first row (-1: none)",
            ),
            Card::new(
                "LASTFRM",
                frame(self.file.last_frame),
                "frame counter of the last row (-1: none)",
            ),
            Card::new(
                "NGAPS",
                self.file.gaps,
                "jumps of the frame counter (table GAPS)",
            ),
            Card::new(
                "NMISSING",
                self.file.missing_frames,
                "frames missing at those jumps",
            ),
            Card::new(
                "NFILTCHG",
                self.filters.len() as u64,
                "filter changes (table FILTERS)",
            ),
        ];
        if let Some(first) = self.first_timestamp_ns {
            cards.push(Card::new(
                "DATE-BEG",
                self.spec.clock.fits_date(first),
                "first frame of this file (UTC)",
            ));
            cards.push(Card::new(
                "DATE-END",
                self.spec.clock.fits_date(self.last_timestamp_ns),
                "last frame of this file (UTC)",
            ));
        }
        cards
    }

    fn rotation_due(&self) -> bool {
        self.file.frames > 0
            && (self
                .spec
                .rotate_frames
                .is_some_and(|n| self.file.frames >= n)
                || self
                    .spec
                    .rotate_seconds
                    .is_some_and(|s| self.opened.elapsed().as_secs_f64() >= s))
    }
}

impl<R> Sink for Typed<R>
where
    R: npyz::Serialize + fits::Row,
{
    fn drain(&mut self, record: &mut ServiceRecord, limit: u64) -> anyhow::Result<u64> {
        let mut received = 0;
        while record.frames < limit {
            let Some(Received {
                counter,
                timestamp_ns: ts,
                filter,
                row,
            }) = (self.receive)()?
            else {
                break;
            };
            if self.rotation_due() {
                self.finish(record)?;
                self.segment += 1;
                self.open_file()?;
            }
            record.note(counter);
            if let Some(gap) = self.file.note(counter) {
                self.gaps.push(gap);
            }
            self.first_timestamp_ns.get_or_insert(ts);
            self.last_timestamp_ns = ts;
            if let Some(id) = filter {
                if self.last_filter != Some(id) {
                    self.filters.push(FilterChange {
                        frame_counter: counter,
                        filter_id: id,
                    });
                    self.last_filter = Some(id);
                }
            }
            match self.output.as_mut().expect("a file is open") {
                Output::Npy(w) => w.push(&row).with_context(|| {
                    format!(
                        "cannot write {}",
                        self.spec.dir.join(&self.file.file).display()
                    )
                })?,
                Output::Fits(t) => t.push(&row),
            }
            received += 1;
        }
        Ok(received)
    }

    fn flush(&mut self) -> anyhow::Result<()> {
        let cards = self.progress_cards();
        if let Some(Output::Fits(t)) = self.output.as_mut() {
            t.flush()?;
            t.set(&cards)?;
            t.flush()?;
        }
        Ok(())
    }

    fn publishers(&self) -> usize {
        (self.publishers)()
    }

    fn finish(&mut self, record: &mut ServiceRecord) -> anyhow::Result<()> {
        let cards = self.progress_cards();
        let path = self.spec.dir.join(&self.file.file);
        let result = match self.output.take() {
            None => return Ok(()),
            Some(Output::Npy(w)) => w
                .finish()
                .with_context(|| format!("cannot finish {}", path.display())),
            // The write that failed was reported; the file stays as the
            // last good flush left it.
            Some(Output::Fits(t)) if t.failed() => {
                record.files.push(self.file.clone());
                return Ok(());
            }
            Some(Output::Fits(mut t)) => (|| {
                t.flush()?;
                t.set(&cards)?;
                t.set(&[Card::new(
                    "COMPLETE",
                    true,
                    "T: closed by the recorder; F: cut short",
                )])?;
                let t = t.append_table(
                    "FILTERS",
                    &self.filters,
                    &[Card::new(
                        "COMMENT",
                        "frame_counter: first frame with filter_id (0: no filter)",
                        "",
                    )],
                )?;
                let t = t.append_table("GAPS", &self.gaps, &[])?;
                t.finish()
            })(),
        };
        self.file.complete = result.is_ok();
        record.files.push(self.file.clone());
        result
    }
}

fn header_row(h: &TelemetryHeader) -> (u64, u64, u64, u32, f32) {
    (h.frame_counter, h.timestamp_ns, h.filter_id, h.mode, h.mix)
}

/// A channel writing `R` rows of `columns` (FITS) and `dtype` (numpy).
fn channel<R>(
    spec: FileSpec,
    cfg: &Config,
    receive: Receive<R>,
    publishers: Box<dyn Fn() -> usize>,
    columns: Vec<fits::Column>,
    dtype: npyz::DType,
) -> anyhow::Result<Channel>
where
    R: npyz::Serialize + fits::Row + 'static,
{
    let service = spec.service.clone();
    let mut typed = Typed {
        receive,
        publishers,
        columns,
        dtype,
        spec,
        cfg: cfg.clone(),
        output: None,
        file: FileRecord::default(),
        opened: Instant::now(),
        segment: 0,
        first_timestamp_ns: None,
        last_timestamp_ns: 0,
        filters: Vec::new(),
        gaps: Vec::new(),
        last_filter: None,
    };
    typed.open_file()?;
    Ok(Channel {
        record: ServiceRecord {
            service,
            ..Default::default()
        },
        sink: Box::new(typed),
        last_frame_at: Instant::now(),
    })
}

/// A channel of fixed rows `R` from a service of fixed samples `T`.
fn fixed_channel<T, H, R>(
    factory: iox::Factory<T, H>,
    sub: iox::Sub<T, H>,
    spec: FileSpec,
    cfg: &Config,
    row: fn(&T) -> Received<R>,
) -> anyhow::Result<Channel>
where
    T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    H: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    R: npyz::AutoSerialize + fits::FixedRow + 'static,
{
    use iceoryx2::prelude::PortFactory;
    let name = spec.service.clone();
    let receive = move || -> anyhow::Result<Option<Received<R>>> {
        let s = sub
            .receive()
            .map_err(|e| anyhow!("{name}: receive: {e:?}"))?;
        Ok(s.map(|s| row(s.payload())))
    };
    channel(
        spec,
        cfg,
        Box::new(receive),
        Box::new(move || factory.dynamic_config().number_of_publishers()),
        R::columns(),
        <R as npyz::AutoSerialize>::default_dtype(),
    )
}

/// A channel of wide rows from a slice service: the fixed fields `R` from
/// the header, then the slice as the column `values` (its width the
/// service's [`iox::SLICE_LEN`]; a sample of another length is an error).
fn wide_channel<H, R>(
    factory: iox::Factory<[f32], H>,
    sub: iox::Sub<[f32], H>,
    spec: FileSpec,
    cfg: &Config,
    values: &'static str,
    head: impl Fn(&H, usize) -> Received<R> + 'static,
) -> anyhow::Result<Channel>
where
    H: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    R: npyz::AutoSerialize + fits::FixedRow + 'static,
{
    use iceoryx2::prelude::PortFactory;
    let width = iox::slice_len(&factory)?;
    let name = spec.service.clone();
    let receive = move || -> anyhow::Result<Option<Received<Wide<R>>>> {
        let Some(s) = sub
            .receive()
            .map_err(|e| anyhow!("{name}: receive: {e:?}"))?
        else {
            return Ok(None);
        };
        if s.payload().len() != width {
            anyhow::bail!(
                "{name}: a sample of {} values on a service of {width}",
                s.payload().len()
            );
        }
        let r = head(s.user_header(), width);
        Ok(Some(Received {
            counter: r.counter,
            timestamp_ns: r.timestamp_ns,
            filter: r.filter,
            row: Wide {
                head: r.row,
                values: s.payload().to_vec(),
            },
        }))
    };
    channel(
        spec,
        cfg,
        Box::new(receive),
        Box::new(move || factory.dynamic_config().number_of_publishers()),
        Wide::<R>::columns(values, width),
        wide_dtype::<R>(values, width),
    )
}

fn open_channel(
    s: Source,
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    names: &ServiceNames,
    cfg: &Config,
    args: &RecordArgs,
    clock: Clock,
) -> anyhow::Result<Option<Channel>> {
    let name = s.service_name(names);
    let buffer = cfg.service.subscriber_buffer_frames as usize;
    let history = if args.history {
        cfg.service.history_frames as usize
    } else {
        0
    };
    let spec = |values_unit: &'static str| FileSpec {
        dir: args.out.clone(),
        stem: s.name(),
        service: name.clone(),
        prefix: names.prefix.clone(),
        format: args.format,
        rotate_frames: args.rotate_frames,
        rotate_seconds: args.rotate_seconds,
        values_unit,
        clock,
    };
    macro_rules! open {
        ($t:ty, $h:ty) => {
            match iox::open_existing::<$t, $h>(node, &name)? {
                Some(f) => {
                    let sub = iox::subscriber(&f, buffer, history)?;
                    (f, sub)
                }
                None => return Ok(None),
            }
        };
    }
    macro_rules! open_slice {
        ($h:ty) => {
            match iox::open_existing_slice::<f32, $h>(node, &name)? {
                Some(f) => {
                    let sub = iox::subscriber(&f, buffer, history)?;
                    (f, sub)
                }
                None => return Ok(None),
            }
        };
    }
    let values = |h: &TelemetryHeader, _: usize| Received {
        counter: h.frame_counter,
        timestamp_ns: h.timestamp_ns,
        filter: Some(h.filter_id),
        row: ValuesHead::from(h),
    };
    let ch = match s {
        Source::Trs(Trs::Pol | Trs::Residual) => {
            let (f, sub) = open_slice!(TelemetryHeader);
            wide_channel(f, sub, spec("nm"), cfg, "values_nm", values)?
        }
        Source::Trs(Trs::Slopes) => {
            let (f, sub) = open_slice!(TelemetryHeader);
            // `count` is the row's width, every slope: kept for readers of
            // the layout from before the rows took the service's width.
            let head = |h: &TelemetryHeader, width: usize| {
                let (frame_counter, timestamp_ns, filter_id, mode, mix) = header_row(h);
                Received {
                    counter: h.frame_counter,
                    timestamp_ns: h.timestamp_ns,
                    filter: Some(h.filter_id),
                    row: SlopesHead {
                        frame_counter,
                        timestamp_ns,
                        filter_id,
                        mode,
                        mix,
                        count: width as u32,
                    },
                }
            };
            wide_channel(f, sub, spec("pixel"), cfg, "values_px", head)?
        }
        Source::Trs(Trs::Commands) => {
            let (f, sub) = open_slice!(CommandHeader);
            wide_channel(
                f,
                sub,
                spec("nm"),
                cfg,
                "actuators_nm",
                |h: &CommandHeader, _| Received {
                    counter: h.frame_counter,
                    timestamp_ns: h.timestamp_ns,
                    filter: None,
                    row: CommandHead {
                        frame_counter: h.frame_counter,
                        timestamp_ns: h.timestamp_ns,
                        tip_tilt_nm_per_m: h.tip_tilt_nm_per_m,
                    },
                },
            )?
        }
        Source::Camera => {
            let (f, sub) = open!(CameraFrame, FrameInfo);
            fixed_channel(f, sub, spec("adu"), cfg, |p: &CameraFrame| Received {
                counter: p.frame_counter,
                timestamp_ns: p.timestamp_ns,
                filter: None,
                row: CameraRow::of(p),
            })?
        }
        Source::Trs(Trs::Metrics) => {
            let (f, sub) = open!(FrameMetrics, ());
            fixed_channel(f, sub, spec(""), cfg, |m: &FrameMetrics| {
                let (frame_counter, timestamp_ns, filter_id, mode, mix) = header_row(&m.header);
                Received {
                    counter: m.header.frame_counter,
                    timestamp_ns: m.header.timestamp_ns,
                    filter: Some(m.header.filter_id),
                    row: MetricsRow {
                        frame_counter,
                        timestamp_ns,
                        filter_id,
                        mode,
                        mix,
                        residual_rms_nm: m.step.residual_rms_nm,
                        clipped_actuators: m.step.clipped_actuators,
                        dark_subapertures: m.step.dark_subapertures,
                        compute_latency_ns: m.compute_latency_ns(),
                        wake_delay_ns: m.wake_delay_ns(),
                        deadline_missed: m.deadline_missed,
                        has_truth: m.has_truth,
                        true_residual_rms_nm: m.truth.residual_rms_nm,
                        true_residual_rms_no_tt_nm: m.truth.residual_rms_no_tt_nm,
                        open_loop_rms_nm: m.truth.open_loop_rms_nm,
                        open_loop_rms_no_tt_nm: m.truth.open_loop_rms_no_tt_nm,
                        strehl_k: m.truth.strehl_k,
                        frames_lost_before: m.frames_lost_before,
                        compute_cpu_ns: m.compute_cpu_ns,
                        settings_generation: m.settings_generation,
                        loop_gain: m.loop_gain,
                        loop_leak: m.loop_leak,
                        wfs_noise_nm: m.wfs_noise_nm,
                    },
                }
            })?
        }
    };
    Ok(Some(ch))
}

/// Record until the frame or time limit, a signal, the daemon's going, or
/// an error. Every file is completed whatever ends the recording, and
/// recording.json written; an error is returned after that.
pub fn record(cfg: &Config, args: &RecordArgs) -> anyhow::Result<Vec<ServiceRecord>> {
    args.validate()?;
    iox::init(&cfg.service, iox::Role::Reader)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    plumbing::outputs::trusted_dir(&args.out, "record --out")?;
    // One recorder per directory, held until this process ends.
    let _lock = plumbing::outputs::lock_dir(&args.out, "record --out")?;
    let existing = recording_files(&args.out, &args.services)?;
    if !existing.is_empty() {
        let names: Vec<String> = existing
            .iter()
            .map(|p| {
                p.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
            })
            .collect();
        if !args.force {
            anyhow::bail!(
                "{} already holds a recording ({}): give a new --out, or --force to replace it",
                args.out.display(),
                names.join(", ")
            );
        }
        for p in &existing {
            plumbing::outputs::remove_own(p)?;
        }
        tracing::warn!(out = %args.out.display(), files = %names.join(", "), "--force: the recording that was there is removed");
    }
    let names = ServiceNames::new(&cfg.service.prefix);
    let node = iox::node(&format!(
        "pwfc-recorder:{}:{}",
        names.prefix,
        std::process::id()
    ))?;
    let started_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());

    // Signals stop the recorder while it waits for the services, too.
    let watch = plumbing::signals::Watch::start()?;
    let stop = watch.flag();
    let clock = Clock::now();
    let wait_until = Instant::now() + Duration::from_secs_f64(args.wait_s);
    let mut channels = Vec::new();
    for &s in &args.services {
        loop {
            if let Some(c) = open_channel(s, &node, &names, cfg, args, clock)? {
                channels.push(c);
                break;
            }
            if stop.load(Ordering::Relaxed) {
                return Err(anyhow!(
                    "stopped while waiting for the {} service",
                    s.name()
                ));
            }
            if Instant::now() > wait_until {
                return Err(anyhow!(
                    "no {} service under prefix {:?} after {:.0} s: is pwfcd running (systemctl status pwfcd), with the same service.prefix?",
                    s.name(), names.prefix, args.wait_s
                ));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    tracing::info!(
        out = %args.out.display(),
        format = ?args.format,
        services = ?args.services.iter().map(|s| s.name()).collect::<Vec<_>>(),
        "recording"
    );

    // recording.json from the start, so a killed recorder leaves one.
    let json_base = RecordingJson {
        pwfc_version: env!("CARGO_PKG_VERSION"),
        prefix: &names.prefix,
        format: args.format,
        started_unix_s,
        seconds: 0.0,
        ended: "not yet: still recording, or killed (the files' COMPLETE keyword says which)",
        services: &[],
        layout: match args.format {
            Format::Fits => "each NAME.fits holds one BINTABLE extension, one row per frame (columns as the npy layout), then FILTERS and GAPS; see docs/telemetry.md",
            Format::Npy => "each NAME.npy is a 1-D numpy structured array, one row per frame; see docs/telemetry.md",
        },
    };
    let started: Vec<ServiceRecord> = channels.iter().map(|c| c.record.clone()).collect();
    write_json(
        &args.out,
        &RecordingJson {
            services: &started,
            ..json_base
        },
        JSON_ROOM,
    )?;
    let limit = args.frames.unwrap_or(u64::MAX);
    let t0 = Instant::now();
    let mut last_progress = Instant::now();
    let mut last_flush = Instant::now();
    let mut failure: Option<anyhow::Error> = None;
    let ended: String = loop {
        let mut step = || -> anyhow::Result<()> {
            for c in channels.iter_mut() {
                if c.sink.drain(&mut c.record, limit)? > 0 {
                    c.last_frame_at = Instant::now();
                }
            }
            if last_flush.elapsed() >= Duration::from_millis(500) {
                for c in channels.iter_mut() {
                    c.sink.flush()?;
                }
                last_flush = Instant::now();
            }
            Ok(())
        };
        if let Err(e) = step() {
            failure = Some(e);
            break "an error".into();
        }
        if channels.iter().all(|c| c.record.frames >= limit) {
            break format!("{limit} frames recorded");
        }
        if args
            .seconds
            .is_some_and(|s| t0.elapsed().as_secs_f64() >= s)
        {
            break "the time limit".into();
        }
        if stop.load(Ordering::Relaxed) {
            break "a signal".into();
        }
        if let Some(c) = channels.iter().find(|c| {
            c.last_frame_at.elapsed() > Duration::from_millis(500) && c.sink.publishers() == 0
        }) {
            tracing::warn!(service = %c.record.service, "the daemon stopped publishing: the recording ends here");
            break "the daemon stopped".into();
        }
        if let Some(c) = channels
            .iter()
            .find(|c| c.last_frame_at.elapsed().as_secs_f64() > args.idle_timeout_s)
        {
            failure = Some(anyhow!(
                "no frame from {} for {:.0} s although a publisher is registered: is pwfcd stalled, or did it die (systemctl status pwfcd)?",
                c.record.service, args.idle_timeout_s
            ));
            break "no frames".into();
        }
        if last_progress.elapsed() > Duration::from_secs(5) {
            let f: Vec<String> = channels
                .iter()
                .map(|c| format!("{} {}", c.record.files.len().max(1), c.record.frames))
                .collect();
            tracing::info!("recorded frames (files, frames): {}", f.join(", "));
            last_progress = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    stop.store(true, Ordering::Relaxed);
    let mut records = Vec::new();
    for mut c in channels {
        if let Err(e) = c.sink.finish(&mut c.record) {
            tracing::error!("{e:#}");
            failure.get_or_insert(e);
        }
        if c.record.gaps > 0 {
            tracing::warn!(
                service = %c.record.service,
                gaps = c.record.gaps,
                missing = c.record.missing_frames,
                "frames missing from the stream: the frames the loop lost (pwfcctl status: lost frames; the metrics' frames_lost_before) and, if more are missing, frames this recorder fell a whole buffer behind for (raise service.subscriber_buffer_frames or give the recorder a CPU)"
            );
        }
        records.push(c.record);
    }
    let ended = match &failure {
        Some(e) => format!("{ended}: {e:#}"),
        None => ended,
    };
    let json = RecordingJson {
        ended: &ended,
        seconds: t0.elapsed().as_secs_f64(),
        services: &records,
        ..json_base
    };
    if let Err(e) = write_last_json(&args.out, &json) {
        failure.get_or_insert(e);
    }
    // After a signal the recorder stops at once: `pwfcd aot DIR` writes it.
    let signalled = ended == "a signal";
    if args.format == Format::Fits && args.aot_frames > 0 && signalled {
        tracing::info!(
            "stopped by a signal: aot.fits not written (`pwfcd aot {}` writes it)",
            args.out.display()
        );
    }
    if args.format == Format::Fits && args.aot_frames > 0 && failure.is_none() && !signalled {
        match write_aot(cfg, &args.out, args.aot_frames as usize) {
            Ok(frames) => tracing::info!(
                file = %args.out.join("aot.fits").display(),
                frames,
                "AOT file written (frames that both slopes and commands hold)"
            ),
            Err(e) => {
                tracing::error!("{e:#}");
                failure = Some(e);
            }
        }
    }
    if let Some(e) = failure {
        return Err(e.context(format!(
            "recording in {} ended early; the files hold every frame up to the error",
            args.out.display()
        )));
    }
    tracing::info!(out = %args.out.display(), ended = %ended, "recording finished");
    Ok(records)
}
