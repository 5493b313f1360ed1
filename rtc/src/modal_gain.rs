//! The optimised modal-gain integrator: the classical controller at its
//! best, the baseline a predictor must beat. Each mode of the POL gets the
//! integrator gain that minimises its own residual, as Gendron & Léna
//! (1994, A&A 291, 337) optimise modal gains from the open-loop modal
//! spectra and the noise:
//!
//! ```text
//! c_k = leak·c_{k−1} + G·r_k,   G = B·diag(g_i)·Bᵀ
//! ```
//!
//! B (M × M, orthonormal) holds the POL's empirical orthogonal functions
//! ([`crate::modal::ModalBasis`]), so the loop, linear and diagonal in any
//! orthonormal basis, runs each mode on its own. Gendron & Léna minimise
//! ∫|E(f, g)|²·Φ_turb(f) + |H_n(f, g)|²·Φ_noise(f) df per mode; this does
//! the same in the time domain: each mode's recorded POL (turbulence plus
//! the measurement's noise) is replayed through the law at a trial gain, and
//! the residual it would measure is the turbulence's rejected part plus the
//! noise the loop feeds back plus the noise itself, a constant (the noise
//! at frame k is independent of the command then on the mirror, which the
//! latency makes strictly causal). The gain of least replayed residual is
//! the gain of least true residual. Each trial gain costs one pass over the
//! mode's series: no spectra, no windows, and the law's leak and fractional
//! latency exactly as the loop runs them.
//!
//! Test (closed form): a random walk of step variance q under white noise
//! of variance r, one frame of latency, no leak, has the optimal gain
//! g* = (−q + √(q² + 4qr)) / 2r (the steady-state Kalman gain); the
//! optimiser finds it for two such modes at once.

use crate::filter::PolRecord;
use crate::law::ControlLaw;
use crate::modal::ModalBasis;
use faer::{Mat, Par};
use serde::{Deserialize, Serialize};

/// The trial gains' spacing before the refinement.
const GRID_STEP: f64 = 0.02;

/// RMS residual the integrator of gain `gain` (the law's leak and latency,
/// m = 0) would measure on the open-loop series `x`, over the frames from
/// `skip` on (the first `skip` let it settle from a flat mirror). An
/// unstable gain gives infinity.
pub fn replay_rms(x: &[f64], law: &ControlLaw, gain: f64, skip: usize) -> f64 {
    let latency = law.latency();
    let ring = latency.iter().map(|l| l.0).max().unwrap_or(1) + 1;
    let mut c = vec![0.0f64; ring];
    let leak = law.leak;
    let (mut sum, mut count) = (0.0f64, 0usize);
    for (k, &xk) in x.iter().enumerate() {
        let at = |d: usize| {
            if k >= d {
                c[(k + ring - d) % ring]
            } else {
                0.0
            }
        };
        let on_mirror: f64 = latency.iter().map(|&(d, w)| w * at(d)).sum();
        let r = xk - on_mirror;
        let next = leak * at(1) + gain * r;
        c[k % ring] = next;
        if k >= skip {
            sum += r * r;
            count += 1;
        }
        if !next.is_finite() {
            return f64::INFINITY;
        }
    }
    if count == 0 {
        return f64::NAN;
    }
    (sum / count as f64).sqrt()
}

/// The gain in (0, `max_gain`] of least replayed residual on `x`, and that
/// residual: a grid of `GRID_STEP` (0.02), then a golden-section search in the
/// grid cells either side of its best point.
pub fn best_gain(x: &[f64], law: &ControlLaw, max_gain: f64, skip: usize) -> (f64, f64) {
    let f = |g: f64| replay_rms(x, law, g, skip);
    let steps = ((max_gain / GRID_STEP).floor() as usize).max(1);
    let grid: Vec<f64> = (1..=steps)
        .map(|i| (i as f64 * GRID_STEP).min(max_gain))
        .collect();
    let (mut best_g, mut best) = (grid[0], f(grid[0]));
    for &g in &grid[1..] {
        let v = f(g);
        if v < best {
            (best_g, best) = (g, v);
        }
    }
    let (mut a, mut b) = (
        (best_g - GRID_STEP).max(GRID_STEP * 0.05),
        (best_g + GRID_STEP).min(max_gain),
    );
    let phi = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (b - phi * (b - a), a + phi * (b - a));
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..24 {
        if f1 < f2 {
            b = x2;
            (x2, f2) = (x1, f1);
            x1 = b - phi * (b - a);
            f1 = f(x1);
        } else {
            a = x1;
            (x1, f1) = (x2, f2);
            x2 = a + phi * (b - a);
            f2 = f(x2);
        }
    }
    let (g, v) = if f1 < f2 { (x1, f1) } else { (x2, f2) };
    if v < best {
        (g, v)
    } else {
        (best_g, best)
    }
}

