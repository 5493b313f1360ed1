//! `pwfcd simulate`: the step unpaced on the simulator, with a summary of
//! every metric (median and standard deviation) and the speed; and `pwfcd
//! train`, a filter from recorded or simulated POL.

use anyhow::Context;
use config::Config;
use protocol::stat::Stat;
use rtc::runner::{run_unpaced, FrameRecord};
use serde::Serialize;
use service::startup::build;
use std::path::Path;
use std::time::Instant;

#[derive(Serialize)]
pub struct Summary {
    pub mode: String,
    pub profile: String,
    pub frames: u64,
    pub settle_frames: u64,
    pub frame_rate_hz: f64,
    pub gain: f64,
    pub latency_frames: f64,
    /// RMS of the reconstructed residual over the actuators (piston, tip/tilt removed), nm.
    pub residual_rms_nm: Stat,
    pub true_residual_rms_nm: Stat,
    pub true_residual_rms_no_tt_nm: Stat,
    pub open_loop_rms_nm: Stat,
    pub open_loop_rms_no_tt_nm: Stat,
    pub strehl_k: Stat,
    pub clipped_actuators: Stat,
    pub step_compute_us: Stat,
    /// Whole frames (simulator + step) per second of wall time.
    pub frames_per_second: f64,
    /// frames_per_second / frame_rate_hz: above 1 is faster than real time.
    pub real_time_factor: f64,
}

pub fn simulate(
    cfg: &Config,
    frames: u64,
    settle: u64,
    json: bool,
    csv: Option<&Path>,
) -> anyhow::Result<()> {
    // What can fail after the run, checked before it: the memory for every
    // frame's record and the CSV file.
    let record_bytes = frames.saturating_mul(std::mem::size_of::<FrameRecord>() as u64);
    if let Some(available) = available_memory_bytes() {
        if record_bytes > available / 2 {
            anyhow::bail!(
                "--frames {frames} would keep {:.1} GB of per-frame records and this machine has {:.1} GB available: give at most --frames {}",
                record_bytes as f64 / 1e9,
                available as f64 / 1e9,
                available / 2 / std::mem::size_of::<FrameRecord>() as u64
            );
        }
    }
    if let Some(path) = csv {
        plumbing::outputs::file(path, "--csv").context("cannot write the CSV file")?;
    }
    let (mut hw, mut pipeline) = build(cfg)?;
    let mut records: Vec<FrameRecord> = Vec::with_capacity(frames as usize);
    let t0 = Instant::now();
    run_unpaced(&mut hw, &mut pipeline, frames, |r, _| records.push(*r))?;
    let wall = t0.elapsed().as_secs_f64();
    if let Some(path) = csv {
        write_csv(path, &records).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let kept = &records[(settle as usize).min(records.len())..];
    let stat =
        |f: &dyn Fn(&FrameRecord) -> f64| Stat::of(&mut kept.iter().map(f).collect::<Vec<_>>());
    let truth = |f: fn(&protocol::TruthMetrics) -> f32| {
        move |r: &FrameRecord| r.truth.map_or(f64::NAN, |t| f(&t) as f64)
    };
    let fps = frames as f64 / wall;
    let summary = Summary {
        mode: format!("{:?}", cfg.sim.mode).to_lowercase(),
        profile: format!("{:?}", cfg.sim.turbulence.profile).to_lowercase(),
        frames,
        settle_frames: settle.min(frames),
        frame_rate_hz: cfg.r#loop.frame_rate_hz,
        gain: cfg.r#loop.gain,
        latency_frames: cfg.r#loop.latency_frames,
        residual_rms_nm: stat(&|r| r.step.residual_rms_nm as f64),
        true_residual_rms_nm: stat(&truth(|t| t.residual_rms_nm)),
        true_residual_rms_no_tt_nm: stat(&truth(|t| t.residual_rms_no_tt_nm)),
        open_loop_rms_nm: stat(&truth(|t| t.open_loop_rms_nm)),
        open_loop_rms_no_tt_nm: stat(&truth(|t| t.open_loop_rms_no_tt_nm)),
        strehl_k: stat(&truth(|t| t.strehl_k)),
        clipped_actuators: stat(&|r| r.step.clipped_actuators as f64),
        step_compute_us: stat(&|r| r.step.compute_ns as f64 / 1e3),
        frames_per_second: fps,
        real_time_factor: fps / cfg.r#loop.frame_rate_hz,
    };
    if json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_table(&summary);
    }
    Ok(())
}

