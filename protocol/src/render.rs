//! [`Status`] as text: the one model, rendered for each place a person
//! reads it. The daemon's log line and systemd's `STATUS=`, `pwfcctl
//! status` and `pwfcctl watch` all come from here, so they cannot disagree.

use crate::control::{Percentiles, Status, SupervisorStatus};
use crate::services::ControllerMode;

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("n/a".into(), |v| format!("{v:.digits$}"))
}

fn mode_name(m: Option<ControllerMode>) -> &'static str {
    m.map_or("-", |m| m.name())
}

/// The mixing factor m in force, as the settings give it.
fn mix(s: &Status) -> Option<f64> {
    s.settings.get("predictor.mix").and_then(|v| v.as_f64())
}

/// The filter in one phrase: its id, age, build time and score, or what the
/// worker still needs.
fn filter_phrase(s: &Status) -> String {
    match &s.filter {
        Some(f) => format!(
            "filter {} ({:.0} s old, built in {:.1} s, score {:.3})",
            f.id, f.age_s, f.build_seconds, f.score
        ),
        None => format!(
            "no filter yet ({} of {} POL frames)",
            s.worker.frames_held, s.worker.frames_needed
        ),
    }
}

/// One line for systemd's `STATUS=` and pwfcctl's headline.
pub fn headline(s: &Status) -> String {
    let mode = s.mode_running.map_or("starting", |m| m.name());
    let stalled = if s.rt_stalled() {
        format!("STALLED {:.1} s | ", s.rt_silent_s)
    } else {
        String::new()
    };
    format!(
        "{stalled}frame {} | {:.0} Hz | {} | residual {:.1} nm | filter {} | misses {} | lost {}",
        s.window.frame,
        s.window.frame_rate_hz,
        mode,
        s.window.residual_median_nm,
        s.filter
            .as_ref()
            .map_or("none".to_string(), |f| f.id.to_string()),
        s.deadline_misses,
        s.frames_lost
    )
}

/// The daemon's periodic log line (every realtime.status_interval_s, over
/// that window).
pub fn log_line(s: &Status) -> String {
    let w = &s.window;
    format!(
        "frame {} | {:.1} Hz | {} m={:.2} | residual {:.1} nm (noise {} nm) | true {} nm | Strehl(K) {} | compute µs p50 {:.0} p99 {:.0} p99.9 {:.0} max {:.0} | wake-up µs p50 {:.0} max {:.0} | interval max {:.2} ms | misses {} | lost frames {} | telemetry dropped {} | {} | rebuilds {} rejected {} | POL gaps {} | receive errors {} | filters refused {}",
        w.frame,
        w.frame_rate_hz,
        mode_name(s.mode_running),
        mix(s).unwrap_or(f64::NAN),
        w.residual_median_nm,
        opt(w.noise_nm, 1),
        opt(w.true_residual_median_nm, 1),
        opt(w.strehl_k_median, 3),
        w.compute_us.p50,
        w.compute_us.p99,
        w.compute_us.p999,
        w.compute_us.max,
        w.wake_up_us.p50,
        w.wake_up_us.max,
        w.interval_max_ms,
        s.deadline_misses,
        s.frames_lost,
        s.telemetry_dropped,
        filter_phrase(s),
        s.worker.builds,
        s.worker.rejected,
        s.worker.pol_gaps,
        s.receive_errors,
        s.filters_refused,
    )
}

fn percentiles(x: &Percentiles) -> String {
    format!(
        "p50 {:.0} p99 {:.0} p99.9 {:.0} max {:.0}",
        x.p50, x.p99, x.p999, x.max
    )
}

/// The loop's state in a few words: a stalled real-time thread first (the
/// loop is neither closed nor open then: the mirrors hold what they were
/// last sent), then a camera that sends nothing, then closed or open.
pub fn loop_state(s: &Status) -> String {
    let state = if s.loop_closed {
        "closed"
    } else {
        "open (mirrors flat)"
    };
    if s.rt_stalled() {
        format!(
            "STALLED: the real-time thread has not run for {:.1} s (hung); the mirrors hold their last command; under systemd its watchdog restarts pwfcd, otherwise restart it",
            s.rt_silent_s
        )
    } else if s.window.frame_rate_hz == 0.0 {
        format!(
            "{state}, but no frames from the camera in the last {:.1} s",
            s.window.window_s
        )
    } else {
        state.into()
    }
}

