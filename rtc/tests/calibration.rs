//! Calibration by Hadamard patterns against calibration by single pokes, on
//! the simulator: the same interaction matrix, with √P less noise, and the
//! noise calibration estimates for itself against the noise measured.

use config::{Config, Pokes};
use faer::Mat;
use rtc::Calibration;
use sim::SimulatedAo;

fn calibrate(pokes: Pokes, noise: bool) -> Calibration {
    let mut cfg = Config::default();
    cfg.sim.noise = noise;
    cfg.reconstructor.pokes = pokes;
    cfg.reconstructor.frames_per_poke = 1;
    cfg.reconstructor.poke_nm = 100.0;
    Calibration::measure(&mut SimulatedAo::new(&cfg), &cfg).expect("calibration")
}

fn interaction(pokes: Pokes, noise: bool) -> Mat<f64> {
    calibrate(pokes, noise).interaction
}

fn rms(m: &Mat<f64>) -> f64 {
    (m.squared_norm_l2() / (m.nrows() * m.ncols()) as f64).sqrt()
}

/// Noise off, the patterns find the single pokes' matrix (what differs is
/// the spots' non-linearity, which the patterns' larger wavefronts reach
/// more); noise on, the patterns' error is the single pokes' error over
/// √P, P = 512 ≥ 349: each column is measured in all 2P pokes instead of 2.
#[test]
fn hadamard_patterns_measure_the_same_matrix_with_root_p_less_noise() {
    let single = interaction(Pokes::Single, false);
    let hadamard = interaction(Pokes::Hadamard, false);
    let difference = rms(&(&hadamard - &single)) / rms(&single);
    println!("noise off: Hadamard vs single pokes, relative RMS difference {difference:.4}");
    // 100 nm pokes: 1.4% on 2026-12-18 (200 nm: 5.0%, four times as much, as an
    // odd-order non-linearity left by push-pull grows).
    assert!(difference < 0.03, "{difference}");

    let (noisy_single, noisy_hadamard) = (
        calibrate(Pokes::Single, true),
        calibrate(Pokes::Hadamard, true),
    );
    let single_error = rms(&(&noisy_single.interaction - &single));
    let hadamard_error = rms(&(&noisy_hadamard.interaction - &hadamard));
    // Calibration's own estimate of that error, from push + pull − 2·reference,
    // against the error measured here against the noiseless matrix.
    for (cal, error) in [
        (&noisy_single, single_error),
        (&noisy_hadamard, hadamard_error),
    ] {
        let estimate = cal.interaction_noise_px_per_nm;
        println!("estimated noise {estimate:.3e} px/nm, measured {error:.3e}");
        assert!(
            estimate > 0.7 * error && estimate < 1.4 * error,
            "{estimate} vs {error}"
        );
    }
    let ratio = single_error / hadamard_error;
    let expected = 512f64.sqrt();
    println!("noise: single {single_error:.3e}, Hadamard {hadamard_error:.3e} px/nm; ratio {ratio:.1} (√512 = {expected:.1})");
    assert!(
        ratio > 0.7 * expected && ratio < 1.4 * expected,
        "{ratio} vs {expected}"
    );
}
