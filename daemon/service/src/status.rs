//! The one place that builds [`protocol::control::Status`]. The control
//! socket's `status` and `subscribe`, systemd's `STATUS=`, the telemetry
//! thread's log line (and so the browser view to come) all read the model
//! built here; `protocol::render` turns it into text.

use crate::camera::CameraCounters;
use crate::rt::RtCounters;
use crate::worker::WorkerControl;
use config::Config;
use protocol::control::{
    FilterStatus, LawStatus, LoopWindow, Status, SupervisorStatus, WorkerStatus,
};
use protocol::services::ControllerMode;
use rtc::ControlLaw;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Everything status is made of, shared by the threads that show it.
pub struct Sources {
    /// The running settings: the start-up configuration with every `set` applied.
    pub cfg: Mutex<Config>,
    pub counters: Arc<RtCounters>,
    pub worker: Arc<WorkerControl>,
    /// The last second's figures, from the telemetry thread.
    pub live: Mutex<LoopWindow>,
    /// The loop-health supervisor's figures (None: supervisor.enabled = false).
    pub supervisor: Option<Arc<Mutex<SupervisorStatus>>>,
    /// The embedded camera's counts (None: the camera is another process).
    pub camera: Option<Arc<CameraCounters>>,
    pub started: Instant,
    /// The hardware's geometry as calibrated (the socket's `geometry`).
    pub geometry: protocol::hardware::WfsGeometry,
    /// The link's last report (`pwfcd link serve`) and when it came.
    pub link: Mutex<Option<(Instant, protocol::link::LinkStatus)>>,
}

impl Sources {
    /// The status over the last second.
    pub fn status(&self) -> Status {
        let live = self.live.lock().unwrap().clone();
        self.status_over(live)
    }

    /// The status with `window` as its loop figures (the log line's window
    /// is realtime.status_interval_s long).
    pub fn status_over(&self, window: LoopWindow) -> Status {
        let cfg = self.cfg.lock().unwrap().clone();
        let c = &self.counters;
        let st = &c.state;
        let requested = ControllerMode::from_u32(st.mode_requested.load(Ordering::Relaxed));
        let running = ControllerMode::from_u32(st.mode_running.load(Ordering::Relaxed));
        let worker = self.worker_status(window.frame_rate_hz);
        let law = ControlLaw::from_config(&cfg);
        let now_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let in_service = self.worker.in_service.lock().unwrap();
        let chosen = in_service
            .as_ref()
            .and_then(|f| f.meta.law_choice.clone())
            .filter(|_| cfg.predictor.choose_law);
        let predictor = chosen.as_ref().map_or(law, |c| law.with_choice(c));
        let law_status = LawStatus {
            integrator_gain: law.gain,
            predictor_gain: predictor.gain,
            predictor_mix: predictor.mix,
            choose: cfg.predictor.choose_law,
            chosen,
        };
        let filter = in_service.as_ref().map(|f| {
            let m = &f.meta;
            FilterStatus {
                id: m.id,
                age_s: now_unix_s - m.built_unix_s,
                build_seconds: m.build_seconds,
                score: m.validation.score,
                history: m.history,
                training_frames: m.training_frames,
                training_segments: m.training_segments,
                alpha_relative: m.alpha_relative,
                alpha_curve: m.alpha_curve.clone(),
                history_curve: m.history_curve.clone(),
                trained_for_mix: m.law.map(|l| l.mix),
                fits: m.fits(&law),
                validation: m.validation.describe(),
            }
        });
        // predictor_unavailable_for locks it again.
        drop(in_service);
        let mode_reason = match (requested, running) {
            (Some(ControllerMode::Predictor), Some(ControllerMode::Integrator)) => self
                .predictor_unavailable_for(&cfg, &worker)
                .or_else(|| self.predictor_vetoed()),
            _ => None,
        };
        Status {
            prefix: cfg.service.prefix.clone(),
            iceoryx2_root: cfg.service.iceoryx2_root.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            mode_requested: requested,
            mode_running: running,
            mode_reason,
            loop_closed: st.loop_closed.load(Ordering::Relaxed),
            law: law_status,
            rt_silent_s: self.rt_silent_s(),
            nominal_rate_hz: cfg.r#loop.frame_rate_hz,
            lock_step: self.geometry.camera.lock_step,
            window,
            deadline_misses: c.deadline_misses.load(Ordering::Relaxed),
            frames_lost: c.frames_lost.load(Ordering::Relaxed),
            frames_skipped: c.frames_skipped.load(Ordering::Relaxed),
            late_commands: c.late_commands.load(Ordering::Relaxed),
            frames_overtaken: c.frames_overtaken.load(Ordering::Relaxed),
            one_matrix_frames: c.one_matrix_frames.load(Ordering::Relaxed),
            frames_repeated: c.frames_repeated.load(Ordering::Relaxed),
            timestamp_faults: c.timestamp_faults.load(Ordering::Relaxed),
            saturated_pixels: c.saturated_pixels.load(Ordering::Relaxed),
            frames_saturated: c.frames_saturated.load(Ordering::Relaxed),
            telemetry_dropped: c.telemetry_dropped.load(Ordering::Relaxed),
            receive_errors: c.receive_errors.load(Ordering::Relaxed),
            filters_refused: c.filters_refused.load(Ordering::Relaxed),
            camera: self.camera.as_ref().map(|c| c.status()),
            filter,
            worker,
            supervisor: self.supervisor.as_ref().map(|v| v.lock().unwrap().clone()),
            settings: settings(&cfg),
            link: self.link.lock().unwrap().as_ref().map(|(at, l)| {
                let mut l = l.clone();
                l.report_age_s = at.elapsed().as_secs_f64();
                l
            }),
        }
    }

