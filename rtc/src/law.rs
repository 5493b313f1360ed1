//! The control law: one value ([`ControlLaw`]) that the pipeline owns and
//! the filter validation runs, and one update ([`Coefficients::next`]) that
//! both use.
//!
//! ```text
//! c_k = leak·c_{k−1} + g·[(1−m)·r_k + m·(ŷ_k − c_{k−1})]
//! ```
//!
//! m = 0 is the leaky integrator (bit for bit: the update then never reads
//! ŷ); g = 1, m = 1 is the pure predictor c_k = F·h_k. The tip/tilt mirror
//! runs its own leaky integrator on the mean slopes.

use num_traits::Float;
use serde::{Deserialize, Serialize};

/// The tip/tilt mirror's integrator.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TipTiltLaw {
    pub gain: f64,
    pub leak: f64,
}

impl Default for TipTiltLaw {
    fn default() -> Self {
        let l = config::LoopConfig::default();
        TipTiltLaw {
            gain: l.tt_gain,
            leak: l.tt_leak,
        }
    }
}

/// The settings of the control law, as configured (f64, the decimals the
/// operator wrote); the step uses them through [`Coefficients`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlLaw {
    pub gain: f64,
    pub leak: f64,
    /// Mixing factor m: 0 integrator, 1 predictor.
    pub mix: f64,
    /// WFS → DM latency in frames (fractional: the mirror holds a blend of two commands).
    pub latency_frames: f64,
    /// Filter files written before the law carried it have the default.
    #[serde(default)]
    pub tip_tilt: TipTiltLaw,
}

impl std::fmt::Display for ControlLaw {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "g = {}, leak = {}, m = {}, latency {} frames",
            self.gain, self.leak, self.mix, self.latency_frames
        )
    }
}

impl ControlLaw {
    /// The law the configuration runs (`[loop]` and predictor.mix).
    pub fn from_config(cfg: &config::Config) -> ControlLaw {
        let l = &cfg.r#loop;
        ControlLaw {
            gain: l.gain,
            leak: l.leak,
            mix: cfg.predictor.mix,
            latency_frames: l.latency_frames,
            tip_tilt: TipTiltLaw {
                gain: l.tt_gain,
                leak: l.tt_leak,
            },
        }
    }

    /// The same law at another mixing factor.
    pub fn with_mix(self, mix: f64) -> ControlLaw {
        ControlLaw { mix, ..self }
    }

    /// The law a filter is trained for in closed-loop training
    /// (predictor.compensate_control_law): this one when it mixes a
    /// prediction in, none otherwise (the filter then predicts x_{k+τ}).
    pub fn training_target(self, compensate: bool) -> Option<ControlLaw> {
        (compensate && self.mix > 0.0).then_some(self)
    }

    /// Whether a filter trained for `self` is still right for `running`:
    /// the high-order loop (g, leak, m, latency) is the same; tip/tilt does
    /// not enter the high-order residual.
    pub fn same_loop(&self, running: &ControlLaw) -> bool {
        self.gain == running.gain
            && self.leak == running.leak
            && self.mix == running.mix
            && self.latency_frames == running.latency_frames
    }

    /// Λ(z) as (delay, weight) pairs: the commands on the mirror during an exposure.
    pub fn latency(&self) -> Vec<(usize, f64)> {
        fractional_offsets(self.latency_frames)
    }

    /// The per-frame coefficients in the step's precision.
    pub fn coefficients<T: Float>(&self) -> Coefficients<T> {
        let t = |v: f64| T::from(v).expect("a finite setting converts");
        Coefficients {
            gain: t(self.gain),
            leak: t(self.leak),
            mix: t(self.mix),
            tt_gain: t(self.tip_tilt.gain),
            tt_leak: t(self.tip_tilt.leak),
        }
    }
}

/// The gains g a build with predictor.choose_law tries for the predictor's
/// law (each with every m of [`LAW_MIXES`], within the stability limits,
/// [`LawSearch::candidates`]).
pub const LAW_GAINS: [f64; 9] = [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];

/// The mixing factors m a build with predictor.choose_law tries.
pub const LAW_MIXES: [f64; 4] = [0.25, 0.5, 0.75, 1.0];

/// What a build searches for the predictor's law (predictor.choose_law):
/// g and m of [`LAW_GAINS`] × [`LAW_MIXES`] on the configured law (its
/// leak, latency and tip/tilt), up to `max_gain` and stable.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawSearch {
    /// The law the configuration runs: its m = 0 is the integrator the
    /// choice is compared with, and its leak, latency and tip/tilt stay.
    pub base: ControlLaw,
    /// predictor.max_gain: no g above it is tried.
    pub max_gain: f64,
}

