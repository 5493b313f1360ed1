//! The OCAM2k EMCCD: photons → photo-electrons (QE, Poisson) with dark
//! current and clock-induced charge → EM register (Gamma(n, G): excess noise
//! factor √2) → read noise → ADU with bias, quantisation and 14-bit saturation.
//!
//! Only the pixels of the valid subapertures are simulated (the pixels the
//! RTC reads); the rest of the 240×240 frame, including unused parts of the
//! spot region (80×80 on Keck-II), holds the bias level.

use crate::random::{exp_nonpositive, ln_unit, normals, Draws};
use crate::shwfs::Roi;
use config::CameraConfig;
use protocol::{CameraFrame, FRAME_WIDTH};

pub struct Ocam2k {
    cfg: CameraConfig,
    noise: bool,
    /// Mean dark + CIC electrons per pixel per frame.
    background_e: f64,
    full_scale: f64,
    /// One generator per band of rows (bands could run in parallel with the
    /// same result; on a 2-core VM thread wake-ups cost more than they save).
    draws: Vec<Draws>,
    /// ROI indices (y · side + x) of the simulated pixels (those of valid
    /// subapertures), in order; `bands[b]` is the range of them in band b.
    simulated: Vec<u32>,
    /// Index into the camera frame of each simulated pixel.
    frame_index: Vec<u32>,
    bands: Vec<std::ops::Range<usize>>,
    roi: Roi,
    chunk: Box<Chunk>,
}

/// Rows per parallel band of the ROI.
const BAND: usize = 10;

/// Pixels drawn together: their random bits, normals and signals in arrays
/// the vector units fill.
const CHUNK: usize = 64;

/// 32-bit words of randomness per pixel beside its two normals: one for the
/// Poisson draw, four for a small Gamma.
const WORDS: usize = 5;

/// Steps of the Poisson inversion done for every pixel in the vector pass;
/// a draw beyond them (means near the normal limit) finishes one by one.
const POISSON_STEPS: usize = 8;

struct Chunk {
    /// Random bits: the first CHUNK for the normals, the rest as
    /// WORDS × CHUNK 32-bit words (word j of pixel k at j·CHUNK + k).
    bits: [u64; CHUNK + WORDS * CHUNK / 2],
    /// Two normals per pixel: the signal's (normal limit) in the first
    /// half, the read noise in the second.
    z: [f32; 2 * CHUNK],
    mean_e: [f32; CHUNK],
    adu: [f32; CHUNK],
    /// What the vector pass left to the scalar one: 0 nothing, 1 a Gamma of
    /// `electrons[k]` ≥ 5, 2 the Poisson draw from its uniform `u[k]` on.
    rest: [u32; CHUNK],
    electrons: [u32; CHUNK],
    /// The Poisson draw's uniform, and its last term and CDF after the
    /// vector pass's steps, for the scalar pass to go on from.
    u: [f32; CHUNK],
    term: [f32; CHUNK],
    cdf: [f32; CHUNK],
}

