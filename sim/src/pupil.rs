//! The pupil on the phase grid: the Keck segmented pupil or a disc.

use config::{GeometryConfig, PupilConfig, PupilShape};
/// Keck segment size: 1.8 m corner to corner.
pub const KECK_SEGMENT_CIRCUMRADIUS_M: f64 = 0.9;
/// Keck central obscuration diameter, m.
pub const KECK_OBSCURATION_M: f64 = 2.6;

/// The square phase grid that spans the lenslet array (`subapertures` pitches).
#[derive(Clone, Debug)]
pub struct PupilGrid {
    /// Samples across.
    pub n: usize,
    /// Sample spacing, m.
    pub dx: f64,
    /// The lenslet array and DM it spans (sim.geometry).
    pub geometry: GeometryConfig,
    /// `mask[y * n + x]`: the sample is in the light.
    pub mask: Vec<bool>,
}

impl PupilGrid {
    pub fn new(
        cfg: &PupilConfig,
        geometry: &GeometryConfig,
        samples_per_subaperture: usize,
    ) -> PupilGrid {
        let subapertures = geometry.subapertures as usize;
        let n = subapertures * samples_per_subaperture;
        let dx = geometry.pitch_m / samples_per_subaperture as f64;
        let mut mask = vec![false; n * n];
        for y in 0..n {
            for x in 0..n {
                let (px, py) = (Self::coordinate(n, dx, x), Self::coordinate(n, dx, y));
                mask[y * n + x] = match cfg.shape {
                    PupilShape::Keck => in_keck_pupil(px, py),
                    PupilShape::Circular => {
                        let r = (px * px + py * py).sqrt();
                        r <= cfg.circular_diameter_m / 2.0 && r >= cfg.circular_obscuration_m / 2.0
                    }
                };
            }
        }
        PupilGrid {
            n,
            dx,
            geometry: geometry.clone(),
            mask,
        }
    }

    /// Position in metres of sample index `i` along either axis (centre at 0).
    pub fn coordinate(n: usize, dx: f64, i: usize) -> f64 {
        (i as f64 + 0.5 - n as f64 / 2.0) * dx
    }

    pub fn x(&self, i: usize) -> f64 {
        Self::coordinate(self.n, self.dx, i)
    }

    pub fn illuminated_area_m2(&self) -> f64 {
        self.mask.iter().filter(|m| **m).count() as f64 * self.dx * self.dx
    }
}

/// Inside one of the 36 hexagonal segments and outside the obscuration.
///
/// Segment centres lie on a hexagonal lattice of spacing √3·0.9 m (flat to
/// flat, gaps ignored), rings 1 to 3 around the empty centre; each segment's
/// flats face its six neighbours.
pub fn in_keck_pupil(x: f64, y: f64) -> bool {
    if (x * x + y * y).sqrt() < KECK_OBSCURATION_M / 2.0 {
        return false;
    }
    let apothem = KECK_SEGMENT_CIRCUMRADIUS_M * 3f64.sqrt() / 2.0;
    let spacing = 2.0 * apothem;
    // Axial lattice coordinates of the point, then test the nearby centres.
    let b = y / (spacing * 3f64.sqrt() / 2.0);
    let a = x / spacing - b / 2.0;
    let (a0, b0) = (a.round() as i64, b.round() as i64);
    for da in -1..=1 {
        for db in -1..=1 {
            let (ia, ib) = (a0 + da, b0 + db);
            let ring = ia.abs().max(ib.abs()).max((ia + ib).abs());
            if !(1..=3).contains(&ring) {
                continue;
            }
            let cx = spacing * (ia as f64 + ib as f64 / 2.0);
            let cy = spacing * ib as f64 * 3f64.sqrt() / 2.0;
            let (dx, dy) = (x - cx, y - cy);
            let inside = (0..3).all(|k| {
                let th = k as f64 * std::f64::consts::PI / 3.0;
                (dx * th.cos() + dy * th.sin()).abs() <= apothem
            });
            if inside {
                return true;
            }
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keck_pupil_has_36_segments_and_its_published_size() {
        let grid = PupilGrid::new(&PupilConfig::default(), &GeometryConfig::default(), 32);
        // 36 hexagons of 2.104 m² less the part of ring 1 under the 2.6 m obscuration.
        let hex = 3.0 * 3f64.sqrt() / 2.0 * 0.81;
        let area = grid.illuminated_area_m2();
        assert!(
            area < 36.0 * hex && area > 36.0 * hex - std::f64::consts::PI * 1.3f64.powi(2),
            "{area}"
        );
        // Largest extent: 10.95 m across flats of the outer corner segments.
        let mut rmax: f64 = 0.0;
        for y in 0..grid.n {
            for x in 0..grid.n {
                if grid.mask[y * grid.n + x] {
                    rmax = rmax.max(grid.x(x).hypot(grid.x(y)));
                }
            }
        }
        assert!((2.0 * rmax - 10.95).abs() < 0.2, "{}", 2.0 * rmax);
    }
}
