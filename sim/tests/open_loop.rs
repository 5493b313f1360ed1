//! Open-loop turbulence over a 10 m disc against the von Kármán theory
//! (sim::theory, from the PSD and Noll's filters), with and without tip/tilt.

use config::{Profile, TurbulenceConfig};
use sim::atmosphere::Atmosphere;
use sim::theory::aperture_variance;
use sim::turbulence::NM_PER_RAD;

#[test]
fn open_loop_rms_over_the_pupil_matches_theory() {
    let (d, r0, l0) = (10.0, 0.2, 20.0);
    // A fast single layer decorrelates over the pupil in 0.35 s, so 100
    // samples 0.4 s apart are nearly independent. 4 samples per subaperture
    // are plenty for these large scales.
    let cfg = TurbulenceConfig {
        profile: Profile::Single,
        single_layer_wind_m_s: 29.0,
        r0_m: r0,
        l0_m: l0,
        ..Default::default()
    };
    let (n, dx) = (80usize, 0.5625 / 4.0);
    let mut atm = Atmosphere::new(&cfg, n, dx, 1000.0, 5);
    let coord = |i: usize| (i as f64 + 0.5 - n as f64 / 2.0) * dx;
    let inside: Vec<usize> = (0..n * n)
        .filter(|&s| coord(s % n).hypot(coord(s / n)) <= d / 2.0)
        .collect();
    let mut opd = vec![0.0f32; n * n];
    let (mut var_sum, mut var_tt_sum, mut samples) = (0.0, 0.0, 0);
    for k in 0..40_000 {
        atm.advance();
        if k % 400 != 0 {
            continue;
        }
        atm.sample(&mut opd);
        // Least-squares fit of piston + tip + tilt, written out independently of the simulator's.
        let m = inside.len() as f64;
        let v: Vec<f64> = inside.iter().map(|&s| opd[s] as f64).collect();
        let x: Vec<f64> = inside.iter().map(|&s| coord(s % n)).collect();
        let y: Vec<f64> = inside.iter().map(|&s| coord(s / n)).collect();
        let mean = v.iter().sum::<f64>() / m;
        let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / m;
        let (sxx, syy) = (
            x.iter().map(|a| a * a).sum::<f64>(),
            y.iter().map(|a| a * a).sum::<f64>(),
        );
        let gx = x.iter().zip(&v).map(|(a, b)| a * (b - mean)).sum::<f64>() / sxx;
        let gy = y.iter().zip(&v).map(|(a, b)| a * (b - mean)).sum::<f64>() / syy;
        let var_tt = v
            .iter()
            .zip(x.iter().zip(&y))
            .map(|(b, (xx, yy))| (b - mean - gx * xx - gy * yy).powi(2))
            .sum::<f64>()
            / m;
        var_sum += var;
        var_tt_sum += var_tt;
        samples += 1;
    }
    let rms = (var_sum / samples as f64).sqrt();
    let rms_tt = (var_tt_sum / samples as f64).sqrt();
    let theory = aperture_variance(d, r0, l0, false).sqrt() * NM_PER_RAD;
    let theory_tt = aperture_variance(d, r0, l0, true).sqrt() * NM_PER_RAD;
    println!("open loop: {rms:.0} nm (theory {theory:.0}), tip/tilt removed {rms_tt:.0} nm (theory {theory_tt:.0})");
    assert!((rms / theory - 1.0).abs() < 0.15, "{rms} vs {theory}");
    assert!(
        (rms_tt / theory_tt - 1.0).abs() < 0.15,
        "{rms_tt} vs {theory_tt}"
    );
}
