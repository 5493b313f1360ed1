//! Infinite, never-repeating von Kármán phase screens by row extrusion
//! (Assémat, Wilson & Gendron 2006): a new row X = A·Z + B·b from a stencil Z
//! of existing points, A = C_xz C_zz⁻¹, B Bᵀ = C_xx − A C_zx, b white noise.
//!
//! The stencil is the two rows next to the new edge plus a sparse set of
//! points from rows 4, 8, 16, … back, which carries the large scales (the
//! outer scale is larger than the screen). Because the covariance is
//! isotropic and the four edges are mirror images of one another, one (A, B)
//! serves rows and columns at either end, so a layer can move in any
//! direction. A and B do not depend on r0: a layer scales B by r0^(−5/6).

use crate::turbulence::{von_karman_covariance, NM_PER_RAD};
use faer::{Mat, Side};
use rand::rngs::SmallRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;

/// Extrusion operators for an n×n screen of pixel `dx` and outer scale `l0`,
/// for r0 = 1 m, producing nm of OPD.
pub struct ExtrusionOperator {
    pub n: usize,
    pub dx: f64,
    l0: f64,
    /// Stencil points: (u, v) = (distance in rows from the new edge ≥ 1, position along it).
    stencil: Vec<(usize, usize)>,
    /// n × stencil.len(), row-major (f32: the extrusion is the simulator's
    /// hottest loop, and single precision is far below the screen's noise).
    a: Vec<f32>,
    /// n × n, row-major, nm of OPD per unit white noise at r0 = 1 m.
    b: Vec<f32>,
}

impl ExtrusionOperator {
    pub fn new(n: usize, dx: f64, l0: f64) -> ExtrusionOperator {
        assert!(n >= 8, "screen too small");
        let sparse_step = 8;
        let mut stencil: Vec<(usize, usize)> = Vec::new();
        for u in [1, 2] {
            for v in 0..n {
                stencil.push((u, v));
            }
        }
        let mut u = 4;
        while u <= n {
            let mut v = 0;
            while v < n {
                stencil.push((u, v));
                v += sparse_step;
            }
            if !(n - 1).is_multiple_of(sparse_step) {
                stencil.push((u, n - 1));
            }
            u *= 2;
        }
        let mut table = CovarianceTable::new(n, dx, l0);
        let mut cov = |du: i64, dv: i64| table.get(du, dv);
        let nz = stencil.len();
        // New points at (0, v); stencil points at (−u, v).
        let czz = Mat::<f64>::from_fn(nz, nz, |i, j| {
            let (ui, vi) = stencil[i];
            let (uj, vj) = stencil[j];
            cov(ui as i64 - uj as i64, vi as i64 - vj as i64)
        });
        let cxz = Mat::<f64>::from_fn(n, nz, |i, j| {
            let (uj, vj) = stencil[j];
            cov(uj as i64, i as i64 - vj as i64)
        });
        let cxx = Mat::<f64>::from_fn(n, n, |i, j| cov(0, i as i64 - j as i64));
        // A = C_xz C_zz⁺ through the eigen-decomposition (C_zz is smooth and
        // badly conditioned; drop eigenvalues below 1e-12 of the largest).
        let evd = czz
            .self_adjoint_eigen(Side::Lower)
            .expect("C_zz eigen-decomposition");
        let s = evd.S().column_vector();
        let smax = (0..nz).map(|i| s[i]).fold(0.0f64, f64::max);
        let u_mat = evd.U();
        let inv_s: Vec<f64> = (0..nz)
            .map(|i| if s[i] > 1e-12 * smax { 1.0 / s[i] } else { 0.0 })
            .collect();
        let xu = &cxz * u_mat; // n × nz
        let xu_scaled = Mat::<f64>::from_fn(n, nz, |i, j| xu[(i, j)] * inv_s[j]);
        let a_mat = &xu_scaled * u_mat.transpose();
        let resid = &cxx - &a_mat * cxz.transpose();
        let resid = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (resid[(i, j)] + resid[(j, i)]));
        let evd2 = resid
            .self_adjoint_eigen(Side::Lower)
            .expect("residual covariance eigen-decomposition");
        let s2 = evd2.S().column_vector();
        let u2 = evd2.U();
        let b_mat = Mat::<f64>::from_fn(n, n, |i, j| u2[(i, j)] * s2[j].max(0.0).sqrt());
        let a: Vec<f32> = (0..n)
            .flat_map(|i| (0..nz).map(move |j| (i, j)))
            .map(|(i, j)| a_mat[(i, j)] as f32)
            .collect();
        let b: Vec<f32> = (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| (b_mat[(i, j)] * NM_PER_RAD) as f32)
            .collect();
        ExtrusionOperator {
            n,
            dx,
            l0,
            stencil,
            a,
            b,
        }
    }

    /// `rows` full rows drawn from the exact covariance, for the initial fill.
    fn initial_rows(&self, rows: usize, rng: &mut SmallRng) -> Vec<f64> {
        let n = self.n;
        let m = rows * n;
        let mut table = CovarianceTable::new(n, self.dx, self.l0);
        let c = Mat::<f64>::from_fn(m, m, |i, j| {
            table.get(
                (i / n) as i64 - (j / n) as i64,
                (i % n) as i64 - (j % n) as i64,
            )
        });
        let evd = c
            .self_adjoint_eigen(Side::Lower)
            .expect("initial covariance");
        let s = evd.S().column_vector();
        let u = evd.U();
        let w: Vec<f64> = (0..m).map(|_| StandardNormal.sample(rng)).collect();
        (0..m)
            .map(|i| {
                (0..m)
                    .map(|k| u[(i, k)] * s[k].max(0.0).sqrt() * w[k])
                    .sum::<f64>()
                    * NM_PER_RAD
            })
            .collect()
    }
}

