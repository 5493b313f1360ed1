//! The hard-real-time step: one camera frame in, one DM command out.
//!
//! Every per-frame operation is here, in order. All state is allocated in
//! [`Pipeline::new`]; `step` allocates nothing, takes no lock, does no I/O
//! and formats nothing.

use crate::calibration::Calibration;
use config::LoopConfig;
use protocol::{CameraFrame, DmCommand, StepMetrics, N_ACTUATORS};

/// Gains of the control law, changeable between frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gains {
    pub gain: f32,
    pub leak: f32,
    pub tt_gain: f32,
    pub tt_leak: f32,
}

impl From<&LoopConfig> for Gains {
    fn from(c: &LoopConfig) -> Gains {
        Gains {
            gain: c.gain as f32,
            leak: c.leak as f32,
            tt_gain: c.tt_gain as f32,
            tt_leak: c.tt_leak as f32,
        }
    }
}

pub struct Pipeline {
    calibration: Calibration,
    pub gains: Gains,
    /// Slopes of the current frame minus the reference, pixels.
    slopes_px: Vec<f32>,
    /// Reconstructed residual r = R·s, nm of wavefront at the actuators.
    residual_nm: Vec<f32>,
    /// Integrator state: the high-order command, nm.
    command_nm: [f32; N_ACTUATORS],
    /// Integrator state: the tip/tilt command, nm/m.
    tt_nm_per_m: [f32; 2],
}

impl Pipeline {
    pub fn new(calibration: Calibration, gains: Gains) -> Pipeline {
        let n2 = calibration.reference_slopes_px.len();
        let m = calibration.reconstructor.len() / n2;
        assert_eq!(m, N_ACTUATORS);
        kernels::init();
        Pipeline {
            calibration,
            gains,
            slopes_px: vec![0.0; n2],
            residual_nm: vec![0.0; m],
            command_nm: [0.0; N_ACTUATORS],
            tt_nm_per_m: [0.0; 2],
        }
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The reconstructed residual of the last frame, nm.
    pub fn residual_nm(&self) -> &[f32] {
        &self.residual_nm
    }

    /// The slopes of the last frame minus the reference, pixels.
    pub fn slopes_px(&self) -> &[f32] {
        &self.slopes_px
    }

    /// Zero the integrators (the loop opens).
    pub fn reset(&mut self) {
        self.command_nm = [0.0; N_ACTUATORS];
        self.tt_nm_per_m = [0.0; 2];
    }

    /// One frame: pixels → slopes → residual → control law → command.
    pub fn step(&mut self, frame: &CameraFrame, out: &mut DmCommand) -> StepMetrics {
        let cal = &self.calibration;
        let n2 = self.slopes_px.len();
        let n = n2 / 2;

        // 1. Dark-subtracted, thresholded centre of gravity → slopes (px).
        let dark_subapertures = cal.centroider.centroids(frame, &mut self.slopes_px);
        for (s, r) in self.slopes_px.iter_mut().zip(&cal.reference_slopes_px) {
            *s -= r;
        }

        // 2. Tip/tilt: the mean slope drives the tip/tilt mirror.
        let mean_x = self.slopes_px[..n].iter().sum::<f32>() / n as f32;
        let mean_y = self.slopes_px[n..].iter().sum::<f32>() / n as f32;
        let t = &cal.tt_reconstructor;
        let tt_residual = [
            t[0][0] * mean_x + t[0][1] * mean_y,
            t[1][0] * mean_x + t[1][1] * mean_y,
        ];

        // 3. High order: r = R·s (mean slopes, piston and tip/tilt are projected out in R).
        for (r, row) in self
            .residual_nm
            .iter_mut()
            .zip(cal.reconstructor.chunks_exact(n2))
        {
            *r = kernels::dot(row, &self.slopes_px);
        }

        // 4. Leaky integrator and the stroke limit.
        let g = self.gains;
        let mut clipped = 0u32;
        let mut sum_sq = 0.0f32;
        for ((c, r), o) in self
            .command_nm
            .iter_mut()
            .zip(&self.residual_nm)
            .zip(out.actuators_nm.iter_mut())
        {
            sum_sq += r * r;
            let mut next = g.leak * *c + g.gain * r;
            if next.abs() > cal.stroke_nm {
                next = next.clamp(-cal.stroke_nm, cal.stroke_nm);
                clipped += 1;
            }
            *c = next;
            *o = next;
        }
        for (k, c) in self.tt_nm_per_m.iter_mut().enumerate() {
            *c = (g.tt_leak * *c + g.tt_gain * tt_residual[k])
                .clamp(-cal.tt_stroke_nm_per_m, cal.tt_stroke_nm_per_m);
            out.tip_tilt_nm_per_m[k] = *c;
        }
        out.frame_counter = frame.frame_counter;

        StepMetrics {
            frame_counter: frame.frame_counter,
            residual_rms_nm: (sum_sq / self.residual_nm.len() as f32).sqrt(),
            clipped_actuators: clipped,
            dark_subapertures,
            compute_ns: 0,
        }
    }
}