impl Ocam2k {
    /// `simulated[y * roi.side + x]`: ROI pixels to simulate; the others read the bias.
    pub fn new(
        cfg: &CameraConfig,
        noise: bool,
        frame_rate_hz: f64,
        seed: u64,
        roi: Roi,
        simulated: Vec<bool>,
    ) -> Ocam2k {
        let side = roi.side;
        assert_eq!(simulated.len(), roi.pixels());
        let band_of = |i: usize| i / (BAND * side);
        // The last band may be short (236 rows at HAKA's 59 lenslets).
        let band_count = side.div_ceil(BAND);
        let simulated: Vec<u32> = (0..roi.pixels())
            .filter(|&i| simulated[i])
            .map(|i| i as u32)
            .collect();
        let bands = (0..band_count)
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
            full_scale: cfg.full_scale_adu() as f64,
            draws: (0..band_count)
                .map(|b| Draws::new(seed.wrapping_add(b as u64 * 7919)))
                .collect(),
            frame_index: simulated
                .iter()
                .map(|&i| {
                    let (x, y) = (i as usize % side, i as usize / side);
                    ((roi.origin.1 + y) * FRAME_WIDTH + roi.origin.0 + x) as u32
                })
                .collect(),
            simulated,
            bands,
            roi,
            chunk: Box::new(Chunk {
                bits: [0; CHUNK + WORDS * CHUNK / 2],
                z: [0.0; 2 * CHUNK],
                mean_e: [0.0; CHUNK],
                adu: [0.0; CHUNK],
                rest: [0; CHUNK],
                electrons: [0; CHUNK],
                u: [0.0; CHUNK],
                term: [0.0; CHUNK],
                cdf: [0.0; CHUNK],
            }),
        }
    }

    /// ADU of a pixel that received `electrons` at the EM register input, before noise.
    pub fn adu_per_input_electron(&self) -> f64 {
        self.cfg.em_gain / self.cfg.e_per_adu
    }

    pub fn full_scale_adu(&self) -> f64 {
        self.full_scale
    }

    /// Expose: `photons` per ROI pixel (row-major over the ROI) into `frame`.
    ///
    /// A chunk of pixels at a time, in arrays the vector units fill
    /// (`vector_pass`): above `NORMAL_LIMIT_E` the normal limit of
    /// Poisson × EM register, below it the Poisson count by inversion and the
    /// EM register's Gamma as a sum of exponentials; the few draws that need
    /// more (a larger Gamma, a count beyond `POISSON_STEPS`) are finished
    /// one by one.
    pub fn expose(&mut self, photons: &[f32], frame: &mut CameraFrame) {
        assert_eq!(photons.len(), self.roi.pixels());
        // Outside the simulated pixels: bias. (Cheap: the frame is rewritten
        // each time so a caller's buffer never carries stale data.)
        let full_scale = self.full_scale;
        let bias = self.cfg.bias_adu.round().clamp(0.0, full_scale) as u16;
        frame.pixels.fill(bias);
        let cfg = &self.cfg;
        let law = Response {
            gain: cfg.em_gain as f32,
            read_out_e: (cfg.read_noise_e * cfg.em_gain) as f32,
            excess_f2: if cfg.excess_noise { 2.0 } else { 1.0 },
            excess_noise: cfg.excess_noise,
            adu_per_e: (1.0 / cfg.e_per_adu) as f32,
            bias_adu: cfg.bias_adu as f32,
            full_scale: full_scale as f32,
        };
        let (qe, background) = (cfg.qe as f32, self.background_e as f32);
        let chunk = &mut *self.chunk;
        for (band, draws) in self.bands.iter().zip(self.draws.iter_mut()) {
            let pixels = &self.simulated[band.clone()];
            let indices = &self.frame_index[band.clone()];
            for (pixels, indices) in pixels.chunks(CHUNK).zip(indices.chunks(CHUNK)) {
                let n = pixels.len();
                for (m, &i) in chunk.mean_e.iter_mut().zip(pixels) {
                    *m = photons[i as usize] * qe + background;
                }
                if self.noise {
                    // Whole chunks of bits; a short last chunk leaves some unused.
                    draws.lanes().fill(&mut chunk.bits);
                    normals(&chunk.bits[..CHUNK], &mut chunk.z);
                    let bits = &chunk.bits[CHUNK..];
                    // SAFETY: u64s are at least as aligned as u32s and hold
                    // two each; any bits are a valid u32.
                    let words: &[u32] =
                        unsafe { std::slice::from_raw_parts(bits.as_ptr().cast(), 2 * bits.len()) };
                    vector_pass(&law, chunk, words, n);
                    for k in 0..n {
                        if chunk.rest[k] == 0 {
                            continue;
                        }
                        let m = chunk.mean_e[k] as f64;
                        let electrons = if chunk.rest[k] == 2 {
                            poisson_beyond_steps(
                                chunk.u[k] as f64,
                                m,
                                chunk.term[k] as f64,
                                chunk.cdf[k] as f64,
                            )
                        } else {
                            chunk.electrons[k] as u64
                        };
                        // The vector pass settled every count below 5 (rest 1
                        // is a count ≥ 5, rest 2 one beyond POISSON_STEPS).
                        debug_assert!(electrons >= 5);
                        let out_e = if cfg.excess_noise {
                            gamma_large(draws, electrons, cfg.em_gain)
                        } else {
                            electrons as f64 * cfg.em_gain
                        };
                        let read_e = law.read_out_e * chunk.z[CHUNK + k];
                        chunk.adu[k] = law.adu(out_e as f32 + read_e);
                    }
                } else {
                    for (a, &m) in chunk.adu.iter_mut().zip(&chunk.mean_e[..n]) {
                        *a = law.adu(m * law.gain);
                    }
                }
                for (&i, &adu) in indices.iter().zip(&chunk.adu) {
                    // Clamped to [0, full scale], so adding ½ and truncating
                    // rounds as f32::round does (without its libm call).
                    frame.pixels[i as usize] = (adu + 0.5) as u16;
                }
            }
        }
    }
}

