//! The real-time form of a filter trained in the POL's K leading modes
//! ([`crate::modal`]): the three factors applied one after another instead
//! of the dense M × nM matrix they make.
//!
//! In the actuators' space the filter is
//! F = P·[B·F_y·(I_n ⊗ Bᵀ) + (I − B·Bᵀ)·E₀], with B the modes (M × K,
//! orthonormal), F_y the modal filter (K × nK, zero off its blocks), E₀ the
//! newest frame of the history and P the projector onto the modes the
//! sensor sees ([`crate::filter::Filter::restrict_outputs`]; I before).
//! With y_j = Bᵀx_j, B' = P·B and P = I − Q⊥Q⊥ᵀ:
//!
//! ŷ_k = x_k − Q⊥(Q⊥ᵀx_k) + B'·(F_y·ỹ_k − y_k) + b,  ỹ_k = [y_k, y_{k−1}, …]
//!
//! which is the dense product to float rounding. A frame costs
//! 2·M·K (the projections, y_k once per frame into a history of y) plus
//! 2·M·r (r = M − rank P) plus Σ_blocks n·b² multiply-adds, against n·M²
//! dense: at HAKA's order (M = 2 724, K = 800, n = 10, blocks of 50) about
//! 8 M against 74 M.

use faer::{Mat, MatRef};

/// A factored filter's factors as they travel ([`Factored::parts`]).
#[derive(Clone, Debug, PartialEq)]
pub struct FactoredParts {
    pub modes: usize,
    pub history: usize,
    pub block: usize,
    /// B, M × K row-major.
    pub basis: Vec<f32>,
    /// Each block's F_y, in order.
    pub blocks: Vec<f32>,
}

/// A block of modes predicted from their own history.
#[derive(Clone, Debug)]
struct Block {
    first: usize,
    size: usize,
    /// size × n·size, row-major; column j·size + c is mode first + c at lag j.
    f: Vec<f32>,
}

/// See the module documentation. All scratch is allocated here: every
/// per-frame method is allocation-free.
#[derive(Clone, Debug)]
pub struct Factored {
    actuators: usize,
    modes: usize,
    history: usize,
    /// Bᵀ, K × M row-major: y = Bᵀx.
    project: Vec<f32>,
    /// B' = P·B, M × K row-major.
    expand: Vec<f32>,
    blocks: Vec<Block>,
    /// Q⊥ (M × r) and Q⊥ᵀ (r × M), row-major; empty while P = I.
    perp: Vec<f32>,
    perp_t: Vec<f32>,
    /// y_k, y_{k−1}, … (n × K, newest first), kept by [`Factored::push`].
    history_y: Vec<f32>,
    /// Scratch: a block's inputs (n × its size), two K-vectors, an r-vector
    /// and Q⊥Q⊥ᵀx (M).
    gathered: Vec<f32>,
    z: Vec<f32>,
    y: Vec<f32>,
    w: Vec<f32>,
    outside: Vec<f32>,
}

impl Factored {
    /// From the modes B (M × K) and the modal filter F_y (K × nK, newest
    /// lag first, as [`crate::modal::train_pieces`] gives it) predicted in
    /// blocks of `block` modes (0: one block of all K). Entries of F_y off
    /// the blocks are not read (they are zero in a block solve).
    pub fn new(modes: MatRef<'_, f64>, f_y: MatRef<'_, f64>, block: usize) -> Factored {
        let (m, k) = (modes.nrows(), modes.ncols());
        assert_eq!(f_y.nrows(), k, "F_y must have K rows");
        assert!(
            k > 0 && f_y.ncols() % k == 0,
            "F_y must be K × nK with K > 0"
        );
        let n = f_y.ncols() / k;
        let block = if block == 0 { k } else { block.min(k) };
        let blocks: Vec<Block> = (0..k)
            .step_by(block)
            .map(|a| {
                let b = block.min(k - a);
                let mut f = vec![0.0f32; b * n * b];
                for r in 0..b {
                    for j in 0..n {
                        for c in 0..b {
                            f[r * n * b + j * b + c] = f_y[(a + r, j * k + a + c)] as f32;
                        }
                    }
                }
                Block {
                    first: a,
                    size: b,
                    f,
                }
            })
            .collect();
        Factored::assemble(
            m,
            k,
            n,
            block,
            (0..k * m).map(|i| modes[(i % m, i / m)] as f32).collect(),
            (0..m * k).map(|i| modes[(i / k, i % k)] as f32).collect(),
            blocks,
        )
    }

