//! The OCAM2k EMCCD: photons → photo-electrons (QE, Poisson) with dark
//! current and clock-induced charge → EM register (Gamma(n, G): excess noise
//! factor √2) → read noise → ADU with bias, quantisation and 14-bit saturation.
//!
//! Only the 80×80 region holding the SH spots is read out and simulated;
//! the rest of the 240×240 frame holds the bias level.

use crate::shwfs::{ROI, ROI_ORIGIN};
use config::CameraConfig;
use protocol::{CameraFrame, FRAME_WIDTH};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Poisson, StandardNormal};

pub struct Ocam2k {
    cfg: CameraConfig,
    noise: bool,
    /// Mean dark + CIC electrons per pixel per frame.
    background_e: f64,
    full_scale: f64,
    rng: SmallRng,
}

impl Ocam2k {
    pub fn new(cfg: &CameraConfig, noise: bool, frame_rate_hz: f64, seed: u64) -> Ocam2k {
        Ocam2k {
            cfg: cfg.clone(),
            noise,
            background_e: cfg.dark_e_per_px_s / frame_rate_hz + cfg.cic_e_per_px,
            full_scale: ((1u32 << cfg.bits) - 1) as f64,
            rng: SmallRng::seed_from_u64(seed),
        }
    }

    /// ADU of a pixel that received `electrons` at the EM register input, before noise.
    pub fn adu_per_input_electron(&self) -> f64 {
        self.cfg.em_gain / self.cfg.e_per_adu
    }

    pub fn full_scale_adu(&self) -> f64 {
        self.full_scale
    }

    /// Expose: `photons` per ROI pixel (ROI × ROI) into `frame`.
    pub fn expose(&mut self, photons: &[f32], frame: &mut CameraFrame) {
        let bias = self.cfg.bias_adu.round().clamp(0.0, self.full_scale) as u16;
        // Outside the ROI: bias. (Cheap: the frame is rewritten each time so a
        // caller's buffer never carries stale data.)
        frame.pixels.fill(bias);
        let g = self.cfg.em_gain;
        let read_out_e = self.cfg.read_noise_e * g;
        for y in 0..ROI {
            let row = (ROI_ORIGIN.1 + y) * FRAME_WIDTH + ROI_ORIGIN.0;
            for x in 0..ROI {
                let mean_e = photons[y * ROI + x] as f64 * self.cfg.qe + self.background_e;
                let out_e = if self.noise {
                    let n = poisson(&mut self.rng, mean_e);
                    let amplified = if n == 0 {
                        0.0
                    } else if self.cfg.excess_noise {
                        em_register(&mut self.rng, n, g)
                    } else {
                        n as f64 * g
                    };
                    let r: f64 = StandardNormal.sample(&mut self.rng);
                    amplified + read_out_e * r
                } else {
                    mean_e * g
                };
                let adu = (self.cfg.bias_adu + out_e / self.cfg.e_per_adu).round();
                frame.pixels[row + x] = adu.clamp(0.0, self.full_scale) as u16;
            }
        }
    }
}

/// Poisson deviate: inversion for small means (most pixels), rand_distr above.
fn poisson(rng: &mut SmallRng, mean: f64) -> u64 {
    if mean <= 0.0 {
        return 0;
    }
    if mean < 12.0 {
        let limit = (-mean).exp();
        let mut k = 0;
        let mut p: f64 = rng.random();
        while p > limit {
            k += 1;
            p *= rng.random::<f64>();
        }
        k
    } else {
        Poisson::new(mean).map(|d| d.sample(rng) as u64).unwrap_or(mean as u64)
    }
}

/// Output of the EM register for n input electrons: Gamma(n, G), the sum of
/// n exponentials; for n ≥ 40 its normal limit (mean nG, σ √n G).
fn em_register(rng: &mut SmallRng, n: u64, gain: f64) -> f64 {
    if n < 40 {
        let mut s = 0.0;
        for _ in 0..n {
            let u: f64 = rng.random();
            s -= (1.0 - u).ln();
        }
        s * gain
    } else {
        let z: f64 = StandardNormal.sample(rng);
        (n as f64 + (n as f64).sqrt() * z) * gain
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Excess noise factor: Var(output) / (G² · mean) → 2 for Poisson input
    /// through a high-gain EM register (Basden et al. 2003).
    #[test]
    fn em_register_has_excess_noise_factor_sqrt2() {
        let mut rng = SmallRng::seed_from_u64(3);
        let (mean_in, g, n) = (5.0, 600.0, 200_000);
        let mut s = 0.0;
        let mut s2 = 0.0;
        for _ in 0..n {
            let k = poisson(&mut rng, mean_in);
            let out = if k == 0 { 0.0 } else { em_register(&mut rng, k, g) };
            s += out;
            s2 += out * out;
        }
        let m = s / n as f64;
        let var = s2 / n as f64 - m * m;
        assert!((m / (mean_in * g) - 1.0).abs() < 0.01, "{m}");
        let f2 = var / (g * g * mean_in);
        assert!((f2 - 2.0).abs() < 0.05, "F² = {f2}");
    }

    #[test]
    fn saturates_at_14_bits_and_holds_bias_outside_the_roi() {
        let cfg = CameraConfig::default();
        let mut cam = Ocam2k::new(&cfg, false, 1000.0, 1);
        let mut photons = vec![0.0f32; ROI * ROI];
        photons[0] = 1e7;
        let mut frame = CameraFrame::new_boxed();
        cam.expose(&photons, &mut frame);
        assert_eq!(frame.pixels[ROI_ORIGIN.1 * FRAME_WIDTH + ROI_ORIGIN.0], 16383);
        assert_eq!(frame.pixels[0], 408);
    }
}
