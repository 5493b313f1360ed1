//! The loop-health supervisor: the predictor is taken out of service when
//! it makes the loop worse than the integrator would be.
//!
//! The baseline is a **shadow integrator**: the configured law at m = 0 run
//! on the same pseudo-open-loop x_k the pipeline measures,
//!
//! ```text
//! r̃_k = x_k − c̄̃_k,   c̃_k = clip(leak·c̃_{k−1} + g·r̃_k),   c̄̃_k = (1−f)·c̃_{k−L} + f·c̃_{k−L−1},
//! ```
//!
//! so each frame it knows what the integrator's residual and commands would
//! have been on this atmosphere, whatever the seeing or the wind do (a
//! baseline kept from earlier integrator periods would not). While the
//! integrator runs, r̃ is the live residual (test). It is exact while the
//! POL is: a calibration that no longer matches the mirror makes the POL,
//! and so the shadow, carry part of the commands; the command and clipping
//! checks below do not depend on the shadow's residual.
//!
//! Over the last `window_frames` frames of the predictor the supervisor
//! reverts to the integrator when
//! - the residual's mean square exceeds the shadow's by `max_residual_ratio`²,
//! - the commands' mean square exceeds the shadow's by `max_command_ratio`²,
//! - more than `max_clipped_actuators` are clipped per frame on average,
//!
//! and at once when a residual is not finite or the residual exceeds the
//! shadow's threefold over the last [`RUNAWAY_FRAMES`] frames. A revert
//! vetoes the filter in service ([`crate::Pipeline::veto_filter`]): the
//! predictor returns only with a new filter (one that validated) or when the
//! operator asks for it again, and either is judged on a fresh window, so
//! the loop cannot flap faster than the filters are rebuilt.
//!
//! Allocation-free after [`Supervisor::new`]: it could run on the real-time
//! thread; the service runs it on the telemetry thread.

use crate::law::{fractional_offsets, Coefficients};
use config::SupervisorConfig;
use serde::{Deserialize, Serialize};

/// Frames of the runaway check.
pub const RUNAWAY_FRAMES: usize = 20;
/// Residual ratio (RMS over [`RUNAWAY_FRAMES`]) that reverts at once.
pub const RUNAWAY_RATIO: f64 = 3.0;
/// Frames after a disturbed one (a missed deadline, a lost frame) that are
/// not judged: the live loop then carries late commands the shadow does
/// not model, whichever controller runs.
pub const DISTURBANCE_FRAMES: u64 = 20;
/// Frames the vetoed filter may still be seen running the predictor after
/// a revert (the veto travels to the real-time thread); beyond them the
/// operator has re-admitted it, and it is judged afresh.
pub const VETO_GRACE_FRAMES: u64 = 50;

/// Why the predictor was reverted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// The residual over the window exceeded the shadow integrator's.
    Residual,
    /// The residual ran away (threefold the shadow's over 20 frames).
    Runaway,
    /// The commands grew beyond the shadow integrator's.
    Command,
    /// Too many actuators at their stroke limit.
    Clipping,
    /// A residual that is not a number.
    NotFinite,
}

impl Reason {
    pub fn describe(&self) -> &'static str {
        match self {
            Reason::Residual => "its residual exceeded the shadow integrator's",
            Reason::Runaway => "its residual ran away (3× the shadow integrator's over 20 frames)",
            Reason::Command => "its commands grew beyond the shadow integrator's",
            Reason::Clipping => "too many actuators were at their stroke limit",
            Reason::NotFinite => "its residual was not finite",
        }
    }
}

/// One revert: what, why, and the figures that decided it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Revert {
    /// The filter taken out of service.
    pub filter_id: u64,
    pub reason: Reason,
    /// Camera frame counter of the frame that decided it.
    pub frame: u64,
    /// Frames the filter had run the predictor (judged frames, after settling).
    pub frames_predicting: u64,
    /// RMS residual over the window / the shadow integrator's.
    pub residual_ratio: f64,
    /// RMS command over the window / the shadow integrator's.
    pub command_ratio: f64,
    /// Mean clipped actuators per frame over the window.
    pub clipped_mean: f64,
}

