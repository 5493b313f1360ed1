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