/// How a filter's α came: "α = 1e-4 chosen by validation (1e-5: 0.612,
/// …)" from the curve its build tried, or "α = 1e-3 as set" without one.
pub fn alpha_choice(alpha_relative: f64, curve: &[(f64, f64)]) -> String {
    if curve.is_empty() {
        return format!("α = {alpha_relative:e} as set");
    }
    let tried: Vec<String> = curve
        .iter()
        .map(|(a, s)| format!("{a:e}: {s:.3}"))
        .collect();
    format!(
        "α = {alpha_relative:e} chosen by validation ({})",
        tried.join(", ")
    )
}

/// How a filter's n came: "n = 6 chosen by validation (2: 0.61, 4: 0.55,
/// 6: 0.54, 10: 0.55)", or "n = 10 as set".
pub fn history_choice(history: usize, curve: &[(usize, f64)]) -> String {
    if curve.is_empty() {
        return format!("n = {history} as set");
    }
    let tried: Vec<String> = curve.iter().map(|(n, s)| format!("{n}: {s:.3}")).collect();
    format!("n = {history} chosen by validation ({})", tried.join(", "))
}

/// The laws in words: "integrator g = 0.5 | predictor g = 0.6, m = 1
/// chosen by replay …", "… m = 0.4 as set (loop.gain, predictor.mix)".
pub fn law(l: &crate::control::LawStatus) -> String {
    let predictor = match (&l.chosen, l.choose) {
        (Some(c), true) => c.to_string(),
        (None, true) => format!(
            "g = {}, m = {} until a filter's build chooses (predictor.choose_law)",
            l.predictor_gain, l.predictor_mix
        ),
        (_, false) => format!(
            "g = {}, m = {} as set (loop.gain, predictor.mix)",
            l.predictor_gain, l.predictor_mix
        ),
    };
    format!(
        "integrator g = {} | predictor {predictor}",
        l.integrator_gain
    )
}

/// When the worker's window is full: " | first filter in ≈ 18 min" while
/// no filter is in service, " | window full in ≈ 40 s" after.
pub fn window_due(seconds: Option<f64>, first: bool) -> String {
    let Some(s) = seconds else {
        return String::new();
    };
    let what = if first {
        "first filter in"
    } else {
        "window full in"
    };
    if s >= 120.0 {
        format!(" | {what} ≈ {:.0} min", s / 60.0)
    } else {
        format!(" | {what} ≈ {s:.0} s")
    }
}

/// What of the residual is measurement noise: "; of which ≈ N nm is WFS
/// noise: M nm left to gain" (the residual and the noise add in quadrature).
pub fn noise_phrase(w: &crate::control::LoopWindow) -> String {
    match w.noise_nm {
        Some(n) if w.residual_median_nm.is_finite() => format!(
            "; of which ≈ {n:.1} nm is WFS noise: {:.1} nm left to gain",
            crate::stat::above_noise(w.residual_median_nm, n)
        ),
        _ => String::new(),
    }
}