    /// The form with its scratch, from Bᵀ (K × M), B (M × K) and the blocks.
    fn assemble(
        m: usize,
        k: usize,
        n: usize,
        block: usize,
        project: Vec<f32>,
        expand: Vec<f32>,
        blocks: Vec<Block>,
    ) -> Factored {
        Factored {
            actuators: m,
            modes: k,
            history: n,
            project,
            expand,
            blocks,
            perp: Vec::new(),
            perp_t: Vec::new(),
            history_y: vec![0.0; n * k],
            gathered: vec![0.0; n * block],
            z: vec![0.0; k],
            y: vec![0.0; k],
            w: Vec::new(),
            outside: vec![0.0; m],
        }
    }

    /// The factors as they travel (a remote trainer's filter, before the
    /// daemon restricts the outputs): K, n, the block size, B (M × K
    /// row-major) and each block's F_y (size × n·size, row-major), blocks
    /// in order. None once restricted ([`Factored::restrict_outputs`]
    /// changed B' and the receiving daemon restricts for its own modes).
    pub fn parts(&self) -> Option<FactoredParts> {
        if !self.perp.is_empty() {
            return None;
        }
        Some(FactoredParts {
            modes: self.modes,
            history: self.history,
            block: self.blocks.first().map_or(self.modes, |b| b.size),
            basis: self.expand.clone(),
            blocks: self
                .blocks
                .iter()
                .flat_map(|b| b.f.iter().copied())
                .collect(),
        })
    }

    /// The inverse of [`Factored::parts`], checked: the sizes must agree.
    pub fn from_parts(actuators: usize, p: &FactoredParts) -> Result<Factored, String> {
        let (m, k, n) = (actuators, p.modes, p.history);
        if k == 0 || k > m || n == 0 || p.block == 0 || p.block > k {
            return Err(format!(
                "factored filter of {k} modes, history {n}, blocks of {}: not a filter for {m} actuators",
                p.block
            ));
        }
        if p.basis.len() != m * k {
            return Err(format!(
                "the modes hold {} values, not {m} × {k}",
                p.basis.len()
            ));
        }
        let sizes: Vec<usize> = (0..k)
            .step_by(p.block)
            .map(|a| p.block.min(k - a))
            .collect();
        let want: usize = sizes.iter().map(|b| b * n * b).sum();
        if p.blocks.len() != want {
            return Err(format!(
                "the blocks hold {} values, not the {want} of {} blocks of {} modes at history {n}",
                p.blocks.len(),
                sizes.len(),
                p.block
            ));
        }
        let mut at = 0;
        let blocks = sizes
            .iter()
            .enumerate()
            .map(|(bi, &b)| {
                let f = p.blocks[at..at + b * n * b].to_vec();
                at += b * n * b;
                Block {
                    first: bi * p.block,
                    size: b,
                    f,
                }
            })
            .collect();
        let project = (0..k * m).map(|i| p.basis[(i % m) * k + i / m]).collect();
        Ok(Factored::assemble(
            m,
            k,
            n,
            p.block,
            project,
            p.basis.clone(),
            blocks,
        ))
    }

    /// B (M × K) and F_y (K × nK) as matrices, for the dense form.
    pub fn factors(&self) -> (Mat<f64>, Mat<f64>) {
        let (m, k, n) = (self.actuators, self.modes, self.history);
        let modes = Mat::<f64>::from_fn(m, k, |i, j| self.expand[i * k + j] as f64);
        let mut f_y = Mat::<f64>::zeros(k, n * k);
        for blk in &self.blocks {
            let (a, b) = (blk.first, blk.size);
            for r in 0..b {
                for j in 0..n {
                    for c in 0..b {
                        f_y[(a + r, j * k + a + c)] = blk.f[r * n * b + j * b + c] as f64;
                    }
                }
            }
        }
        (modes, f_y)
    }

    /// Write the outputs only in the span of `q` (M × c, orthonormal
    /// columns: the controlled modes' thin Q): B' ← P·B', and x_k's own
    /// share P·x_k through the complement Q⊥ (M × (M − c)).
    pub fn restrict_outputs(&mut self, q: MatRef<'_, f64>, q_perp: MatRef<'_, f64>) {
        let (m, k) = (self.actuators, self.modes);
        assert!(q.nrows() == m && q_perp.nrows() == m, "Q must have M rows");
        let b = Mat::<f64>::from_fn(m, k, |i, j| self.expand[i * k + j] as f64);
        let projected = q * (q.transpose() * &b);
        self.expand = (0..m * k)
            .map(|i| projected[(i / k, i % k)] as f32)
            .collect();
        let r = q_perp.ncols();
        self.perp = (0..m * r).map(|i| q_perp[(i / r, i % r)] as f32).collect();
        self.perp_t = (0..r * m).map(|i| q_perp[(i % m, i / m)] as f32).collect();
        self.w = vec![0.0; r];
    }