impl LawSearch {
    /// The laws tried: every (g, m) up to `max_gain` whose own recursion
    /// settles ([`ControlLaw::settling_frames`]: the integrator share
    /// g·(1−m) stable behind the latency with the leak less g·m), and the
    /// configured law itself when it mixes a prediction in.
    pub fn candidates(&self) -> Vec<ControlLaw> {
        let mut laws: Vec<ControlLaw> = LAW_GAINS
            .iter()
            .filter(|&&g| g <= self.max_gain)
            .flat_map(|&gain| {
                LAW_MIXES.iter().map(move |&mix| ControlLaw {
                    gain,
                    mix,
                    ..self.base
                })
            })
            .collect();
        if self.base.mix > 0.0 && !laws.iter().any(|l| l.same_loop(&self.base)) {
            laws.push(self.base);
        }
        laws.retain(|l| l.settling_frames().is_ok());
        laws
    }
}

/// The predictor's g and m a build chose by replaying the loop on its
/// held-out POL ([`crate::filter::Filter::choose_law`]): the status
/// model's type, one for the filter's metadata, status and the web view.
pub use protocol::control::LawChoice;

impl ControlLaw {
    /// This law run at the g and m of `choice` (its leak, latency and
    /// tip/tilt kept).
    pub fn with_choice(self, choice: &LawChoice) -> ControlLaw {
        ControlLaw {
            gain: choice.gain,
            mix: choice.mix,
            ..self
        }
    }
}

/// [`ControlLaw`] converted once to the precision of the loop that runs it
/// (f32 in the step, f64 in validation), so a frame converts nothing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Coefficients<T> {
    pub gain: T,
    pub leak: T,
    pub mix: T,
    pub tt_gain: T,
    pub tt_leak: T,
}

impl<T: Float> Coefficients<T> {
    /// The next high-order command of one actuator from its previous command,
    /// its residual r_k and its prediction ŷ_k (not read when m = 0, so the
    /// integrator is the integrator bit for bit whatever ŷ holds).
    #[inline(always)]
    pub fn next(&self, previous: T, residual: T, prediction: T) -> T {
        if self.mix == T::zero() {
            self.leak * previous + self.gain * residual
        } else {
            self.leak * previous
                + self.gain
                    * ((T::one() - self.mix) * residual + self.mix * (prediction - previous))
        }
    }

    /// The next tip/tilt command of one axis from its residual.
    #[inline(always)]
    pub fn next_tip_tilt(&self, previous: T, residual: T) -> T {
        self.tt_leak * previous + self.tt_gain * residual
    }
}

/// A fractional number of frames t as the two whole offsets that bracket it,
/// weighted for linear interpolation: [(⌊t⌋, 1 − f), (⌊t⌋ + 1, f)], zero weights dropped.
pub fn fractional_offsets(frames: f64) -> Vec<(usize, f64)> {
    let whole = frames.floor() as usize;
    let f = frames - whole as f64;
    [(whole, 1.0 - f), (whole + 1, f)]
        .into_iter()
        .filter(|t| t.1 != 0.0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law(mix: f64) -> ControlLaw {
        ControlLaw {
            gain: 0.5,
            leak: 0.99,
            mix,
            latency_frames: 2.0,
            tip_tilt: TipTiltLaw::default(),
        }
    }

    /// m = 0 is the leaky integrator bit for bit, even with a NaN prediction.
    #[test]
    fn m_zero_is_the_integrator_bit_for_bit() {
        let c = law(0.0).coefficients::<f32>();
        for (prev, r) in [(1.25f32, -0.3f32), (-40.0, 7.1), (0.0, 1e-3)] {
            let want = 0.99f32 * prev + 0.5f32 * r;
            assert_eq!(c.next(prev, r, f32::NAN).to_bits(), want.to_bits());
        }
    }

    /// The increment form against the paper's g((1−m)C_i + mC_p) written out
    /// in f64 for a few settings.
    #[test]
    fn the_update_is_the_mixed_law() {
        for mix in [0.0, 0.4, 1.0] {
            let c = law(mix).coefficients::<f64>();
            let (prev, r, pred) = (3.0, -1.5, 2.25);
            let want = 0.99 * prev + 0.5 * ((1.0 - mix) * r + mix * (pred - prev));
            assert!((c.next(prev, r, pred) - want).abs() < 1e-12, "m = {mix}");
        }
        // g = 1, m = 1, leak = 1: the pure predictor c_k = ŷ_k.
        let pure = ControlLaw {
            gain: 1.0,
            leak: 1.0,
            ..law(1.0)
        }
        .coefficients::<f64>();
        assert_eq!(pure.next(7.0, 123.0, -4.5), -4.5);
    }

    #[test]
    fn a_filter_fits_the_law_it_was_trained_for_whatever_the_tip_tilt() {
        let a = law(0.4);
        let mut b = a;
        b.tip_tilt.gain = 0.1;
        assert!(a.same_loop(&b));
        assert!(!a.same_loop(&law(0.5)));
        assert!(!a.same_loop(&ControlLaw { gain: 0.3, ..a }));
    }

    #[test]
    fn fractional_latency_splits_into_two_weighted_offsets() {
        assert_eq!(fractional_offsets(2.0), vec![(2, 1.0)]);
        assert_eq!(fractional_offsets(1.75), vec![(1, 0.25), (2, 0.75)]);
    }
}
