//! A median and a standard deviation: the one statistic of a set of frames
//! that status, the summaries and the experiment reports give.

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Stat {
    pub median: f64,
    pub std: f64,
}

impl Stat {
    /// The median and the (population) standard deviation of `values`,
    /// sorted in place; NaN for none.
    pub fn of(values: &mut [f64]) -> Stat {
        if values.is_empty() {
            return Stat {
                median: f64::NAN,
                std: f64::NAN,
            };
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        values.sort_by(|a, b| a.total_cmp(b));
        let mid = values.len() / 2;
        let median = if values.len() % 2 == 1 {
            values[mid]
        } else {
            0.5 * (values[mid - 1] + values[mid])
        };
        Stat { median, std }
    }
}

/// What of a residual of `residual` RMS is left above a noise of `noise`
/// RMS (the two add in quadrature): what a controller could still gain.
pub fn above_noise(residual: f64, noise: f64) -> f64 {
    (residual * residual - noise * noise).max(0.0).sqrt()
}

/// The white-noise part of many time series at once (the POL's actuators),
/// from each one's autocovariance at lags 0 to 3.
///
/// The POL is the turbulence as the sensor sees it plus the measurement
/// noise of that frame alone: the noise is uncorrelated from frame to frame,
/// the turbulence decorrelates over tens of frames (a subaperture's width at
/// the wind speed), so its autocovariance is smooth near lag 0. The
/// quadratic through lags 1, 2 and 3 extrapolates the turbulence's part to
/// lag 0, `3 C(1) − 3 C(2) + C(3)`, and what `C(0)` holds above it is the
/// noise variance. (The same idea as estimating WFS noise from the slopes'
/// temporal autocorrelation, e.g. Fusco et al. 2004.) Its error is the
/// turbulence's third difference, of order `C(0)/T⁴` for a correlation time
/// of `T` frames: negligible at 1 kHz unless the wind is very fast.
///
/// `push` is allocation-free; sums are kept in f64.
#[derive(Clone, Debug)]
pub struct WhiteNoise {
    frames: u64,
    sum: Vec<f64>,
    /// Σ x_k x_{k−j} for j = 0..=3, per channel.
    lag: [Vec<f64>; 4],
    /// The last three frames, newest first.
    past: [Vec<f32>; 3],
}

impl WhiteNoise {
    pub fn new(channels: usize) -> WhiteNoise {
        WhiteNoise {
            frames: 0,
            sum: vec![0.0; channels],
            lag: std::array::from_fn(|_| vec![0.0; channels]),
            past: std::array::from_fn(|_| vec![0.0; channels]),
        }
    }

    pub fn channels(&self) -> usize {
        self.sum.len()
    }

    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Add one frame (`x.len()` must be the channel count; others are ignored).
    pub fn push(&mut self, x: &[f32]) {
        if x.len() != self.sum.len() {
            return;
        }
        let have = self.frames.min(3) as usize;
        for (i, &v) in x.iter().enumerate() {
            let v = v as f64;
            self.sum[i] += v;
            self.lag[0][i] += v * v;
            for j in 0..have {
                self.lag[j + 1][i] += v * self.past[j][i] as f64;
            }
        }
        let [a, b, c] = &mut self.past;
        std::mem::swap(b, c);
        std::mem::swap(a, b);
        a.copy_from_slice(x);
        self.frames += 1;
    }

    pub fn clear(&mut self) {
        self.frames = 0;
        self.sum.fill(0.0);
        for l in &mut self.lag {
            l.fill(0.0);
        }
    }

    /// The noise variance, averaged over the channels (units²), and its
    /// root; None before 20 frames.
    pub fn variance(&self) -> Option<f64> {
        let n = self.frames;
        if n < 20 || self.sum.is_empty() {
            return None;
        }
        let mut total = 0.0;
        for i in 0..self.sum.len() {
            let mean = self.sum[i] / n as f64;
            let c = |j: usize| self.lag[j][i] / (n - j as u64) as f64 - mean * mean;
            total += c(0) - (3.0 * c(1) - 3.0 * c(2) + c(3));
        }
        Some(total / self.sum.len() as f64)
    }

    /// The noise's RMS over the channels (0 where the estimate is below 0:
    /// no noise to see).
    pub fn rms(&self) -> Option<f64> {
        self.variance().map(|v| v.max(0.0).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against series whose noise is known: a smooth signal (a slow sum of
    /// sines, as turbulence at 1 kHz decorrelates over tens of frames) plus
    /// white noise of a given σ. The estimate recovers σ² within 5 %, and
    /// the signal alone (σ = 0) reads as almost no noise.
    #[test]
    fn the_white_part_of_smooth_series_is_recovered() {
        let mut x = 0x2545_F491_4F6C_DD1Du64;
        let mut uniform = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut gauss = move || {
            let (u, v) = (uniform().max(1e-300), uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        for sigma in [0.0, 5.0, 20.0] {
            let channels = 50;
            let mut w = WhiteNoise::new(channels);
            let phases: Vec<f64> = (0..channels).map(|c| c as f64 * 0.7).collect();
            let mut frame = vec![0f32; channels];
            for k in 0..20_000 {
                let t = k as f64;
                for (c, f) in frame.iter_mut().enumerate() {
                    // 600 units RMS of signal, periods of 60 to 400 frames.
                    let signal = 600.0
                        * ((t / 60.0 + phases[c]).sin()
                            + 0.5 * (t / 150.0 + 2.0 * phases[c]).sin()
                            + 0.3 * (t / 400.0).cos());
                    *f = (signal + sigma * gauss()) as f32;
                }
                w.push(&frame);
            }
            let v = w.variance().unwrap();
            println!(
                "σ = {sigma}: estimated variance {v:.2} (true {})",
                sigma * sigma
            );
            if sigma == 0.0 {
                assert!(v.abs() < 1.0, "{v}");
            } else {
                assert!((v / (sigma * sigma) - 1.0).abs() < 0.05, "σ = {sigma}: {v}");
            }
        }
    }
}
