//! `pwfcd benchmark`: the service at Keck size and a high frame rate, with
//! the figures a real-time engineer asks for. The simulator cannot render
//! frames at 2 kHz on this machine, so the camera thread replays frames it
//! rendered beforehand (closed loop, with noise); everything after the camera
//! — shared memory, the pinned RT thread, the step with the predictor, the
//! TRS, the filter worker rebuilding — runs exactly as in the service.
//!
//! Compute latency (frame in hand → command published) is measured apart from
//! the OS's wake-up delays (camera published → frame in hand, and the camera's
//! own clock wake-ups), which on a shared VM are not ours to fix.

use config::{Config, PupilShape};
use hdrhistogram::Histogram;
use protocol::hardware::{AoHardware, HardwareError, LightSource, WfsGeometry};
use protocol::{CameraFrame, MirrorCommand};
use rtc::filter::Filter;
use serde::Serialize;
use service::{camera::ServeReport, trs::Latencies, Hardware, Options};
use std::path::PathBuf;
use std::time::Instant;

pub struct BenchmarkArgs {
    pub seconds: f64,
    pub rate_hz: f64,
    pub json: Option<PathBuf>,
    pub replay_frames: usize,
}

/// Frames rendered once, played back in a loop with fresh counters.
struct Replay {
    frames: Vec<Box<CameraFrame>>,
    geometry: WfsGeometry,
    next: u64,
    first_counter: u64,
}

impl AoHardware for Replay {
    fn geometry(&self) -> WfsGeometry {
        self.geometry.clone()
    }
    fn set_light_source(&mut self, _: LightSource) {}
    fn read_frame(&mut self, frame: &mut CameraFrame) -> Result<(), HardwareError> {
        let i = (self.next % self.frames.len() as u64) as usize;
        frame.pixels.copy_from_slice(&self.frames[i].pixels);
        frame.frame_counter = self.first_counter + self.next;
        self.next += 1;
        Ok(())
    }
    fn apply_command(&mut self, _: &MirrorCommand) -> Result<(), HardwareError> {
        Ok(())
    }
    fn settle_frames(&self) -> usize {
        1
    }
}

#[derive(Serialize)]
struct Quantiles {
    p50: f64,
    p99: f64,
    p999: f64,
    max: f64,
    samples: u64,
}

impl Quantiles {
    fn us(h: &Histogram<u64>) -> Quantiles {
        let q = |x: f64| h.value_at_quantile(x) as f64 / 1e3;
        Quantiles {
            p50: q(0.5),
            p99: q(0.99),
            p999: q(0.999),
            max: h.max() as f64 / 1e3,
            samples: h.len(),
        }
    }
}

#[derive(Serialize)]
struct Report {
    benchmark: &'static str,
    machine: String,
    cpus: usize,
    seconds: f64,
    frame_rate_hz: f64,
    actuators: usize,
    slopes: usize,
    history: usize,
    mix: f64,
    frames: u64,
    /// Frame in hand → command published (µs), wall clock.
    compute_latency_us: Quantiles,
    /// The same in the RT thread's CPU time (µs): without preemption and steal.
    compute_cpu_us: Quantiles,
    /// Camera published → frame in the RT thread's hands (µs): OS wake-up and transport.
    wake_up_us: Quantiles,
    /// How late the camera thread's clock wake-ups were (µs): the OS's jitter.
    camera_clock_late_us: Quantiles,
    /// Exposures the camera thread made late after its own stalls and
    /// delivered back to back (sim.after_stall = "burst"), and those it lost.
    camera_frames_burst: u64,
    camera_frames_skipped: u64,
    /// Interval between consecutive camera frames (µs).
    frame_interval_us: Quantiles,
    /// Camera frames that never reached the pipeline.
    dropped_frames: u64,
    /// Commands published later than one frame period after the camera frame.
    deadline_misses: u64,
    telemetry_dropped: u64,
    filter_swaps: u64,
    filters_built: u64,
    filters_rejected: u64,
    /// The machine's noise floor on the RT thread's CPU, measured first.
    machine_noise: NoiseFloor,
    /// The step alone, back to back on one thread, frames per second.
    unpaced_frames_per_s: f64,
    /// The same, the critical path only: frame → command (µs per frame).
    unpaced_critical_path_us: f64,
    /// The rest of the frame after the command is out: the residual, POL,
    /// history and the next frame's preparation (µs per frame).
    unpaced_after_command_us: f64,
    /// Fraction of those frames whose command was the one matrix K·s + b.
    one_matrix_fraction: f64,
    target_compute_p999_us: f64,
    target_met: bool,
    /// The target judged on the CPU-time figure.
    target_met_in_cpu_time: bool,
}

