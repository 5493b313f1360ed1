//! pwfc beyond one host (docs/link.md), with two hosts on this machine:
//! two network namespaces joined by a veth pair, made by the test (or,
//! where namespaces cannot be made, two iceoryx2 roots and prefixes on
//! loopback, the reason printed). Each host has its own iceoryx2 root, so
//! the only way between them is the link; the transport is mutual TLS
//! with certificates made here.
//!
//! `PWFC_LINK_SECONDS` sets the recording's length (default 20 s; the
//! figures in docs/link.md are from 60 s).

use pwfc_e2e_tests::rows::{read, MetricsRow, PolRow};
use pwfc_e2e_tests::{pwfcctl_path, unique_prefix, Process, SHORT_TRAINING};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// One test of this file at a time: each runs a daemon at 1 kHz, and two
/// of them and a filter build on two cores are not what the loss and
/// latency figures are about.
static SERIAL: Mutex<()> = Mutex::new(());

/// Two hosts: their network namespaces (None: both on loopback), their
/// addresses, their iceoryx2 roots, and the certificates.
struct Hosts {
    /// Plain TCP between them instead of mutual TLS.
    plain: bool,
    netns: Option<[String; 2]>,
    veth: String,
    addr: [String; 2],
    port: u16,
    roots: [String; 2],
    certs: tempfile::TempDir,
}

