//! The rules that cross sections, in one place: each names every key it
//! reads, so an error says which settings to change together.

use crate::{integrator_gain_limit, AfterStall, Config, Validator};

impl Config {
    /// `loop.gain` and `loop.tt_gain` against the integrator's stability
    /// limit for `loop.latency_frames` and the leaks, with `predictor.mix`
    /// taking its share of the gain.
    pub(crate) fn validate_loop_gains(&self, v: &mut Validator) {
        let c = &self.r#loop;
        if c.latency_frames.is_finite()
            && (1.0..=10.0).contains(&c.latency_frames)
            && !c.allow_unstable
        {
            // With the predictor mixed in (m > 0) only the integrator share
            // g·(1−m) is bound by the integrator's limit; the predictor share is
            // checked at run time by filter validation.
            let mix = self.predictor.mix.clamp(0.0, 1.0);
            for (key, gain, leak, share) in [
                ("loop.gain", c.gain, c.leak, 1.0 - mix),
                ("loop.tt_gain", c.tt_gain, c.tt_leak, 1.0),
            ] {
                if !(0.5..=1.0).contains(&leak) {
                    continue;
                }
                let limit =
                    (integrator_gain_limit(c.latency_frames, leak) / share.max(1e-9)).min(2.0);
                if !(gain.is_finite() && gain > 0.0 && gain < limit) {
                    let with_mix = if key == "loop.gain" && mix > 0.0 {
                        format!(" with predictor.mix = {mix}")
                    } else {
                        String::new()
                    };
                    v.push(key, gain, &format!("0 < {key} < {limit:.3}"), &format!(
                        "a leaky integrator (leak {leak}) with a {} frame delay is unstable at gain ≥ {limit:.3}{with_mix} \
                         (set loop.allow_unstable = true only to study divergence)",
                        c.latency_frames
                    ));
                }
            }
        } else {
            v.range(
                "loop.gain",
                c.gain,
                0.0,
                4.0,
                "even with loop.allow_unstable a gain must be finite and positive",
            );
            v.range(
                "loop.tt_gain",
                c.tt_gain,
                0.0,
                4.0,
                "even with loop.allow_unstable a gain must be finite and positive",
            );
        }
    }

    /// `sim.grabber_ring_frames` against `service.camera_buffer_frames`.
    pub(crate) fn validate_grabber_ring(&self, v: &mut Validator) {
        let s = &self.sim;
        if s.after_stall == AfterStall::Burst {
            v.range(
                "sim.grabber_ring_frames",
                s.grabber_ring_frames as f64,
                1.0,
                self.service.camera_buffer_frames as f64,
                "the grabber's ring delivers its frames at once: more than service.camera_buffer_frames would overflow the loop's buffer",
            );
        }
    }
}