/// The machine's own noise floor: a thread that only reads the clock, on the
/// RT thread's CPU, and the gaps between consecutive reads (the time the OS
/// or the hypervisor took the CPU away). No pipeline can do better than this.
#[derive(Serialize)]
struct NoiseFloor {
    seconds: f64,
    /// Gaps longer than 10 µs, per second.
    gaps_over_10us_per_s: f64,
    /// Gaps longer than 100 µs, per second.
    gaps_over_100us_per_s: f64,
    /// Fraction of the time lost in gaps longer than 10 µs.
    lost_fraction: f64,
    /// The gaps longer than 10 µs (µs).
    gap_us: Quantiles,
}

fn noise_floor(cfg: &Config, seconds: f64) -> anyhow::Result<NoiseFloor> {
    let rt = cfg.realtime.clone();
    std::thread::Builder::new()
        .name("pwfc-noise".into())
        .spawn(move || {
            service::realtime::apply(&rt);
            let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
            let start = protocol::monotonic_ns();
            let end = start + (seconds * 1e9) as u64;
            let (mut last, mut lost, mut over_100) = (start, 0u64, 0u64);
            loop {
                let t = protocol::monotonic_ns();
                let gap = t - last;
                last = t;
                if gap > 10_000 {
                    let _ = h.record(gap.min(10_000_000_000));
                    lost += gap;
                    over_100 += (gap > 100_000) as u64;
                }
                if t >= end {
                    break;
                }
            }
            Ok(NoiseFloor {
                seconds,
                gaps_over_10us_per_s: h.len() as f64 / seconds,
                gaps_over_100us_per_s: over_100 as f64 / seconds,
                lost_fraction: lost as f64 / (seconds * 1e9),
                gap_us: Quantiles::us(&h),
            })
        })?
        .join()
        .map_err(|_| anyhow::anyhow!("the noise probe panicked"))?
}

/// The benchmark's configuration: the user's, at Keck size.
pub fn configure(base: &Config, args: &BenchmarkArgs) -> anyhow::Result<Config> {
    if !(args.seconds.is_finite() && args.seconds >= 1.0 && args.seconds <= 86_400.0) {
        anyhow::bail!(
            "--seconds {}: give the run's length in seconds, from 1 to 86400",
            args.seconds
        );
    }
    if !(args.rate_hz.is_finite() && args.rate_hz >= 1.0 && args.rate_hz <= 10_000.0) {
        anyhow::bail!(
            "--rate {}: give a frame rate from 1 to 10000 Hz",
            args.rate_hz
        );
    }
    if args.replay_frames == 0 || args.replay_frames > 100_000 {
        anyhow::bail!(
            "--replay-frames {}: give 1 to 100000 frames to render and replay",
            args.replay_frames
        );
    }
    let mut cfg = base.clone();
    cfg.r#loop.frame_rate_hz = args.rate_hz;
    // A 10.95 m disc on the 20 × 20 grid: 308 subapertures, 616 slopes
    // (the Keck RTC's ≈ 608); the hexagonal Keck pupil has 244.
    cfg.sim.pupil.shape = PupilShape::Circular;
    cfg.sim.pupil.circular_diameter_m = 10.95;
    cfg.sim.pupil.circular_obscuration_m = 0.0;
    cfg.predictor.history = 10;
    cfg.realtime.measure_cpu_time = true;
    if cfg.predictor.mix == 0.0 {
        cfg.predictor.mix = 0.4;
    }
    if cfg.service.prefix == config::ServiceConfig::default().prefix {
        cfg.service.prefix = "pwfc-benchmark".into();
    }
    let problems = cfg.validate();
    if !problems.is_empty() {
        let list: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
        anyhow::bail!(
            "the benchmark configuration is invalid:\n  {}",
            list.join("\n  ")
        );
    }
    Ok(cfg)
}

