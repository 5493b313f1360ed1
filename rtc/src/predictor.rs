//! The EOF predictor: training F = P Dᵀ (D Dᵀ + αI)⁻¹ (or its form
//! regularised toward persistence) from a pseudo-open-loop (POL) sequence,
//! by the fast exact lag-covariance formation and a Cholesky solve in f64.
//!
//! Notation (DESIGN.md §3): x_k ∈ ℝ^M the POL at frame k; history
//! h_k = [x_k; x_{k−1}; …; x_{k−n+1}] (newest first); horizon τ; target
//! y_k = x_{k+τ}, with fractional τ interpolating x_{k+⌊τ⌋} and x_{k+⌊τ⌋+1}.
//!
//! Block (i, j) of D Dᵀ is Σ_k x_{k−i} x_{k−j}ᵀ: the lag-(j−i) covariance
//! over the sample window shifted by i. Block j of P Dᵀ is Σ_k x_{k+s} x_{k−j}ᵀ
//! (s = ⌊τ⌋, ⌊τ⌋+1): lag s+j over the window shifted by −s. So one GEMM per
//! lag, 0 … n−1+⌈τ⌉, gives every block after sliding its window with rank-one
//! boundary updates: (n+⌈τ⌉)·2M²N flops instead of (Mn)²N.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

/// Toward what a large α pulls the filter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Regularisation {
    /// F = (P Dᵀ + αF0)(D Dᵀ + αI)⁻¹, F0 = [I 0 … 0]: large α → ŷ_k = x_k.
    Persistence,
    /// The paper's F = P Dᵀ(D Dᵀ + αI)⁻¹: large α → ŷ_k = 0.
    Zero,
}

/// What to train.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainingParams {
    /// History length n (frames).
    pub history: usize,
    /// Prediction horizon τ in frames (fractional allowed), > 0.
    pub horizon: f64,
    /// α relative to the mean diagonal of D Dᵀ.
    pub alpha_relative: f64,
    pub regularisation: Regularisation,
    /// Train on x − mean(x) and add the mean back (ŷ = F h + b).
    pub remove_mean: bool,
    /// Train for the control law instead of for x_{k+τ} itself (see [`LawCompensation`]).
    pub law: Option<LawCompensation>,
    /// A filter is accepted only if its held-out error is below this
    /// fraction of the pure delay's (1: it must beat the delay).
    pub max_score: f64,
}

/// The control law with m > 0 turns the prediction into the command through
/// c_k = carry·c_{k−1} + gain·ŷ_k (+ the integrator share), carry = leak − g·m,
/// gain = g·m: a low-pass that lags the prediction. Training on the target
/// y_k = (x_{k+τ} − carry·x_{k+τ−1}) / gain makes that recursion put x_{k+τ}
/// on the mirror, so a g = 0.5 loop gets the pure predictor's correction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawCompensation {
    pub carry: f64,
    pub gain: f64,
}

impl LawCompensation {
    /// For the law with gain g, leak and mixing factor m (m > 0).
    pub fn for_law(gain: f64, leak: f64, mix: f64) -> LawCompensation {
        LawCompensation {
            carry: leak - gain * mix,
            gain: gain * mix,
        }
    }

    /// The compensation the configuration asks for at mixing factor `mix`
    /// (predictor.compensate_control_law, with the loop's gain and leak).
    pub fn configured(cfg: &config::Config, mix: f64) -> Option<LawCompensation> {
        (cfg.predictor.compensate_control_law && mix > 0.0)
            .then(|| LawCompensation::for_law(cfg.control.gain, cfg.control.leak, mix))
    }
}

impl From<config::RegularisationKind> for Regularisation {
    fn from(kind: config::RegularisationKind) -> Regularisation {
        match kind {
            config::RegularisationKind::Persistence => Regularisation::Persistence,
            config::RegularisationKind::Zero => Regularisation::Zero,
        }
    }
}

/// The sample window: training samples k ∈ [first, first + count).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub first: usize,
    pub count: usize,
}

impl TrainingParams {
    /// The `[predictor]` section of a configuration as training parameters.
    pub fn from_config(cfg: &config::Config) -> TrainingParams {
        let p = &cfg.predictor;
        TrainingParams {
            history: p.history as usize,
            horizon: p.horizon(cfg.control.latency_frames),
            alpha_relative: p.alpha_relative,
            regularisation: p.regularisation.into(),
            remove_mean: p.remove_mean,
            law: LawCompensation::configured(cfg, p.mix),
            max_score: p.max_validation_score,
        }
    }

