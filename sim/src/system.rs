//! The simulated Keck-II AO system behind the [`AoHardware`] trait: the
//! atmosphere (sky) or the injected DM turbulence (bench), the mirrors after
//! the loop latency, the SHWFS and the OCAM2k.

use crate::atmosphere::Atmosphere;
use crate::camera::Ocam2k;
use crate::dm::{DelayedMirrors, Influence, ShapeBuilder};
use crate::pupil::PupilGrid;
use crate::shwfs::{Shwfs, PIXELS_PER_SUBAPERTURE};
use config::{Config, SimMode};
use protocol::hardware::{AoHardware, HardwareError, LightSource, WfsGeometry};
use protocol::{
    marechal_strehl, monotonic_ns, CameraFrame, MirrorCommand, TruthMetrics, STREHL_WAVELENGTH_NM,
};

/// Least-squares fit of a phase on the full actuator grid (21×21 on
/// Keck-II) of separable Gaussians: C = Fx Φ Fxᵀ with Fx = (GᵀG)⁻¹Gᵀ
/// (across × n). The bench injects the fitted shape on the valid actuators.
struct BenchFit {
    across: usize,
    fx: Vec<f32>,
    tmp: Vec<f32>,
}

impl BenchFit {
    fn new(influence: &Influence) -> BenchFit {
        let n = influence.n;
        let across = influence.across;
        let g = |s: usize, a: usize| influence.weights[s * across + a] as f64;
        let mut gtg = faer::Mat::<f64>::zeros(across, across);
        for a in 0..across {
            for b in 0..across {
                gtg[(a, b)] = (0..n).map(|s| g(s, a) * g(s, b)).sum();
            }
        }
        let gt = faer::Mat::<f64>::from_fn(across, n, |a, s| g(s, a));
        let llt = gtg
            .llt(faer::Side::Lower)
            .expect("GᵀG is positive definite");
        let sol = faer::linalg::solvers::Solve::solve(&llt, &gt);
        let fx = (0..across)
            .flat_map(|a| (0..n).map(move |s| (a, s)))
            .map(|(a, s)| sol[(a, s)] as f32)
            .collect();
        BenchFit {
            across,
            fx,
            tmp: vec![0.0; n * across],
        }
    }

    /// Fit `phase` (n×n) into `grid` (across × across).
    fn fit(&mut self, phase: &[f32], n: usize, grid: &mut [f32]) {
        let g = self.across;
        // tmp[y][i] = Σ_x Φ[y][x] Fx[i][x]
        for y in 0..n {
            let row = &phase[y * n..(y + 1) * n];
            for i in 0..g {
                let f = &self.fx[i * n..(i + 1) * n];
                self.tmp[y * g + i] = row.iter().zip(f).map(|(a, b)| a * b).sum();
            }
        }
        // grid[j][i] = Σ_y Fx[j][y] tmp[y][i]
        for j in 0..g {
            for i in 0..g {
                let mut s = 0.0;
                for y in 0..n {
                    s += self.fx[j * n + y] * self.tmp[y * g + i];
                }
                grid[j * g + i] = s;
            }
        }
    }
}

/// The DM's fitting error: the least-squares fit of a phase over the pupil
/// by the valid actuators' influence functions, c = (AᵀA)⁻¹Aᵀφ with A the
/// influences on the pupil's samples (P × M). What is left, φ − A·c, no
/// command of this DM can correct.
struct DmFit {
    /// The pupil's samples (indices into the n × n grid).
    pixels: Vec<usize>,
    /// A, by actuator: influence of actuator a at pupil sample p is `a[a * P + p]`.
    a: Vec<f32>,
    llt: faer::linalg::solvers::Llt<f64>,
    /// φ − A·c on the grid (zero outside the pupil).
    left: Vec<f32>,
}

