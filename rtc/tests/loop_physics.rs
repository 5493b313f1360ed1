//! The closed loop on the simulator against independent numbers: recovery of
//! DM shapes from their slopes, the analytic servo-lag curve of a leaky
//! integrator (bench mode), divergence above the stability limit, and the
//! fitting-error-dominated residual on sky.

use config::{Config, SimMode};
use protocol::hardware::{AoHardware, LightSource};
use protocol::{CameraFrame, MirrorCommand};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rtc::runner::run_unpaced;
use rtc::{Calibration, ControlLaw, Pipeline};
use sim::shwfs::PIXELS_PER_SUBAPERTURE;
use sim::SimulatedAo;

fn config(overrides: &[&str]) -> Config {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Config::embedded(&o).expect("test config")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Median of (reconstructed residual, true TT-removed residual) over frames after `settle`.
fn run(
    hw: &mut SimulatedAo,
    cal: &Calibration,
    law: ControlLaw,
    frames: u64,
    settle: u64,
) -> (f64, f64, u32) {
    let mut p = Pipeline::new(cal.clone(), law, 10);
    let (mut rec, mut truth, mut clipped) = (Vec::new(), Vec::new(), 0);
    let mut k = 0;
    run_unpaced(hw, &mut p, frames, |r, _| {
        if k >= settle {
            rec.push(r.step.residual_rms_nm as f64);
            truth.push(r.truth.unwrap().residual_rms_no_tt_nm as f64);
            clipped = clipped.max(r.step.clipped_actuators);
        }
        k += 1;
    })
    .unwrap();
    (median(rec), median(truth), clipped)
}

/// Random shapes in the controlled space (the modes kept by the SVD cutoff,
/// with slaved actuators following their neighbours), plus piston and
/// tip/tilt (which the SHWFS cannot see, or which go to the tip/tilt mirror),
/// are recovered from noiseless slopes: r = −c_controlled to better than 5%
/// RMS. Not included: waffle, which Fried geometry hides inside the pupil but
/// partial subapertures at its edge see, and the other modes below the cutoff.
#[test]
fn random_dm_shapes_are_recovered_from_noiseless_slopes() {
    let cfg = config(&["sim.noise=false"]);
    let mut hw = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let modes = &cal.controlled_modes;
    let (m, k) = (modes.nrows(), modes.ncols());
    println!(
        "controlled modes: {k} of {m}; slaved actuators: {}",
        cal.slaved.len()
    );
    let positions = hw.geometry().actuator_positions_m;
    let mut pipeline = Pipeline::new(cal.clone(), ControlLaw::from_config(&cfg), 10);
    hw.set_light_source(LightSource::Flat);
    let mut rng = rand::rngs::SmallRng::seed_from_u64(42);
    let mut frame = CameraFrame::new_boxed();
    let mut scratch = MirrorCommand::flat(protocol::N_ACTUATORS);
    for trial in 0..5 {
        let alpha: Vec<f64> = (0..k).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut shape: Vec<f64> = (0..m)
            .map(|a| (0..k).map(|j| modes[(a, j)] * alpha[j]).sum())
            .collect();
        let rms = (shape.iter().map(|v| v * v).sum::<f64>() / m as f64).sqrt();
        shape.iter_mut().for_each(|v| *v *= 100.0 / rms); // 100 nm RMS
        let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
        for (a, c) in command.actuators_nm.iter_mut().enumerate() {
            let (x, y) = positions[a];
            *c = (shape[a] + 50.0 + 20.0 * x - 15.0 * y) as f32;
        }
        for _ in 0..hw.settle_frames() + 1 {
            hw.read_frame(&mut frame).unwrap();
            command.frame_counter = frame.frame_counter;
            hw.apply_command(&command).unwrap();
        }
        hw.read_frame(&mut frame).unwrap();
        pipeline.step(&frame, &mut scratch);
        let r = pipeline.residual_nm();
        let err = (0..m)
            .map(|a| (r[a] as f64 + shape[a]).powi(2))
            .sum::<f64>()
            .sqrt()
            / shape.iter().map(|v| v * v).sum::<f64>().sqrt();
        println!("trial {trial}: relative RMS error {err:.4}");
        assert!(err < 0.05, "trial {trial}: {err}");
    }
}

/// Bench mode, noise-free, KAON 303, 1 kHz, 2-frame delay: the residual at
/// g = 0.3, 0.5, 0.7 follows the analytic servo-lag curve (sim::theory):
/// ratios within 15%, level within 0.7–2×. A gain above 1 diverges.
#[test]
fn bench_servo_lag_follows_the_integrator_curve_and_gain_above_one_diverges() {
    let cfg = config(&[
        "sim.mode=bench",
        "sim.noise=false",
        "loop.allow_unstable=true",
    ]);
    assert_eq!(cfg.sim.mode, SimMode::Bench);
    let mut hw = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let layers: Vec<_> = hw.atmosphere().layers().cloned().collect();
    let t = &cfg.sim.turbulence;
    let mut measured = Vec::new();
    let mut analytic = Vec::new();
    for g in [0.3, 0.5, 0.7] {
        let law = ControlLaw {
            gain: g,
            ..ControlLaw::from_config(&cfg)
        };
        let (rec, truth, _) = run(&mut hw, &cal, law, 3000, 500);
        let theory = sim::theory::servo_lag_rms_nm(
            &layers, t.r0_m, t.l0_m, 10.0, 0.5625, 1000.0, g, 0.99, 2.0,
        );
        println!("g = {g}: reconstructed (actuator space) {rec:.1} nm, true {truth:.1} nm, analytic {theory:.1} nm");
        measured.push(rec);
        analytic.push(theory);
    }
    for i in 0..3 {
        let level = measured[i] / analytic[i];
        assert!(
            (0.7..=2.0).contains(&level),
            "level {level} at gain index {i}"
        );
    }
    for i in 0..2 {
        let ratio = measured[i] / measured[i + 1];
        let expected = analytic[i] / analytic[i + 1];
        assert!(
            (ratio / expected - 1.0).abs() < 0.15,
            "ratio {ratio} vs analytic {expected}"
        );
    }
    let law = ControlLaw {
        gain: 1.2,
        ..ControlLaw::from_config(&cfg)
    };
    let (rec, _, clipped) = run(&mut hw, &cal, law, 1500, 1000);
    println!("g = 1.2: {rec:.0} nm, {clipped} actuators clipped");
    assert!(
        rec > 20.0 * measured[1] || clipped > 0,
        "g = 1.2 did not diverge: {rec} nm"
    );
}

/// A DM that responds γ times as strongly while observing as when it was
/// calibrated (sim.dm.observing_gain) turns an integrator of gain g into one of
/// gain γ·g: the mirror's shape γ·c_k then obeys exactly the law of gain γ·g.
/// Bench mode, noise-free: g = 0.5 on a γ = 1.4 mirror and g = 0.7 on a
/// calibrated one leave the same true residual, frame by frame.
#[test]
fn an_observing_dm_gain_scales_the_integrator_gain() {
    let residuals = |gain: f64, dm_gain: f64| -> Vec<f64> {
        let cfg = config(&[
            "sim.mode=bench",
            "sim.noise=false",
            &format!("loop.gain={gain}"),
            &format!("sim.dm.observing_gain={dm_gain}"),
        ]);
        let mut hw = SimulatedAo::new(&cfg);
        let cal = Calibration::measure(&mut hw, &cfg).unwrap();
        let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
        let mut out = Vec::new();
        run_unpaced(&mut hw, &mut p, 1500, |r, _| {
            out.push(r.truth.unwrap().residual_rms_no_tt_nm as f64)
        })
        .unwrap();
        out
    };
    let scaled = residuals(0.5, 1.4);
    let plain = residuals(0.7, 1.0);
    let calibrated = residuals(0.5, 1.0);
    // Largest relative difference frame by frame, after the loop has closed.
    let worst_ratio = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .skip(100)
            .map(|(a, b)| (a / b - 1.0).abs())
            .fold(0.0, f64::max)
    };
    let worst = worst_ratio(&scaled, &plain);
    let differs = worst_ratio(&calibrated, &plain);
    println!("g 0.5 on γ 1.4 vs g 0.7: worst {worst:.2e}; g 0.5 on γ 1 vs g 0.7: {differs:.2e}");
    assert!(worst < 1e-3, "{worst}");
    assert!(differs > 0.05, "{differs}");
}