/// How the modal gains did on held-out POL, against the scalar integrator
/// of the same law.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModalValidation {
    pub frames: usize,
    /// RMS residual (nm, per actuator) the modal gains would measure.
    pub modal_rms_nm: f64,
    /// The same for the scalar integrator (the law's gain on every mode).
    pub integrator_rms_nm: f64,
}

/// An optimised modal-gain integrator.
#[derive(Clone, Debug)]
pub struct ModalGains {
    /// M × M, orthonormal columns, by decreasing POL variance.
    pub modes: Mat<f64>,
    /// The gain of each mode.
    pub gains: Vec<f64>,
    /// The variance of each mode in the training POL, nm².
    pub variance: Vec<f64>,
    /// The law whose leak and latency the gains were chosen for; its gain
    /// is the scalar integrator they were validated against.
    pub law: ControlLaw,
    pub validation: ModalValidation,
}

impl ModalGains {
    /// Choose a gain in (0, `max_gain`] for each mode of `basis` (M × K, its
    /// columns orthonormalised here: the loop's controlled modes, as
    /// Gendron & Léna use the system's modes; None: the EOFs of the
    /// training POL) on `record`'s frames before the last
    /// `validation_frames`, and replay both the modal gains and `law`'s
    /// scalar gain on those last frames. The span outside the modes keeps
    /// the law's gain, and so does a mode with no variance.
    pub fn optimise(
        record: &PolRecord,
        law: &ControlLaw,
        max_gain: f64,
        validation_frames: usize,
        basis: Option<faer::MatRef<'_, f64>>,
        par: Par,
    ) -> Result<ModalGains, String> {
        let (m, t) = (record.actuators, record.frames());
        if validation_frames >= t || t - validation_frames < 1000 {
            return Err(format!(
                "{t} POL frames: modal gains need 1000 to choose from and {validation_frames} to validate on"
            ));
        }
        if !(max_gain > 0.0 && max_gain.is_finite()) {
            return Err(format!(
                "the largest modal gain must be positive, not {max_gain}"
            ));
        }
        let train = t - validation_frames;
        let all = Mat::<f64>::from_fn(m, t, |i, k| record.data[k * m + i] as f64);
        let modes = match basis {
            Some(b) => {
                if b.nrows() != m || b.ncols() == 0 || b.ncols() > m {
                    return Err(format!(
                        "a modal basis of {} × {} for a POL of {m} actuators",
                        b.nrows(),
                        b.ncols()
                    ));
                }
                b.qr().compute_thin_Q()
            }
            None => ModalBasis::leading(all.subcols(0, train), m, par)?.modes,
        };
        let k_modes = modes.ncols();
        let y = {
            let mut y = Mat::<f64>::zeros(k_modes, t);
            faer::linalg::matmul::matmul(
                y.as_mut(),
                faer::Accum::Replace,
                modes.transpose(),
                all.as_ref(),
                1.0,
                par,
            );
            y
        };
        let variance: Vec<f64> = (0..k_modes)
            .map(|j| (0..train).map(|k| y[(j, k)].powi(2)).sum::<f64>() / train as f64)
            .collect();
        let total: f64 = variance.iter().sum();
        let skip = settle_frames(train);
        let floor = 1e-9 * total.max(f64::MIN_POSITIVE);
        let mode_series = |j: usize, from: usize, to: usize| -> Vec<f64> {
            (from..to).map(|k| y[(j, k)]).collect()
        };
        let gains: Vec<f64> = (0..k_modes)
            .map(|j| {
                if variance[j] <= floor {
                    law.gain
                } else {
                    best_gain(&mode_series(j, 0, train), law, max_gain, skip).0
                }
            })
            .collect();
        // Validation: each mode settles on the training frames' end, then is
        // judged on the held-out ones. Outside the modes both controllers
        // run the law's gain: that share is the actuators' scalar replay
        // less the modes'.
        let lead = skip.min(train);
        let (mut modal, mut scalar_in_modes) = (0.0, 0.0);
        for (j, &g) in gains.iter().enumerate() {
            let s = mode_series(j, train - lead, t);
            modal += replay_rms(&s, law, g, lead).powi(2);
            scalar_in_modes += replay_rms(&s, law, law.gain, lead).powi(2);
        }
        let scalar: f64 = (0..m)
            .map(|i| {
                let s: Vec<f64> = (train - lead..t).map(|k| all[(i, k)]).collect();
                replay_rms(&s, law, law.gain, lead).powi(2)
            })
            .sum();
        let outside = (scalar - scalar_in_modes).max(0.0);
        Ok(ModalGains {
            modes,
            gains,
            variance,
            law: *law,
            validation: ModalValidation {
                frames: validation_frames,
                modal_rms_nm: ((modal + outside) / m as f64).sqrt(),
                integrator_rms_nm: (scalar / m as f64).sqrt(),
            },
        })
    }

