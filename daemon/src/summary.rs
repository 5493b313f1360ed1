//! `pwfcd simulate`: the step unpaced on the simulator, with a summary of
//! every metric (median and standard deviation) and the speed.

use anyhow::Context;
use config::Config;
use protocol::hardware::AoHardware;
use rtc::runner::{run_unpaced, FrameRecord};
use rtc::{Calibration, ControlLaw, Pipeline};
use serde::Serialize;
use sim::SimulatedAo;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// Build the simulator and calibrate the pipeline against it.
pub fn build(cfg: &Config) -> anyhow::Result<(SimulatedAo, Pipeline)> {
    build_until(cfg, None)
}

/// [`build`], abandoned (an error) as soon as `stop` is set.
pub fn build_until(
    cfg: &Config,
    stop: Option<&std::sync::atomic::AtomicBool>,
) -> anyhow::Result<(SimulatedAo, Pipeline)> {
    let t0 = Instant::now();
    let mut hw = SimulatedAo::new(cfg);
    let (spot_fwhm, spot_equivalent) = hw.shwfs().spot_fwhm_arcsec();
    tracing::info!(
        mode = ?cfg.sim.mode,
        pupil = ?cfg.sim.pupil.shape,
        lenslets_across = cfg.sim.geometry.subapertures,
        valid_subapertures = hw.valid_subapertures(),
        actuators = hw.geometry().actuator_positions_m.len(),
        spot_fwhm_arcsec = format!("{spot_fwhm:.2}"),
        spot_equivalent_gaussian_arcsec = format!("{spot_equivalent:.2}"),
        seconds = format!("{:.2}", t0.elapsed().as_secs_f64()),
        "simulated AO system ready"
    );
    let pipeline = calibrated_pipeline(&mut hw, cfg, stop)?;
    Ok((hw, pipeline))
}

/// Calibrate against any hardware and build the pipeline, with the
/// configured filter file loaded.
pub fn calibrated_pipeline(
    hw: &mut dyn AoHardware,
    cfg: &Config,
    stop: Option<&std::sync::atomic::AtomicBool>,
) -> anyhow::Result<Pipeline> {
    // A filter file that cannot be used fails before the calibration, not after it.
    let configured = configured_filter(cfg)?;
    let t1 = Instant::now();
    let calibration = match stop {
        Some(stop) => Calibration::measure(&mut UntilStopped { hw, stop }, cfg),
        None => Calibration::measure(hw, cfg),
    }
    .context("calibration failed")?;
    tracing::info!(
        seconds = format!("{:.2}", t1.elapsed().as_secs_f64()),
        "calibrated"
    );
    let mut pipeline = Pipeline::new(
        calibration,
        ControlLaw::from_config(cfg),
        // Room for any n (predictor.history may change while the loop runs).
        config::MAX_HISTORY as usize,
    );
    pipeline.set_gain_precision(cfg.realtime.gain_precision);
    pipeline.set_anti_windup(cfg.control.anti_windup);
    if let Some(mut filter) = configured {
        if !filter.meta.outputs_restricted {
            filter.restrict_outputs(pipeline.calibration().controlled_modes.as_ref());
            tracing::info!(
                "the filter's outputs are now restricted to the {} modes this calibration controls",
                pipeline.calibration().controlled_modes.ncols()
            );
        }
        tracing::info!(
            id = filter.meta.id,
            history = filter.meta.history,
            score = filter.meta.validation.score,
            "filter loaded"
        );
        let running = ControlLaw::from_config(cfg);
        if let (false, Some(law)) = (filter.fits(&running), filter.meta.law) {
            tracing::warn!(
                trained_for = %law,
                running = %running,
                "the filter was trained in closed loop for another control law: its correction will not be the one validated; retrain it (pwfcd train) for these settings"
            );
        }
        pipeline.adopt_filter(filter).map_err(|_| {
            anyhow::anyhow!(
                "the filter in {} needs predictor.history ≥ its n",
                cfg.predictor.filter_file
            )
        })?;
    }
    Ok(pipeline)
}

/// Hardware whose frames stop coming once `stop` is set: calibration then
/// ends with an error at its next frame, so a signal interrupts it.
struct UntilStopped<'a> {
    hw: &'a mut dyn AoHardware,
    stop: &'a std::sync::atomic::AtomicBool,
}

