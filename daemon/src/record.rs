//! `pwfcd record`: a TRS subscriber that writes telemetry to numpy files.
//!
//! Each service goes to `DIR/NAME.npy`, a 1-D structured array with one row
//! per frame (`np.load("pol.npy")["values_nm"]` is frames × 349), and
//! `DIR/recording.json` says what was recorded: frame ranges, gaps (frames
//! the recorder lost because it fell a whole subscriber buffer behind), the
//! prefix and the time. A file is complete when the recorder stops (frame or
//! time limit reached, SIGINT or SIGTERM).

use crate::service::iox::{self, Sub};
use anyhow::{anyhow, Context};
use clap::ValueEnum;
use config::Config;
use protocol::services::{
    FrameMetrics, PolFrame, ResidualFrame, ServiceNames, SlopesFrame, TelemetryHeader, MAX_SLOPES,
};
use protocol::{DmCommand, N_ACTUATORS};
use serde::Serialize;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrsService {
    Pol,
    Residual,
    Slopes,
    Commands,
    Metrics,
}

impl TrsService {
    pub fn name(self) -> &'static str {
        match self {
            TrsService::Pol => "pol",
            TrsService::Residual => "residual",
            TrsService::Slopes => "slopes",
            TrsService::Commands => "commands",
            TrsService::Metrics => "metrics",
        }
    }

    fn service_name(self, n: &ServiceNames) -> String {
        match self {
            TrsService::Pol => n.pol(),
            TrsService::Residual => n.residual(),
            TrsService::Slopes => n.slopes(),
            TrsService::Commands => n.commands(),
            TrsService::Metrics => n.metrics(),
        }
    }
}

pub struct RecordArgs {
    pub services: Vec<TrsService>,
    pub frames: Option<u64>,
    pub seconds: Option<f64>,
    pub out: PathBuf,
    /// Ask for the publisher's recent history on connecting.
    pub history: bool,
    /// Seconds to wait for the daemon's services to appear.
    pub wait_s: f64,
}

/// One POL or residual frame as a numpy row.
#[derive(npyz::Serialize, npyz::Deserialize, npyz::AutoSerialize, Clone, Copy)]
pub struct ValuesRow {
    frame_counter: u64,
    timestamp_ns: u64,
    filter_id: u64,
    mode: u32,
    mix: f32,
    values_nm: [f32; N_ACTUATORS],
}

impl ValuesRow {
    fn new(h: &TelemetryHeader, values_nm: [f32; N_ACTUATORS]) -> ValuesRow {
        ValuesRow {
            frame_counter: h.frame_counter,
            timestamp_ns: h.timestamp_ns,
            filter_id: h.filter_id,
            mode: h.mode,
            mix: h.mix,
            values_nm,
        }
    }
}

/// A `pol.npy` this recorder wrote, as a training record: the longest
/// stretch of contiguous frames (training needs contiguous frames).
pub fn read_pol_recording(bytes: &[u8], path: &Path) -> anyhow::Result<rtc::filter::PolRecord> {
    let rows: Vec<ValuesRow> = npyz::NpyFile::new(bytes)?.into_vec().with_context(|| {
        format!(
            "{}: not a pwfcd POL recording (fields frame_counter, …, values_nm[349])",
            path.display()
        )
    })?;
    let (mut best, mut start) = ((0usize, 0usize), 0usize);
    for i in 1..=rows.len() {
        if i == rows.len() || rows[i].frame_counter != rows[i - 1].frame_counter + 1 {
            if i - start > best.1 - best.0 {
                best = (start, i);
            }
            start = i;
        }
    }
    let stretch = &rows[best.0..best.1];
    if stretch.len() < rows.len() {
        tracing::warn!(
            file = %path.display(),
            frames = rows.len(),
            used = stretch.len(),
            "the recording has gaps: training on its longest contiguous stretch"
        );
    }
    let mut record = rtc::filter::PolRecord::new(
        N_ACTUATORS,
        stretch.first().map_or(0, |r| r.frame_counter),
        stretch.len(),
    );
    for r in stretch {
        if r.values_nm.iter().any(|v| !v.is_finite()) {
            anyhow::bail!(
                "{}: frame {} holds non-finite values",
                path.display(),
                r.frame_counter
            );
        }
        record.push(&r.values_nm);
    }
    Ok(record)
}