/// Sky mode, V = 6.5, noise on: the true residual is dominated by fitting
/// error (90–160 nm, tip/tilt removed), and a gain sweep has a minimum.
/// Every gain sees the same atmosphere and camera streams (a fresh simulator
/// from the same seed): the 0.5/0.85 difference, ≈ 2 nm, is smaller than the
/// spread between successive stretches of the atmosphere, which decided the
/// test when the gains ran one after the other on one simulator.
#[test]
fn sky_residual_is_fitting_error_dominated_and_gain_sweep_has_a_minimum() {
    let cfg = config(&["loop.allow_unstable=true"]);
    let cal = Calibration::measure(&mut SimulatedAo::new(&cfg), &cfg).unwrap();
    let mut truths = Vec::new();
    for g in [0.1, 0.5, 0.85] {
        let law = ControlLaw {
            gain: g,
            ..ControlLaw::from_config(&cfg)
        };
        let mut hw = SimulatedAo::new(&cfg);
        let (rec, truth, clipped) = run(&mut hw, &cal, law, 2500, 500);
        println!("g = {g}: SHWFS {rec:.1} nm, true (tip/tilt removed) {truth:.1} nm, clipped ≤ {clipped}");
        truths.push(truth);
    }
    assert!(
        (90.0..=160.0).contains(&truths[1]),
        "true residual at g = 0.5: {}",
        truths[1]
    );
    assert!(
        truths[1] < truths[0] && truths[1] < truths[2],
        "no minimum: {truths:?}"
    );
}

