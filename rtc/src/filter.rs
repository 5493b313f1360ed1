//! A trained predictive filter as the pipeline uses it (f32, row-major
//! M × nM, newest history block first), its metadata, its validation on
//! held-out frames, and training from a recorded POL sequence.

use crate::predictor::{normal_fast, solve, Regularisation, TrainingParams};
use faer::{Mat, Par};
use serde::{Deserialize, Serialize};

/// A recorded pseudo-open-loop sequence: frame k's M values at `data[k*M..(k+1)*M]`.
#[derive(Clone, Debug, Default)]
pub struct PolRecord {
    pub actuators: usize,
    /// Frame counter of the first frame.
    pub first_frame: u64,
    pub data: Vec<f32>,
}

impl PolRecord {
    pub fn new(actuators: usize, first_frame: u64, capacity_frames: usize) -> PolRecord {
        PolRecord {
            actuators,
            first_frame,
            data: Vec::with_capacity(actuators * capacity_frames),
        }
    }

    pub fn frames(&self) -> usize {
        self.data.len() / self.actuators.max(1)
    }

    pub fn push(&mut self, pol_nm: &[f32]) {
        debug_assert_eq!(pol_nm.len(), self.actuators);
        self.data.extend_from_slice(pol_nm);
    }

    fn frame(&self, k: usize) -> &[f32] {
        &self.data[k * self.actuators..(k + 1) * self.actuators]
    }
}

/// Prediction error on held-out frames, against the pure-delay baseline ŷ_k = x_k.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    pub frames: usize,
    /// RMS of y_k − F h_k over the held-out frames and actuators, nm.
    pub filter_rms_nm: f64,
    /// RMS of y_k − x_k (pure delay), nm.
    pub delay_rms_nm: f64,
    /// filter_rms / delay_rms: below 1 the filter beats the pure delay.
    pub score: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterMeta {
    pub id: u64,
    /// Seconds since the Unix epoch when the build finished.
    pub built_unix_s: f64,
    pub build_seconds: f64,
    pub actuators: usize,
    pub history: usize,
    pub training_frames: usize,
    pub horizon_frames: f64,
    pub alpha_relative: f64,
    /// α in nm² summed over the training frames (α_relative × mean diagonal of D Dᵀ).
    pub alpha: f64,
    pub regularisation: String,
    pub remove_mean: bool,
    /// (carry, gain) of the control law the filter was trained for, if any
    /// (see `predictor::LawCompensation`); validation then runs that recursion.
    #[serde(default)]
    pub law_compensation: Option<[f64; 2]>,
    /// Frame counters [first, last] of the frames the filter was trained on.
    pub trained_on: [u64; 2],
    pub validation: Validation,
}

pub struct Filter {
    pub meta: FilterMeta,
    /// M × nM, row-major: ŷ = F·h + bias.
    pub matrix: Vec<f32>,
    pub bias: Vec<f32>,
}

impl Filter {
    /// ŷ = F·h + b. `history` is nM long, newest frame first. Allocation-free.
    #[inline]
    pub fn predict(&self, history: &[f32], out: &mut [f32]) {
        kernels::matvec(&self.matrix, history, out);
        for (o, b) in out.iter_mut().zip(&self.bias) {
            *o += b;
        }
    }

    /// The part of the next frame's prediction that is known now:
    /// Σ_{j≥1} F_j x_{k+1−j} + b, from the history h_k (newest first) after
    /// frame k. With it, frame k+1 needs only F_0 x_{k+1} ([`Filter::predict_head`]).
    #[inline]
    pub fn predict_rest(&self, history: &[f32], out: &mut [f32]) {
        let m = self.meta.actuators;
        let n = self.meta.history;
        if n > 1 {
            kernels::matvec_columns(&self.matrix, n * m, m, &history[..(n - 1) * m], out);
        } else {
            out.fill(0.0);
        }
        for (o, b) in out.iter_mut().zip(&self.bias) {
            *o += b;
        }
    }

    /// ŷ_k = F_0 x_k + rest, with `rest` from [`Filter::predict_rest`] of the frame before.
    #[inline]
    pub fn predict_head(&self, newest: &[f32], rest: &[f32], out: &mut [f32]) {
        let m = self.meta.actuators;
        kernels::matvec_columns(&self.matrix, self.meta.history * m, 0, newest, out);
        for (o, r) in out.iter_mut().zip(rest) {
            *o += r;
        }
    }

    /// Persistence ŷ_k = x_k (F0 = [I 0 … 0]), for tests and as a safe start.
    pub fn persistence(actuators: usize, history: usize) -> Filter {
        let mn = actuators * history;
        let mut matrix = vec![0.0f32; actuators * mn];
        for i in 0..actuators {
            matrix[i * mn + i] = 1.0;
        }
        Filter {
            meta: FilterMeta {
                id: 0,
                built_unix_s: 0.0,
                build_seconds: 0.0,
                actuators,
                history,
                training_frames: 0,
                horizon_frames: 0.0,
                alpha_relative: f64::INFINITY,
                alpha: f64::INFINITY,
                regularisation: "persistence".into(),
                remove_mean: false,
                law_compensation: None,
                trained_on: [0, 0],
                validation: Validation {
                    frames: 0,
                    filter_rms_nm: f64::NAN,
                    delay_rms_nm: f64::NAN,
                    score: 1.0,
                },
            },
            matrix,
            bias: vec![0.0; actuators],
        }
    }

