//! The EOF predictor: training F = P Dᵀ (D Dᵀ + αI)⁻¹ (or its form
//! regularised toward persistence) from a pseudo-open-loop (POL) sequence,
//! by the fast exact lag-covariance formation and a Cholesky solve in f64.
//!
//! Notation (Fowler et al. 2025, Appendix; docs/science.md): x_k ∈ ℝ^M the POL at frame k; history
//! h_k = [x_k; x_{k−1}; …; x_{k−n+1}] (newest first); horizon τ; target
//! y_k = x_{k+τ}, with fractional τ interpolating x_{k+⌊τ⌋} and x_{k+⌊τ⌋+1}.
//!
//! Block (i, j) of D Dᵀ is Σ_k x_{k−i} x_{k−j}ᵀ: the lag-(j−i) covariance
//! over the sample window shifted by i. Block j of P Dᵀ is Σ_k x_{k+s} x_{k−j}ᵀ
//! (s = ⌊τ⌋, ⌊τ⌋+1): lag s+j over the window shifted by −s. So the lag
//! products 0 … n−1+⌈τ⌉ over one window give every block after sliding it
//! with rank-one boundary updates. One GEMM per lag would cost
//! (n+⌈τ⌉)·2M²N flops instead of the direct (Mn)²N; [`crate::lags`] forms
//! them all together by FFT over tiles of the window, ≈ 4.2·M²N flops.

use crate::lags::lag_products;
pub use crate::law::ControlLaw;
use crate::law::{fractional_offsets, LawSearch};
use faer::{Mat, MatRef, Par};

/// Toward what a large α pulls the filter: the configuration's type, one for
/// the whole system (config, training, filter metadata).
pub use config::Regularisation;

/// What to train.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainingParams {
    /// History length n (frames).
    pub history: usize,
    /// Prediction horizon τ in frames (fractional allowed), > 0.
    pub horizon: f64,
    /// α relative to the mean diagonal of D Dᵀ.
    pub alpha_relative: f64,
    /// Choose α among [`ALPHA_CHOICES`] by held-out validation instead
    /// (`alpha_relative` is then unused; training in modes ignores it).
    pub choose_alpha: bool,
    /// Choose n among the [`HISTORY_CHOICES`] shorter than `history`, and
    /// `history` itself, by held-out validation at the α chosen for
    /// `history` (each shorter n reads the leading block of the same
    /// normal equations: one factorisation and one validation each).
    pub choose_history: bool,
    pub regularisation: Regularisation,
    /// Train on x − mean(x) and add the mean back (ŷ = F h + b).
    pub remove_mean: bool,
    /// Train for the residual of this control law instead of for x_{k+τ}
    /// (see [`ControlLaw`]); the horizon is then the law's latency.
    pub law: Option<ControlLaw>,
    /// Choose the predictor's g and m by replaying the loop on the held-out
    /// frames ([`crate::filter::Filter::choose_law`]; predictor.choose_law).
    pub choose_law: Option<LawSearch>,
    /// A filter is accepted only if its held-out error is below this
    /// fraction of the pure delay's (1: it must beat the delay).
    pub max_score: f64,
    /// Train in the POL's `modes` leading EOFs ([`crate::modal`]; open-loop
    /// training only); 0: in the actuators' space.
    pub modes: usize,
    /// With `modes`: predict each block of this many consecutive modes from
    /// its own modes' history ([`crate::modal::solve_blocks`]); 0: all together.
    pub block_modes: usize,
}

/// The relative α a build chooses among with `choose_alpha` (the scans of
/// docs/science.md found the best between 1e-4 and 1e-3 on the simulated
/// sky): one normal-equation formation, one factorisation each.
pub const ALPHA_CHOICES: [f64; 4] = [1e-5, 1e-4, 1e-3, 1e-2];

/// The histories n a build with `choose_history` tries besides the
/// configured one (those below it): a shorter history reads less noise,
/// a longer one more of the wind's motion.
pub const HISTORY_CHOICES: [usize; 3] = [2, 4, 6];

/// A causal rational filter y = (num/den)·x, den[0] = 1.
struct Rational {
    num: Vec<f64>,
    den: Vec<f64>,
}

impl Rational {
    /// y_k = Σ num_i x_{k−i} − Σ_{i≥1} den_i y_{k−i}, each actuator (row) apart;
    /// zero initial state. `x` is frames × M row-major f32 (a POL record)
    /// minus `mean`; the result is M × frames.
    fn apply(&self, x: &[f32], m: usize, mean: &[f64]) -> Mat<f64> {
        let frames = x.len() / m;
        let mut y = Mat::<f64>::zeros(m, frames);
        for k in 0..frames {
            for (i, &b) in self.num.iter().enumerate() {
                if b == 0.0 || i > k {
                    continue;
                }
                let src = &x[(k - i) * m..(k - i + 1) * m];
                for r in 0..m {
                    y[(r, k)] += b * (src[r] as f64 - mean[r]);
                }
            }
            for (i, &a) in self.den.iter().enumerate().skip(1) {
                if a == 0.0 || i > k {
                    continue;
                }
                for r in 0..m {
                    let prev = y[(r, k - i)];
                    y[(r, k)] -= a * prev;
                }
            }
        }
        y
    }
}

