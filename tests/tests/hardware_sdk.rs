//! The Python hardware SDK (examples/python/pwfc_hardware.py) against the
//! built pwfcd: its structures are the Rust types' byte for byte, and a
//! camera written with it — a frame that is not the OCAM2k's, no tip/tilt
//! mirror, lock-step — is calibrated through and closes the loop, judged by
//! that camera's own truth.

use pwfc_e2e_tests::{pwfcctl_path, pwfcd_path, unique_prefix, Process};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

/// pwfcd on external lock-step hardware on `prefix`, with `extra` --set pairs.
fn external_daemon(prefix: &str, extra: &[&str]) -> Process {
    let mut args = vec![
        format!("service.prefix={prefix}"),
        "service.hardware=external".into(),
        "loop.latency_frames=1".into(),
        "realtime.status_interval_s=1".into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let mut a: Vec<String> = args.into_iter().flat_map(|s| ["--set".into(), s]).collect();
    a.push("run".into());
    Process::start(&a)
}

fn examples() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../examples/python")
}

/// The SDK's ctypes structures agree with `pwfcd hardware --describe
/// --json` field by field; and the check finds a structure that does not
/// (one offset moved), so that its pass means something.
#[test]
fn the_python_structures_are_the_rust_layouts() {
    let out = Command::new("python3")
        .arg(examples().join("pwfc_hardware.py"))
        .arg("--check-layouts")
        .arg(pwfcd_path())
        .output()
        .expect("python3 runs (scripts/test.sh installs what the tests need)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("6 layouts checked") && text.contains("all agree"),
        "{text}"
    );
    // The same check on an interface with one field moved and one size changed.
    let tampered = Command::new("python3")
        .current_dir(examples())
        .args([
            "-c",
            "import sys, pwfc_hardware as h\n\
             i = h.pwfcd_interface(sys.argv[1])\n\
             g = [l for l in i['layouts'] if l['rust'] == 'HardwareGeometry'][0]\n\
             g['fields'][6]['offset'] += 8\n\
             f = [l for l in i['layouts'] if l['rust'] == 'CameraFrame'][0]\n\
             f['size'] += 2\n\
             print('\\n'.join(h.check_layouts(i)))",
        ])
        .arg(pwfcd_path())
        .output()
        .expect("python3 runs");
    let found = String::from_utf8_lossy(&tampered.stdout);
    assert!(
        tampered.status.success(),
        "{}",
        String::from_utf8_lossy(&tampered.stderr)
    );
    assert!(
        found.contains("HardwareGeometry: fields") && found.contains("frame_rate_hz"),
        "{found}"
    );
    assert!(found.contains("CameraFrame: 131096 bytes"), "{found}");
}