    /// x_k joins the history: y_k = Bᵀx_k. Allocation-free.
    #[inline]
    pub fn push(&mut self, x: &[f32]) {
        let k = self.modes;
        let len = self.history_y.len();
        self.history_y.copy_within(0..len - k, k);
        kernels::matvec(&self.project, x, &mut self.history_y[..k]);
    }

    /// The history of y from the POL history (n × M, newest first), when
    /// the filter goes into service: n projections. Allocation-free.
    pub fn prime(&mut self, history: &[f32]) {
        let (m, k) = (self.actuators, self.modes);
        for j in 0..self.history {
            kernels::matvec(
                &self.project,
                &history[j * m..(j + 1) * m],
                &mut self.history_y[j * k..(j + 1) * k],
            );
        }
    }

    /// z = Σ_{j≥1} F_y,j y_{k+shift−j}: lags 1…n−1 of the modal history,
    /// for the frame after the newest (`shift` = 1) or the newest itself (0).
    fn lagged(&mut self, shift: usize) {
        let (k, n) = (self.modes, self.history);
        if n == 1 {
            self.z.fill(0.0);
            return;
        }
        for blk in &self.blocks {
            let (a, b) = (blk.first, blk.size);
            for j in 1..n {
                let src = (j - shift) * k + a;
                self.gathered[j * b..(j + 1) * b].copy_from_slice(&self.history_y[src..src + b]);
            }
            kernels::matvec_columns(
                &blk.f,
                n * b,
                b,
                &self.gathered[b..n * b],
                &mut self.z[a..a + b],
            );
        }
    }

    /// out = x − Q⊥(Q⊥ᵀx) + B'·(z + (F_y,0 − I)·y), y = Bᵀx given in self.y.
    fn finish(&mut self, x: &[f32], out: &mut [f32]) {
        let n = self.history;
        for blk in &self.blocks {
            let (a, b) = (blk.first, blk.size);
            let t = &mut self.gathered[..b];
            kernels::matvec_columns(&blk.f, n * b, 0, &self.y[a..a + b], t);
            for ((z, t), y) in self.z[a..a + b].iter_mut().zip(&*t).zip(&self.y[a..a + b]) {
                *z += t - y;
            }
        }
        kernels::matvec(&self.expand, &self.z, out);
        for (o, v) in out.iter_mut().zip(x) {
            *o += v;
        }
        if !self.perp.is_empty() {
            kernels::matvec(&self.perp_t, x, &mut self.w);
            kernels::matvec(&self.perp, &self.w, &mut self.outside);
            for (o, v) in out.iter_mut().zip(&self.outside) {
                *o -= v;
            }
        }
    }

    /// Σ_{j≥1} F_j x_{k+1−j} + bias for the frame after the newest pushed.
    pub fn rest(&mut self, bias: &[f32], out: &mut [f32]) {
        self.lagged(1);
        kernels::matvec(&self.expand, &self.z, out);
        for (o, b) in out.iter_mut().zip(bias) {
            *o += b;
        }
    }

    /// F₀·v (the newest frame's block of F).
    pub fn lag0(&mut self, v: &[f32], out: &mut [f32]) {
        kernels::matvec(&self.project, v, &mut self.y);
        self.z.fill(0.0);
        self.finish(v, out);
    }

    /// ŷ_k = F·h_k + bias for the newest frame pushed, x_k.
    pub fn predict_newest(&mut self, x: &[f32], bias: &[f32], out: &mut [f32]) {
        let k = self.modes;
        self.y.copy_from_slice(&self.history_y[..k]);
        self.lagged(0);
        self.finish(x, out);
        for (o, b) in out.iter_mut().zip(bias) {
            *o += b;
        }
    }

    /// Multiply-adds a frame: the two projections, x's restriction and the blocks.
    pub fn multiply_adds(&self) -> usize {
        self.project.len()
            + self.expand.len()
            + self.perp.len()
            + self.perp_t.len()
            + self.blocks.iter().map(|b| b.f.len()).sum::<usize>()
    }
}
