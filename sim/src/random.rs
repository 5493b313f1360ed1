//! Random numbers in bulk for the camera: eight interleaved xoshiro256++
//! generators (Blackman & Vigna 2018) that the compiler turns into AVX2
//! lanes, and standard normals from them by Box–Muller with a logarithm and
//! a sine/cosine evaluated on whole arrays (no libm call per draw).
//!
//! On this VM `rand`'s scalar generator gave a uniform in 5 ns and a normal
//! in 8 ns; a pixel of the EMCCD needs two normals, so the camera spent most
//! of its time there. Filled eight lanes at a time, a normal costs well under
//! a nanosecond (`profile_parts` gives the camera's time per frame).

/// Lanes of the generator: two AVX2 registers of u64.
pub const LANES: usize = 8;

/// Eight xoshiro256++ streams, state word by word so each word is one array
/// of lanes.
#[derive(Clone)]
pub struct Lanes {
    s: [[u64; LANES]; 4],
}

/// SplitMix64, the seeding generator xoshiro's authors recommend.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Lanes {
    pub fn new(seed: u64) -> Lanes {
        let mut sm = seed;
        let mut s = [[0u64; LANES]; 4];
        for lane in 0..LANES {
            for word in s.iter_mut() {
                word[lane] = splitmix64(&mut sm);
            }
        }
        Lanes { s }
    }

    /// `out` (a multiple of [`LANES`] long) with 64 random bits each.
    pub fn fill(&mut self, out: &mut [u64]) {
        assert_eq!(out.len() % LANES, 0, "fill takes whole lanes");
        fill_lanes(&mut self.s, out);
    }
}

/// Eight xoshiro256++ steps, one per lane: the lane's output and its new state.
#[inline(always)]
fn step_lanes(s: &mut [[u64; LANES]; 4], out: &mut [u64]) {
    let [s0, s1, s2, s3] = s;
    for l in 0..LANES {
        out[l] = s0[l]
            .wrapping_add(s3[l])
            .rotate_left(23)
            .wrapping_add(s0[l]);
        let t = s1[l] << 17;
        s2[l] ^= s0[l];
        s3[l] ^= s1[l];
        s1[l] ^= s2[l];
        s0[l] ^= s3[l];
        s2[l] ^= t;
        s3[l] = s3[l].rotate_left(45);
    }
}

fn fill_lanes(s: &mut [[u64; LANES]; 4], out: &mut [u64]) {
    #[cfg(target_arch = "x86_64")]
    if kernels::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { avx2::fill_lanes(s, out) };
    }
    for chunk in out.chunks_exact_mut(LANES) {
        step_lanes(s, chunk);
    }
}

/// ln x for x in (0, 1] to about 1e-7 relative: x = m·2ᵉ with m in
/// [√½, √2), ln m = 2·atanh((m − 1)/(m + 1)) by its series to t⁹. The AVX2
/// version below is the same operations in the same order (bit for bit).
#[inline(always)]
pub fn ln_unit(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) as i32 - 127) as f32;
    let mut m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    let big = m > std::f32::consts::SQRT_2;
    if big {
        m *= 0.5;
        e += 1.0;
    }
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series =
        INV_ODD[0] + t2 * (INV_ODD[1] + t2 * (INV_ODD[2] + t2 * (INV_ODD[3] + t2 * INV_ODD[4])));
    e * std::f32::consts::LN_2 + 2.0 * t * series
}

/// 1, 1/3, 1/5, 1/7, 1/9: the atanh series.
const INV_ODD: [f32; 5] = [1.0, 1.0 / 3.0, 1.0 / 5.0, 1.0 / 7.0, 1.0 / 9.0];
/// Taylor coefficients of sin (x, x³, …, x⁹) and cos (1, x², …, x¹⁰).
const SIN: [f32; 5] = [1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362_880.0];
const COS: [f32; 6] = [
    1.0,
    -0.5,
    1.0 / 24.0,
    -1.0 / 720.0,
    1.0 / 40_320.0,
    -1.0 / 3_628_800.0,
];

/// (sin x, cos x) for |x| ≤ π/4 by their Taylor series (error below 2e-9).
#[inline(always)]
fn sin_cos_octant(x: f32) -> (f32, f32) {
    let x2 = x * x;
    let s = x * (SIN[0] + x2 * (SIN[1] + x2 * (SIN[2] + x2 * (SIN[3] + x2 * SIN[4]))));
    let c = COS[0] + x2 * (COS[1] + x2 * (COS[2] + x2 * (COS[3] + x2 * (COS[4] + x2 * COS[5]))));
    (s, c)
}

