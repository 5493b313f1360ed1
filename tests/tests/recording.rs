//! `pwfcd record` as a scientist uses it: FITS files opened with astropy
//! (installed by scripts/test.sh), recorders stopped with SIGTERM, killed
//! with SIGKILL, rotating their files, outliving their daemon, filling a
//! disk; a FITS POL recording trains the same filter as the numpy one.

use protocol::monotonic_ns;
use pwfc_e2e_tests::{unique_prefix, Process, SHORT_TRAINING};
use std::path::Path;
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One daemon at a time: two would share the 2 CPUs of the test machine.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// `--set` pairs for a test daemon (and its recorders) on `prefix`.
fn args(prefix: &str, tail: &[&str]) -> Vec<String> {
    [
        format!("service.prefix={prefix}"),
        // This VM stalls threads for up to half a second at times.
        "service.camera_buffer_frames=512".into(),
        // Every lost frame fails these tests: step the whole backlog after a
        // VM stall instead of skipping frames older than 8 periods (the
        // default, which the fault test in control.rs keeps).
        "realtime.stale_after_frames=500".into(),
        // And the simulated camera's ring holds as many, so that a stall of its
        // thread delivers its frames late instead of losing them.
        "sim.grabber_ring_frames=500".into(),
        "service.subscriber_buffer_frames=3000".into(),
        "predictor.rebuild_interval_s=1.5".into(),
    ]
    .into_iter()
    .chain(SHORT_TRAINING.iter().map(|s| s.to_string()))
    .flat_map(|s| ["--set".to_string(), s])
    .chain(tail.iter().map(|s| s.to_string()))
    .collect()
}

fn record(prefix: &str, out: &Path, tail: &[&str]) -> Process {
    let mut a = args(prefix, &["record", "--out", out.to_str().unwrap()]);
    a.extend(tail.iter().map(|s| s.to_string()));
    Process::start(&a)
}