impl std::fmt::Display for Revert {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "filter {} reverted at frame {} after {} frames: {} (residual {:.2}×, commands {:.2}× the shadow integrator's, {:.1} actuators clipped per frame)",
            self.filter_id,
            self.frame,
            self.frames_predicting,
            self.reason.describe(),
            self.residual_ratio,
            self.command_ratio,
            self.clipped_mean
        )
    }
}

/// One frame as the supervisor sees it (the telemetry's).
pub struct Observation<'a> {
    pub frame_counter: u64,
    /// The predictor produced this frame's command.
    pub predicting: bool,
    /// The filter in service (0: none).
    pub filter_id: u64,
    pub gain: f32,
    pub leak: f32,
    pub pol_nm: &'a [f32],
    pub residual_nm: &'a [f32],
    pub command_nm: &'a [f32],
    pub clipped: u32,
    /// The frame's command missed its deadline (or frames were lost
    /// before it): this frame and the next [`DISTURBANCE_FRAMES`] are not
    /// judged, the shadow runs on.
    pub disturbed: bool,
}

/// The supervisor's figures now, for status.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Health {
    /// The shadow has settled (its residual is trusted).
    pub settled: bool,
    /// RMS residual / the shadow integrator's over the frames judged so far
    /// in the current window (NaN before any).
    pub residual_ratio: f64,
    /// RMS command / the shadow integrator's, likewise.
    pub command_ratio: f64,
    /// Predictor frames in the current window.
    pub window_fill: u64,
    /// Predictor frames left out after disturbances, so far.
    pub frames_skipped: u64,
    /// The filter the supervisor took out of service, while it is vetoed.
    pub vetoed_filter: Option<u64>,
    pub reverts: u64,
}

/// Sums over a sliding window of per-frame values (f64, so adding and
/// removing a frame's value does not drift).
struct Window {
    values: Vec<[f64; 5]>,
    sums: [f64; 5],
    len: usize,
    next: usize,
}

/// The columns of [`Window`].
const LIVE: usize = 0;
const SHADOW: usize = 1;
const LIVE_CMD: usize = 2;
const SHADOW_CMD: usize = 3;
const CLIPPED: usize = 4;

impl Window {
    fn new(frames: usize) -> Window {
        Window {
            values: vec![[0.0; 5]; frames.max(1)],
            sums: [0.0; 5],
            len: 0,
            next: 0,
        }
    }

    fn clear(&mut self) {
        self.sums = [0.0; 5];
        self.len = 0;
        self.next = 0;
    }

    fn push(&mut self, v: [f64; 5]) {
        let cap = self.values.len();
        if self.len == cap {
            let old = self.values[self.next];
            for (s, o) in self.sums.iter_mut().zip(old) {
                *s -= o;
            }
        } else {
            self.len += 1;
        }
        self.values[self.next] = v;
        for (s, n) in self.sums.iter_mut().zip(v) {
            *s += n;
        }
        self.next = (self.next + 1) % cap;
    }

    fn full(&self) -> bool {
        self.len == self.values.len()
    }

    fn ratio(&self, a: usize, b: usize) -> f64 {
        (self.sums[a] / self.sums[b]).max(0.0).sqrt()
    }

    fn mean(&self, a: usize) -> f64 {
        self.sums[a] / self.len.max(1) as f64
    }
}

pub struct Supervisor {
    settings: SupervisorConfig,
    actuators: usize,
    stroke_nm: f32,
    /// The latency as (delay, weight) pairs.
    latency: [(usize, f32); 2],
    /// The shadow's commands, newest first: `delays` × M.
    shadow_commands: Vec<f32>,
    shadow_residual: Vec<f32>,
    gain: f32,
    leak: f32,
    last_frame: Option<u64>,
    settle_left: u64,
    /// Frames still to pass unjudged after a disturbance.
    quiet_left: u64,
    frames_skipped: u64,
    window: Window,
    runaway: Window,
    /// The filter judged in `window` and its predictor frames so far.
    judging: Option<u64>,
    frames_predicting: u64,
    vetoed: Option<u64>,
    /// Predictor frames of the vetoed filter seen since the veto.
    vetoed_seen: u64,
    reverts: u64,
}

