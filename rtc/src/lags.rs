//! Lag products of two sequences over one window:
//!
//!   S_ℓ = Σ_{p=p0}^{p0+count−1} y_{p+ℓ} x_pᵀ,   ℓ = 0 … L,
//!
//! the building blocks of every normal equation the predictor forms
//! ([`crate::predictor`]). One GEMM per lag costs (L+1)·2·M²·count flops.
//! The products are also L+1 outputs of a correlation in time, so they can
//! share work: cut the window into tiles of b frames, transform each tile of
//! x (zero-padded to N ≥ b + L) and the matching N frames of y by a real
//! FFT, and the product of their spectra at frequency k, summed over the
//! tiles, is one complex M × M GEMM (four real ones of inner size "tiles").
//! The inverse transform at the L+1 lags wanted then gives every S_ℓ at once:
//! about 4·(N/b)·M²·count flops whatever L is, 5.7× fewer than the GEMMs at
//! L = 11 (n = 10, τ = 2). Tiles do not wrap: for t < b and ℓ ≤ L,
//! t + ℓ < N, so the cyclic correlation of the padded tile is the linear one.
//! The inverse transform is one more GEMM: the products of every frequency
//! (2·(N/2+1) real planes) times the (N+2) × (L+1) matrix of its weights.
//! Memory stays bounded: the spectra are kept for a group of tiles at a time,
//! the per-frequency products for a block of rows at a time.
//! All in f64; the result equals the GEMMs' to rounding (tests).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;
use realfft::num_complex::Complex;
use realfft::RealFftPlanner;

/// How [`lag_products`] computes: one GEMM per lag, or by FFT of size N.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LagMethod {
    Gemm,
    Fft { size: usize },
}

/// The spectra of one group of tiles are kept at most this size (bytes),
/// both sequences together: at Keck size (M = 349, l = 60 000, N = 256) the
/// whole window is ≈ 350 MB of spectra, one group.
const SPECTRA_BUDGET_BYTES: usize = 512 << 20;

/// The per-frequency products of one block (rows of y × rows of x) are kept
/// at most this size (bytes) before the inverse transform: 2·(N/2+1)·b_y·b_x
/// values.
const PRODUCTS_BUDGET_BYTES: usize = 128 << 20;

/// Fewer tiles per group make the spectral GEMMs' inner dimension too thin
/// to run near the machine's speed: then one GEMM per lag.
const MIN_GROUP: usize = 16;

/// The tiles a window of `count` frames is cut into at FFT size `size`:
/// each N − L frames long, the last one shorter.
pub fn tiles(count: usize, max_lag: usize, size: usize) -> usize {
    count.div_ceil(size.saturating_sub(max_lag).max(1))
}

/// How [`by_fft`] cuts the work: tiles of spectra per group, and the block
/// of products (rows of y, rows of x) transformed back at a time.
#[derive(Clone, Copy, Debug)]
struct Plan {
    group: usize,
    block_y: usize,
    block_x: usize,
}

fn plan(my: usize, mx: usize, tiles: usize, size: usize) -> Plan {
    let freqs = size / 2 + 1;
    let f = std::mem::size_of::<f64>();
    let group = (SPECTRA_BUDGET_BYTES / (2 * freqs * (mx + my) * f)).clamp(1, tiles);
    // The whole product where it fits, else near-square blocks of equal
    // size (a short last block would run its GEMMs thin).
    let values = (PRODUCTS_BUDGET_BYTES / (2 * freqs * f)).max(1);
    let side = ((values as f64).sqrt() as usize).max(1);
    let (block_y, block_x) = if my * mx <= values {
        (my, mx)
    } else {
        let block_y = my.div_ceil(my.div_ceil(side));
        let block_x = (values / block_y).clamp(1, mx);
        (block_y, mx.div_ceil(mx.div_ceil(block_x)))
    };
    Plan {
        group,
        block_y,
        block_x,
    }
}

