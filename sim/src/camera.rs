//! The OCAM2k EMCCD: photons → photo-electrons (QE, Poisson) with dark
//! current and clock-induced charge → EM register (Gamma(n, G): excess noise
//! factor √2) → read noise → ADU with bias, quantisation and 14-bit saturation.
//!
//! Only the pixels of the valid subapertures are simulated (the pixels the
//! RTC reads); the rest of the 240×240 frame, including unused parts of the
//! 80×80 spot region, holds the bias level.

use crate::shwfs::{ROI, ROI_ORIGIN};
use config::CameraConfig;
use protocol::{CameraFrame, FRAME_WIDTH};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

pub struct Ocam2k {
    cfg: CameraConfig,
    noise: bool,
    /// Mean dark + CIC electrons per pixel per frame.
    background_e: f64,
    full_scale: f64,
    /// One generator per band of rows (bands could run in parallel with the
    /// same result; on a 2-core VM thread wake-ups cost more than they save).
    rngs: Vec<SmallRng>,
    /// ROI indices (y · ROI + x) of the simulated pixels (those of valid
    /// subapertures), in order; `bands[b]` is the range of them in band b.
    simulated: Vec<u32>,
    bands: Vec<std::ops::Range<usize>>,
}

/// Rows per parallel band of the ROI.
const BAND: usize = 10;