/// `pwfcctl status`: a table a person reads at a glance.
pub fn table(s: &Status) -> String {
    let mut t = String::new();
    let mut row = |k: &str, v: String| t.push_str(&format!("{k:<16} {v}\n"));
    row(
        "prefix",
        format!("{} (pwfcd {}, up {:.0} s)", s.prefix, s.version, s.uptime_s),
    );
    let mode = if s.mode_requested == s.mode_running {
        mode_name(s.mode_running).to_string()
    } else {
        format!(
            "{} (requested {}{})",
            mode_name(s.mode_running),
            mode_name(s.mode_requested),
            s.mode_reason
                .as_ref()
                .map_or(String::new(), |r| format!(": {r}"))
        )
    };
    row("mode", mode);
    row("loop", loop_state(s));
    row("law", law(&s.law));
    row(
        "frame rate",
        if s.lock_step {
            format!(
                "{:.1} Hz in lock-step with the hardware (frame {}): the loop waits for each frame; deadlines and stale frames are not counted",
                s.window.frame_rate_hz, s.window.frame
            )
        } else {
            format!(
                "{:.1} Hz of {} (frame {})",
                s.window.frame_rate_hz, s.nominal_rate_hz, s.window.frame
            )
        },
    );
    row(
        "residual",
        format!(
            "{:.1} nm median, {:.1} nm std (last {:.1} s){}",
            s.window.residual_median_nm,
            s.window.residual_std_nm,
            s.window.window_s,
            noise_phrase(&s.window)
        ),
    );
    row(
        "true residual",
        format!(
            "{} nm, Strehl(K) {}",
            opt(s.window.true_residual_median_nm, 1),
            opt(s.window.strehl_k_median, 3)
        ),
    );
    row("compute µs", percentiles(&s.window.compute_us));
    row("wake-up µs", percentiles(&s.window.wake_up_us));
    row(
        "counters",
        format!(
            "misses {} | lost frames {} ({} skipped after stalls) | overtaken {} | late commands {} | telemetry dropped {} | one-matrix commands {}",
            s.deadline_misses,
            s.frames_lost,
            s.frames_skipped,
            s.frames_overtaken,
            s.late_commands,
            s.telemetry_dropped,
            s.one_matrix_frames
        ),
    );
    row(
        "faults",
        format!(
            "{} dark subapertures | {} saturated pixels ({} frames with any) | {} clipped actuators | {} repeated frames | {} bad timestamps",
            s.window.dark_subapertures,
            s.saturated_pixels,
            s.frames_saturated,
            s.window.clipped_actuators,
            s.frames_repeated,
            s.timestamp_faults
        ),
    );
    if let Some(c) = &s.camera {
        row(
            "camera",
            format!(
                "{} frames | {} made late after its thread stalled, delivered in bursts | {} lost to its stalls | mirror flattened {} times for want of commands",
                c.frames, c.frames_burst, c.frames_lost, c.mirror_flattened_idle
            ),
        );
    }
    row(
        "filter",
        match &s.filter {
            Some(f) => format!(
                "{} ({:.0} s old, built in {:.1} s, score {:.3}, {}, l = {}, {}{}{}{})",
                f.id,
                f.age_s,
                f.build_seconds,
                f.score,
                history_choice(f.history, &f.history_curve),
                f.training_frames,
                alpha_choice(f.alpha_relative, &f.alpha_curve),
                if f.training_segments > 1 {
                    format!(" samples from {} gap-free segments", f.training_segments)
                } else {
                    String::new()
                },
                f.trained_for_mix
                    .map_or(String::new(), |m| format!(", trained for m = {m}")),
                if f.fits {
                    ""
                } else {
                    "; does not fit the law in force"
                }
            ),
            None => "none yet".into(),
        },
    );
    let w = &s.worker;
    row(
        "worker",
        format!(
            "{} of {} POL frames{} | builds {} rejected {}{}{}",
            w.frames_held,
            w.frames_needed,
            if w.pol_gaps > 0 {
                format!(
                    " ({} gaps so far, {} frames since the last)",
                    w.pol_gaps, w.frames_contiguous
                )
            } else {
                String::new()
            },
            w.builds,
            w.rejected,
            window_due(w.window_full_in_s, s.filter.is_none())
                + if w.frozen { " | frozen" } else { "" },
            if w.building { " | building" } else { "" }
        ),
    );
    if w.trainer != "local" && !w.trainer.is_empty() {
        row("trainer", trainer_line(w));
    }
    if let Some(l) = &s.link {
        row("link", link_line(l));
        for p in &l.peers {
            row("  peer", peer_line(p));
        }
    }
    row("supervisor", supervisor_line(s.supervisor.as_ref()));
    for (k, v) in &s.settings {
        row(k, v.to_string());
    }
    t
}

/// Who trains, when not only the local worker: the remote trainer's last
/// accepted filter and whether the worker stands in.
pub fn trainer_line(w: &crate::control::WorkerStatus) -> String {
    format!(
        "{} | remote filters accepted {} refused {} | last accepted {}{}",
        w.trainer,
        w.remote_accepted,
        w.remote_refused,
        w.remote_filter_age_s
            .map_or("never".into(), |a| format!("{a:.0} s ago")),
        if w.local_fallback {
            " | the remote trainer is silent: the local worker builds"
        } else {
            ""
        }
    )
}

/// The link to other hosts in one line (`pwfcd link serve`'s report).
pub fn link_line(l: &crate::link::LinkStatus) -> String {
    let forwarded: u64 = l.services.iter().map(|s| s.forwarded).sum();
    let missed: u64 = l.services.iter().map(|s| s.missed).sum();
    let rate: f64 = l.services.iter().map(|s| s.mbytes_per_s).sum();
    let mut line = format!(
        "{} on {} | {} peers ({} lost so far) | {} samples forwarded, {} missed | {:.2} MB/s",
        if l.tls {
            if l.mtls {
                "mutual TLS"
            } else {
                "TLS"
            }
        } else {
            "plain TCP"
        },
        l.listen.join(", "),
        l.peers.len(),
        l.peers_lost,
        forwarded,
        missed,
        rate
    );
    if let Some(f) = &l.last_filter {
        line += &format!(
            " | last remote filter {} from {}: {}",
            f.offered_id,
            f.from,
            if f.accepted { "accepted" } else { "refused" }
        );
    }
    if l.report_age_s > 3.0 * crate::link::ANNOUNCE_INTERVAL_S.max(1.0) {
        line += &format!(
            " | no report for {:.0} s: is pwfcd link serve running?",
            l.report_age_s
        );
    }
    line
}