impl LagMethod {
    /// The cheaper of the two for these sizes by their flop counts
    /// ([`LagMethod::flops`]), the FFT by a margin of 1.5 (its transforms run
    /// slower than GEMMs). The FFT needs windows of a few tiles, and memory
    /// for thick enough spectral GEMMs (`MIN_GROUP` tiles at a time):
    /// otherwise, GEMMs.
    pub fn choose(my: usize, mx: usize, count: usize, max_lag: usize) -> LagMethod {
        let size = (16 * (max_lag + 1)).next_power_of_two().max(64);
        let fft = LagMethod::Fft { size };
        let tile = size - max_lag;
        let tiles = tiles(count, max_lag, size);
        let thick = plan(my, mx, tiles, size).group >= MIN_GROUP.min(tiles);
        let gemm = LagMethod::Gemm;
        if count >= 4 * tile
            && thick
            && fft.flops(my, mx, count, max_lag) * 1.5 < gemm.flops(my, mx, count, max_lag)
        {
            fft
        } else {
            gemm
        }
    }

    /// The floating-point operations this method spends on the products of
    /// an M_y-row and an M_x-row sequence over `count` frames at lags
    /// 0 … `max_lag`: the GEMMs' 2·M_y·M_x·count per lag; the FFT's spectral
    /// GEMMs (8 per frequency and tile), transforms and inverse.
    pub fn flops(self, my: usize, mx: usize, count: usize, max_lag: usize) -> f64 {
        let lags = (max_lag + 1) as f64;
        let m2 = (my * mx) as f64;
        match self {
            LagMethod::Gemm => 2.0 * lags * m2 * count as f64,
            LagMethod::Fft { size } => {
                let tiles = tiles(count, max_lag, size);
                let group = plan(my, mx, tiles, size).group;
                let (tiles, freqs, n) = (tiles as f64, (size / 2 + 1) as f64, size as f64);
                tiles * 8.0 * freqs * m2
                    + tiles * 5.0 * (mx + my) as f64 * n * n.log2()
                    + (tiles / group as f64).ceil() * 4.0 * freqs * lags * m2
            }
        }
    }
}

/// S_ℓ for ℓ = 0 … `max_lag` (see the module documentation), by the cheaper
/// method ([`LagMethod::choose`]). `y` and `x` have their frames as columns;
/// `y` must hold frames up to p0 + count − 1 + max_lag.
pub fn lag_products(
    y: MatRef<'_, f64>,
    x: MatRef<'_, f64>,
    p0: usize,
    count: usize,
    max_lag: usize,
    par: Par,
) -> Vec<Mat<f64>> {
    let method = LagMethod::choose(y.nrows(), x.nrows(), count, max_lag);
    lag_products_by(method, y, x, p0, count, max_lag, par)
}

/// [`lag_products`] by the method given.
pub fn lag_products_by(
    method: LagMethod,
    y: MatRef<'_, f64>,
    x: MatRef<'_, f64>,
    p0: usize,
    count: usize,
    max_lag: usize,
    par: Par,
) -> Vec<Mat<f64>> {
    assert!(count >= 1, "an empty window");
    assert!(
        p0 + count <= x.ncols() && p0 + count + max_lag <= y.ncols(),
        "the window runs past the data"
    );
    match method {
        LagMethod::Gemm => (0..=max_lag)
            .map(|lag| {
                let mut s = Mat::<f64>::zeros(y.nrows(), x.nrows());
                matmul(
                    s.as_mut(),
                    Accum::Replace,
                    y.subcols(p0 + lag, count),
                    x.subcols(p0, count).transpose(),
                    1.0,
                    par,
                );
                s
            })
            .collect(),
        LagMethod::Fft { size } => {
            let plan = plan(y.nrows(), x.nrows(), tiles(count, max_lag, size), size);
            by_fft(y, x, p0, count, max_lag, size, plan, par)
        }
    }
}

