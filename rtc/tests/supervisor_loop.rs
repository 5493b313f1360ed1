//! The loop-health supervisor on the simulated loop: a filter trained on
//! one wind makes the loop worse than the integrator once the wind turns,
//! and the supervisor takes it out of service within its window.

use config::Config;
use protocol::services::ControllerMode;
use rtc::filter::{train_with, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::runner::LoopStep;
use rtc::supervisor::{Observation, Revert, Supervisor};
use rtc::{Calibration, ControlLaw, Pipeline};
use sim::SimulatedAo;

/// One 20 m/s layer blowing toward `direction_deg`; the predictor fully
/// mixed in (m = 1) and trained in closed loop, as the service runs it.
fn config(direction_deg: f64) -> Config {
    Config::embedded(
        &[
            "sim.turbulence.profile=single",
            "sim.turbulence.single_layer_wind_m_s=20",
            &format!("sim.turbulence.wind_directions_deg=[{direction_deg:.1}]"),
            "predictor.mix=1",
            "predictor.compensate_control_law=true",
            "predictor.alpha_relative=1e-4",
            "supervisor.window_frames=500",
            "supervisor.settle_frames=200",
        ]
        .map(String::from),
    )
    .unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// What one run on the turned wind gave.
struct Outcome {
    /// Residual RMS of every frame after the filter went in.
    residual: Vec<f64>,
    /// The supervisor's revert and the frame (after the filter went in) it came at.
    revert: Option<(usize, Revert)>,
}

/// On a fresh simulator of `cfg` (the same seed each time: the same
/// atmosphere and noise): 400 frames of the integrator, then `filter` in
/// service for `frames` frames, the supervisor acting when `supervised`.
fn run(
    cfg: &Config,
    filter: Option<&rtc::filter::Filter>,
    supervised: bool,
    frames: usize,
) -> Outcome {
    let mut hw = SimulatedAo::new(cfg);
    let cal = Calibration::measure(&mut hw, cfg).unwrap();
    let stroke = cal.stroke_nm;
    let mut p = Pipeline::new(cal, ControlLaw::from_config(cfg), 10);
    let mut sup = Supervisor::new(
        &cfg.supervisor,
        protocol::N_ACTUATORS,
        stroke,
        cfg.r#loop.latency_frames,
    );
    let mut step = LoopStep::new(protocol::N_ACTUATORS);
    let mut residual = Vec::with_capacity(frames);
    let mut revert = None;
    for i in 0..400 + frames {
        if i == 400 {
            if let Some(f) = filter {
                p.adopt_filter(f.clone()).ok().unwrap();
            }
        }
        let r = step.run(&mut hw, &mut p).unwrap();
        let law = *p.law();
        let verdict = sup.observe(&Observation {
            frame_counter: r.step.frame_counter,
            predicting: p.running() == ControllerMode::Predictor,
            filter_id: p.filter().map_or(0, |f| f.meta.id),
            gain: law.gain as f32,
            leak: law.leak as f32,
            pol_nm: p.pol_nm(),
            residual_nm: p.residual_nm(),
            command_nm: p.command_nm(),
            clipped: r.step.clipped_actuators,
            disturbed: false,
        });
        if i >= 400 {
            residual.push(r.step.residual_rms_nm as f64);
        }
        if let (Some(v), true) = (verdict, supervised) {
            p.veto_filter(v.filter_id);
            revert.get_or_insert((i - 400, v));
        }
    }
    Outcome { residual, revert }
}

/// Trained on a wind toward 0°, run on the same wind turned to 90°: without
/// the supervisor the predictor's residual stays above the integrator's;
/// with it the filter is reverted after one window and the loop runs as
/// the integrator does.
#[test]
fn the_supervisor_reverts_a_filter_the_wind_has_outgrown() {
    // Train on POL gathered while the integrator runs, wind toward 0°.
    let trained_on = config(0.0);
    let mut hw = SimulatedAo::new(&trained_on);
    let cal = Calibration::measure(&mut hw, &trained_on).unwrap();
    let seen = cal.controlled_modes.clone();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&trained_on), 10);
    p.set_mode(ControllerMode::Integrator);
    let (l, validation) = (12_000, 2_000);
    let mut rec = PolRecord::new(protocol::N_ACTUATORS, 0, l + validation);
    let mut step = LoopStep::new(protocol::N_ACTUATORS);
    for i in 0..300 + l + validation {
        step.run(&mut hw, &mut p).unwrap();
        if i >= 300 {
            rec.push(p.pol_nm());
        }
    }
    let params = TrainingParams::from_config(&trained_on);
    let filter = train_with(
        &rec,
        &params,
        validation,
        11,
        faer::Par::rayon(0),
        Some(seen.as_ref()),
    )
    .expect("a filter that validates on its own wind");
    println!(
        "filter trained on the 0° wind: score {:.3}",
        filter.meta.validation.score
    );

    let turned = config(90.0);
    let frames = 2_500;
    // The three runs side by side (each on its own simulator).
    let (integrator, unsupervised, supervised) = std::thread::scope(|s| {
        let a = s.spawn(|| run(&turned, None, false, frames));
        let b = s.spawn(|| run(&turned, Some(&filter), false, frames));
        let c = run(&turned, Some(&filter), true, frames);
        (a.join().unwrap(), b.join().unwrap(), c)
    });
    let settled = 300..frames;
    let mi = median(integrator.residual[settled.clone()].to_vec());
    let mu = median(unsupervised.residual[settled.clone()].to_vec());
    println!("turned wind: integrator {mi:.1} nm, predictor without the supervisor {mu:.1} nm");
    assert!(
        mu > 1.15 * mi,
        "the turned wind should make the filter worse than the integrator: {mu:.1} against {mi:.1} nm"
    );
    assert!(unsupervised.revert.is_none());

    let (at, revert) = supervised
        .revert
        .expect("the supervisor reverted the filter");
    println!("{revert}");
    let window = turned.supervisor.window_frames as usize;
    // The shadow settled in the 400 integrator frames, so the first full
    // window of the predictor decides (and no frame sooner: 1.1 is not a runaway).
    assert_eq!(at, window - 1, "frames to revert");
    assert_eq!(revert.filter_id, 11);
    assert!(revert.residual_ratio > turned.supervisor.max_residual_ratio);
    // Until then the loop ran the predictor; after it, the integrator.
    let worst = supervised.residual[..=at]
        .iter()
        .cloned()
        .fold(0.0, f64::max);
    let after = median(supervised.residual[at + 100..].to_vec());
    let integrator_after = median(integrator.residual[at + 100..].to_vec());
    println!(
        "supervised: reverted after {} frames, worst frame {worst:.1} nm; then {after:.1} nm (integrator {integrator_after:.1} nm)",
        at + 1
    );
    assert!(
        (after - integrator_after).abs() < 0.03 * integrator_after,
        "after the revert the loop is the integrator: {after:.1} against {integrator_after:.1} nm"
    );
}
