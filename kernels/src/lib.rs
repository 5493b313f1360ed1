//! Allocation-free numeric kernels shared by the simulator and the
//! pipeline. The dot product uses many independent accumulators (floating
//! point addition is not reassociated by the compiler, so one accumulator
//! would serialise on its latency) and is compiled twice: for the baseline
//! x86-64 and for AVX2+FMA, chosen at run time. The mat-vec works on four
//! rows at a time with AVX2+FMA intrinsics (one load of x serves four rows),
//! 4.6× the row-by-row dot products on the 349 × 488 reconstructor here.
//!
//! What it must never do: allocate or lock (the real-time step calls it),
//! or be compiled for `target-cpu=native` (the binary runs on any x86-64).

use std::sync::OnceLock;

/// Whether this CPU runs AVX2 and FMA (the result is cached by std after
/// the first call, which allocates nothing).
#[inline]
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Compile a function's body twice, for the baseline target and for
/// AVX2+FMA, and pick one at run time: plain loops over slices then
/// vectorise eight lanes wide where the CPU has them. The body must be
/// safe code; the arguments are passed through unchanged.
///
/// ```
/// kernels::simd! {
///     /// dst += α·src
///     pub fn axpy_example(dst: &mut [f32], alpha: f32, src: &[f32]) {
///         for (d, s) in dst.iter_mut().zip(src) {
///             *d += alpha * s;
///         }
///     }
/// }
/// let mut d = [1.0f32; 3];
/// axpy_example(&mut d, 2.0, &[1.0, 2.0, 3.0]);
/// assert_eq!(d, [3.0, 5.0, 7.0]);
/// ```
#[macro_export]
macro_rules! simd {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[inline]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn generic($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                generic($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if $crate::has_avx2_fma() {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                return unsafe { avx2($($arg),*) };
            }
            generic($($arg),*)
        }
    };
}

simd! {
    /// dst += α·src over the common length.
    pub fn axpy(dst: &mut [f32], alpha: f32, src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += alpha * s;
        }
    }
}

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

/// Four 8-lane accumulators (32 products in flight hide the FMA latency).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2_inner(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut i = 0;
    while i + 32 <= n {
        for (k, acc) in acc.iter_mut().enumerate() {
            let o = i + 8 * k;
            *acc = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(o)), _mm256_loadu_ps(pb.add(o)), *acc);
        }
        i += 32;
    }
    while i + 8 <= n {
        acc[0] = _mm256_fmadd_ps(
            _mm256_loadu_ps(pa.add(i)),
            _mm256_loadu_ps(pb.add(i)),
            acc[0],
        );
        i += 8;
    }
    let v = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    let mut s = hsum256(v);
    while i < n {
        s += *pa.add(i) * *pb.add(i);
        i += 1;
    }
    s
}

/// The sum of the eight lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn hsum256(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_add_ps(lo, hi);
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
    _mm_cvtss_f32(s)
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
    let _ = MATVEC.get_or_init(select_matvec);
}

/// y = M·x for a row-major `rows × x.len()` matrix.
#[inline]
pub fn matvec(m: &[f32], x: &[f32], y: &mut [f32]) {
    matvec_columns(m, x.len(), 0, x, y)
}