/// The real FFT of each row of `seq`'s frames `from .. from + len`, zero-padded
/// to the plan's size, into `dst`: per frequency k, the real parts of the rows
/// then their imaginary parts.
fn transform_rows(
    fft: &dyn realfft::RealToComplex<f64>,
    seq: MatRef<'_, f64>,
    from: usize,
    len: usize,
    (input, spectrum, scratch): &mut (Vec<f64>, Vec<Complex<f64>>, Vec<Complex<f64>>),
    dst: &mut [f64],
) {
    let rows = seq.nrows();
    for r in 0..rows {
        input.fill(0.0);
        input
            .iter_mut()
            .zip(seq.row(r).subcols(from, len).iter())
            .for_each(|(v, &s)| *v = s);
        fft.process_with_scratch(input, spectrum, scratch)
            .expect("buffers sized by the plan");
        for (k, c) in spectrum.iter().enumerate() {
            dst[2 * k * rows + r] = c.re;
            dst[(2 * k + 1) * rows + r] = c.im;
        }
    }
}

/// A zeroed buffer of `len` values. The spectra and products run to hundreds
/// of MB, touched once per build: in 4 KiB pages their first-touch faults
/// cost a fifth of the formation (perf, 2026-12-21), so on Linux the buffer
/// asks for transparent huge pages (`madvise`; a kernel that declines keeps
/// small pages, the same values).
fn zeroed(len: usize) -> Vec<f64> {
    let mut v = Vec::<f64>::with_capacity(len);
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_mut_ptr() as usize;
        let end = start + len * std::mem::size_of::<f64>();
        let (from, to) = (start.next_multiple_of(HUGE), end / HUGE * HUGE);
        if to > from {
            // SAFETY: advice on whole pages inside this allocation, which is
            // ours and not yet touched; it changes no values.
            unsafe {
                libc::madvise(from as *mut libc::c_void, to - from, libc::MADV_HUGEPAGE);
            }
        }
    }
    v.resize(len, 0.0);
    v
}

