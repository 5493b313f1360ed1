//! `[service]`: the iceoryx2 services (prefix, root, buffers, history) and
//! where the hardware runs.

use crate::Validator;
use serde::{Deserialize, Serialize};

/// Where the camera and the mirrors are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HardwarePlacement {
    /// The simulated hardware runs inside pwfcd (its own thread).
    Embedded,
    /// A separate process (`pwfcd hardware`, or a real camera and DM driver)
    /// publishes the camera frames and takes the DM commands.
    External,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    pub prefix: String,
    /// iceoryx2's root directory (node and service records), set by pwfc
    /// itself: never from iceoryx2's config files or the current directory.
    pub iceoryx2_root: String,
    pub hardware: HardwarePlacement,
    pub max_subscribers: u32,
    pub subscriber_buffer_frames: u32,
    pub history_frames: u32,
    pub telemetry_ring_frames: u32,
    pub camera_buffer_frames: u32,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            prefix: "pwfc".into(),
            iceoryx2_root: "/tmp/iceoryx2/".into(),
            hardware: HardwarePlacement::Embedded,
            max_subscribers: 8,
            subscriber_buffer_frames: 2000,
            history_frames: 1000,
            telemetry_ring_frames: 4096,
            camera_buffer_frames: 128,
        }
    }
}

/// A service prefix: 1 to 64 letters, digits, '-', '_' or '.'.
pub(crate) fn check_prefix(v: &mut Validator, key: &str, prefix: &str) {
    if prefix.is_empty()
        || prefix.len() > 64
        || !prefix
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
    {
        v.push_str(
            key,
            &format!("{prefix:?}"),
            "1 to 64 letters, digits, '-', '_' or '.'",
            "iceoryx2 service names become file names under /dev/shm (and Zenoh keys on the link)",
        );
    }
}

impl ServiceConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let s = self;
        check_prefix(v, "service.prefix", &s.prefix);
        let root = &s.iceoryx2_root;
        if !root.starts_with('/')
            || !root.ends_with('/')
            || root.len() > 200
            || root.contains("//")
            || root.split('/').any(|part| part == "..")
            || !root
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "/-_.".contains(c))
        {
            v.push_str(
                "service.iceoryx2_root",
                &format!("{root:?}"),
                "an absolute directory ending in '/', of letters, digits, '-', '_', '.' (default \"/tmp/iceoryx2/\")",
                "every pwfc process and subscriber on this system must use the same directory",
            );
        }
        v.range(
            "service.max_subscribers",
            s.max_subscribers as f64,
            2.0,
            64.0,
            "subscribers per telemetry service, the filter worker included",
        );
        v.range(
            "service.subscriber_buffer_frames",
            s.subscriber_buffer_frames as f64,
            16.0,
            100_000.0,
            "frames a subscriber may fall behind before it loses its oldest",
        );
        v.range(
            "service.history_frames",
            s.history_frames as f64,
            0.0,
            100_000.0,
            "recent frames a late subscriber receives on connecting",
        );
        if s.history_frames > s.subscriber_buffer_frames {
            v.push(
                "service.history_frames",
                s.history_frames as f64,
                &format!(
                    "≤ service.subscriber_buffer_frames = {}",
                    s.subscriber_buffer_frames
                ),
                "a late subscriber's history must fit in its buffer",
            );
        }
        v.range(
            "service.telemetry_ring_frames",
            s.telemetry_ring_frames as f64,
            64.0,
            1_000_000.0,
            "frames between the hard-real-time thread and the telemetry thread",
        );
        v.range(
            "service.camera_buffer_frames",
            s.camera_buffer_frames as f64,
            1.0,
            1000.0,
            "camera frames the pipeline may fall behind before the oldest is lost",
        );
    }
}
