//! Von Kármán turbulence statistics and the layered profiles.
//!
//! Phase PSD Φ(f) = 0.023 r0^(−5/3) (f² + L0⁻²)^(−11/6) (rad² at 500 nm), the
//! covariance it implies, and Bessel functions for the analytic truths the tests
//! compare against. All phases are at the r0 reference wavelength of 500 nm;
//! OPD is achromatic, so screens are stored in nm of OPD.

use config::{Profile, TurbulenceConfig};
use std::f64::consts::PI;

/// Wavelength at which r0 is quoted, nm.
pub const R0_WAVELENGTH_NM: f64 = 500.0;

/// nm of OPD per radian of phase at the r0 wavelength.
pub const NM_PER_RAD: f64 = R0_WAVELENGTH_NM / (2.0 * PI);

/// Modified Bessel function of the second kind K_ν(x), x > 0, from
/// K_ν(x) = ∫₀^∞ exp(−x cosh t) cosh(νt) dt. The integrand decays doubly
/// exponentially, so the trapezoidal rule converges to rounding quickly.
pub fn bessel_k(nu: f64, x: f64) -> f64 {
    assert!(x > 0.0, "K_nu needs x > 0");
    let h: f64 = 0.02;
    let mut sum = 0.5 * (-x).exp();
    let mut t = h;
    loop {
        let term = (-x * t.cosh()).exp() * (nu * t).cosh();
        sum += term;
        if term < 1e-18 * sum || t > 60.0 {
            break;
        }
        t += h;
    }
    sum * h
}

#[allow(clippy::excessive_precision)]
/// Bessel function J0, Abramowitz & Stegun 9.4.1/9.4.3 (|error| < 5e-8).
pub fn bessel_j0(x: f64) -> f64 {
    let ax = x.abs();
    if ax <= 3.0 {
        let y = (x / 3.0).powi(2);
        1.0 + y
            * (-2.2499997
                + y * (1.2656208
                    + y * (-0.3163866 + y * (0.0444479 + y * (-0.0039444 + y * 0.0002100)))))
    } else {
        let y = 3.0 / ax;
        let f0 = 0.79788456
            + y * (-0.00000077
                + y * (-0.00552740
                    + y * (-0.00009512 + y * (0.00137237 + y * (-0.00072805 + y * 0.00014476)))));
        let t0 = ax - std::f64::consts::FRAC_PI_4
            + y * (-0.04166397
                + y * (-0.00003954
                    + y * (0.00262573 + y * (-0.00054125 + y * (-0.00029333 + y * 0.00013558)))));
        f0 * t0.cos() / ax.sqrt()
    }
}

#[allow(clippy::excessive_precision)]
/// Bessel function J1, Abramowitz & Stegun 9.4.4/9.4.6 (|error| < 4e-8).
pub fn bessel_j1(x: f64) -> f64 {
    let ax = x.abs();
    let v = if ax <= 3.0 {
        let y = (x / 3.0).powi(2);
        ax * (0.5
            + y * (-0.56249985
                + y * (0.21093573
                    + y * (-0.03954289 + y * (0.00443319 + y * (-0.00031761 + y * 0.00001109))))))
    } else {
        let y = 3.0 / ax;
        let f1 = 0.79788456
            + y * (0.00000156
                + y * (0.01659667
                    + y * (0.00017105 + y * (-0.00249511 + y * (0.00113653 - y * 0.00020033)))));
        let t1 = ax - 2.35619449
            + y * (0.12499612
                + y * (0.00005650
                    + y * (-0.00637879 + y * (0.00074348 + y * (0.00079824 - y * 0.00029166)))));
        f1 * t1.cos() / ax.sqrt()
    };
    if x < 0.0 {
        -v
    } else {
        v
    }
}

/// Bessel function J2 by the recurrence J2 = 2 J1 / x − J0 (series near 0).
pub fn bessel_j2(x: f64) -> f64 {
    if x.abs() < 1e-3 {
        x * x / 8.0
    } else if x.abs() < 2.0 {
        // Series: cancellation in the recurrence loses digits for small x.
        let h = x / 2.0;
        let mut term = h * h / 2.0;
        let mut sum = term;
        for k in 1..20 {
            term *= -h * h / (k as f64 * (k + 2) as f64);
            sum += term;
        }
        sum
    } else {
        2.0 * bessel_j1(x) / x - bessel_j0(x)
    }
}

/// Von Kármán phase PSD, rad² m² at 500 nm, at spatial frequency f (cycles/m).
pub fn von_karman_psd(f: f64, r0: f64, l0: f64) -> f64 {
    0.023 * r0.powf(-5.0 / 3.0) * (f * f + 1.0 / (l0 * l0)).powf(-11.0 / 6.0)
}