/// The centroids' photon noise on a flat wavefront follows from the spot the
/// sensor renders and the camera's noise model, by the linearised centre of
/// gravity: Var(x̂) = Σ_ij v_ij (x_i − x̂)² / (Σ_ij μ_ij)², with μ_ij the mean
/// electrons in pixel (i, j) and v_ij = 2·(μ_ij + CIC) + read² (the EM
/// register's excess noise doubles the Poisson variance). Unthresholded, on
/// the fully lit subapertures, for the physical spot and the 1″ Gaussian.
#[test]
fn centroid_noise_follows_the_rendered_spot_and_the_photon_count() {
    for spot in ["physical", "gaussian"] {
        let cfg = config(&[
            &format!("sim.shwfs.spot=\"{spot}\""),
            "sim.shwfs.spot_fwhm_arcsec=1.0",
            "loop.centroid_threshold_adu=0",
        ]);
        let mut hw = SimulatedAo::new(&cfg);
        let cal = Calibration::measure(&mut hw, &cfg).unwrap();
        let n = cal.centroider.subapertures();
        let full: Vec<usize> = (0..n)
            .filter(|&s| hw.shwfs().subapertures[s].illuminated_fraction == 1.0)
            .collect();
        assert!(full.len() > 100, "{} fully lit subapertures", full.len());

        hw.set_light_source(LightSource::Flat);
        let mut frame = CameraFrame::new_boxed();
        let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
        let mut slopes = vec![0.0f32; 2 * n];
        let frames = 3000;
        let (mut sum, mut sum_sq) = (vec![0.0f64; 2 * n], vec![0.0f64; 2 * n]);
        for k in 0..frames + hw.settle_frames() {
            hw.read_frame(&mut frame).unwrap();
            command.frame_counter = frame.frame_counter;
            hw.apply_command(&command).unwrap();
            if k < hw.settle_frames() {
                continue;
            }
            cal.centroider.centroids(&frame, &mut slopes);
            for (i, &v) in slopes.iter().enumerate() {
                sum[i] += v as f64;
                sum_sq[i] += (v as f64).powi(2);
            }
        }
        let measured: f64 = full
            .iter()
            .flat_map(|&s| [s, n + s])
            .map(|i| sum_sq[i] / frames as f64 - (sum[i] / frames as f64).powi(2))
            .sum::<f64>()
            / (2 * full.len()) as f64;

        // The prediction, from the spot's pixel fractions at the measured mean.
        let c = &cfg.sim.camera;
        let electrons = hw.shwfs().photons_per_subaperture * c.qe;
        let mean_x = full.iter().map(|&s| sum[s]).sum::<f64>() / (full.len() * frames) as f64;
        const P: usize = PIXELS_PER_SUBAPERTURE;
        let centre = P as f64 / 2.0 + mean_x;
        let mut fx = [0.0f64; P];
        hw.shwfs().spot().pixel_fractions(centre, &mut fx);
        // Pixel k of the subaperture: column k % P, row k / P, centre at column + ½.
        let mu: Vec<f64> = (0..P * P)
            .map(|k| electrons * fx[k % P] * fx[k / P])
            .collect();
        let x = |k: usize| (k % P) as f64 + 0.5;
        let total: f64 = mu.iter().sum();
        let xhat = (0..P * P).map(|k| mu[k] * x(k)).sum::<f64>() / total;
        let predicted = (0..P * P)
            .map(|k| {
                let v = 2.0 * (mu[k] + c.cic_e_per_px) + c.read_noise_e.powi(2);
                v * (x(k) - xhat).powi(2)
            })
            .sum::<f64>()
            / total.powi(2);
        println!(
            "{spot}: centroid noise {:.4} px measured, {:.4} px predicted ({} subapertures, {:.0} e⁻ each)",
            measured.sqrt(),
            predicted.sqrt(),
            full.len(),
            electrons
        );
        assert!(
            (measured / predicted - 1.0).abs() < 0.06,
            "{spot}: variance {measured:.3e} measured against {predicted:.3e} predicted"
        );
    }
}