/// Closed-loop training: the transfer functions of the control law a filter can be trained for ("closed-loop training",
/// `predictor.compensate_control_law`):
///
/// ```text
/// c_k = leak·c_{k−1} + g·[(1−m)·r_k + m·(ŷ_k − c_{k−1})],   r_k = x_k − Λ(z)c,
/// ```
///
/// with the latency Λ(z) = (1−f)z^−L + f·z^−(L+1) (L whole frames, f the
/// fraction). Every coefficient is a scalar, so in the z-domain, with
/// A(z) = 1 − a·z⁻¹ + b·Λ(z), a = leak − g·m, b = g·(1−m):
///
/// ```text
/// r = u − F·h̃,   u = (1 − a·z⁻¹)/A · x,   x̃ = g·m·Λ/A · x,
/// ```
///
/// where h̃_k stacks x̃_k … x̃_{k−n+1} as h_k stacks x (a scalar filter commutes
/// with stacking and with F). The residual the loop will measure is therefore
/// linear in F, and F = (U D̃ᵀ + αF0)(D̃ D̃ᵀ + αI)⁻¹ minimises it exactly, for
/// any g, m and leak: the same solve, on two filtered copies of the POL.
/// (This holds while the POL does not depend on the commands: a linear loop,
/// no clipping, a reconstruction that matches the sensor.)
impl ControlLaw {
    /// A(z) = 1 − a·z⁻¹ + b·Λ(z).
    fn denominator(&self) -> Vec<f64> {
        let a = self.leak - self.gain * self.mix;
        let b = self.gain * (1.0 - self.mix);
        let lat = self.latency();
        let mut den = vec![0.0; lat.iter().map(|t| t.0).max().unwrap_or(1).max(1) + 1];
        den[0] = 1.0;
        den[1] -= a;
        for (d, w) in lat {
            den[d] += b * w;
        }
        den
    }

    /// u = (1 − a·z⁻¹)/A · x: the residual the loop measures before the prediction.
    fn target_filter(&self) -> Rational {
        Rational {
            num: vec![1.0, -(self.leak - self.gain * self.mix)],
            den: self.denominator(),
        }
    }

    /// x̃ = g·m·Λ/A · x: the history the prediction acts on, as the loop sees it.
    fn history_filter(&self) -> Rational {
        let lat = self.latency();
        let mut num = vec![0.0; lat.iter().map(|t| t.0).max().unwrap_or(0) + 1];
        for (d, w) in lat {
            num[d] += self.gain * self.mix * w;
        }
        Rational {
            num,
            den: self.denominator(),
        }
    }

    /// Frames until the loop forgets its start (1/A decays below 1e-9 of
    /// its peak), or an error when the law's own recursion does not decay:
    /// an integrator share g·(1−m) the latency makes unstable.
    pub fn settling_frames(&self) -> Result<usize, String> {
        let den = self.denominator();
        let mut y: Vec<f64> = Vec::new();
        let mut peak: f64 = 0.0;
        let mut quiet = 0;
        for k in 0..100_000 {
            let mut v = if k == 0 { 1.0 } else { 0.0 };
            for (i, &a) in den.iter().enumerate().skip(1) {
                if i <= k {
                    v -= a * y[k - i];
                }
            }
            y.push(v);
            peak = peak.max(v.abs());
            quiet = if v.abs() < 1e-9 * peak { quiet + 1 } else { 0 };
            if quiet > den.len() {
                return Ok(k + 1);
            }
        }
        Err(format!(
            "the control law ({self}) does not settle: its integrator share g·(1−m) = {:.3} is unstable at this latency",
            self.gain * (1.0 - self.mix)
        ))
    }

    /// w = (1/A)·x, the one sequence both of [`ControlLaw::sequences`] are
    /// short FIR filters of (M × frames, from a POL record minus `mean`):
    /// what [`normal_law`] forms the normal equations from.
    pub fn common_sequence(&self, x: &[f32], m: usize, mean: &[f64]) -> Mat<f64> {
        Rational {
            num: vec![1.0],
            den: self.denominator(),
        }
        .apply(x, m, mean)
    }

    /// The two filtered copies of a POL record (frames × M, f32) the
    /// closed-loop training regresses: (x̃ for the history, u for the target).
    pub fn sequences(&self, x: &[f32], m: usize, mean: &[f64]) -> (Mat<f64>, Mat<f64>) {
        (
            self.history_filter().apply(x, m, mean),
            self.target_filter().apply(x, m, mean),
        )
    }

    /// The constant b in ŷ = F·h + b that leaves no mean residual when the
    /// POL has mean μ: b = (1 − a)/(g·m)·μ − F(1⊗μ).
    pub fn mean_gain(&self) -> f64 {
        (1.0 - (self.leak - self.gain * self.mix)) / (self.gain * self.mix)
    }
}

/// The sample window: training samples k ∈ [first, first + count).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub first: usize,
    pub count: usize,
}

