//! pwfcd as an operator runs it: config printing and checking, an unpaced
//! simulation with a JSON summary, and the paced service stopped by SIGTERM.

use pwfc_e2e_tests::pwfcd;
use std::io::Write;
use std::time::{Duration, Instant};

fn write_temp(text: &str) -> tempfile::NamedTempFile {
    let mut f = tempfile::Builder::new().suffix(".toml").tempfile().unwrap();
    f.write_all(text.as_bytes()).unwrap();
    f
}

/// The noise-free bench with a 2-frame history: filters train in seconds.
const BENCH: [&str; 3] = ["sim.mode=bench", "sim.noise=false", "predictor.history=2"];
/// A short validation window and small α, for the bench filters above.
const SHORT_TRAINING: [&str; 2] = [
    "predictor.validation_frames=1000",
    "predictor.alpha_relative=1e-5",
];

/// Run the command; it must exit 0 (else its stderr is the failure message).
fn succeed(cmd: &mut std::process::Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `--set KEY=VALUE` for each setting.
fn sets(settings: &[&str]) -> Vec<String> {
    settings
        .iter()
        .flat_map(|s| ["--set".to_string(), s.to_string()])
        .collect()
}

#[test]
fn default_config_prints_and_checks() {
    let out = pwfcd().args(["config", "default"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("[sim.turbulence]") && text.contains("profile = \"kaon303\""));
    let file = write_temp(&text);
    let check = succeed(pwfcd().args(["config", "check"]).arg(file.path()));
    assert!(String::from_utf8_lossy(&check.stdout).contains(": ok"));
}

/// `pwfcd config check FILE` must refuse the file with exit status 2; returns stderr.
/// Run pwfcd with `args`: it must fail within `limit_s` seconds, its stderr
/// containing `expect`, without a panic and before any calibration.
fn refused_quickly(args: &[&str], expect: &str, limit_s: f64) -> String {
    let t = std::time::Instant::now();
    let o = pwfcd().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{args:?} was accepted");
    assert!(stderr.contains(expect), "{args:?}: {stderr}");
    assert!(
        !stderr.contains("panicked") && !stderr.contains("calibrated"),
        "{args:?}: {stderr}"
    );
    assert!(
        t.elapsed().as_secs_f64() < limit_s,
        "{args:?} took {:?}",
        t.elapsed()
    );
    stderr
}

fn check_fails(file: &tempfile::NamedTempFile) -> String {
    let out = pwfcd()
        .args(["config", "check"])
        .arg(file.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn config_check_names_file_line_column_and_bad_values() {
    let file = write_temp("[loop]\ngain = 0.5\n\n[sim]\nmoode = \"sky\"\n");
    let err = check_fails(&file);
    assert!(
        err.contains(&format!("{}:5:1", file.path().display())),
        "{err}"
    );
    assert!(err.contains("moode"), "{err}");

    let file = write_temp("[loop]\ngain = 1.5\nlatency_frames = 2.0\n");
    let err = check_fails(&file);
    assert!(
        err.contains("loop.gain = 1.5") && err.contains("unstable") && err.contains("< 1.0"),
        "{err}"
    );

    // Nothing starts on a bad config.
    let out = pwfcd()
        .arg("--config")
        .arg(file.path())
        .args(["simulate", "--frames", "10"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

#[test]
fn simulate_prints_a_json_summary() {
    let out = succeed(pwfcd().args([
        "simulate",
        "--frames",
        "400",
        "--settle",
        "100",
        "--json",
        "--set",
        "sim.mode=bench",
        "--set",
        "sim.noise=false",
    ]));
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    assert_eq!(v["frames"], 400);
    assert_eq!(v["mode"], "bench");
    let residual = v["residual_rms_nm"]["median"].as_f64().unwrap();
    assert!(
        residual.is_finite() && residual > 0.0 && residual < 200.0,
        "{residual}"
    );
    assert!(v["frames_per_second"].as_f64().unwrap() > 0.0);
    let strehl = v["strehl_k"]["median"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&strehl));
}

#[test]
fn service_reports_status_and_stops_cleanly_on_sigterm() {
    let mut child = pwfcd()
        .args([
            "run",
            "--set",
            &format!(
                "service.prefix={}",
                pwfc_e2e_tests::unique_prefix("sigterm")
            ),
            "--set",
            "realtime.status_interval_s=0.5",
            "--set",
            "sim.samples_per_subaperture=4",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut lines = Vec::new();
        for line in std::io::BufReader::new(stderr).lines() {
            lines.push(line.unwrap());
        }
        lines
    });
    // Wait past calibration until status lines appear, then stop it.
    let start = Instant::now();
    std::thread::sleep(Duration::from_secs(8));
    assert!(child.try_wait().unwrap().is_none(), "pwfcd exited early");
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "pwfcd did not stop on SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let lines = reader.join().unwrap();
    let all = lines.join("\n");
    assert_eq!(status.code(), Some(0), "{all}");
    assert!(
        all.contains(" Hz | integrator m=0.00 | residual "),
        "no status line:\n{all}"
    );
    assert!(
        all.contains("SIGTERM") && all.contains("stopped cleanly"),
        "{all}"
    );
}

#[test]
fn deploy_configs_are_valid() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let out = pwfcd()
                .args(["config", "check"])
                .arg(&path)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{}: {}",
                path.display(),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}

/// `pwfcd train` writes a filter numpy can open (.npy + .json), and the
/// daemon runs with it; a filter that fails validation is refused.
#[test]
fn train_writes_a_filter_the_daemon_loads() {
    let dir = tempfile::tempdir().unwrap();
    let prefix = dir.path().join("filter");
    let common = sets(&BENCH);
    succeed(
        pwfcd()
            .args(&common)
            .args(sets(&SHORT_TRAINING))
            .args(sets(&["predictor.training_frames=8000"]))
            .args(["train", "--out"])
            .arg(&prefix),
    );
    let npy = std::fs::read(dir.path().join("filter.npy")).unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    let header = String::from_utf8_lossy(&npy[10..128]);
    assert!(
        header.contains("'<f4'") && header.contains("(349, 698"),
        "{header}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("filter.json")).unwrap())
            .unwrap();
    assert_eq!(meta["history"], 2);
    let score = meta["validation"]["score"].as_f64().unwrap();
    assert!(score > 0.0 && score < 1.0, "{score}");

    let file = format!(
        "predictor.filter_file={}",
        dir.path().join("filter.json").display()
    );
    let run = succeed(pwfcd().args(&common).args([
        "--set",
        &file,
        "--set",
        "predictor.mix=0.5",
        "simulate",
        "--frames",
        "300",
        "--settle",
        "100",
        "--json",
    ]));
    assert!(String::from_utf8_lossy(&run.stderr).contains("filter loaded"));

    // Tamper with the validation score: the daemon must refuse the filter.
    let bad = meta
        .to_string()
        .replace(&format!("\"score\":{score}"), "\"score\":1.5");
    std::fs::write(dir.path().join("filter.json"), bad).unwrap();
    let run = pwfcd()
        .args(&common)
        .args(["--set", &file, "simulate", "--frames", "10"])
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("does not beat the pure delay"));

    // Closed-loop training judges a filter against the integrator it would
    // replace: at m = 1 a 2-frame filter from 8 000 frames loses to it and is
    // refused; from 20 000 it wins, and records its law. Loading it under
    // another m warns.
    let closed_loop = |frames: &str| {
        pwfcd()
            .args(&common)
            .args(sets(&SHORT_TRAINING))
            .args(sets(&[
                &format!("predictor.training_frames={frames}"),
                "predictor.compensate_control_law=true",
                "predictor.mix=1",
            ]))
            .args(["train", "--out"])
            .arg(&prefix)
            .output()
            .unwrap()
    };
    let refused = closed_loop("8000");
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success()
            && stderr.contains("with the integrator (m = 0)")
            && stderr.contains("more training frames (predictor.training_frames)"),
        "{stderr}"
    );
    let out = closed_loop("20000");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("in the loop") && stdout.contains("the integrator"),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("filter.json")).unwrap())
            .unwrap();
    assert_eq!(meta["law"]["mix"], 1.0);
    let (filter_nm, integrator_nm) = (
        meta["validation"]["filter_rms_nm"].as_f64().unwrap(),
        meta["validation"]["integrator_rms_nm"].as_f64().unwrap(),
    );
    assert!(filter_nm < integrator_nm, "{filter_nm} vs {integrator_nm}");
    let run = pwfcd()
        .args(&common)
        .args([
            "--set",
            &file,
            "--set",
            "predictor.mix=0.3",
            "simulate",
            "--frames",
            "50",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success() && stderr.contains("trained in closed loop for another control law"),
        "{stderr}"
    );
}

/// `pwfcd experiment onoff` writes the per-frame CSV, the Table-1 summary in
/// Markdown and JSON, and the figures; discarded frames are counted.
#[test]
fn onoff_experiment_writes_its_outputs() {
    let dir = tempfile::tempdir().unwrap();
    succeed(
        pwfcd()
            .args(sets(&BENCH))
            .args(sets(&SHORT_TRAINING))
            .args(sets(&["predictor.training_frames=8000"]))
            .args([
                "--set",
                "predictor.mix=0.5",
                "experiment",
                "onoff",
                "--blocks",
                "2",
                "--block-frames",
                "600",
                "--discard",
                "100",
                "--out",
            ])
            .arg(dir.path()),
    );
    let csv = std::fs::read_to_string(dir.path().join("frames.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[0].starts_with("frame,phase,controller,m,n,l,alpha_relative"));
    assert_eq!(lines.len() - 1, 1000 + 9000 + 1200);
    let onoff: Vec<&&str> = lines.iter().filter(|l| l.contains(",onoff,")).collect();
    assert_eq!(onoff.len(), 1200);
    assert_eq!(
        onoff.iter().filter(|l| l.ends_with(",1")).count(),
        200,
        "discarded frames flagged"
    );
    let md = std::fs::read_to_string(dir.path().join("summary.md")).unwrap();
    assert!(
        md.contains("| Controller | Frames | m | n | l | α (rel.) | Median (nm) | STD (nm)"),
        "{md}"
    );
    assert!(
        md.contains("| predictor | 500 | 0.5 | 2 | 8000 |")
            && md.contains("| integrator | 500 | N/A |"),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(json["discarded_frames"], 200);
    assert!(json["table"][0]["median_nm"].as_f64().unwrap() > 0.0);
    if std::path::Path::new("/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf").exists() {
        for png in ["histogram.png", "timeseries.png"] {
            let bytes = std::fs::read(dir.path().join(png)).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{png}");
        }
    }
}

/// `pwfcd experiment scan` writes its table (Markdown, JSON), figure and
/// per-frame CSV; on the noise-free bench the closed-loop-trained predictor
/// (n = 2, l = 20 000) beats the integrator at m = 0.5 and 1, and nothing is
/// called unstable.
/// `experiment grid`: one on/off against the best integrator a cell, in its
/// own directory, and one table. On the noise-free bench the servo lag is
/// the whole residual, so the integrator's grows with the wind (×0.5 to
/// ×2), and each cell's baseline is one of the gains the search tries.
#[test]
fn the_grid_runs_a_cell_per_wind_and_its_table_names_the_baseline() {
    let dir = tempfile::tempdir().unwrap();
    succeed(
        pwfcd()
            .args(sets(&BENCH))
            .args(sets(&SHORT_TRAINING))
            .args(sets(&["predictor.training_frames=20000"]))
            .args([
                "experiment",
                "grid",
                "--magnitudes",
                "6.5",
                "--wind-scales",
                "0.5,2",
                "--blocks",
                "2",
                "--block-frames",
                "1500",
                "--discard",
                "100",
                "--baseline-frames",
                "600",
                "--out",
            ])
            .arg(dir.path()),
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("grid.json")).unwrap())
            .unwrap();
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 2, "{json}");
    let tried = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];
    for c in cells {
        assert!(
            tried.contains(&c["integrator_gain"].as_f64().unwrap()),
            "{c}"
        );
        assert!(c["predictor_nm"].as_f64().unwrap() > 0.0, "{c}");
        let w = c["wind_scale"].as_f64().unwrap();
        assert!(dir
            .path()
            .join(format!("V6.5-wind{w}/summary.md"))
            .is_file());
        assert!(dir
            .path()
            .join(format!("V6.5-wind{w}/baseline.md"))
            .is_file());
    }
    let (slow, fast) = (&cells[0], &cells[1]);
    assert!(
        fast["integrator_nm"].as_f64() > slow["integrator_nm"].as_f64(),
        "wind ×2 against ×0.5: {fast} vs {slow}"
    );
    let md = std::fs::read_to_string(dir.path().join("grid.md")).unwrap();
    assert!(
        md.contains("| 6.5 | ×0.5 |") && md.contains("| 6.5 | ×2 |"),
        "{md}"
    );
    for c in cells {
        // The baseline is the best scalar integrator or the modal gains, and
        // the fitting error is measured (0 on the bench: its turbulence is a
        // DM shape).
        assert!(
            ["best", "modal"].contains(&c["baseline_kind"].as_str().unwrap()),
            "{c}"
        );
        assert_eq!(c["fitting_nm"].as_f64(), Some(0.0), "{c}");
    }
    // --resume reads the finished cells back instead of running them.
    std::fs::remove_file(dir.path().join("grid.md")).unwrap();
    succeed(
        pwfcd()
            .args(sets(&BENCH))
            .args([
                "experiment",
                "grid",
                "--magnitudes",
                "6.5",
                "--wind-scales",
                "0.5,2",
                "--resume",
                "--out",
            ])
            .arg(dir.path()),
    );
    let again = std::fs::read_to_string(dir.path().join("grid.md")).unwrap();
    assert!(
        again.contains("the 2 cells of an earlier run, tabled again"),
        "{again}"
    );
    assert_eq!(
        again
            .lines()
            .filter(|l| l.starts_with("| 6.5 |"))
            .collect::<Vec<_>>(),
        md.lines()
            .filter(|l| l.starts_with("| 6.5 |"))
            .collect::<Vec<_>>()
    );
}

#[test]
fn scan_experiment_writes_its_outputs() {
    let dir = tempfile::tempdir().unwrap();
    succeed(
        pwfcd()
            .args(sets(&BENCH))
            .args(sets(&SHORT_TRAINING))
            .args(sets(&[
                "predictor.training_frames=20000",
                "predictor.compensate_control_law=true",
                "predictor.mix=1",
            ]))
            .args([
                "experiment",
                "scan",
                "--param",
                "m",
                "--values",
                "0.5,1",
                "--point-frames",
                "400",
                "--discard",
                "100",
                "--out",
            ])
            .arg(dir.path()),
    );
    let csv = std::fs::read_to_string(dir.path().join("frames.csv")).unwrap();
    assert_eq!(csv.lines().count() - 1, 1000 + 21000 + 2 * 2 * 400);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("scan.json")).unwrap())
            .unwrap();
    let points = json.as_array().unwrap();
    assert_eq!(points.len(), 2, "{json}");
    for p in points {
        let (pred, integ) = (
            p["predictor_median_nm"].as_f64().unwrap(),
            p["integrator_median_nm"].as_f64().unwrap(),
        );
        assert!(p["stable"].as_bool().unwrap(), "{p}");
        assert!(pred < 0.9 * integ, "m = {}: {pred} vs {integ}", p["value"]);
    }
    let md = std::fs::read_to_string(dir.path().join("scan.md")).unwrap();
    assert_eq!(
        md.lines()
            .filter(|l| l.starts_with("| 0.5 ") || l.starts_with("| 1 "))
            .count(),
        2,
        "{md}"
    );
    let png = std::fs::read(dir.path().join("scan.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}

/// Bad benchmark arguments are refused at once, with the range, before the
/// noise probe and the calibration run.
#[test]
fn benchmark_refuses_bad_durations_and_rates() {
    for (args, expect) in [
        (&["--seconds", "nan"][..], "--seconds NaN"),
        (&["--seconds", "0.5"][..], "from 1 to 86400"),
        (&["--seconds", "inf"][..], "--seconds inf"),
        (&["--rate", "0"][..], "--rate 0"),
        (&["--replay-frames", "0"][..], "--replay-frames 0"),
    ] {
        refused_quickly(&[&["benchmark"][..], args].concat(), expect, 10.0);
    }
}

/// `pwfcd record` refuses arguments that cannot work, at once, with what
/// to give instead (never a panic, never a recorder that cannot stop).
#[test]
fn record_refuses_bad_durations_and_counts() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    for (args, expect) in [
        (&["--seconds", "nan"][..], "--seconds NaN"),
        (&["--seconds", "inf"][..], "--seconds inf"),
        (&["--seconds=-1"][..], "--seconds -1"),
        (&["--wait", "inf"][..], "--wait inf"),
        (&["--wait=-2"][..], "--wait -2"),
        (&["--frames", "0"][..], "--frames 0"),
        (&["--rotate-seconds", "0"][..], "--rotate-seconds 0"),
        (&["--rotate-frames", "0"][..], "--rotate-frames 0"),
        (&["--idle-timeout", "nan"][..], "--idle-timeout NaN"),
        (&["--service", "pol"][..], "--service pol is given twice"),
        (
            &["--format", "npy", "--rotate-frames", "10"][..],
            "need --format fits",
        ),
    ] {
        let base = ["record", "--out", out.to_str().unwrap(), "--service", "pol"];
        refused_quickly(&[&base[..], args].concat(), expect, 10.0);
    }
    assert!(!out.exists(), "a refused recording created its directory");
}

/// `pwfcd simulate` finds what would fail after the run before it starts:
/// per-frame records that cannot fit in memory (it aborted on the
/// allocation), and a CSV path it cannot write. Each exits non-zero at once
/// (before calibration) with what to give instead.
#[test]
fn simulate_refuses_what_would_fail_after_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let unwritable = dir.path().join("no-such-dir").join("frames.csv");
    for (args, expect) in [
        (
            vec!["simulate", "--frames", "100000000000000"],
            "give at most --frames",
        ),
        (
            vec![
                "simulate",
                "--frames",
                "10",
                "--csv",
                unwritable.to_str().unwrap(),
            ],
            "cannot write the CSV file",
        ),
    ] {
        refused_quickly(&args, expect, 5.0);
    }
}

/// `config check` reads the files the config names as the daemon will: a
/// missing predictor.filter_file is an error naming it (it passed, and the
/// daemon failed after calibrating); and realtime.cpu is checked against the
/// machine's online CPUs, not this process's affinity (pinning to a core
/// outside CPUAffinity= or an isolated one was refused).
#[test]
fn config_check_reads_the_filter_file_and_takes_any_online_cpu() {
    let file = write_temp("[predictor]\nfilter_file = \"/nonexistent/night1.json\"\n");
    let err = check_fails(&file);
    assert!(
        err.contains("predictor.filter_file = /nonexistent/night1.json")
            && err.contains("cannot read"),
        "{err}"
    );
    // The daemon refuses it before calibrating.
    let o = pwfcd()
        .args([
            "--set",
            "predictor.filter_file=/nonexistent/night1.json",
            "simulate",
            "--frames",
            "10",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && stderr.contains("night1") && !stderr.contains("calibrated"),
        "{stderr}"
    );

    let online = config::online_cpus().expect("this machine lists its online CPUs");
    let last = *online.iter().max().unwrap();
    if last == 0 {
        return; // one CPU: nothing outside the affinity to pin to
    }
    let ok = write_temp(&format!("[realtime]\ncpu = {last}\n"));
    let o = std::process::Command::new("taskset")
        .args(["-c", "0"])
        .arg(pwfc_e2e_tests::pwfcd_path())
        .args(["config", "check"])
        .arg(ok.path())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "CPU {last} refused under taskset -c 0: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Outputs that cannot be written are found before the run, not after it:
/// train's prefix, the experiments' directories, the benchmark's JSON. Each
/// fails at once (before calibration) naming the path.
#[test]
fn unwritable_outputs_fail_before_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let a_file = dir.path().join("a-file");
    std::fs::write(&a_file, "x").unwrap();
    let missing = dir.path().join("no-such-dir").join("filter");
    let under_file = a_file.join("out");
    let (missing, under_file) = (missing.to_str().unwrap(), under_file.to_str().unwrap());
    for args in [
        vec!["train", "--out", missing],
        vec!["experiment", "onoff", "--out", under_file],
        vec![
            "experiment",
            "scan",
            "--param",
            "m",
            "--values",
            "0,1",
            "--out",
            under_file,
        ],
        vec!["benchmark", "--seconds", "1", "--json", missing],
    ] {
        refused_quickly(&args, args.last().unwrap(), 5.0);
    }
}

/// Telemetry settings whose shared memory exceeds what /dev/shm has free
/// (64 subscribers × 100 000 frames of five services is ≈ 45 GB) are
/// refused by `config check` and by the daemon before anything starts,
/// naming the settings and the free space.
#[test]
fn shared_memory_larger_than_dev_shm_is_refused() {
    let file = write_temp(
        "[service]\nmax_subscribers = 64\nsubscriber_buffer_frames = 100000\nhistory_frames = 100000\n",
    );
    let err = check_fails(&file);
    assert!(
        err.contains("/dev/shm has") && err.contains("service.subscriber_buffer_frames = 100000"),
        "{err}"
    );
    let config = file.path().to_str().unwrap();
    refused_quickly(
        &[
            "--config",
            config,
            "--set",
            "service.prefix=shmcheck",
            "run",
        ],
        "/dev/shm has",
        10.0,
    );
    // The defaults fit.
    let ok = write_temp("");
    let o = pwfcd()
        .args(["config", "check", ok.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `pwfcd experiment` answers SIGINT through the one signal module: it
/// stops at the next frame with a message that says so, exit 1, and writes
/// no report of a half-run experiment.
#[test]
fn an_experiment_stops_at_a_signal_and_says_so() {
    use pwfc_e2e_tests::Process;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("onoff");
    let mut p = Process::start(&[
        "--set",
        "sim.samples_per_subaperture=4",
        "experiment",
        "onoff",
        "--out",
        out.to_str().unwrap(),
    ]);
    p.wait_for_log("calibrated", std::time::Duration::from_secs(60));
    std::thread::sleep(std::time::Duration::from_millis(500));
    let t0 = std::time::Instant::now();
    let (code, log) = p.stop();
    assert!(
        t0.elapsed() < std::time::Duration::from_secs(10),
        "stopped in {:?}",
        t0.elapsed()
    );
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains("SIGINT: stopping"), "{log}");
    assert!(
        log.contains("stopped by SIGINT or SIGTERM at frame"),
        "{log}"
    );
    assert!(
        !out.join("summary.md").exists(),
        "no report of a half-run experiment"
    );
}

/// Inputs that used to panic, hang or pass `config check` are refused with
/// what to fix: a wait of 1e300 s, rotation every 1e-300 s, an operator who
/// does not exist, a socket path longer than a Unix socket takes, a FIFO as
/// the configuration, `pwfcd aot` on a directory with no recording.
#[test]
fn hostile_arguments_are_refused_with_what_to_fix() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r");
    let run = |args: &[&str]| {
        let o = pwfcd().args(args).output().unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (code, err) = run(&[
        "record",
        "--service",
        "pol",
        "--wait",
        "1e300",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--wait 1e300"), "{err}");
    assert!(
        err.len() < 400,
        "the value is not echoed digit by digit: {err}"
    );
    let (code, err) = run(&[
        "record",
        "--service",
        "pol",
        "--rotate-seconds",
        "1e-300",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("--rotate-seconds"), "{err}");
    // An operator who does not exist here: a warning from config check
    // (the file may be for another machine), and the daemon refuses to
    // start at once, before calibration.
    let f = write_temp("[control]\noperators = [\"nosuchuser\"]\n");
    let (code, err) = run(&["config", "check", f.path().to_str().unwrap()]);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("warning") && err.contains("no user \"nosuchuser\""),
        "{err}"
    );
    let t0 = Instant::now();
    let (code, err) = run(&[
        "--config",
        f.path().to_str().unwrap(),
        "--set",
        "service.prefix=nosuchop",
        "run",
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("no user \"nosuchuser\"") && !err.contains("calibrated"),
        "{err}"
    );
    assert!(
        t0.elapsed() < Duration::from_secs(10),
        "refused before calibration"
    );
    let long = format!("[control]\nsocket = \"/run/{}\"\n", "x".repeat(200));
    let f = write_temp(&long);
    let (code, err) = run(&["config", "check", f.path().to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("control.socket"), "{err}");
    let fifo = dir.path().join("fifo.toml");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo on a path in our own temporary directory.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let t0 = Instant::now();
    let (code, err) = run(&["config", "check", fifo.to_str().unwrap()]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("not a regular file"), "{err}");
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "a FIFO must not hang the check"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let (code, err) = run(&["aot", empty.to_str().unwrap()]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("holds no FITS recording"), "{err}");
    assert!(!empty.join("aot.fits").exists());
}