/// From electrons out of the EM register to ADU before rounding.
struct Response {
    gain: f32,
    read_out_e: f32,
    excess_f2: f32,
    excess_noise: bool,
    adu_per_e: f32,
    bias_adu: f32,
    full_scale: f32,
}

impl Response {
    /// ADU of `out_e` output electrons, clamped to [0, full scale].
    #[inline(always)]
    fn adu(&self, out_e: f32) -> f32 {
        // max/min, not clamp: clamp's check of its bounds would stop the
        // loops that call this from vectorising.
        (self.bias_adu + out_e * self.adu_per_e)
            .max(0.0)
            .min(self.full_scale)
    }
}

kernels::simd! {
    /// Every pixel of a chunk (`n` of them) in one branch-free pass: the
    /// normal limit, the Poisson count by inversion of its CDF for
    /// [`POISSON_STEPS`] steps, Gamma(n, G) for n < 5 as −G·ln Π uᵢ, the
    /// output in ADU with read noise; `rest` marks what the scalar pass
    /// finishes.
    fn vector_pass(law: &Response, chunk: &mut Chunk, words: &[u32], n: usize) {
        const TWO_POW_M24: f32 = 1.0 / 16_777_216.0;
        const TWO_POW_M31: f32 = 1.0 / 2_147_483_648.0;
        let mean_e = &chunk.mean_e[..n];
        let (z_signal, z_read) = chunk.z.split_at(CHUNK);
        let (z_signal, z_read) = (&z_signal[..n], &z_read[..n]);
        let word = |j: usize| &words[j * CHUNK..j * CHUNK + n];
        let (w_poisson, w0, w1, w2, w3) = (word(0), word(1), word(2), word(3), word(4));
        let (adu, rest, electrons) = (
            &mut chunk.adu[..n],
            &mut chunk.rest[..n],
            &mut chunk.electrons[..n],
        );
        let (u, term, cdf_out) = (&mut chunk.u[..n], &mut chunk.term[..n], &mut chunk.cdf[..n]);
        // In (0, 1) from 24 bits, centred in its step; in (0, 1] from 31.
        let open = |w: u32| ((w >> 8) as i32 as f32 + 0.5) * TWO_POW_M24;
        let half_open = |w: u32| (((w >> 1) as i32 as f32 + 0.5) * TWO_POW_M31).min(1.0);
        for k in 0..n {
            let m = mean_e[k];
            let uk = open(w_poisson[k]);
            // The count: the smallest c with u < P(N ≤ c), by recurrence.
            let mut p = exp_nonpositive(-m);
            let mut cdf = p;
            let mut count = (uk >= cdf) as u32;
            for &reciprocal in &RECIPROCALS_F32[1..] {
                // Held above 1e-30: a subnormal product would cost a
                // hundred cycles (the CDF moves by less than 2e-29 for it).
                p = (p * (m * reciprocal)).max(1e-30);
                cdf += p;
                count += (uk >= cdf) as u32;
            }
            let resolved = uk < cdf;
            // Gamma(count, G) for count < 5: the first `count` factors.
            let factor = |w: u32, i: u32| if count > i { half_open(w) } else { 1.0 };
            let product = factor(w0[k], 0) * factor(w1[k], 1) * factor(w2[k], 2) * factor(w3[k], 3);
            let small = -law.gain * ln_unit(product);
            let counted = if law.excess_noise { small } else { count as i32 as f32 * law.gain };
            let normal = (law.gain * (m + (law.excess_f2 * m).sqrt() * z_signal[k])).max(0.0);
            let limit = m >= NORMAL_LIMIT_E as f32;
            let signal = if limit { normal } else { counted };
            adu[k] = law.adu(signal + law.read_out_e * z_read[k]);
            let large_gamma = law.excess_noise && count >= 5;
            rest[k] = if limit {
                0
            } else if !resolved {
                2
            } else {
                large_gamma as u32
            };
            electrons[k] = count;
            u[k] = uk;
            term[k] = p;
            cdf_out[k] = cdf;
        }
    }
}