#[derive(npyz::Serialize, npyz::AutoSerialize, Clone, Copy)]
struct SlopesRow {
    frame_counter: u64,
    timestamp_ns: u64,
    filter_id: u64,
    mode: u32,
    mix: f32,
    count: u32,
    values_px: [f32; MAX_SLOPES],
}

#[derive(npyz::Serialize, npyz::AutoSerialize, Clone, Copy)]
struct CommandRow {
    frame_counter: u64,
    timestamp_ns: u64,
    actuators_nm: [f32; N_ACTUATORS],
    tip_tilt_nm_per_m: [f32; 2],
}

#[derive(npyz::Serialize, npyz::AutoSerialize, Clone, Copy)]
struct MetricsRow {
    frame_counter: u64,
    timestamp_ns: u64,
    filter_id: u64,
    mode: u32,
    mix: f32,
    residual_rms_nm: f32,
    clipped_actuators: u32,
    dark_subapertures: u32,
    compute_latency_ns: u64,
    wake_delay_ns: u64,
    deadline_missed: u32,
    has_truth: u32,
    true_residual_rms_nm: f32,
    true_residual_rms_no_tt_nm: f32,
    open_loop_rms_nm: f32,
    open_loop_rms_no_tt_nm: f32,
    strehl_k: f32,
    frames_lost_before: u64,
    compute_cpu_ns: u64,
    settings_generation: u64,
    loop_gain: f32,
    loop_leak: f32,
}

type Writer<R> = npyz::NpyWriter<R, BufWriter<File>>;

fn writer<R: npyz::AutoSerialize>(path: &Path) -> anyhow::Result<Writer<R>> {
    use npyz::WriterBuilder;
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    npyz::WriteOptions::new()
        .default_dtype()
        .writer(BufWriter::new(file))
        .begin_1d()
        .with_context(|| format!("cannot write {}", path.display()))
}

/// What was recorded from one service.
#[derive(Serialize, Default, Clone)]
pub struct ServiceRecord {
    pub file: String,
    pub service: String,
    pub frames: u64,
    pub first_frame: Option<u64>,
    pub last_frame: Option<u64>,
    /// Places where the frame counter jumped, and the frames missing there.
    pub gaps: u64,
    pub missing_frames: u64,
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

#[derive(Serialize)]
struct RecordingJson<'a> {
    pwfc_version: &'a str,
    prefix: &'a str,
    started_unix_s: f64,
    seconds: f64,
    services: Vec<ServiceRecord>,
    layout: &'a str,
}

/// A subscriber and the file it writes to.
struct Channel {
    record: ServiceRecord,
    sink: Box<dyn Sink>,
}

/// One service's subscriber and writer, whatever their types.
trait Sink {
    /// Receive what is waiting (up to `limit` frames in all) and write it.
    fn drain(&mut self, record: &mut ServiceRecord, limit: u64) -> anyhow::Result<()>;
    /// Complete the file (npyz writes the row count into the header).
    fn finish(self: Box<Self>) -> anyhow::Result<()>;
}

struct Typed<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static, R: npyz::Serialize> {
    sub: Sub<T>,
    writer: Writer<R>,
    path: String,
    counter: fn(&T) -> u64,
    row: fn(&T) -> R,
}