/// The unpaced runner overlaps the simulator (one frame ahead, on its own
/// thread) with the pipeline where the latency allows it (⌊L⌋ ≥ 2): the
/// records, POL and truth are those of one frame at a time, bit for bit, for
/// a whole and a fractional latency; below two frames it runs in turn.
#[test]
fn the_overlapped_runner_gives_the_frames_of_one_at_a_time() {
    use rtc::runner::{run_in_turn, FrameRecord};
    for (latency, ahead) in [("2", 1), ("2.6", 1), ("1.5", 0)] {
        let cfg = config(&[&format!("loop.latency_frames={latency}")]);
        let cal = Calibration::measure(&mut SimulatedAo::new(&cfg), &cfg).unwrap();
        let record = |overlapped: bool| {
            let mut hw = SimulatedAo::new(&cfg);
            assert_eq!(hw.frames_ahead(), ahead, "latency {latency}");
            let mut p = Pipeline::new(cal.clone(), ControlLaw::from_config(&cfg), 10);
            let mut out: Vec<(FrameRecord, Vec<f32>)> = Vec::new();
            let keep = |r: &FrameRecord, p: &Pipeline| {
                let mut r = *r;
                (r.step.compute_ns, r.frame_ready_ns) = (0, 0);
                (r, p.pol_nm().to_vec())
            };
            if overlapped {
                run_unpaced(&mut hw, &mut p, 400, |r, p| out.push(keep(r, p))).unwrap();
            } else {
                run_in_turn(&mut hw, &mut p, 400, |r, p| out.push(keep(r, p))).unwrap();
            }
            // And the hardware ends in the same state: one more frame each.
            let mut frame = CameraFrame::new_boxed();
            hw.read_frame(&mut frame).unwrap();
            (out, hw.truth(), frame.pixels.to_vec())
        };
        let (in_turn, overlapped) = (record(false), record(true));
        assert_eq!(in_turn.0.len(), 400);
        for (k, (a, b)) in in_turn.0.iter().zip(&overlapped.0).enumerate() {
            assert_eq!(a.0.step, b.0.step, "latency {latency}, frame {k}");
            assert_eq!(a.0.truth, b.0.truth, "latency {latency}, frame {k}");
            assert!(a.1 == b.1, "latency {latency}, frame {k}: POL differs");
        }
        assert_eq!(
            in_turn.1, overlapped.1,
            "latency {latency}: the next frame's truth"
        );
        assert!(
            in_turn.2 == overlapped.2,
            "latency {latency}: the next frame's pixels"
        );
        let residual = in_turn.0.last().unwrap().0.step.residual_rms_nm;
        assert!(
            residual > 10.0 && residual < 100.0,
            "a closed loop: {residual} nm"
        );
    }
}

