//! `[predictor]`: the EOF filter, its training and validation, and how
//! often the worker rebuilds it.

use crate::Validator;
use crate::{MAX_HISTORY, MIN_VALIDATION_FRAMES};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Regularisation {
    /// Shrink F toward the persistence predictor [I 0 … 0]: large α → integrator-like.
    Persistence,
    /// The paper's form: shrink F toward 0 (a flat-wavefront prediction).
    Zero,
}

/// Who builds the filters the daemon uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Trainer {
    /// The daemon's own worker; filters offered by a remote trainer are refused.
    Local,
    /// Only a remote trainer (`pwfcd trainer`, through `pwfcd link serve`):
    /// the worker builds nothing by itself (a `rebuild` still builds).
    Remote,
    /// A remote trainer, and the worker when the remote one is silent for
    /// `remote_silence_s`.
    RemoteOrLocal,
}

impl Trainer {
    pub fn name(self) -> &'static str {
        match self {
            Trainer::Local => "local",
            Trainer::Remote => "remote",
            Trainer::RemoteOrLocal => "remote-or-local",
        }
    }

    /// Whether filters from a remote trainer are taken.
    pub fn takes_remote(self) -> bool {
        self != Trainer::Local
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictorConfig {
    pub mix: f64,
    pub history: u32,
    pub training_frames: u32,
    pub alpha_relative: f64,
    /// The worker chooses α itself by held-out validation among
    /// `rtc::predictor::ALPHA_CHOICES` (`alpha_relative` is then unused).
    pub choose_alpha: bool,
    /// The worker chooses n itself by held-out validation among
    /// `rtc::predictor::HISTORY_CHOICES` below `history`, and `history`.
    pub choose_history: bool,
    /// The worker chooses the predictor's g and m itself, by replaying the
    /// loop on the held-out frames for each law of `rtc::law::LAW_GAINS` ×
    /// `rtc::law::LAW_MIXES` up to `max_gain` that is stable; the predictor
    /// then runs at them (the integrator keeps loop.gain). Setting
    /// predictor.mix fixes the law (the predictor then runs at loop.gain
    /// and predictor.mix).
    pub choose_law: bool,
    /// The largest g the law choice tries (the stability limit it stays
    /// within besides each law's own: the integrator share g·(1−m) stable
    /// behind the latency).
    pub max_gain: f64,
    pub horizon_frames: f64,
    pub regularisation: Regularisation,
    pub remove_mean: bool,
    pub compensate_control_law: bool,
    pub validation_frames: u32,
    pub filter_file: String,
    pub rebuild_interval_s: f64,
    pub max_validation_score: f64,
    /// Lets max_validation_score exceed 1 (filters worse than the pure
    /// delay go live): for tests of the machinery, like loop.allow_unstable.
    pub allow_worse_than_delay: bool,
    /// Train in the POL's this many leading EOFs (0: the actuators' space).
    pub modes: u32,
    /// With `modes`: modes per block predicted from their own history (0: all at once).
    pub block_modes: u32,
    /// Who builds the filters (docs/link.md).
    pub trainer: Trainer,
    /// With `trainer = "remote-or-local"`: the worker builds when no remote
    /// filter was accepted for this long (and from the start until the first).
    pub remote_silence_s: f64,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        PredictorConfig {
            mix: 0.0,
            history: 10,
            training_frames: 60000,
            alpha_relative: 1e-3,
            choose_alpha: true,
            choose_history: true,
            choose_law: true,
            max_gain: 1.0,
            horizon_frames: 0.0,
            regularisation: Regularisation::Persistence,
            remove_mean: false,
            compensate_control_law: false,
            validation_frames: 5000,
            filter_file: String::new(),
            rebuild_interval_s: 120.0,
            max_validation_score: 1.0,
            allow_worse_than_delay: false,
            modes: 0,
            block_modes: 0,
            trainer: Trainer::Local,
            remote_silence_s: 360.0,
        }
    }
}

impl PredictorConfig {
    /// The horizon in frames: `horizon_frames`, or the loop latency when it is 0.
    pub fn horizon(&self, latency_frames: f64) -> f64 {
        if self.horizon_frames > 0.0 {
            self.horizon_frames
        } else {
            latency_frames
        }
    }
}

impl PredictorConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let p = self;
        v.range(
            "predictor.mix",
            p.mix,
            0.0,
            1.0,
            "m mixes the integrator (0) and the predictor (1)",
        );
        v.range(
            "predictor.history",
            p.history as f64,
            1.0,
            MAX_HISTORY as f64,
            "n, frames of POL history the filter sees",
        );
        v.range(
            "predictor.training_frames",
            p.training_frames as f64,
            100.0,
            1_000_000.0,
            "l, POL frames the filter is trained on",
        );
        v.range(
            "predictor.alpha_relative",
            p.alpha_relative,
            0.0,
            1e6,
            "α as a fraction of the mean diagonal of D Dᵀ",
        );
        v.range(
            "predictor.max_gain",
            p.max_gain,
            0.1,
            1.0,
            "the largest predictor gain g the law choice tries (g = 1, m = 1 is the pure predictor)",
        );
        v.range(
            "predictor.horizon_frames",
            p.horizon_frames,
            0.0,
            10.0,
            "τ, frames ahead to predict (0: the loop latency)",
        );
        v.range(
            "predictor.validation_frames",
            p.validation_frames as f64,
            MIN_VALIDATION_FRAMES as f64,
            1_000_000.0,
            "held-out POL frames each new filter must predict better than the pure delay (no filter goes live unvalidated: 0 would turn the check off)",
        );
        v.range(
            "predictor.max_validation_score",
            p.max_validation_score,
            0.01,
            10.0,
            "a new filter is used only if its held-out error is below this fraction of the pure delay's",
        );
        if p.modes > 0 {
            v.range(
                "predictor.modes",
                p.modes as f64,
                1.0,
                100_000.0,
                "the POL's leading EOFs the filter is trained in (0: the actuators' space)",
            );
            if p.compensate_control_law {
                v.push(
                    "predictor.modes",
                    p.modes as f64,
                    "0 with predictor.compensate_control_law = true",
                    "training in modes is open-loop only (the filter predicts x_{k+τ}): set predictor.compensate_control_law = false",
                );
            }
        }
        if p.max_validation_score > 1.0 && !p.allow_worse_than_delay {
            v.push(
                "predictor.max_validation_score",
                p.max_validation_score,
                "≤ 1 (the filter must beat the pure delay), or set predictor.allow_worse_than_delay = true",
                "above 1 a filter that predicts worse than holding the last wavefront goes live, for new and loaded filters alike",
            );
        }
        v.range(
            "predictor.remote_silence_s",
            p.remote_silence_s,
            1.0,
            86400.0,
            "seconds without an accepted remote filter before the local worker builds again (trainer = \"remote-or-local\")",
        );
        if p.rebuild_interval_s != 0.0 {
            v.range(
                "predictor.rebuild_interval_s",
                p.rebuild_interval_s,
                0.5,
                86400.0,
                "seconds between filter rebuilds (0: only on request); the paper rebuilt every 1–3 minutes",
            );
        }
    }
}
