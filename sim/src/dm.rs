//! The DM (Fried geometry: the Xinetics' 349 actuators on Keck-II, or any
//! sim.geometry; Gaussian influence functions, stroke limit) and the
//! tip/tilt mirror, both acting after the configured, possibly fractional,
//! latency.

use crate::pupil::PupilGrid;
use config::{DmConfig, GeometryConfig};
use protocol::MirrorCommand;

/// Separable influence: the surface of actuator (i, j) at grid sample (x, y)
/// is `g[x][i]·g[y][j]`. Weights below 1e-4 are dropped.
#[derive(Clone, Debug)]
pub struct Influence {
    pub n: usize,
    /// Actuators across the grid (21 on Keck-II).
    pub across: usize,
    /// `weights[s * across + a]`: 1-D influence of actuator column a at sample s.
    pub weights: Vec<f32>,
    /// Non-zero actuator range [lo, hi) for each sample.
    pub ranges: Vec<(usize, usize)>,
    pub sigma_m: f64,
}

impl Influence {
    pub fn gaussian(grid: &PupilGrid, coupling: f64) -> Influence {
        // exp(−p²/(2σ²)) = coupling.
        let geometry = &grid.geometry;
        let sigma_m = geometry.pitch_m / (2.0 * (1.0 / coupling).ln()).sqrt();
        let n = grid.n;
        let across = geometry.actuators_across();
        let mut weights = vec![0.0f32; n * across];
        let mut ranges = vec![(0, 0); n];
        for s in 0..n {
            let x = grid.x(s);
            let (mut lo, mut hi) = (across, 0);
            for a in 0..across {
                let xa = geometry.actuator_offset_m(a);
                let w = (-(x - xa).powi(2) / (2.0 * sigma_m * sigma_m)).exp();
                if w > 1e-4 {
                    weights[s * across + a] = w as f32;
                    lo = lo.min(a);
                    hi = hi.max(a + 1);
                }
            }
            ranges[s] = (lo, hi);
        }
        Influence {
            n,
            across,
            weights,
            ranges,
            sigma_m,
        }
    }
}

/// Turns grid commands (across × across) into a wavefront on the phase grid.
pub struct ShapeBuilder {
    influence: Influence,
    /// across × n scratch: grid commands convolved along x.
    along_x: Vec<f32>,
}

impl ShapeBuilder {
    pub fn new(influence: Influence) -> ShapeBuilder {
        let n = influence.n;
        ShapeBuilder {
            along_x: vec![0.0; influence.across * n],
            influence,
        }
    }

    pub fn influence(&self) -> &Influence {
        &self.influence
    }

    /// `out[y * n + x] = Σ_ij grid[j * across + i] g[x][i] g[y][j]` (nm of OPD).
    pub fn build(&mut self, grid_nm: &[f32], out: &mut [f32]) {
        let n = self.influence.n;
        let g = self.influence.across;
        assert_eq!(grid_nm.len(), g * g);
        let w = &self.influence.weights;
        // along_x[j][x] = Σ_i grid[j][i] g[x][i]: the n × across weights times each row.
        for j in 0..g {
            kernels::matvec(
                w,
                &grid_nm[j * g..(j + 1) * g],
                &mut self.along_x[j * n..(j + 1) * n],
            );
        }
        for y in 0..n {
            let dst = &mut out[y * n..(y + 1) * n];
            dst.fill(0.0);
            let (lo, hi) = self.influence.ranges[y];
            for j in lo..hi {
                kernels::axpy(dst, w[y * g + j], &self.along_x[j * n..(j + 1) * n]);
            }
        }
    }
}

/// The mirrors behind the loop latency: the command from frame k is on the
/// mirror for exposure k + L; a fractional L blends the two commands that
/// share the exposure: (1−f)·c_{k−⌊L⌋} + f·c_{k−⌊L⌋−1}.
pub struct DelayedMirrors {
    delay_whole: u64,
    delay_fraction: f32,
    slots: Vec<(u64, MirrorCommand)>,
    stroke_nm: f32,
    tt_stroke_nm_per_m: f32,
    /// Grid positions of the valid actuators, index into the across × across grid.
    grid_index: Vec<usize>,
    /// What was on the mirror for the last exposure.
    pub on_mirror: MirrorCommand,
    pub on_mirror_grid: Vec<f32>,
    /// Frame counter of the newest command in `on_mirror` (None: flat, no command yet).
    pub on_mirror_frame: Option<u64>,
    pub clipped_last_command: u32,
}