/// By FFT of `size`, cut as `plan` says.
#[allow(clippy::too_many_arguments)]
fn by_fft(
    y: MatRef<'_, f64>,
    x: MatRef<'_, f64>,
    p0: usize,
    count: usize,
    max_lag: usize,
    size: usize,
    plan: Plan,
    par: Par,
) -> Vec<Mat<f64>> {
    assert!(
        size > max_lag && size.is_multiple_of(2),
        "the FFT size must be even and exceed the largest lag"
    );
    let (my, mx) = (y.nrows(), x.nrows());
    let lags = max_lag + 1;
    let tile = size - max_lag;
    let tiles = tiles(count, max_lag, size);
    let freqs = size / 2 + 1;
    let fft = RealFftPlanner::<f64>::new().plan_fft_forward(size);
    let Plan {
        group,
        block_y,
        block_x,
    } = plan;
    assert!(
        group >= 1 && block_y >= 1 && block_x >= 1,
        "empty groups or blocks"
    );
    // The inverse transform at the lags wanted, as a matrix: row 2k weighs
    // the real part of frequency k's product, row 2k+1 its imaginary part;
    // the Hermitian pair k, N−k is counted once as twice the real part,
    // k = 0 and N/2 once; 1/N.
    let weights = Mat::<f64>::from_fn(2 * freqs, lags, |row, lag| {
        let k = row / 2;
        let w = if k == 0 || 2 * k == size { 1.0 } else { 2.0 } / size as f64;
        let th = std::f64::consts::TAU * (k * lag) as f64 / size as f64;
        if row % 2 == 0 {
            w * th.cos()
        } else {
            -w * th.sin()
        }
    });
    let mut out: Vec<Mat<f64>> = (0..lags).map(|_| Mat::zeros(my, mx)).collect();
    let mut products = zeroed(2 * freqs * block_y * block_x);
    // Spectra, tile-major: tile t holds, per frequency, the real parts of
    // its rows then the imaginary parts; one group's worth, reused.
    let mut sx_all = zeroed(group.min(tiles) * 2 * freqs * mx);
    let mut sy_all = zeroed(group.min(tiles) * 2 * freqs * my);
    let mut inverse = Mat::<f64>::zeros(block_y * block_x, lags);
    for first in (0..tiles).step_by(group) {
        let n_tiles = group.min(tiles - first);
        let sx = &mut sx_all[..n_tiles * 2 * freqs * mx];
        let sy = &mut sy_all[..n_tiles * 2 * freqs * my];
        sx.par_chunks_mut(2 * freqs * mx)
            .zip(sy.par_chunks_mut(2 * freqs * my))
            .enumerate()
            .for_each_init(
                || {
                    (
                        fft.make_input_vec(),
                        fft.make_output_vec(),
                        fft.make_scratch_vec(),
                    )
                },
                |buffers, (i, (tx, ty))| {
                    let start = (first + i) * tile;
                    let len = tile.min(count - start);
                    transform_rows(&*fft, x, p0 + start, len, buffers, tx);
                    // y over the tile and the L frames its lags reach.
                    transform_rows(&*fft, y, p0 + start, len + max_lag, buffers, ty);
                },
            );
        // Rows `part·rows …` of every tile: one frequency's real or imaginary
        // parts, rows × tiles.
        fn view(s: &[f64], rows: usize, tiles: usize, part: usize) -> MatRef<'_, f64> {
            let stride = s.len() / tiles;
            MatRef::from_column_major_slice_with_stride(&s[part * rows..], rows, tiles, stride)
        }
        for (r0, c0) in (0..my)
            .step_by(block_y)
            .flat_map(|r0| (0..mx).step_by(block_x).map(move |c0| (r0, c0)))
        {
            let (r, c) = (block_y.min(my - r0), block_x.min(mx - c0));
            let plane = r * c;
            for k in 0..freqs {
                let xr = view(sx, mx, n_tiles, 2 * k).subrows(c0, c);
                let xi = view(sx, mx, n_tiles, 2 * k + 1).subrows(c0, c);
                let yr = view(sy, my, n_tiles, 2 * k).subrows(r0, r);
                let yi = view(sy, my, n_tiles, 2 * k + 1).subrows(r0, r);
                let (re, im) = products[2 * k * plane..(2 * k + 2) * plane].split_at_mut(plane);
                let mut re = MatMut::from_column_major_slice_mut(re, r, c);
                let mut im = MatMut::from_column_major_slice_mut(im, r, c);
                // Σ over tiles of ŷ_k x̂_kᴴ = (Yr + iYi)(Xr − iXi)ᵀ.
                matmul(re.as_mut(), Accum::Replace, yr, xr.transpose(), 1.0, par);
                matmul(re.as_mut(), Accum::Add, yi, xi.transpose(), 1.0, par);
                if k == 0 || 2 * k == size {
                    // Real spectra at these two: no imaginary part.
                    im.fill(0.0);
                } else {
                    matmul(im.as_mut(), Accum::Replace, yi, xr.transpose(), 1.0, par);
                    matmul(im.as_mut(), Accum::Add, yr, xi.transpose(), -1.0, par);
                }
            }
            // Back to the lags: one GEMM of the block's spectra by the weights.
            let spectral =
                MatRef::from_column_major_slice(&products[..2 * freqs * plane], plane, 2 * freqs);
            let mut inv = inverse.as_mut().subrows_mut(0, plane);
            matmul(
                inv.as_mut(),
                Accum::Replace,
                spectral,
                weights.as_ref(),
                1.0,
                par,
            );
            for (lag, s) in out.iter_mut().enumerate() {
                let col = inv.as_ref().col(lag);
                let mut dst = s.as_mut().submatrix_mut(r0, c0, r, c);
                for j in 0..c {
                    dst.as_mut()
                        .col_mut(j)
                        .iter_mut()
                        .zip(col.subrows(j * r, r).iter())
                        .for_each(|(d, &v)| *d += v);
                }
            }
        }
    }
    out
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

    /// S_ℓ by its definition, one sum per element.
    fn by_definition(
        y: MatRef<'_, f64>,
        x: MatRef<'_, f64>,
        p0: usize,
        count: usize,
        lag: usize,
    ) -> Mat<f64> {
        Mat::from_fn(y.nrows(), x.nrows(), |i, j| {
            (p0..p0 + count).map(|p| y[(i, p + lag)] * x[(j, p)]).sum()
        })
    }

    fn max_rel(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        let scale = b.norm_max();
        (a - b).norm_max() / scale
    }

    /// The FFT against the definition: a window that is not a whole number of
    /// tiles, y ≠ x with different row counts, every lag, several FFT sizes
    /// (one that leaves a single-frame tile), and the GEMMs alike.
    #[test]
    fn fft_and_gemm_equal_the_definition() {
        let (my, mx) = (5, 3);
        let y = random(my, 260, 1);
        let x = random(mx, 260, 2);
        let (p0, count, max_lag) = (7, 231, 9);
        let truth: Vec<Mat<f64>> = (0..=max_lag)
            .map(|lag| by_definition(y.as_ref(), x.as_ref(), p0, count, lag))
            .collect();
        for method in [
            LagMethod::Gemm,
            LagMethod::Fft { size: 10 },
            LagMethod::Fft { size: 16 },
            LagMethod::Fft { size: 64 },
            LagMethod::Fft { size: 512 },
        ] {
            let got = lag_products_by(method, y.as_ref(), x.as_ref(), p0, count, max_lag, Par::Seq);
            for (lag, (g, t)) in got.iter().zip(&truth).enumerate() {
                let e = max_rel(g, t);
                assert!(e < 1e-12, "{method:?}, lag {lag}: {e:e}");
            }
        }
        // Several groups of tiles (the last one short) and blocks of y's and
        // x's rows (some short), as the memory budgets make at large sizes.
        for (group, block_y, block_x) in [(1, 1, 1), (3, 5, 2), (5, 2, 3), (2, 3, 3)] {
            let plan = Plan {
                group,
                block_y,
                block_x,
            };
            let got = by_fft(
                y.as_ref(),
                x.as_ref(),
                p0,
                count,
                max_lag,
                32,
                plan,
                Par::Seq,
            );
            for (lag, (g, t)) in got.iter().zip(&truth).enumerate() {
                let e = max_rel(g, t);
                assert!(e < 1e-12, "{plan:?}, lag {lag}: {e:e}");
            }
        }
    }

    /// At the predictor's sizes the choice is the FFT, and the same sequence
    /// on both sides (the open-loop case) gives the GEMMs' products.
    #[test]
    fn the_choice_at_predictor_sizes_and_one_sequence() {
        assert!(matches!(
            LagMethod::choose(349, 349, 60_000, 11),
            LagMethod::Fft { .. }
        ));
        assert_eq!(LagMethod::choose(349, 349, 200, 11), LagMethod::Gemm);
        assert_eq!(LagMethod::choose(349, 349, 60_000, 0), LagMethod::Gemm);
        // At HAKA's order the spectra of a group of 16 tiles still fit: the
        // FFT in square blocks; at 16 000 rows they do not: GEMMs.
        assert!(matches!(
            LagMethod::choose(2_724, 2_724, 60_000, 11),
            LagMethod::Fft { .. }
        ));
        assert_eq!(
            LagMethod::choose(16_000, 16_000, 60_000, 11),
            LagMethod::Gemm
        );
        let x = random(40, 3_000, 3);
        let method = LagMethod::choose(40, 40, 2_900, 11);
        assert!(matches!(method, LagMethod::Fft { .. }), "{method:?}");
        let fft = lag_products_by(method, x.as_ref(), x.as_ref(), 50, 2_900, 11, Par::Seq);
        let gemm = lag_products_by(
            LagMethod::Gemm,
            x.as_ref(),
            x.as_ref(),
            50,
            2_900,
            11,
            Par::Seq,
        );
        for (lag, (f, g)) in fft.iter().zip(&gemm).enumerate() {
            let e = max_rel(f, g);
            assert!(e < 1e-12, "lag {lag}: {e:e}");
        }
    }
}
