//! `pwfcd web`, the browser view, against a running daemon: what the page
//! and its API say matches `pwfcctl status`; the traces come from the full
//! metrics stream; a change needs the operator credential, a POST and this
//! view's origin; bad requests are answered and the loop never notices.
//! The browser itself: tests/python/browser_test.py, run by scripts/test.sh.

use pwfc_e2e_tests::{pwfcctl_path, unique_prefix, Process, SHORT_TRAINING};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};

const TOKEN: &str = "a-test-credential-0123456789";

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A daemon and its web view with the test's credential.
struct Site {
    daemon: Process,
    web: Process,
    /// The view's address.
    addr: String,
    socket: std::path::PathBuf,
    /// The daemon's settings (as --set pairs).
    base: Vec<String>,
    dir: tempfile::TempDir,
}

/// `pwfcd web` on a free loopback port with the daemon's settings and
/// `token_file` as its credential.
fn start_view(base: &[String], token_file: &Path) -> Process {
    // The on/off experiment the page shows: one of docs/results, copied
    // beside the credential (a directory of this user's own).
    let onoff = token_file.parent().unwrap().join("onoff");
    if !onoff.exists() {
        let from = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../docs/results/onoff-vs-best-classical-2026-12-22");
        std::fs::create_dir(&onoff).unwrap();
        for f in ["summary.md", "timeseries.png", "histogram.png"] {
            std::fs::copy(from.join(f), onoff.join(f)).unwrap();
        }
    }
    let tail = [
        "--set".to_string(),
        format!("web.onoff_dir={}", onoff.display()),
        "--set".to_string(),
        format!("web.token_file={}", token_file.display()),
        "web".into(),
        "--bind".into(),
        "127.0.0.1:0".into(),
    ];
    Process::start(&[base, &tail[..]].concat())
}

fn daemon_and_view(test: &str) -> Site {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("pwfcd.sock");
    let prefix = unique_prefix(test);
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
    std::fs::set_permissions(&token_file, std::fs::Permissions::from_mode(0o640)).unwrap();
    let base = settings(&prefix, &socket);
    let mut daemon = Process::start(&[base.clone(), vec!["run".into()]].concat());
    daemon.wait_for_log("loop closed", Duration::from_secs(60));
    let mut web = start_view(&base, &token_file);
    web.wait_for_log("web view serving", Duration::from_secs(20));
    let addr = web
        .log_so_far()
        .split("http://")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .unwrap()
        .to_string();
    web.wait_for_log("following the metrics", Duration::from_secs(20));
    Site {
        daemon,
        web,
        addr,
        socket,
        base,
        dir,
    }
}

