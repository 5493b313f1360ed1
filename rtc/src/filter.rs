//! A trained predictive filter as the pipeline uses it (f32, row-major
//! M × nM, newest history block first), its metadata, its validation on
//! held-out frames, and training from a recorded POL sequence.

use crate::factored::Factored;
use crate::law::{ControlLaw, LawChoice, LawSearch};
use crate::predictor::{
    normal_fast, normal_law, solve, sum_over_pieces, Normal, Regularisation, TrainingParams,
    HISTORY_CHOICES,
};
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

    /// Frame counter of the last frame (of the first, when empty).
    pub fn last_frame(&self) -> u64 {
        self.first_frame + self.frames().saturating_sub(1) as u64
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
    /// (NaN, written as JSON null, where nothing was held out.)
    #[serde(deserialize_with = "nan_from_null")]
    pub filter_rms_nm: f64,
    /// RMS of y_k − x_k (pure delay), nm.
    #[serde(deserialize_with = "nan_from_null")]
    pub delay_rms_nm: f64,
    /// filter_rms / delay_rms: below 1 the filter beats the pure delay.
    #[serde(deserialize_with = "nan_from_null")]
    pub score: f64,
    /// For a filter trained for a control law, whose errors above are the
    /// residuals that law would measure: the residual of the integrator
    /// (m = 0, same g and leak) on the same frames, for comparison.
    #[serde(default)]
    pub integrator_rms_nm: Option<f64>,
}

/// serde_json writes NaN as null: read null back as NaN, so metadata with
/// a figure that does not apply (a persistence filter's α, an unvalidated
/// score) stays readable.
fn nan_from_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

