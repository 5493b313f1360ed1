//! `[loop]`: the frame rate, the latency the POL assumes, and the control
//! law's gains and leaks. The integrator's stability limit at the mixing
//! factor m crosses into `[predictor]` and lives in `cross.rs`.

use crate::Validator;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    pub frame_rate_hz: f64,
    pub latency_frames: f64,
    pub gain: f64,
    pub leak: f64,
    pub tt_gain: f64,
    pub tt_leak: f64,
    pub centroid_threshold_adu: f64,
    pub allow_unstable: bool,
    pub anti_windup: bool,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            frame_rate_hz: 1000.0,
            latency_frames: 2.0,
            gain: 0.5,
            leak: 0.99,
            tt_gain: 0.4,
            tt_leak: 0.99,
            centroid_threshold_adu: 20.0,
            allow_unstable: false,
            anti_windup: true,
        }
    }
}

impl LoopConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let c = self;
        v.range(
            "loop.frame_rate_hz",
            c.frame_rate_hz,
            1.0,
            3000.0,
            "the OCAM2k reads its SHWFS region at up to about 3 kHz",
        );
        v.range("loop.latency_frames", c.latency_frames, 1.0, 10.0,
            "a command cannot act on the frame it was computed from (latency ≥ 1), and beyond 10 frames the loop is useless");
        v.range(
            "loop.leak",
            c.leak,
            0.5,
            1.0,
            "the leak multiplies the previous command each frame",
        );
        v.range(
            "loop.tt_leak",
            c.tt_leak,
            0.5,
            1.0,
            "the leak multiplies the previous tip/tilt command each frame",
        );
        v.range(
            "loop.centroid_threshold_adu",
            c.centroid_threshold_adu,
            0.0,
            16383.0,
            "the threshold is subtracted from dark-subtracted pixels before the centre of gravity",
        );
    }
}