fn settings(prefix: &str, socket: &Path) -> Vec<String> {
    [
        format!("service.prefix={prefix}"),
        format!("control.socket={}", socket.display()),
        "realtime.sched_fifo_priority=20".into(),
        "predictor.mix=0.5".into(),
        "predictor.rebuild_interval_s=600".into(),
    ]
    .into_iter()
    .chain(SHORT_TRAINING.iter().map(|s| s.to_string()))
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

/// One HTTP/1.1 exchange: the status code and the body.
fn http(addr: &str, request: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut bytes = Vec::new();
    let _ = s.read_to_end(&mut bytes);
    // A PNG's bytes come back lossily: its length and status are what count.
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or("", |b| b.1).to_string();
    (code, body)
}

fn get(addr: &str, path: &str) -> (u16, String) {
    http(
        addr,
        &format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"),
    )
}

fn post(addr: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
    post_to(addr, "/api/mode", headers, body)
}

fn post_to(addr: &str, path: &str, headers: &[(&str, &str)], body: &str) -> (u16, String) {
    let extra: String = headers
        .iter()
        .map(|(k, v)| format!("{k}: {v}\r\n"))
        .collect();
    http(
        addr,
        &format!(
            "POST {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{extra}\r\n{body}",
            body.len()
        ),
    )
}

fn ctl_status(socket: &Path) -> serde_json::Value {
    let out = std::process::Command::new(pwfcctl_path())
        .args(["--socket", socket.to_str().unwrap(), "--json", "status"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn the_web_view_shows_the_loop_and_changes_it_only_for_an_operator() {
    use std::os::unix::fs::PermissionsExt;
    let _one = serial();
    let Site {
        mut daemon,
        web,
        addr,
        socket,
        base,
        dir,
    } = daemon_and_view("web");

    // A world-readable credential is refused, naming the fix.
    let open = dir.path().join("open-token");
    std::fs::write(&open, TOKEN).unwrap();
    std::fs::set_permissions(&open, std::fs::Permissions::from_mode(0o644)).unwrap();
    let refused = start_view(&base, &open);
    let (code, log) = refused.wait(Duration::from_secs(20));
    assert_ne!(code, Some(0), "{log}");
    assert!(
        log.contains("readable by every user") && log.contains("chmod o-r"),
        "{log}"
    );

    // The page and its script, from the binary, with the hardening headers.
    let (code, page) = get(&addr, "/");
    assert_eq!(code, 200);
    assert!(page.contains("<title>pwfc"), "{page}");
    let (code, _) = get(&addr, "/app.js");
    assert_eq!(code, 200);
    let raw = http(
        &addr,
        &format!("GET / HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(raw.0, 200);

    // The on/off experiment of web.onoff_dir: its three files and nothing else.
    let (code, summary) = get(&addr, "/api/onoff/summary.md");
    assert_eq!(code, 200, "{summary}");
    assert!(summary.starts_with("# Predictor on/off"), "{summary}");
    let (code, png) = get(&addr, "/api/onoff/timeseries.png");
    assert_eq!(code, 200);
    assert!(png.len() > 10_000, "{} bytes", png.len());
    for other in ["frames.csv", "..", "%2E%2E%2Fsummary.md", "token"] {
        let (code, body) = get(&addr, &format!("/api/onoff/{other}"));
        assert_eq!(code, 404, "{other}: {body}");
    }

    // Status as pwfcctl sees it, within a second's window: the view's copy
    // is at most a second old, so the two agree unless that second held a
    // catch-up burst (a loaded machine): then the next pair is compared.
    std::thread::sleep(Duration::from_millis(2500));
    let mut pairs = Vec::new();
    let agreed = (0..5).any(|_| {
        let (code, body) = get(&addr, "/api/status");
        assert_eq!(code, 200, "{body}");
        let w: serde_json::Value = serde_json::from_str(&body).unwrap();
        let c = ctl_status(&socket);
        assert_eq!(w["prefix"], c["prefix"]);
        assert!(w["text"].as_str().unwrap().contains("residual"));
        let (fw, fc) = (w["frame"].as_u64().unwrap(), c["frame"].as_u64().unwrap());
        let (rw, rc) = (
            w["frame_rate_hz"].as_f64().unwrap(),
            c["frame_rate_hz"].as_f64().unwrap(),
        );
        pairs.push((
            w["mode_running"].clone(),
            c["mode_running"].clone(),
            fw,
            fc,
            rw,
            rc,
        ));
        let ok = w["mode_running"] == c["mode_running"]
            && fc >= fw
            && fc - fw <= 2500
            && (rw - rc).abs() < 0.1 * rc;
        if !ok {
            std::thread::sleep(Duration::from_secs(1));
        }
        ok
    });
    assert!(
        agreed,
        "the view and pwfcctl (mode, mode, frame, frame, rate, rate): {pairs:?}"
    );

    // The traces: 100 ms intervals of the full 1 kHz stream (about 100
    // frames each), their medians below their maxima.
    let (code, body) = get(&addr, "/api/trace");
    assert_eq!(code, 200);
    let trace: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
    assert!(trace.len() >= 10, "{} intervals", trace.len());
    for i in &trace[1..] {
        let frames = i["frames"].as_u64().unwrap();
        assert!((80..=130).contains(&frames), "{i}");
        let (med, max) = (
            i["residual_median_nm"].as_f64().unwrap(),
            i["residual_max_nm"].as_f64().unwrap(),
        );
        assert!(med > 0.0 && med <= max, "{i}");
    }
    // The event stream: intervals and status as they come.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(s, "GET /api/events HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
    let mut reader = BufReader::new(s);
    let (mut intervals, mut statuses) = (0, 0);
    let t0 = Instant::now();
    let mut line = String::new();
    while t0.elapsed() < Duration::from_millis(2500) {
        line.clear();
        if reader.read_line(&mut line).unwrap_or(0) == 0 {
            break;
        }
        intervals += line.starts_with("event: interval") as u32;
        statuses += line.starts_with("event: status") as u32;
    }
    assert!(
        intervals >= 10 && statuses >= 1,
        "{intervals} intervals, {statuses} status events in 2.5 s"
    );

    // Changes: no credential, a wrong one, another origin, a GET: refused.
    let mode = r#"{"mode":"integrator"}"#;
    assert_eq!(post(&addr, &[], mode).0, 403);
    assert_eq!(
        post(&addr, &[("X-Pwfc-Token", "wrong-credential-0000000")], mode).0,
        403
    );
    let (code, body) = post(
        &addr,
        &[("X-Pwfc-Token", TOKEN), ("Origin", "http://evil.example")],
        mode,
    );
    assert_eq!(code, 403, "{body}");
    assert!(body.contains("origin"), "{body}");
    assert_eq!(get(&addr, "/api/mode").0, 405);
    // Bad requests: answered with what is wrong.
    let token = [("X-Pwfc-Token", TOKEN)];
    let (code, body) = post(&addr, &token, "{not json");
    assert_eq!(code, 400, "{body}");
    let (code, body) = post(&addr, &token, r#"{"mode":"banana"}"#);
    assert_eq!(code, 400, "{body}");
    assert!(body.contains("banana"), "{body}");
    let (code, _) = post(
        &addr,
        &token,
        &format!(r#"{{"mode":"{}"}}"#, "x".repeat(4000)),
    );
    assert_eq!(code, 413);
    assert_eq!(get(&addr, "/nowhere").0, 404);
    // 200 idle connections do not stop the view answering.
    let idle: Vec<TcpStream> = (0..200)
        .map(|_| TcpStream::connect(&addr).unwrap())
        .collect();
    assert_eq!(get(&addr, "/api/status").0, 200);
    drop(idle);

    // With the credential, the mode switches, as pwfcctl then shows.
    daemon.wait_for_log("new filter validated", Duration::from_secs(90));
    let (code, body) = post(&addr, &token, r#"{"mode":"predictor"}"#);
    assert_eq!(code, 200, "{body}");
    let t0 = Instant::now();
    while ctl_status(&socket)["mode_running"] != "predictor" {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "{:#}",
            ctl_status(&socket)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (code, body) = post(&addr, &token, r#"{"mode":"integrator"}"#);
    assert_eq!(code, 200, "{body}");

    // Settings and actions, validated by the daemon as pwfcctl's are.
    let set = |body: &str, with: &[(&str, &str)]| post_to(&addr, "/api/set", with, body);
    let (code, body) = set(r#"{"key":"predictor.mix","value":0.4}"#, &token);
    assert_eq!(code, 200, "{body}");
    assert_eq!(
        ctl_status(&socket)["settings"]["predictor.mix"].as_f64(),
        Some(0.4)
    );
    let (code, body) = set(r#"{"key":"loop.gain","value":5}"#, &token);
    assert_eq!(code, 409, "{body}");
    assert!(
        body.contains("loop.gain"),
        "the refusal names the key: {body}"
    );
    assert_eq!(set(r#"{"key":"predictor.mix","value":0.3}"#, &[]).0, 403);
    let (code, body) = set(r#"{"value":1}"#, &token);
    assert_eq!(code, 400, "{body}");
    let act = |body: &str| post_to(&addr, "/api/action", &token, body);
    let (code, body) = act(r#"{"action":"freeze"}"#);
    assert_eq!(code, 200, "{body}");
    let (code, body) = act(r#"{"action":"thaw"}"#);
    assert_eq!(code, 200, "{body}");
    let (code, body) = act(r#"{"action":"explode"}"#);
    assert_eq!(code, 400, "{body}");
    assert!(
        body.contains("explode") && body.contains("rebuild"),
        "{body}"
    );

    // The loop never noticed any of it.
    let s = ctl_status(&socket);
    assert_eq!(s["frames_lost"].as_u64(), Some(0), "{s:#}");
    web.signal(libc::SIGTERM);
    let (code, wlog) = web.wait(Duration::from_secs(10));
    assert_eq!(code, Some(0), "{wlog}");
    assert!(wlog.contains("web view stopped"), "{wlog}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}

/// The page in a real headless Chromium (tests/python/browser_test.py,
/// Selenium against Debian's chromium and chromium-driver, which
/// scripts/test.sh installs): it matches pwfcctl, refuses the switch without
/// the credential and makes it with it, and leaves a screenshot
/// (docs/web.png is one, made the same way: docs/operations.md).
#[test]
fn the_page_in_chromium_matches_pwfcctl_and_switches_with_the_credential() {
    let _one = serial();
    assert!(
        Path::new("/usr/bin/chromium").exists() && Path::new("/usr/bin/chromedriver").exists(),
        "the browser test needs Debian's chromium and chromium-driver (scripts/test.sh installs them)"
    );
    let Site {
        mut daemon,
        web,
        addr,
        socket,
        dir,
        ..
    } = daemon_and_view("browser");
    daemon.wait_for_log("new filter validated", Duration::from_secs(90));
    // The integrator runs when the page opens (m > 0 starts the predictor).
    let out = std::process::Command::new(pwfcctl_path())
        .args(["--socket", socket.to_str().unwrap(), "mode", "integrator"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let shot = std::env::var("PWFC_SCREENSHOT")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| dir.path().join("web.png"));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/browser_test.py");
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args([
            format!("http://{addr}/"),
            pwfcctl_path().display().to_string(),
            socket.display().to_string(),
            TOKEN.to_string(),
            shot.display().to_string(),
        ])
        .output()
        .expect("python3 runs (scripts/test.sh installs what the tests need)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}\nweb: {}",
        String::from_utf8_lossy(&out.stderr),
        web.log_so_far()
    );
    println!("{stdout}");
    let measured: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(measured["frame_ms"].as_f64().unwrap() > 0.0);
    let png = std::fs::read(&shot).unwrap();
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "{} bytes",
        png.len()
    );
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}
