//! The hard-real-time step: one camera frame in, one DM command out.
//!
//! Every per-frame operation is here, in order. All state is allocated in
//! [`Pipeline::new`]; `step` allocates nothing, takes no lock, does no I/O
//! and formats nothing.

use crate::calibration::Calibration;
use crate::filter::Filter;
pub use crate::gain::{GainPrecision, GainRequest, Gains};
use crate::law::{Coefficients, ControlLaw};
use protocol::services::ControllerMode;
use protocol::{CameraFrame, MirrorCommand, StepMetrics};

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
    /// the predictor's law (with the prediction mixed in; its g and m the
    /// filter's choice when `follow_law_choice`), and the law at m = 0.
    law: ControlLaw,
    mixed: Coefficients<f32>,
    /// Run the predictor at the g and m its filter's build chose
    /// (predictor.choose_law), when it chose any.
    follow_law_choice: bool,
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
    command_nm: Vec<f32>,
    /// Integrator state: the tip/tilt command, nm/m.
    tt_nm_per_m: [f32; 2],
    /// The last commands sent, by frame counter modulo the ring length, for the
    /// POL: [`SENT_COMMANDS`] of them, so that a command the hardware reports
    /// on the mirror is still here when the loop runs behind the camera.
    sent: Vec<(u64, Box<[f32]>)>,
    /// The tip/tilt commands sent, in the same slots as `sent`.
    sent_tt: Vec<(u64, [f32; 2])>,
    latency_whole: u64,
    latency_fraction: f32,
    /// What was on the mirror during the current exposure (the POL's c̄_k).
    on_mirror_nm: Vec<f32>,
    /// The tip/tilt mirror's c̄_k, nm/m.
    tt_on_mirror: [f32; 2],
    /// What the hardware says was on the mirror during the next frame to step
    /// ([`Pipeline::report_mirror`]); taken by that step.
    mirror_report: Option<Option<u64>>,
    /// Pseudo-open-loop x_k = r_k + c̄_k, nm.
    pol_nm: Vec<f32>,
    /// POL history h_k, newest first: capacity n_max × M.
    history_nm: Vec<f32>,
    /// ŷ_k = F·h_k, nm.
    prediction_nm: Vec<f32>,
    /// Σ_{j≥1} F_j x_{k−j} + bias for the coming frame, computed after the
    /// last command went out ([`Pipeline::prepare_next`]): part of b_k, and
    /// what a frame that takes the two products adds to F₀x_k.
    rest_nm: Vec<f32>,
    /// (steps done, filter id) that `rest_nm` was prepared for.
    rest_for: Option<(u64, u64)>,
    /// The one matrix of the critical path, c_k = K·s_k + b_k, for the
    /// integrator (K = g·R, M × 2N) and the predictor (K = g(1−m)·R + g·m·(F₀R)),
    /// made for the request they name ([`crate::gain`]).
    gains: Box<Gains>,
    /// The request the law and the filter in service make.
    gains_wanted: GainRequest,
    /// The modal-gain integrator in service ([`Pipeline::set_modal_gains`]):
    /// its id and its K = G·R (M × 2N, row-major). None: the scalar gain.
    modal: Option<(u64, Vec<f32>)>,
    /// Prepare K here on every change ([`Pipeline::new`]'s default), or
    /// leave it to another thread ([`Pipeline::prepare_gains_elsewhere`]).
    gains_here: bool,
    /// The last request handed out by [`Pipeline::take_gain_request`].
    gains_requested: Option<GainRequest>,
    /// b_k: everything of the next command that does not need its frame
    /// ([`Pipeline::prepare_next`]): leak and the integrator state, and with
    /// the predictor g·m·(F₀c̄_k + Σ_{j≥1} F_j x_{k−j} + bias) − g·m·c_{k−1}.
    offset_nm: Vec<f32>,
    /// The c̄_k that `offset_nm` assumed; a frame whose c̄ differs (a lost
    /// frame, a late command) takes the two-product path.
    assumed_on_mirror_nm: Vec<f32>,
    /// The frame counter `offset_nm` was prepared for; taken by the next
    /// step, so it is valid for that step only, and only if it is that frame.
    prepared: Option<u64>,
    /// The last [`Pipeline::command`] took the one-matrix path: the residual,
    /// POL and history are still to be computed ([`Pipeline::complete`]).
    deferred: bool,
    /// The metrics of the last command, finished by [`Pipeline::complete`].
    pending: StepMetrics,
    /// Scratch for K·s.
    gain_product_nm: Vec<f32>,
    /// Frame counter of the last frame stepped.
    last_frame: Option<u64>,
    /// Frames stepped so far.
    steps: u64,
    /// Frames whose command came from the one-matrix path.
    one_matrix_steps: u64,
    filter: Option<Box<Filter>>,
    /// A filter the loop-health supervisor took out of service
    /// ([`Pipeline::veto_filter`]): while it is the one in service, the
    /// integrator runs.
    vetoed_filter: Option<u64>,
    /// The first frame after the last gap in the frame counters: the
    /// history h_k is contiguous only from n − 1 frames after it, and until
    /// then the integrator runs (a history across lost frames predicts
    /// from frames that are not the ones before).
    contiguous_from: u64,
    /// The last command mixed the prediction in.
    last_predicted: bool,
    /// Anti-windup ([`Pipeline::set_anti_windup`]): when the hardware reports
    /// that an older command than the latency's was on the mirror, the law
    /// integrates x_k − c̄_k as the latency gives it.
    anti_windup: bool,
    /// Frames whose command was known not to have reached the mirror in
    /// time (the hardware reported an older one).
    late_commands: u64,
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
        assert!(m > 0 && m * n2 == calibration.reconstructor.len());
        assert!(latency_frames >= 1.0, "latency below one frame is acausal");
        kernels::init();
        let latency_whole = latency_frames.floor() as u64;
        let mut pipeline = Pipeline {
            calibration,
            law,
            mixed: law.coefficients(),
            follow_law_choice: false,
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
            command_nm: vec![0.0; m],
            tt_nm_per_m: [0.0; 2],
            sent: vec![
                (u64::MAX, vec![0.0; m].into_boxed_slice());
                SENT_COMMANDS.max(latency_whole as usize + 2)
            ],
            sent_tt: vec![(u64::MAX, [0.0; 2]); SENT_COMMANDS.max(latency_whole as usize + 2)],
            latency_whole,
            latency_fraction: (latency_frames - latency_whole as f64) as f32,
            on_mirror_nm: vec![0.0; m],
            tt_on_mirror: [0.0; 2],
            mirror_report: None,
            pol_nm: vec![0.0; m],
            history_nm: vec![0.0; m * history_capacity.max(1)],
            prediction_nm: vec![0.0; m],
            rest_nm: vec![0.0; m],
            rest_for: None,
            gains: Box::new(Gains::new(m, n2, GainPrecision::F32)),
            gains_wanted: GainRequest {
                gain: f32::NAN,
                predictor_gain: f32::NAN,
                mix: f32::NAN,
                filter: None,
                modal: None,
            },
            modal: None,
            gains_here: true,
            gains_requested: None,
            offset_nm: vec![0.0; m],
            assumed_on_mirror_nm: vec![0.0; m],
            prepared: None,
            deferred: false,
            pending: StepMetrics::default(),
            gain_product_nm: vec![0.0; m],
            last_frame: None,
            steps: 0,
            one_matrix_steps: 0,
            filter: None,
            vetoed_filter: None,
            contiguous_from: 0,
            last_predicted: false,
            anti_windup: true,
            late_commands: 0,
        };
        pipeline.gains_changed();
        pipeline
    }

    /// The law or the filter changed: the K they make. Prepared here
    /// (2 × M × 2N multiply-adds and the rounding, ≈ 0.2 ms at Keck size)
    /// unless another thread prepares it; until it fits, frames take the two
    /// products. Allocation-free.
    fn gains_changed(&mut self) {
        self.prepared = None;
        // The coefficients the step reads follow the law and the filter.
        self.mixed = self.predictor_law().coefficients();
        self.integrator = self.law.with_mix(0.0).coefficients();
        let (c, p) = (self.integrator, self.mixed);
        let len = self.calibration.reconstructor.len();
        let head = self
            .filter
            .as_deref()
            .filter(|f| f.has_head_reconstructor(len));
        self.gains_wanted = GainRequest {
            gain: c.gain,
            predictor_gain: p.gain,
            mix: p.mix,
            filter: head.map(|f| f.meta.id),
            modal: self.modal.as_ref().map(|m| m.0),
        };
        if self.gains_here && !self.gains.fit(&self.gains_wanted) {
            self.gains.prepare(
                self.gains_wanted,
                &self.calibration.reconstructor,
                head.map(|f| &f.head_reconstructor[..]),
                self.modal.as_ref().map(|m| &m.1[..]),
            );
        }
    }

    /// Run the integrator with modal gains from the next frame: c_k =
    /// leak·c_{k−1} + G·r_k with `integrator_k` = G·R (M × 2N, row-major,
    /// [`crate::modal_gain::ModalGains::integrator_reconstructor`]) under
    /// the id `id`; None puts the law's scalar gain back. The predictor's
    /// share (1 − m) and the anti-windup term keep the scalar gain. With K
    /// prepared elsewhere ([`Pipeline::prepare_gains_elsewhere`]) that
    /// preparer must be given the same G·R. Off the real-time thread (it
    /// prepares K here).
    pub fn set_modal_gains(&mut self, modal: Option<(u64, Vec<f32>)>) -> Result<(), String> {
        if let Some((_, k)) = &modal {
            if k.len() != self.calibration.reconstructor.len() {
                return Err(format!(
                    "modal gains' K has {} values; this loop's is M × 2N = {}",
                    k.len(),
                    self.calibration.reconstructor.len()
                ));
            }
            if k.iter().any(|v| !v.is_finite()) {
                return Err("modal gains' K is not finite".into());
            }
        }
        self.modal = modal;
        self.gains_changed();
        Ok(())
    }

    /// The id of the modal gains in service, if any.
    pub fn modal_gains(&self) -> Option<u64> {
        self.modal.as_ref().map(|m| m.0)
    }

    /// From now on K is prepared by another thread: the pipeline asks for
    /// it ([`Pipeline::take_gain_request`]) and installs what comes back
    /// ([`Pipeline::install_gains`]), and prepares nothing itself.
    pub fn prepare_gains_elsewhere(&mut self) {
        self.gains_here = false;
    }

    /// The K that the law and filter in service need, if the one installed
    /// does not fit and it was not asked for yet: once per change (after
    /// [`Pipeline::gain_request_lost`], again). Allocation-free.
    pub fn take_gain_request(&mut self) -> Option<GainRequest> {
        let wanted = self.gains_wanted;
        let asked = self.gains_requested.is_some_and(|r| r.same(&wanted));
        if self.gains_here || self.gains.fit(&wanted) || asked {
            return None;
        }
        self.gains_requested = Some(wanted);
        Some(wanted)
    }

    /// The request from [`Pipeline::take_gain_request`] did not reach the
    /// preparer: ask again.
    pub fn gain_request_lost(&mut self) {
        self.gains_requested = None;
    }

    /// Put K prepared elsewhere in service from the next frame, if it fits
    /// the law and filter in service (and the precision and shape); returns
    /// the one it replaces, or `gains` itself if it does not fit (made for a
    /// law or filter since replaced), for the caller to recycle.
    /// Allocation-free.
    pub fn install_gains(&mut self, gains: Box<Gains>) -> Box<Gains> {
        if gains.shape() != self.gains.shape() || !gains.fit(&self.gains_wanted) {
            return gains;
        }
        self.prepared = None;
        std::mem::replace(&mut self.gains, gains)
    }

    /// An empty K of this pipeline's shape and precision, for the thread
    /// that prepares them (allocates).
    pub fn spare_gains(&self) -> Box<Gains> {
        let (rows, cols, precision) = self.gains.shape();
        Box::new(Gains::new(rows, cols, precision))
    }

    /// Whether the K installed fits the law and filter in service.
    pub fn gains_fit(&self) -> bool {
        self.gains.fit(&self.gains_wanted)
    }

    /// How the critical path stores K (config realtime.gain_precision).
    /// Allocates: call it off the real-time thread, and before
    /// [`Pipeline::spare_gains`] (K prepared elsewhere must have the
    /// pipeline's precision; one of another is refused).
    pub fn set_gain_precision(&mut self, precision: GainPrecision) {
        let (rows, cols, _) = self.gains.shape();
        *self.gains = Gains::new(rows, cols, precision);
        self.gains_changed();
    }

    /// How the critical path stores K.
    pub fn gain_precision(&self) -> GainPrecision {
        self.gains.shape().2
    }

    /// Anti-windup for commands known not to have reached the mirror (config
    /// loop.anti_windup; on by default). When the hardware reports that the
    /// mirror still held an older command than the latency implies during
    /// an exposure (the RT thread ran late, or stepped a backlog of frames
    /// all exposed before its commands landed), the measured residual
    /// r_k = x_k − c̄_k(reported) does not yet show the commands in flight,
    /// and integrating it would add the same error once per frame until they
    /// land (windup, then overshoot). With anti-windup the law integrates
    /// the residual the mirror will show once they have landed,
    /// r_k + c̄_k(reported) − c̄_k(latency) = x_k − c̄_k(latency): the loop
    /// as if the commands had arrived in time. The POL keeps the reported c̄.
    pub fn set_anti_windup(&mut self, on: bool) {
        self.anti_windup = on;
    }

    /// Frames whose command reached the mirror late, as the hardware reported.
    pub fn late_commands(&self) -> u64 {
        self.late_commands
    }

    /// Frames whose command came from the one matrix K (the rest, after a
    /// change, a lost frame or without F₀R, from r = R·s and F₀·x).
    pub fn one_matrix_steps(&self) -> u64 {
        self.one_matrix_steps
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

    /// The control law in force (as configured: the integrator runs it at m = 0).
    pub fn law(&self) -> &ControlLaw {
        &self.law
    }

    /// The law the predictor runs: the configured one at the g and m its
    /// filter's build chose when following the choice
    /// ([`Pipeline::set_follow_law_choice`]) and the filter made one.
    pub fn predictor_law(&self) -> ControlLaw {
        match self
            .filter
            .as_ref()
            .and_then(|f| f.meta.law_choice.as_ref())
        {
            Some(choice) if self.follow_law_choice => self.law.with_choice(choice),
            _ => self.law,
        }
    }

    /// Whether the predictor runs at its filter's chosen g and m
    /// (predictor.choose_law) or at the configured law. Allocation-free.
    pub fn set_follow_law_choice(&mut self, on: bool) {
        self.follow_law_choice = on;
        self.gains_changed();
        self.update_predicting();
    }

    /// Whether the predictor follows its filter's chosen law.
    pub fn follows_law_choice(&self) -> bool {
        self.follow_law_choice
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
        self.gains_changed();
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
        self.prepared = None;
        self.predicting = self.closed
            && self.mode == ControllerMode::Predictor
            && self.mixed.mix > 0.0
            && self.filter_fits()
            && !self.filter_vetoed();
    }

    /// Take filter `id` out of service from the next frame (the integrator
    /// runs) until another filter arrives or [`Pipeline::clear_veto`]; the
    /// requested mode stays. Allocation-free.
    pub fn veto_filter(&mut self, id: u64) {
        self.vetoed_filter = Some(id);
        self.update_predicting();
    }

    /// Let a vetoed filter run again (the operator asked for the predictor).
    pub fn clear_veto(&mut self) {
        self.vetoed_filter = None;
        self.update_predicting();
    }

    /// Whether the filter in service is the one vetoed.
    pub fn filter_vetoed(&self) -> bool {
        self.vetoed_filter.is_some()
            && self.filter.as_ref().map(|f| f.meta.id) == self.vetoed_filter
    }

    /// Whether the prediction is mixed into frame `k`'s command: the
    /// predictor runs and the history holds n contiguous frames by then.
    fn predicting_at(&self, k: u64) -> bool {
        self.predicting
            && self.filter.as_ref().is_some_and(|f| {
                k >= self.contiguous_from + f.meta.history.saturating_sub(1) as u64
            })
    }

    /// Whether the last command mixed the prediction in (after a gap in the
    /// frame counters the integrator runs until the history is whole again).
    pub fn last_predicted(&self) -> bool {
        self.last_predicted
    }

    /// The high-order command of the last frame, nm.
    pub fn command_nm(&self) -> &[f32] {
        &self.command_nm
    }

    /// Actuators this loop drives (the calibration's): the length of the
    /// [`MirrorCommand`]s [`Pipeline::step`] fills.
    pub fn actuators(&self) -> usize {
        self.command_nm.len()
    }

    /// Off the real-time thread: attach F₀R for this loop's reconstructor
    /// ([`Filter::attach_reconstructor`]) and put the filter in service now.
    pub fn adopt_filter(&mut self, mut filter: Filter) -> Result<(), Box<Filter>> {
        filter.attach_reconstructor(&self.calibration.reconstructor);
        self.swap_filter(Some(Box::new(filter)))
            .map(drop)
            .map_err(|f| f.expect("the filter given"))
    }

    /// Put a filter in service at the next frame (allocation-free; attach
    /// F₀R beforehand, off this thread, for the one-matrix critical path);
    /// returns the one it replaces,
    /// so that the caller frees it off the real-time thread.
    pub fn swap_filter(
        &mut self,
        filter: Option<Box<Filter>>,
    ) -> Result<Option<Box<Filter>>, Option<Box<Filter>>> {
        let mut filter = filter;
        if let Some(f) = &mut filter {
            let m = self.command_nm.len();
            if f.meta.actuators != m || f.meta.history * m > self.history_nm.len() {
                return Err(filter);
            }
            f.prime_history(&self.history_nm);
        }
        self.rest_for = None;
        let old = std::mem::replace(&mut self.filter, filter);
        self.gains_changed();
        self.update_predicting();
        Ok(old)
    }

    /// After the command is out, compute b for the next frame (everything
    /// of its command that does not need its pixels), so that the frame
    /// needs only c = K·s + b on its critical path. Optional: without it the
    /// next step runs the two products. Allocation-free.
    pub fn prepare_next(&mut self) {
        self.prepared = None;
        if !self.closed {
            return;
        }
        // c̄ of the next exposure as the latency gives it (a late command or
        // a lost frame makes that frame take the other path).
        let next = self.last_frame.map_or(0, |k| k + 1);
        self.assumed_on_mirror_nm
            .copy_from_slice(&self.on_mirror_nm);
        mirror_during(
            &self.sent,
            self.latency_whole,
            self.latency_fraction,
            next,
            None,
            &mut self.assumed_on_mirror_nm,
        );
        let assumed = &self.assumed_on_mirror_nm;
        if self.predicting_at(next) {
            let Some(f) = &mut self.filter else { return };
            f.predict_rest(&self.history_nm, &mut self.rest_nm);
            self.rest_for = Some((self.steps, f.meta.id));
            // K for this law and filter (not installed yet: two products).
            let Some(gain) = self.gains.predictor(&self.gains_wanted) else {
                return;
            };
            // b = (leak − g·m)·c_{k−1} + g·m·(F₀c̄ + rest).
            f.lag0(assumed, &mut self.offset_nm);
            let c = self.mixed;
            let (hold, predicted) = (c.leak - c.gain * c.mix, c.gain * c.mix);
            for ((b, r), prev) in self
                .offset_nm
                .iter_mut()
                .zip(&self.rest_nm)
                .zip(&self.command_nm)
            {
                *b = hold * prev + predicted * (*b + r);
            }
            // The products streamed n·M² floats through the cache: bring
            // back what the next frame's critical path reads.
            gain.prefetch();
        } else {
            let Some(gain) = self.gains.integrator(&self.gains_wanted) else {
                return;
            };
            let leak = self.integrator.leak;
            for (b, prev) in self.offset_nm.iter_mut().zip(&self.command_nm) {
                *b = leak * prev;
            }
            gain.prefetch();
        }
        kernels::prefetch(&self.calibration.centroider.dark_adu);
        self.prepared = Some(next);
    }

    /// Zero the integrators: the next command starts from a flat mirror.
    pub fn reset(&mut self) {
        self.prepared = None;
        self.command_nm.fill(0.0);
        self.tt_nm_per_m = [0.0; 2];
    }

    /// Tell the next step which command the hardware had on the mirror
    /// during that frame's exposure ([`protocol::hardware::AoHardware::mirror_command_frame`]).
    #[inline]
    pub fn report_mirror(&mut self, report: Option<Option<u64>>) {
        self.mirror_report = report;
    }

    /// One frame: pixels → slopes → command ([`Pipeline::command`]), then
    /// the residual, POL and history ([`Pipeline::complete`]).
    /// `out` has [`Pipeline::actuators`] actuators.
    pub fn step(&mut self, frame: &CameraFrame, out: &mut MirrorCommand) -> StepMetrics {
        self.command(frame, out);
        self.complete()
    }

    /// Steps 1–3 of every frame: the slopes, the tip/tilt residual, and c̄_k
    /// (DM and tip/tilt) — (1−f)·c_{k−⌊L⌋} + f·c_{k−⌊L⌋−1} as sent, after
    /// mixing and clipping, or, when the hardware reports that an older
    /// command was still there (this one arrived late, or was never sent),
    /// that command. Returns the dark subapertures, the tip/tilt residual and
    /// the report.
    fn sense(&mut self, frame: &CameraFrame) -> (u32, [f32; 2], Option<Option<u64>>) {
        let k = frame.frame_counter;
        if self.last_frame.is_some_and(|l| k != l + 1) {
            self.contiguous_from = k;
        }
        let cal = &self.calibration;
        let n = self.slopes_px.len() / 2;
        // Dark-subtracted, thresholded centre of gravity → slopes (px).
        let dark_subapertures = cal.centroider.centroids(frame, &mut self.slopes_px);
        for (s, r) in self.slopes_px.iter_mut().zip(&cal.reference_slopes_px) {
            *s -= r;
        }
        // Tip/tilt: the mean slope drives the tip/tilt mirror.
        let mean_x = self.slopes_px[..n].iter().sum::<f32>() / n as f32;
        let mean_y = self.slopes_px[n..].iter().sum::<f32>() / n as f32;
        let t = &cal.tt_reconstructor;
        let tt_residual = [
            t[0][0] * mean_x + t[0][1] * mean_y,
            t[1][0] * mean_x + t[1][1] * mean_y,
        ];
        let report = self.mirror_report.take();
        let (whole, fraction) = (self.latency_whole, self.latency_fraction);
        mirror_during(
            &self.sent,
            whole,
            fraction,
            k,
            report,
            &mut self.on_mirror_nm,
        );
        mirror_during(
            &self.sent_tt,
            whole,
            fraction,
            k,
            report,
            &mut self.tt_on_mirror,
        );
        (dark_subapertures, tt_residual, report)
    }

    /// A frame that a newer one overtook before it could be stepped (the
    /// loop fell behind the camera): its slopes, residual, POL and history,
    /// so that the telemetry and the filter's training stay whole, but no
    /// command — the newer frame's goes out instead, and a command from this
    /// one would only have been replaced by it at once. The integrators and
    /// the commands sent are untouched. Its metrics name the controller in
    /// service (the one the next command comes from). The next command
    /// computes its prediction whole (its prepared part assumed this frame
    /// commanded): one more pass over F, once per backlog. Allocation-free.
    pub fn observe(&mut self, frame: &CameraFrame) -> StepMetrics {
        let k = frame.frame_counter;
        self.prepared = None;
        let (dark_subapertures, _, _) = self.sense(frame);
        self.measure_pol();
        self.deferred = false;
        self.last_frame = Some(k);
        // The history moved: a prepared rest is no longer this frame's.
        self.steps += 1;
        self.last_predicted = self.predicting_at(k);
        self.pending = StepMetrics {
            frame_counter: k,
            residual_rms_nm: 0.0,
            clipped_actuators: 0,
            dark_subapertures,
            compute_ns: 0,
            filter_id: match &self.filter {
                Some(f) if self.last_predicted => f.meta.id,
                _ => 0,
            },
        };
        self.complete()
    }

    /// The critical path: pixels → slopes → the command in `out`. With b
    /// prepared ([`Pipeline::prepare_next`]) the command is c = K·s + b, one
    /// M × 2N product; otherwise r = R·s, the POL, the prediction and the
    /// control law here. Call [`Pipeline::complete`] after sending it.
    pub fn command(&mut self, frame: &CameraFrame, out: &mut MirrorCommand) {
        let k = frame.frame_counter;
        let m = self.command_nm.len();
        let prepared = self.prepared.take();

        // 1–3. Slopes, the tip/tilt residual, and c̄_k as the hardware reports it.
        let (dark_subapertures, tt_residual, report) = self.sense(frame);
        let predicting = self.predicting_at(k);
        let cal = &self.calibration;
        // A command the latency puts on the mirror was sent, but the
        // hardware reports an older one there: it is in flight.
        let late = report.flatten().is_some_and(|j| {
            latency_source(&self.sent, self.latency_whole, k).is_some_and(|s| j < s)
        });
        if late {
            self.late_commands += 1;
            mirror_during(
                &self.sent,
                self.latency_whole,
                self.latency_fraction,
                k,
                None,
                &mut self.assumed_on_mirror_nm,
            );
        }
        let windup = late && self.anti_windup;
        // The same for the tip/tilt mirror, whose integrator would wind up
        // the same way (and, at full stroke, throw the spots off the sensor).
        let mut tt_assumed = self.tt_on_mirror;
        if windup {
            mirror_during(
                &self.sent_tt,
                self.latency_whole,
                self.latency_fraction,
                k,
                None,
                &mut tt_assumed,
            );
        }

        // 4. The command. One matrix when b was prepared for this frame's c̄:
        //    c_k = K·s_k + b_k. The control law (crate::law, the one update)
        //    c_k = leak·c_{k−1} + g·[(1−m)·r_k + m·(ŷ_k − c_{k−1})] with
        //    ŷ_k = F₀(R·s_k + c̄_k) + Σ_{j≥1} F_j x_{k−j} + bias is the same
        //    sum, regrouped; m = 0 is the leaky integrator to float rounding.
        let gain = if predicting {
            self.gains.predictor(&self.gains_wanted)
        } else {
            self.gains.integrator(&self.gains_wanted)
        };
        let one_matrix = self.closed
            && prepared == Some(k)
            && (!predicting || self.on_mirror_nm == self.assumed_on_mirror_nm);
        let mut clipped = 0u32;
        let stroke_nm = cal.stroke_nm;
        let tt_stroke = cal.tt_stroke_nm_per_m;
        if let (true, Some(gain)) = (one_matrix, gain) {
            gain.matvec(&self.slopes_px, &mut self.gain_product_nm);
            for (a, ((c, ks), b)) in self
                .command_nm
                .iter_mut()
                .zip(&self.gain_product_nm)
                .zip(&self.offset_nm)
                .enumerate()
            {
                let mut next = ks + b;
                // Anti-windup adds g·(c̄(reported) − c̄(latency)) to the
                // integrator's update (the predictor's share takes the two
                // products below).
                if windup {
                    next += self.integrator.gain
                        * (self.on_mirror_nm[a] - self.assumed_on_mirror_nm[a]);
                }
                let (next, was_clipped) = clip(next, stroke_nm);
                *c = next;
                clipped += was_clipped as u32;
            }
            self.one_matrix_steps += 1;
            self.deferred = true;
        } else {
            self.measure_pol();
            // Prediction ŷ_k = F·h_k (only when it is mixed in).
            let law = if predicting {
                if let Some(f) = &mut self.filter {
                    if self.rest_for == Some((self.steps, f.meta.id)) {
                        f.predict_head(&self.pol_nm, &self.rest_nm, &mut self.prediction_nm);
                    } else {
                        f.predict_newest(
                            &self.history_nm[..f.meta.history * m],
                            &mut self.prediction_nm,
                        );
                    }
                }
                self.mixed
            } else {
                self.integrator
            };
            // The modal-gain integrator's G·r_k, as the one-matrix path's K·s.
            let modal = match (&self.modal, predicting) {
                (Some((_, k)), false) if self.closed => {
                    kernels::matvec(k, &self.slopes_px, &mut self.gain_product_nm);
                    true
                }
                _ => false,
            };
            // An open loop holds the mirrors flat.
            if modal {
                for a in 0..m {
                    let mut next =
                        self.integrator.leak * self.command_nm[a] + self.gain_product_nm[a];
                    if windup {
                        next += self.integrator.gain
                            * (self.on_mirror_nm[a] - self.assumed_on_mirror_nm[a]);
                    }
                    let (next, was_clipped) = clip(next, stroke_nm);
                    self.command_nm[a] = next;
                    clipped += was_clipped as u32;
                }
            } else if self.closed {
                for a in 0..m {
                    let residual = if windup {
                        self.residual_nm[a] + self.on_mirror_nm[a] - self.assumed_on_mirror_nm[a]
                    } else {
                        self.residual_nm[a]
                    };
                    let next = law.next(self.command_nm[a], residual, self.prediction_nm[a]);
                    let (next, was_clipped) = clip(next, stroke_nm);
                    self.command_nm[a] = next;
                    clipped += was_clipped as u32;
                }
            }
            self.deferred = false;
        }
        out.actuators_nm.copy_from_slice(&self.command_nm);
        let law = if predicting {
            self.mixed
        } else {
            self.integrator
        };
        for (i, c) in self.tt_nm_per_m.iter_mut().enumerate() {
            if self.closed {
                // Anti-windup as for the high-order mirror.
                let residual = tt_residual[i] + (self.tt_on_mirror[i] - tt_assumed[i]);
                *c = law.next_tip_tilt(*c, residual).clamp(-tt_stroke, tt_stroke);
            }
            out.tip_tilt_nm_per_m[i] = *c;
        }
        out.frame_counter = k;
        let ring = self.sent.len() as u64;
        let slot = &mut self.sent[(k % ring) as usize];
        slot.0 = k;
        slot.1.copy_from_slice(&self.command_nm);
        self.sent_tt[(k % ring) as usize] = (k, self.tt_nm_per_m);
        self.last_frame = Some(k);
        self.last_predicted = predicting;
        self.steps += 1;
        self.pending = StepMetrics {
            frame_counter: k,
            residual_rms_nm: 0.0,
            clipped_actuators: clipped,
            dark_subapertures,
            compute_ns: 0,
            filter_id: if predicting {
                self.filter.as_ref().map_or(0, |f| f.meta.id)
            } else {
                0
            },
        };
    }

    /// After the command went out: the residual r_k = R·s_k, the POL
    /// x_k = r_k + c̄_k and the history, where the command did not need
    /// them; the frame's metrics. Allocation-free.
    pub fn complete(&mut self) -> StepMetrics {
        if self.deferred {
            self.measure_pol();
            self.deferred = false;
        }
        let sum_sq: f32 = self.residual_nm.iter().map(|r| r * r).sum();
        StepMetrics {
            residual_rms_nm: (sum_sq / self.residual_nm.len() as f32).sqrt(),
            ..self.pending
        }
    }

    /// r = R·s (mean slopes, piston and tip/tilt are projected out in R),
    /// x = r + c̄, and x pushed onto the history.
    fn measure_pol(&mut self) {
        let cal = &self.calibration;
        kernels::matvec(&cal.reconstructor, &self.slopes_px, &mut self.residual_nm);
        for ((x, r), c) in self
            .pol_nm
            .iter_mut()
            .zip(&self.residual_nm)
            .zip(&self.on_mirror_nm)
        {
            *x = r + c;
        }
        let m = self.pol_nm.len();
        let cap = self.history_nm.len();
        self.history_nm.copy_within(0..cap - m, m);
        self.history_nm[..m].copy_from_slice(&self.pol_nm);
        if let Some(f) = &mut self.filter {
            f.push_history(&self.pol_nm);
        }
    }
}