impl DmFit {
    fn new(grid: &PupilGrid, shapes: &mut ShapeBuilder, grid_index: &[usize]) -> DmFit {
        let n = grid.n;
        let pixels: Vec<usize> = (0..n * n).filter(|&i| grid.mask[i]).collect();
        let (p, m) = (pixels.len(), grid_index.len());
        let across = shapes.influence().across;
        let mut poke = vec![0.0f32; across * across];
        let mut surface = vec![0.0f32; n * n];
        let mut a = vec![0.0f32; m * p];
        for (k, &g) in grid_index.iter().enumerate() {
            poke.fill(0.0);
            poke[g] = 1.0;
            shapes.build(&poke, &mut surface);
            for (dst, &i) in a[k * p..(k + 1) * p].iter_mut().zip(&pixels) {
                *dst = surface[i];
            }
        }
        let am = faer::MatRef::from_column_major_slice(&a, p, m);
        let am64 = faer::Mat::<f64>::from_fn(p, m, |i, j| am[(i, j)] as f64);
        let mut ata = am64.transpose() * &am64;
        // A whisper of ridge for actuators that barely reach the pupil.
        let ridge = 1e-9 * (0..m).map(|j| ata[(j, j)]).fold(0.0, f64::max);
        for j in 0..m {
            ata[(j, j)] += ridge;
        }
        let llt = ata
            .llt(faer::Side::Lower)
            .expect("the influences' Gram matrix is positive definite");
        DmFit {
            pixels,
            a,
            llt,
            left: vec![0.0; n * n],
        }
    }

    /// φ − A·c for the least-squares c, on the grid.
    fn fit(&mut self, phase: &[f32]) -> &[f32] {
        let p = self.pixels.len();
        let m = self.a.len() / p;
        let values: Vec<f64> = self.pixels.iter().map(|&i| phase[i] as f64).collect();
        let b = faer::Mat::<f64>::from_fn(m, 1, |j, _| {
            self.a[j * p..(j + 1) * p]
                .iter()
                .zip(&values)
                .map(|(x, y)| *x as f64 * y)
                .sum()
        });
        let c = faer::linalg::solvers::Solve::solve(&self.llt, &b);
        let mut fitted = vec![0.0f64; p];
        for j in 0..m {
            let cj = c[(j, 0)];
            for (f, x) in fitted.iter_mut().zip(&self.a[j * p..(j + 1) * p]) {
                *f += cj * *x as f64;
            }
        }
        self.left.fill(0.0);
        for ((&i, v), f) in self.pixels.iter().zip(&values).zip(&fitted) {
            self.left[i] = (v - f) as f32;
        }
        &self.left
    }
}

/// Piston and tip/tilt removal over the pupil: the mask and centred
/// coordinates are laid out on the whole grid so the sums vectorise.
struct PupilStatistics {
    /// 1 in the pupil, 0 outside, on the full grid.
    weight: Vec<f32>,
    /// weight × centred x and y coordinates.
    wx: Vec<f32>,
    wy: Vec<f32>,
    count: f64,
    inv: [[f64; 2]; 2],
}

impl PupilStatistics {
    fn new(grid: &PupilGrid) -> PupilStatistics {
        let n = grid.n;
        let weight: Vec<f32> = grid
            .mask
            .iter()
            .map(|&m| if m { 1.0 } else { 0.0 })
            .collect();
        let count = weight.iter().map(|&w| w as f64).sum::<f64>();
        let (mut mx, mut my) = (0.0, 0.0);
        for (s, w) in weight.iter().enumerate() {
            mx += *w as f64 * grid.x(s % n) / count;
            my += *w as f64 * grid.x(s / n) / count;
        }
        let wx: Vec<f32> = (0..n * n)
            .map(|s| weight[s] * (grid.x(s % n) - mx) as f32)
            .collect();
        let wy: Vec<f32> = (0..n * n)
            .map(|s| weight[s] * (grid.x(s / n) - my) as f32)
            .collect();
        let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
        for (a, b) in wx.iter().zip(&wy) {
            sxx += (*a as f64).powi(2);
            syy += (*b as f64).powi(2);
            sxy += *a as f64 * *b as f64;
        }
        let det = sxx * syy - sxy * sxy;
        PupilStatistics {
            weight,
            wx,
            wy,
            count,
            inv: [[syy / det, -sxy / det], [-sxy / det, sxx / det]],
        }
    }

