//! The service end to end, as separate processes on iceoryx2 shared memory:
//! pwfcd on the embedded (or external) simulator, recorders subscribing to
//! the TRS, subscribers killed with SIGKILL, a second daemon on the same
//! prefix, a crashed daemon's leftovers.
//!
//! The filter worker trains on short windows here (l = 3000) so that five
//! rebuilds fit in a test. Filters that short do not beat the pure delay on
//! this atmosphere (see docs/operations.md, "The filter worker"), so these tests accept
//! filters up to 3× the delay's error (predictor.max_validation_score = 3)
//! and mix them in at m = 0.3: they exercise the machinery, not the optics.

use protocol::monotonic_ns;
use pwfc_e2e_tests::rows::{read, MetricsRow, PolRow};
use pwfc_e2e_tests::{unique_prefix, Process, SHORT_TRAINING};
use std::path::Path;
use std::sync::Mutex;
use std::time::Duration;

/// One daemon at a time: two would share the 2 CPUs of the test machine.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn settings(prefix: &str) -> Vec<String> {
    [
        format!("service.prefix={prefix}"),
        // This VM stalls threads for up to half a second at times: let the
        // pipeline and the recorders catch up rather than lose frames (the
        // camera's buffer then holds 0.5 s, 60 MB of shared memory; the TRS's
        // 3 s per subscriber).
        "service.camera_buffer_frames=512".into(),
        // Every lost frame fails these tests: step the whole backlog after a
        // VM stall instead of skipping frames older than 8 periods (the
        // default, which the fault test in control.rs keeps).
        "realtime.stale_after_frames=500".into(),
        // And the simulated camera's ring holds as many, so that a stall of its
        // thread delivers its frames late instead of losing them.
        "sim.grabber_ring_frames=500".into(),
        "service.subscriber_buffer_frames=3000".into(),
        // Refused without privileges: then a warning, and the test still runs.
        "realtime.sched_fifo_priority=20".into(),
        "realtime.status_interval_s=1".into(),
        "predictor.rebuild_interval_s=1.5".into(),
    ]
    .into_iter()
    .chain(SHORT_TRAINING.iter().map(|s| s.to_string()))
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

fn args(prefix: &str, tail: &[&str]) -> Vec<String> {
    let mut a = settings(prefix);
    a.extend(tail.iter().map(|s| s.to_string()));
    a
}

fn assert_contiguous(counters: &[u64], what: &str) {
    for w in counters.windows(2) {
        assert_eq!(w[1], w[0] + 1, "{what}: frame {} follows {}", w[1], w[0]);
    }
}