/// Bring `data` into the cache ahead of use (a hint; no effect on results).
/// The pipeline calls it between frames for the matrices the next frame's
/// critical path reads, after the larger between-frames product has pushed
/// them out.
#[inline]
pub fn prefetch<T>(data: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let p = data.as_ptr() as *const i8;
        let bytes = std::mem::size_of_val(data);
        let mut off = 0;
        while off < bytes {
            // SAFETY: prefetch is a hint and never faults; the address is in `data`.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.add(off)) };
            off += 64;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = data;
}

type MatvecF32 = fn(&[f32], usize, usize, &[f32], &mut [f32]);
static MATVEC: OnceLock<MatvecF32> = OnceLock::new();

/// y = M[:, offset .. offset + x.len()]·x for a row-major matrix whose rows
/// are `stride` long: a block of columns without copying it out.
#[inline]
pub fn matvec_columns(m: &[f32], stride: usize, offset: usize, x: &[f32], y: &mut [f32]) {
    let cols = x.len();
    // Checked arithmetic: a wrapped sum or product must not pass the check
    // the unsafe kernels rely on.
    let columns_fit = offset.checked_add(cols).is_some_and(|end| end <= stride);
    let rows_fit = stride.checked_mul(y.len()) == Some(m.len());
    assert!(
        columns_fit && rows_fit,
        "matvec_columns: columns {offset}..+{cols} of a {}-long matrix of {} rows by {stride}",
        m.len(),
        y.len()
    );
    (MATVEC.get_or_init(select_matvec))(m, stride, offset, x, y)
}

fn matvec_generic(m: &[f32], stride: usize, offset: usize, x: &[f32], y: &mut [f32]) {
    let cols = x.len();
    for (yi, row) in y.iter_mut().zip(m.chunks_exact(stride)) {
        *yi = dot(&row[offset..offset + cols], x);
    }
}

/// Four rows at a time: each load of x serves four rows, and eight
/// independent accumulators hide the FMA latency. Bounds were checked by
/// the caller ([`matvec_columns`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn matvec_avx2_inner(m: &[f32], stride: usize, offset: usize, x: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::_mm256_loadu_ps;
    rows_by_four(
        m.as_ptr(),
        stride,
        offset,
        x,
        y,
        |p| _mm256_loadu_ps(p),
        |v| v,
    );
}

/// y = M[:, offset ..]·x, four rows at a time, for a matrix of elements `T`
/// that `load` turns into eight f32 lanes (and `one` one at a time): the
/// loop both [`matvec`] and [`matvec_f16`] run. The caller checked that
/// every row lies inside the matrix.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_by_four<T: Copy>(
    m: *const T,
    stride: usize,
    offset: usize,
    x: &[f32],
    y: &mut [f32],
    load: impl Fn(*const T) -> std::arch::x86_64::__m256,
    one: impl Fn(T) -> f32,
) {
    use std::arch::x86_64::*;
    let cols = x.len();
    let rows = y.len();
    let xp = x.as_ptr();
    let row_dot = |p: *const T, c: usize, mut s: f32| {
        for j in c..cols {
            s += one(*p.add(j)) * *xp.add(j);
        }
        s
    };
    let mut r = 0;
    while r + 4 <= rows {
        let p: [*const T; 4] = std::array::from_fn(|i| m.add((r + i) * stride + offset));
        let mut a = [_mm256_setzero_ps(); 4];
        let mut b = [_mm256_setzero_ps(); 4];
        let mut c = 0;
        while c + 16 <= cols {
            let x0 = _mm256_loadu_ps(xp.add(c));
            let x1 = _mm256_loadu_ps(xp.add(c + 8));
            for i in 0..4 {
                a[i] = _mm256_fmadd_ps(load(p[i].add(c)), x0, a[i]);
                b[i] = _mm256_fmadd_ps(load(p[i].add(c + 8)), x1, b[i]);
            }
            c += 16;
        }
        if c + 8 <= cols {
            let x0 = _mm256_loadu_ps(xp.add(c));
            for i in 0..4 {
                a[i] = _mm256_fmadd_ps(load(p[i].add(c)), x0, a[i]);
            }
            c += 8;
        }
        for i in 0..4 {
            *y.get_unchecked_mut(r + i) = row_dot(p[i], c, hsum256(_mm256_add_ps(a[i], b[i])));
        }
        r += 4;
    }
    for i in r..rows {
        *y.get_unchecked_mut(i) = row_dot(m.add(i * stride + offset), 0, 0.0);
    }
}

#[cfg(target_arch = "x86_64")]
fn matvec_avx2(m: &[f32], stride: usize, offset: usize, x: &[f32], y: &mut [f32]) {
    // SAFETY: only selected after is_x86_feature_detected!("avx2") and ("fma");
    // matvec_columns checked that every row slice lies inside `m`.
    unsafe { matvec_avx2_inner(m, stride, offset, x, y) }
}

