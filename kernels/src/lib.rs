//! Allocation-free numeric kernels shared by the simulator and the
//! pipeline. The dot product uses many independent accumulators (floating
//! point addition is not reassociated by the compiler, so one accumulator
//! would serialise on its latency) and is compiled twice: for the baseline
//! x86-64 and for AVX2+FMA, chosen at run time.

use std::sync::OnceLock;

type DotF32 = fn(&[f32], &[f32]) -> f32;

#[inline(always)]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 32;
    let n = a.len().min(b.len());
    let mut acc = [0.0f32; L];
    let chunks = n / L;
    for c in 0..chunks {
        let (x, y) = (&a[c * L..c * L + L], &b[c * L..c * L + L]);
        for l in 0..L {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = 0.0;
    for i in chunks * L..n {
        s += a[i] * b[i];
    }
    let mut half = L;
    while half > 1 {
        half /= 2;
        for l in 0..half {
            acc[l] += acc[l + half];
        }
    }
    acc[0] + s
}

fn dot_generic(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2_inner(a: &[f32], b: &[f32]) -> f32 {
    dot_lanes(a, b)
}

#[cfg(target_arch = "x86_64")]
fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    // SAFETY: only selected after is_x86_feature_detected!("avx2") and ("fma").
    unsafe { dot_avx2_inner(a, b) }
}

fn select() -> DotF32 {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        return dot_avx2;
    }
    dot_generic
}

static DOT: OnceLock<DotF32> = OnceLock::new();

/// Σ a_i b_i over the common length. Call [`init`] once at start-up so the
/// first real-time call does not pay for the feature detection.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    (DOT.get_or_init(select))(a, b)
}

/// Detect the CPU's features now (allocation-free afterwards).
pub fn init() {
    let _ = DOT.get_or_init(select);
}

/// y = M·x for a row-major `rows × x.len()` matrix.
#[inline]
pub fn matvec(m: &[f32], x: &[f32], y: &mut [f32]) {
    let cols = x.len();
    debug_assert_eq!(m.len(), cols * y.len());
    for (yi, row) in y.iter_mut().zip(m.chunks_exact(cols)) {
        *yi = dot(row, x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_matches_a_plain_sum_for_every_length() {
        for n in [0usize, 1, 7, 31, 32, 33, 100, 1000] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            assert!(
                (dot(&a, &b) as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()),
                "n = {n}"
            );
            assert!((dot_generic(&a, &b) as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()));
        }
    }
}