/// eˣ for x in [−87, 0] to about 1e-7 relative: x = k·ln 2 + r with
/// |r| ≤ ½ ln 2 (ln 2 in two parts so k·ln 2 loses nothing), eʳ by its
/// Taylor series to r⁷, scaled by 2ᵏ through the exponent bits. Plain
/// arithmetic, so the compiler's vector code gives the scalar result.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    // 355/512 = 0.693359375 has nine significant bits: k·LN2_HI is exact
    // for |k| < 2¹⁵.
    const LN2_HI: f32 = 355.0 / 512.0;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const EXP: [f32; 8] = [
        1.0,
        1.0,
        0.5,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
    ];
    // 1.5·2²³: adding it rounds to the nearest integer (ties to even) and
    // leaves that integer in the low mantissa bits, without a float-to-int
    // conversion (Rust's saturating one does not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let k = t - ROUND;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let mut p = EXP[7];
    for &c in EXP[..7].iter().rev() {
        p = c + r * p;
    }
    // 2ᵏ: k + 127 in the exponent field (k in [−126, 0]).
    let k_bits = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    p * f32::from_bits(((k_bits + 127) as u32) << 23)
}

const TWO_POW_M31: f32 = 1.0 / 2_147_483_648.0;
const TWO_POW_M30: f32 = 1.0 / 1_073_741_824.0;

/// Two standard normals by Box–Muller from two 32-bit words: the radius
/// from `radius_bits`, u₁ in (0, 1] from its high 31 bits (the largest |z|
/// is √(62 ln 2) = 6.56), the angle from `angle_bits`, a quadrant from its
/// top two bits and a uniform angle within it from the other thirty.
#[inline(always)]
fn box_muller(radius_bits: u32, angle_bits: u32) -> (f32, f32) {
    let u1 = (((radius_bits >> 1) as i32 as f32) + 1.0) * TWO_POW_M31;
    let r = (-2.0 * ln_unit(u1.min(1.0))).sqrt();
    let q = angle_bits >> 30;
    let y = (angle_bits & 0x3FFF_FFFF) as i32 as f32 * TWO_POW_M30 - 0.5;
    let (s, c) = sin_cos_octant(y * std::f32::consts::FRAC_PI_2);
    // θ = q·π/2 + x: (cos x, sin x) turned by q quarter turns.
    let (a, b) = if q & 1 == 1 { (s, c) } else { (c, s) };
    let cos = if (q + 1) & 2 != 0 { -a } else { a };
    let sin = if q & 2 != 0 { -b } else { b };
    (r * cos, r * sin)
}

/// Standard normals into `out`, two from each element of `bits`
/// (`out.len() == 2 · bits.len()`, bits a multiple of [`LANES`]). Block by
/// block of eight: the first sixteen bytes' words give the radii, the last
/// the angles; the cosines fill the first eight outputs, the sines the next.
pub fn normals(bits: &[u64], out: &mut [f32]) {
    assert_eq!(out.len(), 2 * bits.len());
    assert_eq!(bits.len() % LANES, 0, "normals take whole lanes");
    #[cfg(target_arch = "x86_64")]
    if kernels::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { avx2::normals(bits, out) };
    }
    normals_scalar(bits, out);
}

