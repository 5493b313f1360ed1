//! `[realtime]`: CPU pinning, SCHED_FIFO, mlockall, the status interval
//! and the critical path's matrix precision.

use crate::cpus::{cpu_list_text, online_cpus};
use crate::Validator;
use serde::{Deserialize, Serialize};

/// How the critical path stores its one matrix K (realtime.gain_precision).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainPrecision {
    /// f32: exact to the f32 formula.
    #[default]
    F32,
    /// IEEE binary16 (11 significant bits), widened by F16C.
    F16,
    /// bfloat16 (8 significant bits), widened by a shift and a mask.
    Bf16,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    pub cpu: i32,
    pub spin_wait: bool,
    pub sched_fifo_priority: u32,
    /// SCHED_FIFO priority of the simulated camera's thread, embedded or in
    /// `pwfcd hardware` (0: normal scheduling): it stands in for hardware
    /// that never waits for a CPU.
    pub camera_sched_fifo_priority: u32,
    pub mlockall: bool,
    pub status_interval_s: f64,
    pub measure_cpu_time: bool,
    pub gain_precision: GainPrecision,
    pub stale_after_frames: u32,
}

impl Default for RealtimeConfig {
    fn default() -> Self {
        RealtimeConfig {
            cpu: -1,
            spin_wait: false,
            sched_fifo_priority: 80,
            camera_sched_fifo_priority: 70,
            mlockall: true,
            status_interval_s: 5.0,
            measure_cpu_time: false,
            gain_precision: GainPrecision::Bf16,
            stale_after_frames: 100,
        }
    }
}

impl RealtimeConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let rt = self;
        if rt.cpu != -1 {
            // The machine's online CPUs, not this process's affinity: an
            // isolated core (isolcpus) or one outside systemd's CPUAffinity=
            // is exactly where the RT thread belongs.
            match online_cpus() {
                Some(online) if rt.cpu < 0 || !online.contains(&(rt.cpu as usize)) => v.push_str(
                    "realtime.cpu",
                    &rt.cpu.to_string(),
                    &format!("an online CPU ({}) or -1", cpu_list_text(&online)),
                    "the hard-real-time thread is pinned to this CPU (-1: do not pin)",
                ),
                Some(_) => {}
                None => v.range(
                    "realtime.cpu",
                    rt.cpu as f64,
                    0.0,
                    1023.0,
                    "the hard-real-time thread is pinned to this CPU (-1: do not pin)",
                ),
            }
        }
        for (key, priority) in [
            ("realtime.sched_fifo_priority", rt.sched_fifo_priority),
            (
                "realtime.camera_sched_fifo_priority",
                rt.camera_sched_fifo_priority,
            ),
        ] {
            v.range(
                key,
                priority as f64,
                0.0,
                99.0,
                "SCHED_FIFO priorities run 1 to 99 (0: normal scheduling)",
            );
        }
        v.range(
            "realtime.status_interval_s",
            rt.status_interval_s,
            0.1,
            3600.0,
            "seconds between status lines",
        );
    }
}