    /// (piston-removed RMS, piston- and tip/tilt-removed RMS), nm.
    fn rms(&self, opd: &[f32]) -> (f64, f64) {
        let s = kernels::dot(&self.weight, opd) as f64;
        let s2 = weighted_sum_of_squares(&self.weight, opd);
        let sx = kernels::dot(&self.wx, opd) as f64;
        let sy = kernels::dot(&self.wy, opd) as f64;
        let m = self.count;
        let var = (s2 / m - (s / m).powi(2)).max(0.0);
        let gx = self.inv[0][0] * sx + self.inv[0][1] * sy;
        let gy = self.inv[1][0] * sx + self.inv[1][1] * sy;
        let var_tt = (var - (gx * sx + gy * sy) / m).max(0.0);
        (var.sqrt(), var_tt.sqrt())
    }
}

kernels::simd! {
    /// Σ wᵢ vᵢ² (f32 lanes summed in f64 per block of 256, as precise as the dot).
    fn weighted_sum_of_squares(w: &[f32], v: &[f32]) -> f64 {
        let mut total = 0.0f64;
        for (w, v) in w.chunks(256).zip(v.chunks(256)) {
            let mut acc = [0.0f32; 8];
            let (wc, vc) = (w.chunks_exact(8), v.chunks_exact(8));
            let tail: f32 = wc.remainder().iter().zip(vc.remainder()).map(|(w, v)| w * v * v).sum();
            for (w, v) in wc.zip(vc) {
                for l in 0..8 {
                    acc[l] += w[l] * v[l] * v[l];
                }
            }
            total += acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64;
        }
        total
    }
}

kernels::simd! {
    /// One row of the residual: atmosphere − g·mirror − (tx·x + ty·y).
    fn residual_row(out: &mut [f32], atmosphere: &[f32], mirror: &[f32], dm_gain: f32, tilt: [f32; 2], x: &[f32], y: f32) {
        for (((o, a), m), x) in out.iter_mut().zip(atmosphere).zip(mirror).zip(x) {
            *o = a - dm_gain * m - (tilt[0] * x + tilt[1] * y);
        }
    }
}

/// Frames of atmosphere [`AoHardware::skip_frames`] moves on at most
/// (10 s at 1 kHz; ≈ 40 µs each).
pub const MAX_SKIPPED_FRAMES: u64 = 10_000;

pub struct SimulatedAo {
    grid: PupilGrid,
    atmosphere: Atmosphere,
    shapes: ShapeBuilder,
    mirrors: DelayedMirrors,
    shwfs: Shwfs,
    camera: Ocam2k,
    bench: Option<BenchFit>,
    /// The fitting error's fit, made at its first use ([`SimulatedAo::fitting_error_nm`]).
    dm_fit: Option<Box<DmFit>>,
    pupil: PupilStatistics,
    source: LightSource,
    /// sim.dm.observing_gain: the DM's response to commands under science light.
    observing_gain: f32,
    /// The OCAM2k as it describes itself (from sim.camera and the rate).
    description: protocol::hardware::CameraDescription,
    frame_counter: u64,
    settle_frames: usize,
    /// Phase-grid buffers, nm of OPD.
    atmosphere_opd: Vec<f32>,
    mirror_opd: Vec<f32>,
    residual_opd: Vec<f32>,
    photons: Vec<f32>,
    /// Actuator-grid buffers (across × across): the bench's injected shape,
    /// the fit it is cut from, and bench − mirror.
    bench_grid: Vec<f32>,
    bench_fit_grid: Vec<f32>,
    bench_command_nm: Vec<f32>,
    diff_grid: Vec<f32>,
    truth: TruthMetrics,
    grid_x: Vec<f32>,
    /// Nanoseconds spent in each part over all frames: atmosphere, wavefront
    /// (mirrors and residual), truth, SHWFS, camera.
    pub part_ns: [u64; 5],
}