/// 1/k in single precision for the vector pass's Poisson recurrence.
const RECIPROCALS_F32: [f32; POISSON_STEPS + 1] = {
    let mut r = [0.0; POISSON_STEPS + 1];
    let mut k = 1;
    while k <= POISSON_STEPS {
        r[k] = 1.0 / k as f32;
        k += 1;
    }
    r
};

/// Mean signal above which Poisson × EM register is drawn as its normal
/// limit: mean λG, variance F²λG² (skewness below 0.2).
const NORMAL_LIMIT_E: f64 = 30.0;

/// The Poisson deviate of mean `mean` by inversion of its CDF at `u`,
/// going on from the vector pass: u ≥ `cdf` = P(N ≤ POISSON_STEPS), whose
/// last term is `term`; the smallest k with u < P(N ≤ k).
fn poisson_beyond_steps(u: f64, mean: f64, mut term: f64, mut cdf: f64) -> u64 {
    let mut k = POISSON_STEPS;
    // The CDF reaches 1 − 1e-16 long before k = 200 for means below 30;
    // the bound only guards against rounding that leaves u above it.
    while u >= cdf && k < RECIPROCALS.len() - 1 {
        k += 1;
        term *= mean * RECIPROCALS[k];
        cdf += term;
    }
    k as u64
}

/// 1/k for the Poisson recurrence p_k = p_{k−1}·λ/k (a multiply instead of
/// a division in its loop).
const RECIPROCALS: [f64; 201] = {
    let mut r = [0.0; 201];
    let mut k = 1;
    while k < 201 {
        r[k] = 1.0 / k as f64;
        k += 1;
    }
    r
};