/// The stroke limit: a command beyond it is clamped, one that is not finite
/// zeroed; either counts as clipped.
#[inline(always)]
fn clip(next: f32, stroke_nm: f32) -> (f32, bool) {
    if next.abs() > stroke_nm || !next.is_finite() {
        let v = if next.is_finite() {
            next.clamp(-stroke_nm, stroke_nm)
        } else {
            0.0
        };
        (v, true)
    } else {
        (next, false)
    }
}

/// The command sent for frame `j`, if the ring of sent commands still holds it.
#[inline]
fn sent_command<T: AsRef<[f32]>>(sent: &[(u64, T)], j: u64) -> Option<&(u64, T)> {
    let s = &sent[(j % sent.len() as u64) as usize];
    (s.0 == j).then_some(s)
}

/// The newest command sent that the latency puts on the mirror for exposure
/// `k`: c_{k−⌊L⌋}, or, when that frame was lost or only observed, the newest
/// sent before it that the ring still holds.
fn latency_source<T: AsRef<[f32]>>(sent: &[(u64, T)], latency_whole: u64, k: u64) -> Option<u64> {
    let newer = k.checked_sub(latency_whole)?;
    (0..sent.len() as u64)
        .map_while(|d| newer.checked_sub(d))
        .find(|&j| sent_command(sent, j).is_some())
}