fn record(prefix: &str, out: &Path, tail: &[&str]) -> Process {
    let mut a = args(
        prefix,
        &["record", "--format", "npy", "--out", out.to_str().unwrap()],
    );
    a.extend(tail.iter().map(|s| s.to_string()));
    Process::start(&a)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[test]
fn pol_frames_arrive_contiguous_through_five_filter_rebuilds() {
    let _one = serial();
    let prefix = unique_prefix("rebuilds");
    let dir = tempfile::tempdir().unwrap();
    let daemon = Process::start(&args(&prefix, &["run"]));
    // The recorder waits for the services and asks for their recent history,
    // so it sees the integrator before the first filter arrives.
    let recorder = record(
        &prefix,
        dir.path(),
        &[
            "--service",
            "pol",
            "--service",
            "metrics",
            "--frames",
            "14000",
        ],
    );
    let (code, rec_log) = recorder.wait(Duration::from_secs(120));
    assert_eq!(code, Some(0), "recorder failed:\n{rec_log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");

    let pol: Vec<PolRow> = read(&dir.path().join("pol.npy"));
    let metrics: Vec<MetricsRow> = read(&dir.path().join("metrics.npy"));
    assert_eq!(pol.len(), 14000);
    assert_contiguous(
        &pol.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "POL",
    );
    assert_contiguous(
        &metrics.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "metrics",
    );
    assert!(pol
        .iter()
        .all(|r| r.values_nm.iter().all(|v| v.is_finite())));

    // The integrator first, then the predictor for good: one change of mode.
    let modes: Vec<u32> = pol.iter().map(|r| r.mode).collect();
    assert_eq!(
        modes[0], 0,
        "the recording should start with the integrator"
    );
    assert_eq!(
        *modes.last().unwrap(),
        1,
        "the predictor never took over:\n{log}"
    );
    let mode_changes = modes.windows(2).filter(|w| w[0] != w[1]).count();
    assert_eq!(mode_changes, 1);
    for r in &pol {
        assert_eq!(r.mode == 1, r.filter_id != 0);
        if r.mode == 1 {
            assert!((r.mix - 0.3).abs() < 1e-6);
        }
    }

    // Five rebuilds or more, each filter in service in one block, ids rising.
    let mut ids: Vec<u64> = Vec::new();
    let mut swaps: Vec<usize> = Vec::new();
    for (i, r) in pol.iter().enumerate() {
        if r.filter_id != 0 && ids.last() != Some(&r.filter_id) {
            assert!(
                ids.iter().all(|&p| p < r.filter_id),
                "filter ids out of order"
            );
            ids.push(r.filter_id);
            swaps.push(i);
        }
    }
    assert!(
        ids.len() >= 6,
        "{} filters in service (the first and {} rebuilds) in the recording; want 1 + 5:\n{log}",
        ids.len(),
        ids.len().saturating_sub(1)
    );
    // Every filter the worker validated within that range reached the POL.
    for line in log.lines().filter(|l| l.contains("new filter validated")) {
        let id: u64 = line
            .split("id=")
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.trim_matches(|c: char| !c.is_ascii_digit()).parse().ok())
            .expect("an id in the worker's line");
        if id > ids[0] && id < *ids.last().unwrap() {
            assert!(
                ids.contains(&id),
                "filter {id} was validated but never used"
            );
        }
    }

    // A swap costs the frame nothing: no frame lost, swap frames' compute
    // latency like any other frame's (medians: a 2-CPU VM has outliers).
    assert!(metrics.iter().all(|m| m.frames_lost_before == 0));
    let all = median(
        metrics
            .iter()
            .map(|m| m.compute_latency_ns as f64)
            .collect(),
    );
    let at_swaps = median(
        swaps
            .iter()
            .map(|&i| metrics[i].compute_latency_ns as f64)
            .collect(),
    );
    let misses_at_swaps = swaps
        .iter()
        .filter(|&&i| metrics[i].deadline_missed != 0)
        .count();
    assert!(
        at_swaps <= 3.0 * all + 200_000.0,
        "median compute latency at swaps {at_swaps} ns vs {all} ns overall"
    );
    // Swap frames miss their deadline no more often than this run's frames
    // do (the VM's own misses vary ±2× from day to day: 8eee48c failed a
    // fixed "at most 1 of 10" half the time on 2026-12-17). The bound is the
    // binomial mean plus three standard deviations, plus one: every swap
    // frame late still fails it.
    let p = metrics.iter().filter(|m| m.deadline_missed != 0).count() as f64 / metrics.len() as f64;
    let n = swaps.len() as f64;
    let bound = n * p + 3.0 * (n * p * (1.0 - p)).sqrt() + 1.0;
    assert!(
        (misses_at_swaps as f64) <= bound,
        "{misses_at_swaps} of {} swap frames missed the deadline; {:.1}% of all frames did (bound {bound:.1})",
        swaps.len(),
        100.0 * p
    );
    println!(
        "{} filters, compute latency median {:.0} µs overall, {:.0} µs at swaps, {misses_at_swaps} of {} swap frames late ({:.1}% of all frames; bound {bound:.1})",
        ids.len(),
        all / 1e3,
        at_swaps / 1e3,
        swaps.len(),
        100.0 * p
    );
}

