//! The Shack-Hartmann sensor: lenslets (20×20 on Keck-II), each imaging a spot onto 4×4
//! OCAM2k pixels. Each spot moves with the average wavefront slope over its
//! subaperture (least-squares tilt of the illuminated samples, so partially
//! lit subapertures and the phase finer than a lenslet — aliasing — are
//! seen as a real sensor sees them) and carries flux in proportion to its
//! illuminated area. The spot's shape ([`crate::spot`]) is the lenslet's
//! short exposure of the star or a Gaussian, integrated over each pixel.

use crate::pupil::PupilGrid;
use crate::spot::{Spot, SpotPhysics};
use config::{ShwfsConfig, SpotModel, StarConfig};
use protocol::{FRAME_HEIGHT, FRAME_WIDTH};

/// Pixels across one subaperture on the OCAM2k.
pub const PIXELS_PER_SUBAPERTURE: usize = 4;
/// The region of interest holding the spots: `side` × `side` pixels
/// (80 × 80 on Keck-II) centred in the 240 × 240 frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Roi {
    pub side: usize,
    /// Top-left pixel (x, y) in the frame.
    pub origin: (usize, usize),
}

impl Roi {
    /// The ROI of `subapertures` lenslets across.
    pub fn new(subapertures: usize) -> Roi {
        let side = subapertures * PIXELS_PER_SUBAPERTURE;
        assert!(
            side <= FRAME_WIDTH.min(FRAME_HEIGHT),
            "{subapertures} lenslets of {PIXELS_PER_SUBAPERTURE} pixels do not fit the frame"
        );
        Roi {
            side,
            origin: ((FRAME_WIDTH - side) / 2, (FRAME_HEIGHT - side) / 2),
        }
    }

    pub fn pixels(&self) -> usize {
        self.side * self.side
    }
}

const ARCSEC_PER_RAD: f64 = 206_264.806;

pub struct Subaperture {
    /// Lenslet column and row, 0..subapertures.
    pub ix: usize,
    pub iy: usize,
    pub illuminated_fraction: f64,
    /// Phase-grid indices of the illuminated samples and the least-squares
    /// tilt weights: slope_x = Σ wx·opd (nm per m).
    samples: Vec<u32>,
    wx: Vec<f32>,
    wy: Vec<f32>,
}

pub struct Shwfs {
    pub subapertures: Vec<Subaperture>,
    pub roi: Roi,
    spot: Spot,
    pixel_scale_arcsec: f64,
    /// Pixels of spot shift per nm/m of wavefront slope.
    px_per_slope: f64,
    /// Photons into a fully lit subaperture per frame.
    pub photons_per_subaperture: f64,
}

impl Shwfs {
    /// `r0_500nm_m`: the seeing the spots form through (`None`: a bench
    /// source, no atmosphere).
    pub fn new(
        grid: &PupilGrid,
        cfg: &ShwfsConfig,
        star: &StarConfig,
        frame_rate_hz: f64,
        r0_500nm_m: Option<f64>,
    ) -> Shwfs {
        let across = grid.geometry.subapertures as usize;
        let sps = grid.n / across;
        let mut subapertures = Vec::new();
        for iy in 0..across {
            for ix in 0..across {
                let mut samples = Vec::new();
                for y in iy * sps..(iy + 1) * sps {
                    for x in ix * sps..(ix + 1) * sps {
                        if grid.mask[y * grid.n + x] {
                            samples.push((y * grid.n + x) as u32);
                        }
                    }
                }
                let fraction = samples.len() as f64 / (sps * sps) as f64;
                if fraction < cfg.valid_fraction || samples.len() < 3 {
                    continue;
                }
                let (wx, wy) = tilt_weights(grid, &samples);
                subapertures.push(Subaperture {
                    ix,
                    iy,
                    illuminated_fraction: fraction,
                    samples,
                    wx,
                    wy,
                });
            }
        }
        let photons_per_subaperture = star.zero_point_photons_per_s_m2
            * 10f64.powf(-0.4 * star.magnitude_v)
            * star.throughput
            * grid.geometry.pitch_m
            * grid.geometry.pitch_m
            / frame_rate_hz;
        Shwfs {
            subapertures,
            roi: Roi::new(across),
            spot: match cfg.spot {
                SpotModel::Gaussian => {
                    Spot::gaussian(cfg.spot_fwhm_arcsec / cfg.pixel_scale_arcsec)
                }
                SpotModel::Physical => Spot::physical(&SpotPhysics {
                    lenslet_m: grid.geometry.pitch_m,
                    pixel_scale_arcsec: cfg.pixel_scale_arcsec,
                    band_nm: cfg.band_nm,
                    r0_500nm_m,
                    charge_diffusion_px: cfg.charge_diffusion_px,
                }),
            },
            pixel_scale_arcsec: cfg.pixel_scale_arcsec,
            px_per_slope: 1e-9 * ARCSEC_PER_RAD / cfg.pixel_scale_arcsec,
            photons_per_subaperture,
        }
    }