/// The phase covariance implied by the von Kármán PSD, rad² at 500 nm:
/// C(r) = (L0/r0)^{5/3} 2^{−5/6} Γ(11/6) π^{−8/3} (24/5 Γ(6/5))^{5/6} x^{5/6} K_{5/6}(x), x = 2πr/L0.
pub fn von_karman_covariance(r: f64, r0: f64, l0: f64) -> f64 {
    let gamma = libm::tgamma;
    let a = (l0 / r0).powf(5.0 / 3.0);
    let b1 = 2f64.powf(-5.0 / 6.0) * gamma(11.0 / 6.0) / PI.powf(8.0 / 3.0);
    let b2 = (24.0 / 5.0 * gamma(6.0 / 5.0)).powf(5.0 / 6.0);
    let shape = if r <= 0.0 {
        // lim x→0 of x^ν K_ν(x) = 2^(ν−1) Γ(ν)
        2f64.powf(-1.0 / 6.0) * gamma(5.0 / 6.0)
    } else {
        let x = 2.0 * PI * r / l0;
        x.powf(5.0 / 6.0) * bessel_k(5.0 / 6.0, x)
    };
    a * b1 * b2 * shape
}

/// One frozen-flow layer of a profile.
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    pub altitude_m: f64,
    /// Fraction of the integrated Cn².
    pub cn2_fraction: f64,
    pub wind_speed_m_s: f64,
    /// Direction of motion, radians from +x towards +y.
    pub wind_direction_rad: f64,
}

impl Layer {
    /// r0 of this layer alone: r0_i = r0 · w_i^(−3/5).
    pub fn r0(&self, r0_total: f64) -> f64 {
        r0_total * self.cn2_fraction.powf(-3.0 / 5.0)
    }
}

/// KAON 303 (Maunakea): altitude (km), Cn² fraction, wind (m/s).
pub const KAON_303: [(f64, f64, f64); 7] = [
    (0.0, 0.369, 6.7),
    (2.1, 0.219, 13.9),
    (4.1, 0.127, 20.8),
    (6.5, 0.101, 29.0),
    (9.0, 0.046, 29.0),
    (12.0, 0.111, 29.0),
    (14.8, 0.027, 29.0),
];

/// The layers of the configured profile. Directions come from the config or,
/// when it lists none, from `random_direction` (seeded by the caller).
pub fn layers(cfg: &TurbulenceConfig, mut random_direction: impl FnMut() -> f64) -> Vec<Layer> {
    let table: Vec<(f64, f64, f64)> = match cfg.profile {
        Profile::Kaon303 => KAON_303.to_vec(),
        Profile::Single => vec![(0.0, 1.0, cfg.single_layer_wind_m_s)],
    };
    table
        .iter()
        .enumerate()
        .map(|(i, &(alt_km, w, v))| Layer {
            altitude_m: alt_km * 1e3,
            cn2_fraction: w,
            wind_speed_m_s: v * cfg.wind_scale,
            wind_direction_rad: match cfg.wind_directions_deg.get(i) {
                Some(deg) => deg.to_radians(),
                None => random_direction(),
            },
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bessel_functions_match_tabulated_values() {
        // Abramowitz & Stegun tables.
        assert!((bessel_j0(1.0) - 0.7651976866).abs() < 1e-7);
        assert!((bessel_j1(1.0) - 0.4400505857).abs() < 1e-7);
        assert!((bessel_j2(1.0) - 0.1149034849).abs() < 1e-7);
        assert!((bessel_j2(5.0) - 0.0465651163).abs() < 1e-7);
        // K_{1/2}(x) = sqrt(π/(2x)) e^{−x} in closed form.
        for x in [0.01, 0.3, 1.0, 4.0] {
            let exact = (PI / (2.0 * x)).sqrt() * (-x).exp();
            assert!((bessel_k(0.5, x) / exact - 1.0).abs() < 1e-10, "x = {x}");
        }
    }

    #[test]
    fn covariance_is_the_transform_of_the_psd() {
        // Var = ∫ 2π f Φ(f) df; compare with C(0) for L0 = 20 m.
        let (r0, l0) = (0.2, 20.0);
        let mut var = 0.0;
        let (lo, hi, n) = (1e-5f64.ln(), 1e3f64.ln(), 20000);
        let h = (hi - lo) / n as f64;
        for i in 0..=n {
            let f = (lo + i as f64 * h).exp();
            let w = if i == 0 || i == n { 0.5 } else { 1.0 };
            var += w * 2.0 * PI * f * f * von_karman_psd(f, r0, l0) * h;
        }
        let c0 = von_karman_covariance(0.0, r0, l0);
        assert!((var / c0 - 1.0).abs() < 0.01, "{var} vs {c0}");
    }

    #[test]
    fn kaon_fractions_sum_to_one() {
        let s: f64 = KAON_303.iter().map(|l| l.1).sum();
        assert!((s - 1.0).abs() < 1e-12);
    }
}
