//! Thresholded centre of gravity: the one centroiding routine, used by the
//! calibration and by every frame of the pipeline.

use protocol::{CameraFrame, FRAME_WIDTH};

/// Where the valid subapertures are and their dark frame.
#[derive(Clone)]
pub struct Centroider {
    pub pixels_per_subaperture: usize,
    /// Frame index of the top-left pixel of each valid subaperture.
    pub origins: Vec<usize>,
    /// Dark (bias + dark current + CIC) per subaperture pixel, ADU.
    pub dark_adu: Vec<f32>,
    pub threshold_adu: f32,
}

impl Centroider {
    pub fn new(
        origins_xy: &[(usize, usize)],
        pixels_per_subaperture: usize,
        threshold_adu: f32,
    ) -> Centroider {
        let p = pixels_per_subaperture;
        Centroider {
            pixels_per_subaperture: p,
            origins: origins_xy
                .iter()
                .map(|&(x, y)| y * FRAME_WIDTH + x)
                .collect(),
            dark_adu: vec![0.0; origins_xy.len() * p * p],
            threshold_adu,
        }
    }

    pub fn subapertures(&self) -> usize {
        self.origins.len()
    }

    /// Slopes in pixels from the subaperture centre, `[x_0 … x_{N−1}, y_0 … y_{N−1}]`.
    /// Returns the number of subapertures with no flux above threshold (slope 0).
    pub fn centroids(&self, frame: &CameraFrame, slopes_px: &mut [f32]) -> u32 {
        if self.pixels_per_subaperture == 4 {
            return centroids_4x4(
                &frame.pixels,
                &self.origins,
                &self.dark_adu,
                self.threshold_adu,
                slopes_px,
            );
        }
        let p = self.pixels_per_subaperture;
        let n = self.origins.len();
        debug_assert_eq!(slopes_px.len(), 2 * n);
        let centre = p as f32 / 2.0;
        let mut dark_subs = 0;
        for (s, &origin) in self.origins.iter().enumerate() {
            let dark = &self.dark_adu[s * p * p..(s + 1) * p * p];
            let (mut sum, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
            for y in 0..p {
                let row = &frame.pixels[origin + y * FRAME_WIDTH..origin + y * FRAME_WIDTH + p];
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
        let p = self.pixels_per_subaperture;
        for (s, &origin) in self.origins.iter().enumerate() {
            for y in 0..p {
                for x in 0..p {
                    self.dark_adu[s * p * p + y * p + x] +=
                        frame.pixels[origin + y * FRAME_WIDTH + x] as f32;
                }
            }
        }
    }

    pub fn finish_dark(&mut self, frames: u32) {
        self.dark_adu.iter_mut().for_each(|d| *d /= frames as f32);
    }
}

kernels::simd! {
    /// [`Centroider::centroids`] for 4 × 4 pixels (the OCAM2k's and the
    /// simulator's): each subaperture's 16 thresholded pixels as one
    /// vector, the three sums by halving (8 lanes at a time), so no chain
    /// of dependent additions per pixel.
    fn centroids_4x4(
        pixels: &[u16],
        origins: &[usize],
        dark_adu: &[f32],
        threshold_adu: f32,
        slopes_px: &mut [f32],
    ) -> u32 {
        const WX: [f32; 16] = [
            0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5, 0.5, 1.5, 2.5, 3.5,
        ];
        const WY: [f32; 16] = [
            0.5, 0.5, 0.5, 0.5, 1.5, 1.5, 1.5, 1.5, 2.5, 2.5, 2.5, 2.5, 3.5, 3.5, 3.5, 3.5,
        ];
        let n = origins.len();
        let mut dark_subs = 0;
        for (s, (&origin, dark)) in origins.iter().zip(dark_adu.chunks_exact(16)).enumerate() {
            let mut v = [0.0f32; 16];
            for y in 0..4 {
                let row = &pixels[origin + y * FRAME_WIDTH..origin + y * FRAME_WIDTH + 4];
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
            let (sum, sx, sy) = (half(a), half(b), half(c));
            if sum > 0.0 {
                slopes_px[s] = sx / sum - 2.0;
                slopes_px[n + s] = sy / sum - 2.0;
            } else {
                slopes_px[s] = 0.0;
                slopes_px[n + s] = 0.0;
                dark_subs += 1;
            }
        }
        dark_subs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 4 × 4 path against the plain centre of gravity of every pixel,
    /// in f64, on spots anywhere in their subapertures and a dark one.
    #[test]
    fn four_by_four_centroids_are_the_centre_of_gravity() {
        let origins: Vec<(usize, usize)> = (0..30)
            .map(|i| (80 + 4 * (i % 10), 80 + 4 * (i / 10)))
            .collect();
        let mut c = Centroider::new(&origins, 4, 20.0);
        for (i, d) in c.dark_adu.iter_mut().enumerate() {
            *d = 400.0 + (i % 7) as f32;
        }
        let mut frame = CameraFrame::new_boxed();
        frame.pixels.fill(400);
        for (s, &(ox, oy)) in origins.iter().enumerate().skip(1) {
            for y in 0..4 {
                for x in 0..4 {
                    let v = 400.0
                        + 900.0
                            * (-(((x as f64 - (s % 4) as f64).powi(2) + (y as f64 - 1.3).powi(2))
                                / 2.0))
                                .exp();
                    frame.pixels[(oy + y) * FRAME_WIDTH + ox + x] = v as u16;
                }
            }
        }
        let mut slopes = vec![f32::NAN; 60];
        assert_eq!(c.centroids(&frame, &mut slopes), 1, "subaperture 0 is dark");
        for (s, &(ox, oy)) in origins.iter().enumerate() {
            let (mut sum, mut sx, mut sy) = (0.0f64, 0.0, 0.0);
            for y in 0..4 {
                for x in 0..4 {
                    let raw = frame.pixels[(oy + y) * FRAME_WIDTH + ox + x] as f64;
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