impl Ocam2k {
    /// `simulated[y * ROI + x]`: ROI pixels to simulate; the others read the bias.
    pub fn new(
        cfg: &CameraConfig,
        noise: bool,
        frame_rate_hz: f64,
        seed: u64,
        simulated: Vec<bool>,
    ) -> Ocam2k {
        assert_eq!(simulated.len(), ROI * ROI);
        let band_of = |i: usize| i / (BAND * ROI);
        let simulated: Vec<u32> = (0..ROI * ROI)
            .filter(|&i| simulated[i])
            .map(|i| i as u32)
            .collect();
        let bands = (0..ROI / BAND)
            .map(|b| {
                let start = simulated.partition_point(|&i| band_of(i as usize) < b);
                let end = simulated.partition_point(|&i| band_of(i as usize) <= b);
                start..end
            })
            .collect();
        Ocam2k {
            cfg: cfg.clone(),
            noise,
            background_e: cfg.dark_e_per_px_s / frame_rate_hz + cfg.cic_e_per_px,
            full_scale: ((1u32 << cfg.bits) - 1) as f64,
            rngs: (0..ROI / BAND)
                .map(|b| SmallRng::seed_from_u64(seed.wrapping_add(b as u64 * 7919)))
                .collect(),
            simulated,
            bands,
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
        assert_eq!(photons.len(), ROI * ROI);
        // Outside the simulated pixels: bias. (Cheap: the frame is rewritten
        // each time so a caller's buffer never carries stale data.)
        let full_scale = self.full_scale;
        let bias = self.cfg.bias_adu.round().clamp(0.0, full_scale) as u16;
        frame.pixels.fill(bias);
        let cfg = &self.cfg;
        let (g, read_out_e, noise, background) = (
            cfg.em_gain,
            cfg.read_noise_e * cfg.em_gain,
            self.noise,
            self.background_e,
        );
        let background_limit = (-background).exp();
        let adu_per_e = 1.0 / cfg.e_per_adu;
        for (band, rng) in self.bands.iter().zip(self.rngs.iter_mut()) {
            for &i in &self.simulated[band.clone()] {
                let i = i as usize;
                let p = photons[i];
                let mean_e = p as f64 * cfg.qe + background;
                let out_e = if noise {
                    let r: f64 = StandardNormal.sample(rng);
                    // Unlit pixels share one Poisson threshold.
                    let limit = (p == 0.0).then_some(background_limit);
                    detect(rng, mean_e, limit, g, cfg.excess_noise) + read_out_e * r
                } else {
                    mean_e * g
                };
                // Clamped to [0, full scale] first, so adding ½ and truncating
                // rounds as f64::round does (without its libm call).
                let adu = (cfg.bias_adu + out_e * adu_per_e).clamp(0.0, full_scale);
                let (x, y) = (i % ROI, i / ROI);
                frame.pixels[(ROI_ORIGIN.1 + y) * FRAME_WIDTH + ROI_ORIGIN.0 + x] =
                    (adu + 0.5) as u16;
            }
        }
    }
}

/// Mean signal above which Poisson × EM register is drawn as its normal
/// limit: mean λG, variance F²λG² (skewness below 0.2).
const NORMAL_LIMIT_E: f64 = 30.0;

/// Output electrons of the EM register for a pixel of mean `mean_e` input
/// electrons; `limit` = exp(−mean_e) where the caller has it (unlit pixels
/// share one), computed here otherwise and only where the draw needs it.
fn detect(
    rng: &mut SmallRng,
    mean_e: f64,
    limit: Option<f64>,
    gain: f64,
    excess_noise: bool,
) -> f64 {
    if mean_e >= NORMAL_LIMIT_E {
        let z: f64 = StandardNormal.sample(rng);
        let f2 = if excess_noise { 2.0 } else { 1.0 };
        return (gain * (mean_e + (f2 * mean_e).sqrt() * z)).max(0.0);
    }
    let limit = limit.unwrap_or_else(|| (-mean_e).exp());
    let n = poisson(rng, mean_e, limit);
    if n == 0 {
        0.0
    } else if excess_noise {
        em_register(rng, n, gain)
    } else {
        n as f64 * gain
    }
}

/// Poisson deviate by inversion (means below [`NORMAL_LIMIT_E`]); `limit` = exp(−mean).
fn poisson(rng: &mut SmallRng, mean: f64, limit: f64) -> u64 {
    if mean <= 0.0 {
        return 0;
    }
    let mut k = 0;
    let mut p: f64 = rng.random();
    while p > limit {
        k += 1;
        p *= rng.random::<f64>();
    }
    k
}

/// Output of the EM register for n input electrons: Gamma(n, G). Small n
/// as a sum of exponentials, larger n by Marsaglia & Tsang (2000).
fn em_register(rng: &mut SmallRng, n: u64, gain: f64) -> f64 {
    if n < 5 {
        // Σ −ln uᵢ = −ln Π uᵢ: one logarithm (uᵢ in (0, 1], so the
        // product of at most four stays far from underflow).
        let mut p = 1.0;
        for _ in 0..n {
            p *= 1.0 - rng.random::<f64>();
        }
        return -p.ln() * gain;
    }
    let d = n as f64 - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x: f64 = StandardNormal.sample(rng);
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u: f64 = rng.random();
        // Marsaglia & Tsang's squeeze accepts most draws without a logarithm.
        let x2 = x * x;
        if u < 1.0 - 0.0331 * x2 * x2 || u.ln() < 0.5 * x2 + d - d * v + d * v.ln() {
            return d * v * gain;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Excess noise factor: Var(output) / (G² · mean) → 2 for Poisson input
    /// through a high-gain EM register (Basden et al. 2003).
    #[test]
    fn em_register_has_excess_noise_factor_sqrt2() {
        // Exact paths (sum of exponentials, Marsaglia–Tsang) and the normal limit.
        for mean_in in [0.8, 5.0, 20.0, 100.0] {
            let mut rng = SmallRng::seed_from_u64(3);
            let (g, n) = (600.0, 200_000);
            let mut s = 0.0;
            let mut s2 = 0.0;
            for _ in 0..n {
                let out = detect(&mut rng, mean_in, None, g, true);
                s += out;
                s2 += out * out;
            }
            let m = s / n as f64;
            let var = s2 / n as f64 - m * m;
            assert!(
                (m / (mean_in * g) - 1.0).abs() < 0.01,
                "mean {mean_in}: {m}"
            );
            let f2 = var / (g * g * mean_in);
            assert!((f2 - 2.0).abs() < 0.06, "mean {mean_in}: F² = {f2}");
        }
    }

    #[test]
    fn saturates_at_14_bits_and_holds_bias_outside_the_roi() {
        let cfg = CameraConfig::default();
        let mut cam = Ocam2k::new(&cfg, false, 1000.0, 1, vec![true; ROI * ROI]);
        let mut photons = vec![0.0f32; ROI * ROI];
        photons[0] = 1e7;
        let mut frame = CameraFrame::new_boxed();
        cam.expose(&photons, &mut frame);
        assert_eq!(
            frame.pixels[ROI_ORIGIN.1 * FRAME_WIDTH + ROI_ORIGIN.0],
            16383
        );
        assert_eq!(frame.pixels[0], 408);
    }
}