/// Run a Python check (numpy, astropy); panics with its output if it fails.
fn python(script: &str, argv: &[&str]) -> String {
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .args(argv)
        .output()
        .expect("python3 runs (scripts/test.sh installs what the tests need)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "python check failed:\n{text}");
    text
}

/// Reads every NAME*.fits of a recording directory with astropy and checks
/// what any complete or cut-short file must satisfy; prints JSON per file.
const CHECK_FILES: &str = r#"
import json, sys, glob, os, warnings
import numpy as np
from astropy.io import fits
out = {}
for path in sorted(glob.glob(os.path.join(sys.argv[1], "*.fits"))):
    if os.path.basename(path) == "aot.fits":
        continue  # checked with aotpy
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a cut-short file may end mid-block
        with fits.open(path) as h:
            t = h[1]
            hd = t.header
            d = t.data
            n = hd["NAXIS2"]
            assert n == hd["NFRAMES"] or not hd["COMPLETE"], (path, n, hd["NFRAMES"])
            fc = np.asarray(d["frame_counter"][:n])
            if n:
                gaps = int(np.sum(np.diff(fc) != 1))
                assert gaps == hd["NGAPS"] or not hd["COMPLETE"], (path, gaps, hd["NGAPS"])
                assert hd["FIRSTFRM"] == fc[0], path
                if hd["COMPLETE"]:
                    assert hd["LASTFRM"] == fc[-1], path
                    assert hd["DATE-BEG"] <= hd["DATE-END"], path
            for key in ("DATE-BEG", "DATE-END", "TIMESYS", "FRAMERAT", "GAIN", "MIX", "NHIST",
                        "TRAINLEN", "ALPHA", "LEAK", "PREFIX", "SERVICE", "PWFCVERS"):
                assert key in hd, (path, key)
            info = {"rows": int(n), "complete": bool(hd["COMPLETE"]),
                    "first": int(fc[0]) if n else None, "last": int(fc[-1]) if n else None,
                    "gaps": int(np.sum(np.diff(fc) != 1)) if n else 0,
                    "extname": hd["EXTNAME"], "bunit": hd.get("BUNIT", "")}
            # The geometry's widths (argv: actuators, slopes; Keck-II's by default).
            actuators = int(sys.argv[2]) if len(sys.argv) > 2 else 349
            for col in ("values_nm", "actuators_nm"):
                if col in d.columns.names:
                    v = np.asarray(d[col][:n])
                    assert v.shape == (n, actuators), (path, v.shape)
                    assert np.all(np.isfinite(v)), path
                    assert t.columns[col].unit == "nm", path
            if "values_px" in d.columns.names and len(sys.argv) > 3:
                v = np.asarray(d["values_px"][:n])
                assert v.shape == (n, int(sys.argv[3])), (path, v.shape)
                assert np.all(d["count"][:n] == int(sys.argv[3])), path
            modes = np.unique(d["mode"][:n]) if "mode" in d.columns.names else []
            info["modes"] = sorted(int(m) for m in modes)
            if hd["COMPLETE"]:
                f = h["FILTERS"].data
                ids = np.asarray(d["filter_id"]) if "filter_id" in d.columns.names else None
                if ids is not None and n:
                    changes = [int(fc[0])] + [int(x) for x in fc[1:][ids[1:] != ids[:-1]]]
                    assert list(f["frame_counter"]) == changes, (path, list(f["frame_counter"]), changes)
                    assert hd["NFILTCHG"] == len(changes), path
            out[os.path.basename(path)] = info
print(json.dumps(out))
"#;

fn files(dir: &Path) -> serde_json::Value {
    files_of_width(dir, &[])
}

/// [`files`] for a geometry of `widths` (actuators, slopes).
fn files_of_width(dir: &Path, widths: &[&str]) -> serde_json::Value {
    let mut argv = vec![dir.to_str().unwrap()];
    argv.extend_from_slice(widths);
    let text = python(CHECK_FILES, &argv);
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

fn wait_exit(p: Process, within: Duration) -> (Option<i32>, String, Duration) {
    let t0 = Instant::now();
    let (code, log) = p.wait(within + Duration::from_secs(30));
    (code, log, t0.elapsed())
}

#[test]
fn fits_recordings_survive_sigterm_sigkill_rotation_and_their_daemon_stopping() {
    let _one = serial();
    let prefix = unique_prefix("fits");
    let dir = tempfile::tempdir().unwrap();
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    let (a, b, c, d) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
        dir.path().join("d"),
    );
    // A: open-ended FITS, three services. B: rotating every 1500 frames,
    // killed. C: numpy, the same POL. D: left running when the daemon stops.
    let services = ["--service", "pol", "--service", "metrics"];
    let mut ra = record(
        &prefix,
        &a,
        &[
            &services[..],
            &["--service", "commands", "--service", "slopes"],
        ]
        .concat(),
    );
    let mut rb = record(
        &prefix,
        &b,
        &["--service", "pol", "--rotate-frames", "1500"],
    );
    let mut rc = record(&prefix, &c, &["--service", "pol", "--format", "npy"]);
    let mut rd = record(&prefix, &d, &["--service", "metrics"]);
    for r in [&mut ra, &mut rb, &mut rc, &mut rd] {
        r.wait_for_log("recording", Duration::from_secs(30));
    }
    std::thread::sleep(Duration::from_secs(5));
    let killed_at = monotonic_ns();
    rb.signal(libc::SIGKILL);
    let _ = rb.wait(Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(500));
    ra.signal(libc::SIGTERM);
    let (code, log, took) = wait_exit(ra, Duration::from_secs(1));
    assert_eq!(code, Some(0), "SIGTERM: {log}");
    println!("SIGTERM to exit: {:.0} ms", took.as_secs_f64() * 1e3);
    assert!(
        took < Duration::from_secs(1),
        "the recorder took {took:?} to stop on SIGTERM:\n{log}"
    );
    rc.signal(libc::SIGINT);
    let (code, log, _) = wait_exit(rc, Duration::from_secs(1));
    assert_eq!(code, Some(0), "SIGINT: {log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    let (code, dlog, took) = wait_exit(rd, Duration::from_secs(3));
    assert_eq!(code, Some(0), "{dlog}");
    assert!(
        dlog.contains("the daemon stopped publishing"),
        "the recorder did not say why it stopped:\n{dlog}"
    );
    println!(
        "recorder stopped {:.1} s after its daemon",
        took.as_secs_f64()
    );

    // A: complete files, contiguous, the settings in the headers.
    let fa = files(&a);
    for name in ["pol.fits", "metrics.fits", "commands.fits"] {
        let f = &fa[name];
        assert_eq!(f["complete"], true, "{name}: {f}");
        assert_eq!(f["gaps"], 0, "{name}: {f}");
        assert!(f["rows"].as_u64().unwrap() > 3000, "{name}: {f}");
    }
    assert_eq!(fa["pol.fits"]["bunit"], "nm");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("recording.json")).unwrap()).unwrap();
    assert_eq!(json["ended"], "a signal");
    assert_eq!(json["services"][0]["files"][0]["complete"], true);
    assert!(d.join("metrics.fits").exists() && files(&d)["metrics.fits"]["complete"] == true);

    // docs/performance.md's service figures come from scripts/service_figures.py:
    // on this recording it counts the rows astropy counted, no loss, a rate.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/service_figures.py");
    let o = Command::new("python3")
        .args([script, a.join("metrics.fits").to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let fig: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(fig["frames_recorded"], fa["metrics.fits"]["rows"], "{fig}");
    assert_eq!(fig["frames_missing_from_recording"], 0, "{fig}");
    assert_eq!(fig["frames_lost_by_loop"], 0, "{fig}");
    let rate = fig["camera_rate_hz"].as_f64().unwrap();
    assert!(rate > 100.0 && rate < 1100.0, "{fig}");
    assert!(fig["integrator_median_nm"].as_f64().unwrap() > 1.0, "{fig}");

    // A's AOT file: not written after the signal (the recorder stops at
    // once); `pwfcd aot` writes it. aotpy finds nothing SERIOUS or
    // CRITICAL, reads the system, and its measurements and commands are
    // the recorded ones.
    assert!(!a.join("aot.fits").exists());
    let o = pwfc_e2e_tests::pwfcd()
        .args(["aot", a.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let aot = python(
        r#"
import sys, numpy as np, aotpy
from astropy.io import fits
from aotpy.io.fits._file import AOTFITSFile, AOTFITSErrorLevel
from aotpy.io.fits import verify_file
d = sys.argv[1]
verify_file(d + "/aot.fits")
f = AOTFITSFile.from_file(d + "/aot.fits", exception_level=AOTFITSErrorLevel.SERIOUS)
s = aotpy.AOSystem.read_from_file(d + "/aot.fits")
assert s.ao_mode == "SCAO"
wfs, dm, loop = s.wavefront_sensors[0], s.wavefront_correctors[0], s.loops[0]
assert isinstance(wfs, aotpy.ShackHartmann) and isinstance(dm, aotpy.DeformableMirror)
assert dm.n_valid_actuators == 349 and loop.framerate == 1000.0 and loop.delay == 2.0
m, c = wfs.measurements.data, loop.commands.data
frames = np.asarray(loop.time.frame_numbers, dtype=np.int64)
n = wfs.n_valid_subapertures
assert m.shape == (len(frames), 2, n) and c.shape == (len(frames), 349), (m.shape, c.shape)
assert len(frames) > 3000 and np.all(np.diff(frames) == 1)
sl = fits.getdata(d + "/slopes.fits", "SLOPES")
cm = fits.getdata(d + "/commands.fits", "COMMANDS")
srow = {int(k): i for i, k in enumerate(sl["frame_counter"])}
crow = {int(k): i for i, k in enumerate(cm["frame_counter"])}
for t, k in enumerate(frames):
    assert np.array_equal(m[t].reshape(-1), sl["values_px"][srow[k]][: 2 * n])
    assert np.array_equal(c[t], cm["actuators_nm"][crow[k]])
print(f"aot.fits: {len(frames)} frames, {n} subapertures, equal to slopes.fits and commands.fits")
"#,
        &[a.to_str().unwrap()],
    );
    println!("{aot}");

    // B: 1500 frames a file, complete but for the one it was killed in;
    // the frames run on across files; nothing older than a second lost.
    let fb = files(&b);
    let names: Vec<&String> = fb.as_object().unwrap().keys().collect();
    assert!(names.len() >= 3, "{fb}");
    let mut next: Option<u64> = None;
    for (i, name) in names.iter().enumerate() {
        let f = &fb[name.as_str()];
        assert_eq!(name.as_str(), format!("pol.{i:04}.fits"));
        let last = i + 1 == names.len();
        assert_eq!(f["complete"], !last, "{name}: {f}");
        if !last {
            assert_eq!(f["rows"], 1500, "{name}: {f}");
        }
        if last && f["rows"] == 0 {
            break; // killed before the new file's first flush
        }
        if let Some(n) = next {
            assert_eq!(
                f["first"].as_u64(),
                Some(n),
                "{name} does not follow on: {fb}"
            );
        }
        next = f["last"].as_u64().map(|l| l + 1);
    }
    let b_last = next.unwrap() - 1;
    let killed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("recording.json")).unwrap()).unwrap();
    assert!(
        killed["ended"].as_str().unwrap().contains("killed"),
        "{killed}"
    );

    // A's POL, C's numpy POL and B's rotated files hold the same values
    // frame for frame; B holds every frame A saw until a second before the kill.
    let report = python(
        r#"
import sys, glob, numpy as np
from astropy.io import fits
a = fits.getdata(sys.argv[1] + "/pol.fits", "POL")
c = np.load(sys.argv[2] + "/pol.npy")
b = np.concatenate([fits.getdata(p, "POL") for p in sorted(glob.glob(sys.argv[3] + "/pol.*.fits"))])
killed_at, b_last = int(sys.argv[4]), int(sys.argv[5])
def by_frame(rows):
    return {int(r["frame_counter"]): np.asarray(r["values_nm"]) for r in rows}
A, B, C = by_frame(a), by_frame(b), by_frame(c)
common = sorted(set(A) & set(C))
assert len(common) > 3000, len(common)
assert all(np.array_equal(A[k], C[k]) for k in common)
cb = sorted(set(A) & set(B))
assert len(cb) > 1000, len(cb)
assert all(np.array_equal(A[k], B[k]) for k in cb)
before = [int(r["frame_counter"]) for r in a if int(r["timestamp_ns"]) < killed_at - 1_000_000_000]
assert before and b_last >= before[-1], (b_last, before[-1] if before else None)
print(f"A/C equal on {len(common)} frames, A/B on {len(cb)}; B ends at {b_last}, A's frame 1 s before the kill {before[-1]}")
"#,
        &[
            a.to_str().unwrap(),
            c.to_str().unwrap(),
            b.to_str().unwrap(),
            &killed_at.to_string(),
            &b_last.to_string(),
        ],
    );
    println!("{report}");
}

#[test]
fn a_fits_pol_recording_trains_the_same_filter_as_the_numpy_one() {
    let _one = serial();
    let prefix = unique_prefix("fitstrain");
    let dir = tempfile::tempdir().unwrap();
    let (f, n) = (dir.path().join("fits"), dir.path().join("npy"));
    // Both wait for the daemon, so both start at its first POL frame.
    let tail = ["--service", "pol", "--frames", "4000", "--wait", "120"];
    let rf = record(&prefix, &f, &tail);
    let rn = record(&prefix, &n, &[&tail[..], &["--format", "npy"]].concat());
    let daemon = Process::start(&args(&prefix, &["run"]));
    for r in [rf, rn] {
        let (code, log) = r.wait(Duration::from_secs(120));
        assert_eq!(code, Some(0), "{log}");
    }
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    let json = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("recording.json")).unwrap()).unwrap()
    };
    // A recording that ends at its frame limit writes its AOT file itself
    // (the system only here: no slopes or commands were recorded).
    assert!(f.join("aot.fits").exists());
    assert!(
        !n.join("aot.fits").exists(),
        "a numpy recording wrote an AOT file"
    );
    let (jf, jn) = (json(&f), json(&n));
    assert_eq!(
        jf["services"][0]["first_frame"], jn["services"][0]["first_frame"],
        "the two recorders started at different frames"
    );
    let mut filters = Vec::new();
    for (pol, out) in [
        (f.join("pol.fits"), dir.path().join("from_fits")),
        (n.join("pol.npy"), dir.path().join("from_npy")),
    ] {
        let a = args(
            &prefix,
            &[
                "train",
                "--pol",
                pol.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
        );
        let o = pwfc_e2e_tests::pwfcd().args(&a).output().unwrap();
        assert!(
            o.status.success(),
            "train --pol {}: {}",
            pol.display(),
            String::from_utf8_lossy(&o.stderr)
        );
        filters.push(std::fs::read(out.with_extension("npy")).unwrap());
    }
    assert!(filters[0].len() > 1000);
    assert!(
        filters[0] == filters[1],
        "the FITS and numpy recordings trained different filters"
    );
}

