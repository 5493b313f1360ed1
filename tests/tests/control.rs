//! Operating the running daemon: the control socket and pwfcctl (mode
//! switches that are bumpless and marked at one frame in the telemetry,
//! settings, permissions, bad input), systemd's notify protocol and the
//! watchdog, and failing safe (an RT panic, a signal during calibration).
//!
//! Short training windows as in tests/tests/service.rs (filters accepted up
//! to 3× the delay's error): these tests exercise the operations, not the optics.

use pwfc_e2e_tests::rows::{read, CommandRow, MetricsRow, PolRow};
use pwfc_e2e_tests::{pwfcctl_path, unique_prefix, Process, SHORT_TRAINING};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixDatagram, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Where a test's daemon lives: a directory others may traverse (the
/// permission test runs pwfcctl as nobody), its socket there, its prefix.
struct Site {
    dir: tempfile::TempDir,
    socket: PathBuf,
    prefix: String,
}

impl Site {
    fn new(test: &str) -> Site {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
        Site {
            socket: dir.path().join("pwfcd.sock"),
            prefix: unique_prefix(test),
            dir,
        }
    }

    /// `pwfcd run` with the short training windows, no timed rebuilds,
    /// `extra` settings and `env`.
    fn start(&self, extra: &[&str], env: &[(&str, &str)]) -> Process {
        let mut args: Vec<String> = [
            format!("service.prefix={}", self.prefix),
            format!("control.socket={}", self.socket.display()),
            "service.camera_buffer_frames=512".into(),
            // Every lost frame fails these tests: step the whole backlog after a
            // VM stall instead of skipping frames older than 8 periods (the
            // default, which the fault test in control.rs keeps).
            "realtime.stale_after_frames=500".into(),
            // And the simulated camera's ring holds as many, so that a stall of its
            // thread delivers its frames late instead of losing them.
            "sim.grabber_ring_frames=500".into(),
            "service.subscriber_buffer_frames=3000".into(),
            "realtime.status_interval_s=1".into(),
            "predictor.rebuild_interval_s=600".into(),
        ]
        .into_iter()
        .chain(SHORT_TRAINING.iter().chain(extra).map(|s| s.to_string()))
        .flat_map(|s| ["--set".to_string(), s])
        .collect();
        args.push("run".into());
        Process::start_with_env(&args, env)
    }
}