impl AoHardware for UntilStopped<'_> {
    fn geometry(&self) -> protocol::hardware::WfsGeometry {
        self.hw.geometry()
    }
    fn set_light_source(&mut self, source: protocol::hardware::LightSource) {
        self.hw.set_light_source(source)
    }
    fn read_frame(
        &mut self,
        frame: &mut protocol::CameraFrame,
    ) -> Result<(), protocol::hardware::HardwareError> {
        if self.stop.load(std::sync::atomic::Ordering::Relaxed) {
            return Err(protocol::hardware::HardwareError(
                "stopped by a signal".into(),
            ));
        }
        self.hw.read_frame(frame)
    }
    fn apply_command(
        &mut self,
        command: &protocol::MirrorCommand,
    ) -> Result<(), protocol::hardware::HardwareError> {
        self.hw.apply_command(command)
    }
    fn settle_frames(&self) -> usize {
        self.hw.settle_frames()
    }
}

#[derive(Serialize, Clone, Copy)]
pub struct Stat {
    pub median: f64,
    pub std: f64,
}

impl Stat {
    pub fn of(values: &mut [f64]) -> Stat {
        if values.is_empty() {
            return Stat {
                median: f64::NAN,
                std: f64::NAN,
            };
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        values.sort_by(|a, b| a.total_cmp(b));
        let mid = values.len() / 2;
        let median = if values.len() % 2 == 1 {
            values[mid]
        } else {
            0.5 * (values[mid - 1] + values[mid])
        };
        Stat { median, std }
    }
}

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
        crate::outputs::file(path, "--csv").context("cannot write the CSV file")?;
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
        frame_rate_hz: cfg.control.frame_rate_hz,
        gain: cfg.control.gain,
        latency_frames: cfg.control.latency_frames,
        residual_rms_nm: stat(&|r| r.step.residual_rms_nm as f64),
        true_residual_rms_nm: stat(&truth(|t| t.residual_rms_nm)),
        true_residual_rms_no_tt_nm: stat(&truth(|t| t.residual_rms_no_tt_nm)),
        open_loop_rms_nm: stat(&truth(|t| t.open_loop_rms_nm)),
        open_loop_rms_no_tt_nm: stat(&truth(|t| t.open_loop_rms_no_tt_nm)),
        strehl_k: stat(&truth(|t| t.strehl_k)),
        clipped_actuators: stat(&|r| r.step.clipped_actuators as f64),
        step_compute_us: stat(&|r| r.step.compute_ns as f64 / 1e3),
        frames_per_second: fps,
        real_time_factor: fps / cfg.control.frame_rate_hz,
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

fn write_csv(path: &Path, records: &[FrameRecord]) -> std::io::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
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
    w.flush()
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
        Some(path) => crate::filter_file::load_pol(path, cfg.sim.geometry.valid_actuators().len())?,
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
                crate::filter_file::save_pol(&record, path)?;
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
    let prefix = crate::filter_file::prefix_of(out);
    crate::filter_file::save(&filter, &prefix)?;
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

/// predictor.filter_file, loaded and checked by the rule a new filter meets
/// on the validation recorded in it (there is no live POL yet); None when
/// no file is configured. `pwfcd config check` runs this too.
pub fn configured_filter(cfg: &Config) -> anyhow::Result<Option<rtc::filter::Filter>> {
    if cfg.predictor.filter_file.is_empty() {
        return Ok(None);
    }
    let path = std::path::Path::new(&cfg.predictor.filter_file);
    let filter = crate::filter_file::load(path, cfg.sim.geometry.valid_actuators().len())
        .with_context(|| format!("predictor.filter_file = {}", path.display()))?;
    rtc::filter::accept(
        &filter.meta.validation,
        &rtc::predictor::TrainingParams::from_config(cfg),
        filter.meta.law.is_some(),
    )
    .map_err(|e| {
        anyhow::anyhow!(
            "predictor.filter_file = {}: the validation recorded in the file does not beat the pure delay by the rule a new filter meets ({e}); the filter is not used",
            path.display()
        )
    })?;
    Ok(Some(filter))
}