impl TrainingParams {
    /// Open-loop training of x_{k+τ} from n frames, regularised toward
    /// persistence, the mean kept, any validation score accepted.
    pub fn open_loop(history: usize, horizon: f64, alpha_relative: f64) -> TrainingParams {
        TrainingParams {
            history,
            horizon,
            alpha_relative,
            choose_alpha: false,
            choose_history: false,
            regularisation: Regularisation::Persistence,
            remove_mean: false,
            law: None,
            choose_law: None,
            max_score: 1.0,
            modes: 0,
            block_modes: 0,
        }
    }

    /// The `[predictor]` section of a configuration as training parameters.
    pub fn from_config(cfg: &config::Config) -> TrainingParams {
        let p = &cfg.predictor;
        TrainingParams {
            regularisation: p.regularisation,
            remove_mean: p.remove_mean,
            law: ControlLaw::from_config(cfg).training_target(p.compensate_control_law),
            choose_law: p.choose_law.then(|| LawSearch {
                base: ControlLaw::from_config(cfg),
                max_gain: p.max_gain,
            }),
            max_score: p.max_validation_score,
            choose_alpha: p.choose_alpha && p.modes == 0,
            choose_history: p.choose_history && p.modes == 0,
            modes: p.modes as usize,
            block_modes: p.block_modes as usize,
            ..TrainingParams::open_loop(
                p.history as usize,
                p.horizon(cfg.r#loop.latency_frames),
                p.alpha_relative,
            )
        }
    }

    /// The target as weights on future frames of the target sequence:
    /// y_k = Σ w·x_{k+s} (closed-loop training: y_k = u_k).
    pub fn shifts(&self) -> Vec<(usize, f64)> {
        if self.law.is_some() {
            return vec![(0, 1.0)];
        }
        fractional_offsets(self.horizon)
    }

    /// Frames after a sample that its target needs.
    pub fn lookahead(&self) -> usize {
        self.shifts().iter().map(|s| s.0).max().unwrap_or(0)
    }

    /// Frames at the start that no sample may use: the history, and in
    /// closed-loop training the law's settling (its filters start from rest).
    pub fn lead_in(&self) -> Result<usize, String> {
        let settle = match self.law {
            Some(law) => law.settling_frames()?,
            None => 0,
        };
        Ok(self.history - 1 + settle)
    }

    /// The largest window of samples a sequence of `frames` frames allows.
    pub fn full_window(&self, frames: usize) -> Option<Window> {
        let first = self.lead_in().ok()?;
        let count = frames.checked_sub(first + self.lookahead())?;
        (count > 0).then_some(Window { first, count })
    }
}

/// D Dᵀ (nM × nM) and P Dᵀ (M × nM) for the samples of `window`.
pub struct Normal {
    pub ddt: Mat<f64>,
    pub pdt: Mat<f64>,
}

impl Normal {
    /// The normal equations of the first `n` frames of each history (n no
    /// more than this one's), over the same samples: the leading nM × nM
    /// block of D Dᵀ and the leading nM columns of P Dᵀ, since a history's
    /// newest n frames are the first nM rows of D (test: equal to
    /// [`normal_direct`] at n on the same window).
    pub fn leading(&self, m: usize, n: usize) -> Normal {
        let mn = m * n;
        assert!(
            mn <= self.ddt.nrows(),
            "a leading block no larger than the whole"
        );
        Normal {
            ddt: self.ddt.submatrix(0, 0, mn, mn).to_owned(),
            pdt: self.pdt.submatrix(0, 0, self.pdt.nrows(), mn).to_owned(),
        }
    }