fn select_matvec() -> MatvecF32 {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        return matvec_avx2;
    }
    matvec_generic
}

/// y = M·x for a row-major `rows × x.len()` matrix stored in half
/// precision (IEEE binary16: 11 significant bits, relative rounding
/// 2⁻¹¹ ≈ 4.9e-4 per element), summed in f32: half the bytes of
/// [`matvec`], so a matrix twice as large stays in the same cache.
#[inline]
pub fn matvec_f16(m: &[half::f16], x: &[f32], y: &mut [f32]) {
    let cols = x.len();
    assert!(m.len() == cols * y.len(), "M must be y.len() × x.len()");
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() && std::is_x86_feature_detected!("f16c") {
        // SAFETY: AVX2, FMA and F16C checked just above; the shape was checked.
        unsafe { matvec_f16_avx2(m, x, y) };
        return;
    }
    for (yi, row) in y.iter_mut().zip(m.chunks_exact(cols)) {
        *yi = row.iter().zip(x).map(|(a, b)| a.to_f32() * b).sum();
    }
}

/// Four rows at a time as in [`matvec`], eight halves converted per load.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn matvec_f16_avx2(m: &[half::f16], x: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    rows_by_four(
        m.as_ptr() as *const u16,
        x.len(),
        0,
        x,
        y,
        |p| _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)),
        |h| half::f16::from_bits(h).to_f32(),
    );
}

/// f32 → bfloat16 bits, rounded to nearest, ties to even (as
/// `half::bf16::from_f32`; a NaN stays a quiet NaN). Branch-free, so the
/// packing loop vectorises.
#[inline(always)]
fn round_bf16(v: f32) -> u32 {
    let b = v.to_bits();
    let rounded = (b + 0x7FFF + ((b >> 16) & 1)) >> 16;
    let nan = (b & 0x7FFF_FFFF) > 0x7F80_0000;
    if nan {
        (b >> 16) | 0x40
    } else {
        rounded
    }
}

simd! {
    /// The whole groups of sixteen columns of one row into their eight
    /// words each ([`Bf16Matrix`]'s layout).
    fn pack_bf16_groups(words: &mut [u32], row: &[f32]) {
        for (group, src) in words.chunks_exact_mut(8).zip(row.chunks_exact(16)) {
            for w in 0..8 {
                group[w] = round_bf16(src[w]) | (round_bf16(src[w + 8]) << 16);
            }
        }
    }
}

/// A row-major matrix in bfloat16 (f32's exponent, 8 significant bits:
/// relative rounding 2⁻⁹ ≈ 2e-3 per element), half the bytes of f32, packed
/// so that AVX2 widens sixteen elements with one shift and one mask and no
/// conversion instruction: in each group of sixteen columns c … c+15, word w
/// holds column c+w in its low half and column c+8+w in its high half (a
/// last partial group is padded with zeros).
#[derive(Clone, Debug, Default)]
pub struct Bf16Matrix {
    rows: usize,
    cols: usize,
    /// Words per row: eight per group of sixteen columns.
    stride: usize,
    data: Vec<u32>,
}