    /// Seconds since the RT loop last turned (0 before its first turn).
    pub fn rt_silent_s(&self) -> f64 {
        match self.counters.heartbeat.load(Ordering::Relaxed) {
            0 => 0.0,
            beat => protocol::monotonic_ns().saturating_sub(beat) as f64 * 1e-9,
        }
    }

    /// Why the predictor cannot run now (the control socket refuses `mode
    /// predictor` with it; status gives it as the mode's reason).
    pub fn predictor_unavailable(&self) -> Option<String> {
        let cfg = self.cfg.lock().unwrap().clone();
        let rate = self.live.lock().unwrap().frame_rate_hz;
        let worker = self.worker_status(rate);
        self.predictor_unavailable_for(&cfg, &worker)
    }

    /// The worker's status, with when its window is full at `rate_hz`.
    fn worker_status(&self, rate_hz: f64) -> WorkerStatus {
        let mut w = WorkerStatus {
            frozen: self.worker.frozen.load(Ordering::Relaxed),
            ..self.worker.status.lock().unwrap().clone()
        };
        w.trainer = self.worker.settings.lock().unwrap().trainer.name().into();
        {
            let r = self.worker.remote.lock().unwrap();
            w.remote_filter_age_s = r.last_accepted.map(|t| t.elapsed().as_secs_f64());
            w.remote_accepted = r.accepted;
            w.remote_refused = r.refused;
        }
        w.window_full_in_s = (w.frames_held < w.frames_needed && rate_hz > 0.0)
            .then(|| (w.frames_needed - w.frames_held) as f64 / rate_hz);
        w
    }

    fn predictor_unavailable_for(&self, cfg: &Config, w: &WorkerStatus) -> Option<String> {
        let st = &self.counters.state;
        // With predictor.choose_law the filter's build chooses m; a filter
        // without a choice (built before, or loaded) runs predictor.mix.
        let filter_chooses = cfg.predictor.choose_law
            && self
                .worker
                .in_service
                .lock()
                .unwrap()
                .as_ref()
                .is_none_or(|f| f.meta.law_choice.is_some());
        if cfg.predictor.mix <= 0.0 && !filter_chooses {
            return Some(if cfg.predictor.choose_law {
                "predictor.mix is 0 and the filter in service chose no law, so the predictor would be the integrator: rebuild (pwfcctl rebuild) or set it (pwfcctl set predictor.mix 0.4)".into()
            } else {
                "predictor.mix is 0, so the predictor would be the integrator: set it first (pwfcctl set predictor.mix 0.4)".into()
            });
        }
        if !st.loop_closed.load(Ordering::Relaxed) {
            return Some("the loop is open: close it first (pwfcctl close-loop)".into());
        }
        if st.filter_id.load(Ordering::Relaxed) == 0 {
            return Some(format!(
                "no validated filter yet (the worker holds {} of the {} POL frames a build needs{}{})",
                w.frames_held,
                w.frames_needed,
                w.window_full_in_s
                    .map_or(String::new(), |t| format!(": full in ≈ {t:.0} s at this frame rate")),
                w.last_rejection.as_ref().map_or(String::new(), |r| format!(
                    "; the last build was rejected: {r}"
                ))
            ));
        }
        if !st.filter_fits.load(Ordering::Relaxed) {
            return Some("the filter in service was trained in closed loop for another control law; a filter for this one is being built".into());
        }
        None
    }

    /// Why the supervisor holds the predictor back, while it does (`pwfcctl
    /// mode predictor` overrides it, so this is status's reason, not a refusal).
    pub fn predictor_vetoed(&self) -> Option<String> {
        if !self.counters.state.filter_vetoed.load(Ordering::Relaxed) {
            return None;
        }
        let why = self
            .supervisor
            .as_ref()
            .and_then(|v| v.lock().unwrap().last_revert.clone())
            .unwrap_or_else(|| "the loop degraded".into());
        Some(format!(
            "the loop-health supervisor took the filter out of service: {why}; the predictor returns with the next filter that validates, or now with pwfcctl mode predictor"
        ))
    }
}

pub(crate) fn toml_to_json(v: &toml::Value) -> serde_json::Value {
    serde_json::to_value(v).unwrap_or_default()
}

/// The run-time settings, key → value.
pub(crate) fn settings(cfg: &Config) -> serde_json::Map<String, serde_json::Value> {
    cfg.runtime_settings()
        .into_iter()
        .map(|(k, v)| (k.to_string(), toml_to_json(&v)))
        .collect()
}
