//! `[supervisor]`: the loop-health supervisor's window and the ratios that
//! take a predictor out of service.

use crate::Validator;
use serde::{Deserialize, Serialize};

/// The loop-health supervisor (rules in rtc::supervisor): it compares the
/// predictor's residual with a shadow integrator run on the same POL and
/// takes the predictor out of service when the loop degrades.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    pub enabled: bool,
    pub window_frames: u32,
    pub max_residual_ratio: f64,
    pub max_command_ratio: f64,
    pub max_clipped_actuators: f64,
    pub settle_frames: u32,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        SupervisorConfig {
            enabled: true,
            window_frames: 500,
            max_residual_ratio: 1.1,
            max_command_ratio: 2.0,
            max_clipped_actuators: 2.0,
            settle_frames: 200,
        }
    }
}

impl SupervisorConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let sv = self;
        v.range(
            "supervisor.window_frames",
            sv.window_frames as f64,
            20.0,
            100_000.0,
            "frames of the predictor the supervisor averages before it judges (and the bound on how long a degraded loop runs)",
        );
        v.range(
            "supervisor.max_residual_ratio",
            sv.max_residual_ratio,
            1.0,
            10.0,
            "the predictor is reverted when its residual over the window exceeds the shadow integrator's by this factor (below 1 it would revert a predictor that works)",
        );
        v.range(
            "supervisor.max_command_ratio",
            sv.max_command_ratio,
            1.0,
            100.0,
            "the predictor is reverted when its commands' RMS over the window exceeds the shadow integrator's by this factor",
        );
        v.range(
            "supervisor.max_clipped_actuators",
            sv.max_clipped_actuators,
            0.0,
            1000.0,
            "the predictor is reverted when more actuators than this are clipped per frame on average over the window",
        );
        v.range(
            "supervisor.settle_frames",
            sv.settle_frames as f64,
            0.0,
            100_000.0,
            "frames the shadow integrator runs before its residual is trusted (after the start, a lost frame or a change of gain)",
        );
    }
}
