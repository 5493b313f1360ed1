//! The EOF predictor in a modal basis, for deformable mirrors of thousands
//! of actuators (Keck's HAKA): the POL x_k ∈ ℝ^M is expressed in its K
//! leading empirical orthogonal functions, y_k = Bᵀ x_k (B: M × K,
//! orthonormal columns, the eigenvectors of the POL covariance with the
//! largest eigenvalues), and the filter is trained on y: F_y (K × nK) from
//! the same normal equations ([`crate::predictor::normal_fast`],
//! [`crate::predictor::solve`]) at K in place of M. In the actuators' space
//! the filter is F = B·F_y·(I_n ⊗ Bᵀ): it reads the history through the K
//! modes and predicts inside their span.
//!
//! Cost at M = 2 800, n = 10, l = 60 000 (12 lags): the lag covariances take
//! 12·K²·l multiply-adds against 12·M²·l in the actuators' space, the solve
//! (nK)³/3 against (nM)³/3; the basis costs one M × M covariance (M²·l) and
//! its eigen-decomposition. With K = M the basis is a rotation and F is the
//! full filter (test); with K < M it is the least-squares filter among
//! those that read and write only the K modes (test: its training residual
//! lies between the full filter's and that of the full filter projected onto
//! the modes).

use crate::predictor::{
    absolute_alpha, normal_fast, solve, solve_regularised, Normal, Regularisation, TrainingParams,
};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, Side};

/// The K leading EOFs of a POL sequence.
pub struct ModalBasis {
    /// M × K, orthonormal columns, by decreasing variance.
    pub modes: Mat<f64>,
    /// The variance of each mode (the covariance's eigenvalues), per sample.
    pub variance: Vec<f64>,
    /// The total variance of the sequence (the covariance's trace), per sample.
    pub total_variance: f64,
}

impl ModalBasis {
    /// The `k` leading EOFs of the columns of `x` (M × T), without removing
    /// a mean (the training removes it before, where asked).
    pub fn leading(x: MatRef<'_, f64>, k: usize, par: Par) -> Result<ModalBasis, String> {
        let (m, t) = (x.nrows(), x.ncols());
        if k == 0 || k > m {
            return Err(format!("{k} modes asked of a POL of {m} actuators"));
        }
        if t == 0 {
            return Err("no POL frames to take modes from".into());
        }
        let mut c = Mat::<f64>::zeros(m, m);
        matmul(
            c.as_mut(),
            Accum::Replace,
            x,
            x.transpose(),
            1.0 / t as f64,
            par,
        );
        let total_variance = (0..m).map(|i| c[(i, i)]).sum();
        let evd = c
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| format!("the POL covariance's eigen-decomposition failed: {e:?}"))?;
        // Ascending: the leading modes are the last columns.
        let s = evd.S().column_vector();
        let u = evd.U();
        let modes = Mat::<f64>::from_fn(m, k, |r, j| u[(r, m - 1 - j)]);
        let variance = (0..k).map(|j| s[m - 1 - j]).collect();
        Ok(ModalBasis {
            modes,
            variance,
            total_variance,
        })
    }

    pub fn actuators(&self) -> usize {
        self.modes.nrows()
    }

    pub fn len(&self) -> usize {
        self.modes.ncols()
    }

    pub fn is_empty(&self) -> bool {
        self.modes.ncols() == 0
    }

    /// The fraction of the variance the modes hold.
    pub fn variance_fraction(&self) -> f64 {
        self.variance.iter().sum::<f64>() / self.total_variance
    }

    /// y = Bᵀ x for every column of `x` (M × T → K × T).
    pub fn project(&self, x: MatRef<'_, f64>, par: Par) -> Mat<f64> {
        let mut y = Mat::<f64>::zeros(self.len(), x.ncols());
        matmul(
            y.as_mut(),
            Accum::Replace,
            self.modes.transpose(),
            x,
            1.0,
            par,
        );
        y
    }

    /// F = B·F_y·(I_n ⊗ Bᵀ): a modal filter (K × nK) in the actuators'
    /// space (M × nM). For tests and small M; the real-time form applies
    /// the three factors.
    pub fn expand(&self, f_y: MatRef<'_, f64>, par: Par) -> Mat<f64> {
        let (m, k) = (self.actuators(), self.len());
        assert_eq!(f_y.nrows(), k, "F_y must have K rows");
        assert_eq!(f_y.ncols() % k, 0, "F_y must be K × nK");
        let n = f_y.ncols() / k;
        let mut bf = Mat::<f64>::zeros(m, n * k);
        matmul(
            bf.as_mut(),
            Accum::Replace,
            self.modes.as_ref(),
            f_y,
            1.0,
            par,
        );
        let mut f = Mat::<f64>::zeros(m, n * m);
        for j in 0..n {
            matmul(
                f.as_mut().submatrix_mut(0, j * m, m, m),
                Accum::Replace,
                bf.as_ref().submatrix(0, j * k, m, k),
                self.modes.transpose(),
                1.0,
                par,
            );
        }
        f
    }

    /// F = B·F_y·(I_n ⊗ Bᵀ) + (I − B·Bᵀ) at lag 0: the modal filter in the
    /// actuators' space, holding the part of x_k outside the modes as it is
    /// (persistence) instead of predicting it zero.
    pub fn expand_with_persistence(&self, f_y: MatRef<'_, f64>, par: Par) -> Mat<f64> {
        let m = self.actuators();
        let mut f = self.expand(f_y, par);
        matmul(
            f.as_mut().submatrix_mut(0, 0, m, m),
            Accum::Add,
            self.modes.as_ref(),
            self.modes.transpose(),
            -1.0,
            par,
        );
        for i in 0..m {
            f[(i, i)] += 1.0;
        }
        f
    }
}