/// A far side as it reported to the link.
pub fn peer_line(p: &crate::link::PeerReport) -> String {
    let received: u64 = p.services.iter().map(|s| s.received).sum();
    let lost: u64 = p.services.iter().map(|s| s.lost).sum();
    let worst =
        p.services
            .iter()
            .map(|s| s.latency_us)
            .fold(crate::link::LatencyUs::default(), |a, b| {
                crate::link::LatencyUs {
                    p50: a.p50.max(b.p50),
                    p99: a.p99.max(b.p99),
                    max: a.max.max(b.max),
                }
            });
    format!(
        "{} {} on {}{} | {} received, {} lost | latency p50 {:.0} µs p99 {:.0} µs{}",
        p.role,
        p.zid,
        p.host,
        if p.local_prefix.is_empty() {
            String::new()
        } else {
            format!(" as {}", p.local_prefix)
        },
        received,
        lost,
        worst.p50,
        worst.p99,
        p.last_offer
            .map_or(String::new(), |(id, _)| format!(" | offered filter {id}"))
    )
}

/// The loop-health supervisor in one line.
pub fn supervisor_line(v: Option<&SupervisorStatus>) -> String {
    let Some(v) = v else {
        return "off (supervisor.enabled = false): nothing reverts a predictor that degrades the loop".into();
    };
    let now = match (v.vetoed_filter, v.residual_ratio) {
        (Some(id), _) => format!("filter {id} out of service"),
        (None, _) if !v.settled => "shadow integrator settling".into(),
        (None, Some(r)) => format!(
            "watching: residual {r:.2}×, commands {:.2}× the shadow integrator's over {} of {} frames",
            v.command_ratio.unwrap_or(f64::NAN),
            v.window_fill,
            v.window_frames
        ),
        (None, None) => "watching (no predictor frames yet)".into(),
    };
    format!(
        "{now} | {} predictor frames skipped after missed deadlines | reverts {}{}",
        v.frames_skipped,
        v.reverts,
        v.last_revert
            .as_ref()
            .map_or(String::new(), |r| format!(" | last: {r}"))
    )
}