impl Bf16Matrix {
    /// A `rows × cols` matrix of zeros (allocates; [`Bf16Matrix::pack`] does not).
    pub fn new(rows: usize, cols: usize) -> Bf16Matrix {
        let stride = cols.div_ceil(16) * 8;
        Bf16Matrix {
            rows,
            cols,
            stride,
            data: vec![0; rows * stride],
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Where column `c` of a row lives: (word, high half?).
    fn slot(c: usize) -> (usize, bool) {
        let (group, w) = (c / 16, c % 16);
        (group * 8 + w % 8, w >= 8)
    }

    /// Round the row-major f32 matrix `m` (rows × cols) to nearest into this one.
    pub fn pack(&mut self, m: &[f32]) {
        assert_eq!(m.len(), self.rows * self.cols, "M must be rows × cols");
        if self.cols == 0 {
            return;
        }
        // One pass, word by word, without per-element index arithmetic: the
        // pipeline repacks K on the real-time thread when a filter or the
        // law changes (0.2 M elements at Keck size).
        let cols = self.cols;
        let full = cols / 16;
        let at = |row: &[f32], c: usize| if c < cols { round_bf16(row[c]) } else { 0 };
        for (row, words) in m
            .chunks_exact(cols)
            .zip(self.data.chunks_exact_mut(self.stride))
        {
            pack_bf16_groups(words, row);
            if full * 8 < words.len() {
                let c = 16 * full;
                for (w, d) in words[full * 8..].iter_mut().enumerate() {
                    *d = at(row, c + w) | at(row, c + 8 + w) << 16;
                }
            }
        }
    }

    /// Element (r, c) as the products read it.
    pub fn get(&self, r: usize, c: usize) -> f32 {
        assert!(r < self.rows && c < self.cols);
        let (w, high) = Self::slot(c);
        let word = self.data[r * self.stride + w];
        f32::from_bits(if high { word & 0xFFFF_0000 } else { word << 16 })
    }

    /// The packed words, for [`prefetch`].
    pub fn words(&self) -> &[u32] {
        &self.data
    }

    /// y = M·x, summed in f32 (the f32 product of the rounded matrix).
    pub fn matvec(&self, x: &[f32], y: &mut [f32]) {
        assert!(
            x.len() == self.cols && y.len() == self.rows,
            "x must have cols and y rows elements"
        );
        #[cfg(target_arch = "x86_64")]
        if has_avx2_fma() {
            // SAFETY: AVX2 and FMA checked just above; the shapes were checked.
            unsafe { self.matvec_avx2(x, y) };
            return;
        }
        for (r, yr) in y.iter_mut().enumerate() {
            *yr = (0..self.cols).map(|c| self.get(r, c) * x[c]).sum();
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn matvec_avx2(&self, x: &[f32], y: &mut [f32]) {
        use std::arch::x86_64::*;
        let (cols, stride) = (self.cols, self.stride);
        let xp = x.as_ptr();
        let high_mask = _mm256_set1_epi32(0xFFFF_0000u32 as i32);
        let widen = |p: *const u32| {
            let v = _mm256_loadu_si256(p as *const __m256i);
            (
                _mm256_castsi256_ps(_mm256_slli_epi32::<16>(v)),
                _mm256_castsi256_ps(_mm256_and_si256(v, high_mask)),
            )
        };
        let full = cols / 16;
        // The columns after the full groups and the low half of a partial one.
        let tail = |r: usize, from: usize| -> f32 {
            (from..cols).map(|c| self.get(r, c) * *xp.add(c)).sum()
        };
        let mut r = 0;
        while r < self.rows {
            let rows = (self.rows - r).min(4);
            // Fewer than four rows left: the missing ones repeat the last
            // (read, never stored).
            let p: [*const u32; 4] =
                std::array::from_fn(|i| self.data.as_ptr().add((r + i.min(rows - 1)) * stride));
            let mut a = [_mm256_setzero_ps(); 4];
            let mut b = [_mm256_setzero_ps(); 4];
            for g in 0..full {
                let x0 = _mm256_loadu_ps(xp.add(16 * g));
                let x1 = _mm256_loadu_ps(xp.add(16 * g + 8));
                for i in 0..4 {
                    let (lo, hi) = widen(p[i].add(8 * g));
                    a[i] = _mm256_fmadd_ps(lo, x0, a[i]);
                    b[i] = _mm256_fmadd_ps(hi, x1, b[i]);
                }
            }
            let mut c = 16 * full;
            if c + 8 <= cols {
                // A partial group of eight or more: its low halves whole.
                let x0 = _mm256_loadu_ps(xp.add(c));
                for i in 0..4 {
                    let (lo, _) = widen(p[i].add(8 * full));
                    a[i] = _mm256_fmadd_ps(lo, x0, a[i]);
                }
                c += 8;
            }
            for i in 0..rows {
                *y.get_unchecked_mut(r + i) = hsum256(_mm256_add_ps(a[i], b[i])) + tail(r + i, c);
            }
            r += rows;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bounds whose sum or product wraps around are refused, not passed to
    /// the unsafe kernel: an offset near usize::MAX, and a stride whose
    /// product with the row count wraps to the matrix's length.
    #[test]
    fn matvec_columns_refuses_bounds_that_wrap() {
        let m = vec![1.0f32; 8];
        let x = vec![1.0f32; 4];
        let mut y = vec![0.0f32; 2];
        let wrapped_offset = std::panic::catch_unwind(|| {
            let mut y = [0.0f32; 2];
            matvec_columns(&m, 4, usize::MAX - 1, &x, &mut y);
        });
        assert!(
            wrapped_offset.is_err(),
            "offset + columns wrapped and passed"
        );
        // 2 rows × (2⁶³ + 4) wraps to 8 = m.len().
        let stride = (1usize << 63) + 4;
        let wrapped_rows = std::panic::catch_unwind(|| {
            let mut y = [0.0f32; 2];
            matvec_columns(&m, stride, 0, &x, &mut y);
        });
        assert!(wrapped_rows.is_err(), "stride × rows wrapped and passed");
        matvec_columns(&m, 4, 0, &x, &mut y);
        assert_eq!(y, [4.0, 4.0]);
    }

    #[test]
    fn matvec_matches_a_plain_sum_for_odd_shapes() {
        for (rows, cols, stride, offset) in [
            (1, 1, 1, 0),
            (5, 7, 9, 2),
            (9, 33, 40, 7),
            (13, 100, 100, 0),
            (349, 488, 488, 0),
        ] {
            let m: Vec<f32> = (0..rows * stride)
                .map(|i| ((i * 37) % 101) as f32 * 0.01 - 0.5)
                .collect();
            let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.29).cos()).collect();
            let mut y = vec![0.0; rows];
            matvec_columns(&m, stride, offset, &x, &mut y);
            let mut g = vec![0.0; rows];
            matvec_generic(&m, stride, offset, &x, &mut g);
            for r in 0..rows {
                let exact: f64 = (0..cols)
                    .map(|c| m[r * stride + offset + c] as f64 * x[c] as f64)
                    .sum();
                assert!(
                    (y[r] as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()),
                    "{rows}x{cols} row {r}"
                );
                assert!((g[r] as f64 - exact).abs() < 1e-4 * (1.0 + exact.abs()));
            }
        }
    }

    #[test]
    fn column_blocks_add_up_to_the_whole_product() {
        let (rows, cols) = (7, 45);
        let m: Vec<f32> = (0..rows * cols).map(|i| (i as f32 * 0.13).sin()).collect();
        let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.29).cos()).collect();
        let mut whole = vec![0.0; rows];
        matvec(&m, &x, &mut whole);
        let (mut a, mut b) = (vec![0.0; rows], vec![0.0; rows]);
        matvec_columns(&m, cols, 0, &x[..12], &mut a);
        matvec_columns(&m, cols, 12, &x[12..], &mut b);
        for i in 0..rows {
            let direct: f64 = (0..cols)
                .map(|j| m[i * cols + j] as f64 * x[j] as f64)
                .sum();
            assert!((a[i] + b[i] - whole[i]).abs() < 1e-4);
            assert!(((a[i] + b[i]) as f64 - direct).abs() < 1e-4);
        }
    }

    /// Packing keeps every element where `get` finds it, rounded to bf16, for
    /// shapes around the sixteen-column groups; the product is the f32
    /// product of the rounded matrix, within 2⁻⁸ of the f32 one.
    #[test]
    fn bf16_rounding_is_halfs() {
        let mut specials = vec![
            0.0f32,
            -0.0,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
            1.0 + 2f32.powi(-8),
            1.0 + 3.0 * 2f32.powi(-8),
            1.0 + 2f32.powi(-9),
        ];
        // Every 65 537th bit pattern: ties, subnormals, both signs.
        specials.extend((0..65_536u32).map(|i| f32::from_bits(i.wrapping_mul(65_537))));
        for v in specials.into_iter().filter(|v| !v.is_nan()) {
            assert_eq!(
                round_bf16(v),
                half::bf16::from_f32(v).to_bits() as u32,
                "{v:e} ({:#x})",
                v.to_bits()
            );
        }
        assert!(f32::from_bits(round_bf16(f32::NAN) << 16).is_nan());
    }

    #[test]
    fn bf16_matvec_is_the_product_of_the_rounded_matrix() {
        for (rows, cols) in [
            (1, 1),
            (3, 7),
            (5, 8),
            (6, 9),
            (4, 15),
            (7, 16),
            (9, 17),
            (13, 31),
            (349, 616),
        ] {
            let m: Vec<f32> = (0..rows * cols)
                .map(|i| ((i * 37) % 101) as f32 * 0.013 - 0.6)
                .collect();
            let mut b = Bf16Matrix::new(rows, cols);
            b.pack(&m);
            let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.29).cos()).collect();
            let mut y = vec![0.0f32; rows];
            b.matvec(&x, &mut y);
            for r in 0..rows {
                let (mut exact, mut full, mut scale) = (0.0f64, 0.0f64, 0.0f64);
                for c in 0..cols {
                    let v = m[r * cols + c];
                    let rounded = b.get(r, c);
                    assert_eq!(
                        rounded,
                        half::bf16::from_f32(v).to_f32(),
                        "{rows}x{cols} ({r}, {c})"
                    );
                    assert!((rounded - v).abs() <= v.abs() / 256.0);
                    exact += rounded as f64 * x[c] as f64;
                    full += v as f64 * x[c] as f64;
                    scale += (v as f64 * x[c] as f64).abs();
                }
                assert!(
                    (y[r] as f64 - exact).abs() <= 1e-5 * (1.0 + scale),
                    "{rows}x{cols} row {r}"
                );
                assert!(
                    (y[r] as f64 - full).abs() <= scale / 256.0,
                    "{rows}x{cols} row {r}"
                );
            }
        }
    }

