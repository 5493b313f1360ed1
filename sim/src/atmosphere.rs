//! Multi-layer frozen flow: each layer is an infinite screen that moves with
//! its wind, sampled on the pupil grid with sub-pixel (bilinear) shifts.

use crate::screen::{Edge, ExtrusionOperator, InfiniteScreen};
use crate::turbulence::{layers, Layer};
use config::TurbulenceConfig;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::sync::Arc;

/// Screen samples beyond the pupil grid on each side.
const MARGIN: usize = 4;

struct MovingLayer {
    layer: Layer,
    screen: InfiniteScreen,
    /// Sub-pixel position of the pupil on the screen, in [0, 1).
    fx: f64,
    fy: f64,
    /// Screen pixels moved per frame.
    step_x: f64,
    step_y: f64,
}

pub struct Atmosphere {
    layers: Vec<MovingLayer>,
    grid_n: usize,
    pub frame: u64,
}

impl Atmosphere {
    pub fn new(
        cfg: &TurbulenceConfig,
        grid_n: usize,
        dx: f64,
        frame_rate_hz: f64,
        seed: u64,
    ) -> Atmosphere {
        let mut rng = SmallRng::seed_from_u64(seed ^ 0x5eed_a7a0);
        let layer_list = layers(cfg, || rng.random::<f64>() * std::f64::consts::TAU);
        let op = Arc::new(ExtrusionOperator::new(grid_n + 2 * MARGIN, dx, cfg.l0_m));
        let dt = 1.0 / frame_rate_hz;
        let layers = layer_list
            .into_iter()
            .enumerate()
            .map(|(i, layer)| {
                let screen = InfiniteScreen::new(
                    op.clone(),
                    layer.r0(cfg.r0_m),
                    seed.wrapping_add(1000 * i as u64 + 17),
                );
                let v = layer.wind_speed_m_s * dt / dx;
                MovingLayer {
                    step_x: v * layer.wind_direction_rad.cos(),
                    step_y: v * layer.wind_direction_rad.sin(),
                    layer,
                    screen,
                    fx: 0.0,
                    fy: 0.0,
                }
            })
            .collect();
        Atmosphere {
            layers,
            grid_n,
            frame: 0,
        }
    }

    pub fn layers(&self) -> impl Iterator<Item = &Layer> {
        self.layers.iter().map(|l| &l.layer)
    }

    /// Move every layer on by one frame (frozen flow: φ(x, t) = φ₀(x − v t)).
    pub fn advance(&mut self) {
        for l in &mut self.layers {
            shift(&mut l.screen, &mut l.fx, l.step_x, Edge::Left, Edge::Right);
            shift(&mut l.screen, &mut l.fy, l.step_y, Edge::Top, Edge::Bottom);
        }
        self.frame += 1;
    }

    /// The summed OPD (nm) on the pupil grid, `out[y * n + x]`.
    pub fn sample(&self, out: &mut [f32]) {
        let n = self.grid_n;
        out.chunks_mut(n * 20)
            .enumerate()
            .for_each(|(chunk, rows)| {
                rows.fill(0.0);
                for l in &self.layers {
                    let sn = l.screen.n;
                    let (fx, fy) = (l.fx as f32, l.fy as f32);
                    let w00 = (1.0 - fx) * (1.0 - fy);
                    let w01 = fx * (1.0 - fy);
                    let w10 = (1.0 - fx) * fy;
                    let w11 = fx * fy;
                    let d = &l.screen.data;
                    for (k, dst) in rows.chunks_exact_mut(n).enumerate() {
                        let y = chunk * 20 + k;
                        let r0 = (MARGIN + y) * sn + MARGIN;
                        let r1 = r0 + sn;
                        bilinear_add(
                            dst,
                            &d[r0..r0 + n + 1],
                            &d[r1..r1 + n + 1],
                            [w00, w01, w10, w11],
                        );
                    }
                }
            });
    }
}

kernels::simd! {
    /// dst[x] += w₀₀·a[x] + w₀₁·a[x+1] + w₁₀·b[x] + w₁₁·b[x+1]: one row of a
    /// screen between rows `a` and `b` (each one sample longer than `dst`).
    fn bilinear_add(dst: &mut [f32], a: &[f32], b: &[f32], w: [f32; 4]) {
        let n = dst.len();
        let (a0, a1, b0, b1) = (&a[..n], &a[1..n + 1], &b[..n], &b[1..n + 1]);
        for x in 0..n {
            dst[x] += w[0] * a0[x] + w[1] * a1[x] + w[2] * b0[x] + w[3] * b1[x];
        }
    }
}

/// Move the sub-pixel position `f` by `−step` along one axis, extruding at the
/// `low` edge (position fell below 0) or the `high` edge (reached 1) to keep it in [0, 1).
fn shift(screen: &mut InfiniteScreen, f: &mut f64, step: f64, low: Edge, high: Edge) {
    *f -= step;
    while *f < 0.0 {
        screen.extrude(low);
        *f += 1.0;
    }
    while *f >= 1.0 {
        screen.extrude(high);
        *f -= 1.0;
    }
}