impl SimulatedAo {
    pub fn new(cfg: &Config) -> SimulatedAo {
        let s = &cfg.sim;
        let sps = s.samples_per_subaperture as usize;
        let grid = PupilGrid::new(&s.pupil, &s.geometry, sps);
        let rate = cfg.r#loop.frame_rate_hz;
        let atmosphere = Atmosphere::new(&s.turbulence, grid.n, grid.dx, rate, s.seed);
        let influence = Influence::gaussian(&grid, s.dm.coupling);
        let bench = (s.mode == SimMode::Bench).then(|| BenchFit::new(&influence));
        let seeing = (s.mode == SimMode::Sky).then_some(s.turbulence.r0_m);
        let shwfs = Shwfs::new(&grid, &s.shwfs, &s.star, rate, seeing);
        let roi = shwfs.roi;
        let mut simulated = vec![false; roi.pixels()];
        for sub in &shwfs.subapertures {
            for y in 0..PIXELS_PER_SUBAPERTURE {
                for x in 0..PIXELS_PER_SUBAPERTURE {
                    simulated[(sub.iy * PIXELS_PER_SUBAPERTURE + y) * roi.side
                        + sub.ix * PIXELS_PER_SUBAPERTURE
                        + x] = true;
                }
            }
        }
        let camera = Ocam2k::new(
            &s.camera,
            s.noise,
            rate,
            s.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            roi,
            simulated,
        );
        // The brightest pixel of a spot centred on a pixel.
        let spot = shwfs.spot();
        let peak_e =
            shwfs.photons_per_subaperture * s.camera.qe * (spot.cdf(0.5) - spot.cdf(-0.5)).powi(2);
        let peak_adu = s.camera.bias_adu + peak_e * camera.adu_per_input_electron();
        if peak_adu > camera.full_scale_adu() {
            tracing::warn!(
                peak_adu = peak_adu.round(),
                full_scale = camera.full_scale_adu(),
                "a spot centred on a pixel saturates it on average (14 bits): lower sim.camera.em_gain or use a fainter star"
            );
        }
        let n = grid.n;
        let latency = s.true_latency_frames(cfg.r#loop.latency_frames);
        let grid_x = (0..n).map(|i| grid.x(i) as f32).collect();
        let mirrors = DelayedMirrors::new(&s.dm, &s.geometry, latency);
        let actuators = mirrors.actuators();
        let grid_len = influence.across * influence.across;
        let description = protocol::hardware::CameraDescription::ocam2k(
            s.camera.bits,
            s.camera.full_scale_adu(),
            (s.camera.e_per_adu / s.camera.em_gain) as f32,
            rate,
        );
        SimulatedAo {
            description,
            pupil: PupilStatistics::new(&grid),
            dm_fit: None,
            atmosphere,
            shapes: ShapeBuilder::new(influence),
            mirrors,
            shwfs,
            camera,
            bench,
            source: LightSource::Science,
            observing_gain: s.dm.observing_gain as f32,
            frame_counter: 0,
            settle_frames: latency.ceil() as usize + 1,
            atmosphere_opd: vec![0.0; n * n],
            mirror_opd: vec![0.0; n * n],
            residual_opd: vec![0.0; n * n],
            photons: vec![0.0; roi.pixels()],
            bench_grid: vec![0.0; grid_len],
            bench_fit_grid: vec![0.0; grid_len],
            bench_command_nm: vec![0.0; actuators],
            diff_grid: vec![0.0; grid_len],
            truth: TruthMetrics::default(),
            grid_x,
            grid,
            part_ns: [0; 5],
        }
    }

    pub fn grid(&self) -> &PupilGrid {
        &self.grid
    }

    pub fn atmosphere(&self) -> &Atmosphere {
        &self.atmosphere
    }

    /// The Shack-Hartmann sensor: its subapertures, photon count and spot.
    pub fn shwfs(&self) -> &Shwfs {
        &self.shwfs
    }

    /// Number of valid subapertures of the sensor.
    pub fn valid_subapertures(&self) -> usize {
        self.shwfs.subapertures.len()
    }

    /// Bench mode: the turbulence injected on the valid actuators in the last frame, nm.
    pub fn bench_command_nm(&self) -> &[f32] {
        &self.bench_command_nm
    }

    /// The DM's fitting error on the last exposure's turbulence: the RMS
    /// over the pupil (piston and tip/tilt removed, as the truth's
    /// `residual_rms_no_tt_nm`) of what is left after the least-squares fit
    /// of the turbulent phase by the valid actuators' influence functions,
    /// nm. No controller does better on this DM; the true residual less it
    /// in quadrature is the part a controller can act on. The first call
    /// builds the fit (M pokes and an M × M Gram matrix: about a second at
    /// Keck size); each costs 2·M·P multiply-adds (P pupil samples). Sky
    /// mode; the bench's turbulence is a DM shape (no fitting error): 0.
    pub fn fitting_error_nm(&mut self) -> f64 {
        if self.bench.is_some() {
            return 0.0;
        }
        let phase = std::mem::take(&mut self.atmosphere_opd);
        let e = self.fitting_error_of(&phase);
        self.atmosphere_opd = phase;
        e
    }

    /// The same for a phase of one's own (n × n, nm): the fit's residual RMS,
    /// piston and tip/tilt removed.
    pub fn fitting_error_of(&mut self, phase: &[f32]) -> f64 {
        assert_eq!(
            phase.len(),
            self.grid.n * self.grid.n,
            "a phase of n × n samples"
        );
        if self.dm_fit.is_none() {
            let index = self.mirrors.grid_index().to_vec();
            self.dm_fit = Some(Box::new(DmFit::new(&self.grid, &mut self.shapes, &index)));
        }
        let fit = self.dm_fit.as_mut().expect("made above");
        let left = fit.fit(phase);
        self.pupil.rms(left).1
    }

    /// The mirror's surface (n × n, nm) for `command_nm` on the valid
    /// actuators, tip/tilt mirror flat.
    pub fn dm_surface(&mut self, command_nm: &[f32]) -> Vec<f32> {
        let index = self.mirrors.grid_index();
        assert_eq!(
            command_nm.len(),
            index.len(),
            "one value per valid actuator"
        );
        let across = self.shapes.influence().across;
        let mut grid = vec![0.0f32; across * across];
        for (&g, &c) in index.iter().zip(command_nm) {
            grid[g] = c;
        }
        let mut out = vec![0.0f32; self.grid.n * self.grid.n];
        self.shapes.build(&grid, &mut out);
        out
    }

    /// Piston and tip/tilt removed RMS over the pupil of a phase (n × n, nm).
    pub fn pupil_rms_no_tt(&self, phase: &[f32]) -> f64 {
        self.pupil.rms(phase).1
    }

    /// The command that was on the mirrors during the last exposure.
    pub fn on_mirror(&self) -> &MirrorCommand {
        &self.mirrors.on_mirror
    }

    fn compute_wavefront(&mut self) {
        let n = self.grid.n;
        let science = self.source == LightSource::Science;
        let grid_index = self.mirrors.grid_index();
        match (&mut self.bench, science) {
            (Some(fit), true) => {
                // Bench: fit the screens onto the DM, keep the valid actuators.
                self.atmosphere.sample(&mut self.atmosphere_opd);
                let full = &mut self.bench_fit_grid;
                fit.fit(&self.atmosphere_opd, n, full);
                self.bench_grid.fill(0.0);
                for (k, &g) in grid_index.iter().enumerate() {
                    self.bench_grid[g] = full[g];
                    self.bench_command_nm[k] = full[g];
                }
                self.shapes
                    .build(&self.bench_grid, &mut self.atmosphere_opd);
            }
            (None, true) => self.atmosphere.sample(&mut self.atmosphere_opd),
            (_, false) => {
                self.atmosphere_opd.fill(0.0);
                self.bench_grid.fill(0.0);
            }
        }
        // Calibration (flat or dark source) sees the mirror as calibrated.
        let dm_gain = if science { self.observing_gain } else { 1.0 };
        for (d, (b, m)) in self
            .diff_grid
            .iter_mut()
            .zip(self.bench_grid.iter().zip(&self.mirrors.on_mirror_grid))
        {
            *d = b - dm_gain * m;
        }
        let [tx, ty] = self.mirrors.on_mirror.tip_tilt_nm_per_m;
        if self.bench.is_some() {
            // Bench: the residual is a DM shape, built in one pass.
            self.shapes.build(&self.diff_grid, &mut self.residual_opd);
            for y in 0..n {
                let yy = self.grid_x[y];
                for x in 0..n {
                    self.residual_opd[y * n + x] -= tx * self.grid_x[x] + ty * yy;
                }
            }
        } else {
            self.shapes
                .build(&self.mirrors.on_mirror_grid, &mut self.mirror_opd);
            for y in 0..n {
                let row = y * n..(y + 1) * n;
                residual_row(
                    &mut self.residual_opd[row.clone()],
                    &self.atmosphere_opd[row.clone()],
                    &self.mirror_opd[row],
                    dm_gain,
                    [tx, ty],
                    &self.grid_x,
                    self.grid_x[y],
                );
            }
        }
    }
}

impl AoHardware for SimulatedAo {
    fn geometry(&self) -> WfsGeometry {
        WfsGeometry {
            camera: self.description,
            pixels_per_subaperture: PIXELS_PER_SUBAPERTURE,
            subaperture_origins: self
                .shwfs
                .subapertures
                .iter()
                .map(|s| {
                    (
                        self.shwfs.roi.origin.0 + s.ix * PIXELS_PER_SUBAPERTURE,
                        self.shwfs.roi.origin.1 + s.iy * PIXELS_PER_SUBAPERTURE,
                    )
                })
                .collect(),
            actuator_positions_m: self
                .grid
                .geometry
                .valid_actuators()
                .into_iter()
                .map(|a| self.grid.geometry.actuator_position_m(a))
                .collect(),
            stroke_nm: self.mirrors.stroke_nm(),
            tt_stroke_nm_per_m: self.mirrors.tt_stroke_nm_per_m(),
        }
    }