    /// Prediction error on frames [from, to) of a record (needs history before
    /// and horizon after), against the pure delay ŷ_k = x_k. A filter trained
    /// for the control law is judged by what that law puts on the mirror,
    /// c_k = carry·c_{k−1} + gain·ŷ_k, against x_{k+τ}.
    pub fn validate(&self, record: &PolRecord, from: usize, to: usize, horizon: f64) -> Validation {
        let (m, n) = (self.meta.actuators, self.meta.history);
        let t = horizon.floor() as usize;
        let phi = (horizon - t as f64) as f32;
        let mut h = vec![0.0f32; m * n];
        let mut y_hat = vec![0.0f32; m];
        let (mut e_f, mut e_d, mut count) = (0.0f64, 0.0f64, 0usize);
        let law = self.meta.law_compensation;
        let mut effective: Vec<f32> = Vec::new();
        let start = from.max(n - 1);
        let end = to.min(record.frames().saturating_sub(t + usize::from(phi > 0.0)));
        for k in start..end {
            for j in 0..n {
                h[j * m..(j + 1) * m].copy_from_slice(record.frame(k - j));
            }
            self.predict(&h, &mut y_hat);
            if let Some([carry, gain]) = law {
                if effective.is_empty() {
                    effective = h[..m].to_vec();
                }
                for (e, y) in effective.iter_mut().zip(y_hat.iter_mut()) {
                    *e = carry as f32 * *e + gain as f32 * *y;
                    *y = *e;
                }
            }
            let (a, b) = (
                record.frame(k + t),
                if phi > 0.0 {
                    record.frame(k + t + 1)
                } else {
                    record.frame(k + t)
                },
            );
            for i in 0..m {
                let y = (1.0 - phi) * a[i] + phi * b[i];
                e_f += ((y - y_hat[i]) as f64).powi(2);
                e_d += ((y - h[i]) as f64).powi(2);
            }
            count += m;
        }
        let filter_rms_nm = (e_f / count.max(1) as f64).sqrt();
        let delay_rms_nm = (e_d / count.max(1) as f64).sqrt();
        Validation {
            frames: end.saturating_sub(start),
            filter_rms_nm,
            delay_rms_nm,
            score: filter_rms_nm / delay_rms_nm,
        }
    }
}

/// Train on all but the last `validation_frames` of `record`, validate on those.
/// A filter that is not finite or does not beat the pure delay is an error:
/// the caller keeps the filter it has.
pub fn train(
    record: &PolRecord,
    p: &TrainingParams,
    validation_frames: usize,
    id: u64,
) -> Result<Filter, String> {
    train_with(record, p, validation_frames, id, Par::rayon(0))
}