impl Validation {
    /// One line for logs: the score and what it compares, and for a filter
    /// trained for the control law, the integrator's residual beside it.
    pub fn describe(&self) -> String {
        match self.integrator_rms_nm {
            Some(i) => format!(
                "score {:.3}: in the loop {:.2} nm RMS residual against {:.2} nm with the pure delay; the integrator {}",
                self.score,
                self.filter_rms_nm,
                self.delay_rms_nm,
                if i.is_finite() {
                    format!("{i:.2} nm ({:+.1}%)", 100.0 * (self.filter_rms_nm / i - 1.0))
                } else {
                    "diverges at this gain".into()
                }
            ),
            None => format!(
                "score {:.3}: {:.2} nm RMS prediction error against {:.2} nm for the pure delay",
                self.score, self.filter_rms_nm, self.delay_rms_nm
            ),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterMeta {
    pub id: u64,
    /// Seconds since the Unix epoch when the build finished.
    #[serde(deserialize_with = "nan_from_null")]
    pub built_unix_s: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub build_seconds: f64,
    pub actuators: usize,
    pub history: usize,
    pub training_frames: usize,
    #[serde(deserialize_with = "nan_from_null")]
    pub horizon_frames: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub alpha_relative: f64,
    /// α in nm² summed over the training frames (α_relative × mean diagonal of D Dᵀ).
    #[serde(deserialize_with = "nan_from_null")]
    pub alpha: f64,
    /// Where the build chose α (predictor.choose_alpha): each relative α
    /// that solved and its held-out validation score; empty for an α given.
    #[serde(default)]
    pub alpha_curve: Vec<(f64, f64)>,
    /// Where the build chose n (predictor.choose_history): each n tried at
    /// the chosen α and its held-out validation score; empty for an n given.
    #[serde(default)]
    pub history_curve: Vec<(usize, f64)>,
    /// Where the build chose the predictor's g and m (predictor.choose_law,
    /// [`Filter::choose_law`]): the pipeline then runs the predictor at them.
    #[serde(default)]
    pub law_choice: Option<LawChoice>,
    pub regularisation: Regularisation,
    pub remove_mean: bool,
    /// The control law the filter was trained for, if any (closed-loop
    /// training, `predictor::ControlLaw`): validation then runs that loop.
    #[serde(default)]
    pub law: Option<ControlLaw>,
    /// The outputs were projected onto the modes the sensor sees ([`Filter::restrict_outputs`]).
    #[serde(default)]
    pub outputs_restricted: bool,
    /// Frame counters [first, last] of the frames the filter was trained on.
    pub trained_on: [u64; 2],
    /// Contiguous stretches of POL the training samples came from (gaps in
    /// the stream drop only the samples that cross them); 1 without gaps.
    #[serde(default = "one")]
    pub training_segments: usize,
    pub validation: Validation,
    /// Trained in the POL's this many leading modes (0: the actuators' space).
    #[serde(default)]
    pub modes: usize,
    /// With `modes`: modes per block predicted from their own history (0: all together).
    #[serde(default)]
    pub block_modes: usize,
}

fn one() -> usize {
    1
}

impl FilterMeta {
    /// How α came, in words (protocol::render::alpha_choice).
    pub fn alpha_choice(&self) -> String {
        protocol::render::alpha_choice(self.alpha_relative, &self.alpha_curve)
    }

    /// How n came, in words (protocol::render::history_choice).
    pub fn history_choice(&self) -> String {
        protocol::render::history_choice(self.history, &self.history_curve)
    }

    /// Whether the filter is right for the loop running `law`: one trained
    /// for x_{k+τ} fits any law; one trained in closed loop only the loop it
    /// was trained (and validated) for.
    pub fn fits(&self, law: &ControlLaw) -> bool {
        self.law.is_none_or(|trained| trained.same_loop(law))
    }
}

#[derive(Clone)]
pub struct Filter {
    pub meta: FilterMeta,
    /// M × nM, row-major: ŷ = F·h + bias.
    pub matrix: Vec<f32>,
    pub bias: Vec<f32>,
    /// F₀·R (M × 2N, row-major) for the reconstructor R of the loop it
    /// serves, computed off the real-time thread by
    /// [`Filter::attach_reconstructor`]: with it the pipeline puts one matrix
    /// on the critical path. Empty until attached (the pipeline then runs
    /// the two products r = R·s and F₀·x).
    pub head_reconstructor: Vec<f32>,
    /// For a filter trained in modes: its real-time form, the factors of
    /// `matrix` applied one after another ([`crate::factored`]), which the
    /// pipeline's per-frame methods use in its place. `matrix` stays the
    /// filter (validation, F₀R, files).
    pub factored: Option<Factored>,
}

impl Filter {
    /// Compute F₀·R for the loop's reconstructor R (M × `slopes`, row-major),
    /// in f64 and stored f32 (75 MFLOP at Keck size: never on the real-time thread).
    pub fn attach_reconstructor(&mut self, reconstructor: &[f32]) {
        let m = self.meta.actuators;
        let slopes = reconstructor.len() / m.max(1);
        assert_eq!(reconstructor.len(), m * slopes, "R must be M × 2N");
        let mn = m * self.meta.history;
        let f0 = Mat::<f64>::from_fn(m, m, |r, c| self.matrix[r * mn + c] as f64);
        let r = Mat::<f64>::from_fn(m, slopes, |i, j| reconstructor[i * slopes + j] as f64);
        let product = f0 * r;
        self.head_reconstructor = (0..m * slopes)
            .map(|i| product[(i / slopes, i % slopes)] as f32)
            .collect();
    }

    /// Whether [`Filter::attach_reconstructor`] ran for a reconstructor of `len` values.
    pub fn has_head_reconstructor(&self, len: usize) -> bool {
        self.head_reconstructor.len() == len && len > 0
    }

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
    /// The real-time form reads its own history of the same frames
    /// ([`Filter::push_history`]). Allocation-free.
    #[inline]
    pub fn predict_rest(&mut self, history: &[f32], out: &mut [f32]) {
        if let Some(f) = &mut self.factored {
            return f.rest(&self.bias, out);
        }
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
    pub fn predict_head(&mut self, newest: &[f32], rest: &[f32], out: &mut [f32]) {
        self.lag0(newest, out);
        for (o, r) in out.iter_mut().zip(rest) {
            *o += r;
        }
    }

    /// F₀·v, the newest frame's block of F. Allocation-free.
    #[inline]
    pub fn lag0(&mut self, v: &[f32], out: &mut [f32]) {
        if let Some(f) = &mut self.factored {
            return f.lag0(v, out);
        }
        let m = self.meta.actuators;
        kernels::matvec_columns(&self.matrix, self.meta.history * m, 0, v, out);
    }

    /// ŷ_k = F·h_k + b in the loop: `history` (nM, newest first) is the
    /// one [`Filter::push_history`] was given, so the real-time form reads
    /// its own. Allocation-free.
    #[inline]
    pub fn predict_newest(&mut self, history: &[f32], out: &mut [f32]) {
        match &mut self.factored {
            Some(f) => f.predict_newest(&history[..self.meta.actuators], &self.bias, out),
            None => self.predict(history, out),
        }
    }

    /// x_k joins the history of a filter in service: the real-time form
    /// keeps its own, in modes (nothing for a dense filter). Allocation-free.
    #[inline]
    pub fn push_history(&mut self, x: &[f32]) {
        if let Some(f) = &mut self.factored {
            f.push(x);
        }
    }

    /// The filter goes into service over the POL history (nM, newest
    /// first): the real-time form projects it into its modes. Allocation-free.
    pub fn prime_history(&mut self, history: &[f32]) {
        if let Some(f) = &mut self.factored {
            f.prime(&history[..self.meta.history * self.meta.actuators]);
        }
    }

    /// Restrict the prediction to the actuator shapes the sensor sees:
    /// F ← P·F, b ← P·b, with P the orthogonal projector onto the span of
    /// `modes` (M × k, the calibration's controlled modes).
    ///
    /// The POL of a shape the reconstructor cannot see (a mode below the SVD
    /// cutoff, waffle) is the command itself, x = c̄; nothing in the training
    /// data constrains F there, so regularisation sets it (toward
    /// persistence: F ≈ I). Such a filter feeds those commands back to
    /// themselves, c_k = (leak − g·m)·c_{k−1} + g·m·c_{k−2}, which diverges for
    /// g·m ≳ 1. With the outputs projected, the prediction never puts a
    /// command where the sensor cannot see it.
    pub fn restrict_outputs(&mut self, modes: faer::MatRef<'_, f64>) {
        let (m, mn) = (self.meta.actuators, self.meta.actuators * self.meta.history);
        assert_eq!(modes.nrows(), m, "modes must be M × k");
        // F₀ changes: F₀·R must be computed again.
        self.head_reconstructor.clear();
        let qr = modes.qr();
        // The factored form needs the complement too: the full Q, whose
        // first columns are the thin one; otherwise the thin Q alone.
        let q = match &mut self.factored {
            Some(fac) => {
                let full = qr.compute_Q();
                let c = modes.ncols().min(m);
                fac.restrict_outputs(full.as_ref().subcols(0, c), full.as_ref().subcols(c, m - c));
                full.as_ref().subcols(0, c).to_owned()
            }
            None => qr.compute_thin_Q(),
        };
        let f = Mat::<f64>::from_fn(m, mn + 1, |r, c| {
            if c < mn {
                self.matrix[r * mn + c] as f64
            } else {
                self.bias[r] as f64
            }
        });
        let projected = &q * (q.transpose() * &f);
        for r in 0..m {
            for c in 0..mn {
                self.matrix[r * mn + c] = projected[(r, c)] as f32;
            }
            self.bias[r] = projected[(r, mn)] as f32;
        }
        self.meta.outputs_restricted = true;
    }

    /// [`FilterMeta::fits`].
    pub fn fits(&self, law: &ControlLaw) -> bool {
        self.meta.fits(law)
    }

    /// A filter trained in modes from its real-time factors alone (a
    /// remote trainer's, as it travels): the dense matrix is expanded
    /// from them, F = B·F_y·(I_n ⊗ Bᵀ) + (I − B·Bᵀ)·E₀, as the training
    /// does, on this thread. The outputs are not restricted yet.
    pub fn from_factored(meta: FilterMeta, factored: Factored, bias: Vec<f32>) -> Filter {
        let (modes, f_y) = factored.factors();
        let k = modes.ncols();
        let basis = crate::modal::ModalBasis {
            modes,
            variance: vec![0.0; k],
            total_variance: 0.0,
        };
        let f = basis.expand_with_persistence(f_y.as_ref(), Par::Seq);
        let (m, mn) = (f.nrows(), f.ncols());
        Filter {
            meta,
            matrix: (0..m * mn).map(|i| f[(i / mn, i % mn)] as f32).collect(),
            bias,
            head_reconstructor: Vec::new(),
            factored: Some(factored),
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
                alpha_curve: Vec::new(),
                history_curve: Vec::new(),
                law_choice: None,
                alpha: f64::INFINITY,
                regularisation: Regularisation::Persistence,
                remove_mean: false,
                law: None,
                outputs_restricted: false,
                trained_on: [0, 0],
                training_segments: 1,
                modes: 0,
                block_modes: 0,
                validation: Validation {
                    frames: 0,
                    filter_rms_nm: f64::NAN,
                    delay_rms_nm: f64::NAN,
                    score: 1.0,
                    integrator_rms_nm: None,
                },
            },
            matrix,
            bias: vec![0.0; actuators],
            head_reconstructor: Vec::new(),
            factored: None,
        }
    }

    /// Prediction error on frames [from, to) of a record (needs history before
    /// and horizon after), against the pure delay ŷ_k = x_k. A filter trained
    /// for a control law is judged by the residual that loop would measure
    /// ([`Filter::validate_in_loop`]).
    pub fn validate(&self, record: &PolRecord, from: usize, to: usize, horizon: f64) -> Validation {
        if let Some(law) = self.meta.law {
            return self.validate_in_loop(record, from, to, &law);
        }
        let (m, n) = (self.meta.actuators, self.meta.history);
        let t = horizon.floor() as usize;
        let phi = (horizon - t as f64) as f32;
        let mut h = vec![0.0f32; m * n];
        let mut y_hat = vec![0.0f32; m];
        let (mut e_f, mut e_d, mut count) = (0.0f64, 0.0f64, 0usize);
        let start = from.max(n - 1);
        let end = to.min(record.frames().saturating_sub(t + usize::from(phi > 0.0)));
        for k in start..end {
            record.history(k, n, &mut h);
            self.predict(&h, &mut y_hat);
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
            integrator_rms_nm: None,
        }
    }

    /// Run the control law on the recorded POL of frames [from, to), after
    /// settling on the frames before: three loops side by side, with this
    /// filter, with the pure delay ŷ_k = x_k in the same law, and the
    /// integrator (m = 0). The errors are the RMS residuals r_k = x_k − c̄_k
    /// each would measure (linear loop: no clipping).
    pub fn validate_in_loop(
        &self,
        record: &PolRecord,
        from: usize,
        to: usize,
        law: &ControlLaw,
    ) -> Validation {
        let settle = law.settling_frames().unwrap_or(0);
        let start = from.saturating_sub(settle).max(self.meta.history - 1);
        let end = to.min(record.frames());
        let predicted = self.predictions(record, start, end);
        let judged = end.saturating_sub(from.max(start));
        let rms = |e: f64| (e / (judged * self.meta.actuators).max(1) as f64).sqrt();
        let filter = rms(replay(record, start, from, end, law, Some(&predicted)));
        let delay = rms(replay(record, start, from, end, law, None));
        // An integrator unstable at this g and latency grows without bound.
        let integrator = rms(replay(record, start, from, end, &law.with_mix(0.0), None));
        Validation {
            frames: judged,
            filter_rms_nm: filter,
            delay_rms_nm: delay,
            score: filter / delay,
            integrator_rms_nm: Some(if integrator.is_finite() {
                integrator
            } else {
                f64::INFINITY
            }),
        }
    }

    /// ŷ_k = F·h_k for the frames [start, end) of `record` (start ≥ n − 1),
    /// frame after frame (M values each).
    fn predictions(&self, record: &PolRecord, start: usize, end: usize) -> Vec<f32> {
        let (m, n) = (self.meta.actuators, self.meta.history);
        let mut h = vec![0.0f32; m * n];
        let mut out = vec![0.0f32; m * end.saturating_sub(start)];
        for (k, y) in (start..end).zip(out.chunks_exact_mut(m)) {
            record.history(k, n, &mut h);
            self.predict(&h, y);
        }
        out
    }

    /// Choose the predictor's g and m by replaying the loop on the newest
    /// `frames` frames of POL (in contiguous `segments`, oldest first) for
    /// every law `search` offers, with this filter's predictions (made once:
    /// only the law's cheap recursion runs per law). The law of least RMS
    /// residual wins; None when no law could be judged.
    pub fn choose_law(
        &self,
        segments: &[PolRecord],
        frames: usize,
        search: &LawSearch,
    ) -> Option<LawChoice> {
        let laws = search.candidates();
        let integrator = search.base.with_mix(0.0);
        let settle = laws
            .iter()
            .chain([&integrator])
            .filter_map(|l| l.settling_frames().ok())
            .max()?;
        let lead_in = self.meta.history.saturating_sub(1) + settle;
        // Sums of squares per law, the integrator last; values judged.
        let mut sq = vec![0.0f64; laws.len() + 1];
        let mut judged = 0usize;
        for (s, from) in newest_spans(segments, frames, lead_in) {
            let end = s.frames();
            if from >= end {
                continue;
            }
            let start = from - settle;
            let predicted = self.predictions(s, start, end);
            for (e, law) in sq.iter_mut().zip(&laws) {
                *e += replay(s, start, from, end, law, Some(&predicted));
            }
            *sq.last_mut().expect("the integrator's") +=
                replay(s, start, from, end, &integrator, None);
            judged += (end - from) * self.meta.actuators;
        }
        if judged == 0 {
            return None;
        }
        let rms: Vec<f64> = sq.iter().map(|e| (e / judged as f64).sqrt()).collect();
        let curve: Vec<(f64, f64, f64)> = laws
            .iter()
            .zip(&rms)
            .map(|(l, &r)| (l.gain, l.mix, r))
            .collect();
        // NaN and a diverging replay never win (total_cmp puts NaN last).
        let best = curve
            .iter()
            .filter(|c| c.2.is_finite())
            .min_by(|a, b| a.2.total_cmp(&b.2))?;
        Some(LawChoice {
            gain: best.0,
            mix: best.1,
            rms_nm: best.2,
            integrator_rms_nm: *rms.last().expect("the integrator's"),
            curve,
        })
    }
}

/// The sum of squared residuals r_k = x_k − c̄_k that a loop running `law`
/// would measure on frames [from, end) of `record`, started from a flat
/// mirror at `start` (the frames before `from` settle it): the pipeline's
/// own update ([`crate::law::Coefficients::next`]) on the recorded POL, linear (no
/// clipping). `predicted` holds ŷ_k for the frames [start, end); None runs
/// the pure delay ŷ_k = x_k.
fn replay(
    record: &PolRecord,
    start: usize,
    from: usize,
    end: usize,
    law: &ControlLaw,
    predicted: Option<&[f32]>,
) -> f64 {
    let m = record.actuators;
    let latency = law.latency();
    let ring = latency.iter().map(|l| l.0).max().unwrap_or(1) + 1;
    let coefficients = law.coefficients::<f64>();
    // The commands by frame modulo `ring`.
    let mut c = vec![vec![0.0f64; m]; ring];
    let mut next = vec![0.0f64; m];
    let mut err = 0.0f64;
    for k in start..end {
        let x = record.frame(k);
        let y_hat = predicted.map(|p| &p[(k - start) * m..(k - start + 1) * m]);
        for i in 0..m {
            let at = |d: usize| {
                if k >= start + d {
                    c[(k + ring - d) % ring][i]
                } else {
                    0.0
                }
            };
            let on_mirror: f64 = latency.iter().map(|&(d, w)| w * at(d)).sum();
            let r = x[i] as f64 - on_mirror;
            let pred = y_hat.map_or(x[i] as f64, |y| y[i] as f64);
            next[i] = coefficients.next(at(1), r, pred);
            if k >= from {
                err += r * r;
            }
        }
        // The slot's old command (frame k − ring) is no longer needed.
        std::mem::swap(&mut c[k % ring], &mut next);
    }
    err
}

impl Filter {
    /// Frames at the start of a segment that serve only as history (and,
    /// for a closed-loop filter, the law's settling): never judged.
    pub fn validation_lead_in(&self) -> usize {
        let settle = self
            .meta
            .law
            .map_or(0, |l| l.settling_frames().unwrap_or(0));
        self.meta.history.saturating_sub(1) + settle
    }

    /// [`Filter::validate`] on the newest `frames` frames of POL that arrived
    /// in contiguous `segments` (oldest first): each segment they reach is
    /// judged on its own, with its earlier frames as history and lead-in,
    /// and the errors are pooled over the frames judged, so a lost frame
    /// costs the targets whose history or settling crosses it.
    pub fn validate_segments(
        &self,
        segments: &[PolRecord],
        frames: usize,
        horizon: f64,
    ) -> Validation {
        let (mut judged, mut filter_sq, mut delay_sq) = (0usize, 0.0f64, 0.0f64);
        let mut integrator_sq: Option<f64> = None;
        for (s, from) in newest_spans(segments, frames, self.validation_lead_in()) {
            let v = self.validate(s, from, s.frames(), horizon);
            if v.frames == 0 {
                continue;
            }
            let w = v.frames as f64;
            judged += v.frames;
            filter_sq += w * v.filter_rms_nm.powi(2);
            delay_sq += w * v.delay_rms_nm.powi(2);
            if let Some(r) = v.integrator_rms_nm {
                *integrator_sq.get_or_insert(0.0) += w * r.powi(2);
            }
        }
        let rms = |sq: f64| (sq / judged as f64).sqrt();
        let (filter_rms_nm, delay_rms_nm) = (rms(filter_sq), rms(delay_sq));
        Validation {
            frames: judged,
            filter_rms_nm,
            delay_rms_nm,
            score: filter_rms_nm / delay_rms_nm,
            integrator_rms_nm: integrator_sq.map(rms),
        }
    }
}

/// The segments the newest `frames` frames of `segments` reach, each with
/// the first frame judged in it: where those frames begin (in the first)
/// or 0, and never before `lead_in` (its own history and settling).
fn newest_spans(
    segments: &[PolRecord],
    frames: usize,
    lead_in: usize,
) -> impl Iterator<Item = (&PolRecord, usize)> {
    let (first, from) = split_newest(segments, frames);
    segments
        .iter()
        .enumerate()
        .skip(first)
        .map(move |(i, s)| (s, if i == first { from } else { 0 }.max(lead_in)))
}

/// Where the newest `frames` frames of `segments` begin: (segment, frame
/// within it). (0, 0) when the segments hold fewer.
fn split_newest(segments: &[PolRecord], frames: usize) -> (usize, usize) {
    let mut left = frames;
    for (i, s) in segments.iter().enumerate().rev() {
        if left <= s.frames() {
            return (i, s.frames() - left);
        }
        left -= s.frames();
    }
    (0, 0)
}

impl PolRecord {
    /// h_k = [x_k; x_{k−1}; …; x_{k−n+1}] into `h` (n·M long).
    fn history(&self, k: usize, n: usize, h: &mut [f32]) {
        let m = self.actuators;
        for j in 0..n {
            h[j * m..(j + 1) * m].copy_from_slice(self.frame(k - j));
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
    train_with(record, p, validation_frames, id, Par::rayon(0), None)
}

/// [`train`] with the given parallelism (the service trains on one thread,
/// at low priority, beside the hard-real-time loop), and with the outputs
/// restricted to the span of `seen` (the calibration's controlled modes,
/// [`Filter::restrict_outputs`]) before validation, when given.
pub fn train_with(
    record: &PolRecord,
    p: &TrainingParams,
    validation_frames: usize,
    id: u64,
    par: Par,
    seen: Option<faer::MatRef<'_, f64>>,
) -> Result<Filter, String> {
    train_segments(
        std::slice::from_ref(record),
        p,
        validation_frames,
        id,
        par,
        seen,
    )
}

/// The normal equations summed over contiguous pieces of POL (each M ×
/// frames, row-major by frame, minus `mean`): a piece contributes the
/// samples whose history and target lie inside it, after its own lead-in
/// (in closed-loop training the law's filters start from rest in each
/// piece). Returns them with the samples used and the pieces that gave any.
pub fn normal_over_pieces(
    pieces: &[&[f32]],
    m: usize,
    mean: &[f64],
    p: &TrainingParams,
    par: Par,
) -> Option<(Normal, usize, usize)> {
    sum_over_pieces(
        pieces,
        |piece| piece.len() / m,
        p,
        |piece, window| match p.law {
            // Closed-loop training: regress the residual u on the history x̃ as the law filters them.
            Some(law) => {
                let w = law.common_sequence(piece, m, mean);
                normal_law(w.as_ref(), &law, p, window, par)
            }
            None => {
                let frames = piece.len() / m;
                let x = Mat::<f64>::from_fn(m, frames, |r, c| piece[c * m + r] as f64 - mean[r]);
                normal_fast(x.as_ref(), x.as_ref(), p, window, par)
            }
        },
    )
}

/// [`train_with`] on POL that arrived in contiguous `segments` (oldest
/// first; the frames between them were lost): the normal equations add
/// over the segments, so a lost frame costs the few samples whose history
/// or target crosses it, not the window. The newest `validation_frames`
/// frames are held out, across gaps if they span some
/// ([`Filter::validate_segments`]); a build whose held-out frames are so
/// broken that fewer than half can be judged is refused.
pub fn train_segments(
    segments: &[PolRecord],
    p: &TrainingParams,
    validation_frames: usize,
    id: u64,
    par: Par,
    seen: Option<faer::MatRef<'_, f64>>,
) -> Result<Filter, String> {
    let t0 = std::time::Instant::now();
    let m = segments
        .first()
        .ok_or("no POL frames to train on")?
        .actuators;
    let total: usize = segments.iter().map(PolRecord::frames).sum();
    // The newest validation_frames are held out, across gaps if need be.
    let (split_segment, split_frame) = split_newest(segments, validation_frames);
    let pieces: Vec<&[f32]> = segments[..split_segment]
        .iter()
        .map(|s| &s.data[..])
        .chain(
            segments
                .get(split_segment)
                .map(|s| &s.data[..split_frame * m]),
        )
        .filter(|d| !d.is_empty())
        .collect();
    let train_frames: usize = pieces.iter().map(|d| d.len() / m).sum();
    if total < validation_frames || train_frames <= p.history + p.lookahead() + 1 {
        return Err(format!(
            "{total} POL frames{} are too few to train with n = {} and {validation_frames} held out",
            if segments.len() > 1 {
                format!(" in {} segments", segments.len())
            } else {
                String::new()
            },
            p.history
        ));
    }
    p.lead_in()?;
    let mut mean = vec![0.0f64; m];
    if p.remove_mean {
        let frames: usize = pieces.iter().map(|d| d.len() / m).sum();
        for frame in pieces.iter().flat_map(|d| d.chunks_exact(m)) {
            for (mu, &v) in mean.iter_mut().zip(frame) {
                *mu += v as f64 / frames as f64;
            }
        }
    }
    // One formation of the normal equations; with `choose_alpha` one
    // factorisation and one validation per α of ALPHA_CHOICES, and the
    // filter of the lowest held-out score is kept.
    let last_trained = match split_frame {
        0 => segments[split_segment - 1].last_frame(),
        o => segments[split_segment].first_frame + o as u64 - 1,
    };
    let built = |f: Mat<f64>,
                 factored: Option<Factored>,
                 (alpha, alpha_relative): (f64, f64),
                 history: usize,
                 samples: usize,
                 segments_used: usize|
     -> Result<Filter, String> {
        let mn = m * history;
        let matrix: Vec<f32> = (0..m)
            .flat_map(|r| (0..mn).map(move |c| (r, c)))
            .map(|(r, c)| f[(r, c)] as f32)
            .collect();
        if matrix.iter().any(|v| !v.is_finite()) {
            return Err("the trained filter is not finite: raise the regularisation α".into());
        }
        // ŷ = F(h − 1⊗μ) + μ = F h + (μ − F(1⊗μ)); through a control law the
        // mean needs (1 − a)/(g·m)·μ in place of μ (ControlLaw::mean_gain).
        let mean_gain = p.law.map_or(1.0, |l| l.mean_gain());
        let bias: Vec<f32> = (0..m)
            .map(|r| {
                (mean_gain * mean[r] - (0..mn).map(|c| f[(r, c)] * mean[c % m]).sum::<f64>()) as f32
            })
            .collect();
        let mut filter = Filter {
            meta: FilterMeta {
                id,
                built_unix_s: 0.0,
                build_seconds: 0.0,
                actuators: m,
                history,
                training_frames: samples,
                horizon_frames: p.law.map_or(p.horizon, |l| l.latency_frames),
                alpha_relative,
                alpha,
                alpha_curve: Vec::new(),
                history_curve: Vec::new(),
                law_choice: None,
                regularisation: p.regularisation,
                remove_mean: p.remove_mean,
                law: p.law,
                outputs_restricted: false,
                trained_on: [segments[0].first_frame, last_trained],
                training_segments: segments_used,
                modes: p.modes,
                block_modes: if p.modes > 0 { p.block_modes } else { 0 },
                validation: Validation {
                    frames: 0,
                    filter_rms_nm: f64::NAN,
                    delay_rms_nm: f64::NAN,
                    score: f64::NAN,
                    integrator_rms_nm: None,
                },
            },
            matrix,
            bias,
            head_reconstructor: Vec::new(),
            factored,
        };
        // Held-out frames: history may reach back into the training frames, targets may not.
        if let Some(modes) = seen {
            filter.restrict_outputs(modes);
        }
        filter.meta.validation = filter.validate_segments(segments, validation_frames, p.horizon);
        Ok(filter)
    };
    let mut filter = if p.modes > 0 {
        let (modal, samples, used) = crate::modal::train_pieces(&pieces, m, &mean, p, par)?;
        let f = modal.basis.expand_with_persistence(modal.f.as_ref(), par);
        let factored = Factored::new(modal.basis.modes.as_ref(), modal.f.as_ref(), p.block_modes);
        built(
            f,
            Some(factored),
            (modal.alpha, p.alpha_relative),
            p.history,
            samples,
            used,
        )?
    } else {
        let (normal, samples, used) =
            normal_over_pieces(&pieces, m, &mean, p, par).ok_or("no complete training sample")?;
        let choices: &[f64] = if p.choose_alpha && validation_frames > 0 {
            &crate::predictor::ALPHA_CHOICES
        } else {
            std::slice::from_ref(&p.alpha_relative)
        };
        let mut best: Option<Filter> = None;
        let mut curve = Vec::with_capacity(choices.len());
        let mut last_error = None;
        for &alpha_relative in choices {
            let pa = TrainingParams {
                alpha_relative,
                ..*p
            };
            let candidate = solve(&normal, &pa).and_then(|(f, alpha)| {
                built(f, None, (alpha, alpha_relative), p.history, samples, used)
            });
            match candidate {
                Ok(c) => {
                    let score = c.meta.validation.score;
                    curve.push((alpha_relative, score));
                    // NaN never wins (total_cmp puts it above every number).
                    if best
                        .as_ref()
                        .is_none_or(|b| score.total_cmp(&b.meta.validation.score).is_lt())
                    {
                        best = Some(c);
                    }
                }
                Err(e) => last_error = Some(e),
            }
        }
        let mut f =
            best.ok_or_else(|| last_error.unwrap_or_else(|| "no α to train with".into()))?;
        if p.choose_alpha && validation_frames > 0 {
            f.meta.alpha_curve = curve.clone();
        }
        // The shorter histories at the α chosen: the same samples, the
        // leading blocks of the same normal equations.
        if p.choose_history && validation_frames > 0 {
            let alpha_relative = f.meta.alpha_relative;
            let mut history_curve = vec![(p.history, f.meta.validation.score)];
            for &n in HISTORY_CHOICES.iter().filter(|&&n| n < p.history) {
                let pa = TrainingParams {
                    history: n,
                    alpha_relative,
                    ..*p
                };
                let candidate = solve(&normal.leading(m, n), &pa).and_then(|(g, alpha)| {
                    built(g, None, (alpha, alpha_relative), n, samples, used)
                });
                if let Ok(c) = candidate {
                    history_curve.push((n, c.meta.validation.score));
                    if c.meta
                        .validation
                        .score
                        .total_cmp(&f.meta.validation.score)
                        .is_lt()
                    {
                        f = c;
                        if p.choose_alpha {
                            f.meta.alpha_curve = curve.clone();
                        }
                    }
                }
            }
            history_curve.sort_by_key(|h| h.0);
            f.meta.history_curve = history_curve;
        }
        f
    };
    if validation_frames > 0 {
        let judged = filter.meta.validation.frames;
        if judged * 2 < validation_frames {
            return Err(format!(
                "too many gaps in the newest {validation_frames} POL frames: only {judged} could be judged (each segment spends its first {} frames as history and settling); the next build tries again",
                filter.validation_lead_in()
            ));
        }
        accept(&filter.meta.validation, p, p.law.is_some())?;
        // The law it runs in: the same held-out frames, replayed per law.
        if let Some(search) = &p.choose_law {
            filter.meta.law_choice = filter.choose_law(segments, validation_frames, search);
        }
    }
    filter.meta.built_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    filter.meta.build_seconds = t0.elapsed().as_secs_f64();
    Ok(filter)
}

/// The rule a filter meets before it goes live, new or loaded: finite and
/// below predictor.max_validation_score of the pure delay's error on
/// held-out frames; a closed-loop filter also below the integrator's
/// residual on the same frames.
pub fn accept(v: &Validation, p: &TrainingParams, closed_loop: bool) -> Result<(), String> {
    if !(v.score.is_finite() && v.score < p.max_score) {
        let what = if closed_loop {
            format!(
                "the loop would measure {:.2} nm RMS residual against {:.2} nm with the pure delay in the same control law",
                v.filter_rms_nm, v.delay_rms_nm
            )
        } else {
            format!(
                "it predicts with {:.2} nm RMS error against {:.2} nm for the pure delay",
                v.filter_rms_nm, v.delay_rms_nm
            )
        };
        return Err(format!(
            "filter rejected: on {} held-out frames {what} (score {:.3}, accepted below predictor.max_validation_score = {})",
            v.frames, v.score, p.max_score
        ));
    }
    // A filter trained for the law is also judged against the loop it would replace.
    if let Some(integrator) = v.integrator_rms_nm {
        // False for a NaN filter; true against a diverging (infinite) integrator.
        let beats_integrator = v.filter_rms_nm < integrator;
        if !beats_integrator {
            // From about 1e-2 of the mean diagonal the prior, not the data, sets
            // the filter (docs/science.md: the α scans); below, the data are too few.
            let hint = if p.alpha_relative >= 1e-2 {
                format!(
                    "α = {:e} of the mean diagonal pulls the filter toward its prior: a smaller predictor.alpha_relative usually helps",
                    p.alpha_relative
                )
            } else {
                "more training frames (predictor.training_frames) or a larger α usually help".into()
            };
            return Err(format!(
                "filter rejected: on {} held-out frames the loop would measure {:.2} nm RMS residual with it against {:.2} nm with the integrator (m = 0); {hint}",
                v.frames, v.filter_rms_nm, integrator
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A POL-like sequence: each actuator a damped oscillation driven by
    /// deterministic noise, frames × M row-major.
    fn sequence(m: usize, frames: usize) -> Vec<f32> {
        let mut x = vec![0.0f32; m * frames];
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for k in 0..frames {
            for a in 0..m {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let e = (state % 2001) as f32 / 1000.0 - 1.0;
                let prev = if k >= 1 { x[(k - 1) * m + a] } else { 0.0 };
                let prev2 = if k >= 2 { x[(k - 2) * m + a] } else { 0.0 };
                x[k * m + a] = 1.6 * prev - 0.7 * prev2 + e + 0.1 * a as f32;
            }
        }
        x
    }

    /// Pieces of POL separated by lost frames: the summed normal equations
    /// are those of exactly the samples whose history (n frames back) and
    /// target (τ = 1.5: frames k+1 and k+2) lie inside one piece, formed
    /// here sample by sample from the unbroken sequence in f64.
    #[test]
    fn normal_equations_over_pieces_are_the_samples_that_do_not_cross_a_gap() {
        let (m, n, frames) = (4, 3, 300);
        let x = sequence(m, frames);
        let p = TrainingParams::open_loop(n, 1.5, 1e-3);
        // Frames 120..123 and 200 lost.
        let ranges = [0..120, 123..200, 201..300];
        let pieces: Vec<&[f32]> = ranges.iter().map(|r| &x[r.start * m..r.end * m]).collect();
        let mean = vec![0.0; m];
        let (normal, samples, used) = normal_over_pieces(&pieces, m, &mean, &p, Par::Seq).unwrap();
        let (mut ddt, mut pdt) = (vec![0.0f64; (n * m) * (n * m)], vec![0.0f64; m * n * m]);
        let mut count = 0;
        for r in &ranges {
            // Sample k: history k, k−1 … k−n+1; target 0.5·x_{k+1} + 0.5·x_{k+2}.
            for k in r.start + n - 1..r.end.saturating_sub(2) {
                let d: Vec<f64> = (0..n * m)
                    .map(|i| x[(k - i / m) * m + i % m] as f64)
                    .collect();
                let y: Vec<f64> = (0..m)
                    .map(|a| 0.5 * x[(k + 1) * m + a] as f64 + 0.5 * x[(k + 2) * m + a] as f64)
                    .collect();
                for i in 0..n * m {
                    for j in 0..n * m {
                        ddt[i * n * m + j] += d[i] * d[j];
                    }
                }
                for a in 0..m {
                    for j in 0..n * m {
                        pdt[a * n * m + j] += y[a] * d[j];
                    }
                }
                count += 1;
            }
        }
        assert_eq!((samples, used), (count, 3));
        assert_eq!(count, (120 - 2 - 2) + (77 - 2 - 2) + (99 - 2 - 2));
        let rel = |got: f64, want: f64| (got - want).abs() / (1.0 + want.abs());
        for i in 0..n * m {
            for j in 0..n * m {
                assert!(
                    rel(normal.ddt[(i, j)], ddt[i * n * m + j]) < 1e-9,
                    "DDᵀ ({i}, {j})"
                );
            }
        }
        for a in 0..m {
            for j in 0..n * m {
                assert!(
                    rel(normal.pdt[(a, j)], pdt[a * n * m + j]) < 1e-9,
                    "PDᵀ ({a}, {j})"
                );
            }
        }
        // A piece too short for one sample adds nothing.
        let short = [&x[..4 * m]];
        assert!(normal_over_pieces(&short, m, &mean, &p, Par::Seq).is_none());
    }

    /// An AR(2) signal under strong white noise, 800 frames (300 to train
    /// 128 coefficients an output at n = 16: unregularised, F fits the noise).
    fn noisy_ar2(m: usize) -> PolRecord {
        let mut x = sequence(m, 800);
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for v in x.iter_mut() {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            *v += 20.0 * ((state % 2001) as f32 / 1000.0 - 1.0);
        }
        PolRecord {
            actuators: m,
            first_frame: 0,
            data: x,
        }
    }

    /// With `choose_alpha` a build keeps the α of lowest held-out score:
    /// its curve equals the scores of separate builds at each α (each its
    /// own formation, the slow way), its choice is their minimum, and the
    /// filter it keeps is that build's, matrix and all.
    #[test]
    fn the_alpha_chosen_is_the_minimum_of_the_validation_curve() {
        let m = 8;
        let segments = [noisy_ar2(m)];
        let fixed = |alpha: f64| TrainingParams {
            max_score: 10.0,
            ..TrainingParams::open_loop(16, 2.0, alpha)
        };
        let slow: Vec<(f64, f64, Vec<f32>)> = crate::predictor::ALPHA_CHOICES
            .iter()
            .map(|&a| {
                let f = train_segments(&segments, &fixed(a), 500, 1, Par::Seq, None).unwrap();
                assert!(f.meta.alpha_curve.is_empty(), "a given α has no curve");
                (a, f.meta.validation.score, f.matrix)
            })
            .collect();
        let chosen = train_segments(
            &segments,
            &TrainingParams {
                choose_alpha: true,
                ..fixed(f64::NAN)
            },
            500,
            2,
            Par::Seq,
            None,
        )
        .unwrap();
        println!("{}", chosen.meta.alpha_choice());
        assert_eq!(chosen.meta.alpha_curve.len(), slow.len());
        for ((a, s), (sa, ss, _)) in chosen.meta.alpha_curve.iter().zip(&slow) {
            assert_eq!(a, sa);
            assert!(
                (s - ss).abs() < 1e-9 * ss.abs().max(1.0),
                "α {a}: {s} vs {ss}"
            );
        }
        let best = slow.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
        assert_eq!(chosen.meta.alpha_relative, best.0);
        assert_eq!(chosen.matrix, best.2);
        // The curve is not flat here: the choice mattered.
        let worst = slow.iter().map(|s| s.1).fold(0.0, f64::max);
        assert!(worst > best.1 * 1.01, "{:?}", chosen.meta.alpha_curve);
    }

    /// With `choose_history` a build also tries the shorter n of
    /// HISTORY_CHOICES at the α chosen and keeps the n of lowest held-out
    /// score: its curve matches separate builds at each n (each its own
    /// formation over its own, slightly longer, window: to 2%), and its
    /// choice is their minimum.
    #[test]
    fn the_history_chosen_is_the_minimum_of_its_validation_curve() {
        let m = 8;
        let segments = [noisy_ar2(m)];
        let fixed = |n: usize| TrainingParams {
            max_score: 10.0,
            ..TrainingParams::open_loop(n, 2.0, 1e-3)
        };
        let chosen = train_segments(
            &segments,
            &TrainingParams {
                choose_history: true,
                ..fixed(16)
            },
            500,
            1,
            Par::Seq,
            None,
        )
        .unwrap();
        println!("{}", chosen.meta.history_choice());
        let tried: Vec<usize> = chosen.meta.history_curve.iter().map(|h| h.0).collect();
        assert_eq!(tried, vec![2, 4, 6, 16]);
        for &(n, score) in &chosen.meta.history_curve {
            let slow = train_segments(&segments, &fixed(n), 500, 2, Par::Seq, None).unwrap();
            assert!(slow.meta.history_curve.is_empty(), "a given n has no curve");
            let s = slow.meta.validation.score;
            assert!(
                (score / s - 1.0).abs() < 0.02,
                "n = {n}: {score} against {s}"
            );
        }
        let best = chosen
            .meta
            .history_curve
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        assert_eq!(chosen.meta.history, best.0);
        assert_eq!(chosen.matrix.len(), m * m * best.0);
        // Not flat: 300 frames cannot fit 16 frames of history through this noise.
        let worst = chosen
            .meta
            .history_curve
            .iter()
            .map(|h| h.1)
            .fold(0.0, f64::max);
        assert!(worst > best.1 * 1.02, "{:?}", chosen.meta.history_curve);
    }

    /// With `choose_law` a build replays the loop for each (g, m) it may
    /// try: its curve equals the loop written out here law by law (the
    /// paper's update on the recorded POL, each law predicting anew, the
    /// slow way), every law tried is within predictor.max_gain and its own
    /// recursion settles, its choice is the curve's minimum, and on a
    /// predictable signal it beats the integrator it is compared with.
    #[test]
    fn the_law_chosen_is_the_minimum_of_the_replayed_loop() {
        let m = 4;
        let frames = 2000;
        let record = PolRecord {
            actuators: m,
            first_frame: 0,
            data: sequence(m, frames),
        };
        let base = ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix: 0.0,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        };
        let search = LawSearch {
            base,
            max_gain: 0.8,
        };
        let p = TrainingParams {
            choose_law: Some(search),
            ..TrainingParams::open_loop(4, 2.0, 1e-3)
        };
        let validation_frames = 500;
        let f = train(&record, &p, validation_frames, 1).unwrap();
        let choice = f.meta.law_choice.clone().expect("a law chosen");
        let laws = search.candidates();
        assert_eq!(choice.curve.len(), laws.len());
        assert!(laws.len() >= 20, "{} laws", laws.len());
        let settle = laws
            .iter()
            .chain([&base.with_mix(0.0)])
            .map(|l| l.settling_frames().expect("candidates settle"))
            .max()
            .unwrap();
        let from = frames - validation_frames;
        let start = from - settle;
        // The loop the slow way: c_k = leak·c_{k−1} + g[(1−m)r_k + m(ŷ_k − c_{k−1})],
        // r_k = x_k − c_{k−2}, from a flat mirror at `start`.
        let slow = |law: &ControlLaw, predict: bool| -> f64 {
            let mut c: Vec<Vec<f64>> = vec![vec![0.0; m]; frames + 1];
            let (mut sq, mut count) = (0.0, 0usize);
            let mut h = vec![0.0f32; m * f.meta.history];
            let mut y = vec![0.0f32; m];
            for k in start..frames {
                record.history(k, f.meta.history, &mut h);
                f.predict(&h, &mut y);
                for i in 0..m {
                    let before = |d: usize| if k >= start + d { c[k - d][i] } else { 0.0 };
                    let r = record.frame(k)[i] as f64 - before(2);
                    let y_hat = if predict { y[i] as f64 } else { 0.0 };
                    c[k][i] = law.leak * before(1)
                        + law.gain * ((1.0 - law.mix) * r + law.mix * (y_hat - before(1)));
                    if k >= from {
                        sq += r * r;
                        count += 1;
                    }
                }
            }
            (sq / count as f64).sqrt()
        };
        for (law, &(g, mix, rms)) in laws.iter().zip(&choice.curve) {
            assert_eq!((law.gain, law.mix), (g, mix));
            assert!(g <= 0.8, "g = {g} above max_gain");
            let want = slow(law, true);
            assert!(
                (rms - want).abs() < 1e-9 * want,
                "g {g} m {mix}: {rms} against {want}"
            );
        }
        let integrator = slow(&base.with_mix(0.0), false);
        assert!((choice.integrator_rms_nm - integrator).abs() < 1e-9 * integrator);
        let best = choice
            .curve
            .iter()
            .min_by(|a, b| a.2.total_cmp(&b.2))
            .unwrap();
        assert_eq!((choice.gain, choice.mix, choice.rms_nm), *best);
        assert!(
            choice.rms_nm < 0.8 * integrator,
            "chosen {} nm against the integrator's {integrator} nm",
            choice.rms_nm
        );
        let worst = choice.curve.iter().map(|c| c.2).fold(0.0, f64::max);
        assert!(
            worst > 1.05 * best.2,
            "a flat curve chooses nothing: {:?}",
            choice.curve
        );
    }

    /// Closed-loop training over segments: each segment's lead-in (the
    /// history and the law's settling) is spent again, the rest are samples;
    /// the filter records how many and from how many segments.
    #[test]
    fn training_over_segments_counts_its_samples() {
        let m = 4;
        let x = sequence(m, 3000);
        let law = ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix: 1.0,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        };
        let p = TrainingParams {
            law: Some(law),
            max_score: 10.0,
            ..TrainingParams::open_loop(2, 2.0, 1e-3)
        };
        let record = |r: std::ops::Range<usize>| PolRecord {
            actuators: m,
            first_frame: r.start as u64,
            data: x[r.start * m..r.end * m].to_vec(),
        };
        let segments = [record(0..1000), record(1010..3000)];
        let f = train_segments(&segments, &p, 500, 1, Par::Seq, None).unwrap();
        let lead = p.lead_in().unwrap() + p.lookahead();
        assert_eq!(f.meta.training_segments, 2);
        assert_eq!(f.meta.training_frames, (1000 - lead) + (1990 - 500 - lead));
        assert_eq!(f.meta.trained_on, [0, 1010 + 1490 - 1]);
        assert!(f.meta.validation.frames > 0);
        // Held-out frames across a gap: 310 before it, and those after it
        // less the segment's own lead-in (history and settling).
        let settle = law.settling_frames().unwrap();
        let f = train_segments(
            &[record(0..2800), record(2810..3000)],
            &p,
            500,
            2,
            Par::Seq,
            None,
        )
        .unwrap();
        assert_eq!(f.validation_lead_in(), 1 + settle);
        assert_eq!(f.meta.validation.frames, 310 + 190 - (1 + settle));
        assert_eq!(f.meta.trained_on, [0, 2489]);
        assert_eq!(f.meta.training_segments, 1);
        // Held-out frames so broken that fewer than half can be judged.
        let broken: Vec<PolRecord> = std::iter::once(record(0..2000))
            .chain((0..25).map(|i| record(2000 + 40 * i..2000 + 40 * i + 20)))
            .collect();
        let err = train_segments(&broken, &p, 500, 3, Par::Seq, None)
            .err()
            .expect("refused");
        assert!(err.contains("too many gaps"), "{err}");
    }

    /// Validation over segments judges each target whose history lies in
    /// its own segment and pools the squared errors: the figures equal the
    /// errors summed here frame by frame over exactly those targets.
    #[test]
    fn validation_over_segments_pools_the_targets_inside_each_segment() {
        let (m, n) = (3, 3);
        let x = sequence(m, 600);
        let mut f = Filter::persistence(m, n);
        for (i, v) in f.matrix.iter_mut().enumerate() {
            *v = ((i * 31) % 7) as f32 * 0.05 - 0.1;
        }
        let record = |r: std::ops::Range<usize>| PolRecord {
            actuators: m,
            first_frame: r.start as u64,
            data: x[r.start * m..r.end * m].to_vec(),
        };
        let segments = [record(0..300), record(305..400), record(402..600)];
        let horizon = 2.0;
        let v = f.validate_segments(&segments, 350, horizon);
        // The newest 350: all 198 of the third segment, all 95 of the
        // second, the last 57 of the first (243..300); targets 2 frames
        // ahead and histories of 3 frames inside their segment.
        let judged: [(usize, std::ops::Range<usize>); 3] = [(0, 243..298), (1, 2..93), (2, 2..196)];
        let (mut e_f, mut e_d, mut count) = (0.0f64, 0.0f64, 0usize);
        for (s, ks) in judged {
            let seg = &segments[s];
            for k in ks {
                let h: Vec<f32> = (0..n).flat_map(|j| seg.frame(k - j).to_vec()).collect();
                let mut y_hat = vec![0.0f32; m];
                f.predict(&h, &mut y_hat);
                for a in 0..m {
                    let y = seg.frame(k + 2)[a] as f64;
                    e_f += (y - y_hat[a] as f64).powi(2);
                    e_d += (y - h[a] as f64).powi(2);
                }
                count += 1;
            }
        }
        assert_eq!(v.frames, count);
        let rms = |e: f64| (e / (count * m) as f64).sqrt();
        assert!((v.filter_rms_nm - rms(e_f)).abs() < 1e-6 * rms(e_f));
        assert!((v.delay_rms_nm - rms(e_d)).abs() < 1e-6 * rms(e_d));
    }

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

    /// AR(1) POL x_k = ρ·x_{k−1} + e_k (plus an offset μ): the best any loop
    /// can do with a 2-frame latency is c_k = ρ²x_k (r_k = e_k + ρe_{k−1}).
    /// Through c_k = a·c_{k−1} + b·r_k + g·m·ŷ_k (a = leak − g·m, b = g(1−m))
    /// that takes g·m·ŷ = ρ²(x − a·x_{−1} + b·x_{−2}) − b·x: closed-loop
    /// training must find exactly those coefficients, and the mean that
    /// leaves no offset in the residual.
    #[test]
    fn closed_loop_training_finds_the_optimal_filter_of_an_ar_process() {
        let (m, frames, rho, offset) = (2usize, 800_000usize, 0.9f64, 5.0f64);
        let record = ar1_record(m, frames, rho, offset, 11);
        let (g, leak) = (0.5, 0.99);
        for (mix, n) in [(1.0, 2usize), (0.4, 3)] {
            let law = ControlLaw {
                gain: g,
                leak,
                mix,
                latency_frames: 2.0,
                tip_tilt: Default::default(),
            };
            let p = TrainingParams {
                regularisation: Regularisation::Zero,
                remove_mean: true,
                law: Some(law),
                ..TrainingParams::open_loop(n, 2.0, 1e-9)
            };
            let filter = train(&record, &p, 20_000, 1).unwrap();
            let (a, b, gm) = (leak - g * mix, g * (1.0 - mix), g * mix);
            let r2 = rho * rho;
            let want = [(r2 - b) / gm, -a * r2 / gm, b * r2 / gm];
            for i in 0..m {
                for (j, w) in want.iter().enumerate().take(n) {
                    let got = filter.matrix[i * m * n + j * m + i] as f64;
                    assert!(
                        (got - w).abs() < 0.01 * w.abs().max(0.1),
                        "m = {mix}, F_{j} = {got} vs {w}"
                    );
                    let other = filter.matrix[i * m * n + j * m + (1 - i)] as f64;
                    assert!(
                        other.abs() < 0.01 * want[0].abs(),
                        "m = {mix}: cross term {other}"
                    );
                }
            }
            // The validated loop residual is the innovation e_k + ρe_{k−1}, σ²(1 + ρ²).
            let v = filter.meta.validation;
            let best = (1.0 + r2).sqrt();
            assert!(
                (v.filter_rms_nm / best - 1.0).abs() < 0.02,
                "{v:?} vs {best}"
            );
            assert!(v.integrator_rms_nm.unwrap() > v.filter_rms_nm, "{v:?}");
            // With the bias, the offset leaves no mean in the loop's residual.
            let (c_mean, r_mean) = mean_residual(&filter, &record, &law, frames - 50_000, frames);
            assert!(
                r_mean.abs() < 0.02,
                "m = {mix}: mean residual {r_mean} (command mean {c_mean})"
            );
        }
    }

    /// At g = 1.5 and a 2-frame latency the integrator diverges; the pure
    /// predictor's law (m = 1: c_k = (leak − g)·c_{k−1} + g·ŷ_k) does not, and a
    /// filter trained for it must be kept, not refused for "losing" to a
    /// residual that is infinite.
    #[test]
    fn a_filter_beats_an_integrator_that_diverges() {
        let (m, frames, rho) = (2usize, 60_000usize, 0.9f64);
        let record = ar1_record(m, frames, rho, 0.0, 5);
        let law = ControlLaw {
            gain: 1.5,
            leak: 0.99,
            mix: 1.0,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        };
        let p = TrainingParams {
            law: Some(law),
            ..TrainingParams::open_loop(2, 2.0, 1e-6)
        };
        let filter = train(&record, &p, 5_000, 1).expect("a stable law's filter is kept");
        let v = filter.meta.validation;
        assert_eq!(v.integrator_rms_nm, Some(f64::INFINITY), "{v:?}");
        // The innovation e_k + ρe_{k−1} again: the law's lag is fully compensated.
        assert!(
            (v.filter_rms_nm / (1.0 + rho * rho).sqrt() - 1.0).abs() < 0.05,
            "{v:?}"
        );
        assert!(
            v.describe().contains("the integrator diverges"),
            "{}",
            v.describe()
        );
    }

    /// `frames` frames of m independent AR(1) processes x_k = ρ·x_{k−1} + e_k
    /// (unit innovations) plus a constant offset.
    fn ar1_record(m: usize, frames: usize, rho: f64, offset: f64, seed: u64) -> PolRecord {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let mut record = PolRecord::new(m, 0, frames);
        let mut state = vec![0.0f64; m];
        for _ in 0..frames {
            for v in state.iter_mut() {
                let e: f64 = StandardNormal.sample(&mut rng);
                *v = rho * *v + e;
            }
            let frame: Vec<f32> = state.iter().map(|v| (v + offset) as f32).collect();
            record.push(&frame);
        }
        record
    }

    /// Mean command and mean residual of the law run with `filter` over frames [from, to).
    fn mean_residual(
        filter: &Filter,
        record: &PolRecord,
        law: &ControlLaw,
        from: usize,
        to: usize,
    ) -> (f64, f64) {
        let (m, n) = (record.actuators, filter.meta.history);
        let mut c: Vec<Vec<f64>> = vec![vec![0.0; m]; to];
        let (mut sum_r, mut sum_c, mut count) = (0.0, 0.0, 0.0);
        let mut h = vec![0.0f32; m * n];
        let mut y = vec![0.0f32; m];
        for k in (from - 1000)..to {
            record.history(k, n, &mut h);
            filter.predict(&h, &mut y);
            for i in 0..m {
                let r = record.frame(k)[i] as f64 - c[k - 2][i];
                let prev = c[k - 1][i];
                c[k][i] = law.coefficients::<f64>().next(prev, r, y[i] as f64);
                if k >= from {
                    sum_r += r;
                    sum_c += c[k][i];
                    count += 1.0;
                }
            }
        }
        (sum_c / count, sum_r / count)
    }
}

/// Training in modes through the filter's own training (`crate::modal`).
#[cfg(test)]
mod modal_training {
    use crate::filter::{train_segments, PolRecord};
    use crate::modal::tests::{params, structured};
    use crate::modal::train_pieces;
    use crate::predictor::TrainingParams;
    use faer::Par;

    /// Training in modes through [`crate::filter::train_segments`]
    /// (predictor.modes): with every mode it is the actuators' space filter
    /// (B·Bᵀ = I: no persistence term); with fewer, a wavefront outside the
    /// modes is held as it is (persistence) and one inside them predicted as
    /// the modal filter F_y predicts it, all within f32 storage.
    #[test]
    fn modal_training_gives_a_filter_in_the_actuators_space() {
        let (m, n, frames, held_out) = (12, 3, 1200, 200);
        let x = structured(m, frames, 3);
        let record = PolRecord {
            actuators: m,
            first_frame: 0,
            data: (0..frames)
                .flat_map(|c| (0..m).map(move |r| (r, c)))
                .map(|(r, c)| x[(r, c)] as f32)
                .collect(),
        };
        let p = params(n, 1e-3);
        let train = |modes: usize| {
            let p = TrainingParams { modes, ..p };
            train_segments(
                std::slice::from_ref(&record),
                &p,
                held_out,
                1,
                Par::Seq,
                None,
            )
            .unwrap()
        };
        let (full, all) = (train(0), train(m));
        let scale = full.matrix.iter().fold(0.0f32, |a, v| a.max(v.abs()));
        let diff = full
            .matrix
            .iter()
            .zip(&all.matrix)
            .fold(0.0f32, |a, (u, v)| a.max((u - v).abs()));
        assert!(diff < 1e-4 * scale, "all modes {diff} against {scale}");

        let k = 4;
        let few = train(k);
        let p = TrainingParams { modes: k, ..p };
        let trained = &record.data[..(frames - held_out) * m];
        let (modal, _, _) = train_pieces(&[trained], m, &vec![0.0; m], &p, Par::Seq).unwrap();
        let b = &modal.basis.modes;
        let apply = |v: &[f64]| -> Vec<f64> {
            let mut h = vec![0.0f32; n * m];
            for (h, v) in h.iter_mut().zip(v) {
                *h = *v as f32;
            }
            let mut out = vec![0.0f32; m];
            few.predict(&h, &mut out);
            out.iter()
                .zip(&few.bias)
                .map(|(o, b)| (o - b) as f64)
                .collect()
        };
        // Outside the modes: (I − B Bᵀ) e₀, held.
        let mut outside: Vec<f64> = (0..m).map(|r| -b[(r, 0)] * b[(0, 0)]).collect();
        for j in 1..k {
            for (r, o) in outside.iter_mut().enumerate() {
                *o -= b[(r, j)] * b[(0, j)];
            }
        }
        outside[0] += 1.0;
        for (got, want) in apply(&outside).iter().zip(&outside) {
            assert!(
                (got - want).abs() < 1e-5,
                "outside the modes: {got} vs {want}"
            );
        }
        // Mode 0 at lag 0: B·F_y[:, 0].
        let mode0: Vec<f64> = (0..m).map(|r| b[(r, 0)]).collect();
        for (r, got) in apply(&mode0).iter().enumerate() {
            let want: f64 = (0..k).map(|i| b[(r, i)] * modal.f[(i, 0)]).sum();
            assert!(
                (got - want).abs() < 1e-5,
                "mode 0, actuator {r}: {got} vs {want}"
            );
        }
    }
}

/// The factored real-time form against the dense filter it stands for
/// (`crate::factored`).
#[cfg(test)]
mod factored_form {
    use crate::factored::*;
    use crate::filter::Filter;
    use crate::modal::ModalBasis;
    use faer::Mat;
    use faer::Par;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn gaussian(rows: usize, cols: usize, rng: &mut rand::rngs::SmallRng) -> Mat<f64> {
        Mat::from_fn(rows, cols, |_, _| StandardNormal.sample(rng))
    }

    /// A filter trained in K modes, dense (`matrix`) and factored, from an
    /// orthonormal B (M × K) and an F_y that is zero off blocks of `block`.
    fn modal_filter(m: usize, k: usize, n: usize, block: usize, seed: u64) -> Filter {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let modes = gaussian(m, k, &mut rng).qr().compute_thin_Q();
        let b = if block == 0 { k } else { block };
        let f_y = Mat::from_fn(k, n * k, |r, c| {
            let (j, col) = (c / k, c % k);
            if r / b != col / b {
                return 0.0;
            }
            let v: f64 = StandardNormal.sample(&mut rng);
            0.1 * v + if j == 0 && r == col { 0.8 } else { 0.0 }
        });
        let basis = ModalBasis {
            modes,
            variance: vec![1.0; k],
            total_variance: k as f64,
        };
        let dense = basis.expand_with_persistence(f_y.as_ref(), Par::Seq);
        let mut f = Filter::persistence(m, n);
        for r in 0..m {
            for c in 0..n * m {
                f.matrix[r * n * m + c] = dense[(r, c)] as f32;
            }
        }
        for (i, b) in f.bias.iter_mut().enumerate() {
            *b = (i as f32 * 0.37).sin();
        }
        f.factored = Some(Factored::new(basis.modes.as_ref(), f_y.as_ref(), block));
        f
    }

    /// Largest difference over the largest value.
    fn relative(a: &[f32], b: &[f32]) -> f32 {
        let scale = b.iter().fold(0.0f32, |s, v| s.max(v.abs()));
        a.iter()
            .zip(b)
            .fold(0.0f32, |s, (x, y)| s.max((x - y).abs()))
            / scale
    }

    /// The factors as they travel come back as the same real-time form,
    /// and as the same dense filter through [`Factored::factors`]; a part
    /// of the wrong size is refused, and a restricted form has no parts.
    #[test]
    fn the_factors_travel_and_come_back_whole() {
        let (m, k, n) = (40, 12, 3);
        for block in [0, 5] {
            let f = modal_filter(m, k, n, block, 21);
            let fac = f.factored.as_ref().unwrap();
            let parts = fac.parts().unwrap();
            let mut back = Factored::from_parts(m, &parts).unwrap();
            assert_eq!(back.parts().unwrap(), parts);
            let (modes, f_y) = back.factors();
            let basis = ModalBasis {
                modes,
                variance: vec![1.0; k],
                total_variance: k as f64,
            };
            let dense = basis.expand_with_persistence(f_y.as_ref(), Par::Seq);
            for r in 0..m {
                for c in 0..n * m {
                    assert!((dense[(r, c)] as f32 - f.matrix[r * n * m + c]).abs() < 1e-5);
                }
            }
            let x: Vec<f32> = (0..m).map(|i| (i as f32 * 0.3).cos()).collect();
            let (mut a, mut b) = (vec![0.0f32; m], vec![0.0f32; m]);
            fac.clone().lag0(&x, &mut a);
            back.lag0(&x, &mut b);
            assert_eq!(a, b);
            let mut short = parts.clone();
            short.blocks.pop();
            assert!(Factored::from_parts(m, &short)
                .unwrap_err()
                .contains("blocks hold"));
            short = parts.clone();
            short.basis.pop();
            assert!(Factored::from_parts(m, &short)
                .unwrap_err()
                .contains("modes hold"));
            assert!(Factored::from_parts(m + 1, &parts).is_err());
        }
        let mut f = modal_filter(m, k, n, 0, 5);
        let mut rng = rand::rngs::SmallRng::seed_from_u64(2);
        f.restrict_outputs(gaussian(m, 30, &mut rng).as_ref());
        assert!(f.factored.as_ref().unwrap().parts().is_none());
    }

    /// Each per-frame method of the factored form gives the dense
    /// filter's product to f32 rounding, before and after the outputs are
    /// restricted to a subspace (P ≠ I), for blocks of modes and for one
    /// block of all of them, over a history that moves frame by frame
    /// (push) and one put in at once (prime).
    #[test]
    fn the_factored_form_is_the_dense_filter() {
        let (m, k, n) = (60, 18, 4);
        for block in [0, 5] {
            let mut fac = modal_filter(m, k, n, block, 3 + block as u64);
            let mut rng = rand::rngs::SmallRng::seed_from_u64(11);
            let frames: Vec<Vec<f32>> = (0..12)
                .map(|_| (0..m).map(|_| StandardNormal.sample(&mut rng)).collect())
                .collect();
            for restricted in [false, true] {
                if restricted {
                    let seen = gaussian(m, 45, &mut rng);
                    fac.restrict_outputs(seen.as_ref());
                }
                let mut dense = fac.clone();
                dense.factored = None;
                // History h_k, newest first, after frame `k`.
                let history =
                    |k: usize| -> Vec<f32> { (0..n).flat_map(|j| frames[k - j].clone()).collect() };
                fac.prime_history(&history(n - 1));
                let (mut a, mut b) = (vec![0.0f32; m], vec![0.0f32; m]);
                for kk in n..frames.len() {
                    let h = history(kk);
                    fac.push_history(&frames[kk]);
                    fac.predict_newest(&h, &mut a);
                    dense.predict_newest(&h, &mut b);
                    assert!(
                        relative(&a, &b) < 1e-5,
                        "ŷ, block {block}, restricted {restricted}: {}",
                        relative(&a, &b)
                    );
                    fac.predict_rest(&h, &mut a);
                    dense.predict_rest(&h, &mut b);
                    assert!(relative(&a, &b) < 1e-5, "rest: {}", relative(&a, &b));
                    let rest = b.clone();
                    fac.lag0(&frames[kk - 1], &mut a);
                    dense.lag0(&frames[kk - 1], &mut b);
                    assert!(relative(&a, &b) < 1e-5, "F₀: {}", relative(&a, &b));
                    fac.predict_head(&frames[kk], &rest, &mut a);
                    dense.predict_head(&frames[kk], &rest, &mut b);
                    assert!(relative(&a, &b) < 1e-5, "head: {}", relative(&a, &b));
                }
            }
            let f = fac.factored.as_ref().unwrap();
            // 2MK projections, 2M(M − 45) for P·x, the blocks' n·b² each.
            let b = if block == 0 { k } else { block };
            let blocks: usize = (0..k).step_by(b).map(|a| n * b.min(k - a).pow(2)).sum();
            let perp = 2 * m * (m - 45);
            assert_eq!(f.multiply_adds(), 2 * m * k + perp + blocks);
        }
    }
}
