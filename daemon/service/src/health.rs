//! The loop-health supervisor in the service: fed every frame's telemetry
//! on the telemetry thread, it sends the real-time thread the filters to
//! take out of service and keeps what status shows (rtc::supervisor has the
//! rules).

use crate::rt::{RtCounters, Telemetry, TelemetryValues};
use protocol::control::SupervisorStatus;
use protocol::services::ControllerMode;
use rtc::supervisor::{Observation, Supervisor};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

pub struct Watch {
    supervisor: Supervisor,
    /// Filters to veto, to the RT thread.
    vetoes: rtrb::Producer<u64>,
    status: Arc<Mutex<SupervisorStatus>>,
    window_frames: u64,
    last_revert: Option<String>,
}

impl Watch {
    pub fn new(
        cfg: &config::Config,
        actuators: usize,
        stroke_nm: f32,
        vetoes: rtrb::Producer<u64>,
        status: Arc<Mutex<SupervisorStatus>>,
    ) -> Watch {
        Watch {
            supervisor: Supervisor::new(
                &cfg.supervisor,
                actuators,
                stroke_nm,
                cfg.r#loop.latency_frames,
            ),
            vetoes,
            status,
            window_frames: cfg.supervisor.window_frames as u64,
            last_revert: None,
        }
    }

    /// One frame's telemetry.
    pub fn observe(&mut self, t: &Telemetry, v: &TelemetryValues, counters: &RtCounters) {
        let m = &t.metrics;
        let verdict = self.supervisor.observe(&Observation {
            frame_counter: m.header.frame_counter,
            predicting: m.header.mode == ControllerMode::Predictor as u32,
            // The filter in service (the header names it only while it predicts).
            filter_id: counters.state.filter_id.load(Ordering::Relaxed),
            gain: m.loop_gain,
            leak: m.loop_leak,
            pol_nm: v.pol_nm,
            residual_nm: v.residual_nm,
            command_nm: v.command_nm,
            clipped: m.step.clipped_actuators,
            disturbed: m.deadline_missed != 0 || m.frames_lost_before > 0,
        });
        if let Some(revert) = verdict {
            let sent = self.vetoes.push(revert.filter_id).is_ok();
            tracing::warn!(
                filter = revert.filter_id,
                reason = ?revert.reason,
                frame = revert.frame,
                residual_ratio = format!("{:.2}", revert.residual_ratio),
                command_ratio = format!("{:.2}", revert.command_ratio),
                sent,
                "loop-health supervisor: {revert}; the integrator runs until the next filter validates (pwfcctl mode predictor re-admits this one)"
            );
            self.last_revert = Some(revert.to_string());
            self.publish();
        }
    }

    /// Copy the supervisor's figures to what status reads.
    pub fn publish(&self) {
        let h = self.supervisor.health();
        let finite = |v: f64| v.is_finite().then_some(v);
        *self.status.lock().unwrap() = SupervisorStatus {
            settled: h.settled,
            residual_ratio: finite(h.residual_ratio),
            command_ratio: finite(h.command_ratio),
            window_fill: h.window_fill,
            frames_skipped: h.frames_skipped,
            window_frames: self.window_frames,
            vetoed_filter: h.vetoed_filter,
            reverts: h.reverts,
            last_revert: self.last_revert.clone(),
        };
    }
}
