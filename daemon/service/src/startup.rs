//! The service's start-up: the simulator built and calibrated, or any
//! hardware calibrated, the pipeline made with the configured filter file
//! loaded and checked. `pwfcd run`, `pwfcd simulate`, the experiments and
//! the benchmark all start here.

use anyhow::Context;
use config::Config;
use protocol::hardware::AoHardware;
use rtc::{Calibration, ControlLaw, Pipeline};
use sim::SimulatedAo;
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

/// The configuration the loop runs with on external hardware that described
/// itself: the camera's announced rate is the loop's (`loop.frame_rate_hz`
/// is the simulated camera's rate; a camera of its own rate overrides it,
/// and the log says so when they differ). Lock-step hardware with no rate
/// keeps `loop.frame_rate_hz` as the nominal rate status compares with.
pub fn adopt_camera(cfg: &Config, camera: &protocol::hardware::CameraDescription) -> Config {
    let mut out = cfg.clone();
    let set = cfg.r#loop.frame_rate_hz;
    if camera.frame_rate_hz > 0.0 && (camera.frame_rate_hz - set).abs() > 1e-6 * set {
        tracing::info!(
            announced_hz = camera.frame_rate_hz,
            loop_frame_rate_hz = set,
            "the camera announced {} Hz (HardwareGeometry.frame_rate_hz): the loop's deadlines, windows and status follow it, not loop.frame_rate_hz = {set}",
            camera.frame_rate_hz
        );
        out.r#loop.frame_rate_hz = camera.frame_rate_hz;
    }
    if camera.lock_step {
        tracing::info!(
            "lock-step hardware (HardwareGeometry.flags has 2): the loop waits for each frame; deadlines and stale frames are not counted"
        );
    }
    // The filter worker's window is counted in frames (the EOF's samples):
    // on a slow camera say early how long the first filter takes.
    let window =
        f64::from(cfg.predictor.training_frames) + f64::from(cfg.predictor.validation_frames);
    let rate = out.r#loop.frame_rate_hz;
    if !camera.lock_step && window / rate > 300.0 {
        tracing::warn!(
            "the first filter needs {window} POL frames (predictor.training_frames + predictor.validation_frames): ≈ {:.0} min at this camera's {rate} Hz; lower them for a faster first filter (pwfcctl status says when it is due)",
            window / rate / 60.0
        );
    }
    out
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
    pipeline.set_anti_windup(cfg.r#loop.anti_windup);
    pipeline.set_follow_law_choice(cfg.predictor.choose_law);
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

/// predictor.filter_file, loaded and checked by the rule a new filter meets
/// on the validation recorded in it (there is no live POL yet); None when
/// no file is configured. `pwfcd config check` runs this too.
pub fn configured_filter(cfg: &Config) -> anyhow::Result<Option<rtc::filter::Filter>> {
    if cfg.predictor.filter_file.is_empty() {
        return Ok(None);
    }
    let path = std::path::Path::new(&cfg.predictor.filter_file);
    let filter = telemetry::filter_file::load(path, cfg.sim.geometry.valid_actuators().len())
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
