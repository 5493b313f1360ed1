//! Analytic truths the simulation is checked against, computed from the PSD
//! alone (independently of how the screens are generated).

use crate::turbulence::{bessel_j0, bessel_j1, bessel_j2, von_karman_psd, Layer};
use std::f64::consts::PI;

/// ∫ g(f) df over f ∈ [1e-9, 1e3] cycles/m on a logarithmic grid (trapezoid).
fn radial_integral(mut g: impl FnMut(f64) -> f64) -> f64 {
    let (lo, hi, n) = (1e-9f64.ln(), 1e3f64.ln(), 60000);
    let h = (hi - lo) / n as f64;
    let mut s = 0.0;
    for i in 0..=n {
        let f = (lo + i as f64 * h).exp();
        let w = if i == 0 || i == n { 0.5 } else { 1.0 };
        s += w * g(f) * f * h;
    }
    s
}

/// Structure function D(r) = 4π ∫ f Φ(f) (1 − J0(2πfr)) df, rad² at 500 nm.
pub fn structure_function(r: f64, r0: f64, l0: f64) -> f64 {
    radial_integral(|f| {
        4.0 * PI * f * von_karman_psd(f, r0, l0) * (1.0 - bessel_j0(2.0 * PI * f * r))
    })
}

/// Piston-removed phase variance over a circular aperture of diameter `d`,
/// optionally also tip/tilt-removed (Noll's Zernike filters), rad² at 500 nm.
pub fn aperture_variance(d: f64, r0: f64, l0: f64, remove_tip_tilt: bool) -> f64 {
    radial_integral(|f| {
        2.0 * PI * f * von_karman_psd(f, r0, l0) * piston_tilt_filter(f, d, remove_tip_tilt)
    })
}

/// 1 − |Q_piston|² (− |Q_tip|² − |Q_tilt|²) for a disc of diameter d.
pub fn piston_tilt_filter(f: f64, d: f64, remove_tip_tilt: bool) -> f64 {
    let x = PI * d * f;
    if x < 1e-6 {
        return 0.0;
    }
    let piston = (2.0 * bessel_j1(x) / x).powi(2);
    let tilt = if remove_tip_tilt {
        (4.0 * bessel_j2(x) / x).powi(2)
    } else {
        0.0
    };
    (1.0 - piston - tilt).max(0.0)
}

/// |E(e^{iω})|² of the leaky integrator behind a fractional delay:
/// E = 1 / (1 + C·P), C = g / (1 − leak z⁻¹), P = z^{−d}((1−f) + f z⁻¹).
pub fn integrator_rejection_sq(omega: f64, gain: f64, leak: f64, latency_frames: f64) -> f64 {
    let d = latency_frames.floor();
    let f = latency_frames - d;
    // z^{-k} = e^{-ikω}
    let zinv = |k: f64| ((-k * omega).cos(), (-k * omega).sin());
    let (c1r, c1i) = zinv(1.0);
    let den_c = (1.0 - leak * c1r, -leak * c1i);
    let (pdr, pdi) = zinv(d);
    let (pd1r, pd1i) = zinv(d + 1.0);
    let p = ((1.0 - f) * pdr + f * pd1r, (1.0 - f) * pdi + f * pd1i);
    // 1 + g P / den_c = (den_c + g P) / den_c
    let num = (den_c.0 + gain * p.0, den_c.1 + gain * p.1);
    let n2 = num.0 * num.0 + num.1 * num.1;
    let d2 = den_c.0 * den_c.0 + den_c.1 * den_c.1;
    d2 / n2
}

/// Servo-lag residual of a leaky integrator on frozen-flow layers, over the
/// controllable band |fx|, |fy| < 1/(2·pitch), piston and tip/tilt removed
/// with the filters of a disc of diameter `d`. Returns nm of OPD RMS.
#[allow(clippy::too_many_arguments)]
pub fn servo_lag_rms_nm(
    layers: &[Layer],
    r0: f64,
    l0: f64,
    d: f64,
    pitch: f64,
    frame_rate_hz: f64,
    gain: f64,
    leak: f64,
    latency_frames: f64,
) -> f64 {
    let fc = 0.5 / pitch;
    let n = 600;
    let df = 2.0 * fc / n as f64;
    let dt = 1.0 / frame_rate_hz;
    let mut var = 0.0;
    for layer in layers {
        let r0_i = layer.r0(r0);
        let (vx, vy) = (
            layer.wind_speed_m_s * layer.wind_direction_rad.cos(),
            layer.wind_speed_m_s * layer.wind_direction_rad.sin(),
        );
        for i in 0..n {
            let fx = -fc + (i as f64 + 0.5) * df;
            for j in 0..n {
                let fy = -fc + (j as f64 + 0.5) * df;
                let f = (fx * fx + fy * fy).sqrt();
                let omega = 2.0 * PI * (fx * vx + fy * vy) * dt;
                var += von_karman_psd(f, r0_i, l0)
                    * piston_tilt_filter(f, d, true)
                    * integrator_rejection_sq(omega, gain, leak, latency_frames)
                    * df
                    * df;
            }
        }
    }
    var.sqrt() * crate::turbulence::NM_PER_RAD
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Kolmogorov limits (L0 → ∞): Noll's 1.0299 and 0.134 (D/r0)^(5/3).
    /// (The von Kármán deficit goes as (D/L0)^(1/3), so L0 must be huge.)
    #[test]
    fn aperture_variance_reaches_noll_for_large_outer_scale() {
        let (d, r0): (f64, f64) = (10.0, 0.2);
        let k = (d / r0).powf(5.0 / 3.0);
        let pist = aperture_variance(d, r0, 1e8, false) / k;
        let tt = aperture_variance(d, r0, 1e8, true) / k;
        assert!((pist / 1.0299 - 1.0).abs() < 0.02, "{pist}");
        assert!((tt / 0.134 - 1.0).abs() < 0.03, "{tt}");
    }

    /// For r ≪ L0 the von Kármán structure function tends to 6.88 (r/r0)^(5/3).
    #[test]
    fn structure_function_tends_to_kolmogorov() {
        let (r0, l0, r) = (0.2, 1e8, 0.1);
        let d = structure_function(r, r0, l0);
        let kolmo = 6.88 * (r / r0).powf(5.0 / 3.0);
        assert!((d / kolmo - 1.0).abs() < 0.01, "{d} vs {kolmo}");
    }

    /// At zero frequency the leaky integrator rejects to (1−leak)/(1−leak+g).
    #[test]
    fn rejection_at_dc() {
        let e = integrator_rejection_sq(0.0, 0.5, 0.99, 2.0).sqrt();
        assert!((e - 0.01 / 0.51).abs() < 1e-12);
    }
}