fn normals_scalar(bits: &[u64], out: &mut [f32]) {
    for (block, z) in bits
        .chunks_exact(LANES)
        .zip(out.chunks_exact_mut(2 * LANES))
    {
        // The block's sixteen 32-bit words in memory order (little-endian):
        // the first eight are the radii, the last eight the angles.
        let mut words = [0u32; 2 * LANES];
        for (pair, b) in words.chunks_exact_mut(2).zip(block) {
            pair[0] = *b as u32;
            pair[1] = (*b >> 32) as u32;
        }
        for l in 0..LANES {
            let (c, s) = box_muller(words[l], words[LANES + l]);
            z[l] = c;
            z[LANES + l] = s;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{COS, INV_ODD, LANES, SIN, TWO_POW_M30, TWO_POW_M31};
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2")]
    pub unsafe fn fill_lanes(s: &mut [[u64; LANES]; 4], out: &mut [u64]) {
        let load = |w: &[u64; LANES], h: usize| _mm256_loadu_si256(w[4 * h..].as_ptr().cast());
        let v0 = |w: usize| [load(&s[w], 0), load(&s[w], 1)];
        let mut v = [v0(0), v0(1), v0(2), v0(3)];
        let rotl = |x: __m256i, k: i32| match k {
            23 => _mm256_or_si256(_mm256_slli_epi64::<23>(x), _mm256_srli_epi64::<41>(x)),
            _ => _mm256_or_si256(_mm256_slli_epi64::<45>(x), _mm256_srli_epi64::<19>(x)),
        };
        for chunk in out.chunks_exact_mut(LANES) {
            for h in 0..2 {
                let [s0, s1, s2, s3] = [v[0][h], v[1][h], v[2][h], v[3][h]];
                let r = _mm256_add_epi64(rotl(_mm256_add_epi64(s0, s3), 23), s0);
                _mm256_storeu_si256(chunk[4 * h..].as_mut_ptr().cast(), r);
                let t = _mm256_slli_epi64::<17>(s1);
                let s2 = _mm256_xor_si256(s2, s0);
                let s3 = _mm256_xor_si256(s3, s1);
                let s1 = _mm256_xor_si256(s1, s2);
                let s0 = _mm256_xor_si256(s0, s3);
                let s2 = _mm256_xor_si256(s2, t);
                let s3 = rotl(s3, 45);
                [v[0][h], v[1][h], v[2][h], v[3][h]] = [s0, s1, s2, s3];
            }
        }
        for (w, word) in s.iter_mut().enumerate() {
            for h in 0..2 {
                _mm256_storeu_si256(word[4 * h..].as_mut_ptr().cast(), v[w][h]);
            }
        }
    }

    /// super::box_muller on eight lanes, the same operations in the same order.
    #[target_feature(enable = "avx2")]
    pub unsafe fn normals(bits: &[u64], out: &mut [f32]) {
        let f = _mm256_set1_ps;
        let horner = |x2: __m256, c: &[f32]| {
            let mut acc = f(c[c.len() - 1]);
            for &k in c[..c.len() - 1].iter().rev() {
                acc = _mm256_add_ps(f(k), _mm256_mul_ps(x2, acc));
            }
            acc
        };
        let one_i = _mm256_set1_epi32(1);
        for (block, z) in bits
            .chunks_exact(LANES)
            .zip(out.chunks_exact_mut(2 * LANES))
        {
            // The block's sixteen 32-bit words in memory order: the first
            // eight are the radii, the last eight the angles (as the scalar
            // version reads them).
            let radius_bits = _mm256_loadu_si256(block.as_ptr().cast());
            let angle_bits = _mm256_loadu_si256(block[4..].as_ptr().cast());
            let u1 = _mm256_mul_ps(
                _mm256_add_ps(
                    _mm256_cvtepi32_ps(_mm256_srli_epi32::<1>(radius_bits)),
                    f(1.0),
                ),
                f(TWO_POW_M31),
            );
            let x = _mm256_min_ps(u1, f(1.0));
            // ln x.
            let xb = _mm256_castps_si256(x);
            let e = _mm256_cvtepi32_ps(_mm256_sub_epi32(
                _mm256_srli_epi32::<23>(xb),
                _mm256_set1_epi32(127),
            ));
            let m = _mm256_castsi256_ps(_mm256_or_si256(
                _mm256_and_si256(xb, _mm256_set1_epi32(0x007F_FFFF)),
                _mm256_set1_epi32(0x3F80_0000),
            ));
            let big = _mm256_cmp_ps::<_CMP_GT_OQ>(m, f(std::f32::consts::SQRT_2));
            let m = _mm256_blendv_ps(m, _mm256_mul_ps(m, f(0.5)), big);
            let e = _mm256_blendv_ps(e, _mm256_add_ps(e, f(1.0)), big);
            let t = _mm256_div_ps(_mm256_sub_ps(m, f(1.0)), _mm256_add_ps(m, f(1.0)));
            let t2 = _mm256_mul_ps(t, t);
            let series = horner(t2, &INV_ODD);
            let ln = _mm256_add_ps(
                _mm256_mul_ps(e, f(std::f32::consts::LN_2)),
                _mm256_mul_ps(_mm256_mul_ps(f(2.0), t), series),
            );
            let r = _mm256_sqrt_ps(_mm256_mul_ps(f(-2.0), ln));
            // The angle.
            let q = _mm256_srli_epi32::<30>(angle_bits);
            let y = _mm256_sub_ps(
                _mm256_mul_ps(
                    _mm256_cvtepi32_ps(_mm256_and_si256(
                        angle_bits,
                        _mm256_set1_epi32(0x3FFF_FFFF),
                    )),
                    f(TWO_POW_M30),
                ),
                f(0.5),
            );
            let xa = _mm256_mul_ps(y, f(std::f32::consts::FRAC_PI_2));
            let x2 = _mm256_mul_ps(xa, xa);
            let s = _mm256_mul_ps(xa, horner(x2, &SIN));
            let c = horner(x2, &COS);
            let swap = _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(q, one_i), one_i));
            let a = _mm256_blendv_ps(c, s, swap);
            let b = _mm256_blendv_ps(s, c, swap);
            let sign = |bit: __m256i| _mm256_castsi256_ps(_mm256_slli_epi32::<31>(bit));
            let cos_neg = sign(_mm256_srli_epi32::<1>(_mm256_add_epi32(q, one_i)));
            let sin_neg = sign(_mm256_srli_epi32::<1>(q));
            let cos = _mm256_xor_ps(a, cos_neg);
            let sin = _mm256_xor_ps(b, sin_neg);
            _mm256_storeu_ps(z.as_mut_ptr(), _mm256_mul_ps(r, cos));
            _mm256_storeu_ps(z[LANES..].as_mut_ptr(), _mm256_mul_ps(r, sin));
        }
    }
}