#[test]
fn a_full_disk_stops_the_recorder_with_the_file_named_and_the_rows_readable() {
    let _one = serial();
    let dir = tempfile::tempdir().unwrap();
    let disk = dir.path().join("small");
    std::fs::create_dir(&disk).unwrap();
    let mounted = Command::new("mount")
        .args([
            "-t",
            "tmpfs",
            "-o",
            "size=1m",
            "tmpfs",
            disk.to_str().unwrap(),
        ])
        .status()
        .is_ok_and(|s| s.success());
    if !mounted {
        println!("SKIPPED: cannot mount a tmpfs here (not root?): the full-disk test needs one");
        return;
    }
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&disk);
    let prefix = unique_prefix("fulldisk");
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    // The daemon's own metrics, on a disk with room, across the event.
    let watch = dir.path().join("watch");
    let mut watcher = record(
        &prefix,
        &watch,
        &[
            "--service",
            "metrics",
            "--no-history",
            "--seconds",
            "6",
            "--format",
            "npy",
        ],
    );
    watcher.wait_for_log("recording", Duration::from_secs(30));
    // 1.4 kB a POL frame at 1 kHz fills 1 MB in under a second.
    let full = record(
        &prefix,
        &disk.join("rec"),
        &["--service", "pol", "--no-history"],
    );
    let (code, log) = full.wait(Duration::from_secs(30));
    assert_ne!(
        code,
        Some(0),
        "the recorder carried on with a full disk:\n{log}"
    );
    assert!(
        log.contains("pol.fits") && log.contains("disk full"),
        "the error does not name the file and the cause:\n{log}"
    );
    assert!(!log.contains("panicked"), "{log}");
    let (code, wlog) = watcher.wait(Duration::from_secs(30));
    assert_eq!(code, Some(0), "{wlog}");
    let (code, dlog) = daemon.stop();
    assert_eq!(code, Some(0), "{dlog}");
    // recording.json says why it ended (rewritten in the room the first
    // one kept), and no temporary is left on the full disk.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(disk.join("rec/recording.json")).unwrap()).unwrap();
    let ended = json["ended"].as_str().unwrap();
    assert!(
        ended.starts_with("an error") && ended.contains("pol.fits"),
        "recording.json after a full disk: {ended}"
    );
    assert!(
        json["services"][0]["frames"].as_u64().unwrap() > 100,
        "{json}"
    );
    let left: Vec<String> = std::fs::read_dir(disk.join("rec"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(
        left.is_empty(),
        "temporaries left on the full disk: {left:?}"
    );
    let f = files(&disk.join("rec"));
    let pol = &f["pol.fits"];
    assert!(pol["rows"].as_u64().unwrap() > 100, "{pol}");
    assert_eq!(pol["gaps"], 0, "{pol}");
    let rows: Vec<pwfc_e2e_tests::rows::MetricsRow> =
        pwfc_e2e_tests::rows::read(&watch.join("metrics.npy"));
    assert!(rows.len() > 4000);
    assert!(
        rows.iter().all(|r| r.frames_lost_before == 0),
        "the daemon lost frames while the recorder's disk filled"
    );
}

/// The wire and the recorder take the geometry's width: a 16 × 16 lenslet
/// geometry (197 actuators, 164 lit subapertures: neither Keck-II's nor
/// HAKA's) runs as the service; its worker builds a filter that the loop
/// mixes in; the recordings hold 197 actuators and 328 slopes a frame, every
/// frame, and the Python subscriber reads the width from the service.
#[test]
fn another_geometry_runs_as_the_service_and_is_recorded_at_its_width() {
    let _one = serial();
    let prefix = unique_prefix("geometry");
    let dir = tempfile::tempdir().unwrap();
    let geometry = [
        "--set",
        "sim.geometry.subapertures=16",
        "--set",
        "sim.geometry.pitch_m=0.684375",
        "--set",
        "sim.geometry.actuator_radius_pitches=8",
    ];
    let mut daemon = Process::start(&args(&prefix, &[&geometry[..], &["run"]].concat()));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    daemon.wait_for_log("new filter validated", Duration::from_secs(90));
    let recorder = record(
        &prefix,
        dir.path(),
        &[
            "--service",
            "pol",
            "--service",
            "slopes",
            "--service",
            "commands",
            "--service",
            "metrics",
            "--frames",
            "2000",
        ],
    );
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/python/subscribe_pol.py"
    );
    let out = Command::new("python3")
        // The buffer the daemon allows here (subscriber_buffer_frames): with
        // the example's default second, a CI run saw this subscriber (not
        // the loop: the recordings had no gap) fall behind on 2026-12-21.
        .args([
            script, "--prefix", &prefix, "--frames", "500", "--buffer", "3000", "--json",
        ])
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "the Python subscriber failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (code, log) = recorder.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("actuators=197"), "{log}");

    let f = files_of_width(dir.path(), &["197", "328"]);
    for name in ["pol.fits", "slopes.fits", "commands.fits", "metrics.fits"] {
        assert_eq!(f[name]["rows"], 2000, "{name}: {}", f[name]);
        assert_eq!(f[name]["gaps"], 0, "{name}: {}", f[name]);
        assert_eq!(f[name]["complete"], true, "{name}: {}", f[name]);
    }
    // The predictor (mode 1) made commands: the filter fits the loop's 197
    // actuators (the integrator's frames are those after a filter swap,
    // until the new filter's history is whole).
    assert!(
        f["pol.fits"]["modes"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!(1)),
        "{}",
        f["pol.fits"]
    );
    let counters: Vec<u64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["frame_counter"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(counters.len(), 500);
    let gaps: Vec<(u64, u64)> = counters
        .windows(2)
        .filter(|w| w[1] != w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(
        gaps.is_empty(),
        "gaps in the Python subscriber's frames (before, after): {gaps:?}"
    );
}

/// The Python example subscribes to the live POL through the iceoryx2
/// Python package: contiguous frames, and each frame's RMS as the FITS
/// recording of the same frames gives it.
#[test]
fn the_python_subscriber_receives_contiguous_pol_frames_as_recorded() {
    let _one = serial();
    let prefix = unique_prefix("python");
    let dir = tempfile::tempdir().unwrap();
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    let mut recorder = record(&prefix, dir.path(), &["--service", "pol"]);
    recorder.wait_for_log("recording", Duration::from_secs(30));
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/python/subscribe_pol.py"
    );
    // Three seconds of buffer (the daemon's subscriber_buffer_frames here):
    // on 2026-12-17 a CI run saw 4 frames missing with the example's default
    // second (whether the subscriber or the loop lost them was not known
    // then; a gap now says which).
    let out = Command::new("python3")
        .args([
            script, "--prefix", &prefix, "--frames", "3000", "--buffer", "3000", "--json",
        ])
        .output()
        .expect("python3 runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the Python subscriber failed:\n{stderr}"
    );
    std::thread::sleep(Duration::from_millis(300));
    let (code, log) = recorder.stop();
    assert_eq!(code, Some(0), "{log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    let frames: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(frames.len(), 3000);
    let counters: Vec<u64> = frames
        .iter()
        .map(|f| f["frame_counter"].as_u64().unwrap())
        .collect();
    if let Some(w) = counters.windows(2).find(|w| w[1] != w[0] + 1) {
        // Who lost them: the loop (the recording lacks them too) or the
        // Python subscriber (its buffer overflowed)?
        let held = python(
            r#"
import sys
from astropy.io import fits
k = fits.getdata(sys.argv[1] + "/pol.fits", "POL")["frame_counter"]
lo, hi = int(sys.argv[2]), int(sys.argv[3])
print(sum(1 for x in k if lo < int(x) < hi))
"#,
            &[
                dir.path().to_str().unwrap(),
                &w[0].to_string(),
                &w[1].to_string(),
            ],
        );
        panic!(
            "Python: frame {} follows {}; the FITS recording holds {} of the {} frames between",
            w[1],
            w[0],
            held.trim(),
            w[1] - w[0] - 1
        );
    }
    let received = dir.path().join("python.json");
    std::fs::write(&received, serde_json::to_string(&frames).unwrap()).unwrap();
    let report = python(
        r#"
import sys, json, numpy as np
from astropy.io import fits
rec = fits.getdata(sys.argv[1] + "/pol.fits", "POL")
by_frame = {int(r["frame_counter"]): np.asarray(r["values_nm"], dtype=np.float64) for r in rec}
got = json.load(open(sys.argv[2]))
both = [f for f in got if f["frame_counter"] in by_frame]
assert len(both) > 2500, len(both)
for f in both:
    rms = float(np.sqrt(np.mean(by_frame[f["frame_counter"]] ** 2)))
    assert abs(rms - f["pol_rms_nm"]) <= 1e-9 * max(rms, 1.0), (f, rms)
print(f"{len(both)} frames: the Python subscriber's POL RMS equals the recording's")
"#,
        &[dir.path().to_str().unwrap(), received.to_str().unwrap()],
    );
    println!("{report}");
}

/// A recording is never lost or mixed silently: a second recording into
/// the same directory is refused (npy as FITS) unless --force; two
/// recorders on one directory are refused by its lock; and a link planted
/// where a file will be written is refused, never followed.
#[test]
fn a_recording_is_never_overwritten_interleaved_or_redirected() {
    let _one = serial();
    let prefix = unique_prefix("rec-safe");
    let dir = tempfile::tempdir().unwrap();
    let mut daemon = Process::start(&args(&prefix, &["run"]));
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    let rec =
        |out: &Path, extra: &[&str]| record(&prefix, out, &[&["--service", "pol"], extra].concat());
    let a = dir.path().join("a");
    for format in ["npy", "fits"] {
        let out = a.join(format);
        let (code, log) =
            rec(&out, &["--format", format, "--frames", "200"]).wait(Duration::from_secs(60));
        assert_eq!(code, Some(0), "{log}");
        let (code, log) =
            rec(&out, &["--format", format, "--frames", "200"]).wait(Duration::from_secs(60));
        assert_eq!(code, Some(1), "{format} twice: {log}");
        assert!(log.contains("already holds a recording"), "{log}");
        let (code, log) = rec(&out, &["--format", format, "--frames", "300", "--force"])
            .wait(Duration::from_secs(60));
        assert_eq!(code, Some(0), "{log}");
    }
    // Two recorders on one directory: the second is refused by the lock.
    let b = dir.path().join("b");
    let mut first = rec(&b, &["--format", "npy", "--seconds", "8"]);
    first.wait_for_log("recording", Duration::from_secs(30));
    let (code, log) = rec(&b, &["--format", "npy", "--seconds", "2"]).wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains("in use by another writer"), "{log}");
    let (code, log) = first.wait(Duration::from_secs(60));
    assert_eq!(code, Some(0), "{log}");
    // Links planted where the recorder writes: refused, the victim intact,
    // nothing created through a dangling one.
    let c = dir.path().join("c");
    std::fs::create_dir(&c).unwrap();
    let victim = dir.path().join("victim");
    std::fs::write(&victim, "precious").unwrap();
    std::os::unix::fs::symlink(&victim, c.join("pol.npy")).unwrap();
    let (code, log) =
        rec(&c, &["--format", "npy", "--frames", "100"]).wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    let d = dir.path().join("d");
    std::fs::create_dir(&d).unwrap();
    std::os::unix::fs::symlink(dir.path().join("elsewhere.fits"), d.join("pol.fits")).unwrap();
    let (code, log) = rec(&d, &["--frames", "100"]).wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert!(
        !dir.path().join("elsewhere.fits").exists(),
        "created through a link: {log}"
    );
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}