    /// Whether the modal gains did better than the scalar gain on the
    /// held-out frames: the rule they go into service by.
    pub fn validated(&self) -> bool {
        self.validation.modal_rms_nm < self.validation.integrator_rms_nm
    }

    /// G = g·I + B·diag(g_i − g)·Bᵀ (M × M; g the law's gain): B·diag(g_i)·Bᵀ
    /// in the modes, the law's gain outside them.
    pub fn matrix(&self) -> Mat<f64> {
        let b = &self.modes;
        let g = self.law.gain;
        let scaled =
            Mat::<f64>::from_fn(b.nrows(), b.ncols(), |i, j| b[(i, j)] * (self.gains[j] - g));
        let mut out = &scaled * b.transpose();
        for i in 0..b.nrows() {
            out[(i, i)] += g;
        }
        out
    }

    /// The integrator's one matrix K = G·R (M × 2N, row-major f32) for the
    /// reconstructor R (M × 2N, row-major): what
    /// [`crate::Pipeline::set_modal_gains`] takes.
    pub fn integrator_reconstructor(&self, reconstructor: &[f32]) -> Vec<f32> {
        let m = self.modes.nrows();
        let cols = reconstructor.len() / m;
        let r = Mat::<f64>::from_fn(m, cols, |i, j| reconstructor[i * cols + j] as f64);
        let k = self.matrix() * r;
        (0..m * cols)
            .map(|e| k[(e / cols, e % cols)] as f32)
            .collect()
    }

    /// The gains of the modes holding most of the POL's variance, for logs
    /// and reports: "modal gains 0.12–0.71 (leading 10: 0.70 … 0.55, median 0.42)".
    pub fn describe(&self) -> String {
        let live: Vec<f64> = self
            .gains
            .iter()
            .zip(&self.variance)
            .filter(|(_, v)| **v > 1e-9 * self.variance[0].max(f64::MIN_POSITIVE))
            .map(|(g, _)| *g)
            .collect();
        let mut sorted = live.clone();
        sorted.sort_by(f64::total_cmp);
        let (lo, hi) = (
            sorted.first().copied().unwrap_or(f64::NAN),
            sorted.last().copied().unwrap_or(f64::NAN),
        );
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
        format!(
            "modal gains {lo:.2}–{hi:.2} over {} modes (median {median:.2}; the 3 leading {}), validated {:.1} nm against the scalar g = {}'s {:.1} nm",
            live.len(),
            live.iter()
                .take(3)
                .map(|g| format!("{g:.2}"))
                .collect::<Vec<_>>()
                .join(", "),
            self.validation.modal_rms_nm,
            self.law.gain,
            self.validation.integrator_rms_nm
        )
    }
}