#[test]
fn a_subscriber_killed_with_sigkill_does_not_slow_the_pipeline() {
    let _one = serial();
    let prefix = unique_prefix("sigkill");
    let dir = tempfile::tempdir().unwrap();
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    // A watches the whole time; B is killed mid-run; C connects afterwards.
    let watch_dir = dir.path().join("watch");
    let mut watcher = record(
        &prefix,
        &watch_dir,
        &["--service", "metrics", "--no-history", "--seconds", "9"],
    );
    watcher.wait_for_log("recording", Duration::from_secs(30));
    let victim_dir = dir.path().join("victim");
    let mut victim = record(
        &prefix,
        &victim_dir,
        &[
            "--service",
            "pol",
            "--service",
            "slopes",
            "--service",
            "residual",
            "--seconds",
            "100",
        ],
    );
    victim.wait_for_log("recording", Duration::from_secs(30));
    std::thread::sleep(Duration::from_secs(3));
    let killed_at = monotonic_ns();
    victim.signal(libc::SIGKILL);
    let _ = victim.wait(Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(1500));
    let late = record(
        &prefix,
        &dir.path().join("late"),
        &["--service", "pol", "--frames", "2000"],
    );
    let (code, late_log) = late.wait(Duration::from_secs(60));
    assert_eq!(
        code,
        Some(0),
        "a new subscriber could not record:\n{late_log}"
    );
    let (code, watch_log) = watcher.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{watch_log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("cleaned up after subscribers that died"),
        "the daemon never freed the killed subscriber's port:\n{log}"
    );

    let late_pol: Vec<PolRow> = read(&dir.path().join("late/pol.npy"));
    assert_eq!(late_pol.len(), 2000);
    assert_contiguous(
        &late_pol.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "late POL",
    );
    let watched: Vec<MetricsRow> = read(&watch_dir.join("metrics.npy"));
    assert_contiguous(
        &watched.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "watched metrics",
    );
    // 2.5 s either side of the kill: the camera's frame rate (set by the
    // simulator and this VM, printed) and how far the pipeline lags behind
    // the camera (its wake-up delay: camera published → RT thread has the
    // frame). A pipeline slowed by the dead port would fall behind: the lag
    // would grow and frames would be lost.
    let window = |from: u64, to: u64| -> (f64, f64) {
        let rows: Vec<&MetricsRow> = watched
            .iter()
            .filter(|m| m.timestamp_ns >= from && m.timestamp_ns < to)
            .collect();
        let span = (rows[rows.len() - 1].timestamp_ns - rows[0].timestamp_ns) as f64 * 1e-9;
        let mut lag: Vec<u64> = rows.iter().map(|m| m.wake_delay_ns).collect();
        lag.sort_unstable();
        (
            (rows.len() - 1) as f64 / span,
            lag[lag.len() / 2] as f64 * 1e-3,
        )
    };
    let w = 2_500_000_000;
    let (rate_before, lag_before) = window(killed_at - w, killed_at);
    let (rate_after, lag_after) = window(killed_at, killed_at + w);
    println!(
        "camera {rate_before:.1} Hz before the SIGKILL, {rate_after:.1} Hz after; pipeline lag (median wake-up) {lag_before:.0} µs before, {lag_after:.0} µs after"
    );
    assert!(
        lag_after < (3.0 * lag_before).max(1000.0),
        "the pipeline fell behind after the SIGKILL: median lag {lag_before:.0} µs before, {lag_after:.0} µs after"
    );
    assert!(watched.iter().all(|m| m.frames_lost_before == 0));
}

#[test]
fn the_simulated_hardware_runs_as_its_own_process() {
    external_hardware_closes_the_loop("external", &[], Ending::Stopped);
}

/// The same at another geometry (16 × 16 lenslets, 197 actuators): the
/// camera announces it on PREFIX/hardware/geometry, the daemon calibrates
/// through shared memory and commands the DM with slices of its width.
#[test]
fn the_simulated_hardware_runs_as_its_own_process_at_another_geometry() {
    external_hardware_closes_the_loop(
        "external-geometry",
        &[
            "--set",
            "sim.geometry.subapertures=16",
            "--set",
            "sim.geometry.pitch_m=0.684375",
            "--set",
            "sim.geometry.actuator_radius_pitches=8",
        ],
        Ending::Killed,
    );
}

/// How the daemon ends in [`external_hardware_closes_the_loop`].
enum Ending {
    /// SIGTERM: its real-time thread sends a flat command as it stops.
    Stopped,
    /// SIGKILL: the hardware flattens the mirror when the commands stop.
    Killed,
}