/// examples/python/toy_shwfs.py: a 68 × 76 camera, 80 subapertures of 6
/// pixels, 101 actuators and no tip/tilt mirror, in lock-step. pwfc takes
/// the camera's description (the log says it), calibrates through it with
/// the DM taking tip/tilt, and closes the loop: the toy's own true residual
/// (its turbulence includes tip/tilt) falls below a third of open loop.
/// Status says lock-step and counts no deadline misses. The rate is
/// whatever Python manages (≈ 1.5 kHz here on 2026-12-25).
#[test]
fn a_python_camera_of_another_size_without_a_tip_tilt_mirror_closes_the_loop() {
    let prefix = unique_prefix("toy-shwfs");
    let toy = Command::new("python3")
        .arg(examples().join("toy_shwfs.py"))
        .args([
            "--prefix",
            &prefix,
            "--camera-buffer-frames",
            "128",
            "--last",
            "2000",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs");
    let mut daemon = external_daemon(&prefix, &[]);
    daemon.wait_for_log("external camera and DM found", Duration::from_secs(60));
    let log = daemon.log_so_far();
    assert!(
        log.contains("frame=\"68x76\"")
            && log.contains("tip_tilt_mirror=false")
            && log.contains("lock_step=true"),
        "{log}"
    );
    daemon.wait_for_log("loop closed", Duration::from_secs(120));
    // Lock-step: the loop waits for Python; give it a few thousand frames.
    std::thread::sleep(Duration::from_secs(8));
    let status = Command::new(pwfcctl_path())
        .args(["--prefix", &prefix, "status", "--json"])
        .output()
        .expect("pwfcctl runs");
    let s: serde_json::Value = serde_json::from_slice(&status.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&status.stdout)));
    assert_eq!(s["lock_step"], true, "{s}");
    assert_eq!(s["deadline_misses"], 0, "{s}");
    // The toy first (its summary covers frames the loop commanded), then pwfc.
    unsafe { libc::kill(toy.id() as i32, libc::SIGTERM) };
    let out = toy.wait_with_output().expect("the toy ends");
    let (code, log) = daemon.stop();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
    let summary: serde_json::Value = serde_json::from_str(last).unwrap_or_else(|e| {
        panic!(
            "{e}: {stdout}\n{}\n{log}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    println!(
        "toy SHWFS: {summary}; pwfc status: true {} nm, measured {} nm",
        s["true_residual_median_nm"], s["residual_median_nm"]
    );
    assert_eq!(code, Some(0), "{log}");
    let true_nm = summary["true_residual_median_nm"].as_f64().unwrap();
    let open_nm = summary["open_loop_median_nm"].as_f64().unwrap();
    assert!(
        true_nm < open_nm / 3.0,
        "the loop did not close: {true_nm:.1} nm true against {open_nm:.1} nm open\n{log}"
    );
    let frames = summary["frames"].as_f64().unwrap();
    let commanded = summary["commanded"].as_f64().unwrap();
    // Every frame after the darks is answered before the next is exposed.
    assert!(commanded > 0.5 * frames, "{summary}");
}

/// Start the toy SHWFS on `prefix` with `extra` arguments.
fn toy(prefix: &str, extra: &[&str]) -> std::process::Child {
    Command::new("python3")
        .arg(examples().join("toy_shwfs.py"))
        .args(["--prefix", prefix])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 runs")
}

/// `pwfcd hardware-check` on `prefix`: its exit code and its report.
fn hardware_check(prefix: &str) -> (Option<i32>, String) {
    // The toy announces itself within a second or two of starting.
    std::thread::sleep(Duration::from_millis(1500));
    let out = Command::new(pwfcd_path())
        .args([
            "--set",
            &format!("service.prefix={prefix}"),
            "hardware-check",
            "--seconds",
            "2",
        ])
        .output()
        .expect("pwfcd runs");
    (
        out.status.code(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// `pwfcd hardware-check` passes the toy as it is, and finds each rule
/// broken on purpose — no frame event, a clock 10 s off, no handshake
/// echo, version 1's layout, a camera buffer other than the daemon's —
/// naming that rule and its fix, and exits 1.
#[test]
fn the_conformance_check_passes_good_hardware_and_names_each_broken_rule() {
    let cases: [(&str, &[&str], &str, &[&str]); 6] = [
        (
            "good",
            &[],
            "",
            &["all", "rules hold", "frame event", "68 × 76 frame"],
        ),
        (
            "no-event",
            &["--fault", "no-event"],
            "FAIL  frame event",
            &["notify the event service"],
        ),
        (
            "wrong-clock",
            &["--fault", "wrong-clock"],
            "FAIL  clock",
            &["CLOCK_MONOTONIC", "ahead of"],
        ),
        (
            "no-echo",
            &["--fault", "no-echo"],
            "FAIL  light-source handshake",
            &["copy its `sequence`"],
        ),
        (
            "wrong-layout",
            &["--fault", "wrong-layout"],
            "FAIL  geometry layout",
            &["version 2", "another version"],
        ),
        (
            "wrong-buffer",
            &["--camera-buffer-frames", "64"],
            "FAIL  frame service",
            &["service.camera_buffer_frames"],
        ),
    ];
    for (name, extra, failed, says) in cases {
        let prefix = unique_prefix(&format!("check-{name}"));
        let mut hardware = toy(&prefix, extra);
        let (code, report) = hardware_check(&prefix);
        unsafe { libc::kill(hardware.id() as i32, libc::SIGTERM) };
        let _ = hardware.wait();
        println!("{name}:\n{report}");
        if failed.is_empty() {
            assert_eq!(code, Some(0), "{name}: {report}");
            assert!(!report.contains("FAIL"), "{name}: {report}");
        } else {
            assert_eq!(code, Some(1), "{name}: {report}");
            assert!(report.contains(failed), "{name}: {report}");
            assert_eq!(
                report.matches("FAIL").count(),
                1,
                "{name}: one rule broken\n{report}"
            );
        }
        for s in says {
            assert!(report.contains(s), "{name}: no {s:?} in\n{report}");
        }
    }
}

/// Wait until `path` (a process's stderr) holds `text`.
fn wait_for_file(path: &std::path::Path, text: &str, timeout: Duration) -> String {
    let t0 = std::time::Instant::now();
    loop {
        let s = std::fs::read_to_string(path).unwrap_or_default();
        if s.contains(text) {
            return s;
        }
        assert!(
            t0.elapsed() < timeout,
            "no {text:?} within {timeout:?}:\n{s}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// OOPAO (pinned at 1.0.0 by tests/python/requirements.txt) as the hardware
/// through examples/python/oopao_bridge.py: the Keck-II-like system (20 × 20
/// SH of 8 × 8 pixels, the 349-actuator DM, no tip/tilt mirror, KAON 303 in
/// three layers, V = 6.5, r0 = 16 cm), lock-step at 1 kHz of OOPAO's time —
/// in wall time as fast as OOPAO computes (≈ 30 frames a second here,
/// 2026-12-25). pwfc calibrates through it (single pokes, 2 frames each, to
/// keep the test to a few minutes) and closes the loop; OOPAO's own true
/// residual is then below a third of its open loop.
#[test]
fn oopao_as_the_hardware_calibrates_and_closes_the_loop() {
    let have = Command::new("python3")
        .args(["-c", "import OOPAO"])
        .output();
    assert!(
        have.is_ok_and(|o| o.status.success()),
        "OOPAO is not importable by this python3: run the suite with bash scripts/test.sh, which installs tests/python/requirements.txt into target/test-venv"
    );
    let prefix = unique_prefix("oopao");
    let dir = tempfile::tempdir().unwrap();
    let err_path = dir.path().join("bridge.err");
    let bridge = Command::new("python3")
        .arg(examples().join("oopao_bridge.py"))
        .args(["--prefix", &prefix, "--last", "600"])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .expect("python3 runs");
    let built = wait_for_file(
        &err_path,
        "OOPAO bridge publishing",
        Duration::from_secs(180),
    );
    assert!(
        built.contains("160 × 160 frame") && built.contains("349 actuators"),
        "{built}"
    );
    let mut daemon = external_daemon(
        &prefix,
        &[
            "reconstructor.frames_per_poke=2",
            "reconstructor.dark_frames=50",
        ],
    );
    daemon.wait_for_log("loop closed", Duration::from_secs(900));
    // About 600 frames of closed loop for the summary (and 200 to settle).
    std::thread::sleep(Duration::from_secs(30));
    unsafe { libc::kill(bridge.id() as i32, libc::SIGTERM) };
    let out = bridge.wait_with_output().expect("the bridge ends");
    let (code, log) = daemon.stop();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
    let summary: serde_json::Value = serde_json::from_str(last).unwrap_or_else(|e| {
        panic!(
            "{e}: {stdout}\n{}\n{log}",
            std::fs::read_to_string(&err_path).unwrap_or_default()
        )
    });
    println!("OOPAO through pwfc: {summary}");
    assert!(code == Some(0) || log.contains("stopped"), "{log}");
    let calibrated = log
        .lines()
        .find(|l| l.contains("control matrix built"))
        .unwrap_or_else(|| panic!("{log}"));
    println!("{calibrated}");
    let true_nm = summary["true_residual_median_nm"].as_f64().unwrap();
    let open_nm = summary["open_loop_median_nm"].as_f64().unwrap();
    assert!(
        summary["science_frames"].as_f64().unwrap() >= 300.0,
        "too few closed-loop frames for a median: {summary}"
    );
    assert!(
        true_nm < open_nm / 3.0,
        "OOPAO's true residual {true_nm:.0} nm is not below a third of its open loop {open_nm:.0} nm\n{log}"
    );
}