impl DelayedMirrors {
    pub fn new(cfg: &DmConfig, geometry: &GeometryConfig, latency_frames: f64) -> DelayedMirrors {
        let delay_whole = latency_frames.floor() as u64;
        let across = geometry.actuators_across();
        let grid_index: Vec<usize> = geometry
            .valid_actuators()
            .iter()
            .map(|&(i, j)| j * across + i)
            .collect();
        let flat = MirrorCommand::flat(grid_index.len());
        // 1 mas = 4.848e-9 rad = 4.848 nm of OPD per metre.
        let tt_stroke_nm_per_m = (cfg.tt_stroke_mas * 4.848_137) as f32;
        DelayedMirrors {
            delay_whole,
            delay_fraction: (latency_frames - delay_whole as f64) as f32,
            slots: vec![(u64::MAX, flat.clone()); delay_whole as usize + 2],
            stroke_nm: cfg.stroke_nm as f32,
            tt_stroke_nm_per_m,
            grid_index,
            on_mirror: flat,
            on_mirror_grid: vec![0.0; across * across],
            on_mirror_frame: None,
            clipped_last_command: 0,
        }
    }

    /// Frames that can be exposed after frame k before the command from
    /// frame k is needed: exposure j uses the commands of j − ⌊L⌋ and
    /// j − ⌊L⌋ − 1, so ⌊L⌋ − 1 (at most one: more would only need buffers).
    pub fn frames_ahead(&self) -> usize {
        (self.delay_whole as usize).saturating_sub(1).min(1)
    }

    /// Actuators driven (349 on Keck-II).
    pub fn actuators(&self) -> usize {
        self.grid_index.len()
    }

    /// Accept a command; the hardware enforces its stroke whatever it is
    /// sent. A command for another number of actuators is refused.
    pub fn receive(&mut self, command: &MirrorCommand) -> Result<(), String> {
        if command.actuators_nm.len() != self.actuators() {
            return Err(format!(
                "a command for {} actuators: this DM has {}",
                command.actuators_nm.len(),
                self.actuators()
            ));
        }
        let slot = (command.frame_counter % self.slots.len() as u64) as usize;
        let (counter, c) = &mut self.slots[slot];
        c.assign(command);
        let mut clipped = 0;
        for a in c.actuators_nm.iter_mut() {
            if !a.is_finite() {
                *a = 0.0;
            }
            if a.abs() > self.stroke_nm {
                *a = a.clamp(-self.stroke_nm, self.stroke_nm);
                clipped += 1;
            }
        }
        for t in c.tip_tilt_nm_per_m.iter_mut() {
            *t = if t.is_finite() {
                t.clamp(-self.tt_stroke_nm_per_m, self.tt_stroke_nm_per_m)
            } else {
                0.0
            };
        }
        self.clipped_last_command = clipped;
        *counter = command.frame_counter;
        Ok(())
    }

    /// Set `on_mirror` for exposure `frame`: the newest command received
    /// that the latency lets it see. On time, that is c_{k−⌊L⌋}, blended with
    /// c_{k−⌊L⌋−1}; a command that came late (the loop fell behind the
    /// camera) is on the mirror from the exposure after it arrived, as a real
    /// DM applies what it receives; before any command the mirror is flat.
    pub fn advance_to(&mut self, frame: u64) {
        let newer = frame as i64 - self.delay_whole as i64;
        let f = self.delay_fraction;
        let latest = self
            .slots
            .iter()
            .filter(|s| s.0 != u64::MAX && (s.0 as i64) <= newer)
            .max_by_key(|s| s.0);
        let m = &mut self.on_mirror;
        match latest {
            Some((j, a)) if *j as i64 == newer => {
                m.assign(a);
                if let Some(b) = command_for(&self.slots, newer - 1).filter(|_| f > 0.0) {
                    for (x, y) in m.actuators_nm.iter_mut().zip(&b.actuators_nm) {
                        *x = (1.0 - f) * *x + f * y;
                    }
                    for (x, y) in m.tip_tilt_nm_per_m.iter_mut().zip(&b.tip_tilt_nm_per_m) {
                        *x = (1.0 - f) * *x + f * y;
                    }
                }
                self.on_mirror_frame = Some(*j);
            }
            // Older: c_{k−⌊L⌋} never came (a lost frame) or is still in
            // flight; the newest that did is on the mirror whole.
            Some((j, a)) => {
                m.assign(a);
                self.on_mirror_frame = Some(*j);
            }
            None if newer < 0 || self.on_mirror_frame.is_none() => {
                m.frame_counter = 0;
                m.timestamp_ns = 0;
                m.flatten();
                self.on_mirror_frame = None;
            }
            None => {}
        }
        for (k, &g) in self.grid_index.iter().enumerate() {
            self.on_mirror_grid[g] = self.on_mirror.actuators_nm[k];
        }
    }

    pub fn stroke_nm(&self) -> f32 {
        self.stroke_nm
    }

    pub fn tt_stroke_nm_per_m(&self) -> f32 {
        self.tt_stroke_nm_per_m
    }

    pub fn grid_index(&self) -> &[usize] {
        &self.grid_index
    }
}