/// `pwfcd hardware` and a daemon with `service.hardware = "external"`,
/// both with `geometry` (--set pairs), closing the loop; the daemon then
/// ends as `ending` says, and the mirror is left flat either way.
fn external_hardware_closes_the_loop(name: &str, geometry: &[&str], ending: Ending) {
    let _one = serial();
    let prefix = unique_prefix(name);
    let dir = tempfile::tempdir().unwrap();
    let mut hardware = Process::start(&args(&prefix, &[geometry, &["hardware"]].concat()));
    hardware.wait_for_log("publishing", Duration::from_secs(30));
    let mut daemon = Process::start(&args(
        &prefix,
        &[geometry, &["--set", "service.hardware=external", "run"]].concat(),
    ));
    daemon.wait_for_log("external camera and DM found", Duration::from_secs(60));
    let recorder = record(
        &prefix,
        dir.path(),
        &["--service", "metrics", "--no-history", "--frames", "3000"],
    );
    let (code, rec_log) = recorder.wait(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{rec_log}");
    match ending {
        Ending::Stopped => {
            let (code, log) = daemon.stop();
            assert_eq!(code, Some(0), "{log}");
            assert!(
                log.contains("the real-time loop stopped: mirrors flattened"),
                "{log}"
            );
        }
        Ending::Killed => {
            daemon.signal(libc::SIGKILL);
            let _ = daemon.wait(Duration::from_secs(10));
            hardware.wait_for_log("the mirror is flattened", Duration::from_secs(5));
        }
    }
    let (code, hw_log) = hardware.stop();
    assert_eq!(code, Some(0), "{hw_log}");
    let stopped = hw_log
        .lines()
        .find(|l| l.contains("hardware stopped"))
        .unwrap_or_else(|| panic!("{hw_log}"));
    assert!(stopped.contains("mirror=\"flat\""), "{stopped}");
    let by_silence = match ending {
        Ending::Stopped => "flattened_after_silence=0",
        Ending::Killed => "flattened_after_silence=1",
    };
    assert!(stopped.contains(by_silence), "{stopped}");

    let m: Vec<MetricsRow> = read(&dir.path().join("metrics.npy"));
    assert_eq!(m.len(), 3000);
    assert_contiguous(
        &m.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "metrics",
    );
    assert!(
        m.iter().all(|r| r.has_truth == 1),
        "the simulator's truth did not cross"
    );
    // Calibrated through shared memory, the loop closes as it does embedded
    // (about 125 nm true, 42 nm measured; open loop is about 600 nm).
    let truth = median(
        m.iter()
            .map(|r| r.true_residual_rms_no_tt_nm as f64)
            .collect(),
    );
    let open = median(m.iter().map(|r| r.open_loop_rms_no_tt_nm as f64).collect());
    let measured = median(m.iter().map(|r| r.residual_rms_nm as f64).collect());
    println!(
        "external hardware ({name}): true {truth:.1} nm, open loop {open:.1} nm, measured {measured:.1} nm"
    );
    assert!(
        truth < 0.4 * open,
        "the loop did not close: {truth} nm vs {open} nm open"
    );
    assert!(measured > 10.0 && measured < 100.0, "{measured}");
}

/// Hardware that obeys the light-source request but never echoes its
/// sequence (`PWFC_TEST_FAULT=no-echo@0`): calibration stops within the
/// handshake's timeout with a message that names the field and the fix,
/// however many frames keep arriving; and a daemon told to stop while it
/// waits for the hardware stops.
#[test]
fn hardware_that_never_answers_the_handshake_is_named_and_sigterm_stops_the_wait() {
    let _one = serial();
    let prefix = unique_prefix("no-echo");
    let mut hardware = Process::start_with_env(
        &args(&prefix, &["hardware"]),
        &[("PWFC_TEST_FAULT", "no-echo@0")],
    );
    hardware.wait_for_log("publishing", Duration::from_secs(30));
    let t0 = std::time::Instant::now();
    let daemon = Process::start(&args(
        &prefix,
        &["--set", "service.hardware=external", "run"],
    ));
    let (code, log) = daemon.wait(Duration::from_secs(60));
    let took = t0.elapsed();
    assert_ne!(code, Some(0), "{log}");
    assert!(
        log.contains("did not answer the light-source request")
            && log.contains("control_sequence")
            && log.contains("must copy its `sequence`"),
        "{log}"
    );
    assert!(
        took < Duration::from_secs(30),
        "it took {took:?} to give up"
    );
    // SIGTERM while the daemon waits for frames that answer: it stops at once.
    let mut daemon = Process::start(&args(
        &prefix,
        &["--set", "service.hardware=external", "run"],
    ));
    daemon.wait_for_log("external camera and DM found", Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(500));
    let t1 = std::time::Instant::now();
    let (code, log) = daemon.stop();
    assert!(
        t1.elapsed() < Duration::from_secs(5),
        "{:?}\n{log}",
        t1.elapsed()
    );
    assert_eq!(
        code,
        Some(0),
        "a stop during calibration is a clean stop: {log}"
    );
    let (code, hw_log) = hardware.stop();
    assert_eq!(code, Some(0), "{hw_log}");
}

#[test]
fn one_daemon_per_prefix_and_a_crashed_daemon_is_cleaned_up() {
    let _one = serial();
    let prefix = unique_prefix("single");
    let dir = tempfile::tempdir().unwrap();
    let mut first = Process::start(&args(&prefix, &["run"]));
    first.wait_for_log("loop closed", Duration::from_secs(60));
    let second = Process::start(&args(&prefix, &["run"]));
    let (code, second_log) = second.wait(Duration::from_secs(30));
    assert_eq!(code, Some(1), "{second_log}");
    assert!(
        second_log.contains(&format!("another pwfcd (pid {}) is running", first.pid())),
        "{second_log}"
    );
    // The first is untouched: a subscriber still gets its frames, and as a
    // late joiner it gets the recent history first (1 000 frames ≈ 1 s).
    std::thread::sleep(Duration::from_secs(2));
    let joined_at = monotonic_ns();
    let r = record(
        &prefix,
        &dir.path().join("a"),
        &["--service", "pol", "--frames", "1500"],
    );
    let (code, rlog) = r.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{rlog}");
    let history: Vec<PolRow> = read(&dir.path().join("a/pol.npy"));
    assert_contiguous(
        &history.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "history + live POL",
    );
    let before = history
        .iter()
        .filter(|r| r.timestamp_ns < joined_at)
        .count();
    println!("late joiner: {before} frames from before it started");
    assert!(
        before >= 500,
        "only {before} frames of history for a late subscriber"
    );

    // Crash the first; the next one cleans up after it and starts.
    first.signal(libc::SIGKILL);
    let _ = first.wait(Duration::from_secs(10));
    let mut third = Process::start(&args(&prefix, &["run"]));
    third.wait_for_log("loop closed", Duration::from_secs(60));
    let r = record(
        &prefix,
        &dir.path().join("b"),
        &["--service", "pol", "--no-history", "--frames", "500"],
    );
    let (code, rlog) = r.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{rlog}");
    let (code, log) = third.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("removed the shared memory a crashed process left behind"),
        "{log}"
    );
    let pol: Vec<PolRow> = read(&dir.path().join("b/pol.npy"));
    assert_eq!(pol.len(), 500);
}