/// [`train`] with the given parallelism (the service trains on one thread,
/// at low priority, beside the hard-real-time loop).
pub fn train_with(
    record: &PolRecord,
    p: &TrainingParams,
    validation_frames: usize,
    id: u64,
    par: Par,
) -> Result<Filter, String> {
    let t0 = std::time::Instant::now();
    let m = record.actuators;
    let total = record.frames();
    let train_frames = total
        .checked_sub(validation_frames)
        .filter(|&f| f > p.history + p.lookahead() + 1)
        .ok_or_else(|| format!("{total} POL frames are too few to train with n = {} and {validation_frames} held out", p.history))?;
    let mut x = Mat::<f64>::from_fn(m, train_frames, |r, c| record.data[c * m + r] as f64);
    let mut mean = vec![0.0f64; m];
    if p.remove_mean {
        for c in 0..train_frames {
            for (r, mu) in mean.iter_mut().enumerate() {
                *mu += x[(r, c)] / train_frames as f64;
            }
        }
        for c in 0..train_frames {
            for (r, mu) in mean.iter().enumerate() {
                x[(r, c)] -= mu;
            }
        }
    }
    let window = p
        .full_window(train_frames)
        .ok_or("no complete training sample")?;
    let normal = normal_fast(x.as_ref(), p, window, par);
    let (f, alpha) = solve(&normal, p)?;
    let mn = m * p.history;
    let matrix: Vec<f32> = (0..m)
        .flat_map(|r| (0..mn).map(move |c| (r, c)))
        .map(|(r, c)| f[(r, c)] as f32)
        .collect();
    if matrix.iter().any(|v| !v.is_finite()) {
        return Err("the trained filter is not finite: raise the regularisation α".into());
    }
    // ŷ = F(h − 1⊗μ) + μ = F h + (μ − F(1⊗μ)).
    let bias: Vec<f32> = (0..m)
        .map(|r| (mean[r] - (0..mn).map(|c| f[(r, c)] * mean[c % m]).sum::<f64>()) as f32)
        .collect();
    let mut filter = Filter {
        meta: FilterMeta {
            id,
            built_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            build_seconds: 0.0,
            actuators: m,
            history: p.history,
            training_frames: window.count,
            horizon_frames: p.horizon,
            alpha_relative: p.alpha_relative,
            alpha,
            regularisation: match p.regularisation {
                Regularisation::Persistence => "persistence".into(),
                Regularisation::Zero => "zero".into(),
            },
            remove_mean: p.remove_mean,
            law_compensation: p.law.map(|l| [l.carry, l.gain]),
            trained_on: [
                record.first_frame,
                record.first_frame + train_frames as u64 - 1,
            ],
            validation: Validation {
                frames: 0,
                filter_rms_nm: f64::NAN,
                delay_rms_nm: f64::NAN,
                score: f64::NAN,
            },
        },
        matrix,
        bias,
    };
    // Held-out frames: history may reach back into the training frames, targets may not.
    filter.meta.validation = filter.validate(record, train_frames, total, p.horizon);
    filter.meta.build_seconds = t0.elapsed().as_secs_f64();
    let v = filter.meta.validation;
    if validation_frames > 0 && !(v.score.is_finite() && v.score < p.max_score) {
        return Err(format!(
            "filter rejected: on {} held-out frames it predicts with {:.2} nm RMS error against {:.2} nm for the pure delay (score {:.3}, accepted below predictor.max_validation_score = {})",
            v.frames, v.filter_rms_nm, v.delay_rms_nm, v.score, p.max_score
        ));
    }
    Ok(filter)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::predictor::LawCompensation;

    /// Splitting the prediction across frames (rest after frame k, head
    /// when frame k+1 arrives) gives the whole product, for n = 1 and n > 1.
    #[test]
    fn split_prediction_equals_the_whole_product() {
        for n in [1usize, 3] {
            let m = 5;
            let mut f = Filter::persistence(m, n);
            for (i, v) in f.matrix.iter_mut().enumerate() {
                *v = ((i * 7919) % 13) as f32 * 0.1 - 0.6;
            }
            for (i, b) in f.bias.iter_mut().enumerate() {
                *b = i as f32 * 0.25;
            }
            let frames: Vec<Vec<f32>> = (0..n + 1)
                .map(|k| (0..m).map(|a| ((k * m + a) as f32 * 0.37).sin()).collect())
                .collect();
            // h_k: frames n−1 … 0 newest first; h_{k+1}: frame n then n−1 … 1.
            let h_k: Vec<f32> = (0..n).rev().flat_map(|k| frames[k].clone()).collect();
            let h_next: Vec<f32> = (1..=n).rev().flat_map(|k| frames[k].clone()).collect();
            let mut whole = vec![0.0; m];
            f.predict(&h_next, &mut whole);
            let (mut rest, mut split) = (vec![0.0; m], vec![0.0; m]);
            f.predict_rest(&h_k, &mut rest);
            f.predict_head(&frames[n], &rest, &mut split);
            for a in 0..m {
                let direct: f64 = (0..n * m)
                    .map(|c| f.matrix[a * n * m + c] as f64 * h_next[c] as f64)
                    .sum::<f64>()
                    + f.bias[a] as f64;
                assert!((split[a] as f64 - direct).abs() < 1e-5, "n = {n}");
                assert!((split[a] - whole[a]).abs() < 1e-5, "n = {n}");
            }
        }
    }

    /// Noise-free rotations x_k = A x_{k−1}: trained for the control law, the
    /// recursion c_k = carry·c_{k−1} + gain·ŷ_k puts x_{k+2} on the mirror
    /// exactly, where the plain filter through the same law lags behind.
    #[test]
    fn control_law_compensation_puts_the_target_on_the_mirror() {
        let m = 4;
        let (w1, w2) = (0.05f64, 0.11f64);
        let mut record = PolRecord::new(m, 0, 6000);
        for k in 0..6000 {
            let (t1, t2) = (w1 * k as f64, w2 * k as f64);
            record.push(&[
                t1.cos() as f32,
                t1.sin() as f32,
                t2.cos() as f32,
                t2.sin() as f32,
            ]);
        }
        let law = LawCompensation::for_law(0.5, 0.99, 1.0);
        let base = TrainingParams {
            history: 1,
            horizon: 2.0,
            alpha_relative: 1e-9,
            regularisation: Regularisation::Zero,
            remove_mean: false,
            law: Some(law),
            max_score: 1.0,
        };
        let compensated = train(&record, &base, 1000, 1).unwrap();
        assert!(
            compensated.meta.validation.score < 0.01,
            "{:?}",
            compensated.meta.validation
        );
        // The same law applied to a filter trained for x_{k+2} itself.
        let mut plain = train(&record, &TrainingParams { law: None, ..base }, 1000, 2).unwrap();
        plain.meta.law_compensation = Some([law.carry, law.gain]);
        let through_law = plain.validate(&record, 5000, 6000, 2.0);
        assert!(
            through_law.score > 10.0 * compensated.meta.validation.score,
            "{through_law:?}"
        );
    }
}