impl Supervisor {
    /// For M actuators with this stroke (nm) and latency (frames, ≥ 1).
    pub fn new(
        settings: &SupervisorConfig,
        actuators: usize,
        stroke_nm: f32,
        latency_frames: f64,
    ) -> Supervisor {
        let offsets = fractional_offsets(latency_frames);
        let mut latency = [(0usize, 0.0f32); 2];
        for (l, (d, w)) in latency.iter_mut().zip(&offsets) {
            *l = (*d, *w as f32);
        }
        let delays = offsets.iter().map(|t| t.0).max().unwrap_or(1).max(1);
        Supervisor {
            settings: settings.clone(),
            actuators,
            stroke_nm,
            latency,
            shadow_commands: vec![0.0; (delays + 1) * actuators],
            shadow_residual: vec![0.0; actuators],
            gain: f32::NAN,
            leak: f32::NAN,
            last_frame: None,
            settle_left: settings.settle_frames as u64,
            quiet_left: 0,
            frames_skipped: 0,
            window: Window::new(settings.window_frames as usize),
            runaway: Window::new(RUNAWAY_FRAMES),
            judging: None,
            frames_predicting: 0,
            vetoed: None,
            vetoed_seen: 0,
            reverts: 0,
        }
    }

    /// The shadow integrator's residual of the last frame, nm.
    pub fn shadow_residual_nm(&self) -> &[f32] {
        &self.shadow_residual
    }

    pub fn health(&self) -> Health {
        let judged = self.window.len > 0;
        Health {
            settled: self.settle_left == 0,
            residual_ratio: if judged {
                self.window.ratio(LIVE, SHADOW)
            } else {
                f64::NAN
            },
            command_ratio: if judged {
                self.window.ratio(LIVE_CMD, SHADOW_CMD)
            } else {
                f64::NAN
            },
            window_fill: self.window.len as u64,
            frames_skipped: self.frames_skipped,
            vetoed_filter: self.vetoed,
            reverts: self.reverts,
        }
    }

    /// Start the shadow again from a flat mirror and wait for it to settle.
    fn restart(&mut self) {
        self.shadow_commands.fill(0.0);
        self.settle_left = self.settings.settle_frames as u64;
        self.window.clear();
        self.runaway.clear();
    }

    /// One frame; `Some` when the predictor must be taken out of service now.
    pub fn observe(&mut self, o: &Observation<'_>) -> Option<Revert> {
        let m = self.actuators;
        assert!(
            o.pol_nm.len() == m && o.residual_nm.len() == m && o.command_nm.len() == m,
            "supervisor: frames of {m} actuators"
        );
        // A lost frame or a new law: the shadow's state no longer follows.
        let continuous = self.last_frame.is_some_and(|k| o.frame_counter == k + 1);
        if !continuous || o.gain != self.gain || o.leak != self.leak {
            self.gain = o.gain;
            self.leak = o.leak;
            self.restart();
        }
        self.last_frame = Some(o.frame_counter);
        let (shadow_ms, shadow_cmd_ms) = self.shadow_step(o.pol_nm);
        if self.vetoed.is_some_and(|v| v != o.filter_id) {
            // A new filter is in service: the old veto has done its work.
            self.vetoed = None;
        }
        if self.settle_left > 0 {
            self.settle_left -= 1;
            return None;
        }
        if o.predicting && self.vetoed == Some(o.filter_id) {
            self.vetoed_seen += 1;
            if self.vetoed_seen <= VETO_GRACE_FRAMES {
                return None;
            }
            // Still predicting long after the veto: the operator re-admitted it.
            self.vetoed = None;
        }
        if !o.predicting {
            return None;
        }
        if o.disturbed {
            self.quiet_left = DISTURBANCE_FRAMES + 1;
        }
        if self.quiet_left > 0 {
            self.quiet_left -= 1;
            self.frames_skipped += 1;
            return None;
        }
        if self.judging != Some(o.filter_id) {
            self.judging = Some(o.filter_id);
            self.frames_predicting = 0;
            self.window.clear();
            self.runaway.clear();
        }
        self.frames_predicting += 1;
        let ms = |v: &[f32]| v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>() / m as f64;
        let live_ms = ms(o.residual_nm);
        let row = [
            live_ms,
            shadow_ms,
            ms(o.command_nm),
            shadow_cmd_ms,
            o.clipped as f64,
        ];
        self.window.push(row);
        self.runaway.push(row);
        let s = &self.settings;
        let reason = if !live_ms.is_finite() {
            Some(Reason::NotFinite)
        } else if self.runaway.full() && self.runaway.ratio(LIVE, SHADOW) > RUNAWAY_RATIO {
            Some(Reason::Runaway)
        } else if !self.window.full() {
            None
        } else if self.window.ratio(LIVE, SHADOW) > s.max_residual_ratio {
            Some(Reason::Residual)
        } else if self.window.ratio(LIVE_CMD, SHADOW_CMD) > s.max_command_ratio {
            Some(Reason::Command)
        } else if self.window.mean(CLIPPED) > s.max_clipped_actuators {
            Some(Reason::Clipping)
        } else {
            None
        };
        let reason = reason?;
        let w = if reason == Reason::Runaway {
            &self.runaway
        } else {
            &self.window
        };
        let revert = Revert {
            filter_id: o.filter_id,
            reason,
            frame: o.frame_counter,
            frames_predicting: self.frames_predicting,
            residual_ratio: w.ratio(LIVE, SHADOW),
            command_ratio: w.ratio(LIVE_CMD, SHADOW_CMD),
            clipped_mean: w.mean(CLIPPED),
        };
        self.vetoed = Some(o.filter_id);
        self.vetoed_seen = 0;
        self.judging = None;
        self.reverts += 1;
        self.window.clear();
        self.runaway.clear();
        Some(revert)
    }