#[test]
fn sigusr1_asks_the_filter_worker_for_a_rebuild() {
    let _one = serial();
    let prefix = unique_prefix("usr1");
    // No timed rebuilds: the first filter, then only on request.
    let a = args(&prefix, &["--set", "predictor.rebuild_interval_s=0", "run"]);
    let mut daemon = Process::start(&a);
    daemon.wait_for_log("new filter validated", Duration::from_secs(90));
    std::thread::sleep(Duration::from_secs(3));
    let before = daemon.log_so_far().matches("new filter validated").count();
    assert_eq!(
        before,
        1,
        "rebuilt without being asked:\n{}",
        daemon.log_so_far()
    );
    daemon.signal(libc::SIGUSR1);
    let t0 = std::time::Instant::now();
    while daemon.log_so_far().matches("new filter validated").count() < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no rebuild after SIGUSR1:\n{}",
            daemon.log_so_far()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("SIGUSR1: the filter worker rebuilds now"));
}

/// Each service has one publisher: a second camera (`pwfcd hardware` on
/// the live prefix) is refused before it sends a frame, and the loop runs on
/// as if nothing happened.
#[test]
fn a_second_camera_on_a_live_prefix_is_refused_and_the_loop_never_sees_it() {
    let _one = serial();
    let prefix = unique_prefix("rogue");
    let dir = tempfile::tempdir().unwrap();
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    let mut watcher = record(
        &prefix,
        dir.path(),
        &["--service", "metrics", "--no-history", "--seconds", "6"],
    );
    watcher.wait_for_log("recording", Duration::from_secs(30));
    std::thread::sleep(Duration::from_secs(1));
    // The loop has converged long before the rogue camera starts; on a
    // loaded machine the recording may begin while it still converges.
    let rogue_start_ns = protocol::monotonic_ns();
    let rogue = Process::start(&args(&prefix, &["hardware"]));
    let (code, rogue_log) = rogue.wait(Duration::from_secs(30));
    assert_ne!(code, Some(0), "a second camera was accepted:\n{rogue_log}");
    assert!(
        rogue_log.contains("refused") && rogue_log.contains("already has its publisher"),
        "the refusal does not say why:\n{rogue_log}"
    );
    let (code, wlog) = watcher.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{wlog}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    let m: Vec<MetricsRow> = read(&dir.path().join("metrics.npy"));
    assert!(m.len() > 3000, "{} frames", m.len());
    assert_contiguous(
        &m.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        "metrics",
    );
    assert!(m.iter().all(|r| r.frames_lost_before == 0));
    // One camera's atmosphere: from the rogue's start on, the true residual
    // stays where the loop holds it.
    let after: Vec<&MetricsRow> = m
        .iter()
        .filter(|r| r.has_truth != 0 && r.timestamp_ns >= rogue_start_ns)
        .collect();
    assert!(
        after.len() > 1000,
        "{} frames after the rogue started",
        after.len()
    );
    let worst = after
        .iter()
        .map(|r| r.true_residual_rms_nm)
        .fold(0.0f32, f32::max);
    assert!(
        worst > 0.0 && worst < 1000.0,
        "true residual up to {worst} nm after the rogue camera started\n{log}"
    );
}