/// The POL of `frames` frames of a fresh simulator for `cfg` (after 200
/// to settle), in open loop (`closed` false: the POL is then the sensed
/// open-loop wavefront) or closed with the configuration's integrator.
fn pol_series(cal: &Calibration, cfg: &Config, closed: bool, frames: u64) -> Vec<Vec<f32>> {
    let mut hw = SimulatedAo::new(cfg);
    let mut p = Pipeline::new(cal.clone(), ControlLaw::from_config(cfg), 10);
    if !closed {
        p.open_loop();
    }
    let mut out = Vec::new();
    let mut k = 0;
    run_unpaced(&mut hw, &mut p, frames + 200, |_, p| {
        if k >= 200 {
            out.push(p.pol_nm().to_vec());
        }
        k += 1;
    })
    .unwrap();
    out
}

/// The noise variance `protocol::stat::WhiteNoise` estimates from `pol`.
fn white_noise(pol: &[Vec<f32>]) -> f64 {
    let mut w = protocol::stat::WhiteNoise::new(pol[0].len());
    for f in pol {
        w.push(f);
    }
    w.variance().unwrap()
}

/// The noise floor against the simulator's truth. With the same seed the
/// atmosphere is the same with `sim.noise` on and off; in open loop the
/// mirror is flat in both, so the POL's difference frame by frame is the
/// measurement noise itself (photon, EMCCD excess and read noise through the
/// centroids and the reconstructor). The estimate from the noisy POL alone
/// (`protocol::stat::WhiteNoise`: its white part, from the autocovariance
/// at lags 0 to 3) matches that truth's variance within 12 %, at two
/// guide-star magnitudes (measured 2026-12-22: 7.5 % low at V = 6.5, 0.7 %
/// at V = 10). In closed loop the spots sit centred, where the centroid
/// noise is not quite the open loop's (thresholding, pixel phase), so the
/// closed-loop estimate is held to 25 % of the open-loop truth (measured
/// +3 % and +20 %).
#[test]
fn the_noise_estimate_matches_the_simulators_noise() {
    for magnitude in ["6.5", "10"] {
        let set = format!("sim.star.magnitude_v={magnitude}");
        let noisy_cfg = config(&[&set]);
        let clean_cfg = config(&[&set, "sim.noise=false"]);
        let cal = Calibration::measure(&mut SimulatedAo::new(&noisy_cfg), &noisy_cfg).unwrap();
        let frames = 4000;
        let noisy = pol_series(&cal, &noisy_cfg, false, frames);
        let clean = pol_series(&cal, &clean_cfg, false, frames);
        let (mut sum, mut count, mut pol2) = (0.0, 0usize, 0.0);
        for (a, b) in noisy.iter().zip(&clean) {
            for (x, y) in a.iter().zip(b) {
                sum += ((x - y) as f64).powi(2);
                pol2 += (*y as f64).powi(2);
                count += 1;
            }
        }
        let truth = sum / count as f64;
        let estimate = white_noise(&noisy);
        let in_closed_loop = white_noise(&pol_series(&cal, &noisy_cfg, true, frames));
        println!(
            "V = {magnitude}: noise {:.2} nm RMS (truth), {:.2} nm estimated open loop, {:.2} nm closed loop; open-loop POL {:.0} nm RMS",
            truth.sqrt(),
            estimate.max(0.0).sqrt(),
            in_closed_loop.max(0.0).sqrt(),
            (pol2 / count as f64).sqrt()
        );
        assert!(
            (estimate / truth - 1.0).abs() < 0.12,
            "V = {magnitude}: estimated {estimate:.1} nm² against {truth:.1} nm²"
        );
        assert!(
            (in_closed_loop / truth - 1.0).abs() < 0.25,
            "V = {magnitude}: closed loop {in_closed_loop:.1} nm² against {truth:.1} nm²"
        );
    }
}