    /// The shadow integrator on x_k: its residual (kept) and the mean
    /// squares of its residual and of its new command.
    fn shadow_step(&mut self, pol: &[f32]) -> (f64, f64) {
        let m = self.actuators;
        let rows = self.shadow_commands.len() / m;
        // The shadow is the integrator: the control law's one update at m = 0.
        let law = Coefficients {
            gain: self.gain,
            leak: self.leak,
            mix: 0.0,
            tt_gain: 0.0,
            tt_leak: 0.0,
        };
        let stroke = self.stroke_nm;
        let [(d0, w0), (d1, w1)] = self.latency;
        // Row d − 1 holds c̃_{k−d}; a zero weight's delay reads nothing.
        let at = |c: &[f32], d: usize, a: usize| {
            if d == 0 || d > rows {
                0.0
            } else {
                c[(d - 1) * m + a]
            }
        };
        let mut res_sq = 0.0f64;
        for (a, (r, x)) in self.shadow_residual.iter_mut().zip(pol).enumerate() {
            let c = &self.shadow_commands;
            *r = x - (w0 * at(c, d0, a) + w1 * at(c, d1, a));
            res_sq += (*r as f64) * (*r as f64);
        }
        // Shift down one row (row 1 is now c̃_{k−1}) and put c̃_k on top.
        self.shadow_commands.copy_within(0..(rows - 1) * m, m);
        let (top, older) = self.shadow_commands.split_at_mut(m);
        let mut cmd_sq = 0.0f64;
        for ((c, prev), r) in top.iter_mut().zip(&older[..m]).zip(&self.shadow_residual) {
            let next = law.next(*prev, *r, 0.0);
            *c = if next.is_finite() {
                next.clamp(-stroke, stroke)
            } else {
                0.0
            };
            cmd_sq += (*c as f64) * (*c as f64);
        }
        (res_sq / m as f64, cmd_sq / m as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: usize = 8;

    fn settings() -> SupervisorConfig {
        SupervisorConfig {
            window_frames: 100,
            settle_frames: 50,
            ..SupervisorConfig::default()
        }
    }

    /// A POL of a few sinusoids with noise, actuator by actuator.
    fn pol(k: u64) -> [f32; M] {
        std::array::from_fn(|a| {
            let t = k as f32 * 0.01;
            100.0 * (t * (1.0 + a as f32) + a as f32).sin()
                + 20.0 * ((k * 7919 + a as u64 * 104_729) % 1000) as f32 / 1000.0
        })
    }

    struct Run {
        judged: Supervisor,
        /// The same shadow, fed the same POL: the independent baseline.
        twin: Supervisor,
        k: u64,
        /// The next frames' commands missed their deadlines.
        disturbed: bool,
    }

    impl Run {
        fn new(s: &SupervisorConfig, latency: f64) -> Run {
            Run {
                judged: Supervisor::new(s, M, 4000.0, latency),
                twin: Supervisor::new(s, M, 4000.0, latency),
                k: 1000,
                disturbed: false,
            }
        }

        /// One frame whose live residual is `factor` × the shadow's, with
        /// commands 0.9 × the POL (about the integrator's); the verdict.
        fn frame(
            &mut self,
            filter: u64,
            predicting: bool,
            factor: f32,
            clipped: u32,
        ) -> Option<Revert> {
            self.frame_with(filter, predicting, factor, 0.9, clipped)
        }

        fn frame_with(
            &mut self,
            filter: u64,
            predicting: bool,
            factor: f32,
            command_factor: f32,
            clipped: u32,
        ) -> Option<Revert> {
            self.k += 1;
            let x = pol(self.k);
            let zeros = [0.0f32; M];
            self.twin.observe(&Observation {
                frame_counter: self.k,
                predicting: false,
                filter_id: 0,
                gain: 0.5,
                leak: 0.99,
                pol_nm: &x,
                residual_nm: &zeros,
                command_nm: &zeros,
                clipped: 0,
                disturbed: false,
            });
            let r: Vec<f32> = self
                .twin
                .shadow_residual_nm()
                .iter()
                .map(|v| v * factor)
                .collect();
            let c: Vec<f32> = x.iter().map(|v| command_factor * v).collect();
            self.judged.observe(&Observation {
                frame_counter: self.k,
                predicting,
                filter_id: filter,
                gain: 0.5,
                leak: 0.99,
                pol_nm: &x,
                residual_nm: &r,
                command_nm: &c,
                clipped,
                disturbed: self.disturbed,
            })
        }
    }

    /// The shadow integrator against the loop it models, written out in
    /// f64 per actuator: c_k = leak·c_{k−1} + g·(x_k − c̄_k), c̄ from the
    /// latency 1.6 (0.4·c_{k−1} + 0.6·c_{k−2}).
    #[test]
    fn the_shadow_is_the_integrator_on_the_pol() {
        let mut s = Supervisor::new(&settings(), M, 4000.0, 1.6);
        let mut c = [[0.0f64; M]; 3];
        for k in 0..300u64 {
            let x = pol(k);
            s.observe(&Observation {
                frame_counter: k,
                predicting: false,
                filter_id: 0,
                gain: 0.5,
                leak: 0.99,
                pol_nm: &x,
                residual_nm: &[0.0; M],
                command_nm: &[0.0; M],
                clipped: 0,
                disturbed: false,
            });
            let mut next = [0.0f64; M];
            for a in 0..M {
                let on_mirror = 0.4 * c[0][a] + 0.6 * c[1][a];
                let r = x[a] as f64 - on_mirror;
                assert!(
                    (s.shadow_residual_nm()[a] as f64 - r).abs() < 1e-3 * (1.0 + r.abs()),
                    "frame {k} actuator {a}: {} against {r}",
                    s.shadow_residual_nm()[a]
                );
                next[a] = 0.99 * c[0][a] + 0.5 * r;
            }
            c.rotate_right(1);
            c[0] = next;
        }
    }

    #[test]
    fn a_predictor_as_good_as_the_integrator_is_kept() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..2000 {
            assert_eq!(run.frame(7, true, 1.05, 0), None);
        }
        assert!((run.judged.health().residual_ratio - 1.05).abs() < 1e-3);
    }

    /// 20% above the shadow: reverted once the window is full (settle 50,
    /// then 100 judged frames), the figures say why, and the veto holds for
    /// that filter until another arrives.
    #[test]
    fn a_worse_residual_is_reverted_after_one_window() {
        let mut run = Run::new(&settings(), 2.0);
        let mut verdicts = Vec::new();
        // Within the grace after the revert the filter may still be seen.
        for i in 0..150 + VETO_GRACE_FRAMES as usize {
            if let Some(r) = run.frame(7, true, 1.2, 0) {
                verdicts.push((i, r));
            }
        }
        assert_eq!(verdicts.len(), 1, "{verdicts:?}");
        let (i, r) = verdicts[0];
        assert_eq!(i, 50 + 100 - 1, "frames to revert");
        assert_eq!(
            (r.reason, r.filter_id, r.frames_predicting),
            (Reason::Residual, 7, 100)
        );
        assert!(
            (r.residual_ratio - 1.2).abs() < 1e-3,
            "{}",
            r.residual_ratio
        );
        assert_eq!(run.judged.health().vetoed_filter, Some(7));
        // The veto is the pipeline's to apply; a new filter is judged afresh.
        let mut new = None;
        for i in 0..200 {
            if let Some(r) = run.frame(8, true, 1.2, 0) {
                new = Some((i, r.filter_id));
                break;
            }
        }
        assert_eq!(new, Some((99, 8)));
    }

    /// The vetoed filter still predicting after the grace: the operator
    /// re-admitted it, and it is judged again on a full window.
    #[test]
    fn a_readmitted_filter_is_judged_again() {
        let mut run = Run::new(&settings(), 2.0);
        let first = (0..400).find_map(|i| run.frame(7, true, 1.2, 0).map(|_| i));
        assert_eq!(first, Some(149));
        let again = (0..400).find_map(|i| run.frame(7, true, 1.2, 0).map(|_| i));
        assert_eq!(again, Some(VETO_GRACE_FRAMES as usize + 100 - 1));
    }

    #[test]
    fn a_runaway_is_reverted_within_twenty_frames() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..60 {
            assert_eq!(run.frame(3, true, 1.0, 0), None);
        }
        let mut at = None;
        for i in 0..100 {
            if let Some(r) = run.frame(3, true, 5.0, 0) {
                at = Some((i, r.reason));
                break;
            }
        }
        // Over the last 20 frames, j at 5× give a mean-square ratio of
        // (25·j + 20 − j)/20 when every frame's shadow is the same, above
        // 3² first at j = 7; the frames' own mean squares weight it here.
        let (i, reason) = at.expect("reverted");
        assert_eq!(reason, Reason::Runaway);
        assert!((5..RUNAWAY_FRAMES).contains(&i), "after {i} frames");
    }