fn print_table(s: &Summary) {
    println!(
        "pwfcd simulate: {} mode, {} profile, {} frames at {} Hz (statistics over the last {}), gain {}, latency {} frames",
        s.mode,
        s.profile,
        s.frames,
        s.frame_rate_hz,
        s.frames - s.settle_frames,
        s.gain,
        s.latency_frames
    );
    println!("  {:<44} {:>10} {:>10}", "metric", "median", "std");
    let rows: [(&str, Stat); 9] = [
        ("SHWFS residual RMS, actuator space (nm)", s.residual_rms_nm),
        (
            "true residual RMS over the pupil (nm)",
            s.true_residual_rms_nm,
        ),
        (
            "true residual RMS, tip/tilt removed (nm)",
            s.true_residual_rms_no_tt_nm,
        ),
        ("open-loop RMS over the pupil (nm)", s.open_loop_rms_nm),
        (
            "open-loop RMS, tip/tilt removed (nm)",
            s.open_loop_rms_no_tt_nm,
        ),
        ("Strehl at 2.19 µm (Maréchal)", s.strehl_k),
        ("clipped actuators", s.clipped_actuators),
        ("step compute time (µs)", s.step_compute_us),
        (
            "",
            Stat {
                median: f64::NAN,
                std: f64::NAN,
            },
        ),
    ];
    for (name, st) in rows.iter().filter(|r| !r.0.is_empty()) {
        println!("  {:<44} {:>10.3} {:>10.3}", name, st.median, st.std);
    }
    println!(
        "  speed: {:.0} frames/s, {:.2}× real time at {} Hz",
        s.frames_per_second, s.real_time_factor, s.frame_rate_hz
    );
}

fn write_csv(path: &Path, records: &[FrameRecord]) -> anyhow::Result<()> {
    plumbing::outputs::write_with(path, |w| {
        writeln!(
        w,
        "frame,residual_rms_nm,true_residual_rms_nm,true_residual_rms_no_tt_nm,open_loop_rms_nm,strehl_k,clipped_actuators,dark_subapertures,compute_ns"
    )?;
        for r in records {
            let t = r.truth.unwrap_or_default();
            writeln!(
                w,
                "{},{},{},{},{},{},{},{},{}",
                r.step.frame_counter,
                r.step.residual_rms_nm,
                t.residual_rms_nm,
                t.residual_rms_no_tt_nm,
                t.open_loop_rms_nm,
                t.strehl_k,
                r.step.clipped_actuators,
                r.step.dark_subapertures,
                r.step.compute_ns
            )?;
        }
        Ok(())
    })
}

/// `pwfcd train`: a filter from recorded or simulated POL, written to disk.
pub fn train_command(
    cfg: &Config,
    out: &Path,
    pol: Option<&Path>,
    save_pol: Option<&Path>,
) -> anyhow::Result<()> {
    use rtc::filter::{train_segments, PolRecord};
    use rtc::predictor::TrainingParams;
    let p = &cfg.predictor;
    // The controlled modes of the simulator's calibration; a recorded POL
    // comes without one (the daemon that loads the filter restricts it).
    let mut seen: Option<faer::Mat<f64>> = None;
    let segments = match pol {
        Some(path) => telemetry::pol::load_pol(path, cfg.sim.geometry.valid_actuators().len())?,
        None => {
            let (mut hw, mut pipeline) = build(cfg)?;
            pipeline.set_mode(protocol::services::ControllerMode::Integrator);
            let frames = p.training_frames as usize + p.validation_frames as usize;
            run_unpaced(&mut hw, &mut pipeline, 1000, |_, _| {})?;
            let mut record = PolRecord::new(pipeline.actuators(), 1000, frames);
            tracing::info!(frames, "gathering POL with the integrator");
            run_unpaced(&mut hw, &mut pipeline, frames as u64, |_, p| {
                record.push(p.pol_nm())
            })?;
            if let Some(path) = save_pol {
                telemetry::pol::save_pol(&record, path)?;
            }
            seen = Some(pipeline.calibration().controlled_modes.clone());
            vec![record]
        }
    };
    let params = TrainingParams::from_config(cfg);
    let id = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_secs());
    let filter = train_segments(
        &segments,
        &params,
        p.validation_frames as usize,
        id,
        faer::Par::rayon(0),
        seen.as_ref().map(|m| m.as_ref()),
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    let prefix = telemetry::filter_file::prefix_of(out);
    telemetry::filter_file::save(&filter, &prefix)?;
    let v = filter.meta.validation;
    println!(
        "filter {} ({} × {}) trained on {} samples{} in {:.1} s: validation {}; wrote {}.npy, .bias.npy, .json",
        filter.meta.id,
        filter.meta.actuators,
        filter.meta.actuators * filter.meta.history,
        filter.meta.training_frames,
        match filter.meta.training_segments {
            1 => String::new(),
            n => format!(" from {n} gap-free segments"),
        },
        filter.meta.build_seconds,
        v.describe(),
        prefix.display()
    );
    Ok(())
}

/// MemAvailable from /proc/meminfo, in bytes (None where it cannot be read).
fn available_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
