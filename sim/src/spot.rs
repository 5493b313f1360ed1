//! The shape of one Shack-Hartmann spot, as the fraction of its light that
//! falls into each pixel along one axis.
//!
//! Two shapes. [`Spot::gaussian`] is a Gaussian of a given FWHM. [`Spot::physical`]
//! is the spot a square lenslet forms of a star through the atmosphere, from
//! its optical transfer function (OTF) along one axis, which gives the
//! line-spread function (LSF, the spot integrated across the other axis):
//!
//! - the lenslet's diffraction: a square aperture of side d has the OTF
//!   1 − λf/d along an axis (the LSF is sinc², FWHM 0.886 λ/d);
//! - the seeing within the subaperture, in the short exposure of one frame
//!   (the subaperture's own tilt moves the spot and is the signal, so it is
//!   not blur): Fried's near-field short-exposure OTF
//!   exp{−3.44 (λf/r0)^(5/3) [1 − (λf/d)^(1/3)]}, r0 scaled as λ^(6/5);
//! - charge diffusion in the detector: a Gaussian of σ pixels;
//! - the WFS band: the OTFs averaged over wavelengths spaced evenly across it
//!   (a flat photon spectrum, as the star's zero point assumes).
//!
//! The pixels integrate the spot (the table is of the LSF's cumulative
//! distribution); the 2-D spot is taken as the product of the two axes'
//! LSFs, exact for the diffraction of a square lenslet and close for the rest.

use std::f64::consts::PI;

const ARCSEC_PER_RAD: f64 = 206_264.806;
/// The table covers ±HALF_WIDTH pixels around the spot centre; beyond it the
/// cumulative distribution is taken as 0 or 1.
const HALF_WIDTH_PX: f64 = 8.0;
/// Table step, pixels.
const STEP_PX: f64 = 1.0 / 128.0;
/// Samples of the OTF from zero to its cut-off.
const OTF_SAMPLES: usize = 4000;
/// A Gaussian's FWHM over its σ, √(8 ln 2).
const FWHM_PER_SIGMA: f64 = 2.354_820_045_030_949;

/// What the physical spot is made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpotPhysics {
    /// Lenslet side on the primary, m.
    pub lenslet_m: f64,
    /// Angle on the sky of one pixel, arcsec.
    pub pixel_scale_arcsec: f64,
    /// WFS band, nm.
    pub band_nm: [f64; 2],
    /// Fried parameter at 500 nm, m; `None`: no atmosphere (a bench source).
    pub r0_500nm_m: Option<f64>,
    /// Charge diffusion σ, pixels.
    pub charge_diffusion_px: f64,
}

#[derive(Debug, Clone)]
enum Shape {
    Gaussian {
        sigma_px: f64,
    },
    /// Cumulative distribution of the LSF at −HALF_WIDTH + i·STEP pixels.
    Table {
        cdf: Vec<f64>,
    },
}

/// A spot's profile along one axis.
#[derive(Debug, Clone)]
pub struct Spot {
    shape: Shape,
    fwhm_px: f64,
}

impl Spot {
    pub fn gaussian(fwhm_px: f64) -> Spot {
        Spot {
            shape: Shape::Gaussian {
                sigma_px: fwhm_px / FWHM_PER_SIGMA,
            },
            fwhm_px,
        }
    }

    pub fn physical(p: &SpotPhysics) -> Spot {
        let wavelengths: Vec<f64> = (0..16)
            .map(|i| p.band_nm[0] + (p.band_nm[1] - p.band_nm[0]) * (i as f64 + 0.5) / 16.0)
            .collect();
        let pixel_rad = p.pixel_scale_arcsec / ARCSEC_PER_RAD;
        // Spatial frequency u in cycles per pixel ↔ a separation in the
        // lenslet of ρ = λ·u/pixel_rad; the OTF ends where ρ = d at the
        // shortest wavelength.
        let u_max = p.lenslet_m * pixel_rad / (p.band_nm[0] * 1e-9);
        let otf = |u: f64| {
            let mut t = 0.0;
            for &l in &wavelengths {
                let rho = l * 1e-9 * u / pixel_rad;
                if rho >= p.lenslet_m {
                    continue;
                }
                let mut tl = 1.0 - rho / p.lenslet_m;
                if let Some(r0) = p.r0_500nm_m {
                    let r0 = r0 * (l / 500.0).powf(1.2);
                    tl *= (-3.44
                        * (rho / r0).powf(5.0 / 3.0)
                        * (1.0 - (rho / p.lenslet_m).powf(1.0 / 3.0)))
                    .exp();
                }
                t += tl;
            }
            t / wavelengths.len() as f64
                * (-2.0 * PI * PI * (p.charge_diffusion_px * u).powi(2)).exp()
        };
        Spot::from_otf(otf, u_max)
    }