impl<T, R> Sink for Typed<T, R>
where
    T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    R: npyz::AutoSerialize,
{
    fn drain(&mut self, record: &mut ServiceRecord, limit: u64) -> anyhow::Result<()> {
        while record.frames < limit {
            let Some(s) = self.sub.receive().map_err(|e| anyhow!("receive: {e:?}"))? else {
                break;
            };
            let p = s.payload();
            record.note((self.counter)(p));
            self.writer
                .push(&(self.row)(p))
                .with_context(|| format!("cannot write {}", self.path))?;
        }
        Ok(())
    }

    fn finish(self: Box<Self>) -> anyhow::Result<()> {
        let path = self.path;
        self.writer
            .finish()
            .with_context(|| format!("cannot finish {path}"))
    }
}

fn header_row(h: &TelemetryHeader) -> (u64, u64, u64, u32, f32) {
    (h.frame_counter, h.timestamp_ns, h.filter_id, h.mode, h.mix)
}

fn channel<T, R>(
    sub: Sub<T>,
    path: &Path,
    counter: fn(&T) -> u64,
    row: fn(&T) -> R,
) -> anyhow::Result<Channel>
where
    T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
    R: npyz::AutoSerialize + 'static,
{
    Ok(Channel {
        record: ServiceRecord {
            file: path
                .file_name()
                .map_or(String::new(), |f| f.to_string_lossy().into_owned()),
            ..Default::default()
        },
        sink: Box::new(Typed {
            sub,
            writer: writer::<R>(path)?,
            path: path.display().to_string(),
            counter,
            row,
        }),
    })
}

fn open_channel(
    s: TrsService,
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    names: &ServiceNames,
    cfg: &Config,
    args: &RecordArgs,
) -> anyhow::Result<Option<Channel>> {
    let name = s.service_name(names);
    let path = args.out.join(format!("{}.npy", s.name()));
    let buffer = cfg.service.subscriber_buffer_frames as usize;
    let history = if args.history {
        cfg.service.history_frames as usize
    } else {
        0
    };
    macro_rules! sub {
        ($t:ty) => {
            match iox::open_existing::<$t, ()>(node, &name)? {
                Some(f) => iox::subscriber(&f, buffer, history)?,
                None => return Ok(None),
            }
        };
    }
    let mut ch = match s {
        TrsService::Pol => channel(
            sub!(PolFrame),
            &path,
            |p: &PolFrame| p.header.frame_counter,
            |p: &PolFrame| ValuesRow::new(&p.header, p.values_nm),
        )?,
        TrsService::Residual => channel(
            sub!(ResidualFrame),
            &path,
            |p: &ResidualFrame| p.header.frame_counter,
            |p: &ResidualFrame| ValuesRow::new(&p.header, p.values_nm),
        )?,
        TrsService::Slopes => channel(
            sub!(SlopesFrame),
            &path,
            |p: &SlopesFrame| p.header.frame_counter,
            |p: &SlopesFrame| {
                let (frame_counter, timestamp_ns, filter_id, mode, mix) = header_row(&p.header);
                SlopesRow {
                    frame_counter,
                    timestamp_ns,
                    filter_id,
                    mode,
                    mix,
                    count: p.count,
                    values_px: p.values_px,
                }
            },
        )?,
        TrsService::Commands => channel(
            sub!(DmCommand),
            &path,
            |p: &DmCommand| p.frame_counter,
            |p: &DmCommand| CommandRow {
                frame_counter: p.frame_counter,
                timestamp_ns: p.timestamp_ns,
                actuators_nm: p.actuators_nm,
                tip_tilt_nm_per_m: p.tip_tilt_nm_per_m,
            },
        )?,
        TrsService::Metrics => channel(
            sub!(FrameMetrics),
            &path,
            |p: &FrameMetrics| p.header.frame_counter,
            |m: &FrameMetrics| {
                let (frame_counter, timestamp_ns, filter_id, mode, mix) = header_row(&m.header);
                MetricsRow {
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
                }
            },
        )?,
    };
    ch.record.service = name;
    Ok(Some(ch))
}

