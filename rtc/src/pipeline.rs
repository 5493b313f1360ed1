//! The hard-real-time step: one camera frame in, one DM command out.
//!
//! Every per-frame operation is here, in order. All state is allocated in
//! [`Pipeline::new`]; `step` allocates nothing, takes no lock, does no I/O
//! and formats nothing.

use crate::calibration::Calibration;
use crate::filter::Filter;
use crate::law::{Coefficients, ControlLaw};
use protocol::services::ControllerMode;
use protocol::{CameraFrame, DmCommand, StepMetrics, N_ACTUATORS};

/// Commands the pipeline remembers for the POL (0.36 MB): a backlog of this
/// many frames between the camera and the loop still gives the exact POL
/// (the service's camera buffer holds 128 by default).
pub const SENT_COMMANDS: usize = 256;

/// Why the pipeline refused a new control law.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LawRefused {
    /// The POL's mirror model is built for the latency at start.
    LatencyChanged,
    /// A setting is not finite.
    NotFinite,
}

impl std::fmt::Display for LawRefused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LawRefused::LatencyChanged => "loop.latency_frames is fixed at start (the POL's model of the mirror is built for it): restart pwfcd to change it",
            LawRefused::NotFinite => "a control-law setting is not finite",
        })
    }
}

pub struct Pipeline {
    calibration: Calibration,
    /// The control law as configured, and its coefficients for the step:
    /// with the prediction mixed in, and the same law at m = 0.
    law: ControlLaw,
    mixed: Coefficients<f32>,
    integrator: Coefficients<f32>,
    /// The controller the operator asked for.
    mode: ControllerMode,
    /// Open: the mirrors are held flat and nothing integrates.
    closed: bool,
    /// The prediction is mixed into the next command: mode predictor, loop
    /// closed, m > 0 and a filter that fits the law. Kept up to date by
    /// every change, so the step reads one flag.
    predicting: bool,
    /// Slopes of the current frame minus the reference, pixels.
    slopes_px: Vec<f32>,
    /// Reconstructed residual r = R·s, nm of wavefront at the actuators.
    residual_nm: Vec<f32>,
    /// Integrator state: the high-order command, nm.
    command_nm: [f32; N_ACTUATORS],
    /// Integrator state: the tip/tilt command, nm/m.
    tt_nm_per_m: [f32; 2],
    /// The last commands sent, by frame counter modulo the ring length, for the
    /// POL: [`SENT_COMMANDS`] of them, so that a command the hardware reports
    /// on the mirror is still here when the loop runs behind the camera.
    sent: Vec<(u64, [f32; N_ACTUATORS])>,
    latency_whole: u64,
    latency_fraction: f32,
    /// What was on the mirror during the current exposure (the POL's c̄_k).
    on_mirror_nm: [f32; N_ACTUATORS],
    /// What the hardware says was on the mirror during the next frame to step
    /// ([`Pipeline::report_mirror`]); taken by that step.
    mirror_report: Option<Option<u64>>,
    /// Pseudo-open-loop x_k = r_k + c̄_k, nm.
    pol_nm: Vec<f32>,
    /// POL history h_k, newest first: capacity n_max × M.
    history_nm: Vec<f32>,
    /// ŷ_k = F·h_k, nm.
    prediction_nm: Vec<f32>,
    /// Σ_{j≥1} F_j x_{k−j} + b for the coming frame, computed after the last
    /// command went out ([`Pipeline::prepare_next`]), so that a frame needs
    /// only F_0 x_k on its critical path.
    rest_nm: Vec<f32>,
    /// (steps done, filter id) that `rest_nm` was prepared for.
    rest_for: Option<(u64, u64)>,
    /// Frames stepped so far.
    steps: u64,
    filter: Option<Box<Filter>>,
}