    /// D Dᵀ (nM × nM) and P Dᵀ (M × nM) of zeros, for M actuators and history n.
    fn zeros(m: usize, n: usize) -> Normal {
        Normal {
            ddt: Mat::<f64>::zeros(m * n, m * n),
            pdt: Mat::<f64>::zeros(m, m * n),
        }
    }
}

fn check(x: MatRef<'_, f64>, target: MatRef<'_, f64>, p: &TrainingParams, w: Window) {
    assert!(
        p.history >= 1 && p.horizon > 0.0,
        "history ≥ 1 and horizon > 0"
    );
    assert!(
        w.first + 1 >= p.history,
        "window starts before the history is full"
    );
    assert!(
        x.nrows() == target.nrows() && x.ncols() == target.ncols(),
        "history and target sequences differ in shape"
    );
    assert!(
        w.first + w.count + p.lookahead() <= x.ncols(),
        "window runs past the data"
    );
}

/// The direct formation: build D (from the history sequence `x`) and P (from
/// `target`, the same sequence unless training for a control law)
/// explicitly. Slow; the truth in tests.
pub fn normal_direct(
    x: MatRef<'_, f64>,
    target: MatRef<'_, f64>,
    p: &TrainingParams,
    w: Window,
) -> Normal {
    check(x, target, p, w);
    let (m, n) = (x.nrows(), p.history);
    let d = Mat::<f64>::from_fn(m * n, w.count, |row, col| {
        x[(row % m, w.first + col - row / m)]
    });
    let shifts = p.shifts();
    let y = Mat::<f64>::from_fn(m, w.count, |row, col| {
        let k = w.first + col;
        shifts
            .iter()
            .map(|&(s, wt)| wt * target[(row, k + s)])
            .sum::<f64>()
    });
    Normal {
        ddt: &d * d.transpose(),
        pdt: &y * d.transpose(),
    }
}

/// The fast exact formation (see the module documentation). `target` is the
/// sequence the targets come from: `x` itself, or another sequence (then
/// its cross-lag covariances with x take their own GEMMs; closed-loop
/// training uses [`normal_law`], which needs none).
pub fn normal_fast(
    x: MatRef<'_, f64>,
    target: MatRef<'_, f64>,
    p: &TrainingParams,
    w: Window,
    par: Par,
) -> Normal {
    check(x, target, p, w);
    let (m, n) = (x.nrows(), p.history);
    let k0 = w.first;
    let shifts = p.shifts();
    let same = std::ptr::eq(x.as_ptr(), target.as_ptr())
        && x.row_stride() == target.row_stride()
        && x.col_stride() == target.col_stride();
    let max_lag = n - 1 + shifts.iter().map(|s| s.0).max().unwrap_or(0);
    // Where each lag's products go: products of x with itself, and (when
    // the targets come from another sequence) of the target with x.
    let mut xx: Vec<Vec<Use>> = vec![Vec::new(); max_lag + 1];
    let mut tx: Vec<Vec<Use>> = vec![Vec::new(); max_lag + 1];
    for lag in 0..=max_lag {
        // Window starts at which this lag's covariance is needed, and where it goes.
        if lag < n {
            for i in 0..n - lag {
                xx[lag].push(Use::plain(k0 - i, Block::Gram { i, j: i + lag }, 1.0));
            }
        }
        for &(shift, weight) in &shifts {
            if lag >= shift && lag - shift < n {
                let into = if same { &mut xx } else { &mut tx };
                into[lag].push(Use::plain(
                    k0 + shift,
                    Block::Target { j: lag - shift },
                    weight,
                ));
            }
        }
    }
    let mut normal = Normal::zeros(m, n);
    place_lags(x, x, w.count, &xx, &mut normal, par);
    place_lags(target, x, w.count, &tx, &mut normal, par);
    mirror_gram(&mut normal, m, n);
    normal
}

/// The closed-loop training's normal equations from w = (1/A)·x, the POL
/// through the law's common denominator ([`ControlLaw::common_sequence`]).
/// Both regressed sequences are short FIR filters of w (x̃ = gm·Λ(z)·w,
/// u = (1 − a·z⁻¹)·w), so every block of D̃ D̃ᵀ and U D̃ᵀ is a weighted sum
/// of lag covariances of w alone: its lag products 0 … n + L (13 at
/// n = 10, L = 2, [`crate::lags`]) in place of the cross products of x̃ and u
/// as two sequences.
/// Equal to [`normal_direct`] on [`ControlLaw::sequences`] to rounding (test).
pub fn normal_law(
    w: MatRef<'_, f64>,
    law: &ControlLaw,
    p: &TrainingParams,
    win: Window,
    par: Par,
) -> Normal {
    check(w, w, p, win);
    let (m, n) = (w.nrows(), p.history);
    let k0 = win.first;
    let taps = |r: Rational| -> Vec<(usize, f64)> {
        r.num
            .iter()
            .enumerate()
            .filter(|t| *t.1 != 0.0)
            .map(|(d, &c)| (d, c))
            .collect()
    };
    let (history, target) = (taps(law.history_filter()), taps(law.target_filter()));
    // Σ_k w_{k−a} w_{k−b}ᵀ over the window: the lag-|b−a| product,
    // transposed when b < a.
    let term = |a: usize, b: usize, block: Block, coef: f64| -> (usize, Use) {
        let (lag, start, transpose) = if b >= a {
            (b - a, k0 - a, false)
        } else {
            (a - b, k0 - b, true)
        };
        (
            lag,
            Use {
                start,
                block,
                coef,
                transpose,
            },
        )
    };
    let mut terms: Vec<(usize, Use)> = Vec::new();
    for i in 0..n {
        for j in i..n {
            for &(d, hd) in &history {
                for &(e, he) in &history {
                    terms.push(term(i + d, j + e, Block::Gram { i, j }, hd * he));
                }
            }
        }
        // Block i of U D̃ᵀ: Σ_k u_k x̃_{k−i}ᵀ.
        for &(e, te) in &target {
            for &(d, hd) in &history {
                terms.push(term(e, i + d, Block::Target { j: i }, te * hd));
            }
        }
    }
    assert!(
        terms.iter().all(|(lag, u)| u.start >= *lag),
        "the window starts before the law's taps reach"
    );
    let max_lag = terms.iter().map(|t| t.0).max().unwrap_or(0);
    let mut by_lag: Vec<Vec<Use>> = vec![Vec::new(); max_lag + 1];
    for (lag, u) in terms {
        by_lag[lag].push(u);
    }
    let mut normal = Normal::zeros(m, n);
    place_lags(w, w, win.count, &by_lag, &mut normal, par);
    mirror_gram(&mut normal, m, n);
    normal
}

/// D Dᵀ is symmetric: the blocks below the diagonal are the transposes of
/// those above it, which the formations fill. Each written down its
/// columns (faer is column-major): no strided stores.
fn mirror_gram(normal: &mut Normal, m: usize, n: usize) {
    for i in 0..n {
        for j in i + 1..n {
            let (upper, mut lower) = normal.ddt.as_mut().split_at_row_mut(j * m);
            lower
                .as_mut()
                .submatrix_mut(0, i * m, m, m)
                .copy_from(upper.as_ref().submatrix(i * m, j * m, m, m).transpose());
        }
    }
}

/// Σ_{q=a}^{a+count−1} y_q x_{q−lag}ᵀ for every lag and window start a that
/// `uses_by_lag` names, each added where its use says. The products over one
/// common window come from [`lag_products`] (its FFT where that is cheaper);
/// each lag's product then slides up to its uses' starts by rank-one updates.
fn place_lags(
    y: MatRef<'_, f64>,
    x: MatRef<'_, f64>,
    count: usize,
    uses_by_lag: &[Vec<Use>],
    normal: &mut Normal,
    par: Par,
) {
    let m = x.nrows();
    let used = || {
        uses_by_lag
            .iter()
            .enumerate()
            .filter(|(_, uses)| !uses.is_empty())
    };
    let (Some(max_lag), Some(p0)) = (
        used().map(|(lag, _)| lag).max(),
        used()
            .flat_map(|(lag, uses)| uses.iter().map(move |u| u.start - lag))
            .min(),
    ) else {
        return;
    };
    let products = lag_products(y, x, p0, count, max_lag, par);
    for (lag, (mut s, uses)) in products.into_iter().zip(uses_by_lag).enumerate() {
        let Some(hi) = uses.iter().map(|u| u.start).max() else {
            continue;
        };
        // The product starts at q = p0 + lag.
        for a in p0 + lag..=hi {
            if a > p0 + lag {
                // Slide the window up by one: drop q = a−1, add q = a+count−1.
                rank_one(&mut s, y, x, a - 1, a - 1 - lag, -1.0);
                rank_one(&mut s, y, x, a + count - 1, a + count - 1 - lag, 1.0);
            }
            for u in uses.iter().filter(|u| u.start == a) {
                let mut dst = match u.block {
                    Block::Gram { i, j } => normal.ddt.as_mut().submatrix_mut(i * m, j * m, m, m),
                    Block::Target { j } => normal.pdt.as_mut().submatrix_mut(0, j * m, m, m),
                };
                let src = if u.transpose {
                    s.as_ref().transpose()
                } else {
                    s.as_ref()
                };
                // Down the destination's columns (column-major).
                for c in 0..m {
                    dst.as_mut()
                        .col_mut(c)
                        .iter_mut()
                        .zip(src.col(c).iter())
                        .for_each(|(d, &v)| *d += u.coef * v);
                }
            }
        }
    }
}

/// One place a lag product goes: `coef` × S (Sᵀ when `transpose`), S the
/// product over the window starting at `start`, added into `block`.
#[derive(Clone, Copy)]
struct Use {
    start: usize,
    block: Block,
    coef: f64,
    transpose: bool,
}

impl Use {
    fn plain(start: usize, block: Block, coef: f64) -> Use {
        Use {
            start,
            block,
            coef,
            transpose: false,
        }
    }
}

/// A block of the normal equations: (i, j ≥ i) of D Dᵀ, or j of P Dᵀ.
#[derive(Clone, Copy)]
enum Block {
    Gram { i: usize, j: usize },
    Target { j: usize },
}

/// S += sign · y_a x_bᵀ.
fn rank_one(
    s: &mut Mat<f64>,
    y: MatRef<'_, f64>,
    x: MatRef<'_, f64>,
    a: usize,
    b: usize,
    sign: f64,
) {
    let ya = y.col(a);
    let xb = x.col(b);
    // S += sign·y_a x_bᵀ, column by column.
    for (c, &v) in xb.iter().enumerate() {
        let v = sign * v;
        s.col_mut(c)
            .iter_mut()
            .zip(ya.iter())
            .for_each(|(d, &yr)| *d += yr * v);
    }
}

/// Solve for F (M × nM) from the normal matrices. Returns F and the absolute α.
pub fn solve(normal: &Normal, p: &TrainingParams) -> Result<(Mat<f64>, f64), String> {
    let alpha = absolute_alpha(normal, p);
    let f = solve_regularised(
        normal.ddt.clone(),
        normal.pdt.transpose().to_owned(),
        alpha,
        p.regularisation,
    )?;
    Ok((f, alpha))
}

/// α: `p.alpha_relative` times the mean diagonal of D Dᵀ.
pub fn absolute_alpha(normal: &Normal, p: &TrainingParams) -> f64 {
    let mn = normal.ddt.nrows();
    let mean_diag = (0..mn).map(|i| normal.ddt[(i, i)]).sum::<f64>() / mn as f64;
    p.alpha_relative * mean_diag
}

/// F (rows × cols) from (D Dᵀ + αI) Fᵀ = (P Dᵀ)ᵀ (+ α·F₀ᵀ toward
/// persistence, F₀ = [I 0 …]), given `ddt` = D Dᵀ (cols × cols) and
/// `pdt_t` = (P Dᵀ)ᵀ (cols × rows), by Cholesky. The one solve of the
/// actuators' space ([`solve`]) and of the modal blocks
/// ([`crate::modal::solve_blocks`]).
pub fn solve_regularised(
    mut ddt: Mat<f64>,
    mut pdt_t: Mat<f64>,
    alpha: f64,
    regularisation: Regularisation,
) -> Result<Mat<f64>, String> {
    for i in 0..ddt.nrows() {
        ddt[(i, i)] += alpha;
    }
    if regularisation == Regularisation::Persistence {
        for i in 0..pdt_t.ncols() {
            pdt_t[(i, i)] += alpha;
        }
    }
    let llt = ddt.llt(faer::Side::Lower).map_err(|e| {
        format!("D Dᵀ + αI is not positive definite ({e:?}): raise the regularisation α")
    })?;
    faer::linalg::solvers::SolveCore::solve_in_place_with_conj(
        &llt,
        faer::Conj::No,
        pdt_t.as_mut(),
    );
    Ok(pdt_t.transpose().to_owned())
}

/// The normal equations of `p` summed over `pieces` of `frames(piece)`
/// frames each, `normal(piece, window)` giving one piece's over its full
/// window; pieces too short for a sample are skipped. Returns the sum, the
/// samples and the pieces used.
pub fn sum_over_pieces<T>(
    pieces: &[T],
    frames: impl Fn(&T) -> usize,
    p: &TrainingParams,
    normal: impl Fn(&T, Window) -> Normal,
) -> Option<(Normal, usize, usize)> {
    let mut sum: Option<Normal> = None;
    let (mut samples, mut used) = (0, 0);
    for piece in pieces {
        let Some(window) = p.full_window(frames(piece)) else {
            continue;
        };
        let n = normal(piece, window);
        samples += window.count;
        used += 1;
        sum = Some(match sum {
            None => n,
            Some(s) => Normal {
                ddt: s.ddt + n.ddt,
                pdt: s.pdt + n.pdt,
            },
        });
    }
    sum.map(|n| (n, samples, used))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn random(m: usize, t: usize, seed: u64) -> Mat<f64> {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        Mat::from_fn(m, t, |_, _| StandardNormal.sample(&mut rng))
    }

    fn params(history: usize, horizon: f64) -> TrainingParams {
        TrainingParams::open_loop(history, horizon, 1e-6)
    }

    fn rel_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        let mut num: f64 = 0.0;
        let mut den: f64 = 0.0;
        for c in 0..a.ncols() {
            for r in 0..a.nrows() {
                num = num.max((a[(r, c)] - b[(r, c)]).abs());
                den = den.max(b[(r, c)].abs());
            }
        }
        num / den
    }