    /// The spot whose OTF along one axis (u in cycles per pixel, even, 1 at
    /// u = 0) is `otf`, zero beyond `u_max`.
    pub fn from_otf(otf: impl Fn(f64) -> f64, u_max: f64) -> Spot {
        let du = u_max / OTF_SAMPLES as f64;
        // Midpoint rule: u_j = (j + ½)·du, never 0.
        let samples: Vec<(f64, f64)> = (0..OTF_SAMPLES)
            .map(|j| {
                let u = (j as f64 + 0.5) * du;
                (u, otf(u) * du)
            })
            .collect();
        // CDF(θ) = ½ + (1/π)·∫ T(u)·sin(2πuθ)/u du, LSF(θ) = 2·∫ T(u)·cos(2πuθ) du.
        let half = (HALF_WIDTH_PX / STEP_PX).round() as usize;
        let mut positive = Vec::with_capacity(half + 1);
        let mut lsf = Vec::with_capacity(half + 1);
        for i in 0..=half {
            let theta = i as f64 * STEP_PX;
            let (mut s, mut c) = (0.0, 0.0);
            for &(u, w) in &samples {
                let (sin, cos) = (2.0 * PI * u * theta).sin_cos();
                s += w * sin / u;
                c += w * cos;
            }
            positive.push((0.5 + s / PI).clamp(0.5, 1.0));
            lsf.push(2.0 * c);
        }
        // Monotone against rounding in the far wings.
        for i in 1..positive.len() {
            positive[i] = positive[i].max(positive[i - 1]);
        }
        let mut cdf: Vec<f64> = positive[1..].iter().rev().map(|v| 1.0 - v).collect();
        cdf.extend_from_slice(&positive);
        let peak = lsf[0];
        let fwhm_px = match lsf.iter().position(|&v| v < peak / 2.0) {
            Some(i) => {
                let (a, b) = (lsf[i - 1], lsf[i]);
                2.0 * STEP_PX * ((i - 1) as f64 + (a - peak / 2.0) / (a - b))
            }
            None => f64::INFINITY,
        };
        Spot {
            shape: Shape::Table { cdf },
            fwhm_px,
        }
    }

    /// Full width at half maximum of the line-spread function, pixels.
    pub fn fwhm_px(&self) -> f64 {
        self.fwhm_px
    }

    /// Fraction of the light less than `x` pixels from the centre along one
    /// axis (x signed): the line-spread function's cumulative distribution.
    pub fn cdf(&self, x: f64) -> f64 {
        match &self.shape {
            Shape::Gaussian { sigma_px } => {
                0.5 * (1.0 + erf_fast(x / (sigma_px * std::f64::consts::SQRT_2)))
            }
            Shape::Table { cdf } => {
                let t = (x + HALF_WIDTH_PX) / STEP_PX;
                if t <= 0.0 {
                    return 0.0;
                }
                let i = t as usize;
                if i + 1 >= cdf.len() {
                    return 1.0;
                }
                let f = t - i as f64;
                cdf[i] + f * (cdf[i + 1] - cdf[i])
            }
        }
    }

    /// Fraction of the spot (centre `c` pixels from the subaperture's edge)
    /// falling into each pixel [k, k+1) along one axis.
    pub fn pixel_fractions<const P: usize>(&self, c: f64, out: &mut [f64; P]) {
        let mut prev = self.cdf(-c);
        for (k, o) in out.iter_mut().enumerate() {
            let next = self.cdf(k as f64 + 1.0 - c);
            *o = next - prev;
            prev = next;
        }
    }

    /// Second moment of the light within ±`half` pixels of the centre, over
    /// the light there, pixels²: what the centre of gravity's photon noise
    /// scales with.
    pub fn windowed_variance_px2(&self, half: f64) -> f64 {
        let n = 2000;
        let dx = 2.0 * half / n as f64;
        let (mut m0, mut m2) = (0.0, 0.0);
        for i in 0..n {
            let (a, b) = (-half + i as f64 * dx, -half + (i + 1) as f64 * dx);
            let w = self.cdf(b) - self.cdf(a);
            let x = 0.5 * (a + b);
            m0 += w;
            m2 += w * x * x;
        }
        m2 / m0
    }

    /// FWHM of the Gaussian with the same windowed second moment, pixels.
    pub fn equivalent_gaussian_fwhm_px(&self, half: f64) -> f64 {
        let target = self.windowed_variance_px2(half);
        // Bisection on the FWHM: the Gaussian's windowed variance grows with it.
        let (mut lo, mut hi) = (1e-3 * FWHM_PER_SIGMA, 10.0 * FWHM_PER_SIGMA);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if Spot::gaussian(mid).windowed_variance_px2(half) < target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }
}