/// Von Kármán covariance at r0 = 1 m by squared integer pixel distance, memoised.
struct CovarianceTable {
    dx: f64,
    l0: f64,
    memo: Vec<f64>,
}

impl CovarianceTable {
    fn new(n: usize, dx: f64, l0: f64) -> CovarianceTable {
        CovarianceTable {
            dx,
            l0,
            memo: vec![f64::NAN; 2 * (n + 1) * (n + 1) + 1],
        }
    }

    fn get(&mut self, du: i64, dv: i64) -> f64 {
        let d2 = (du * du + dv * dv) as usize;
        if self.memo[d2].is_nan() {
            self.memo[d2] = von_karman_covariance((d2 as f64).sqrt() * self.dx, 1.0, self.l0);
        }
        self.memo[d2]
    }
}

/// Which edge a new row or column is added at.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Edge {
    /// New row after the last (y = n); row 0 is dropped.
    Bottom,
    /// New row before the first; the last row is dropped.
    Top,
    /// New column after the last; column 0 is dropped.
    Right,
    /// New column before the first; the last column is dropped.
    Left,
}

/// An n×n screen in nm of OPD, row-major (`data[y * n + x]`), that grows at any edge.
pub struct InfiniteScreen {
    pub n: usize,
    pub data: Vec<f32>,
    op: Arc<ExtrusionOperator>,
    /// r0^(−5/6): scales B for this layer's r0.
    noise_scale: f32,
    rng: SmallRng,
    z: Vec<f32>,
    white: Vec<f32>,
    new_line: Vec<f32>,
    scratch: Vec<f32>,
}

impl InfiniteScreen {
    /// A screen for a layer of Fried parameter `r0` (m, at 500 nm), seeded.
    pub fn new(op: Arc<ExtrusionOperator>, r0: f64, seed: u64) -> InfiniteScreen {
        let n = op.n;
        let mut rng = SmallRng::seed_from_u64(seed);
        let noise_scale = r0.powf(-5.0 / 6.0) as f32;
        // Two exact rows, then extrude across the whole screen twice so that
        // every value is produced by the full stencil.
        let seed_rows = op.initial_rows(2, &mut rng);
        let mut data = vec![0.0f32; n * n];
        for (i, v) in seed_rows.iter().enumerate() {
            // Put the two seed rows at the bottom.
            data[(n - 2) * n + i] = (*v * noise_scale as f64) as f32;
        }
        let mut screen = InfiniteScreen {
            n,
            data,
            noise_scale,
            rng,
            z: vec![0.0; op.stencil.len()],
            white: vec![0.0; n],
            new_line: vec![0.0; n],
            scratch: vec![0.0; n],
            op,
        };
        // While filling, stencil rows beyond the filled part read zeros, which
        // the second pass overwrites.
        for _ in 0..2 * n {
            screen.extrude(Edge::Bottom);
        }
        screen
    }

    /// Flat index of the stencil point (u, v) for an edge.
    #[inline]
    fn index(n: usize, edge: Edge, u: usize, v: usize) -> usize {
        match edge {
            Edge::Bottom => (n - u) * n + v,
            Edge::Top => (u - 1) * n + v,
            Edge::Right => v * n + (n - u),
            Edge::Left => v * n + (u - 1),
        }
    }

    /// Add one row or column at `edge`, dropping the opposite one.
    pub fn extrude(&mut self, edge: Edge) {
        let n = self.n;
        for (k, &(u, v)) in self.op.stencil.iter().enumerate() {
            self.z[k] = self.data[Self::index(n, edge, u, v)];
        }
        for w in self.white.iter_mut() {
            *w = StandardNormal.sample(&mut self.rng);
        }
        // new = A·z + s·B·w, the white noise scaled first so one product each.
        for w in self.white.iter_mut() {
            *w *= self.noise_scale;
        }
        kernels::matvec(&self.op.b, &self.white, &mut self.new_line);
        kernels::matvec(&self.op.a, &self.z, &mut self.scratch);
        for (l, a) in self.new_line.iter_mut().zip(&self.scratch) {
            *l += a;
        }
        match edge {
            Edge::Bottom => {
                self.data.copy_within(n.., 0);
                for v in 0..n {
                    self.data[(n - 1) * n + v] = self.new_line[v];
                }
            }
            Edge::Top => {
                self.data.copy_within(..(n - 1) * n, n);
                for v in 0..n {
                    self.data[v] = self.new_line[v];
                }
            }
            Edge::Right => {
                for y in 0..n {
                    let row = &mut self.data[y * n..(y + 1) * n];
                    row.copy_within(1.., 0);
                    row[n - 1] = self.new_line[y];
                }
            }
            Edge::Left => {
                for y in 0..n {
                    let row = &mut self.data[y * n..(y + 1) * n];
                    row.copy_within(..n - 1, 1);
                    row[0] = self.new_line[y];
                }
            }
        }
    }
}