/// c̄ for exposure `k` into `out`, from the commands `sent` (by frame counter
/// modulo the ring): (1−f)·c_{k−⌊L⌋} + f·c_{k−⌊L⌋−1}; when c_{k−⌊L⌋} was
/// not sent, the newest command sent before it, whole. `report`, what the
/// hardware said was on the mirror, overrides the latency when it names
/// another command (`Some(None)`: the mirror was flat). Before the first
/// command the mirror is flat; a command the ring no longer holds leaves
/// `out` as it was.
fn mirror_during<T: AsRef<[f32]>>(
    sent: &[(u64, T)],
    latency_whole: u64,
    latency_fraction: f32,
    k: u64,
    report: Option<Option<u64>>,
    out: &mut [f32],
) {
    let newer = k.checked_sub(latency_whole);
    let slot = |j: Option<u64>| j.and_then(|j| sent_command(sent, j));
    match report {
        // The hardware reports a different command than the latency
        // implies (it reached the DM late): that one was on the mirror.
        Some(Some(j)) if Some(j) != newer => {
            if let Some(s) = slot(Some(j)) {
                out.copy_from_slice(s.1.as_ref());
            }
        }
        Some(None) => out.fill(0.0),
        _ => match (slot(newer), slot(newer.and_then(|j| j.checked_sub(1)))) {
            (Some(a), Some(b)) => {
                let f = latency_fraction;
                for ((m, x), y) in out.iter_mut().zip(a.1.as_ref()).zip(b.1.as_ref()) {
                    *m = (1.0 - f) * x + f * y;
                }
            }
            (Some(a), None) => out.copy_from_slice(a.1.as_ref()),
            _ if newer.is_none() => out.fill(0.0),
            _ => {
                if let Some(s) = latency_source(sent, latency_whole, k).and_then(|j| slot(Some(j)))
                {
                    out.copy_from_slice(s.1.as_ref());
                }
            }
        },
    }
}