fn ctl(socket: &Path, args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(pwfcctl_path())
        .arg("--socket")
        .arg(socket)
        .args(args)
        .output()
        .expect("pwfcctl runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn status(socket: &Path) -> serde_json::Value {
    let (code, out, err) = ctl(socket, &["--json", "status"]);
    assert_eq!(code, 0, "pwfcctl status: {err}");
    serde_json::from_str(&out).unwrap()
}

/// Poll status until `ok` holds (panics with the last status after `timeout`).
fn wait_status(
    socket: &Path,
    timeout: Duration,
    what: &str,
    ok: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        if socket.exists() {
            let (code, out, _) = ctl(socket, &["--json", "status"]);
            if code == 0 {
                let s: serde_json::Value = serde_json::from_str(&out).unwrap();
                if ok(&s) {
                    return s;
                }
                assert!(
                    t0.elapsed() < timeout,
                    "{what}: not after {timeout:?}: {s:#}"
                );
            }
        }
        assert!(
            t0.elapsed() < timeout,
            "{what}: no daemon on {} after {timeout:?}",
            socket.display()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `pwfcctl mode integrator` and `mode predictor` while a recorder runs: the
/// POL's mode field changes at exactly one frame each time (no flapping),
/// and the DM command at each switch moves no more than 1.5× the 99.9th
/// percentile of its frame-to-frame change elsewhere (bumpless). Then `set
/// predictor.mix` reaches the POL frames' m.
#[test]
fn mode_switches_are_bumpless_and_marked_at_one_frame() {
    let _one = serial();
    let site = Site::new("ctl-mode");
    let (socket, prefix, dir) = (&site.socket, &site.prefix, &site.dir);
    let mut daemon = site.start(&[], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    // The first filter goes live by itself (predictor.mix > 0).
    wait_status(
        socket,
        Duration::from_secs(60),
        "the predictor running",
        |s| s["mode_running"] == "predictor",
    );
    let out = dir.path().join("rec");
    let mut recorder = Process::start(&[
        "--set".to_string(),
        format!("service.prefix={prefix}"),
        "record".into(),
        "--format".into(),
        "npy".into(),
        "--no-history".into(),
        "--out".into(),
        out.display().to_string(),
        "--service".into(),
        "pol".into(),
        "--service".into(),
        "commands".into(),
        "--service".into(),
        "metrics".into(),
        "--seconds".into(),
        "9".into(),
    ]);
    recorder.wait_for_log("recording", Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(1500));
    let mut switches = Vec::new();
    for mode in ["integrator", "predictor", "integrator"] {
        let (code, text, err) = ctl(socket, &["--json", "mode", mode]);
        assert_eq!(code, 0, "mode {mode}: {err}");
        let reply: serde_json::Value = serde_json::from_str(&text).unwrap();
        switches.push((mode, reply["from_frame"].as_u64().unwrap()));
        std::thread::sleep(Duration::from_millis(1500));
    }
    let (code, _, err) = ctl(socket, &["set", "predictor.mix", "0.35"]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = ctl(socket, &["mode", "predictor"]);
    assert_eq!(code, 0, "{err}");
    let (code, _) = recorder.wait(Duration::from_secs(30));
    assert_eq!(code, Some(0));
    let pol: Vec<PolRow> = read(&out.join("pol.npy"));
    let commands: Vec<CommandRow> = read(&out.join("commands.npy"));
    let metrics: Vec<MetricsRow> = read(&out.join("metrics.npy"));
    // Every change through the socket is marked in the metrics: 3 mode
    // switches, a set and a mode switch, and the law in force per frame.
    let generations: Vec<u64> = metrics.iter().map(|m| m.settings_generation).collect();
    assert!(generations.windows(2).all(|w| w[1] >= w[0]));
    assert_eq!(
        generations.last().unwrap() - generations[0],
        5,
        "five changes marked"
    );
    assert!(metrics
        .iter()
        .all(|m| m.loop_gain == 0.5 && m.loop_leak == 0.99));
    // Each frame carries the WFS noise the TRS estimated over its last
    // whole second (the loop has run for seconds before the recording):
    // the simulator's 13–15 nm at V = 6.5 (rtc's loop_physics test checks
    // the estimator against the simulator's noise-free slopes).
    let noise: Vec<f32> = metrics.iter().map(|m| m.wfs_noise_nm).collect();
    assert!(
        noise.iter().all(|n| (5.0..40.0).contains(n)),
        "WFS noise in the metrics from {:?} to {:?} nm",
        noise.iter().cloned().fold(f32::INFINITY, f32::min),
        noise.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
    );
    // Transitions of the mode field, as (frame, new mode).
    let transitions: Vec<(u64, u32)> = pol
        .windows(2)
        .filter(|w| w[0].mode != w[1].mode)
        .map(|w| (w[1].frame_counter, w[1].mode))
        .collect();
    println!("switches asked {switches:?}; transitions in the POL {transitions:?}");
    let wanted: Vec<u32> = vec![0, 1, 0, 1];
    assert_eq!(
        transitions.iter().map(|t| t.1).collect::<Vec<_>>(),
        wanted,
        "one transition per switch, none else: {transitions:?}"
    );
    // Each at the frame after the one the daemon named.
    for ((_, asked), (at, _)) in switches.iter().zip(&transitions) {
        assert_eq!(*at, asked + 1, "switch after frame {asked} shows at {at}");
    }
    // The new m is in the POL after the set.
    let last = pol.last().unwrap();
    assert_eq!(
        (last.mode, last.mix),
        (1, 0.35),
        "the POL carries the new m"
    );
    assert!(pol.iter().filter(|r| r.mode == 1).all(|r| r.filter_id > 0));
    // Bumpless: the command's frame-to-frame change at the switches.
    let step = |a: &CommandRow, b: &CommandRow| -> f64 {
        a.actuators_nm
            .iter()
            .zip(&b.actuators_nm)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let at_switch: std::collections::HashSet<u64> = transitions.iter().map(|t| t.0).collect();
    let mut elsewhere: Vec<f64> = Vec::new();
    let mut switching: Vec<f64> = Vec::new();
    for w in commands.windows(2) {
        if w[1].frame_counter != w[0].frame_counter + 1 {
            continue;
        }
        let d = step(&w[0], &w[1]);
        if at_switch.contains(&w[1].frame_counter) {
            switching.push(d);
        } else {
            elsewhere.push(d);
        }
    }
    elsewhere.sort_by(|a, b| a.total_cmp(b));
    let p999 = elsewhere[(elsewhere.len() as f64 * 0.999) as usize];
    println!(
        "command change at the switches {switching:?} nm; 99.9th percentile elsewhere {p999:.1} nm"
    );
    assert_eq!(switching.len(), transitions.len());
    // A switch is an ordinary frame of one law or the other, so its change
    // may land in the tail by chance (a CI run on 2026-12-17 saw 554 nm
    // against a 99.9th percentile of 518 nm): the bound is 1.5× that
    // percentile. A bump, a controller starting from a state not the
    // loop's, moves the command by the order of the command itself, which
    // the second assertion checks lies far above the bound.
    let bound = 1.5 * p999;
    let mut norms: Vec<f64> = commands
        .iter()
        .map(|c| {
            c.actuators_nm
                .iter()
                .map(|&x| (x as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    norms.sort_by(|a, b| a.total_cmp(b));
    let median_norm = norms[norms.len() / 2];
    println!("bound {bound:.1} nm; median command norm {median_norm:.1} nm");
    assert!(
        switching.iter().all(|&d| d <= bound),
        "a bump: {switching:?} against {bound} (1.5× the 99.9th percentile elsewhere)"
    );
    assert!(
        bound < 0.5 * median_norm,
        "the bound {bound} nm is too loose to see a bump in commands of {median_norm} nm"
    );
    // The new m needs a new K (g(1−m)R + g·m·F₀R): the gain thread made it
    // off the RT thread, which installed it and commands by the one matrix
    // again (without it every frame would take the two products; frames
    // overtaken after a stall of this VM take none, so half is the bound).
    let (a, b) = (status(socket), {
        std::thread::sleep(Duration::from_secs(2));
        status(socket)
    });
    let n = |s: &serde_json::Value, k: &str| s[k].as_u64().unwrap_or_else(|| panic!("{k}: {s:#}"));
    let frames = n(&b, "frame") - n(&a, "frame");
    let one_matrix = n(&b, "one_matrix_frames") - n(&a, "one_matrix_frames");
    println!("{one_matrix} of {frames} frames by the one matrix after the set");
    assert!(
        one_matrix as f64 >= 0.5 * frames as f64 && frames > 1000,
        "{one_matrix} of {frames} frames by the one matrix after the set"
    );
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("control socket: mode changed uid="),
        "changes are logged with the peer's uid"
    );
    assert!(
        log.contains("key=\"predictor.mix\" old=Some(Number(0.3)) new=Some(Number(0.35))"),
        "{log}"
    );
    assert!(!socket.exists(), "the socket is removed at exit");
}

/// A peer that is not an operator reads status and is refused `set` (exit 4),
/// and the refusal is logged. The test runs pwfcctl as the user nobody when it
/// runs as root (setuid); as another user it cannot, and says so.
#[test]
fn a_peer_that_is_not_an_operator_reads_but_cannot_change_the_loop() {
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 {
        println!(
            "skipped: running pwfcctl under another uid needs root (this test runs as uid {})",
            unsafe { libc::getuid() }
        );
        return;
    }
    let _one = serial();
    let site = Site::new("ctl-perm");
    let socket = &site.socket;
    let mut daemon = site.start(&["control.socket_mode=\"0666\""], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let as_nobody = |args: &[&str]| {
        use std::os::unix::process::CommandExt;
        let out = std::process::Command::new(pwfcctl_path())
            .arg("--socket")
            .arg(socket)
            .args(args)
            .uid(65534)
            .gid(65534)
            .output()
            .expect("pwfcctl runs as nobody");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, out, err) = as_nobody(&["status"]);
    assert_eq!(code, Some(0), "nobody reads status: {err}");
    assert!(out.contains("mode"), "{out}");
    let (code, _, err) = as_nobody(&["set", "loop.gain", "0.4"]);
    assert_eq!(code, Some(4), "nobody is refused set: {err}");
    assert!(err.contains("may read but not change"), "{err}");
    let (code, _, _) = as_nobody(&["mode", "integrator"]);
    assert_eq!(code, Some(4));
    // The daemon's own user (root here) still may.
    let (code, _, err) = ctl(socket, &["set", "loop.gain", "0.4"]);
    assert_eq!(code, 0, "{err}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0));
    assert!(
        log.contains("refused a change from a peer that is not an operator uid=65534"),
        "{log}"
    );
}

fn connect(socket: &Path) -> UnixStream {
    let s = UnixStream::connect(socket).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s
}

fn exchange(s: &mut UnixStream, line: &[u8]) -> serde_json::Value {
    s.write_all(line).unwrap();
    let mut r = BufReader::new(s.try_clone().unwrap());
    let mut reply = String::new();
    r.read_line(&mut reply).unwrap();
    serde_json::from_str(&reply).unwrap_or_else(|e| panic!("{reply:?}: {e}"))
}

/// Every bad input gets an error reply or a closed connection, and neither
/// the loop nor other clients notice: malformed JSON, unknown commands and
/// keys, wrong types, non-finite and out-of-range values, a line over
/// 64 KiB, a half-written line, a subscriber that never reads, 100 idle
/// connections and a connect/disconnect storm.
#[test]
fn bad_input_on_the_socket_never_disturbs_the_loop() {
    let _one = serial();
    let site = Site::new("ctl-bad");
    let socket = &site.socket;
    let mut daemon = site.start(&[], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let before = wait_status(socket, Duration::from_secs(30), "frames", |s| {
        s["frame"].as_u64() > Some(0)
    });
    let mut s = connect(socket);
    let cases: &[(&[u8], &str)] = &[
        (b"{not json\n", "malformed"),
        (b"[1,2,3]\n", "malformed"),
        (b"{\"v\":1,\"id\":1,\"cmd\":\"launch\"}\n", "bad_request"),
        (b"{\"v\":9,\"id\":2,\"cmd\":\"status\"}\n", "version"),
        (
            b"{\"v\":1,\"id\":3,\"cmd\":\"set\",\"key\":\"predictor.mix\",\"value\":\"lots\"}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":4,\"cmd\":\"set\",\"key\":\"predictor.mix\",\"value\":7}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":5,\"cmd\":\"set\",\"key\":\"predictor.mix\",\"value\":NaN}\n",
            "malformed",
        ),
        (
            b"{\"v\":1,\"id\":6,\"cmd\":\"set\",\"key\":\"predictor.mix\",\"value\":1e999}\n",
            "malformed",
        ),
        (
            b"{\"v\":1,\"id\":7,\"cmd\":\"set\",\"key\":\"no.such\",\"value\":1}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":8,\"cmd\":\"set\",\"key\":\"sim.seed\",\"value\":1}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":9,\"cmd\":\"set\",\"key\":\"loop.gain\",\"value\":[1]}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":10,\"cmd\":\"get\",\"key\":\"no.such\"}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":11,\"cmd\":\"mode\",\"mode\":\"open\"}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":12,\"cmd\":\"subscribe\",\"rate_hz\":0}\n",
            "invalid_value",
        ),
        (
            b"{\"v\":1,\"id\":13,\"cmd\":\"status\",\"extra\":true}\n",
            "bad_request",
        ),
        (
            b"{\"v\":1,\"id\":14,\"cmd\":\"load-filter\",\"path\":\"/nonexistent/f\"}\n",
            "failed",
        ),
    ];
    for (line, code) in cases {
        let r = exchange(&mut s, line);
        assert_eq!(r["ok"], false, "{}", String::from_utf8_lossy(line));
        assert_eq!(
            r["error"]["code"],
            *code,
            "{}: {r}",
            String::from_utf8_lossy(line)
        );
        assert!(!r["error"]["message"].as_str().unwrap().is_empty());
    }
    // The same connection still serves a good request.
    let r = exchange(
        &mut s,
        b"{\"v\":1,\"id\":99,\"cmd\":\"get\",\"key\":\"predictor.mix\"}\n",
    );
    assert_eq!(
        (r["id"].as_u64(), r["result"]["value"].as_f64()),
        (Some(99), Some(0.3))
    );
    // A line over 64 KiB: an error, then the connection closes.
    let mut long = connect(socket);
    let mut big = vec![b'x'; 70 * 1024];
    big.push(b'\n');
    let _ = long.write_all(&big);
    let mut text = String::new();
    let _ = long.read_to_string(&mut text);
    assert!(text.contains("longer than 65536 bytes"), "{text}");
    // Half a line, then gone.
    let mut half = connect(socket);
    half.write_all(b"{\"v\":1,\"id\":1,\"cmd\":\"sta").unwrap();
    drop(half);
    // A subscriber at 50 Hz that never reads, 100 idle connections, a storm.
    let mut deaf = connect(socket);
    deaf.write_all(b"{\"v\":1,\"id\":1,\"cmd\":\"subscribe\",\"rate_hz\":50}\n")
        .unwrap();
    let idle: Vec<UnixStream> = (0..100).map(|_| connect(socket)).collect();
    for _ in 0..300 {
        drop(UnixStream::connect(socket).unwrap());
    }
    std::thread::sleep(Duration::from_secs(4));
    // Everyone else is served, and the loop ran on without losing a frame.
    let after = status(socket);
    drop(idle);
    drop(deaf);
    let frames = after["frame"].as_u64().unwrap() - before["frame"].as_u64().unwrap();
    println!(
        "{frames} frames during the abuse; lost {}",
        after["frames_lost"]
    );
    assert!(frames > 1000, "the loop ran on");
    assert_eq!(after["frames_lost"], 0);
    assert_eq!(
        after["settings"]["predictor.mix"], 0.3,
        "no bad set took effect"
    );
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}

/// pwfcd under a NOTIFY_SOCKET of the test's own: READY=1, STATUS=, and
/// WATCHDOG=1 every half watchdog period; the pings stop when the RT
/// thread is stalled on purpose (PWFC_TEST_FAULT=rt-stall@N).
#[test]
fn systemd_sees_ready_status_and_a_watchdog_that_stops_with_the_loop() {
    let _one = serial();
    let site = Site::new("ctl-notify");
    let notify = site.dir.path().join("notify");
    let listener = UnixDatagram::bind(&notify).unwrap();
    listener
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let stall_after = "6000";
    let daemon = site.start(
        &[],
        &[
            ("NOTIFY_SOCKET", notify.to_str().unwrap()),
            ("WATCHDOG_USEC", "400000"),
            ("PWFC_TEST_FAULT", &format!("rt-stall@{stall_after}")),
        ],
    );
    let t0 = Instant::now();
    let mut messages: Vec<(f64, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(40) {
        if let Ok(n) = listener.recv(&mut buf) {
            messages.push((
                t0.elapsed().as_secs_f64(),
                String::from_utf8_lossy(&buf[..n]).into(),
            ));
        }
        let stalled_for = messages
            .iter()
            .rev()
            .find(|m| m.1.contains("WATCHDOG=1"))
            .map(|m| t0.elapsed().as_secs_f64() - m.0);
        if messages.iter().any(|m| m.1.contains("READY=1")) && stalled_for.is_some_and(|s| s > 2.5)
        {
            break;
        }
    }
    let ready = messages
        .iter()
        .find(|m| m.1.contains("READY=1"))
        .expect("READY=1")
        .0;
    let pings: Vec<f64> = messages
        .iter()
        .filter(|m| m.1.contains("WATCHDOG=1"))
        .map(|m| m.0)
        .collect();
    let status = messages
        .iter()
        .find(|m| m.1.starts_with("STATUS="))
        .expect("STATUS=");
    println!(
        "READY at {ready:.1} s; {} pings, last at {:.1} s; {}",
        pings.len(),
        pings.last().unwrap_or(&0.0),
        status.1
    );
    assert!(
        status.1.contains("Hz") && status.1.contains("residual"),
        "{}",
        status.1
    );
    assert!(
        pings.len() >= 3,
        "periodic pings before the stall: {pings:?}"
    );
    for w in pings.windows(2) {
        assert!(
            w[1] - w[0] < 0.45,
            "pings every half period (0.2 s), at most a little late: {pings:?}"
        );
    }
    let last = *pings.last().unwrap();
    assert!(
        t0.elapsed().as_secs_f64() - last > 2.5,
        "the pings stopped with the loop"
    );
    // Stalled, not "closed at 0 Hz": systemd's STATUS=, the status table
    // and the log line all say the real-time thread stopped.
    assert!(
        messages.iter().any(|m| m.1.starts_with("STATUS=STALLED")),
        "no STATUS= says STALLED: {messages:?}"
    );
    let (code, table, err) = ctl(&site.socket, &["status"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains("loop             STALLED: the real-time thread has not run"),
        "{table}"
    );
    // The hung thread sends nothing more: the camera side flattens the
    // mirror after its command timeout, once.
    let s = self::status(&site.socket);
    assert_eq!(s["camera"]["mirror_flattened_idle"], 1, "{s:#}");
    std::thread::sleep(Duration::from_millis(1200));
    let (code, log) = daemon.stop();
    assert!(log.contains("heartbeat stopped"), "{log}");
    assert!(
        log.contains("no DM command for 500 ms (the loop's pwfcd hung or was killed): the mirror is flattened"),
        "{log}"
    );
    assert!(
        log.contains("the real-time thread has not run for")
            && !log.contains("no frames from the camera"),
        "the log blames the camera for a hung real-time thread: {log}"
    );
    assert_eq!(code, Some(0), "a stop request still ends it cleanly: {log}");
}

/// Start a daemon with `fault` injected, wait for `injected` in its log and
/// assert that it exits 1 within a second of it, saying `says`.
fn assert_fault_exits_non_zero_within_a_second(
    name: &str,
    fault: &str,
    injected: &str,
    says: &str,
) {
    let _one = serial();
    let site = Site::new(name);
    let mut daemon = site.start(&[], &[("PWFC_TEST_FAULT", fault)]);
    daemon.wait_for_log(injected, Duration::from_secs(60));
    let t0 = Instant::now();
    let (code, log) = daemon.wait(Duration::from_secs(10));
    let took = t0.elapsed();
    println!(
        "exited {code:?} {:.0} ms after the panic",
        took.as_secs_f64() * 1e3
    );
    assert_eq!(code, Some(1), "{log}");
    assert!(took < Duration::from_secs(1), "{took:?}");
    assert!(log.contains(says), "{log}");
}

/// A panic on the RT thread: logged, the mirror flattened, and the daemon
/// exits non-zero within a second (so Restart=on-failure acts).
#[test]
fn a_panic_on_the_rt_thread_exits_non_zero_within_a_second() {
    assert_fault_exits_non_zero_within_a_second(
        "ctl-panic",
        "rt-panic@3000",
        "rt-panic after 3000 frames",
        "the mirrors were flattened",
    );
}

/// A panic on the camera thread ends the daemon too, non-zero and within a
/// second, instead of leaving it running behind a loop with no frames.
#[test]
fn a_panic_on_the_camera_thread_exits_non_zero_within_a_second() {
    assert_fault_exits_non_zero_within_a_second(
        "ctl-campanic",
        "camera-panic@3000",
        "camera-panic after 3000 frames",
        "fatal: the camera thread failed",
    );
}

/// save-filter writes the filter in service; load-filter validates a file
/// on live POL (its own score is not trusted) and puts it in service under
/// a new id; a file that is not a filter is refused with its name.
#[test]
fn a_saved_filter_loads_back_after_validation_on_live_pol() {
    let _one = serial();
    let site = Site::new("ctl-files");
    let mut daemon = site.start(&[], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let first = wait_status(&site.socket, Duration::from_secs(60), "a filter", |s| {
        s["filter"]["id"].as_u64().is_some()
    })["filter"]["id"]
        .as_u64()
        .unwrap();
    let saved = site.dir.path().join("saved");
    let (code, _, err) = ctl(&site.socket, &["save-filter", saved.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    for ext in [".npy", ".bias.npy", ".json"] {
        assert!(
            site.dir.path().join(format!("saved{ext}")).exists(),
            "saved{ext}"
        );
    }
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(site.dir.path().join("saved.json")).unwrap())
            .unwrap();
    assert_eq!(meta["id"].as_u64(), Some(first));
    let (code, out, err) = ctl(&site.socket, &["load-filter", saved.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(
        out.contains("loaded filter validated") && out.contains("on live POL"),
        "{out}"
    );
    let s = wait_status(
        &site.socket,
        Duration::from_secs(10),
        "the loaded filter",
        |s| s["filter"]["id"].as_u64() > Some(first),
    );
    assert_eq!(s["mode_running"], "predictor");
    let junk = site.dir.path().join("junk.json");
    std::fs::write(&junk, "{}").unwrap();
    let (code, _, err) = ctl(&site.socket, &["load-filter", junk.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(err.contains("junk.json"), "{err}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("loaded filter renumbered for this daemon"),
        "{log}"
    );
}

/// The loop-health supervisor in the service: on a mirror whose stroke
/// (500 nm) the atmosphere exceeds, every predictor window clips more
/// actuators than supervisor.max_clipped_actuators = 0 allows, so the
/// first filter is taken out of service after settle + one window; status
/// says why, the integrator runs while the predictor stays requested, and
/// `pwfcctl mode predictor` re-admits the filter, which is judged (and
/// reverted) again.
#[test]
fn the_supervisor_takes_a_degrading_filter_out_and_the_operator_can_readmit_it() {
    let _one = serial();
    let site = Site::new("ctl-supervisor");
    let mut daemon = site.start(
        &[
            "supervisor.enabled=true",
            "sim.dm.stroke_nm=500",
            "supervisor.max_clipped_actuators=0",
            "supervisor.window_frames=300",
        ],
        &[],
    );
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let s = wait_status(
        &site.socket,
        Duration::from_secs(90),
        "the supervisor's first revert",
        |s| s["supervisor"]["reverts"].as_u64() >= Some(1),
    );
    let id = s["supervisor"]["vetoed_filter"]
        .as_u64()
        .expect("a vetoed filter");
    let s = wait_status(
        &site.socket,
        Duration::from_secs(5),
        "the integrator running",
        |s| s["mode_running"] == "integrator",
    );
    assert_eq!(s["mode_requested"], "predictor", "{s:#}");
    let reason = s["mode_reason"].as_str().unwrap_or_default();
    assert!(
        reason.contains("loop-health supervisor")
            && reason.contains(&format!("filter {id}"))
            && reason.contains("stroke limit"),
        "{reason}"
    );
    let (code, table, _) = ctl(&site.socket, &["status"]);
    assert_eq!(code, 0);
    assert!(
        table.contains(&format!("filter {id} out of service")),
        "{table}"
    );
    // The operator re-admits it: it predicts again, and is judged again.
    let (code, out, err) = ctl(&site.socket, &["mode", "predictor"]);
    assert_eq!(code, 0, "{out}{err}");
    wait_status(
        &site.socket,
        Duration::from_secs(5),
        "the predictor re-admitted",
        |s| s["mode_running"] == "predictor",
    );
    wait_status(
        &site.socket,
        Duration::from_secs(30),
        "a second revert",
        |s| s["supervisor"]["reverts"].as_u64() >= Some(2) && s["mode_running"] == "integrator",
    );
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains(&format!("loop-health supervisor: filter {id} reverted")),
        "{log}"
    );
}

/// The filter worker losing a POL frame every 1 500 (`PWFC_TEST_FAULT=
/// pol-gap@1500`) still builds: its 4 000-frame window holds three or four
/// gap-free segments, the filter is trained on their samples (fewer than
/// the 3 000 training frames, more than the longest segment alone), and
/// status counts the gaps.
#[test]
fn lost_pol_frames_cost_samples_not_the_training_window() {
    let _one = serial();
    let site = Site::new("ctl-gaps");
    let mut daemon = site.start(&[], &[("PWFC_TEST_FAULT", "pol-gap@1500")]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let s = wait_status(&site.socket, Duration::from_secs(90), "a filter", |s| {
        s["filter"]["id"].as_u64().is_some()
    });
    let f = &s["filter"];
    let (samples, segments) = (
        f["training_frames"].as_u64().unwrap(),
        f["training_segments"].as_u64().unwrap(),
    );
    println!(
        "filter trained on {samples} samples from {segments} segments; {} POL gaps so far",
        s["worker"]["pol_gaps"]
    );
    assert!((2..=4).contains(&segments), "{f:#}");
    assert!(samples > 1500 && samples < 3000, "{f:#}");
    assert!(
        s["worker"]["pol_gaps"].as_u64() >= Some(2),
        "{:#}",
        s["worker"]
    );
    assert_eq!(
        s["worker"]["rejected"].as_u64(),
        Some(0),
        "{:#}",
        s["worker"]
    );
    let (code, table, _) = ctl(&site.socket, &["status"]);
    assert_eq!(code, 0);
    assert!(table.contains("gap-free segments"), "{table}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("training leaves out the samples that cross them"),
        "{log}"
    );
}

/// SIGTERM during calibration ends the daemon cleanly (exit 0) at once;
/// SIGUSR1 then never kills it.
#[test]
fn sigterm_during_calibration_exits_zero_and_sigusr1_never_kills() {
    let _one = serial();
    let site = Site::new("ctl-calib");
    let mut daemon = site.start(&["reconstructor.frames_per_poke=40"], &[]);
    daemon.wait_for_log("simulated AO system ready", Duration::from_secs(60));
    daemon.signal(libc::SIGUSR1);
    std::thread::sleep(Duration::from_millis(300));
    daemon.signal(libc::SIGTERM);
    let t0 = Instant::now();
    let (code, log) = daemon.wait(Duration::from_secs(10));
    assert_eq!(code, Some(0), "{log}");
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    assert!(log.contains("SIGUSR1: no filter worker yet"), "{log}");
    assert!(log.contains("stopped during calibration"), "{log}");
    assert!(
        !log.contains("loop closed"),
        "it stopped before closing the loop: {log}"
    );
}

/// `systemd-analyze verify` accepts the unit, where the tool exists.
#[test]
fn the_systemd_unit_verifies() {
    let unit = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/pwfcd.service");
    let Ok(out) = std::process::Command::new("systemd-analyze")
        .arg("verify")
        .arg(&unit)
        .env("SYSTEMD_LOG_LEVEL", "warning")
        .output()
    else {
        println!("skipped: systemd-analyze is not installed here");
        return;
    };
    let err = String::from_utf8_lossy(&out.stderr);
    // The binary path and the user exist only once installed; everything else must pass.
    let problems: Vec<&str> = err
        .lines()
        .filter(|l| {
            !l.contains("/usr/local/bin/pwfcd") && !l.contains("User") && !l.trim().is_empty()
        })
        .collect();
    assert!(problems.is_empty(), "{err}");
    // The unit's hardening: systemd's own exposure score, at most 2.0 ("OK";
    // 9.5 "UNSAFE" without the hardening lines).
    let out = std::process::Command::new("systemd-analyze")
        .args(["security", "--offline=true"])
        .arg(&unit)
        .output()
        .expect("systemd-analyze runs");
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    let score: f64 = text
        .lines()
        .find_map(|l| l.split("exposure level for pwfcd.service:").nth(1))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in:\n{text}"));
    println!("systemd-analyze security: {score}");
    assert!(score <= 2.0, "exposure {score}:\n{text}");
}

/// `pwfcctl experiment onoff` on the running daemon: the paper's report
/// (Table 1 as Markdown and JSON, every frame as CSV, the figures) from
/// blocks switched through the socket, each frame filed under the
/// controller its telemetry says ran it; the daemon's mode and its
/// automatic rebuilds are given back afterwards. Blocks longer than the
/// daemon's idle timeout (1 s here, 3 s blocks) find the connection closed
/// and connect again (plumbing::client::Client::call).
#[test]
fn the_live_onoff_experiment_writes_the_papers_report() {
    let _one = serial();
    let site = Site::new("ctl-onoff");
    let mut daemon = site.start(&["control.idle_timeout_s=1"], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let out = site.dir.path().join("onoff");
    let run = std::process::Command::new(pwfcctl_path())
        .args([
            "--socket",
            site.socket.to_str().unwrap(),
            "--prefix",
            &site.prefix,
        ])
        .args([
            "experiment",
            "onoff",
            "--blocks",
            "4",
            "--block-seconds",
            "3",
            "--discard",
            "100",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for f in [
        "frames.csv",
        "summary.md",
        "summary.json",
        "histogram.png",
        "timeseries.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let table = summary["table"].as_array().unwrap();
    assert_eq!(table[0]["controller"], "predictor");
    assert_eq!(table[1]["controller"], "integrator");
    assert_eq!(table[0]["m"], 0.3);
    let live = &summary["live"];
    assert_eq!(live["switch_frames"].as_array().unwrap().len(), 4);
    // Every frame is in the CSV under the controller the telemetry names,
    // and the first 100 after each of the 4 switches are flagged.
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(lines.len() as u64, live["frames"].as_u64().unwrap());
    let count = |what: &str| {
        lines
            .iter()
            .filter(|l| l.split(',').nth(2) == Some(what))
            .count()
    };
    let kept = |i: usize| table[i]["frames"].as_u64().unwrap() as usize;
    assert_eq!(count("predictor") + count("integrator"), lines.len());
    assert_eq!(
        kept(0) + kept(1) + 400,
        lines.len(),
        "100 discarded after each switch"
    );
    assert!(kept(0) > 1000 && kept(1) > 1000, "{table:?}");
    assert!(
        lines
            .iter()
            .filter(|l| l.split(',').nth(2) == Some("predictor"))
            .all(|l| l.split(',').nth(7) != Some("0")),
        "predictor frames carry their filter id"
    );
    assert!(
        stdout.contains("| predictor |") && stdout.contains("Hz of the nominal 1000 Hz"),
        "{stdout}"
    );
    // Given back: the predictor requested (as before, m > 0), rebuilds thawed.
    let s = status(&site.socket);
    assert_eq!(s["mode_requested"], "predictor");
    assert_eq!(s["worker"]["frozen"], false);
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("automatic rebuilds frozen") && log.contains("automatic rebuilds thawed"),
        "{log}"
    );
}

/// Faults of the camera, the mirror and the RT thread, injected together
/// (`PWFC_TEST_FAULT`), each with its response:
/// - a frame sent twice is stepped once (counted; nothing lost);
/// - a 50 ms stall of the RT thread: the frames older than
///   realtime.stale_after_frames (30 here, 100 by default) are skipped
///   (counted, and as lost frames), the younger ones observed, the newest
///   commanded;
/// - a dead subaperture reads as dark (its slopes zero), counted each frame;
/// - a hot pixel at full scale is counted (status, frame by frame): a
///   saturated pixel pulls its subaperture's centre of gravity, and a
///   saturated star is degraded but still measured, so nothing is dropped;
/// - a stuck actuator: the loop goes on correcting around it (Strehl(K)
///   stays near the healthy loop's 0.86);
/// - camera timestamps 10 s ahead: replaced by the receive time (counted
///   frame by frame), so deadlines are still measured on this clock;
/// - a 20 ms stall of the camera thread: the exposures it missed come late,
///   in a burst, none lost (sim.after_stall = "burst"), counted in status.
#[test]
fn injected_faults_get_their_defined_responses() {
    let _one = serial();
    let site = Site::new("ctl-faults");
    let faults = "repeat-frame@700,rt-pause@3000,dead-subaperture@100,stuck-actuator@174,hot-pixel@50,timestamp-jump@8000,camera-stall@2000";
    let mut daemon = site.start(
        &["realtime.stale_after_frames=30"],
        &[("PWFC_TEST_FAULT", faults)],
    );
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    // The camera counter went on through calibration: count from here.
    let first = wait_status(&site.socket, Duration::from_secs(10), "a frame", |s| {
        s["frame"].as_u64() > Some(0)
    })["frame"]
        .as_u64()
        .unwrap();
    let before_jump = wait_status(&site.socket, Duration::from_secs(30), "4500 frames", |s| {
        s["frame"].as_u64() > Some(first + 4500)
    });
    let s = wait_status(&site.socket, Duration::from_secs(30), "11000 frames", |s| {
        s["frame"].as_u64() > Some(first + 11000)
    });
    println!(
        "repeated {} | skipped {} of {} lost | dark subapertures {} | Strehl(K) {} | bad timestamps {} | misses {} before the jump, {} at frame {}",
        s["frames_repeated"],
        s["frames_skipped"],
        s["frames_lost"],
        s["dark_subapertures"],
        s["strehl_k_median"],
        s["timestamp_faults"],
        before_jump["deadline_misses"],
        s["deadline_misses"],
        s["frame"]
    );
    let n = |k: &str| s[k].as_u64().unwrap_or_else(|| panic!("{k}: {s:#}"));
    // One frame in 700 of the 11 000 at least was sent twice.
    assert!(n("frames_repeated") >= 12, "{s:#}");
    assert_eq!(n("frames_lost"), n("frames_skipped"), "{s:#}");
    // 50 ms at 1 kHz less the 30 frames young enough to observe: at least
    // 12 (this VM's own stalls skip more), and those 30 observed, not lost.
    assert!(n("frames_skipped") >= 12, "{s:#}");
    assert!(n("frames_overtaken") >= 25, "{s:#}");
    assert!(n("dark_subapertures") >= 1, "{s:#}");
    // The hot pixel in every frame (the star itself saturates none at the
    // default EM gain).
    assert_eq!(n("saturated_pixels"), 1, "{s:#}");
    assert!(n("frames_saturated") + 200 >= n("frame") - first, "{s:#}");
    assert!(s["strehl_k_median"].as_f64() > Some(0.6), "{s:#}");
    // Every frame from the camera's 8000th on had its timestamp replaced
    // (the camera starts before `first`, by up to a second or two here).
    assert!(
        n("timestamp_faults") + 2500 >= n("frame") - first - 8000,
        "{s:#}"
    );
    assert_eq!(before_jump["timestamp_faults"].as_u64(), Some(0));
    // Deadlines are still measured: a timestamp 10 s ahead taken as it
    // came would make every frame look on time. (How many miss depends on
    // this VM's load, so only that some still do is asserted where any did.)
    let misses_after = n("deadline_misses") - before_jump["deadline_misses"].as_u64().unwrap();
    if before_jump["deadline_misses"].as_u64() > Some(100) {
        assert!(misses_after > 0, "no miss after the jump: {s:#}");
    }
    // The camera's 20 ms stall: its ≈ 19 missed exposures made late and
    // delivered in a burst (the ring of 500 loses none), live in status.
    let camera = &s["camera"];
    assert!(camera["frames_burst"].as_u64() >= Some(18), "{s:#}");
    assert_eq!(camera["frames_lost"].as_u64(), Some(0), "{s:#}");
    let (code, table, _) = ctl(&site.socket, &["status"]);
    assert_eq!(code, 0);
    assert!(table.contains("repeated frames"), "{table}");
    assert!(table.contains("delivered in bursts"), "{table}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(!log.contains("does not know"), "{log}");
}

/// A connection that sends nothing is closed after control.idle_timeout_s
/// with the reason; and peers that may only read cannot take the slots kept
/// for operators (control.operator_slots): with 8 of them held by nobody,
/// root's pwfcctl still gets its status. The second part needs another uid:
/// it runs when the suite runs as root and says why it skipped otherwise.
#[test]
fn idle_connections_time_out_and_readers_cannot_lock_the_operators_out() {
    let _one = serial();
    let site = Site::new("ctl-slots");
    let socket = &site.socket;
    let mut daemon = site.start(
        &[
            "control.socket_mode=\"0666\"",
            "control.max_clients=8",
            "control.operator_slots=4",
            "control.idle_timeout_s=2",
        ],
        &[],
    );
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    let mut idle = UnixStream::connect(socket).unwrap();
    idle.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let t0 = Instant::now();
    let mut said = String::new();
    let _ = idle.read_to_string(&mut said);
    assert!(said.contains("no request for 2 s"), "{said:?}");
    assert!(t0.elapsed() < Duration::from_secs(6), "{:?}", t0.elapsed());
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 || !Path::new("/usr/bin/python3").exists() {
        println!("skipped the operator slots: holding connections as another uid needs root and /usr/bin/python3");
        let _ = daemon.stop();
        return;
    }
    use std::os::unix::process::CommandExt;
    // nobody opens 8 connections and holds them: 4 are served, 4 refused.
    let mut holder = std::process::Command::new("/usr/bin/python3")
        .arg("-c")
        .arg(
            "import socket,sys,time\n\
             s=[socket.socket(socket.AF_UNIX) for _ in range(8)]\n\
             [x.connect(sys.argv[1]) for x in s]\n\
             time.sleep(0.5)\n\
             refused=0\n\
             for x in s:\n\
             \x20   x.setblocking(False)\n\
             \x20   try:\n\
             \x20       refused+=b'kept for operators' in x.recv(4096)\n\
             \x20   except BlockingIOError:\n\
             \x20       pass\n\
             print('refused', refused, flush=True)\n\
             time.sleep(1.2)\n",
        )
        .arg(socket)
        .uid(65534)
        .gid(65534)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3 runs as nobody");
    std::thread::sleep(Duration::from_millis(800));
    let (code, out, err) = ctl(socket, &["status"]);
    assert_eq!(
        code, 0,
        "root's status while nobody holds the readers' slots: {err}"
    );
    assert!(out.contains("prefix"), "{out}");
    let mut printed = String::new();
    holder
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut printed)
        .unwrap();
    let _ = holder.wait();
    assert!(printed.contains("refused 4"), "{printed}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
    assert!(
        log.contains("refused a connection (the clients' slots are full)"),
        "{log}"
    );
}

/// SIGHUP and SIGUSR2 are logged and ignored (the loop runs on), and
/// `pwfcctl shutdown` gets its reply before the daemon stops cleanly.
#[test]
fn sighup_and_sigusr2_are_ignored_and_shutdown_replies_first() {
    let _one = serial();
    let site = Site::new("ctl-signals");
    let mut daemon = site.start(&[], &[]);
    daemon.wait_for_log("control socket ready", Duration::from_secs(60));
    daemon.signal(libc::SIGHUP);
    daemon.signal(libc::SIGUSR2);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(daemon.exited().is_none(), "{}", daemon.log_so_far());
    let log = daemon.log_so_far();
    assert!(log.contains("SIGHUP: ignored"), "{log}");
    assert!(log.contains("SIGUSR2: ignored"), "{log}");
    let (code, out, err) = ctl(&site.socket, &["shutdown"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(
        out.contains("stopping"),
        "the reply came before the stop: {out}{err}"
    );
    let (code, log) = daemon.wait(Duration::from_secs(30));
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("stopped cleanly"), "{log}");
}

/// The control socket's directory must be the daemon user's and not
/// writable by every user: one another user prepared (as /tmp/pwfc-UID can
/// be, before the daemon starts) is refused with the reason, so nobody can
/// put a server of their own where pwfcctl connects.
#[test]
fn a_socket_directory_another_user_prepared_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let _one = serial();
    let site = Site::new("ctl-sockdir");
    let open = site.dir.path().join("open");
    std::fs::create_dir(&open).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o777)).unwrap();
    let socket = format!("control.socket={}", open.join("x.sock").display());
    let daemon = site.start(&[socket.as_str()], &[]);
    let (code, log) = daemon.wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains("is writable by every user"), "{log}");
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 {
        println!("skipped the other user's directory: chown needs root");
        return;
    }
    let theirs = site.dir.path().join("theirs");
    std::fs::create_dir(&theirs).unwrap();
    std::fs::set_permissions(&theirs, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::os::unix::fs::chown(&theirs, Some(65534), Some(65534)).unwrap();
    let socket = format!("control.socket={}", theirs.join("x.sock").display());
    let daemon = site.start(&[socket.as_str()], &[]);
    let (code, log) = daemon.wait(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{log}");
    assert!(log.contains("belongs to uid 65534"), "{log}");
}