    /// The half-precision product is the f32 product of the rounded
    /// matrix: exact to f32 summation against the rounded values, and within
    /// binary16's rounding (2⁻¹¹ relative per element) of the f32 matrix.
    #[test]
    fn half_precision_matvec_is_the_product_of_the_rounded_matrix() {
        for (rows, cols) in [(1, 1), (5, 7), (9, 33), (13, 100), (349, 616)] {
            let m: Vec<f32> = (0..rows * cols)
                .map(|i| ((i * 37) % 101) as f32 * 0.01 - 0.5)
                .collect();
            let h: Vec<half::f16> = m.iter().map(|&v| half::f16::from_f32(v)).collect();
            let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.29).cos()).collect();
            let mut y = vec![0.0; rows];
            matvec_f16(&h, &x, &mut y);
            for r in 0..rows {
                let rounded: f64 = (0..cols)
                    .map(|c| h[r * cols + c].to_f64() * x[c] as f64)
                    .sum();
                let bound: f64 = (0..cols)
                    .map(|c| (m[r * cols + c] as f64 * x[c] as f64).abs())
                    .sum::<f64>();
                let exact: f64 = (0..cols)
                    .map(|c| m[r * cols + c] as f64 * x[c] as f64)
                    .sum();
                assert!(
                    (y[r] as f64 - rounded).abs() < 1e-5 * (1.0 + bound),
                    "{rows}x{cols} row {r}"
                );
                assert!((y[r] as f64 - exact).abs() <= 4.9e-4 * bound + 1e-5);
            }
        }
    }

    #[test]
    fn axpy_matches_a_plain_loop_for_every_length() {
        for n in [0usize, 1, 7, 8, 9, 31, 33, 121] {
            let src: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let mut dst: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let expect: Vec<f32> = dst.iter().zip(&src).map(|(d, s)| d + 0.3 * s).collect();
            axpy(&mut dst, 0.3, &src);
            assert_eq!(dst, expect, "n = {n}");
        }
    }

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