fn run(args: &[&str]) -> Result<(), String> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Hosts {
    fn make(tag: char, plain: bool) -> Hosts {
        let id = std::process::id() % 100_000;
        let ns = [format!("pwfc{id}{tag}a"), format!("pwfc{id}{tag}b")];
        let veth = format!("pw{id:05}{tag}");
        let net = format!("10.231.{}", id % 250);
        let (ip_a, ip_b) = (format!("{net}.1"), format!("{net}.2"));
        let made = (|| -> Result<(), String> {
            run(&["ip", "netns", "add", &ns[0]])?;
            run(&["ip", "netns", "add", &ns[1]])?;
            let peer = format!("{veth}b");
            run(&[
                "ip", "link", "add", &veth, "type", "veth", "peer", "name", &peer,
            ])?;
            run(&["ip", "link", "set", &veth, "netns", &ns[0]])?;
            run(&["ip", "link", "set", &peer, "netns", &ns[1]])?;
            run(&[
                "ip",
                "-n",
                &ns[0],
                "addr",
                "add",
                &format!("{ip_a}/30"),
                "dev",
                &veth,
            ])?;
            run(&[
                "ip",
                "-n",
                &ns[1],
                "addr",
                "add",
                &format!("{ip_b}/30"),
                "dev",
                &peer,
            ])?;
            for (n, dev) in [(&ns[0], veth.as_str()), (&ns[1], peer.as_str())] {
                run(&["ip", "-n", n, "link", "set", dev, "up"])?;
                run(&["ip", "-n", n, "link", "set", "lo", "up"])?;
            }
            Ok(())
        })();
        let roots = [
            format!("/tmp/pwfc-link-test-{id}{tag}-a/"),
            format!("/tmp/pwfc-link-test-{id}{tag}-b/"),
        ];
        let certs = tempfile::tempdir().unwrap();
        let (netns, addr, port) = match made {
            Ok(()) => {
                eprintln!("two hosts: network namespaces {} ({ip_a}) and {} ({ip_b}) joined by a veth pair", ns[0], ns[1]);
                (Some(ns), [ip_a, ip_b], 7447)
            }
            Err(why) => {
                for n in &ns {
                    let _ = run(&["ip", "netns", "del", n]);
                }
                eprintln!("network namespaces could not be made ({why}): the two hosts are two iceoryx2 roots and prefixes on loopback");
                let port = std::net::TcpListener::bind("127.0.0.1:0")
                    .unwrap()
                    .local_addr()
                    .unwrap()
                    .port();
                (None, ["127.0.0.1".into(), "127.0.0.1".into()], port)
            }
        };
        let hosts = Hosts {
            plain,
            netns,
            veth,
            addr,
            port,
            roots,
            certs,
        };
        hosts.make_certificates();
        hosts
    }

    fn ns(&self, host: usize) -> Option<&str> {
        self.netns.as_ref().map(|n| n[host].as_str())
    }

    fn cert(&self, name: &str) -> String {
        self.certs.path().join(name).display().to_string()
    }

    /// A certificate authority, the loop host's certificate (for its
    /// address) and the far host's client certificate, by openssl.
    fn make_certificates(&self) {
        let d = self.certs.path();
        let openssl = |args: &[&str]| {
            let out = Command::new("openssl")
                .current_dir(d)
                .args(args)
                .output()
                .expect("openssl runs (scripts/test.sh installs it)");
            assert!(
                out.status.success(),
                "openssl {}: {}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let ec = [
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
        ];
        openssl(
            &[
                &["req", "-x509"],
                &ec[..],
                &[
                    "-keyout",
                    "ca.key",
                    "-out",
                    "ca.pem",
                    "-days",
                    "2",
                    "-subj",
                    "/CN=pwfc test CA",
                ],
            ]
            .concat(),
        );
        for (who, ext) in [
            (
                "server",
                format!(
                    "subjectAltName=IP:{}\nextendedKeyUsage=serverAuth\n",
                    self.addr[0]
                ),
            ),
            (
                "client",
                "subjectAltName=DNS:pwfc-far\nextendedKeyUsage=clientAuth\n".to_string(),
            ),
        ] {
            std::fs::write(d.join(format!("{who}.ext")), ext).unwrap();
            openssl(
                &[
                    &["req"],
                    &ec[..],
                    &[
                        "-keyout",
                        &format!("{who}.key"),
                        "-out",
                        &format!("{who}.csr"),
                        "-subj",
                        &format!("/CN=pwfc {who}"),
                    ],
                ]
                .concat(),
            );
            openssl(&[
                "x509",
                "-req",
                "-in",
                &format!("{who}.csr"),
                "-CA",
                "ca.pem",
                "-CAkey",
                "ca.key",
                "-CAcreateserial",
                "-out",
                &format!("{who}.pem"),
                "-days",
                "2",
                "-extfile",
                &format!("{who}.ext"),
            ]);
        }
        use std::os::unix::fs::PermissionsExt;
        for f in std::fs::read_dir(d).unwrap() {
            let f = f.unwrap().path();
            let mode = if f.extension().is_some_and(|e| e == "key") {
                0o600
            } else {
                0o644
            };
            std::fs::set_permissions(&f, std::fs::Permissions::from_mode(mode)).unwrap();
        }
    }

    /// The settings of the loop's host (`host` 0) or the far host (1),
    /// over mutual TLS or (`plain`) plain TCP.
    fn settings(&self, host: usize, prefix: &str, plain: bool) -> Vec<String> {
        let scheme = if plain { "tcp" } else { "tls" };
        let endpoint = format!("{scheme}/{}:{}", self.addr[0], self.port);
        let mut s = vec![
            format!("service.prefix={prefix}"),
            format!("service.iceoryx2_root={}", self.roots[host]),
            format!("link.listen=[\"{endpoint}\"]"),
            format!("link.connect=[\"{endpoint}\"]"),
            format!("link.mirror_prefix={prefix}-far"),
        ];
        if plain {
            s.push("link.insecure_network=true".into());
            return s;
        }
        s.push(format!("link.tls_root_ca={}", self.cert("ca.pem")));
        s.push("link.mtls=true".into());
        let who = if host == 0 { "server" } else { "client" };
        s.push(format!(
            "link.tls_certificate={}",
            self.cert(&format!("{who}.pem"))
        ));
        s.push(format!(
            "link.tls_private_key={}",
            self.cert(&format!("{who}.key"))
        ));
        s
    }

    /// `pwfcd ARGS` on `host` with that host's settings and `extra`.
    fn start(&self, host: usize, prefix: &str, extra: &[&str], args: &[&str]) -> Process {
        let mut a: Vec<String> = self
            .settings(host, prefix, self.plain)
            .into_iter()
            .chain(extra.iter().map(|s| s.to_string()))
            .flat_map(|s| ["--set".to_string(), s])
            .collect();
        a.extend(args.iter().map(|s| s.to_string()));
        Process::start_in_netns(self.ns(host), &a)
    }

    /// Cut the link: the veth pair goes (both ends). On loopback there is
    /// nothing to cut: false (the caller stops the far side instead).
    fn pull(&self) -> bool {
        match &self.netns {
            Some(ns) => {
                run(&["ip", "-n", &ns[0], "link", "del", &self.veth]).unwrap();
                true
            }
            None => false,
        }
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        if let Some(ns) = &self.netns {
            for n in ns {
                let _ = run(&["ip", "netns", "del", n]);
            }
        }
        for r in &self.roots {
            let _ = std::fs::remove_dir_all(r);
        }
    }
}

/// The daemon's status as JSON (pwfcctl from this namespace: the control
/// socket is a file).
fn status(prefix: &str) -> serde_json::Value {
    let out = Command::new(pwfcctl_path())
        .args(["--prefix", prefix, "status", "--json"])
        .output()
        .expect("pwfcctl runs");
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn wait_until(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < timeout, "{what}: not within {timeout:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn seconds() -> u64 {
    std::env::var("PWFC_LINK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20)
}

fn counters(s: &serde_json::Value) -> (u64, u64, u64) {
    (
        s["frame"].as_u64().unwrap(),
        s["deadline_misses"].as_u64().unwrap(),
        s["frames_lost"].as_u64().unwrap(),
    )
}

/// A recorder on the far host hears the loop through the link: pol and
/// metrics at 1 kHz, Keck size, no frame lost, counters contiguous, and its
/// POL is the local recorder's value for value. The loop's deadline misses
/// and lost frames with the link and the remote recorder are compared with
/// an equal stretch without them; then the link is cut (the veth deleted):
/// the loop runs on and the link reports the far side lost.
#[test]
fn a_remote_recorder_hears_the_loop_value_for_value_and_the_loop_runs_on_when_the_link_goes() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // Plain TCP on the veth (a network of its own): over TLS, Zenoh 1.10.2
    // lost 7–32 samples of each service a minute here (docs/link.md).
    let hosts = Hosts::make('r', true);
    let prefix = unique_prefix("link");
    let secs = seconds();
    let mut daemon = hosts.start(0, &prefix, &["realtime.status_interval_s=1"], &["run"]);
    daemon.wait_for_log("loop closed", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(3));
    // Without the link: the same length as the recording below.
    let before = counters(&status(&prefix));
    std::thread::sleep(Duration::from_secs(secs));
    let alone = counters(&status(&prefix));
    let mut serve = hosts.start(0, &prefix, &[], &["link", "serve"]);
    let mut mirror = hosts.start(1, &prefix, &[], &["link", "mirror"]);
    serve.wait_for_log("the link serves the TRS", Duration::from_secs(30));
    mirror.wait_for_log(
        "appear here under the local prefix",
        Duration::from_secs(30),
    );
    serve.wait_for_log("a far side joined the link", Duration::from_secs(10));
    let out = tempfile::tempdir().unwrap();
    let (local_dir, remote_dir) = (out.path().join("local"), out.path().join("remote"));
    let record = |host: usize, p: &str, dir: &Path| {
        let d = dir.display().to_string();
        hosts.start(
            host,
            &prefix,
            &[&format!("service.prefix={p}")],
            &[
                "record",
                "--out",
                &d,
                "--service",
                "pol",
                "--service",
                "metrics",
                "--format",
                "npy",
                "--seconds",
                &secs.to_string(),
                "--no-history",
            ],
        )
    };
    let with_start = counters(&status(&prefix));
    let local = record(0, &prefix, &local_dir);
    let remote = record(1, &format!("{prefix}-far"), &remote_dir);
    let (lc, llog) = local.wait(Duration::from_secs(secs + 60));
    let (rc, rlog) = remote.wait(Duration::from_secs(secs + 60));
    assert_eq!(
        (lc, rc),
        (Some(0), Some(0)),
        "local:\n{llog}\nremote:\n{rlog}"
    );
    let with_end = counters(&status(&prefix));
    let s = status(&prefix);
    let link = &s["link"];
    eprintln!(
        "link status: {}",
        serde_json::to_string_pretty(link).unwrap()
    );

    // The remote recording: contiguous, nothing lost, the local POL value for value.
    let rpol: Vec<PolRow> = read(&remote_dir.join("pol.npy"));
    let lpol: Vec<PolRow> = read(&local_dir.join("pol.npy"));
    let rmet: Vec<MetricsRow> = read(&remote_dir.join("metrics.npy"));
    let expected = (secs as usize) * 1000;
    assert!(
        rpol.len() > expected * 9 / 10,
        "{} POL frames for {secs} s at 1 kHz",
        rpol.len()
    );
    for rows in [
        rpol.iter().map(|r| r.frame_counter).collect::<Vec<_>>(),
        rmet.iter().map(|r| r.frame_counter).collect(),
    ] {
        for w in rows.windows(2) {
            assert_eq!(
                w[1],
                w[0] + 1,
                "a gap in the remote recording's frame counters"
            );
        }
    }
    let by_frame: std::collections::HashMap<u64, &PolRow> =
        lpol.iter().map(|r| (r.frame_counter, r)).collect();
    let mut compared = 0;
    for r in &rpol {
        if let Some(l) = by_frame.get(&r.frame_counter) {
            assert_eq!(
                (l.timestamp_ns, l.filter_id, l.mode, l.mix.to_bits()),
                (r.timestamp_ns, r.filter_id, r.mode, r.mix.to_bits())
            );
            assert!(
                l.values_nm
                    .iter()
                    .zip(&r.values_nm)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "frame {}: the remote POL differs from the local",
                r.frame_counter
            );
            compared += 1;
        }
    }
    assert!(
        compared > expected * 8 / 10,
        "only {compared} frames in both recordings"
    );
    let peer = &link["peers"][0];
    for svc in peer["services"].as_array().unwrap() {
        assert_eq!(svc["lost"], 0, "{svc}");
        eprintln!(
            "{}: {} samples, {:.0} samples/s, {:.2} MB/s, latency p50 {} µs p99 {} µs max {} µs",
            svc["service"],
            svc["received"],
            svc["samples_per_s"].as_f64().unwrap(),
            svc["mbytes_per_s"].as_f64().unwrap(),
            svc["latency_us"]["p50"],
            svc["latency_us"]["p99"],
            svc["latency_us"]["max"]
        );
    }
    // The loop with the link against without: misses and lost frames per frame.
    let per = |a: (u64, u64, u64), b: (u64, u64, u64)| {
        let frames = (b.0 - a.0) as f64;
        (
            (b.1 - a.1) as f64 / frames,
            (b.2 - a.2) as f64 / frames,
            frames,
        )
    };
    let (m0, l0, f0) = per(before, alone);
    let (m1, l1, f1) = per(with_start, with_end);
    eprintln!(
        "the loop without the link: {:.4}% of {f0} frames missed their deadline, {:.4}% lost; with the link and a remote recorder: {:.4}% of {f1} missed, {:.4}% lost; ratio of misses {:.2}",
        100.0 * m0, 100.0 * l0, 100.0 * m1, 100.0 * l1, if m0 > 0.0 { m1 / m0 } else { f64::NAN }
    );
    assert_eq!(l1, 0.0, "the loop lost frames with the link");
    // The far host's mirror and recorder share this machine's two cores
    // with the loop here; on a host of their own they take nothing from it.
    assert!(
        m1 < 0.05,
        "the loop missed {:.2}% of its deadlines with the link",
        100.0 * m1
    );

    // Cut the link: the loop goes on, the link reports the far side lost.
    let frame_at_cut = counters(&status(&prefix)).0;
    if !hosts.pull() {
        mirror.signal(libc::SIGKILL);
    }
    wait_until(
        "the link reports the far side lost",
        Duration::from_secs(20),
        || {
            let s = status(&prefix);
            s["link"]["peers_lost"].as_u64() == Some(1)
                && s["link"]["peers"].as_array().is_some_and(|p| p.is_empty())
        },
    );
    serve.wait_for_log(
        "a far side went silent: the link lost it",
        Duration::from_secs(5),
    );
    let after = status(&prefix);
    assert!(
        counters(&after).0 > frame_at_cut + 2000,
        "the loop stopped when the link was cut"
    );
    assert!(
        after["link"]["report_age_s"].as_f64().unwrap() < 3.0,
        "the link stopped reporting after the cut"
    );
    let text = Command::new(pwfcctl_path())
        .args(["--prefix", &prefix, "status"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("0 peers (1 lost so far)"), "{text}");
    let (code, log) = serve.stop();
    assert_eq!(code, Some(0), "{log}");
    drop(mirror);
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}

/// A trainer on the far host builds the filter (in modes: the factored
/// form travels) and the daemon validates it on its own POL and swaps it
/// in: the POL's filter_id becomes its id. A tampered offer (checksum,
/// geometry) is refused and logged. With the trainer gone, the daemon
/// (predictor.trainer = "remote-or-local") falls back to its own worker
/// after predictor.remote_silence_s.
#[test]
fn a_remote_trainers_filter_is_validated_and_swapped_in_and_the_daemon_falls_back_without_it() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let hosts = Hosts::make('t', false);
    let prefix = unique_prefix("trainer");
    let mut extra: Vec<&str> = SHORT_TRAINING.to_vec();
    extra.extend([
        "predictor.trainer=remote-or-local",
        "predictor.remote_silence_s=12",
        "predictor.rebuild_interval_s=4",
        "predictor.modes=30",
        "predictor.block_modes=10",
        "realtime.status_interval_s=1",
    ]);
    let mut daemon = hosts.start(0, &prefix, &extra, &["run"]);
    daemon.wait_for_log("loop closed", Duration::from_secs(120));
    // The link reads the daemon's configuration (its [loop] and [predictor]
    // go to the trainer): the same settings.
    let mut serve = hosts.start(0, &prefix, &extra, &["link", "serve"]);
    serve.wait_for_log("the link serves the TRS", Duration::from_secs(30));
    let mut trainer = hosts.start(1, &prefix, &[], &["trainer", "--threads", "1"]);
    trainer.wait_for_log("filter built: offered to the loop", Duration::from_secs(90));
    assert!(
        trainer.log_so_far().contains("form=\"factored\""),
        "{}",
        trainer.log_so_far()
    );
    serve.wait_for_log(
        "validated by the daemon and swapped in",
        Duration::from_secs(60),
    );
    daemon.wait_for_log("from the remote trainer", Duration::from_secs(5));
    wait_until(
        "the link reports the filter accepted",
        Duration::from_secs(5),
        || status(&prefix)["link"]["last_filter"]["accepted"] == true,
    );
    let s = status(&prefix);
    let id = s["filter"]["id"].as_u64().unwrap();
    assert!(s["worker"]["remote_accepted"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(s["worker"]["trainer"], "remote-or-local");
    assert_eq!(s["worker"]["local_fallback"], false, "{s}");
    // The predictor with it: the POL says which filter made the command.
    let ctl = |args: &[&str]| {
        let out = Command::new(pwfcctl_path())
            .args(["--prefix", &prefix])
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ctl(&["freeze"]);
    ctl(&["mode", "predictor"]);
    let out = tempfile::tempdir().unwrap();
    let dir: PathBuf = out.path().join("pol");
    let rec = hosts.start(
        0,
        &prefix,
        &[],
        &[
            "record",
            "--out",
            &dir.display().to_string(),
            "--service",
            "pol",
            "--format",
            "npy",
            "--seconds",
            "1",
            "--no-history",
        ],
    );
    let (code, log) = rec.wait(Duration::from_secs(30));
    assert_eq!(code, Some(0), "{log}");
    let pol: Vec<PolRow> = read(&dir.join("pol.npy"));
    let in_service = status(&prefix)["filter"]["id"].as_u64().unwrap();
    assert!(in_service >= id);
    assert!(
        pol.iter().all(|r| r.filter_id > 0) && pol.last().unwrap().filter_id == in_service,
        "the POL's filter ids: {:?}",
        pol.iter()
            .map(|r| r.filter_id)
            .collect::<std::collections::BTreeSet<_>>()
    );
    ctl(&["thaw"]);

    // Tampered offers, refused by the link and logged.
    trainer.signal(libc::SIGTERM);
    let _ = trainer.wait(Duration::from_secs(30));
    for (fault, says) in [
        ("checksum", "do not match its checksum"),
        ("geometry", "trained for another geometry"),
    ] {
        let mut bad = Process::start_in_netns(
            hosts.ns(1),
            &hosts
                .settings(1, &prefix, hosts.plain)
                .into_iter()
                .flat_map(|s| ["--set".to_string(), s])
                .chain([
                    "trainer".to_string(),
                    "--threads".into(),
                    "1".into(),
                    "--fault".into(),
                    fault.into(),
                ])
                .collect::<Vec<_>>(),
        );
        bad.wait_for_log("filter built: offered to the loop", Duration::from_secs(90));
        serve.wait_for_log(says, Duration::from_secs(20));
        bad.signal(libc::SIGTERM);
        let _ = bad.wait(Duration::from_secs(30));
    }
    let s = status(&prefix);
    assert_eq!(s["link"]["last_filter"]["accepted"], false, "{s}");
    // No accepted remote filter for remote_silence_s: the worker builds.
    daemon.wait_for_log(
        "the local worker builds until one is",
        Duration::from_secs(40),
    );
    wait_until("status shows the fallback", Duration::from_secs(5), || {
        status(&prefix)["worker"]["local_fallback"] == true
    });
    let local_before = status(&prefix)["worker"]["builds"].as_u64().unwrap();
    wait_until("the local worker builds", Duration::from_secs(60), || {
        status(&prefix)["worker"]["builds"].as_u64().unwrap() > local_before
    });
    let text = Command::new(pwfcctl_path())
        .args(["--prefix", &prefix, "status"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("the remote trainer is silent: the local worker builds"),
        "{text}"
    );
    let (code, log) = serve.stop();
    assert_eq!(code, Some(0), "{log}");
    let (code, log) = daemon.stop();
    assert_eq!(code, Some(0), "{log}");
}

/// The link alone at a width (no loop: `pwfcd link serve --synthetic`),
/// host to host over mutual TLS, every service at 1 kHz: each service's
/// rate, throughput and latency as the mirror measured them. A measurement,
/// not part of the suite: `PWFC_LINK_WIDTH=2724 PWFC_LINK_SLOPES=4300
/// cargo test --release -p pwfc-e2e-tests --test link -- --ignored --nocapture`
/// (default 349 and 616, Keck's; `PWFC_LINK_SECONDS`, default 20).
#[test]
#[ignore]
fn the_link_alone_at_a_width() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = |k: &str, d: usize| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let (width, slopes) = (env("PWFC_LINK_WIDTH", 349), env("PWFC_LINK_SLOPES", 616));
    // PWFC_LINK_PLAIN=1: plain TCP instead of mutual TLS.
    let hosts = Hosts::make(
        'w',
        std::env::var("PWFC_LINK_PLAIN").is_ok_and(|v| v == "1"),
    );
    let prefix = unique_prefix("width");
    let (w, sl) = (width.to_string(), slopes.to_string());
    let mut serve = hosts.start(
        0,
        &prefix,
        &[],
        &[
            "link",
            "serve",
            "--synthetic",
            &w,
            "--slopes",
            &sl,
            "--rate",
            "1000",
        ],
    );
    let mut mirror = hosts.start(1, &prefix, &[], &["link", "mirror"]);
    serve.wait_for_log("the link serves the TRS", Duration::from_secs(30));
    mirror.wait_for_log(
        "appear here under the local prefix",
        Duration::from_secs(30),
    );
    std::thread::sleep(Duration::from_secs(seconds()));
    let (code, log) = mirror.stop();
    assert_eq!(code, Some(0), "{log}");
    let _ = serve.stop();
    eprintln!(
        "{width} actuators, {slopes} slopes, 1 kHz, {} s:",
        seconds()
    );
    let lines: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("mirrored over the run"))
        .collect();
    assert_eq!(lines.len(), 5, "{log}");
    for l in &lines {
        eprintln!(
            "{}",
            l.split("mirrored over the run").nth(1).unwrap_or(l).trim()
        );
    }
}

/// Nothing is open to the network by default: the serving link listens on
/// loopback, and a plain TCP endpoint on a network address is refused with
/// the way out named.
#[test]
fn the_link_listens_on_loopback_unless_told_and_refuses_plain_tcp_on_a_network() {
    let cfg = config::Config::embedded(&[]).unwrap();
    assert_eq!(cfg.link.listen, ["tcp/127.0.0.1:7447"]);
    let out = pwfc_e2e_tests::pwfcd()
        .args([
            "--set",
            "link.listen=[\"tcp/0.0.0.0:7447\"]",
            "link",
            "serve",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("link.listen") && err.contains("tls/") && err.contains("insecure_network"),
        "{err}"
    );
}