/// Output of the EM register for n ≥ 5 input electrons: Gamma(n, G) by
/// Marsaglia & Tsang (2000).
fn gamma_large(draws: &mut Draws, n: u64, gain: f64) -> f64 {
    let d = n as f64 - 1.0 / 3.0;
    let c = 1.0 / (9.0 * d).sqrt();
    loop {
        let x = draws.normal();
        let v = (1.0 + c * x).powi(3);
        if v <= 0.0 {
            continue;
        }
        let u = draws.uniform();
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

    /// Keck-II's 80 × 80 spot region.
    const ROI: Roi = Roi {
        side: 80,
        origin: (80, 80),
    };

    /// A camera simulating every ROI pixel, without read noise or
    /// background, `em_gain` and excess noise as given.
    fn bare_camera(em_gain: f64, excess_noise: bool) -> (Ocam2k, CameraConfig) {
        let cfg = CameraConfig {
            em_gain,
            excess_noise,
            read_noise_e: 0.0,
            cic_e_per_px: 0.0,
            dark_e_per_px_s: 0.0,
            ..CameraConfig::default()
        };
        (
            Ocam2k::new(&cfg, true, 1000.0, 3, ROI, vec![true; ROI.pixels()]),
            cfg,
        )
    }

    /// Input electrons as the camera reads them, every ROI pixel of `frames`
    /// frames lit to a mean of `mean_e` electrons (output in electrons
    /// referred to the EM register's input).
    fn exposures(cam: &mut Ocam2k, cfg: &CameraConfig, mean_e: f64, frames: usize) -> Vec<f64> {
        let photons = vec![(mean_e / cfg.qe) as f32; ROI.pixels()];
        let mut frame = CameraFrame::new_boxed();
        let mut out = Vec::with_capacity(frames * ROI.pixels());
        for _ in 0..frames {
            cam.expose(&photons, &mut frame);
            for y in 0..ROI.side {
                let row = (ROI.origin.1 + y) * FRAME_WIDTH + ROI.origin.0;
                for &adu in &frame.pixels[row..row + ROI.side] {
                    out.push((adu as f64 - cfg.bias_adu) * cfg.e_per_adu / cfg.em_gain);
                }
            }
        }
        out
    }

    /// Excess noise factor: Var(output) / (G² · mean) → 2 for Poisson input
    /// through a high-gain EM register (Basden et al. 2003), on the exact
    /// paths (Poisson inversion with a sum of exponentials or
    /// Marsaglia–Tsang) and the normal limit, through expose.
    #[test]
    fn em_register_has_excess_noise_factor_sqrt2() {
        let (mut cam, cfg) = bare_camera(600.0, true);
        for mean_in in [0.8, 5.0, 20.0, 100.0] {
            let e = exposures(&mut cam, &cfg, mean_in, 40);
            let n = e.len() as f64;
            let m = e.iter().sum::<f64>() / n;
            let var = e.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
            assert!((m / mean_in - 1.0).abs() < 0.01, "mean {mean_in}: {m}");
            let f2 = var / mean_in;
            assert!((f2 - 2.0).abs() < 0.06, "mean {mean_in}: F² = {f2}");
        }
    }

    /// Without excess noise each electron is exactly G/e_per_adu = 10 ADU,
    /// so the frames show the Poisson counts themselves: their histogram
    /// against the Poisson pmf by chi-square (the vector step n = 0 and the
    /// scalar inversion together), for means on both sides of e^−λ's use.
    #[test]
    fn counts_below_the_normal_limit_are_poisson() {
        let (mut cam, cfg) = bare_camera(280.0, false);
        for mean in [0.3, 3.0, 12.0, 25.0] {
            let e = exposures(&mut cam, &cfg, mean, 30);
            let n = e.len() as f64;
            let mut counts = vec![0f64; 80];
            for x in &e {
                assert!((x - x.round()).abs() < 1e-9, "not a whole electron: {x}");
                counts[(x.round() as usize).min(79)] += 1.0;
            }
            // Poisson pmf by recurrence; bins with < 5 expected pooled.
            let mut pmf = vec![(-mean).exp()];
            for k in 1..80 {
                pmf.push(pmf[k - 1] * mean / k as f64);
            }
            let (mut chi2, mut dof, mut pool_obs, mut pool_exp) = (0.0, 0usize, 0.0, 0.0);
            for (k, &p) in pmf.iter().enumerate() {
                pool_obs += counts[k];
                pool_exp += p * n;
                if pool_exp >= 5.0 || k == 79 {
                    chi2 += (pool_obs - pool_exp).powi(2) / pool_exp.max(1e-300);
                    dof += 1;
                    (pool_obs, pool_exp) = (0.0, 0.0);
                }
            }
            // chi-square's 99.9th percentile for bins − 1 degrees of
            // freedom (Wilson–Hilferty, z = 3.09).
            let k = (dof - 1) as f64;
            let bound = k * (1.0 - 2.0 / (9.0 * k) + 3.09 * (2.0 / (9.0 * k)).sqrt()).powi(3);
            assert!(
                chi2 < bound,
                "mean {mean}: chi-square {chi2:.1} over {dof} bins"
            );
        }
    }

    #[test]
    fn saturates_at_14_bits_and_holds_bias_outside_the_roi() {
        let cfg = CameraConfig::default();
        let mut cam = Ocam2k::new(&cfg, false, 1000.0, 1, ROI, vec![true; ROI.pixels()]);
        let mut photons = vec![0.0f32; ROI.pixels()];
        photons[0] = 1e7;
        let mut frame = CameraFrame::new_boxed();
        cam.expose(&photons, &mut frame);
        assert_eq!(
            frame.pixels[ROI.origin.1 * FRAME_WIDTH + ROI.origin.0],
            16383
        );
        assert_eq!(frame.pixels[0], 408);
    }
}