/// Frames a replay discards while a low gain settles from a flat mirror.
fn settle_frames(frames: usize) -> usize {
    (frames / 10).clamp(100, 1000)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;

    fn law(latency_frames: f64) -> ControlLaw {
        ControlLaw {
            gain: 0.5,
            leak: 1.0,
            mix: 0.0,
            latency_frames,
            tip_tilt: Default::default(),
        }
    }

    /// A random walk of step variance q plus white noise of variance r.
    fn walk(rng: &mut rand::rngs::StdRng, frames: usize, q: f64, r: f64) -> Vec<f64> {
        let mut x = 0.0;
        (0..frames)
            .map(|_| {
                x += q.sqrt() * rng.sample::<f64, _>(StandardNormal);
                x + r.sqrt() * rng.sample::<f64, _>(StandardNormal)
            })
            .collect()
    }

    /// g* for a random walk (q) under white noise (r), one frame of latency:
    /// the residual e_{k+1} = (1 − g)e_k − g·n_k + w_{k+1} has variance
    /// (q + g²r) / (1 − (1 − g)²), least where g²r + gq − q = 0.
    fn closed_form(q: f64, r: f64) -> f64 {
        (-q + (q * q + 4.0 * q * r).sqrt()) / (2.0 * r)
    }

    #[test]
    fn the_replayed_residual_matches_the_closed_form_variance() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let (q, r, g) = (1.0, 1.0, 0.4);
        let x = walk(&mut rng, 400_000, q, r);
        let measured = replay_rms(&x, &law(1.0), g, 1000).powi(2);
        // Measured residual = true residual + the noise itself.
        let expected = (q + g * g * r) / (1.0 - (1.0 - g).powi(2)) + r;
        assert!(
            (measured / expected - 1.0).abs() < 0.02,
            "{measured} against {expected}"
        );
    }

    #[test]
    fn two_modes_get_their_closed_form_optimal_gains() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let frames = 300_000;
        // Mode 1 strong (q = r): g* = 0.618; mode 2 faint (q = r/10): g* = 0.270.
        let cases = [(4.0, 4.0), (0.4, 4.0)];
        let series: Vec<Vec<f64>> = cases
            .iter()
            .map(|&(q, r)| walk(&mut rng, frames, q, r))
            .collect();
        for (s, &(q, r)) in series.iter().zip(&cases) {
            let (g, _) = best_gain(s, &law(1.0), 1.0, 1000);
            let want = closed_form(q, r);
            println!("q/r = {}: g = {g:.3}, closed form {want:.3}", q / r);
            assert!((g - want).abs() < 0.03, "g = {g}, closed form {want}");
        }
        // The same two modes mixed onto two actuators by a 30° rotation:
        // the EOFs undo the rotation and each mode gets its own gain.
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let mut record = PolRecord::new(2, 0, frames);
        for (&a, &b) in series[0].iter().zip(&series[1]) {
            record.push(&[(c * a - s * b) as f32, (s * a + c * b) as f32]);
        }
        let mg = ModalGains::optimise(&record, &law(1.0), 1.0, 50_000, None, Par::Seq).unwrap();
        println!("{}", mg.describe());
        // The random walks' variance grows with the window, so the leading
        // EOF is the strong mode.
        assert!(
            (mg.gains[0] - closed_form(4.0, 4.0)).abs() < 0.04,
            "{:?}",
            mg.gains
        );
        assert!(
            (mg.gains[1] - closed_form(0.4, 4.0)).abs() < 0.04,
            "{:?}",
            mg.gains
        );
        assert!(
            mg.validation.modal_rms_nm < mg.validation.integrator_rms_nm,
            "{:?}",
            mg.validation
        );
        // The leading EOF lies near the strong mode's direction (c, s)
        // (two random walks correlate by chance over a finite window).
        let b = &mg.modes;
        let cos = (b[(0, 0)] * c + b[(1, 0)] * s).abs();
        assert!(cos > 10f64.to_radians().cos(), "leading EOF {:?}", b.col(0));
        // G = B·diag(g)·Bᵀ (a full basis), summed the slow way.
        let g = mg.matrix();
        for i in 0..2 {
            for j in 0..2 {
                let want: f64 = (0..2).map(|k| b[(i, k)] * mg.gains[k] * b[(j, k)]).sum();
                assert!((g[(i, j)] - want).abs() < 1e-12, "G = {g:?}");
            }
        }
    }

    #[test]
    fn an_unstable_gain_replays_as_infinite() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let x = walk(&mut rng, 20_000, 1.0, 1.0);
        // Two frames of latency, no leak: unstable above g = 1.
        assert_eq!(replay_rms(&x, &law(2.0), 1.5, 100), f64::INFINITY);
        assert!(replay_rms(&x, &law(2.0), 0.5, 100).is_finite());
    }
}