    fn set_light_source(&mut self, source: LightSource) {
        self.source = source;
    }

    fn read_frame(&mut self, frame: &mut CameraFrame) -> Result<(), HardwareError> {
        let t0 = monotonic_ns();
        if self.source == LightSource::Science {
            self.atmosphere.advance();
        }
        let t1 = monotonic_ns();
        self.mirrors.advance_to(self.frame_counter);
        self.compute_wavefront();
        let t2 = monotonic_ns();
        let (rms, rms_tt) = self.pupil.rms(&self.residual_opd);
        let (ol, ol_tt) = self.pupil.rms(&self.atmosphere_opd);
        self.truth = TruthMetrics {
            residual_rms_nm: rms as f32,
            residual_rms_no_tt_nm: rms_tt as f32,
            open_loop_rms_nm: ol as f32,
            open_loop_rms_no_tt_nm: ol_tt as f32,
            strehl_k: marechal_strehl(rms, STREHL_WAVELENGTH_NM) as f32,
        };
        let t3 = monotonic_ns();
        let flux = if self.source == LightSource::Dark {
            0.0
        } else {
            1.0
        };
        self.shwfs
            .render(&self.residual_opd, flux, &mut self.photons);
        let t4 = monotonic_ns();
        self.camera.expose(&self.photons, frame);
        let t5 = monotonic_ns();
        for (p, d) in self
            .part_ns
            .iter_mut()
            .zip([t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4])
        {
            *p += d;
        }
        frame.frame_counter = self.frame_counter;
        frame.timestamp_ns = monotonic_ns();
        frame.width = protocol::FRAME_WIDTH as u32;
        frame.height = protocol::FRAME_HEIGHT as u32;
        self.frame_counter += 1;
        Ok(())
    }

    fn apply_command(&mut self, command: &MirrorCommand) -> Result<(), HardwareError> {
        self.mirrors.receive(command).map_err(HardwareError)
    }

    fn settle_frames(&self) -> usize {
        self.settle_frames
    }

    /// The exposures of a stall are lost: the counter skips them and the
    /// atmosphere moves on as it would have (up to [`MAX_SKIPPED_FRAMES`]
    /// frames of it; a longer stall resumes on an atmosphere that moved on
    /// that far, the frozen-flow statistics being the same).
    fn skip_frames(&mut self, frames: u64) {
        if self.source == LightSource::Science {
            for _ in 0..frames.min(MAX_SKIPPED_FRAMES) {
                self.atmosphere.advance();
            }
        }
        self.frame_counter += frames;
    }

    fn truth(&self) -> Option<TruthMetrics> {
        Some(self.truth)
    }

    fn mirror_command_frame(&self) -> Option<Option<u64>> {
        Some(self.mirrors.on_mirror_frame)
    }

    fn frames_ahead(&self) -> usize {
        self.mirrors.frames_ahead()
    }
}
