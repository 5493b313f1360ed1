//! The keys an operator may change while the loop runs (the control
//! socket's `set`), and what a change of each sets off.

/// The keys that can change while the loop runs, and what a change does.
pub const RUNTIME_KEYS: &[(&str, RuntimeEffect)] = &[
    ("loop.gain", RuntimeEffect::Law),
    ("loop.leak", RuntimeEffect::Law),
    ("loop.tt_gain", RuntimeEffect::Law),
    ("loop.tt_leak", RuntimeEffect::Law),
    ("predictor.mix", RuntimeEffect::Law),
    ("predictor.history", RuntimeEffect::Filter),
    ("predictor.training_frames", RuntimeEffect::Filter),
    ("predictor.alpha_relative", RuntimeEffect::Filter),
    ("predictor.choose_alpha", RuntimeEffect::Filter),
    ("predictor.choose_history", RuntimeEffect::Filter),
    ("predictor.choose_law", RuntimeEffect::Law),
    ("predictor.max_gain", RuntimeEffect::Filter),
    ("predictor.horizon_frames", RuntimeEffect::Filter),
    ("predictor.regularisation", RuntimeEffect::Filter),
    ("predictor.remove_mean", RuntimeEffect::Filter),
    ("predictor.compensate_control_law", RuntimeEffect::Filter),
    ("predictor.validation_frames", RuntimeEffect::Filter),
    ("predictor.max_validation_score", RuntimeEffect::Worker),
    ("predictor.rebuild_interval_s", RuntimeEffect::Worker),
    ("realtime.status_interval_s", RuntimeEffect::Worker),
];

/// What changing a run-time key sets off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RuntimeEffect {
    /// A new control law at the next frame (and a rebuild when the filter
    /// in service was trained in closed loop for the old one).
    Law,
    /// A rebuild with the new training parameters; the filter in service stays.
    Filter,
    /// The worker's or the status line's own settings.
    Worker,
}

pub fn runtime_effect(key: &str) -> Option<RuntimeEffect> {
    RUNTIME_KEYS
        .iter()
        .find(|(k, _)| *k == key)
        .map(|(_, e)| *e)
}