/// The command received for frame `frame`, if its slot still holds it.
fn command_for(slots: &[(u64, MirrorCommand)], frame: i64) -> Option<&MirrorCommand> {
    if frame < 0 {
        return None;
    }
    let slot = &slots[(frame as u64 % slots.len() as u64) as usize];
    (slot.0 == frame as u64).then_some(&slot.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exactly_349_valid_actuators() {
        let keck = GeometryConfig::default();
        assert_eq!(keck.valid_actuators().len(), 349);
        // The same set as the Xinetics' i² + j² ≤ 112 on the centred 21 × 21 grid.
        for (i, j) in keck.valid_actuators() {
            let (x, y) = (i as i32 - 10, j as i32 - 10);
            assert!(x * x + y * y <= 112, "({x}, {y})");
        }
    }

    #[test]
    fn gaussian_influence_has_the_configured_coupling() {
        let grid = PupilGrid::new(
            &config::PupilConfig::default(),
            &config::GeometryConfig::default(),
            8,
        );
        let inf = Influence::gaussian(&grid, 0.15);
        let pitch = grid.geometry.pitch_m;
        assert!((inf.sigma_m / pitch - 0.513).abs() < 0.001);
        let sigma = inf.sigma_m;
        let mut b = ShapeBuilder::new(inf);
        let mut cmd = [0.0f32; 21 * 21];
        cmd[10 * 21 + 10] = 100.0; // the centre actuator, at (0, 0)
        let mut out = vec![0.0; grid.n * grid.n];
        b.build(&cmd, &mut out);
        // Samples straddle the actuator (0,0) at ±dx/2: interpolate the peak
        // from a 2-D Gaussian of known σ and compare one pitch away.
        let n = grid.n;
        let peak = out[(n / 2) * n + n / 2];
        let neighbour = out[(n / 2) * n + n / 2 + 8];
        let ratio = neighbour / peak;
        let expected = (-(pitch.powi(2) + pitch * grid.dx) / (2.0 * sigma * sigma)).exp();
        assert!(
            (ratio as f64 / expected - 1.0).abs() < 0.01,
            "{ratio} vs {expected}"
        );
    }

    #[test]
    fn fractional_latency_blends_two_commands() {
        let mut m = DelayedMirrors::new(&DmConfig::default(), &GeometryConfig::default(), 1.7);
        for k in 0..5u64 {
            let mut c = MirrorCommand {
                frame_counter: k,
                ..MirrorCommand::flat(349)
            };
            c.actuators_nm[0] = 10.0 * k as f32;
            m.receive(&c).unwrap();
        }
        m.advance_to(4);
        // 0.3·c_3 + 0.7·c_2
        assert!((m.on_mirror.actuators_nm[0] - (0.3 * 30.0 + 0.7 * 20.0)).abs() < 1e-4);
    }

    /// A loop that falls behind the camera: its commands arrive after the
    /// exposures the latency meant them for. The mirror takes each as it
    /// comes (and says which), rather than holding an old one while it waits
    /// for a command of exactly the right age.
    #[test]
    fn late_commands_reach_the_mirror_when_they_arrive() {
        let mut m = DelayedMirrors::new(&DmConfig::default(), &GeometryConfig::default(), 2.6);
        let command = |k: u64| {
            let mut c = MirrorCommand {
                frame_counter: k,
                ..MirrorCommand::flat(349)
            };
            c.actuators_nm[0] = 10.0 * (k + 1) as f32;
            c.tip_tilt_nm_per_m[1] = k as f32;
            c
        };
        m.receive(&command(0)).unwrap();
        m.receive(&command(1)).unwrap();
        m.advance_to(3);
        // On time: 0.4·c_1 + 0.6·c_0.
        assert!((m.on_mirror.actuators_nm[0] - (0.4 * 20.0 + 0.6 * 10.0)).abs() < 1e-4);
        assert_eq!(m.on_mirror_frame, Some(1));
        // Five frames behind: exposure e sees c_{e−5}, the newest received.
        for e in 6..40u64 {
            m.receive(&command(e - 5)).unwrap();
            m.advance_to(e);
            assert_eq!(m.on_mirror_frame, Some(e - 5), "exposure {e}");
            assert_eq!(m.on_mirror.actuators_nm[0], 10.0 * (e - 4) as f32);
            assert_eq!(m.on_mirror.tip_tilt_nm_per_m[1], (e - 5) as f32);
        }
        // A command younger than the latency allows is not yet seen.
        m.receive(&command(39)).unwrap();
        m.advance_to(40);
        assert_eq!(m.on_mirror_frame, Some(34));
    }

    #[test]
    fn stroke_is_enforced_and_counted() {
        let mut m = DelayedMirrors::new(&DmConfig::default(), &GeometryConfig::default(), 2.0);
        let mut c = MirrorCommand::flat(349);
        c.actuators_nm[3] = 1e6;
        c.actuators_nm[4] = -1e6;
        m.receive(&c).unwrap();
        assert_eq!(m.clipped_last_command, 2);
        m.advance_to(2);
        assert_eq!(m.on_mirror.actuators_nm[3], 4000.0);
    }
}