/// `pwfcctl watch`: the screen it redraws in place, like top; `clock` is
/// the time to show in its title.
pub fn watch_screen(s: &Status, clock: &str) -> String {
    let f = s.filter.as_ref();
    let mut t = format!("pwfcd {} — {clock} (Ctrl-C quits)\n\n", s.prefix);
    t += &format!(
        "  mode {:<11} m = {:<5} loop {}\n",
        s.mode_running.map_or("-", |m| m.name()),
        s.settings
            .get("predictor.mix")
            .map_or("?".into(), |v| v.to_string()),
        if s.rt_stalled() {
            "STALLED"
        } else if s.loop_closed {
            "closed"
        } else {
            "OPEN"
        }
    );
    t += &format!(
        "  residual     {:>7.1} nm (std {:.1}){}\n",
        s.window.residual_median_nm,
        s.window.residual_std_nm,
        noise_phrase(&s.window)
    );
    t += &format!(
        "  true         {:>7} nm   Strehl(K) {}\n",
        opt(s.window.true_residual_median_nm, 1),
        opt(s.window.strehl_k_median, 3)
    );
    t += &if s.lock_step {
        format!(
            "  rate         {:>7.1} Hz, lock-step\n",
            s.window.frame_rate_hz
        )
    } else {
        format!(
            "  rate         {:>7.1} Hz of {}\n",
            s.window.frame_rate_hz, s.nominal_rate_hz
        )
    };
    t += &format!(
        "  compute p99  {:>7.0} µs   wake-up p99 {:.0} µs\n",
        s.window.compute_us.p99, s.window.wake_up_us.p99
    );
    t += &format!(
        "  misses       {:>7}      lost frames {}\n",
        s.deadline_misses, s.frames_lost
    );
    t += &format!(
        "  filter       {:>7}      {}\n",
        f.map_or("none".into(), |f| f.id.to_string()),
        f.map_or(
            format!(
                "{} of {} POL frames",
                s.worker.frames_held, s.worker.frames_needed
            ),
            |f| format!("{:.0} s old, score {:.3}", f.age_s, f.score)
        )
    );
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{FilterStatus, LoopWindow};

    /// A slow system says when its first filter is due (65 000 frames at
    /// 60 Hz is 18 minutes), and nothing once the window is full.
    #[test]
    fn the_worker_row_says_when_the_first_filter_is_due() {
        assert_eq!(
            window_due(Some(65_000.0 / 60.0), true),
            " | first filter in ≈ 18 min"
        );
        assert_eq!(window_due(Some(40.2), false), " | window full in ≈ 40 s");
        assert_eq!(window_due(None, true), "");
    }

    fn status() -> Status {
        let mut settings = serde_json::Map::new();
        settings.insert("predictor.mix".into(), 0.4.into());
        Status {
            prefix: "pwfc".into(),
            mode_requested: Some(ControllerMode::Predictor),
            mode_running: Some(ControllerMode::Integrator),
            mode_reason: Some("the loop is open".into()),
            window: LoopWindow {
                frame: 1234,
                frame_rate_hz: 999.5,
                residual_median_nm: 28.7,
                interval_max_ms: 1.25,
                ..Default::default()
            },
            deadline_misses: 3,
            frames_lost: 2,
            filter: Some(FilterStatus {
                id: 7,
                age_s: 12.0,
                score: 0.5,
                ..Default::default()
            }),
            settings,
            ..Default::default()
        }
    }

    /// Every rendering reads the same figures from the one model.
    #[test]
    fn every_rendering_shows_the_models_figures() {
        let s = status();
        let head = headline(&s);
        assert_eq!(
            head,
            "frame 1234 | 1000 Hz | integrator | residual 28.7 nm | filter 7 | misses 3 | lost 2"
        );
        let log = log_line(&s);
        for part in [
            "frame 1234 |",
            "integrator m=0.40",
            "residual 28.7 nm",
            "interval max 1.25 ms",
            "misses 3 | lost frames 2",
            "filter 7 (12 s old",
            "true n/a nm",
            "residual 28.7 nm (noise n/a nm)",
        ] {
            assert!(log.contains(part), "{part:?} not in {log}");
        }
        let t = table(&s);
        assert!(
            t.contains("integrator (requested predictor: the loop is open)"),
            "{t}"
        );
        assert!(t.contains("predictor.mix    0.4"), "{t}");
        let w = watch_screen(&s, "12:00:00 UTC");
        assert!(
            w.contains("filter             7      12 s old, score 0.500"),
            "{w}"
        );
        let noisy = Status {
            window: LoopWindow {
                noise_nm: Some(12.0),
                ..status().window
            },
            ..status()
        };
        // 28.7² − 12² = 26.1²: the residual and the noise add in quadrature.
        assert!(
            table(&noisy).contains("of which ≈ 12.0 nm is WFS noise: 26.1 nm left to gain"),
            "{}",
            table(&noisy)
        );
        assert!(log_line(&noisy).contains("residual 28.7 nm (noise 12.0 nm)"));
        let none = Status {
            filter: None,
            ..status()
        };
        assert!(log_line(&none).contains("no filter yet (0 of 0 POL frames)"));
    }

    /// A hung real-time thread reads as stalled everywhere, never as a
    /// closed loop at 0 Hz; a window without frames (NaN residuals, which
    /// JSON carries as null) still reads back and renders.
    #[test]
    fn a_stalled_loop_says_so_and_a_window_without_frames_renders() {
        let quiet = Status {
            loop_closed: true,
            window: LoopWindow {
                frame_rate_hz: 0.0,
                window_s: 1.0,
                residual_median_nm: f64::NAN,
                residual_std_nm: f64::NAN,
                ..Default::default()
            },
            ..status()
        };
        let back: Status = serde_json::from_str(&serde_json::to_string(&quiet).unwrap())
            .expect("null reads as NaN");
        assert!(back.window.residual_median_nm.is_nan());
        assert_eq!(
            loop_state(&back),
            "closed, but no frames from the camera in the last 1.0 s"
        );
        let stalled = Status {
            rt_silent_s: 3.25,
            ..back
        };
        assert!(stalled.rt_stalled());
        assert!(
            loop_state(&stalled).starts_with("STALLED: the real-time thread has not run for 3.2 s")
        );
        assert!(
            headline(&stalled).starts_with("STALLED 3.2 s | frame 0 | 0 Hz"),
            "{}",
            headline(&stalled)
        );
        assert!(
            table(&stalled).contains("loop             STALLED"),
            "{}",
            table(&stalled)
        );
        assert!(watch_screen(&stalled, "now").contains("loop STALLED"));
        // 20 ms between turns, the longest wait for a frame, is not a stall.
        assert!(!Status {
            rt_silent_s: 0.02,
            ..status()
        }
        .rt_stalled());
        assert_eq!(loop_state(&status()), "open (mirrors flat)");
        let closed = Status {
            loop_closed: true,
            ..status()
        };
        assert_eq!(loop_state(&closed), "closed");
    }
}