    #[test]
    fn growing_commands_are_reverted() {
        let mut run = Run::new(&settings(), 2.0);
        let mut reason = None;
        for _ in 0..400 {
            if let Some(r) = run.frame_with(5, true, 1.0, 3.0, 0) {
                reason = Some((r.reason, r.command_ratio > 2.0));
                break;
            }
        }
        assert_eq!(reason, Some((Reason::Command, true)));
    }

    /// Frames after a missed deadline are not judged: a burst of late
    /// commands does not revert a filter, and judging resumes after.
    #[test]
    fn disturbed_frames_are_not_judged() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..60 {
            assert_eq!(run.frame(3, true, 1.0, 0), None);
        }
        run.disturbed = true;
        for _ in 0..10 {
            assert_eq!(run.frame(3, true, 8.0, 0), None, "a stall's burst");
        }
        run.disturbed = false;
        for _ in 0..DISTURBANCE_FRAMES {
            assert_eq!(run.frame(3, true, 8.0, 0), None, "its aftermath");
        }
        assert_eq!(run.judged.health().frames_skipped, 10 + DISTURBANCE_FRAMES);
        let r = run.frame(3, true, 8.0, 0);
        assert_eq!(r.map(|r| r.reason), None, "one frame is not a runaway");
        let r = (0..RUNAWAY_FRAMES).find_map(|_| run.frame(3, true, 8.0, 0));
        assert_eq!(r.map(|r| r.reason), Some(Reason::Runaway));
    }

    #[test]
    fn a_residual_that_is_not_finite_is_reverted_at_once() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..60 {
            run.frame(3, true, 1.0, 0);
        }
        let r = run.frame(3, true, f32::NAN, 0).expect("reverted");
        assert_eq!(r.reason, Reason::NotFinite);
    }

    #[test]
    fn clipping_is_reverted_and_the_integrator_is_never_judged() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..1000 {
            assert_eq!(run.frame(0, false, 3.0, 50), None, "the integrator runs");
        }
        let mut reason = None;
        for _ in 0..200 {
            if let Some(r) = run.frame(4, true, 1.0, 3) {
                reason = Some(r.reason);
                break;
            }
        }
        assert_eq!(reason, Some(Reason::Clipping));
    }

    /// A lost frame restarts the shadow: the frames after it are not judged
    /// until it has settled again.
    #[test]
    fn a_lost_frame_restarts_the_shadow() {
        let mut run = Run::new(&settings(), 2.0);
        for _ in 0..100 {
            run.frame(0, false, 1.0, 0);
        }
        assert!(run.judged.health().settled);
        run.k += 1; // frame lost
        run.frame(0, false, 1.0, 0);
        assert!(!run.judged.health().settled);
        for _ in 0..49 {
            run.frame(0, false, 1.0, 0);
        }
        assert!(run.judged.health().settled);
    }
}
