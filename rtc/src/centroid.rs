//! Thresholded centre of gravity: the one centroiding routine, used by the
//! calibration and by every frame of the pipeline.

use protocol::CameraFrame;

/// Where the valid subapertures are and their dark frame.
#[derive(Clone)]
pub struct Centroider {
    pub pixels_per_subaperture: usize,
    /// Pixels from one row of the frame to the next: the camera's width.
    pub stride: usize,
    /// Frame index of the top-left pixel of each valid subaperture.
    pub origins: Vec<usize>,
    /// Dark (bias + dark current + CIC) per subaperture pixel, ADU.
    pub dark_adu: Vec<f32>,
    pub threshold_adu: f32,
}

impl Centroider {
    /// For frames `frame_width` pixels across.
    pub fn new(
        origins_xy: &[(usize, usize)],
        pixels_per_subaperture: usize,
        threshold_adu: f32,
        frame_width: usize,
    ) -> Centroider {
        let p = pixels_per_subaperture;
        Centroider {
            pixels_per_subaperture: p,
            stride: frame_width,
            origins: origins_xy
                .iter()
                .map(|&(x, y)| y * frame_width + x)
                .collect(),
            dark_adu: vec![0.0; origins_xy.len() * p * p],
            threshold_adu,
        }
    }

    pub fn subapertures(&self) -> usize {
        self.origins.len()
    }

    /// Pixels of the valid subapertures at or above `full_scale_adu` (the
    /// camera's saturation): a saturated spot or a hot pixel pulls its
    /// subaperture's centre of gravity. Allocation-free; the RT thread
    /// counts them after the command is out.
    pub fn saturated_pixels(&self, frame: &CameraFrame, full_scale_adu: u16) -> u32 {
        let (p, w) = (self.pixels_per_subaperture, self.stride);
        let mut n = 0;
        for &origin in &self.origins {
            for y in 0..p {
                let row = &frame.pixels[origin + y * w..origin + y * w + p];
                n += row.iter().filter(|&&v| v >= full_scale_adu).count() as u32;
            }
        }
        n
    }