    /// Expected photons per ROI pixel (row-major over the ROI) for a residual
    /// OPD (nm) on the phase grid; `flux_scale` 0 gives darkness.
    pub fn render(&self, opd_nm: &[f32], flux_scale: f64, photons: &mut [f32]) {
        photons.fill(0.0);
        if flux_scale == 0.0 {
            return;
        }
        let p = PIXELS_PER_SUBAPERTURE;
        let mut ex = [0.0f64; PIXELS_PER_SUBAPERTURE];
        let mut ey = [0.0f64; PIXELS_PER_SUBAPERTURE];
        for sub in &self.subapertures {
            let (mut gx, mut gy) = (0.0f32, 0.0f32);
            for ((&s, &wx), &wy) in sub.samples.iter().zip(&sub.wx).zip(&sub.wy) {
                let v = opd_nm[s as usize];
                gx += wx * v;
                gy += wy * v;
            }
            let cx = p as f64 / 2.0 + gx as f64 * self.px_per_slope;
            let cy = p as f64 / 2.0 + gy as f64 * self.px_per_slope;
            self.spot.pixel_fractions(cx, &mut ex);
            self.spot.pixel_fractions(cy, &mut ey);
            let flux = self.photons_per_subaperture * sub.illuminated_fraction * flux_scale;
            for (py, fy) in ey.iter().enumerate() {
                let row = (sub.iy * p + py) * self.roi.side + sub.ix * p;
                for (px, fx) in ex.iter().enumerate() {
                    photons[row + px] = (flux * fx * fy) as f32;
                }
            }
        }
    }

    pub fn spot(&self) -> &Spot {
        &self.spot
    }

    /// The spots' FWHM and the FWHM of the Gaussian with the same second
    /// moment within a subaperture, arcsec.
    pub fn spot_fwhm_arcsec(&self) -> (f64, f64) {
        let half = PIXELS_PER_SUBAPERTURE as f64 / 2.0;
        (
            self.spot.fwhm_px() * self.pixel_scale_arcsec,
            self.spot.equivalent_gaussian_fwhm_px(half) * self.pixel_scale_arcsec,
        )
    }
}

/// Least-squares plane opd ≈ a + gx·x + gy·y over the samples: the rows of
/// (XᵀX)⁻¹Xᵀ that give gx and gy.
fn tilt_weights(grid: &PupilGrid, samples: &[u32]) -> (Vec<f32>, Vec<f32>) {
    let pos: Vec<(f64, f64)> = samples
        .iter()
        .map(|&s| {
            let s = s as usize;
            (grid.x(s % grid.n), grid.x(s / grid.n))
        })
        .collect();
    let m = pos.len() as f64;
    let (mx, my) = pos
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 / m, a.1 + p.1 / m));
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for p in &pos {
        let (x, y) = (p.0 - mx, p.1 - my);
        sxx += x * x;
        syy += y * y;
        sxy += x * y;
    }
    let det = sxx * syy - sxy * sxy;
    let mut wx = Vec::with_capacity(pos.len());
    let mut wy = Vec::with_capacity(pos.len());
    for p in &pos {
        let (x, y) = (p.0 - mx, p.1 - my);
        wx.push(((syy * x - sxy * y) / det) as f32);
        wy.push(((sxx * y - sxy * x) / det) as f32);
    }
    (wx, wy)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_subapertures_do_not_depend_on_the_phase_sampling() {
        // The count on the hexagonal Keck pupil (244 with these segments) must
        // come from the geometry, not from the 8-sample grid: a 32-sample grid
        // gives the same set to within a few edge subapertures.
        let count = |sps| {
            let grid = PupilGrid::new(
                &config::PupilConfig::default(),
                &config::GeometryConfig::default(),
                sps,
            );
            Shwfs::new(
                &grid,
                &ShwfsConfig::default(),
                &StarConfig::default(),
                1000.0,
                None,
            )
            .subapertures
            .len() as i64
        };
        let (coarse, fine) = (count(8), count(32));
        assert!((coarse - fine).abs() <= 6, "{coarse} vs {fine}");
        // A disc of 10 m fills π/4·(10/11.25)² of the 400 subapertures, ± its rim.
        let disc = config::PupilConfig {
            shape: config::PupilShape::Circular,
            ..Default::default()
        };
        let grid = PupilGrid::new(&disc, &config::GeometryConfig::default(), 8);
        let n = Shwfs::new(
            &grid,
            &ShwfsConfig::default(),
            &StarConfig::default(),
            1000.0,
            None,
        )
        .subapertures
        .len() as f64;
        let full = std::f64::consts::PI / 4.0 * (10.0f64 / 0.5625).powi(2);
        assert!((n - full).abs() < 0.06 * full, "{n} vs {full}");
    }

    #[test]
    fn tilt_weights_recover_a_plane_exactly() {
        let grid = PupilGrid::new(
            &config::PupilConfig::default(),
            &config::GeometryConfig::default(),
            8,
        );
        let w = Shwfs::new(
            &grid,
            &ShwfsConfig::default(),
            &StarConfig::default(),
            1000.0,
            None,
        );
        let opd: Vec<f32> = (0..grid.n * grid.n)
            .map(|s| (30.0 * grid.x(s % grid.n) - 12.0 * grid.x(s / grid.n) + 5.0) as f32)
            .collect();
        for sub in &w.subapertures {
            let gx: f32 = sub
                .samples
                .iter()
                .zip(&sub.wx)
                .map(|(&s, w)| w * opd[s as usize])
                .sum();
            let gy: f32 = sub
                .samples
                .iter()
                .zip(&sub.wy)
                .map(|(&s, w)| w * opd[s as usize])
                .sum();
            assert!(
                (gx - 30.0).abs() < 1e-2 && (gy + 12.0).abs() < 1e-2,
                "{gx} {gy}"
            );
        }
    }
}