/// A filter trained in a modal basis.
pub struct ModalFilter {
    pub basis: ModalBasis,
    /// K × nK, history newest first, as [`crate::predictor::solve`] gives it.
    pub f: Mat<f64>,
    /// The absolute regularisation used.
    pub alpha: f64,
}

/// Open-loop training of `p` in the `p.modes` leading EOFs of POL `pieces`
/// (each frames × M, row-major by frame; `mean` removed first), for
/// `crate::filter::train_segments`: the basis from all their frames, the
/// normal equations over the pieces in the modes, the whole modal solve or
/// `p.block_modes` blocks of it ([`solve_blocks`], at the whole solve's α),
/// F_y (K × nK; zeros off the blocks). Its filter in the actuators' space is
/// [`ModalBasis::expand_with_persistence`]. Returns it with the samples and
/// pieces used.
pub fn train_pieces(
    pieces: &[&[f32]],
    m: usize,
    mean: &[f64],
    p: &TrainingParams,
    par: Par,
) -> Result<(ModalFilter, usize, usize), String> {
    if p.law.is_some() {
        return Err("training in modes (predictor.modes > 0) is open-loop only: set predictor.compensate_control_law = false".into());
    }
    let k = p.modes;
    let frames: usize = pieces.iter().map(|d| d.len() / m).sum();
    let mut x = Mat::<f64>::zeros(m, frames);
    for (c, frame) in pieces.iter().flat_map(|d| d.chunks_exact(m)).enumerate() {
        for r in 0..m {
            x[(r, c)] = frame[r] as f64 - mean[r];
        }
    }
    let basis = ModalBasis::leading(x.as_ref(), k, par)
        .map_err(|e| format!("{e} (predictor.modes must be at most the actuators)"))?;
    let y = basis.project(x.as_ref(), par);
    drop(x);
    // The pieces' columns of y, for the same normal equations in the modes.
    let mut spans = Vec::with_capacity(pieces.len());
    let mut c = 0;
    for piece in pieces {
        spans.push((c, piece.len() / m));
        c += piece.len() / m;
    }
    let (normal, samples, used) = crate::predictor::sum_over_pieces(
        &spans,
        |&(_, t)| t,
        p,
        |&(c, t), window| {
            let piece = y.as_ref().subcols(c, t);
            normal_fast(piece, piece, p, window, par)
        },
    )
    .ok_or("no complete training sample")?;
    drop(y);
    let (f, alpha) = if p.block_modes == 0 || p.block_modes >= k {
        solve(&normal, p)?
    } else {
        let alpha = absolute_alpha(&normal, p);
        let blocks = solve_blocks(&normal, p.history, p.block_modes, alpha, p.regularisation)?;
        (blocks.dense(), alpha)
    };
    Ok((ModalFilter { basis, f, alpha }, samples, used))
}