    /// Slopes in pixels from the subaperture centre, `[x_0 … x_{N−1}, y_0 … y_{N−1}]`.
    /// Returns the number of subapertures with no flux above threshold (slope 0).
    pub fn centroids(&self, frame: &CameraFrame, slopes_px: &mut [f32]) -> u32 {
        if self.pixels_per_subaperture == 4 {
            return centroids_4x4(
                &frame.pixels,
                self.stride,
                &self.origins,
                &self.dark_adu,
                self.threshold_adu,
                slopes_px,
            );
        }
        let (p, w) = (self.pixels_per_subaperture, self.stride);
        let n = self.origins.len();
        debug_assert_eq!(slopes_px.len(), 2 * n);
        let centre = p as f32 / 2.0;
        let mut dark_subs = 0;
        for (s, &origin) in self.origins.iter().enumerate() {
            let dark = &self.dark_adu[s * p * p..(s + 1) * p * p];
            let (mut sum, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
            for y in 0..p {
                let row = &frame.pixels[origin + y * w..origin + y * w + p];
                for x in 0..p {
                    let v = (row[x] as f32 - dark[y * p + x] - self.threshold_adu).max(0.0);
                    sum += v;
                    sx += v * (x as f32 + 0.5);
                    sy += v * (y as f32 + 0.5);
                }
            }
            if sum > 0.0 {
                slopes_px[s] = sx / sum - centre;
                slopes_px[n + s] = sy / sum - centre;
            } else {
                slopes_px[s] = 0.0;
                slopes_px[n + s] = 0.0;
                dark_subs += 1;
            }
        }
        dark_subs
    }

    /// Accumulate a frame into the dark estimate (call `finish_dark` after).
    pub fn add_dark(&mut self, frame: &CameraFrame) {
        let (p, w) = (self.pixels_per_subaperture, self.stride);
        for (s, &origin) in self.origins.iter().enumerate() {
            for y in 0..p {
                for x in 0..p {
                    self.dark_adu[s * p * p + y * p + x] += frame.pixels[origin + y * w + x] as f32;
                }
            }
        }
    }

    pub fn finish_dark(&mut self, frames: u32) {
        self.dark_adu.iter_mut().for_each(|d| *d /= frames as f32);
    }
}

/// [`Centroider::centroids`] for 4 × 4 pixels (the OCAM2k's and the
/// simulator's): AVX2 where the CPU has it, else the same sums in plain
/// code; both give the same bits.
fn centroids_4x4(
    pixels: &[u16],
    stride: usize,
    origins: &[usize],
    dark_adu: &[f32],
    threshold_adu: f32,
    slopes_px: &mut [f32],
) -> u32 {
    let n = origins.len();
    assert!(
        dark_adu.len() == 16 * n && slopes_px.len() == 2 * n,
        "centroids: {n} subapertures need {} dark pixels and {} slopes",
        16 * n,
        2 * n
    );
    let last = 3 * stride + 4;
    assert!(
        origins
            .iter()
            .all(|&o| o.checked_add(last).is_some_and(|e| e <= pixels.len())),
        "centroids: a subaperture lies outside the frame"
    );
    #[cfg(target_arch = "x86_64")]
    if kernels::has_avx2_fma() {
        // SAFETY: AVX2 checked just above; every subaperture's four rows of
        // four pixels, its dark pixels and its two slopes are inside their
        // slices (asserted above).
        return unsafe {
            centroids_4x4_avx2(pixels, stride, origins, dark_adu, threshold_adu, slopes_px)
        };
    }
    centroids_4x4_plain(pixels, stride, origins, dark_adu, threshold_adu, slopes_px)
}

/// The slope pair from the three sums, or none for a dark subaperture.
#[inline(always)]
fn slope_pair(sum: f32, sx: f32, sy: f32) -> Option<(f32, f32)> {
    (sum > 0.0).then(|| (sx / sum - 2.0, sy / sum - 2.0))
}

/// x weights (pixel centres) of a subaperture's 16 pixels, row by row, and
/// the y weights.
const WX: [f32; 16] = [
    0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5,
];
const WY: [f32; 16] = [
    0.5, 0.5, 0.5, 0.5, 1.5, 1.5, 1.5, 1.5, 2.5, 2.5, 2.5, 2.5, 3.5, 3.5, 3.5, 3.5,
];

/// Each subaperture's 16 thresholded pixels v as two halves of eight, the
/// three sums by halving: (v[i] + v[i+8]), then lanes i and i+4, then
/// (0 + 2) + (1 + 3) — the order the AVX2 path adds in.
fn centroids_4x4_plain(
    pixels: &[u16],
    stride: usize,
    origins: &[usize],
    dark_adu: &[f32],
    threshold_adu: f32,
    slopes_px: &mut [f32],
) -> u32 {
    let n = origins.len();
    let mut dark_subs = 0;
    for (s, (&origin, dark)) in origins.iter().zip(dark_adu.chunks_exact(16)).enumerate() {
        let mut v = [0.0f32; 16];
        for y in 0..4 {
            let row = &pixels[origin + y * stride..origin + y * stride + 4];
            for x in 0..4 {
                v[4 * y + x] = (row[x] as f32 - dark[4 * y + x] - threshold_adu).max(0.0);
            }
        }
        let (mut a, mut b, mut c) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
        for i in 0..8 {
            a[i] = v[i] + v[i + 8];
            b[i] = v[i] * WX[i] + v[i + 8] * WX[i + 8];
            c[i] = v[i] * WY[i] + v[i + 8] * WY[i + 8];
        }
        let half = |z: [f32; 8]| {
            let q = [z[0] + z[4], z[1] + z[5], z[2] + z[6], z[3] + z[7]];
            (q[0] + q[2]) + (q[1] + q[3])
        };
        let (x, y) = slope_pair(half(a), half(b), half(c)).unwrap_or_else(|| {
            dark_subs += 1;
            (0.0, 0.0)
        });
        slopes_px[s] = x;
        slopes_px[n + s] = y;
    }
    dark_subs
}

/// The AVX2 form of [`centroids_4x4_plain`]: rows 0–1 and rows 2–3 of a
/// subaperture are one vector each (two 8-byte loads, widened to f32), and
/// the three 8-lane sums are halved together. ≈ 25 instructions per
/// subaperture, against a scalar conversion per pixel before.
///
/// # Safety
/// AVX2 and FMA; `dark_adu` holds 16 per origin, `slopes_px` 2 per origin,
/// and every origin's rows lie inside `pixels` (checked by [`centroids_4x4`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn centroids_4x4_avx2(
    pixels: &[u16],
    stride: usize,
    origins: &[usize],
    dark_adu: &[f32],
    threshold_adu: f32,
    slopes_px: &mut [f32],
) -> u32 {
    use std::arch::x86_64::*;
    let n = origins.len();
    let (px, dk, out) = (pixels.as_ptr(), dark_adu.as_ptr(), slopes_px.as_mut_ptr());
    let thr = _mm256_set1_ps(threshold_adu);
    let zero = _mm256_setzero_ps();
    let wx = _mm256_loadu_ps(WX.as_ptr());
    let (wy0, wy1) = (
        _mm256_loadu_ps(WY.as_ptr()),
        _mm256_loadu_ps(WY.as_ptr().add(8)),
    );
    let row = |p: *const u16| _mm_loadl_epi64(p as *const __m128i);
    let widen = |a: __m128i, b: __m128i| {
        _mm256_cvtepi32_ps(_mm256_cvtepu16_epi32(_mm_unpacklo_epi64(a, b)))
    };
    // [z0+z4, z1+z5, z2+z6, z3+z7]
    let fold = |z: __m256| _mm_add_ps(_mm256_castps256_ps128(z), _mm256_extractf128_ps(z, 1));
    let mut dark_subs = 0;
    for (s, &origin) in origins.iter().enumerate() {
        let p = px.add(origin);
        let top = widen(row(p), row(p.add(stride)));
        let bottom = widen(row(p.add(2 * stride)), row(p.add(3 * stride)));
        let d = dk.add(16 * s);
        let v0 = _mm256_max_ps(
            _mm256_sub_ps(_mm256_sub_ps(top, _mm256_loadu_ps(d)), thr),
            zero,
        );
        let v1 = _mm256_max_ps(
            _mm256_sub_ps(_mm256_sub_ps(bottom, _mm256_loadu_ps(d.add(8))), thr),
            zero,
        );
        let a = fold(_mm256_add_ps(v0, v1));
        let b = fold(_mm256_add_ps(_mm256_mul_ps(v0, wx), _mm256_mul_ps(v1, wx)));
        let c = fold(_mm256_add_ps(
            _mm256_mul_ps(v0, wy0),
            _mm256_mul_ps(v1, wy1),
        ));
        // (q0 + q2) + (q1 + q3) for a and b at once, then for c.
        let ab = _mm_add_ps(_mm_unpacklo_ps(a, b), _mm_unpackhi_ps(a, b));
        let ab = _mm_add_ps(ab, _mm_movehl_ps(ab, ab));
        let cc = _mm_add_ps(c, _mm_movehl_ps(c, c));
        let sum = _mm_cvtss_f32(ab);
        let sx = _mm_cvtss_f32(_mm_shuffle_ps(ab, ab, 1));
        let sy = _mm_cvtss_f32(_mm_add_ss(cc, _mm_shuffle_ps(cc, cc, 1)));
        let (x, y) = slope_pair(sum, sx, sy).unwrap_or_else(|| {
            dark_subs += 1;
            (0.0, 0.0)
        });
        *out.add(s) = x;
        *out.add(n + s) = y;
    }
    dark_subs
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::FRAME_WIDTH;

    /// Saturated pixels are counted in the valid subapertures only, at and
    /// above full scale.
    #[test]
    fn saturated_pixels_are_counted_inside_the_subapertures() {
        let c = Centroider::new(&[(10, 10), (14, 10)], 4, 20.0, FRAME_WIDTH);
        let mut frame = CameraFrame::new_boxed();
        frame.pixels.fill(400);
        assert_eq!(c.saturated_pixels(&frame, 16383), 0);
        frame.pixels[10 * FRAME_WIDTH + 10] = 16383; // in the first
        frame.pixels[13 * FRAME_WIDTH + 17] = u16::MAX; // the second's last pixel
        frame.pixels[14 * FRAME_WIDTH + 10] = u16::MAX; // below both
        frame.pixels[10 * FRAME_WIDTH + 18] = u16::MAX; // right of both
        frame.pixels[11 * FRAME_WIDTH + 11] = 16382; // not full scale
        assert_eq!(c.saturated_pixels(&frame, 16383), 2);
    }

    /// The AVX2 kernel gives the plain kernel's bits on noisy frames with
    /// pixels below the dark, at the threshold and saturated.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_centroids_equal_the_plain_ones_bit_for_bit() {
        if !kernels::has_avx2_fma() {
            return;
        }
        let origins: Vec<usize> = (0..57)
            .map(|i| (8 + 4 * (i % 19)) + (12 + 4 * (i / 19)) * FRAME_WIDTH)
            .collect();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let dark: Vec<f32> = (0..57 * 16)
            .map(|_| 390.0 + (next() % 200) as f32 * 0.1)
            .collect();
        for _ in 0..20 {
            let mut frame = CameraFrame::new_boxed();
            for p in frame.pixels.iter_mut() {
                *p = match next() % 10 {
                    0 => u16::MAX,
                    1 => 0,
                    _ => 380 + (next() % 3000) as u16,
                };
            }
            let (mut a, mut b) = (vec![f32::NAN; 114], vec![f32::NAN; 114]);
            let da = centroids_4x4_plain(&frame.pixels, FRAME_WIDTH, &origins, &dark, 20.0, &mut a);
            // SAFETY: AVX2 checked above; the origins lie inside the frame.
            let db = unsafe {
                centroids_4x4_avx2(&frame.pixels, FRAME_WIDTH, &origins, &dark, 20.0, &mut b)
            };
            assert_eq!(da, db);
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x.to_bits(), y.to_bits());
            }
        }
    }

    /// A subaperture whose last row would fall off the frame is refused
    /// before any pixel is read.
    #[test]
    #[should_panic(expected = "outside the frame")]
    fn a_subaperture_outside_the_frame_is_refused() {
        let frame = CameraFrame::new_boxed();
        let origin = frame.pixels.len() - 2 * FRAME_WIDTH;
        let c = Centroider::new(
            &[(origin % FRAME_WIDTH, origin / FRAME_WIDTH)],
            4,
            0.0,
            FRAME_WIDTH,
        );
        c.centroids(&frame, &mut [0.0; 2]);
    }

    /// The 4 × 4 path against the plain centre of gravity of every pixel,
    /// in f64, on spots anywhere in their subapertures and a dark one.
    #[test]
    fn four_by_four_centroids_are_the_centre_of_gravity() {
        // A camera of another width than the OCAM2k's: rows are `W` apart.
        const W: usize = 104;
        let origins: Vec<(usize, usize)> = (0..30)
            .map(|i| (8 + 4 * (i % 10), 80 + 4 * (i / 10)))
            .collect();
        let mut c = Centroider::new(&origins, 4, 20.0, W);
        for (i, d) in c.dark_adu.iter_mut().enumerate() {
            *d = 400.0 + (i % 7) as f32;
        }
        let mut frame = CameraFrame::new_boxed_sized(W, 130);
        frame.pixels.fill(400);
        for (s, &(ox, oy)) in origins.iter().enumerate().skip(1) {
            for y in 0..4 {
                for x in 0..4 {
                    let v = 400.0
                        + 900.0
                            * (-(((x as f64 - (s % 4) as f64).powi(2) + (y as f64 - 1.3).powi(2))
                                / 2.0))
                                .exp();
                    frame.pixels[(oy + y) * W + ox + x] = v as u16;
                }
            }
        }
        let mut slopes = vec![f32::NAN; 60];
        assert_eq!(c.centroids(&frame, &mut slopes), 1, "subaperture 0 is dark");
        for (s, &(ox, oy)) in origins.iter().enumerate() {
            let (mut sum, mut sx, mut sy) = (0.0f64, 0.0, 0.0);
            for y in 0..4 {
                for x in 0..4 {
                    let raw = frame.pixels[(oy + y) * W + ox + x] as f64;
                    let v = (raw - c.dark_adu[16 * s + 4 * y + x] as f64 - 20.0).max(0.0);
                    sum += v;
                    sx += v * (x as f64 + 0.5);
                    sy += v * (y as f64 + 0.5);
                }
            }
            let (ex, ey) = if sum > 0.0 {
                (sx / sum - 2.0, sy / sum - 2.0)
            } else {
                (0.0, 0.0)
            };
            assert!(
                (slopes[s] as f64 - ex).abs() < 1e-5,
                "x of {s}: {} vs {ex}",
                slopes[s]
            );
            assert!((slopes[30 + s] as f64 - ey).abs() < 1e-5, "y of {s}");
        }
    }
}