    /// The fast formation against the direct one on x's whole window, to
    /// 1e-10 relative; the target is u for closed-loop training, else x.
    fn fast_equals_direct(x: &Mat<f64>, u: &Mat<f64>, p: &TrainingParams, what: &str) {
        let w = p.full_window(x.ncols()).unwrap();
        let target = if p.law.is_some() {
            u.as_ref()
        } else {
            x.as_ref()
        };
        let d = normal_direct(x.as_ref(), target, p, w);
        let f = normal_fast(x.as_ref(), target, p, w, Par::Seq);
        let (e1, e2) = (rel_diff(&f.ddt, &d.ddt), rel_diff(&f.pdt, &d.pdt));
        assert!(e1 < 1e-10 && e2 < 1e-10, "{what}: {e1:e} {e2:e}");
    }

    /// A shorter history's normal equations are the leading block of a
    /// longer one's over the same samples: `leading` of the fast formation
    /// at n = 6 against the direct formation at n = 2 and 4 on the same
    /// window, to 1e-10 relative; open loop and through a control law.
    #[test]
    fn the_leading_block_is_the_normal_equations_of_a_shorter_history() {
        let (m, t) = (5, 400);
        let x = random(m, t, 21);
        let long = params(6, 2.0);
        let w = long.full_window(t).unwrap();
        let whole = normal_fast(x.as_ref(), x.as_ref(), &long, w, Par::Seq);
        for n in [2, 4] {
            let short = params(n, 2.0);
            let direct = normal_direct(x.as_ref(), x.as_ref(), &short, w);
            let lead = whole.leading(m, n);
            let (e1, e2) = (
                rel_diff(&lead.ddt, &direct.ddt),
                rel_diff(&lead.pdt, &direct.pdt),
            );
            assert!(e1 < 1e-10 && e2 < 1e-10, "n = {n}: {e1:e} {e2:e}");
        }
        // Closed-loop training: the law's sequences, the same rule.
        let law = ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix: 0.4,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        };
        let pl = |n: usize| TrainingParams {
            law: Some(law),
            ..params(n, 2.0)
        };
        let record = record_of(&x);
        let mean = vec![0.0; m];
        let w = pl(6).full_window(t).unwrap();
        let seq = law.common_sequence(&record, m, &mean);
        let whole = normal_law(seq.as_ref(), &law, &pl(6), w, Par::Seq);
        let (xt, u) = law.sequences(&record, m, &mean);
        let direct = normal_direct(xt.as_ref(), u.as_ref(), &pl(4), w);
        let lead = whole.leading(m, 4);
        let (e1, e2) = (
            rel_diff(&lead.ddt, &direct.ddt),
            rel_diff(&lead.pdt, &direct.pdt),
        );
        assert!(
            e1 < 1e-10 && e2 < 1e-10,
            "closed loop, n = 4: {e1:e} {e2:e}"
        );
    }

    /// x as a POL record: frame after frame, f32, as the worker stores it.
    fn record_of(x: &Mat<f64>) -> Vec<f32> {
        (0..x.ncols())
            .flat_map(|k| (0..x.nrows()).map(move |r| (k, r)))
            .map(|(k, r)| x[(r, k)] as f32)
            .collect()
    }

    /// `normal_law` on w = x/A against the direct formation on the two
    /// filtered copies x̃ and u, to 1e-10 relative, over the record's whole
    /// window; returns `normal_law`'s.
    fn law_equals_direct(
        record: &[f32],
        m: usize,
        mean: &[f64],
        p: &TrainingParams,
        what: &str,
    ) -> Normal {
        let law = p.law.expect("a control law to train for");
        let (xt, u) = law.sequences(record, m, mean);
        let w = law.common_sequence(record, m, mean);
        let win = p.full_window(record.len() / m).unwrap();
        let d = normal_direct(xt.as_ref(), u.as_ref(), p, win);
        let f = normal_law(w.as_ref(), &law, p, win, Par::Seq);
        let (e1, e2) = (rel_diff(&f.ddt, &d.ddt), rel_diff(&f.pdt, &d.pdt));
        assert!(e1 < 1e-10 && e2 < 1e-10, "{what}: {e1:e} {e2:e}");
        f
    }

    #[test]
    fn fast_formation_equals_direct_to_rounding() {
        let x = random(20, 700, 1);
        // Closed-loop training regresses a second sequence (u) on the history.
        let u = random(20, 700, 3);
        let law = Some(ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix: 1.0,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        });
        for n in 1..=10 {
            for (tau, law) in [(1.0, None), (1.7, None), (2.0, None), (2.0, law)] {
                let p = TrainingParams {
                    law,
                    ..params(n, tau)
                };
                fast_equals_direct(&x, &u, &p, &format!("n = {n}, τ = {tau}, {law:?}"));
            }
        }
    }

    /// Windows long enough that the lag products go by FFT
    /// ([`crate::lags`]): the open-loop, two-sequence and control-law
    /// formations against the direct one at n = 10.
    #[test]
    fn formations_by_fft_equal_direct() {
        use crate::lags::LagMethod;
        let (m, frames) = (20usize, 2_400usize);
        let x = random(m, frames, 21);
        let u = random(m, frames, 22);
        let law = ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix: 0.7,
            latency_frames: 1.6,
            tip_tilt: Default::default(),
        };
        for (tau, law) in [(2.0, None), (1.6, Some(law))] {
            let p = TrainingParams {
                law,
                ..params(10, tau)
            };
            let w = p.full_window(frames).unwrap();
            let method = LagMethod::choose(m, m, w.count, 10 - 1 + p.lookahead());
            assert!(matches!(method, LagMethod::Fft { .. }), "{method:?}");
            fast_equals_direct(&x, &u, &p, &format!("τ = {tau}"));
        }
        let record = record_of(&x);
        let p = TrainingParams {
            law: Some(law),
            ..params(10, law.latency_frames)
        };
        law_equals_direct(&record, m, &vec![0.0; m], &p, "the law's formation");
    }

    /// Closed-loop training from the one sequence w = x/A against the direct
    /// formation on the two filtered copies x̃ and u, for whole and
    /// fractional latencies, several m and every history length.
    #[test]
    fn law_formation_equals_direct_on_the_filtered_sequences() {
        let (m, frames) = (7usize, 900usize);
        let x = random(m, frames, 11);
        let record = record_of(&x);
        let mean: Vec<f64> = (0..m).map(|r| 0.1 * r as f64).collect();
        for (mix, latency) in [(1.0, 2.0), (0.4, 2.0), (0.7, 1.6), (1.0, 2.6), (0.3, 3.0)] {
            let law = ControlLaw {
                gain: 0.5,
                leak: 0.99,
                mix,
                latency_frames: latency,
                tip_tilt: Default::default(),
            };
            for n in [1, 2, 5, 10] {
                let p = TrainingParams {
                    law: Some(law),
                    ..params(n, latency)
                };
                let what = format!("n = {n}, m = {mix}, L = {latency}");
                let f = law_equals_direct(&record, m, &mean, &p, &what);
                // Symmetric to rounding (the solve reads its lower half).
                assert!(rel_diff(&f.ddt, &f.ddt.transpose().to_owned()) < 1e-14);
            }
        }
    }

    /// The z-domain form of the control law against the law itself, run frame
    /// by frame: for any filter F, r_k = u_k − F·h̃_k.
    #[test]
    fn closed_loop_sequences_give_the_residual_the_law_measures() {
        let (m, n, frames) = (3usize, 3usize, 600usize);
        let x = random(m, frames, 5);
        let record = record_of(&x);
        let f = random(m, m * n, 6);
        for (mix, latency) in [(1.0, 2.0), (0.4, 2.0), (0.7, 1.6), (0.3, 3.0)] {
            let law = ControlLaw {
                gain: 0.5,
                leak: 0.99,
                mix,
                latency_frames: latency,
                tip_tilt: Default::default(),
            };
            // The law, frame by frame, from rest.
            let (whole, frac) = (latency.floor() as usize, latency.fract());
            let mut c = vec![vec![0.0f64; m]; frames];
            let mut r = vec![vec![0.0f64; m]; frames];
            for k in 0..frames {
                let cmd = |d: usize, i: usize| if k >= d { c[k - d][i] } else { 0.0 };
                let mut next = vec![0.0; m];
                for i in 0..m {
                    let on_mirror = (1.0 - frac) * cmd(whole, i) + frac * cmd(whole + 1, i);
                    r[k][i] = record[k * m + i] as f64 - on_mirror;
                    // ŷ_k = F h_k, zero history before frame 0.
                    let mut y = 0.0;
                    for j in 0..n.min(k + 1) {
                        for a in 0..m {
                            y += f[(i, j * m + a)] * record[(k - j) * m + a] as f64;
                        }
                    }
                    let prev = cmd(1, i);
                    next[i] = 0.99 * prev + 0.5 * ((1.0 - mix) * r[k][i] + mix * (y - prev));
                }
                c[k] = next;
            }
            let (xt, u) = law.sequences(&record, m, &vec![0.0; m]);
            let mut worst: f64 = 0.0;
            for k in n..frames {
                for i in 0..m {
                    let mut v = u[(i, k)];
                    for j in 0..n {
                        for a in 0..m {
                            v -= f[(i, j * m + a)] * xt[(a, k - j)];
                        }
                    }
                    worst = worst.max((v - r[k][i]).abs());
                }
            }
            assert!(worst < 1e-9, "m = {mix}, L = {latency}: {worst:e}");
            assert!(law.settling_frames().unwrap() < 200, "{mix}");
        }
        // g·(1−m) = 1.2 at a 2-frame latency: the law cannot settle.
        let unstable = ControlLaw {
            gain: 1.5,
            leak: 1.0,
            mix: 0.2,
            latency_frames: 2.0,
            tip_tilt: Default::default(),
        };
        assert!(unstable.settling_frames().is_err());
    }

    #[test]
    fn huge_alpha_tends_to_zero_or_persistence() {
        let x = random(6, 400, 2);
        for (reg, want_identity) in [
            (Regularisation::Zero, false),
            (Regularisation::Persistence, true),
        ] {
            let p = TrainingParams {
                alpha_relative: 1e9,
                regularisation: reg,
                ..params(3, 2.0)
            };
            let w = p.full_window(x.ncols()).unwrap();
            let (f, _) = solve(&normal_fast(x.as_ref(), x.as_ref(), &p, w, Par::Seq), &p).unwrap();
            for r in 0..6 {
                for c in 0..18 {
                    let target = if want_identity && r == c { 1.0 } else { 0.0 };
                    assert!(
                        (f[(r, c)] - target).abs() < 1e-6,
                        "{reg:?} F[{r},{c}] = {}",
                        f[(r, c)]
                    );
                }
            }
        }
    }

    /// x_k = A1 x_{k−1} + A2 x_{k−2} + noise: with n = 2, τ = 1 the learned F is [A1 A2].
    #[test]
    fn learns_a_known_autoregressive_process() {
        // Enough samples that the estimation error (∝ 1/√N) is well below 1%.
        let m = 6;
        let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
        let a1 = Mat::<f64>::from_fn(m, m, |r, c| {
            if r == c {
                0.5
            } else {
                0.3 * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, &mut rng)
                    / m as f64
            }
        });
        let a2 = Mat::<f64>::from_fn(m, m, |r, c| {
            if r == c {
                0.3
            } else {
                0.2 * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, &mut rng)
                    / m as f64
            }
        });
        let t = 400_000;
        let mut x = Mat::<f64>::zeros(m, t);
        for k in 2..t {
            for r in 0..m {
                let mut v: f64 = StandardNormal.sample(&mut rng);
                for c in 0..m {
                    v += a1[(r, c)] * x[(c, k - 1)] + a2[(r, c)] * x[(c, k - 2)];
                }
                x[(r, k)] = v;
            }
        }
        let p = TrainingParams {
            alpha_relative: 1e-9,
            regularisation: Regularisation::Zero,
            ..params(2, 1.0)
        };
        let w = p.full_window(t).unwrap();
        let (f, _) = solve(&normal_fast(x.as_ref(), x.as_ref(), &p, w, Par::Seq), &p).unwrap();
        let mut err: f64 = 0.0;
        let mut norm: f64 = 0.0;
        for r in 0..m {
            for c in 0..m {
                err += (f[(r, c)] - a1[(r, c)]).powi(2) + (f[(r, m + c)] - a2[(r, c)]).powi(2);
                norm += a1[(r, c)].powi(2) + a2[(r, c)].powi(2);
            }
        }
        let rel = (err / norm).sqrt();
        assert!(rel < 0.01, "relative error {rel}");
    }
}