/// A modal filter whose modes are predicted in blocks of consecutive modes,
/// each from the history of its own modes alone (CACAO predicts per block of
/// modes this way): Σ b·n·b multiply-adds a frame in place of n·K².
pub struct BlockFilter {
    /// K, the modes in all.
    pub modes: usize,
    pub history: usize,
    /// (first mode, b × n·b: the block's modes from their own history,
    /// newest first, lag-major as in F_y).
    pub blocks: Vec<(usize, Mat<f64>)>,
}

impl BlockFilter {
    /// As a K × nK modal filter, zeros off the blocks.
    pub fn dense(&self) -> Mat<f64> {
        let (k, n) = (self.modes, self.history);
        let mut f = Mat::<f64>::zeros(k, n * k);
        for (a, fb) in &self.blocks {
            let b = fb.nrows();
            for j in 0..n {
                for r in 0..b {
                    for c in 0..b {
                        f[(a + r, j * k + a + c)] = fb[(r, j * b + c)];
                    }
                }
            }
        }
        f
    }

    /// The prediction's multiply-adds a frame.
    pub fn multiply_adds(&self) -> usize {
        self.blocks.iter().map(|(_, f)| f.nrows() * f.ncols()).sum()
    }
}

/// Solve the modal normal equations ([`normal_fast`] on y, K modes, history
/// `history`) for a [`BlockFilter`] of blocks of `block` modes (the last
/// may be shorter), each block's system the rows and columns of its own
/// modes at every lag, with the absolute regularisation `alpha` (that of
/// the whole modal solve, so that one block of K modes is that solve).
pub fn solve_blocks(
    normal: &Normal,
    history: usize,
    block: usize,
    alpha: f64,
    regularisation: Regularisation,
) -> Result<BlockFilter, String> {
    let (k, n) = (normal.pdt.nrows(), history);
    if block == 0 || normal.ddt.nrows() != n * k {
        return Err(format!(
            "blocks of {block} modes of normal equations for {k} modes and history {n}"
        ));
    }
    let mut blocks = Vec::new();
    for a in (0..k).step_by(block) {
        let b = block.min(k - a);
        let index = |c: usize| (c / b) * k + a + c % b;
        let g = Mat::<f64>::from_fn(n * b, n * b, |r, c| normal.ddt[(index(r), index(c))]);
        let rhs = Mat::<f64>::from_fn(n * b, b, |r, c| normal.pdt[(a + c, index(r))]);
        let f = solve_regularised(g, rhs, alpha, regularisation)
            .map_err(|e| format!("modes {a}–{}: {e}", a + b - 1))?;
        blocks.push((a, f));
    }
    Ok(BlockFilter {
        modes: k,
        history: n,
        blocks,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::predictor::{normal_direct, Window};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// A POL with spatial and temporal structure: M actuators on a line,
    /// a few smooth modes with AR(2) dynamics each (their own frequency),
    /// and white noise.
    pub(crate) fn structured(m: usize, t: usize, seed: u64) -> Mat<f64> {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
        let modes = 6;
        let mut state = vec![[0.0f64; 2]; modes];
        let mut x = Mat::<f64>::zeros(m, t);
        for c in 0..t {
            for (q, s) in state.iter_mut().enumerate() {
                let (r, w) = (0.97, 0.05 + 0.04 * q as f64);
                let e: f64 = StandardNormal.sample(&mut rng);
                let next = 2.0 * r * w.cos() * s[0] - r * r * s[1] + e;
                *s = [next, s[0]];
                let amp = 1.0 / (1.0 + q as f64);
                for a in 0..m {
                    let phase = (q + 1) as f64 * std::f64::consts::PI * (a as f64 + 0.5) / m as f64;
                    x[(a, c)] += amp * next * phase.cos();
                }
            }
            for a in 0..m {
                let e: f64 = StandardNormal.sample(&mut rng);
                x[(a, c)] += 0.05 * e;
            }
        }
        // f32 values, as a POL record holds them (train_pieces reads f32).
        Mat::from_fn(m, t, |r, c| x[(r, c)] as f32 as f64)
    }

    pub(crate) fn params(history: usize, alpha_relative: f64) -> TrainingParams {
        TrainingParams::open_loop(history, 2.0, alpha_relative)
    }

    /// [`train_pieces`] on all of `x` (M × T) as one piece, in `k` modes:
    /// the window is the full one, `p.full_window(T)`.
    fn train_modal(x: MatRef<'_, f64>, p: &TrainingParams, k: usize) -> ModalFilter {
        let m = x.nrows();
        let piece: Vec<f32> = (0..x.ncols())
            .flat_map(|c| (0..m).map(move |r| x[(r, c)] as f32))
            .collect();
        let p = TrainingParams { modes: k, ..*p };
        train_pieces(&[&piece], m, &vec![0.0; m], &p, Par::Seq)
            .unwrap()
            .0
    }

    /// ‖P − F D‖² over the window, from the direct formation.
    fn residual(x: MatRef<'_, f64>, f: MatRef<'_, f64>, p: &TrainingParams, w: Window) -> f64 {
        let (m, n) = (x.nrows(), p.history);
        let mut sum = 0.0;
        for col in 0..w.count {
            let k = w.first + col;
            for a in 0..m {
                let mut pred = 0.0;
                for j in 0..n {
                    for b in 0..m {
                        pred += f[(a, j * m + b)] * x[(b, k - j)];
                    }
                }
                let target = x[(a, k + 2)];
                sum += (target - pred).powi(2);
            }
        }
        sum
    }

    fn full_filter(x: MatRef<'_, f64>, p: &TrainingParams, w: Window) -> Mat<f64> {
        solve(&normal_direct(x, x, p, w), p).unwrap().0
    }

    /// With every mode the basis is a rotation of the actuators' space, the
    /// regularisation (toward persistence, relative to the trace) is the
    /// same, and the modal filter is the full one.
    #[test]
    fn all_modes_give_the_full_filter() {
        let (m, n) = (12, 3);
        let x = structured(m, 900, 1);
        let p = params(n, 1e-3);
        let w = p.full_window(x.ncols()).unwrap();
        let full = full_filter(x.as_ref(), &p, w);
        let modal = train_modal(x.as_ref(), &p, m);
        let f = modal.basis.expand(modal.f.as_ref(), Par::Seq);
        let scale = (0..full.ncols())
            .flat_map(|c| (0..m).map(move |r| (r, c)))
            .map(|(r, c)| full[(r, c)].abs())
            .fold(0.0, f64::max);
        let diff = (0..full.ncols())
            .flat_map(|c| (0..m).map(move |r| (r, c)))
            .map(|(r, c)| (full[(r, c)] - f[(r, c)]).abs())
            .fold(0.0, f64::max);
        assert!((modal.basis.variance_fraction() - 1.0).abs() < 1e-12);
        assert!(diff < 1e-9 * scale, "modal {diff} against {scale}");
    }

    /// With fewer modes (and no regularisation to speak of) the modal filter
    /// is the least-squares filter among those that read and write only the
    /// modes: its training residual is at least the full filter's and at
    /// most that of the full filter projected onto the modes, B Bᵀ F
    /// (I ⊗ B Bᵀ), which is one of them.
    #[test]
    fn fewer_modes_lie_between_the_full_and_the_projected_filter() {
        let (m, n) = (16, 3);
        let x = structured(m, 1500, 2);
        let p = params(n, 1e-10);
        let w = p.full_window(x.ncols()).unwrap();
        let full = full_filter(x.as_ref(), &p, w);
        let r_full = residual(x.as_ref(), full.as_ref(), &p, w);
        let mut last = f64::INFINITY;
        for k in [3, 6, 10] {
            let modal = train_modal(x.as_ref(), &p, k);
            let f = modal.basis.expand(modal.f.as_ref(), Par::Seq);
            let r_modal = residual(x.as_ref(), f.as_ref(), &p, w);
            let bbt = &modal.basis.modes * modal.basis.modes.transpose();
            let mut projected = Mat::<f64>::zeros(m, n * m);
            for j in 0..n {
                let block = full.as_ref().submatrix(0, j * m, m, m);
                let pj = &bbt * block * &bbt;
                projected
                    .as_mut()
                    .submatrix_mut(0, j * m, m, m)
                    .copy_from(&pj);
            }
            let r_projected = residual(x.as_ref(), projected.as_ref(), &p, w);
            println!(
                "K = {k}: {:.4} of the variance; residual full {r_full:.2}, modal {r_modal:.2}, projected {r_projected:.2}",
                modal.basis.variance_fraction()
            );
            assert!(r_modal >= r_full * (1.0 - 1e-9), "K = {k}");
            assert!(r_modal <= r_projected * (1.0 + 1e-9), "K = {k}");
            // More modes, a smaller residual.
            assert!(r_modal <= last * (1.0 + 1e-9), "K = {k}");
            last = r_modal;
        }
    }

    /// One block of every mode is the whole modal solve; smaller blocks
    /// give the least-squares filter among the block-diagonal ones: a
    /// training residual (in the modes) at least the whole modal filter's
    /// and at most that of the whole filter with its off-block entries
    /// zeroed.
    #[test]
    fn mode_blocks_lie_between_the_whole_modal_filter_and_its_block_diagonal() {
        let (m, n, k) = (16, 3, 9);
        let x = structured(m, 1500, 4);
        let p = params(n, 1e-8);
        let w = p.full_window(x.ncols()).unwrap();
        let basis = ModalBasis::leading(x.as_ref(), k, Par::Seq).unwrap();
        let y = basis.project(x.as_ref(), Par::Seq);
        let normal = normal_fast(y.as_ref(), y.as_ref(), &p, w, Par::Seq);
        let (whole, alpha) = solve(&normal, &p).unwrap();
        let one = solve_blocks(&normal, n, k, alpha, p.regularisation).unwrap();
        let d = one.dense();
        let diff = (0..n * k)
            .flat_map(|c| (0..k).map(move |r| (r, c)))
            .map(|(r, c)| (d[(r, c)] - whole[(r, c)]).abs())
            .fold(0.0, f64::max);
        assert!(diff < 1e-10, "one block of all modes: {diff}");
        assert_eq!(one.multiply_adds(), n * k * k);
        let r_whole = residual(y.as_ref(), whole.as_ref(), &p, w);
        for block in [1, 2, 4] {
            let f = solve_blocks(&normal, n, block, alpha, p.regularisation).unwrap();
            let r_blocks = residual(y.as_ref(), f.dense().as_ref(), &p, w);
            let mut zeroed = whole.clone();
            for r in 0..k {
                for c in 0..n * k {
                    if r / block != (c % k) / block {
                        zeroed[(r, c)] = 0.0;
                    }
                }
            }
            let r_zeroed = residual(y.as_ref(), zeroed.as_ref(), &p, w);
            println!("blocks of {block}: residual whole {r_whole:.2}, blocks {r_blocks:.2}, zeroed {r_zeroed:.2}");
            assert!(r_blocks >= r_whole * (1.0 - 1e-9), "blocks of {block}");
            assert!(r_blocks <= r_zeroed * (1.0 + 1e-9), "blocks of {block}");
            assert_eq!(f.blocks.len(), k.div_ceil(block));
        }
        assert!(solve_blocks(&normal, n, 0, alpha, p.regularisation).is_err());
    }

    #[test]
    fn a_basis_of_no_modes_or_more_than_m_is_refused() {
        let x = structured(5, 50, 3);
        assert!(ModalBasis::leading(x.as_ref(), 0, Par::Seq).is_err());
        assert!(ModalBasis::leading(x.as_ref(), 6, Par::Seq).is_err());
        let b = ModalBasis::leading(x.as_ref(), 5, Par::Seq).unwrap();
        // Orthonormal, by decreasing variance.
        let g = b.modes.transpose() * &b.modes;
        for i in 0..5 {
            for j in 0..5 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[(i, j)] - want).abs() < 1e-12);
            }
        }
        assert!(b.variance.windows(2).all(|v| v[0] >= v[1]));
    }
}