pub fn record(cfg: &Config, args: &RecordArgs) -> anyhow::Result<Vec<ServiceRecord>> {
    if args.services.is_empty() {
        return Err(anyhow!(
            "name at least one service to record (--service pol, ...)"
        ));
    }
    iox::init_logging();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let names = ServiceNames::new(&cfg.service.prefix);
    let node = iox::node(&format!(
        "pwfc-recorder:{}:{}",
        names.prefix,
        std::process::id()
    ))?;
    let started_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());

    let wait_until = Instant::now() + Duration::from_secs_f64(args.wait_s);
    let mut channels = Vec::new();
    for &s in &args.services {
        loop {
            if let Some(c) = open_channel(s, &node, &names, cfg, args)? {
                channels.push(c);
                break;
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
        services = ?args.services.iter().map(|s| s.name()).collect::<Vec<_>>(),
        "recording"
    );

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("pwfc-signals".into())
            .spawn(move || crate::service::wait_for_stop(&stop))?;
    }
    let limit = args.frames.unwrap_or(u64::MAX);
    let t0 = Instant::now();
    let mut last_progress = Instant::now();
    loop {
        for c in channels.iter_mut() {
            c.sink.drain(&mut c.record, limit)?;
        }
        let done = channels.iter().all(|c| c.record.frames >= limit)
            || args
                .seconds
                .is_some_and(|s| t0.elapsed().as_secs_f64() >= s)
            || stop.load(Ordering::Relaxed);
        if done {
            break;
        }
        if last_progress.elapsed() > Duration::from_secs(5) {
            let f: Vec<String> = channels
                .iter()
                .map(|c| format!("{} {}", c.record.file, c.record.frames))
                .collect();
            tracing::info!("recorded frames: {}", f.join(", "));
            last_progress = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    let mut records = Vec::new();
    for c in channels {
        c.sink.finish()?;
        if c.record.gaps > 0 {
            tracing::warn!(
                file = %c.record.file,
                gaps = c.record.gaps,
                missing = c.record.missing_frames,
                "frames missing: the recorder fell a whole buffer behind (raise service.subscriber_buffer_frames or give the recorder a CPU)"
            );
        }
        records.push(c.record);
    }
    let json = RecordingJson {
        pwfc_version: env!("CARGO_PKG_VERSION"),
        prefix: &names.prefix,
        started_unix_s,
        seconds: t0.elapsed().as_secs_f64(),
        services: records.clone(),
        layout: "each NAME.npy is a 1-D numpy structured array, one row per frame; see README.md, 'Recording telemetry'",
    };
    let path = args.out.join("recording.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    tracing::info!(out = %args.out.display(), "recording finished");
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A recording with a gap trains on its longest contiguous stretch, in order.
    #[test]
    fn a_pol_recording_reads_back_as_its_longest_contiguous_stretch() {
        let path = std::env::temp_dir().join(format!("pwfc-pol-{}.npy", std::process::id()));
        let mut w = writer::<ValuesRow>(&path).unwrap();
        let counters: Vec<u64> = (100..110).chain(200..230).chain(300..305).collect();
        for &k in &counters {
            let header = TelemetryHeader {
                frame_counter: k,
                ..Default::default()
            };
            w.push(&ValuesRow::new(&header, [k as f32; N_ACTUATORS]))
                .unwrap();
        }
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let record = read_pol_recording(&bytes, &path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(record.first_frame, 200);
        assert_eq!(record.frames(), 30);
        for i in 0..30 {
            assert_eq!(record.data[i * N_ACTUATORS], (200 + i) as f32);
        }
        // The plain-array loader takes the same file through its dtype check.
        let path2 = std::env::temp_dir().join(format!("pwfc-pol2-{}.npy", std::process::id()));
        std::fs::write(&path2, &bytes).unwrap();
        let via_loader = crate::filter_file::load_pol(&path2, N_ACTUATORS).unwrap();
        std::fs::remove_file(&path2).unwrap();
        assert_eq!(via_loader.frames(), 30);
    }
}