/// pwfc sets iceoryx2's root itself: a config/iceoryx2.toml in the current
/// directory changes nothing, and a root others could write to is refused.
#[test]
fn the_iceoryx2_root_is_pwfcs_own_and_a_shared_one_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    // A directory with an iceoryx2 config that points elsewhere.
    let elsewhere = dir.path().join("elsewhere");
    let cwd = dir.path().join("cwd");
    std::fs::create_dir_all(cwd.join("config")).unwrap();
    std::fs::write(
        cwd.join("config/iceoryx2.toml"),
        format!("[global]\nroot-path = \"{}/\"\n", elsewhere.display()),
    )
    .unwrap();
    let prefix = unique_prefix("root");
    let mut daemon = Process::start_in(&args(&prefix, &["run"]), &cwd);
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    // A recorder started elsewhere finds it at pwfc's root.
    let r = record(
        &prefix,
        &dir.path().join("rec"),
        &["--service", "pol", "--frames", "300"],
    );
    let (code, rlog) = r.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{rlog}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        !elsewhere.exists(),
        "the daemon followed the iceoryx2 config of its working directory"
    );

    // A root every user can write to.
    let shared = dir.path().join("shared");
    std::fs::create_dir(&shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o777)).unwrap();
    let root = format!("service.iceoryx2_root={}/", shared.display());
    let p = Process::start(&args(&prefix, &["--set", &root, "run"]));
    let (code, log) = p.wait(Duration::from_secs(30));
    assert_ne!(code, Some(0), "{log}");
    assert!(log.contains("writable by every user"), "{log}");

    // A root another user owns (only root can make one).
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let theirs = dir.path().join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
        let root = format!("service.iceoryx2_root={}/", theirs.display());
        let p = Process::start(&args(&prefix, &["--set", &root, "run"]));
        let (code, log) = p.wait(Duration::from_secs(30));
        assert_ne!(code, Some(0), "{log}");
        assert!(log.contains("belongs to uid 65534"), "{log}");
    } else {
        println!("not root: the other user's root directory is not tried");
    }
}