    /// The target as weights on future frames: y_k = Σ w·x_{k+s}.
    pub fn shifts(&self) -> Vec<(usize, f64)> {
        let t = self.horizon.floor() as usize;
        let phi = self.horizon - t as f64;
        let base: Vec<(usize, f64)> = [(t, 1.0 - phi), (t + 1, phi)]
            .into_iter()
            .filter(|s| s.1 != 0.0)
            .collect();
        let Some(law) = self.law else { return base };
        let mut out: Vec<(usize, f64)> = Vec::new();
        let mut add = |s: usize, w: f64| match out.iter_mut().find(|e| e.0 == s) {
            Some(e) => e.1 += w,
            None => out.push((s, w)),
        };
        for &(s, w) in &base {
            add(s, w / law.gain);
            add(s - 1, -law.carry * w / law.gain);
        }
        out.retain(|e| e.1 != 0.0);
        out
    }

    /// Frames after a sample that its target needs.
    pub fn lookahead(&self) -> usize {
        self.shifts().iter().map(|s| s.0).max().unwrap_or(0)
    }

    /// The largest window of samples a sequence of `frames` frames allows.
    pub fn full_window(&self, frames: usize) -> Option<Window> {
        let first = self.history - 1;
        let count = frames.checked_sub(first + self.lookahead())?;
        (count > 0).then_some(Window { first, count })
    }
}

/// D Dᵀ (nM × nM) and P Dᵀ (M × nM) for the samples of `window`.
pub struct Normal {
    pub ddt: Mat<f64>,
    pub pdt: Mat<f64>,
}

fn check(x: MatRef<'_, f64>, p: &TrainingParams, w: Window) {
    assert!(
        p.history >= 1 && p.horizon > 0.0,
        "history ≥ 1 and horizon > 0"
    );
    assert!(
        w.first + 1 >= p.history,
        "window starts before the history is full"
    );
    assert!(
        w.first + w.count + p.lookahead() <= x.ncols(),
        "window runs past the data"
    );
}

/// The direct formation: build D and P explicitly. Slow; the truth in tests.
pub fn normal_direct(x: MatRef<'_, f64>, p: &TrainingParams, w: Window) -> Normal {
    check(x, p, w);
    let (m, n) = (x.nrows(), p.history);
    let d = Mat::<f64>::from_fn(m * n, w.count, |row, col| {
        x[(row % m, w.first + col - row / m)]
    });
    let shifts = p.shifts();
    let target = Mat::<f64>::from_fn(m, w.count, |row, col| {
        let k = w.first + col;
        shifts
            .iter()
            .map(|&(s, wt)| wt * x[(row, k + s)])
            .sum::<f64>()
    });
    Normal {
        ddt: &d * d.transpose(),
        pdt: &target * d.transpose(),
    }
}

/// The fast exact formation (see the module documentation).
pub fn normal_fast(x: MatRef<'_, f64>, p: &TrainingParams, w: Window, par: Par) -> Normal {
    check(x, p, w);
    let (m, n, count) = (x.nrows(), p.history, w.count);
    let k0 = w.first;
    let shifts = p.shifts();
    let max_lag = n - 1 + shifts.iter().map(|s| s.0).max().unwrap_or(0);
    let mut ddt = Mat::<f64>::zeros(m * n, m * n);
    let mut pdt = Mat::<f64>::zeros(m, m * n);
    let mut s = Mat::<f64>::zeros(m, m);
    for lag in 0..=max_lag {
        // Window starts at which this lag's covariance is needed, and where it goes.
        let mut uses: Vec<(usize, Use)> = Vec::new();
        if lag < n {
            for i in 0..n - lag {
                uses.push((k0 - i, Use::Gram { i, j: i + lag }));
            }
        }
        for &(shift, weight) in &shifts {
            if lag >= shift && lag - shift < n {
                uses.push((
                    k0 + shift,
                    Use::Target {
                        j: lag - shift,
                        weight,
                    },
                ));
            }
        }
        if uses.is_empty() {
            continue;
        }
        let lo = uses.iter().map(|u| u.0).min().unwrap();
        let hi = uses.iter().map(|u| u.0).max().unwrap();
        // S(lo) = Σ_{q=lo}^{lo+count−1} x_q x_{q−lag}ᵀ by one GEMM.
        matmul(
            s.as_mut(),
            Accum::Replace,
            x.subcols(lo, count),
            x.subcols(lo - lag, count).transpose(),
            1.0,
            par,
        );
        for a in lo..=hi {
            if a > lo {
                // Slide the window up by one: drop q = a−1, add q = a+count−1.
                rank_one(&mut s, x, a - 1, a - 1 - lag, -1.0);
                rank_one(&mut s, x, a + count - 1, a + count - 1 - lag, 1.0);
            }
            for (_, u) in uses.iter().filter(|u| u.0 == a) {
                match *u {
                    Use::Gram { i, j } => {
                        for r in 0..m {
                            for c in 0..m {
                                ddt[(i * m + r, j * m + c)] = s[(r, c)];
                                ddt[(j * m + c, i * m + r)] = s[(r, c)];
                            }
                        }
                    }
                    Use::Target { j, weight } => {
                        for r in 0..m {
                            for c in 0..m {
                                pdt[(r, j * m + c)] += weight * s[(r, c)];
                            }
                        }
                    }
                }
            }
        }
    }
    Normal { ddt, pdt }
}