pub fn run(base: &Config, args: &BenchmarkArgs) -> anyhow::Result<()> {
    let cfg = configure(base, args)?;
    let noise = noise_floor(&cfg, 3.0)?;
    tracing::info!(
        gaps_over_100us_per_s = format!("{:.0}", noise.gaps_over_100us_per_s),
        lost_percent = format!("{:.2}", 100.0 * noise.lost_fraction),
        "machine noise floor measured"
    );
    let (mut hw, mut pipeline) = service::startup::build(&cfg)?;
    hw.set_light_source(LightSource::Science);
    // Render closed-loop frames to replay.
    let mut frames = Vec::with_capacity(args.replay_frames);
    let mut command = MirrorCommand::flat(pipeline.actuators());
    for _ in 0..args.replay_frames {
        let mut f = CameraFrame::new_boxed();
        hw.read_frame(&mut f)?;
        pipeline.step(&f, &mut command);
        hw.apply_command(&command)?;
        frames.push(f);
    }
    let slopes = pipeline.slopes_px().len();
    let actuators = pipeline.actuators();
    let first_counter = frames.last().map_or(0, |f| f.frame_counter + 1);
    let mut filter = Filter::persistence(actuators, 10);
    filter.meta.id = 1;
    pipeline
        .adopt_filter(filter)
        .map_err(|_| anyhow::anyhow!("the benchmark filter does not fit"))?;

    // Unpaced: the step back to back on the replayed frames.
    let mut replay = Replay {
        frames,
        geometry: hw.geometry(),
        next: 0,
        first_counter,
    };
    let unpaced_frames = 20_000u64;
    let mut frame = CameraFrame::new_boxed();
    let one_matrix_before = pipeline.one_matrix_steps();
    let (mut critical, mut after, t0) = (0u64, 0u64, Instant::now());
    for _ in 0..unpaced_frames {
        replay.read_frame(&mut frame)?;
        let s = protocol::monotonic_ns();
        pipeline.command(&frame, &mut command);
        let sent = protocol::monotonic_ns();
        pipeline.complete();
        pipeline.prepare_next();
        critical += sent - s;
        after += protocol::monotonic_ns() - sent;
    }
    let unpaced_fps = unpaced_frames as f64 / t0.elapsed().as_secs_f64();
    let one_matrix_fraction =
        (pipeline.one_matrix_steps() - one_matrix_before) as f64 / unpaced_frames as f64;
    replay.first_counter += replay.next;
    replay.next = 0;
    drop(hw);

    let total = (args.seconds * args.rate_hz).round() as u64;
    tracing::info!(
        seconds = args.seconds,
        rate_hz = args.rate_hz,
        slopes,
        frames = total,
        "benchmark running; the status line shows the progress"
    );
    let report = service::run_with(
        &cfg,
        Options {
            max_frames: Some(total),
            rt_hooks: None,
        },
        |_| Ok(Hardware::Embedded(Box::new(replay), Box::new(pipeline))),
    )?;
    let lat: &Latencies = &report.latencies;
    let camera: Option<&ServeReport> = report.camera.as_ref();
    let empty = Histogram::<u64>::new(3)?;
    let compute = Quantiles::us(&lat.compute);
    let target = 100.0;
    let out = Report {
        benchmark: "pwfcd service, Keck size, replayed camera",
        machine: std::fs::read_to_string("/proc/sys/kernel/hostname")
            .unwrap_or_default()
            .trim()
            .to_string(),
        cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        seconds: args.seconds,
        frame_rate_hz: args.rate_hz,
        actuators,
        slopes,
        history: 10,
        mix: cfg.predictor.mix,
        frames: report.frames,
        target_met: compute.p999 < target,
        target_met_in_cpu_time: Quantiles::us(&lat.compute_cpu).p999 < target,
        compute_latency_us: compute,
        compute_cpu_us: Quantiles::us(&lat.compute_cpu),
        wake_up_us: Quantiles::us(&lat.wake),
        camera_clock_late_us: Quantiles::us(camera.map_or(&empty, |c| &c.wake_late)),
        camera_frames_burst: camera.map_or(0, |c| c.counts.frames_burst),
        camera_frames_skipped: camera.map_or(0, |c| c.counts.frames_lost),
        frame_interval_us: Quantiles::us(&lat.interval),
        dropped_frames: report.frames_lost,
        deadline_misses: report.deadline_misses,
        telemetry_dropped: report.telemetry_dropped,
        filter_swaps: report.filter_swaps,
        filters_built: report.worker.builds,
        filters_rejected: report.worker.rejected,
        machine_noise: noise,
        unpaced_frames_per_s: unpaced_fps,
        unpaced_critical_path_us: critical as f64 / unpaced_frames as f64 / 1e3,
        unpaced_after_command_us: after as f64 / unpaced_frames as f64 / 1e3,
        one_matrix_fraction,
        target_compute_p999_us: target,
    };
    let q = |name: &str, q: &Quantiles| {
        println!(
            "{name:<34} p50 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>9.1}",
            q.p50, q.p99, q.p999, q.max
        )
    };
    println!(
        "\npwfcd benchmark: {} frames at {} Hz ({:.0} s), M = {}, {} slopes, n = 10, m = {}",
        out.frames, out.frame_rate_hz, out.seconds, out.actuators, out.slopes, out.mix
    );
    q("compute latency, wall clock (µs)", &out.compute_latency_us);
    q("compute, RT thread CPU time (µs)", &out.compute_cpu_us);
    q("wake-up: camera → RT thread (µs)", &out.wake_up_us);
    q("camera clock wake-up late (µs)", &out.camera_clock_late_us);
    q("frame interval (µs)", &out.frame_interval_us);
    println!(
        "dropped frames {} | deadline misses {} | telemetry dropped {} | filter swaps {} (built {}, rejected {})",
        out.dropped_frames,
        out.deadline_misses,
        out.telemetry_dropped,
        out.filter_swaps,
        out.filters_built,
        out.filters_rejected
    );
    let n = &out.machine_noise;
    println!(
        "machine noise floor (a thread that only reads the clock): {:.0} gaps > 10 µs/s, {:.0} > 100 µs/s, {:.2}% of the time lost; gaps µs p50 {:.0} p99 {:.0} max {:.0}",
        n.gaps_over_10us_per_s,
        n.gaps_over_100us_per_s,
        100.0 * n.lost_fraction,
        n.gap_us.p50,
        n.gap_us.p99,
        n.gap_us.max
    );
    println!(
        "unpaced: {:.0} frames/s, critical path {:.1} µs per frame ({:.0}% by the one matrix K·s + b), then {:.1} µs after the command",
        out.unpaced_frames_per_s,
        out.unpaced_critical_path_us,
        100.0 * out.one_matrix_fraction,
        out.unpaced_after_command_us
    );
    let verdict = |met: bool| if met { "met" } else { "NOT met" };
    println!(
        "target: compute latency p99.9 < {target} µs: {} in wall-clock time, {} in CPU time",
        verdict(out.target_met),
        verdict(out.target_met_in_cpu_time)
    );
    let json = serde_json::to_string_pretty(&out)?;
    if let Some(path) = &args.json {
        plumbing::outputs::replace(path, (json.clone() + "\n").as_bytes())?;
    }
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}