/// A crash at any point of start-up never leaves the prefix unusable: 50
/// SIGKILLs at random moments (half of them in the 30 ms after calibration,
/// where the services are created, the rest anywhere up to the loop
/// closing), every start before its kill running (none exits by itself with
/// `HangsInCreation` on a service the last one left half-created), and the
/// start after them closes the loop, serves a recorder and stops cleanly.
/// A small geometry (8 × 8 lenslets, 49 actuators) makes a start 0.4 s.
#[test]
fn sigkills_at_random_points_of_start_up_never_leave_the_prefix_unusable() {
    let _one = serial();
    let prefix = unique_prefix("crash");
    let dir = tempfile::tempdir().unwrap();
    let small = [
        "--set",
        "sim.geometry.subapertures=8",
        "--set",
        "sim.geometry.pitch_m=1.40625",
        "--set",
        "sim.geometry.actuator_radius_pitches=4",
    ];
    let run = args(&prefix, &[&small[..], &["run"]].concat());
    let seed = monotonic_ns() | 1;
    println!("seed {seed}");
    let mut x = seed;
    let mut next = move |below: u64| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x % below
    };
    let (mut after_calibration, mut closed) = (0, 0);
    for i in 0..50 {
        let mut p = Process::start(&run);
        let delay = if i % 2 == 0 {
            p.wait_for_log("calibrated", Duration::from_secs(60));
            after_calibration += 1;
            next(30)
        } else {
            next(800)
        };
        std::thread::sleep(Duration::from_millis(delay));
        if let Some(status) = p.exited() {
            panic!(
                "start {i} exited by itself ({status}) {delay} ms in:\n{}",
                p.log_so_far()
            );
        }
        if p.log_so_far().contains("loop closed") {
            closed += 1;
        }
        p.signal(libc::SIGKILL);
        let _ = p.wait(Duration::from_secs(10));
    }
    println!("50 SIGKILLs: {after_calibration} in the 30 ms after calibration, {closed} after the loop had closed");
    let mut last = Process::start(&run);
    last.wait_for_log("loop closed", Duration::from_secs(60));
    let r = record(
        &prefix,
        &dir.path().join("after"),
        &[
            "--service",
            "pol",
            "--service",
            "metrics",
            "--no-history",
            "--frames",
            "300",
        ],
    );
    let (code, rlog) = r.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{rlog}");
    let (code, log) = last.stop();
    assert_eq!(code, Some(0), "{log}");
    let metrics: Vec<MetricsRow> = read(&dir.path().join("after/metrics.npy"));
    assert_eq!(metrics.len(), 300);
    assert!(dir.path().join("after/pol.npy").exists());
}

/// A camera service another process made before the daemon started, allowing
/// 4 publishers, never feeds the loop: the daemon refuses to start and names
/// the service's file (every pwfc service allows one publisher).
#[test]
fn a_camera_service_made_by_another_program_is_refused() {
    use plumbing::iox;
    use protocol::services::{FrameInfo, ServiceNames};
    use protocol::CameraFrame;
    let _one = serial();
    let prefix = unique_prefix("rogue");
    let names = ServiceNames::new(&prefix);
    iox::init(&config::ServiceConfig::default(), iox::Role::Owner).unwrap();
    let node = iox::node(&format!("rogue-{}", std::process::id())).unwrap();
    let rogue = node
        .service_builder(&iox::service_name(&names.camera_frames()).unwrap())
        .publish_subscribe::<CameraFrame>()
        .user_header::<FrameInfo>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(4096)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_subscribers(2)
        .max_publishers(4)
        .max_nodes(16)
        .create()
        .expect("the rogue service is made first");
    let daemon = Process::start(&args(&prefix, &["run"]));
    let (code, log) = daemon.wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains("allows 4 publishers"), "{log}");
    assert!(log.contains(".service"), "the file is named: {log}");
    drop(rogue);
}