/// Scalar draws for the rarer paths (Poisson inversion, the EM register's
/// Gamma), served from buffers refilled a block at a time.
pub struct Draws {
    lanes: Lanes,
    bits: [u64; BLOCK],
    next_bit: usize,
    normals: [f32; 2 * BLOCK],
    next_normal: usize,
}

const BLOCK: usize = 256;

impl Draws {
    pub fn new(seed: u64) -> Draws {
        Draws {
            lanes: Lanes::new(seed),
            bits: [0; BLOCK],
            next_bit: BLOCK,
            normals: [0.0; 2 * BLOCK],
            next_normal: 2 * BLOCK,
        }
    }

    /// The generator behind these draws, for bulk use by the caller.
    pub fn lanes(&mut self) -> &mut Lanes {
        &mut self.lanes
    }

    /// 64 random bits.
    #[inline]
    pub fn bits(&mut self) -> u64 {
        if self.next_bit == BLOCK {
            self.lanes.fill(&mut self.bits);
            self.next_bit = 0;
        }
        self.next_bit += 1;
        self.bits[self.next_bit - 1]
    }

    /// Uniform in [0, 1) with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.bits() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A standard normal (single-precision Box–Muller, widened).
    #[inline]
    pub fn normal(&mut self) -> f64 {
        if self.next_normal == 2 * BLOCK {
            let mut bits = [0u64; BLOCK];
            self.lanes.fill(&mut bits);
            normals(&bits, &mut self.normals);
            self.next_normal = 0;
        }
        self.next_normal += 1;
        self.normals[self.next_normal - 1] as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every lane is rand's xoshiro256++ (`SmallRng` on 64-bit targets)
    /// started from the same state words.
    #[test]
    fn each_lane_is_xoshiro256_plus_plus() {
        use rand::{RngCore, SeedableRng};
        let mut g = Lanes::new(11);
        let mut out = vec![0u64; 100 * LANES];
        let start = g.s;
        g.fill(&mut out);
        for lane in 0..LANES {
            let mut seed = [0u8; 32];
            for (w, word) in start.iter().enumerate() {
                seed[8 * w..8 * w + 8].copy_from_slice(&word[lane].to_le_bytes());
            }
            let mut reference = rand::rngs::SmallRng::from_seed(seed);
            for k in 0..100 {
                assert_eq!(
                    out[k * LANES + lane],
                    reference.next_u64(),
                    "lane {lane} draw {k}"
                );
            }
        }
    }

    #[test]
    fn exp_matches_libm() {
        for k in 0..=870_000u32 {
            let x = -(k as f32) / 10_000.0;
            let want = (x as f64).exp();
            let got = exp_nonpositive(x) as f64;
            assert!(
                (got - want).abs() <= 2e-7 * want,
                "exp {x}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn ln_and_sin_cos_match_libm() {
        for k in 1..=100_000u32 {
            let x = k as f32 / 100_000.0;
            let want = (x as f64).ln();
            let got = ln_unit(x) as f64;
            assert!(
                (got - want).abs() <= 2e-7 * want.abs().max(1.0),
                "ln {x}: {got} vs {want}"
            );
        }
        for k in -1000..=1000 {
            let x = k as f32 / 1000.0 * std::f32::consts::FRAC_PI_4;
            let (s, c) = sin_cos_octant(x);
            assert!((s as f64 - (x as f64).sin()).abs() < 1e-7, "sin {x}");
            assert!((c as f64 - (x as f64).cos()).abs() < 1e-7, "cos {x}");
        }
    }

    /// 4 million normals against Φ: the histogram in 0.25σ bins out to ±4σ
    /// (and the two tails) by chi-square, the moments, and pairs from one
    /// draw uncorrelated.
    #[test]
    fn normals_follow_the_standard_normal() {
        let mut g = Lanes::new(7);
        let n_pairs = 2_000_000;
        let mut bits = vec![0u64; n_pairs];
        g.fill(&mut bits);
        let mut z = vec![0f32; 2 * n_pairs];
        normals(&bits, &mut z);
        let n = z.len() as f64;
        let edges: Vec<f64> = (-16..=16).map(|k| k as f64 * 0.25).collect();
        let mut counts = vec![0f64; edges.len() + 1];
        let (mut s1, mut s2, mut s4, mut cross) = (0.0, 0.0, 0.0, 0.0);
        for pair in z.chunks_exact(2) {
            cross += pair[0] as f64 * pair[1] as f64;
            for &v in pair {
                let v = v as f64;
                counts[edges.partition_point(|&e| e <= v)] += 1.0;
                s1 += v;
                s2 += v * v;
                s4 += v * v * v * v;
            }
        }
        let phi = |x: f64| 0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2));
        let mut chi2 = 0.0;
        for (k, &c) in counts.iter().enumerate() {
            let lo = if k == 0 { 0.0 } else { phi(edges[k - 1]) };
            let hi = if k == edges.len() { 1.0 } else { phi(edges[k]) };
            let expected = n * (hi - lo);
            chi2 += (c - expected).powi(2) / expected;
        }
        // 33 degrees of freedom: the 99.9th percentile is 63.9.
        assert!(chi2 < 63.9, "chi-square {chi2}");
        let (mean, var) = (s1 / n, s2 / n);
        assert!(mean.abs() < 5.0 / n.sqrt(), "mean {mean}");
        assert!((var - 1.0).abs() < 5.0 * (2.0 / n).sqrt(), "variance {var}");
        assert!(
            (s4 / n - 3.0).abs() < 5.0 * (96.0 / n).sqrt(),
            "fourth moment {}",
            s4 / n
        );
        assert!(
            (cross / (n / 2.0)).abs() < 5.0 / (n / 2.0).sqrt(),
            "pair correlation"
        );
    }

    /// The AVX2 paths give the scalar ones bit for bit (one stream on every machine).
    #[test]
    fn vector_paths_equal_the_scalar_ones() {
        let mut a = Lanes::new(5);
        let mut b = a.clone();
        let mut fast = vec![0u64; 64 * LANES];
        let mut slow = fast.clone();
        a.fill(&mut fast);
        for chunk in slow.chunks_exact_mut(LANES) {
            step_lanes(&mut b.s, chunk);
        }
        assert_eq!(fast, slow);
        let mut z_fast = vec![0f32; 2 * fast.len()];
        let mut z_slow = z_fast.clone();
        normals(&fast, &mut z_fast);
        normals_scalar(&fast, &mut z_slow);
        let same = z_fast
            .iter()
            .zip(&z_slow)
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "AVX2 normals differ from the scalar ones");
    }

    #[test]
    fn uniforms_are_uniform() {
        let mut d = Draws::new(3);
        let n = 1_000_000;
        let mut counts = [0f64; 20];
        for _ in 0..n {
            let u = d.uniform();
            assert!((0.0..1.0).contains(&u));
            counts[(u * 20.0) as usize] += 1.0;
        }
        let e = n as f64 / 20.0;
        let chi2: f64 = counts.iter().map(|c| (c - e).powi(2) / e).sum();
        // 19 degrees of freedom: the 99.9th percentile is 43.8.
        assert!(chi2 < 43.8, "chi-square {chi2}");
    }
}