#[derive(Clone, Copy)]
enum Use {
    Gram { i: usize, j: usize },
    Target { j: usize, weight: f64 },
}

/// S += sign · x_a x_bᵀ.
fn rank_one(s: &mut Mat<f64>, x: MatRef<'_, f64>, a: usize, b: usize, sign: f64) {
    let m = x.nrows();
    for c in 0..m {
        let xb = sign * x[(c, b)];
        for r in 0..m {
            s[(r, c)] += x[(r, a)] * xb;
        }
    }
}

/// Solve for F (M × nM) from the normal matrices. Returns F and the absolute α.
pub fn solve(normal: &Normal, p: &TrainingParams) -> Result<(Mat<f64>, f64), String> {
    let (m, mn) = (normal.pdt.nrows(), normal.ddt.nrows());
    let mean_diag = (0..mn).map(|i| normal.ddt[(i, i)]).sum::<f64>() / mn as f64;
    let alpha = p.alpha_relative * mean_diag;
    let mut g = normal.ddt.clone();
    for i in 0..mn {
        g[(i, i)] += alpha;
    }
    // G Fᵀ = Bᵀ with B = P Dᵀ (+ αF0 toward persistence).
    let mut rhs = normal.pdt.transpose().to_owned();
    if p.regularisation == Regularisation::Persistence {
        for i in 0..m {
            rhs[(i, i)] += alpha;
        }
    }
    let llt = g.llt(faer::Side::Lower).map_err(|e| {
        format!("D Dᵀ + αI is not positive definite ({e:?}): raise the regularisation α")
    })?;
    faer::linalg::solvers::SolveCore::solve_in_place_with_conj(&llt, faer::Conj::No, rhs.as_mut());
    Ok((rhs.transpose().to_owned(), alpha))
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
        TrainingParams {
            history,
            horizon,
            alpha_relative: 1e-6,
            regularisation: Regularisation::Persistence,
            remove_mean: false,
            law: None,
            max_score: 1.0,
        }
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

    #[test]
    fn fast_formation_equals_direct_to_rounding() {
        let x = random(20, 700, 1);
        let law = Some(LawCompensation::for_law(0.5, 0.99, 1.0));
        for n in 1..=10 {
            for (tau, law) in [
                (1.0, None),
                (1.7, None),
                (2.0, None),
                (1.7, law),
                (2.0, law),
            ] {
                let p = TrainingParams {
                    law,
                    ..params(n, tau)
                };
                let w = p.full_window(x.ncols()).unwrap();
                let d = normal_direct(x.as_ref(), &p, w);
                let f = normal_fast(x.as_ref(), &p, w, Par::Seq);
                let (e1, e2) = (rel_diff(&f.ddt, &d.ddt), rel_diff(&f.pdt, &d.pdt));
                assert!(
                    e1 < 1e-10 && e2 < 1e-10,
                    "n = {n}, τ = {tau}, {law:?}: {e1:e} {e2:e}"
                );
            }
        }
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
            let (f, _) = solve(&normal_fast(x.as_ref(), &p, w, Par::Seq), &p).unwrap();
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
        let (f, _) = solve(&normal_fast(x.as_ref(), &p, w, Par::Seq), &p).unwrap();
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