impl Pipeline {
    /// `history_capacity`: the largest n a filter may have (config predictor.history).
    ///
    /// The mode starts as the predictor when the law mixes one in (m > 0):
    /// it then runs as soon as a filter that fits arrives.
    pub fn new(calibration: Calibration, law: ControlLaw, history_capacity: usize) -> Pipeline {
        let latency_frames = law.latency_frames;
        let n2 = calibration.reference_slopes_px.len();
        let m = calibration.reconstructor.len() / n2;
        assert_eq!(m, N_ACTUATORS);
        assert!(latency_frames >= 1.0, "latency below one frame is acausal");
        kernels::init();
        let latency_whole = latency_frames.floor() as u64;
        Pipeline {
            calibration,
            law,
            mixed: law.coefficients(),
            integrator: law.with_mix(0.0).coefficients(),
            mode: if law.mix > 0.0 {
                ControllerMode::Predictor
            } else {
                ControllerMode::Integrator
            },
            closed: true,
            predicting: false,
            slopes_px: vec![0.0; n2],
            residual_nm: vec![0.0; m],
            command_nm: [0.0; N_ACTUATORS],
            tt_nm_per_m: [0.0; 2],
            sent: vec![
                (u64::MAX, [0.0; N_ACTUATORS]);
                SENT_COMMANDS.max(latency_whole as usize + 2)
            ],
            latency_whole,
            latency_fraction: (latency_frames - latency_whole as f64) as f32,
            on_mirror_nm: [0.0; N_ACTUATORS],
            mirror_report: None,
            pol_nm: vec![0.0; m],
            history_nm: vec![0.0; m * history_capacity.max(1)],
            prediction_nm: vec![0.0; m],
            rest_nm: vec![0.0; m],
            rest_for: None,
            steps: 0,
            filter: None,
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

    /// The pseudo-open-loop wavefront of the last frame, nm.
    pub fn pol_nm(&self) -> &[f32] {
        &self.pol_nm
    }

    pub fn filter(&self) -> Option<&Filter> {
        self.filter.as_deref()
    }

    /// The control law in force.
    pub fn law(&self) -> &ControlLaw {
        &self.law
    }

    /// A new control law from the next frame on (allocation-free). The
    /// latency is fixed at start.
    pub fn set_law(&mut self, law: ControlLaw) -> Result<(), LawRefused> {
        if law.latency_frames != self.law.latency_frames {
            return Err(LawRefused::LatencyChanged);
        }
        let settings = [
            law.gain,
            law.leak,
            law.mix,
            law.tip_tilt.gain,
            law.tip_tilt.leak,
        ];
        if settings.iter().any(|v| !v.is_finite()) {
            return Err(LawRefused::NotFinite);
        }
        self.law = law;
        self.mixed = law.coefficients();
        self.integrator = law.with_mix(0.0).coefficients();
        self.update_predicting();
        Ok(())
    }

    /// The controller the operator asked for.
    pub fn mode(&self) -> ControllerMode {
        self.mode
    }

    /// Switch integrator ↔ predictor from the next frame on. Bumpless: the
    /// law's increment form starts from the command on the mirror either way.
    /// The predictor runs only while a filter fits ([`Pipeline::predicting`]).
    /// `Open` opens the loop ([`Pipeline::open_loop`]).
    pub fn set_mode(&mut self, mode: ControllerMode) {
        if mode == ControllerMode::Open {
            self.open_loop();
            return;
        }
        self.mode = mode;
        self.update_predicting();
    }

    /// What produced the last command: the integrator, the predictor, or
    /// nobody (open loop).
    pub fn running(&self) -> ControllerMode {
        if !self.closed {
            ControllerMode::Open
        } else if self.predicting {
            ControllerMode::Predictor
        } else {
            ControllerMode::Integrator
        }
    }

    /// Whether the next command mixes the prediction in.
    pub fn predicting(&self) -> bool {
        self.predicting
    }

    /// Whether the filter in service (if any) is right for the law in force.
    pub fn filter_fits(&self) -> bool {
        self.filter.as_ref().is_some_and(|f| f.fits(&self.law))
    }

    pub fn loop_closed(&self) -> bool {
        self.closed
    }

    /// Open the loop: the mirrors go flat at the next frame and stay flat;
    /// the residual and POL are still measured (the POL is then the open-loop
    /// wavefront).
    pub fn open_loop(&mut self) {
        self.closed = false;
        self.reset();
        self.update_predicting();
    }

    /// Close the loop: integrate from the flat mirror on.
    pub fn close_loop(&mut self) {
        self.closed = true;
        self.update_predicting();
    }

    fn update_predicting(&mut self) {
        self.predicting = self.closed
            && self.mode == ControllerMode::Predictor
            && self.law.mix > 0.0
            && self.filter_fits();
    }

    /// Put a filter in service at the next frame; returns the one it replaces,
    /// so that the caller frees it off the real-time thread.
    pub fn swap_filter(
        &mut self,
        filter: Option<Box<Filter>>,
    ) -> Result<Option<Box<Filter>>, Option<Box<Filter>>> {
        if let Some(f) = &filter {
            if f.meta.actuators != N_ACTUATORS
                || f.meta.history * N_ACTUATORS > self.history_nm.len()
            {
                return Err(filter);
            }
        }
        self.rest_for = None;
        let old = std::mem::replace(&mut self.filter, filter);
        self.update_predicting();
        Ok(old)
    }

    /// After the command is out, compute the part of the next frame's
    /// prediction that does not depend on that frame. Optional: without it
    /// the next step computes the whole product. Allocation-free.
    pub fn prepare_next(&mut self) {
        if let Some(f) = &self.filter {
            if self.predicting {
                f.predict_rest(&self.history_nm, &mut self.rest_nm);
                self.rest_for = Some((self.steps, f.meta.id));
                // That product streamed n·M² floats through the cache: bring
                // back what the next frame's critical path reads first.
                let m = N_ACTUATORS;
                let stride = f.meta.history * m;
                for row in f.matrix.chunks_exact(stride) {
                    kernels::prefetch(&row[..m]);
                }
                kernels::prefetch(&self.calibration.reconstructor);
                kernels::prefetch(&self.calibration.centroider.dark_adu);
            }
        }
    }

    /// Zero the integrators: the next command starts from a flat mirror.
    pub fn reset(&mut self) {
        self.command_nm = [0.0; N_ACTUATORS];
        self.tt_nm_per_m = [0.0; 2];
    }

    /// Tell the next step which command the hardware had on the mirror
    /// during that frame's exposure ([`protocol::hardware::AoHardware::mirror_command_frame`]).
    #[inline]
    pub fn report_mirror(&mut self, report: Option<Option<u64>>) {
        self.mirror_report = report;
    }

    /// One frame: pixels → slopes → residual → POL → prediction → control law → command.
    pub fn step(&mut self, frame: &CameraFrame, out: &mut DmCommand) -> StepMetrics {
        let cal = &self.calibration;
        let n2 = self.slopes_px.len();
        let n = n2 / 2;
        let k = frame.frame_counter;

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
        kernels::matvec(&cal.reconstructor, &self.slopes_px, &mut self.residual_nm);

        // 4. POL: x_k = r_k + c̄_k, with c̄_k the command on the mirror during
        //    exposure k: (1−f)·c_{k−⌊L⌋} + f·c_{k−⌊L⌋−1}, as sent (after mixing and
        //    clipping) — or, when the hardware reports that an older command was
        //    still there (this one arrived late), that command.
        let ring = self.sent.len() as u64;
        let newer = k.checked_sub(self.latency_whole);
        let slot = |j: Option<u64>| {
            j.map(|j| &self.sent[(j % ring) as usize])
                .filter(|s| Some(s.0) == j)
        };
        match self.mirror_report.take() {
            // The hardware reports a different command than the latency
            // implies (it reached the DM late): that one was on the mirror.
            Some(Some(j)) if Some(j) != newer => {
                if let Some(s) = slot(Some(j)) {
                    self.on_mirror_nm = s.1;
                }
            }
            Some(None) => self.on_mirror_nm = [0.0; N_ACTUATORS],
            _ => match (slot(newer), slot(newer.and_then(|j| j.checked_sub(1)))) {
                (Some(a), Some(b)) => {
                    let f = self.latency_fraction;
                    for ((m, x), y) in self.on_mirror_nm.iter_mut().zip(&a.1).zip(&b.1) {
                        *m = (1.0 - f) * x + f * y;
                    }
                }
                (Some(a), None) => self.on_mirror_nm = a.1,
                // Before the first command arrives the mirror is flat; a missing
                // command leaves it where it was.
                _ if newer.is_none() => self.on_mirror_nm = [0.0; N_ACTUATORS],
                _ => {}
            },
        }
        for ((x, r), c) in self
            .pol_nm
            .iter_mut()
            .zip(&self.residual_nm)
            .zip(&self.on_mirror_nm)
        {
            *x = r + c;
        }
        let m = N_ACTUATORS;
        let cap = self.history_nm.len();
        self.history_nm.copy_within(0..cap - m, m);
        self.history_nm[..m].copy_from_slice(&self.pol_nm);

        // 5. Prediction ŷ_k = F·h_k (only when it is mixed in).
        let law = if self.predicting {
            if let Some(f) = &self.filter {
                if self.rest_for == Some((self.steps, f.meta.id)) {
                    f.predict_head(&self.pol_nm, &self.rest_nm, &mut self.prediction_nm);
                } else {
                    f.predict(
                        &self.history_nm[..f.meta.history * m],
                        &mut self.prediction_nm,
                    );
                }
            }
            self.mixed
        } else {
            self.integrator
        };

        // 6. Control law c_k = leak·c_{k−1} + g·[(1−m)·r_k + m·(ŷ_k − c_{k−1})]
        //    (crate::law, the one update), then the stroke limit. m = 0 is the
        //    leaky integrator, bit for bit. An open loop holds the mirrors flat.
        let mut clipped = 0u32;
        let mut sum_sq = 0.0f32;
        for a in 0..m {
            let r = self.residual_nm[a];
            sum_sq += r * r;
            if !self.closed {
                continue;
            }
            let mut next = law.next(self.command_nm[a], r, self.prediction_nm[a]);
            if next.abs() > cal.stroke_nm || !next.is_finite() {
                next = if next.is_finite() {
                    next.clamp(-cal.stroke_nm, cal.stroke_nm)
                } else {
                    0.0
                };
                clipped += 1;
            }
            self.command_nm[a] = next;
        }
        out.actuators_nm = self.command_nm;
        for (i, c) in self.tt_nm_per_m.iter_mut().enumerate() {
            if self.closed {
                *c = law
                    .next_tip_tilt(*c, tt_residual[i])
                    .clamp(-cal.tt_stroke_nm_per_m, cal.tt_stroke_nm_per_m);
            }
            out.tip_tilt_nm_per_m[i] = *c;
        }
        out.frame_counter = k;
        self.sent[(k % ring) as usize] = (k, self.command_nm);
        self.steps += 1;

        StepMetrics {
            frame_counter: k,
            residual_rms_nm: (sum_sq / m as f32).sqrt(),
            clipped_actuators: clipped,
            dark_subapertures,
            compute_ns: 0,
            filter_id: if self.predicting {
                self.filter.as_ref().map_or(0, |f| f.meta.id)
            } else {
                0
            },
        }
    }
}
