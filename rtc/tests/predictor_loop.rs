//! The predictor in the loop: POL reconstructs the injected turbulence, m = 0
//! is the integrator bit for bit, and on the bench the pure predictor beats
//! the integrator by more than the paper's 1.7×.

use config::Config;
use protocol::hardware::AoHardware;
use protocol::{CameraFrame, MirrorCommand};
use rtc::filter::{train, Filter, PolRecord};
use rtc::pipeline::GainPrecision;
use rtc::predictor::TrainingParams;
use rtc::runner::run_unpaced;
use rtc::{Calibration, ControlLaw, Pipeline};
use sim::SimulatedAo;

fn config(overrides: &[&str]) -> Config {
    Config::embedded(&overrides.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Run `frames` frames; returns the per-frame reconstructed residual RMS and
/// records the POL into `record` when given.
fn run(
    hw: &mut SimulatedAo,
    p: &mut Pipeline,
    frames: usize,
    mut record: Option<&mut PolRecord>,
) -> Vec<f64> {
    let mut out = Vec::with_capacity(frames);
    run_unpaced(hw, p, frames as u64, |r, p| {
        if let Some(rec) = record.as_deref_mut() {
            rec.push(p.pol_nm());
        }
        out.push(r.step.residual_rms_nm as f64);
    })
    .unwrap();
    out
}

/// The noise-free bench with 4 samples a subaperture (fast), calibrated.
fn small_bench() -> (Config, SimulatedAo, Calibration) {
    let cfg = config(&[
        "sim.samples_per_subaperture=4",
        "sim.mode=bench",
        "sim.noise=false",
    ]);
    let mut hw = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    (cfg, hw, cal)
}

/// Q = −R·IM (M × M, row-major): the part of an injected DM shape the
/// reconstructor sees, which is what the POL must equal on the bench.
fn controlled_part(cal: &Calibration) -> Vec<f64> {
    let m = 349;
    let n2 = cal.reference_slopes_px.len();
    (0..m * m)
        .map(|i| {
            let (a, b) = (i / m, i % m);
            -(0..n2)
                .map(|s| cal.reconstructor[a * n2 + s] as f64 * cal.interaction[(s, b)])
                .sum::<f64>()
        })
        .collect()
}

/// ‖x − Q·t‖ / ‖Q·t‖: the POL against the controlled part of the injected turbulence t.
fn pol_error(q: &[f64], t: &[f32], x: &[f32]) -> f64 {
    let m = x.len();
    let (mut err, mut norm) = (0.0, 0.0);
    for a in 0..m {
        let qt: f64 = (0..m).map(|b| q[a * m + b] * t[b] as f64).sum();
        err += (x[a] as f64 - qt).powi(2);
        norm += qt * qt;
    }
    (err / norm).sqrt()
}

/// Bench, noise-free: the DM turbulence t_k is known, and the POL must equal
/// its controlled part Q·t_k (Q = −R·IM), with the latency bookkeeping right:
/// a POL one frame off would err by the frame-to-frame change of c (≈ 4%).
#[test]
fn pol_reconstructs_the_injected_turbulence() {
    for latency in ["2.0", "1.7"] {
        let cfg = config(&[
            "sim.mode=bench",
            "sim.noise=false",
            &format!("loop.latency_frames={latency}"),
        ]);
        let mut hw = SimulatedAo::new(&cfg);
        let cal = Calibration::measure(&mut hw, &cfg).unwrap();
        let q = controlled_part(&cal);
        let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
        run(&mut hw, &mut p, 300, None);
        let mut worst: f64 = 0.0;
        for _ in 0..50 {
            run(&mut hw, &mut p, 1, None);
            worst = worst.max(pol_error(&q, hw.bench_command_nm(), p.pol_nm()));
        }
        println!("latency {latency}: worst relative POL error {worst:.4}");
        assert!(worst < 0.01, "latency {latency}: POL error {worst}");
    }
}

/// With m = 0 a loaded filter changes nothing: the commands equal the plain
/// integrator's bit for bit.
#[test]
fn mix_zero_is_the_integrator_bit_for_bit() {
    let cfg = config(&[]);
    let (mut hw_a, mut hw_b) = (SimulatedAo::new(&cfg), SimulatedAo::new(&cfg));
    let cal = Calibration::measure(&mut hw_a, &cfg).unwrap();
    Calibration::measure(&mut hw_b, &cfg).unwrap();
    let mut a = Pipeline::new(
        cal.clone(),
        ControlLaw {
            mix: 0.0,
            ..ControlLaw::from_config(&cfg)
        },
        10,
    );
    let mut b = Pipeline::new(
        cal,
        ControlLaw {
            mix: 0.0,
            ..ControlLaw::from_config(&cfg)
        },
        10,
    );
    b.swap_filter(Some(Box::new(Filter::persistence(349, 10))))
        .ok()
        .unwrap();
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (
        MirrorCommand::flat(protocol::N_ACTUATORS),
        MirrorCommand::flat(protocol::N_ACTUATORS),
    );
    for _ in 0..500 {
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        a.step(&fa, &mut ca);
        b.step(&fb, &mut cb);
        assert!(ca
            .actuators_nm
            .iter()
            .zip(&cb.actuators_nm)
            .all(|(x, y)| x.to_bits() == y.to_bits()));
        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
    }
}

/// With predictor.choose_law the predictor runs at its filter's chosen g
/// and m, bit for bit as a loop configured with them, while the integrator
/// keeps the configured gain; not following the choice runs the configured law.
#[test]
fn the_predictor_runs_at_its_filters_chosen_law_and_the_integrator_at_loop_gain() {
    let cfg = config(&[]);
    let configured = ControlLaw {
        gain: 0.5,
        mix: 0.0,
        ..ControlLaw::from_config(&cfg)
    };
    let chosen = ControlLaw {
        gain: 0.7,
        mix: 0.5,
        ..configured
    };
    let mut filter = Filter::persistence(349, 10);
    filter.meta.law_choice = Some(rtc::law::LawChoice {
        gain: 0.7,
        mix: 0.5,
        rms_nm: 1.0,
        integrator_rms_nm: 2.0,
        curve: vec![(0.7, 0.5, 1.0)],
    });
    let mut hw: Vec<SimulatedAo> = (0..3).map(|_| SimulatedAo::new(&cfg)).collect();
    let cal = Calibration::measure(&mut hw[0], &cfg).unwrap();
    for h in &mut hw[1..] {
        Calibration::measure(h, &cfg).unwrap();
    }
    // a follows the choice; b is configured with the chosen law; c is the integrator.
    let mut a = Pipeline::new(cal.clone(), configured, 10);
    let mut b = Pipeline::new(cal.clone(), chosen, 10);
    let mut c = Pipeline::new(cal, configured, 10);
    a.set_follow_law_choice(true);
    for p in [&mut a, &mut b] {
        p.swap_filter(Some(Box::new(filter.clone()))).ok().unwrap();
        p.set_mode(protocol::services::ControllerMode::Predictor);
    }
    assert_eq!(a.predictor_law(), chosen);
    assert_eq!(*a.law(), configured);
    let mut frames: Vec<_> = (0..3).map(|_| CameraFrame::new_boxed()).collect();
    let mut commands: Vec<_> = (0..3)
        .map(|_| MirrorCommand::flat(protocol::N_ACTUATORS))
        .collect();
    let same = |x: &MirrorCommand, y: &MirrorCommand| {
        x.actuators_nm
            .iter()
            .zip(&y.actuators_nm)
            .all(|(u, v)| u.to_bits() == v.to_bits())
    };
    for k in 0..600 {
        if k == 300 {
            // The integrator mode runs loop.gain, not the predictor's g.
            a.set_mode(protocol::services::ControllerMode::Integrator);
            b.set_law(configured).unwrap();
            b.set_mode(protocol::services::ControllerMode::Integrator);
        }
        let pipelines = [&mut a, &mut b, &mut c];
        for (i, p) in pipelines.into_iter().enumerate() {
            hw[i].read_frame(&mut frames[i]).unwrap();
            p.step(&frames[i], &mut commands[i]);
            hw[i].apply_command(&commands[i]).unwrap();
        }
        assert!(
            same(&commands[0], &commands[1]),
            "frame {k}: a and b differ"
        );
        if k < 300 {
            assert!(
                a.last_predicted() || k < 10,
                "frame {k}: a does not predict"
            );
            assert!(!same(&commands[0], &commands[2]) || k == 0, "frame {k}");
        }
    }
    // Not following the choice: the configured m = 0, so no prediction.
    a.set_mode(protocol::services::ControllerMode::Predictor);
    a.set_follow_law_choice(false);
    assert_eq!(a.predictor_law(), configured);
    assert!(!a.predicting());
}

fn bench_ratio(profile: &str) -> f64 {
    let cfg = config(&[
        "sim.mode=bench",
        "sim.noise=false",
        &format!("sim.turbulence.profile={profile}"),
    ]);
    let mut hw = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    run(&mut hw, &mut p, 500, None);
    // Train on POL gathered while the integrator (g = 0.5) runs.
    let l = 15_000;
    let mut rec = PolRecord::new(349, 0, l + 3000);
    let integrator = run(&mut hw, &mut p, l + 3000, Some(&mut rec));
    let params = TrainingParams::open_loop(10, 2.0, 1e-4);
    let filter = train(&rec, &params, 3000, 1).expect("a filter that beats the pure delay");
    println!(
        "{profile}: filter built in {:.1} s, validation score {:.3}",
        filter.meta.build_seconds, filter.meta.validation.score
    );
    p.swap_filter(Some(Box::new(filter))).ok().unwrap();
    // The pure predictor: g = 1, m = 1, leak = 1 gives c_k = F·h_k.
    p.set_law(ControlLaw {
        gain: 1.0,
        mix: 1.0,
        leak: 1.0,
        ..*p.law()
    })
    .unwrap();
    p.set_mode(protocol::services::ControllerMode::Predictor);
    let predictor = run(&mut hw, &mut p, 2500, None);
    let (mi, mp) = (
        median(integrator[l..].to_vec()),
        median(predictor[500..].to_vec()),
    );
    println!(
        "{profile}: integrator {mi:.2} nm, pure predictor {mp:.2} nm, ratio {:.2}",
        mi / mp
    );
    mi / mp
}

#[test]
fn bench_pure_predictor_beats_the_integrator_kaon303() {
    let ratio = bench_ratio("kaon303");
    assert!(ratio >= 1.7, "ratio {ratio}");
}

#[test]
fn bench_pure_predictor_beats_the_integrator_single_layer() {
    let ratio = bench_ratio("single");
    assert!(ratio > 1.0, "ratio {ratio}");
}

/// Persistence (F = [I 0 …]) with a small fixed perturbation on every
/// entry, so that every history block contributes and a wrong block shows.
fn perturbed_persistence(id: u64, n: usize) -> Filter {
    let mut f = Filter::persistence(349, n);
    for (i, v) in f.matrix.iter_mut().enumerate() {
        *v += ((i * 7919) % 23) as f32 * 1e-4 - 1.1e-3;
    }
    f.meta.id = id;
    f
}

/// Two simulators on the same noise-free light (the bench, 4 samples per
/// subaperture), the calibration of the first (the second calibrated too,
/// so both are at the same frame) and the law at m = 0.6. Noise-free:
/// photon noise draws a different number of random numbers when the
/// commands differ by a rounding, and the two would then see different noise.
fn twin_loops() -> (SimulatedAo, SimulatedAo, Calibration, ControlLaw) {
    let cfg = config(&[
        "sim.samples_per_subaperture=4",
        "sim.mode=bench",
        "sim.noise=false",
    ]);
    let (mut hw_a, mut hw_b) = (SimulatedAo::new(&cfg), SimulatedAo::new(&cfg));
    let cal = Calibration::measure(&mut hw_a, &cfg).unwrap();
    Calibration::measure(&mut hw_b, &cfg).unwrap();
    let law = ControlLaw {
        mix: 0.6,
        ..ControlLaw::from_config(&cfg)
    };
    (hw_a, hw_b, cal, law)
}

/// The between-frames preparation (`prepare_next`: Σ_{j≥1} F_j x after a
/// frame, F_0 x_k when the next arrives) gives the same loop as the whole
/// product every frame, across a filter swap; only the summation order
/// differs, so the commands agree to rounding but not bit for bit (which
/// shows the prepared path was taken).
#[test]
fn prepared_prediction_is_the_whole_product() {
    let (mut hw_a, mut hw_b, cal, law) = twin_loops();
    let filter = |id: u64, n: usize| Box::new(perturbed_persistence(id, n));
    let mut a = Pipeline::new(cal.clone(), law, 10);
    let mut b = Pipeline::new(cal, law, 10);
    a.swap_filter(Some(filter(1, 5))).ok().unwrap();
    b.swap_filter(Some(filter(1, 5))).ok().unwrap();
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (
        MirrorCommand::flat(protocol::N_ACTUATORS),
        MirrorCommand::flat(protocol::N_ACTUATORS),
    );
    let (mut largest, mut differ) = (0.0f32, false);
    for k in 0..600 {
        if k == 300 {
            a.swap_filter(Some(filter(2, 8))).ok().unwrap();
            b.swap_filter(Some(filter(2, 8))).ok().unwrap();
        }
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        a.step(&fa, &mut ca);
        b.step(&fb, &mut cb);
        b.prepare_next();
        let mut this = 0.0f32;
        for (x, y) in ca.actuators_nm.iter().zip(&cb.actuators_nm) {
            this = this.max((x - y).abs());
            differ |= x.to_bits() != y.to_bits();
        }
        largest = largest.max(this);

        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
    }
    // Rounding differences accumulate through the integrator (≈ 0.2 nm on
    // 300 nm commands here); a wrong history block gives tens of nm.
    assert!(largest < 1.0, "commands differ by {largest} nm");
    assert!(differ, "the prepared path was never taken");
}

/// The one matrix on the critical path (c_k = K·s_k + b_k with
/// K = g((1−m)I + mF₀)R, b_k prepared between frames) gives the loop of the
/// two products (r = R·s, ŷ = F₀x + rest, the law), to float rounding: for
/// the predictor across a filter swap and a change of g and m, and for the
/// integrator (m = 0). Noise-free, so both simulations see the same light.
#[test]
fn one_matrix_on_the_critical_path_is_the_control_law() {
    let (predictor, integrator, pol, _) = one_matrix_against_two_products(GainPrecision::F32);
    // The POL and residual come out the same either way.
    assert!(pol < 1.0, "POL differs by {pol} nm");
    // Rounding accumulates through the integrator (≈ 0.2 nm on 300 nm
    // commands); a wrong b or K gives tens of nm.
    assert!(
        predictor < 1.0,
        "predictor commands differ by {predictor} nm"
    );
    assert!(
        integrator < 1.0,
        "integrator commands differ by {integrator} nm"
    );
}

/// The same with K read in bfloat16 (realtime.gain_precision = "bf16") and
/// binary16: each element of K rounded by at most 2⁻⁹ (2⁻¹²), the commands
/// stay within 1% (0.1%) of their size of the f32 law's.
#[test]
fn a_reduced_precision_gain_gives_the_control_law_to_its_rounding() {
    for (precision, bound) in [(GainPrecision::Bf16, 1e-2), (GainPrecision::F16, 1e-3)] {
        let (predictor, integrator, pol, size) = one_matrix_against_two_products(precision);
        println!(
            "{precision:?}: commands differ by {predictor} / {integrator} nm, POL by {pol} nm, of {size} nm"
        );
        assert!(
            predictor.max(integrator).max(pol) < bound * size,
            "{precision:?}: commands differ by {predictor} / {integrator} nm, POL by {pol} nm, of {size} nm"
        );
    }
}

/// Two loops on the same light, a taking the two products every frame and
/// b the one matrix (K stored in `precision`) where it can: the largest
/// command difference with the predictor and with the integrator, the
/// largest POL difference, and the largest command.
fn one_matrix_against_two_products(precision: GainPrecision) -> (f32, f32, f32, f32) {
    let (mut hw_a, mut hw_b, cal, law) = twin_loops();
    let reconstructor = cal.reconstructor.clone();
    let filter = |id: u64, n: usize, attach: bool| {
        let mut f = perturbed_persistence(id, n);
        if attach {
            f.attach_reconstructor(&reconstructor);
        }
        Box::new(f)
    };
    // a: the two products every frame; b: one matrix where it can.
    let mut a = Pipeline::new(cal.clone(), law, 10);
    let mut b = Pipeline::new(cal, law, 10);
    b.set_gain_precision(precision);
    a.swap_filter(Some(filter(1, 5, false))).ok().unwrap();
    b.swap_filter(Some(filter(1, 5, true))).ok().unwrap();
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (
        MirrorCommand::flat(protocol::N_ACTUATORS),
        MirrorCommand::flat(protocol::N_ACTUATORS),
    );
    let (mut largest_predictor, mut largest_integrator) = (0.0f32, 0.0f32);
    let (mut size, mut largest_pol) = (0.0f32, 0.0f32);
    let mut one_matrix_before_integrator = 0;
    for k in 0..900 {
        match k {
            250 => {
                a.swap_filter(Some(filter(2, 8, false))).ok().unwrap();
                b.swap_filter(Some(filter(2, 8, true))).ok().unwrap();
            }
            450 => {
                let changed = ControlLaw {
                    gain: 0.4,
                    mix: 0.8,
                    ..law
                };
                a.set_law(changed).unwrap();
                b.set_law(changed).unwrap();
            }
            600 => {
                one_matrix_before_integrator = b.one_matrix_steps();
                a.set_mode(protocol::services::ControllerMode::Integrator);
                b.set_mode(protocol::services::ControllerMode::Integrator);
            }
            _ => {}
        }
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        let sa = a.step(&fa, &mut ca);
        let sb = b.step(&fb, &mut cb);
        b.prepare_next();
        assert_eq!(sa.filter_id, sb.filter_id, "frame {k}");
        let mut this = 0.0f32;
        for (x, y) in ca.actuators_nm.iter().zip(&cb.actuators_nm) {
            this = this.max((x - y).abs());
            size = size.max(x.abs());
        }
        // How far the POL and residual come out apart.
        let pol = a
            .pol_nm()
            .iter()
            .zip(b.pol_nm())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        largest_pol = largest_pol.max(pol);
        if k < 600 {
            largest_predictor = largest_predictor.max(this);
        } else {
            largest_integrator = largest_integrator.max(this);
        }
        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
    }
    // Every frame but the first after each change took the one matrix.
    assert!(
        one_matrix_before_integrator >= 595,
        "{one_matrix_before_integrator} of 600 predictor frames"
    );
    assert!(b.one_matrix_steps() - one_matrix_before_integrator >= 298);
    (largest_predictor, largest_integrator, largest_pol, size)
}

/// A command the sensor cannot see (a mode below the SVD cutoff) comes back
/// in the POL as itself, x = c̄: a filter that passes it on (persistence,
/// F = [I 0]) gives those modes c_k = (leak − g·m)·c_{k−1} + g·m·c_{k−2},
/// which at g·m = 1.5 has a root at −1.5 and diverges from rounding alone.
/// Restricted to the controlled modes, the same filter keeps the loop.
#[test]
fn restricting_the_prediction_to_seen_modes_keeps_a_high_gain_loop_stable() {
    let cfg = config(&[
        "sim.mode=bench",
        "sim.noise=false",
        "loop.gain=1.5",
        "loop.allow_unstable=true",
        "predictor.mix=1",
    ]);
    let run_with = |restrict: bool| -> (f64, u32) {
        let mut hw = SimulatedAo::new(&cfg);
        let cal = Calibration::measure(&mut hw, &cfg).unwrap();
        let mut filter = Filter::persistence(349, 2);
        if restrict {
            filter.restrict_outputs(cal.controlled_modes.as_ref());
        }
        let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 2);
        p.swap_filter(Some(Box::new(filter))).ok().unwrap();
        let (mut truth, mut clipped) = (Vec::new(), 0);
        run_unpaced(&mut hw, &mut p, 1500, |r, _| {
            truth.push(r.truth.unwrap().residual_rms_no_tt_nm as f64);
            clipped = clipped.max(r.step.clipped_actuators);
        })
        .unwrap();
        (median(truth[1000..].to_vec()), clipped)
    };
    let (free, free_clipped) = run_with(false);
    let (restricted, restricted_clipped) = run_with(true);
    println!("unrestricted: {free:.0} nm, {free_clipped} clipped; restricted: {restricted:.1} nm, {restricted_clipped} clipped");
    assert!(free > 500.0 || free_clipped > 0, "{free} nm");
    assert!(
        restricted < 100.0 && restricted_clipped == 0,
        "{restricted} nm"
    );
}

/// A command that reaches the DM late leaves the previous one on the mirror
/// for that exposure. Told so by the hardware (`mirror_command_frame`), the
/// POL uses the command that was really there and still equals the injected
/// turbulence's controlled part; assuming the latency instead, it errs by the
/// frame-to-frame change of the command.
#[test]
fn pol_uses_the_command_the_hardware_reports_when_one_arrives_late() {
    let cfg = config(&["sim.mode=bench", "sim.noise=false"]);
    let worst_error = |reported: bool| -> f64 {
        let mut hw = SimulatedAo::new(&cfg);
        let cal = Calibration::measure(&mut hw, &cfg).unwrap();
        let q = controlled_part(&cal);
        let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
        // The POL alone: anti-windup (tested below) changes the commands of
        // the late frames, and with them how far the centroids are from
        // linear (1.003e-2 here with it on).
        p.set_anti_windup(false);
        let mut frame = CameraFrame::new_boxed();
        let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
        // Commands held back: (iteration after whose exposure they are applied, command).
        let mut held: Vec<(u64, MirrorCommand)> = Vec::new();
        let mut worst: f64 = 0.0;
        for k in 0..600u64 {
            hw.read_frame(&mut frame).unwrap();
            if reported {
                p.report_mirror(hw.mirror_command_frame());
            }
            p.step(&frame, &mut command);
            if k >= 300 {
                worst = worst.max(pol_error(&q, hw.bench_command_nm(), p.pol_nm()));
            }
            // Every 7th command arrives after the exposure it was meant for
            // (frame k + 2) has begun: one frame late.
            for (_, c) in held.iter().filter(|h| h.0 == k) {
                hw.apply_command(c).unwrap();
            }
            held.retain(|h| h.0 != k);
            if k % 7 == 3 {
                held.push((k + 2, command.clone()));
            } else {
                hw.apply_command(&command).unwrap();
            }
            p.prepare_next();
        }
        worst
    };
    let (with, without) = (worst_error(true), worst_error(false));
    println!(
        "worst relative POL error with late commands: reported {with:.5}, assumed {without:.5}"
    );
    assert!(with < 0.01, "{with}");
    assert!(
        without > 2.0 * with && without > 0.01,
        "{without} vs {with}"
    );
}

/// After lost frames (a jump in the frame counter) the history h_k would
/// join frames that are not consecutive: for the next n − 1 frames the
/// integrator's update makes the command (written out here from the
/// residual and the previous command), then the predictor returns.
#[test]
fn after_lost_frames_the_integrator_runs_until_the_history_is_whole() {
    let (cfg, mut hw, cal) = small_bench();
    let stroke = cal.stroke_nm;
    let law = ControlLaw {
        mix: 0.6,
        ..ControlLaw::from_config(&cfg)
    };
    let mut p = Pipeline::new(cal, law, 10);
    let n = 4;
    p.adopt_filter(perturbed_persistence(9, n)).ok().unwrap();
    p.set_mode(protocol::services::ControllerMode::Predictor);
    let mut frame = CameraFrame::new_boxed();
    let mut cmd = MirrorCommand::flat(protocol::N_ACTUATORS);
    let mut counter = 0u64;
    let mut step = |p: &mut Pipeline, counter: u64| {
        hw.read_frame(&mut frame).unwrap();
        frame.frame_counter = counter;
        let before = p.command_nm().to_vec();
        let m = p.step(&frame, &mut cmd);
        hw.apply_command(&cmd).unwrap();
        p.prepare_next();
        (m, before)
    };
    for i in 0..50 {
        let (m, _) = step(&mut p, counter);
        // From the start too the history fills first.
        assert_eq!(m.filter_id, if i + 1 < n { 0 } else { 9 }, "frame {i}");
        counter += 1;
    }
    counter += 7; // seven frames lost
    for i in 0..n + 2 {
        let (m, before) = step(&mut p, counter);
        counter += 1;
        if i + 1 < n {
            assert_eq!(
                (m.filter_id, p.last_predicted()),
                (0, false),
                "frame {i} after the gap"
            );
            let c = law.with_mix(0.0).coefficients::<f32>();
            for (a, ((prev, r), &got)) in before
                .iter()
                .zip(p.residual_nm())
                .zip(p.command_nm())
                .enumerate()
            {
                let want = (c.leak * prev + c.gain * r).clamp(-stroke, stroke);
                assert!(
                    (got - want).abs() <= 1e-3 * (1.0 + want.abs()),
                    "frame {i} after the gap, actuator {a}: {got} against the integrator's {want}"
                );
            }
        } else {
            assert_eq!(
                (m.filter_id, p.last_predicted()),
                (9, true),
                "frame {i} after the gap"
            );
        }
    }
}

/// A stall of the mirror: for `stall` frames the commands stay in flight
/// (the RT thread steps frames exposed before any of them landed, as after a
/// backlog), then they land together. The hardware reports what was on the
/// mirror. Without anti-windup the integrator adds the same measured error
/// once per frame and the loop overshoots when the commands land: the
/// residual after the stall exceeds the worst the stall itself caused. With
/// it the law integrates x_k − c̄_k(latency), and the residual after the
/// commands land stays below the stall's worst and returns to the level
/// before the stall. Returns (worst before, worst during, worst after).
fn residual_around_a_stall(anti_windup: bool, stall: u64) -> (f64, f64, f64, u64, [f64; 2]) {
    let (cfg, mut hw, cal) = small_bench();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    p.set_anti_windup(anti_windup);
    let mut frame = CameraFrame::new_boxed();
    let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
    let (start, end) = (300u64, 300 + stall);
    let mut held: Vec<MirrorCommand> = Vec::new();
    let (mut before, mut during, mut after) = (0.0f64, 0.0f64, 0.0f64);
    let (mut tip_tilt_before, mut tip_tilt_after) = (0.0f64, 0.0f64);
    for k in 0..end + 60 {
        hw.read_frame(&mut frame).unwrap();
        // The true tip/tilt left on the wavefront (the tip/tilt mirror has
        // its own integrator, and anti-windup).
        let t = hw.truth().unwrap();
        let tt = ((t.residual_rms_nm as f64).powi(2) - (t.residual_rms_no_tt_nm as f64).powi(2))
            .max(0.0)
            .sqrt();
        match k {
            _ if k < 200 => {}
            _ if k < start => tip_tilt_before = tip_tilt_before.max(tt),
            _ if k >= end + 2 => tip_tilt_after = tip_tilt_after.max(tt),
            _ => {}
        }
        p.report_mirror(hw.mirror_command_frame());
        let r = p.step(&frame, &mut command).residual_rms_nm as f64;
        match k {
            _ if k < 200 => {} // the loop closing
            _ if k < start => before = before.max(r),
            _ if k < end + 2 => during = during.max(r),
            _ => after = after.max(r),
        }
        if (start..end).contains(&k) {
            held.push(command.clone());
        } else {
            for c in held.drain(..) {
                hw.apply_command(&c).unwrap();
            }
            hw.apply_command(&command).unwrap();
        }
        p.prepare_next();
    }
    (
        before,
        during,
        after,
        p.late_commands(),
        [tip_tilt_before, tip_tilt_after],
    )
}

#[test]
fn anti_windup_keeps_commands_in_flight_from_being_integrated_twice() {
    let stall = 8;
    let (before, during, with, late, tt_with) = residual_around_a_stall(true, stall);
    let (_, during_without, without, late_without, tt_without) =
        residual_around_a_stall(false, stall);
    println!(
        "worst residual: before the stall {before:.1} nm, during {during:.1} nm; after it with anti-windup {with:.1} nm, without {without:.1} nm (during {during_without:.1} nm); true tip/tilt: worst before the stall {:.1} nm, after it {:.1} nm with anti-windup, {:.1} nm without",
        tt_with[0], tt_with[1], tt_without[1]
    );
    // Exposures start + 2 … end saw the command of start − 1 (2 frames of
    // latency; the last held command lands in time for its own exposure):
    // stall − 1 frames reported late, in both runs.
    assert_eq!((late, late_without), (stall - 1, stall - 1));
    assert!(
        without > during_without,
        "no overshoot to cure: {without} vs {during_without}"
    );
    assert!(with < during, "{with} vs {during}");
    assert!(with < 1.5 * before, "{with} vs {before} before the stall");
    assert!(with < 0.5 * without, "{with} vs {without}");
    // The tip/tilt mirror's integrator: measured 2026-12-17, 16.9 nm with
    // its anti-windup against 70.4 nm with the high-order mirror's alone
    // and 61.0 nm with neither.
    assert!(
        tt_with[1] < 0.5 * tt_without[1],
        "tip/tilt {tt_with:?} vs {tt_without:?}"
    );
    assert!(
        tt_with[1] < 1.5 * tt_with[0].max(5.0),
        "tip/tilt {tt_with:?}"
    );
}

/// A loop that runs `behind` frames behind the camera for `frames` frames
/// (the service on a loaded machine: the RT thread steps each frame in turn
/// but `behind` frames late, so each command lands `behind` frames after the
/// latency meant). Returns the worst true residual (with tip/tilt) before
/// the backlog and during it.
fn true_residual_behind_the_camera(
    anti_windup: bool,
    predictor: bool,
    behind: usize,
    frames: u64,
) -> (f64, f64) {
    let (cfg, mut hw, cal) = small_bench();
    let mut law = ControlLaw::from_config(&cfg);
    let mut filter = Filter::persistence(349, 2);
    filter.restrict_outputs(cal.controlled_modes.as_ref());
    let mut p = Pipeline::new(cal, law, 10);
    if predictor {
        law.mix = 1.0;
        p.set_law(law).unwrap();
        p.swap_filter(Some(Box::new(filter))).ok().unwrap();
        p.set_mode(protocol::services::ControllerMode::Predictor);
    }
    p.set_anti_windup(anti_windup);
    let mut frame = CameraFrame::new_boxed();
    let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
    let start = 300u64;
    let mut in_flight = std::collections::VecDeque::new();
    let (mut before, mut during) = (0.0f64, 0.0f64);
    for k in 0..start + frames {
        hw.read_frame(&mut frame).unwrap();
        let truth = hw.truth().unwrap().residual_rms_nm as f64;
        match k {
            _ if k < 200 => {}
            _ if k < start => before = before.max(truth),
            _ => during = during.max(truth),
        }
        p.report_mirror(hw.mirror_command_frame());
        p.step(&frame, &mut command);
        in_flight.push_back(command.clone());
        let delay = if k < start { 0 } else { behind };
        while in_flight.len() > delay {
            hw.apply_command(&in_flight.pop_front().unwrap()).unwrap();
        }
        p.prepare_next();
    }
    assert_eq!(p.last_predicted(), predictor);
    (before, during)
}

/// The soak of 2026-12-17 ran minutes with the RT thread 2–7 frames behind
/// the camera. Each late command then meets the integrator's error again:
/// without anti-windup the loop is an integrator at g = 0.5 behind 2.6 + 5
/// frames, beyond its stability limit (g ≲ 0.2 there), and the residual
/// grows without bound. With it the law closes on its own commands at the
/// nominal latency, stable whatever the extra delay; the residual is what
/// the lag costs. The predictor at m = 1 (a persistence filter) predicts
/// from the POL, which the reported commands keep right, so it stays stable
/// too (its tip/tilt has the same anti-windup). (The simulated mirror takes late commands as they come:
/// before that fix it held one command for as long as the loop ran behind.)
#[test]
fn a_loop_behind_the_camera_stays_stable_with_anti_windup() {
    let (before, with) = true_residual_behind_the_camera(true, false, 5, 400);
    let (_, without) = true_residual_behind_the_camera(false, false, 5, 400);
    let (predictor_before, predictor) = true_residual_behind_the_camera(true, true, 5, 400);
    println!(
        "5 frames behind for 400 frames, worst true residual: integrator {with:.1} nm with anti-windup, {without:.1} nm without ({before:.1} nm before); predictor (m = 1) {predictor:.1} nm ({predictor_before:.1} nm before)"
    );
    assert!(
        with < 4.0 * before,
        "{with} nm with anti-windup, {before} nm before"
    );
    assert!(
        without > 3.0 * with,
        "{without} nm without anti-windup, {with} nm with"
    );
    assert!(
        predictor < 4.0 * predictor_before,
        "predictor {predictor} nm, {predictor_before} nm before"
    );
}

/// The loop falls behind again and again: of every five frames, three
/// arrive together (the loop observes the two that the newest overtook —
/// slopes, residual, POL, history: no command — and commands from the
/// newest), then two come one by one. Every
/// frame's POL equals the injected turbulence's controlled part as closely
/// as the commanded frames' (the mirror report names the command really
/// there, which is never an observed frame's), and the predictor's history
/// stays contiguous: the predictor commands every frame, the newest of a
/// backlog too (after lost frames it would wait n − 1 = 2 frames), and the
/// observed frames name it as the controller in service.
#[test]
fn observed_frames_keep_the_pol_whole_and_the_predictor_running() {
    let cfg = config(&["sim.mode=bench", "sim.noise=false", "predictor.mix=1"]);
    let mut hw = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let q = controlled_part(&cal);
    let mut filter = Filter::persistence(349, 3);
    filter.meta.id = 7;
    filter.restrict_outputs(cal.controlled_modes.as_ref());
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    p.swap_filter(Some(Box::new(filter))).ok().unwrap();
    p.set_mode(protocol::services::ControllerMode::Predictor);
    let mut command = MirrorCommand::flat(protocol::N_ACTUATORS);
    // (frame, the mirror report, the bench turbulence) of each frame waiting.
    type Waiting = (Box<CameraFrame>, Option<Option<u64>>, Vec<f32>);
    let mut waiting: Vec<Waiting> = Vec::new();
    let (mut worst_observed, mut worst_commanded) = (0.0f64, 0.0f64);
    let mut observed = 0;
    // Commanded frames by their place in the cycle: [newest of a backlog, next, next].
    let (mut commanded, mut predicted) = ([0u32; 3], [0u32; 3]);
    for k in 0..1000u64 {
        let mut frame = CameraFrame::new_boxed();
        hw.read_frame(&mut frame).unwrap();
        waiting.push((
            frame,
            hw.mirror_command_frame(),
            hw.bench_command_nm().to_vec(),
        ));
        let phase = (k % 5) as usize;
        if k >= 300 && phase < 2 {
            continue; // waiting behind the next frame
        }
        let (frame, report, t) = waiting.pop().unwrap();
        for (old, old_report, old_t) in waiting.drain(..) {
            p.report_mirror(old_report);
            let m = p.observe(&old);
            assert_eq!(m.frame_counter, old.frame_counter);
            assert_eq!((m.filter_id, p.last_predicted()), (7, true));
            worst_observed = worst_observed.max(pol_error(&q, &old_t, p.pol_nm()));
            observed += 1;
        }
        p.report_mirror(report);
        p.step(&frame, &mut command);
        if k >= 300 {
            worst_commanded = worst_commanded.max(pol_error(&q, &t, p.pol_nm()));
            commanded[phase - 2] += 1;
            predicted[phase - 2] += p.last_predicted() as u32;
        }
        hw.apply_command(&command).unwrap();
        p.prepare_next();
    }
    println!(
        "{observed} frames observed: worst relative POL error {worst_observed:.5} observed, {worst_commanded:.5} commanded; predicted {predicted:?} of {commanded:?} commanded frames (newest of a backlog, next, next)"
    );
    // The lag of a loop that falls behind leaves larger residuals, where the
    // centroids are less linear (1.6e-2 here on 2026-12-17, observed and
    // commanded alike, against < 1e-2 in step); a c̄
    // one frame off would err by the frame-to-frame change of the command,
    // ≈ 4%.
    assert_eq!(observed, 280);
    assert!(worst_observed < 0.02, "{worst_observed}");
    assert!(worst_commanded < 0.02, "{worst_commanded}");
    assert!(
        worst_observed < 1.25 * worst_commanded,
        "{worst_observed} vs {worst_commanded}"
    );
    assert_eq!(commanded, [140; 3]);
    assert_eq!(predicted, [140, 140, 140]);
}

/// K prepared off the pipeline's thread (the service's gain thread): after a
/// change of the law or the filter the pipeline asks once for the K they
/// need, takes the two products until it arrives, installs it between frames
/// and takes the one matrix again; a K made for a law already replaced, or
/// without the F₀R its request names, is handed back unused. The loop's
/// commands stay those of a pipeline that prepares K itself, to bf16
/// rounding.
#[test]
fn k_prepared_elsewhere_is_installed_between_frames() {
    let (mut hw_a, mut hw_b, cal, law) = twin_loops();
    let r = cal.reconstructor.clone();
    let filter = |id: u64, n: usize| {
        let mut f = perturbed_persistence(id, n);
        f.attach_reconstructor(&r);
        Box::new(f)
    };
    let heads: Vec<Vec<f32>> = (1..=2).map(|id| filter(id, 5).head_reconstructor).collect();
    // a prepares K itself; b leaves it to this test, which answers each
    // request `delay` frames later.
    let mut a = Pipeline::new(cal.clone(), law, 10);
    let mut b = Pipeline::new(cal, law, 10);
    a.set_gain_precision(GainPrecision::Bf16);
    b.set_gain_precision(GainPrecision::Bf16);
    b.prepare_gains_elsewhere();
    let mut spare = Some(b.spare_gains());
    let delay = 3;
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (
        MirrorCommand::flat(protocol::N_ACTUATORS),
        MirrorCommand::flat(protocol::N_ACTUATORS),
    );
    let (mut largest, mut size) = (0.0f32, 0.0f32);
    let mut asked: Vec<(u64, rtc::pipeline::GainRequest)> = Vec::new();
    let mut installed = 0;
    let mut one_matrix_at = Vec::new();
    for k in 0..600u64 {
        let changed = |gain: f64, mix: f64| ControlLaw { gain, mix, ..law };
        match k {
            0 | 300 => {
                let id = 1 + k / 300;
                a.swap_filter(Some(filter(id, 5))).ok().unwrap();
                b.swap_filter(Some(filter(id, 5))).ok().unwrap();
            }
            150 => {
                a.set_law(changed(0.4, 0.8)).unwrap();
                b.set_law(changed(0.4, 0.8)).unwrap();
            }
            // Two changes in a row: the first one's K comes too late.
            450 | 451 => {
                let gain = if k == 450 { 0.35 } else { 0.45 };
                a.set_law(changed(gain, 0.8)).unwrap();
                b.set_law(changed(gain, 0.8)).unwrap();
            }
            _ => {}
        }
        if let Some(request) = b.take_gain_request() {
            // Asked once per change.
            assert_eq!(b.take_gain_request(), None, "frame {k}");
            asked.push((k, request));
        }
        if let Some(&(at, request)) = asked.iter().find(|(at, _)| at + delay == k) {
            let mut g = spare.take().unwrap();
            let id = request.filter.expect("every request names the filter") as usize;
            if at == 300 {
                // Without the F₀R the request names: made for the
                // integrator alone, and refused.
                g.prepare(request, &r, None, None);
                assert_eq!(g.made_for().unwrap().filter, None);
                g = b.install_gains(g);
                assert!(!b.gains_fit(), "frame {k}");
            }
            g.prepare(request, &r, Some(&heads[id - 1]), None);
            let back = b.install_gains(g);
            if at == 450 {
                // Made for gain 0.35, replaced by 0.45 a frame later.
                assert!(!b.gains_fit(), "frame {k}");
                assert_eq!(back.made_for().map(|m| m.gain), Some(0.35));
            } else {
                assert!(b.gains_fit(), "frame {k}");
                installed += 1;
            }
            spare = Some(back);
        }
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        let before = b.one_matrix_steps();
        a.step(&fa, &mut ca);
        b.step(&fb, &mut cb);
        a.prepare_next();
        b.prepare_next();
        one_matrix_at.push(b.one_matrix_steps() > before);
        for (x, y) in ca.actuators_nm.iter().zip(&cb.actuators_nm) {
            largest = largest.max((x - y).abs());
            size = size.max(x.abs());
        }
        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
    }
    let frames: Vec<u64> = asked.iter().map(|(k, _)| *k).collect();
    assert_eq!(frames, [0, 150, 300, 450, 451], "one request per change");
    assert_eq!(installed, 4);
    let (first, second) = (asked[1].1, asked[4].1);
    assert_eq!((first.gain, first.mix, first.filter), (0.4, 0.8, Some(1)));
    assert_eq!(
        (second.gain, second.mix, second.filter),
        (0.45, 0.8, Some(2))
    );
    // Two products from each change until its K is in (the frame it is
    // installed at too: nothing was prepared for it), then one matrix. (At
    // frame 0 the integrator's K fitted the first frames, before the history
    // was long enough to predict.)
    for (&(at, _), until) in asked[1..].iter().zip([3, 3, 4, 3]) {
        let k = at as usize;
        assert!(
            one_matrix_at[k..=k + until].iter().all(|&one| !one),
            "frames {k}..={}: {:?}",
            k + until,
            &one_matrix_at[k..k + until + 3]
        );
        assert!(
            one_matrix_at[k + until + 1..k + until + 100]
                .iter()
                .all(|&one| one),
            "from frame {}",
            k + until + 1
        );
    }
    println!("commands differ by at most {largest} nm of {size} nm");
    assert!(largest < 1e-2 * size, "{largest} nm of {size} nm");
}

/// A filter trained in modes (40 of them, in blocks of 10, outputs
/// restricted to the controlled modes) runs in the loop in its factored
/// real-time form and gives the loop of its dense matrix to float rounding:
/// the twin simulators, one pipeline with the factors (the between-frames
/// preparation on most frames, the whole prediction on the others, a swap
/// in the middle that primes the modal history), the other with the dense
/// matrix alone.
#[test]
fn the_factored_form_gives_the_dense_filters_loop() {
    let (mut hw_a, mut hw_b, cal, law) = twin_loops();
    // POL to train on: the integrator on the same bench's light.
    let (cfg, mut hw, cal_train) = small_bench();
    let mut p = Pipeline::new(cal_train, ControlLaw::from_config(&cfg), 10);
    let mut rec = PolRecord::new(349, 0, 4000);
    run(&mut hw, &mut p, 4000, Some(&mut rec));
    let trained = |history: usize, id: u64| -> Box<Filter> {
        let params = TrainingParams {
            modes: 40,
            block_modes: 10,
            ..TrainingParams::open_loop(history, 2.0, 1e-3)
        };
        let mut f = train(&rec, &params, 500, id).expect("a modal filter");
        f.restrict_outputs(cal.controlled_modes.as_ref());
        assert!(f.factored.is_some(), "trained in modes: factored");
        Box::new(f)
    };
    let dense = |f: &Filter| {
        let mut d = f.clone();
        d.factored = None;
        Box::new(d)
    };
    let (first, second) = (trained(5, 1), trained(8, 2));
    let mut a = Pipeline::new(cal.clone(), law, 10);
    let mut b = Pipeline::new(cal, law, 10);
    b.swap_filter(Some(dense(&first))).ok().unwrap();
    a.swap_filter(Some(first)).ok().unwrap();
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (
        MirrorCommand::flat(protocol::N_ACTUATORS),
        MirrorCommand::flat(protocol::N_ACTUATORS),
    );
    let (mut largest, mut size) = (0.0f32, 0.0f32);
    for k in 0..600 {
        if k == 300 {
            b.swap_filter(Some(dense(&second))).ok().unwrap();
            a.swap_filter(Some(second.clone())).ok().unwrap();
        }
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        a.step(&fa, &mut ca);
        b.step(&fb, &mut cb);
        if k % 7 != 0 {
            a.prepare_next();
        }
        for (x, y) in ca.actuators_nm.iter().zip(&cb.actuators_nm) {
            largest = largest.max((x - y).abs());
            size = size.max(y.abs());
        }
        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
    }
    println!("factored against dense: commands differ by {largest} nm of {size} nm");
    assert!(a.predicting() && b.predicting());
    // Rounding accumulates through the integrator (≈ 0.2 nm on 300 nm
    // commands in the tests above); a wrong lag or projection, tens of nm.
    assert!(largest < 1.0, "commands differ by {largest} nm");
}