/// erf to 1.5e-7 (Abramowitz & Stegun 7.1.26): 4× faster than libm's and
/// far below the photon noise of any pixel.
pub(crate) fn erf_fast(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - t * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))))
            * (-x * x).exp();
    if x < 0.0 {
        -y
    } else {
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keck(r0: Option<f64>, cd: f64, band: [f64; 2]) -> SpotPhysics {
        SpotPhysics {
            lenslet_m: 0.5625,
            pixel_scale_arcsec: 0.8,
            band_nm: band,
            r0_500nm_m: r0,
            charge_diffusion_px: cd,
        }
    }

    #[test]
    fn fwhm_per_sigma_is_the_closed_form() {
        assert!((FWHM_PER_SIGMA - (8.0 * 2f64.ln()).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn fast_erf_matches_libm() {
        for i in -400..400 {
            let x = i as f64 / 100.0;
            assert!((erf_fast(x) - libm::erf(x)).abs() < 2e-7, "{x}");
        }
    }

    #[test]
    fn centred_gaussian_spot_puts_equal_flux_in_the_four_central_pixels() {
        let spot = Spot::gaussian(0.5 * FWHM_PER_SIGMA);
        let mut f = [0.0; 4];
        spot.pixel_fractions(2.0, &mut f);
        assert!((f[1] - f[2]).abs() < 1e-7 && (f[0] - f[3]).abs() < 1e-7);
        assert!(
            (f.iter().sum::<f64>() - libm::erf(2.0 / (0.5 * std::f64::consts::SQRT_2))).abs()
                < 1e-6
        );
    }

    #[test]
    fn a_gaussian_transfer_function_gives_the_gaussian_spot() {
        // OTF exp(−2π²σ²u²) is a Gaussian LSF of σ: the tabulated CDF must
        // match erf, and the FWHM 2.355σ.
        let sigma = 0.6;
        let spot = Spot::from_otf(|u| (-2.0 * PI * PI * (sigma * u).powi(2)).exp(), 6.0);
        let gauss = Spot::gaussian(sigma * FWHM_PER_SIGMA);
        for i in -300..=300 {
            let x = i as f64 / 100.0;
            assert!((spot.cdf(x) - gauss.cdf(x)).abs() < 2e-5, "{x}");
        }
        assert!((spot.fwhm_px() / (2.3548 * sigma) - 1.0).abs() < 2e-3);
    }

    #[test]
    fn a_diffraction_limited_square_lenslet_gives_sinc_squared() {
        // One wavelength, no atmosphere, no diffusion: the LSF is
        // sinc²(θd/λ)·d/λ, FWHM 0.8859 λ/d. Compare the tabulated CDF with
        // sinc² integrated directly.
        let p = keck(None, 0.0, [700.0, 700.0 + 1e-9]);
        let spot = Spot::physical(&p);
        let lambda_over_d_px = 700e-9 / 0.5625 * ARCSEC_PER_RAD / 0.8;
        assert!(
            (spot.fwhm_px() / (0.885_9 * lambda_over_d_px) - 1.0).abs() < 5e-3,
            "{} vs {}",
            spot.fwhm_px(),
            0.8859 * lambda_over_d_px
        );
        let sinc2 = |t: f64| {
            let a = PI * t / lambda_over_d_px;
            if a.abs() < 1e-12 {
                1.0
            } else {
                (a.sin() / a).powi(2)
            }
        };
        let direct = |x: f64| {
            // ∫_0^x sinc²(θd/λ) dθ · d/λ, the light between the centre and x.
            let n = 20000;
            let h = x / n as f64;
            (0..n).map(|i| sinc2((i as f64 + 0.5) * h) * h).sum::<f64>() / lambda_over_d_px
        };
        for x in [0.1, 0.3, 0.7, 1.5, 3.0] {
            assert!(
                (spot.cdf(x) - 0.5 - direct(x)).abs() < 2e-3,
                "{x}: {} vs {}",
                spot.cdf(x) - 0.5,
                direct(x)
            );
        }
    }

    #[test]
    fn the_physical_spot_widens_with_worse_seeing_and_diffusion() {
        let band = [500.0, 900.0];
        let bench = Spot::physical(&keck(None, 0.0, band)).fwhm_px();
        let good = Spot::physical(&keck(Some(0.3), 0.0, band)).fwhm_px();
        let median = Spot::physical(&keck(Some(0.2), 0.0, band)).fwhm_px();
        let bad = Spot::physical(&keck(Some(0.1), 0.0, band)).fwhm_px();
        let diffused = Spot::physical(&keck(Some(0.2), 0.25, band)).fwhm_px();
        assert!(bench < good && good < median && median < bad && median < diffused);
        // A short exposure through a lenslet of d/r0 ≈ 2 is little wider than
        // diffraction; at d/r0 ≈ 8 (r0 = 0.1 m at 500 nm, 0.5625 m) it
        // approaches the seeing disc λ/r0 and is far wider.
        assert!(median < 1.6 * bench, "{median} vs {bench}");
        assert!(bad > 1.5 * median, "{bad} vs {median}");
        // Light is conserved and the profile is symmetric.
        let s = Spot::physical(&keck(Some(0.2), 0.25, band));
        assert!((s.cdf(0.0) - 0.5).abs() < 1e-9);
        assert!((s.cdf(-1.3) + s.cdf(1.3) - 1.0).abs() < 1e-9);
        assert!(s.cdf(7.9) > 0.99);
    }

    #[test]
    fn equivalent_gaussian_of_a_gaussian_is_itself() {
        let g = Spot::gaussian(1.25);
        assert!((g.equivalent_gaussian_fwhm_px(2.0) / 1.25 - 1.0).abs() < 1e-3);
    }
}
