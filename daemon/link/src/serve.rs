//! `pwfcd link serve`: on the loop's host, beside the daemon. Telemetry
//! out, filters in, nothing else (see the crate's documentation).

use crate::{chosen, encode_values, frame_counter, Side};
use anyhow::{anyhow, Context};
use config::Config;
use plumbing::client::{Client, Failure};
use plumbing::iox::{self, Sub};
use protocol::control::Command;
use protocol::link::{
    self, Announce, AnnouncedService, ForwardedService, LinkStatus, PeerReport, RemoteFilter,
    SampleStamp,
};
use protocol::services::{FrameMetrics, Payload, ServiceNames, TelemetryHeader, Trs};
use protocol::CommandHeader;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// One TRS service as the link reads it from the loop's iceoryx2.
enum Input {
    Values(Sub<[f32], TelemetryHeader>),
    Command(Sub<[f32], CommandHeader>),
    Metrics(Sub<FrameMetrics>),
    /// A load of its own, for measuring the link without a loop
    /// (`pwfcd link serve --synthetic`): frame after frame at `rate_hz`.
    Synthetic {
        service: Trs,
        len: usize,
        rate_hz: f64,
        t0: Instant,
        next: u64,
        values: Vec<f32>,
    },
}

/// What `pwfcd link serve --synthetic` sends instead of a loop's TRS.
#[derive(Clone, Copy, Debug)]
pub struct Synthetic {
    /// The POL's, residual's and commands' width (349 at Keck, 2 724 at HAKA).
    pub actuators: usize,
    /// The slopes' (616 at Keck, 4 300 at HAKA).
    pub slopes: usize,
    pub rate_hz: f64,
}

impl Input {
    /// Every sample waiting, as bytes, to `send`.
    fn drain(&mut self, buf: &mut Vec<u8>, mut send: impl FnMut(&[u8])) -> anyhow::Result<()> {
        let err = |e: &dyn std::fmt::Debug| anyhow!("cannot receive: {e:?}");
        match self {
            Input::Synthetic {
                service,
                len,
                rate_hz,
                t0,
                next,
                values,
            } => {
                let due = (t0.elapsed().as_secs_f64() * *rate_hz) as u64;
                while *next < due {
                    let frame_counter = *next;
                    let timestamp_ns = protocol::monotonic_ns();
                    values.clear();
                    values.extend((0..*len).map(|i| (frame_counter as f32) + i as f32 * 1e-3));
                    match service.payload() {
                        Payload::Values => encode_values(
                            &TelemetryHeader {
                                frame_counter,
                                timestamp_ns,
                                ..TelemetryHeader::default()
                            },
                            values,
                            buf,
                        ),
                        Payload::Command => encode_values(
                            &CommandHeader {
                                frame_counter,
                                timestamp_ns,
                                tip_tilt_nm_per_m: [0.0; 2],
                            },
                            values,
                            buf,
                        ),
                        Payload::Metrics => encode_values(
                            &FrameMetrics {
                                header: TelemetryHeader {
                                    frame_counter,
                                    timestamp_ns,
                                    ..TelemetryHeader::default()
                                },
                                ..FrameMetrics::default()
                            },
                            &[],
                            buf,
                        ),
                    }
                    send(buf);
                    *next += 1;
                }
            }
            Input::Values(s) => {
                while let Some(x) = s.receive().map_err(|e| err(&e))? {
                    encode_values(x.user_header(), x.payload(), buf);
                    send(buf);
                }
            }
            Input::Command(s) => {
                while let Some(x) = s.receive().map_err(|e| err(&e))? {
                    encode_values(x.user_header(), x.payload(), buf);
                    send(buf);
                }
            }
            Input::Metrics(s) => {
                while let Some(x) = s.receive().map_err(|e| err(&e))? {
                    encode_values(x.payload(), &[], buf);
                    send(buf);
                }
            }
        }
        Ok(())
    }
}

/// A service being forwarded.
struct Lane {
    service: Trs,
    input: Input,
    publisher: zenoh::pubsub::Publisher<'static>,
    slice_len: usize,
    sent: u64,
    missed: u64,
    /// Samples Zenoh refused to send (its session closing).
    failed: u64,
    bytes: u64,
    last_counter: Option<u64>,
    /// At the last report: (samples, bytes).
    reported: (u64, u64),
}

/// Open a TRS service of the loop, waiting for the daemon to make it.
fn open_input(
    node: &iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    names: &ServiceNames,
    t: Trs,
    buffer: usize,
) -> anyhow::Result<Option<(Input, usize)>> {
    let name = names.trs(t);
    Ok(match t.payload() {
        Payload::Values => iox::open_existing_slice::<f32, TelemetryHeader>(node, &name)?
            .map(|f| -> anyhow::Result<_> {
                Ok((
                    Input::Values(iox::subscriber(&f, buffer, 0)?),
                    iox::slice_len(&f)?,
                ))
            })
            .transpose()?,
        Payload::Command => iox::open_existing_slice::<f32, CommandHeader>(node, &name)?
            .map(|f| -> anyhow::Result<_> {
                Ok((
                    Input::Command(iox::subscriber(&f, buffer, 0)?),
                    iox::slice_len(&f)?,
                ))
            })
            .transpose()?,
        Payload::Metrics => iox::open_existing::<FrameMetrics, ()>(node, &name)?
            .map(|f| -> anyhow::Result<_> {
                Ok((Input::Metrics(iox::subscriber(&f, buffer, 0)?), 0))
            })
            .transpose()?,
    })
}

/// Connect to the daemon, retrying while it starts (calibration can take
/// minutes), until `stop`.
fn connect(socket: Option<&Path>, prefix: &str, stop: &AtomicBool) -> anyhow::Result<Client> {
    let mut said = false;
    loop {
        match Client::connect(socket, prefix, 10.0) {
            Ok(c) => return Ok(c),
            Err(e) if !stop.load(Ordering::Relaxed) => {
                if !said {
                    tracing::info!("waiting for pwfcd: {e}");
                    said = true;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            Err(e) => return Err(anyhow!("{e}")),
        }
    }
}

/// A directory only this process writes in, for the offered filters it
/// hands the daemon: made new (mode 0700) under the temporary directory,
/// so nothing another user prepared can be in it.
struct OfferDir(PathBuf);

impl OfferDir {
    fn make(prefix: &str) -> anyhow::Result<OfferDir> {
        use std::os::unix::fs::DirBuilderExt;
        let dir = std::env::temp_dir().join(format!(
            "pwfc-link-{prefix}-{}-{:x}",
            std::process::id(),
            protocol::link::unix_ns()
        ));
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&dir)
            .with_context(|| format!("cannot make the link's own directory {}", dir.display()))?;
        Ok(OfferDir(dir))
    }
}

impl Drop for OfferDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// What the offer thread and the main loop share.
#[derive(Default)]
struct Shared {
    last_filter: Option<RemoteFilter>,
    /// What the daemon and the link expect of a filter.
    expect: Option<telemetry::package::Expect>,
}

/// Run until `stop`: forward the TRS, take offers, report. With
/// `synthetic`, no daemon: a load of that width at that rate, for
/// measuring the link alone (no filter is taken then).
pub fn serve(
    cfg: &Config,
    socket: Option<&Path>,
    synthetic: Option<Synthetic>,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let prefix = cfg.service.prefix.clone();
    let names = ServiceNames::new(&prefix);
    let mut client = None;
    let mut node_kept = None;
    let mut inputs = Vec::new();
    let (fingerprint, actuators) = match synthetic {
        Some(sy) => {
            for t in chosen(&cfg.link) {
                let len = match t.width() {
                    protocol::services::Width::Actuators => sy.actuators,
                    protocol::services::Width::Slopes => sy.slopes,
                    protocol::services::Width::Fixed => 0,
                };
                let input = Input::Synthetic {
                    service: t,
                    len,
                    rate_hz: sy.rate_hz,
                    t0: Instant::now(),
                    next: 0,
                    values: Vec::with_capacity(len),
                };
                inputs.push((t, (input, len)));
            }
            ("synthetic".to_string(), sy.actuators)
        }
        None => {
            iox::init(&cfg.service, iox::Role::Reader)?;
            let mut c = connect(socket, &prefix, stop)?;
            let reply = c
                .call(&Command::Geometry)
                .map_err(|e| anyhow!("the daemon's geometry: {e}"))?;
            let geometry: protocol::hardware::WfsGeometry =
                serde_json::from_value(reply["geometry"].clone())
                    .context("the daemon's geometry is not one this pwfc reads")?;
            let fingerprint = reply["fingerprint"]
                .as_str()
                .ok_or_else(|| anyhow!("the daemon gives no geometry fingerprint: it is another pwfc version than this link; run the same on both"))?
                .to_string();
            client = Some(c);
            let node = iox::node(&format!("pwfc-link:{prefix}:{}", std::process::id()))?;
            let buffer = cfg.link.buffer_frames as usize;
            for t in chosen(&cfg.link) {
                let mut said = false;
                loop {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(());
                    }
                    if let Some(i) = open_input(&node, &names, t, buffer)? {
                        inputs.push((t, i));
                        break;
                    }
                    if !said {
                        tracing::info!(service = %names.trs(t), "waiting for the daemon's TRS service");
                        said = true;
                    }
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
            // The node outlives the subscribers (to the function's end).
            node_kept = Some(node);
            (fingerprint, geometry.actuator_positions_m.len())
        }
    };
    let Some(session) = crate::open(&cfg.link, Side::Serve, stop)? else {
        return Ok(());
    };
    let mut lanes = Vec::new();
    for (t, (input, slice_len)) in inputs {
        let publisher = session
            .declare_publisher(link::key(&prefix, t.tail()))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow!("cannot declare the publisher of {}: {e}", t.key()))?;
        lanes.push(Lane {
            service: t,
            input,
            publisher,
            slice_len,
            sent: 0,
            missed: 0,
            failed: 0,
            bytes: 0,
            last_counter: None,
            reported: (0, 0),
        });
    }
    let reports = session
        .declare_subscriber(link::reports_key(&prefix))
        .with(zenoh::handlers::RingChannel::new(64))
        .wait()
        .map_err(|e| anyhow!("cannot subscribe to the far sides' reports: {e}"))?;
    let shared = Arc::new(Mutex::new(Shared {
        expect: Some(telemetry::package::Expect {
            actuators,
            geometry: fingerprint.clone(),
            max_bytes: cfg.link.max_filter_mib as usize * (1 << 20),
        }),
        ..Shared::default()
    }));
    let offers = session
        .declare_subscriber(link::offer_key(&prefix))
        .with(zenoh::handlers::RingChannel::new(2))
        .wait()
        .map_err(|e| anyhow!("cannot subscribe to filter offers: {e}"))?;
    let offer_thread = {
        let (shared, prefix, socket) = (
            shared.clone(),
            prefix.clone(),
            socket.map(Path::to_path_buf),
        );
        let dir = OfferDir::make(&prefix)?;
        let stop_offers = Arc::new(AtomicBool::new(false));
        let flag = stop_offers.clone();
        let handle = std::thread::Builder::new()
            .name("pwfc-link-offers".into())
            .spawn(move || take_offers(offers, &dir, socket.as_deref(), &prefix, &shared, &flag))?;
        (handle, stop_offers)
    };
    tracing::info!(
        listen = %cfg.link.listen.join(", "),
        tls = cfg.link.uses_tls(),
        mtls = cfg.link.mtls,
        zid = %session.zid(),
        services = %lanes.iter().map(|l| l.service.key()).collect::<Vec<_>>().join(", "),
        "the link serves the TRS to other hosts"
    );
    let mut peers: HashMap<String, (Instant, PeerReport)> = HashMap::new();
    let mut peers_lost = 0u64;
    let mut last_report = Instant::now();
    let mut announce = Announce {
        prefix: prefix.clone(),
        interface_version: protocol::services::INTERFACE_VERSION,
        services: lanes
            .iter()
            .map(|l| AnnouncedService {
                service: l.service.key().into(),
                slice_len: l.slice_len,
                sample_bytes: crate::wire_bytes(l.service, l.slice_len),
            })
            .collect(),
        actuators,
        geometry: fingerprint,
        sections: serde_json::json!({ "loop": cfg.r#loop, "predictor": cfg.predictor }),
        settings: Default::default(),
        takes_filters: false,
        frame_rate_hz: 0.0,
    };
    let mut buf = Vec::new();
    let mut daemon_lost = false;
    while !stop.load(Ordering::Relaxed) {
        for lane in lanes.iter_mut() {
            let Lane {
                input,
                publisher,
                sent,
                missed,
                failed,
                bytes,
                last_counter,
                ..
            } = lane;
            input.drain(&mut buf, |b| {
                if let (Some(c), Some(last)) = (frame_counter(b), *last_counter) {
                    *missed += c.saturating_sub(last + 1);
                }
                *last_counter = frame_counter(b);
                let stamp = SampleStamp {
                    sent_unix_ns: link::unix_ns(),
                    sequence: *sent,
                };
                // This thread may wait for the network (zenoh_config: at
                // most 2 s); the loop never does: its samples queue in this
                // link's iceoryx2 buffer, and past it are counted as missed.
                if publisher
                    .put(b.to_vec())
                    .attachment(stamp.to_bytes().to_vec())
                    .wait()
                    .is_err()
                {
                    // A closed session: the far side counts it from the sequence.
                    *failed += 1;
                }
                *sent += 1;
                *bytes += b.len() as u64;
            })?;
        }
        while let Ok(Some(sample)) = reports.try_recv() {
            match serde_json::from_slice::<PeerReport>(&sample.payload().to_bytes()) {
                Ok(r) => {
                    if !peers.contains_key(&r.zid) {
                        tracing::info!(zid = %r.zid, role = %r.role, host = %r.host, "a far side joined the link");
                    }
                    peers.insert(r.zid.clone(), (Instant::now(), r));
                }
                Err(e) => {
                    tracing::warn!(error = %e, "a far side's report is not one this pwfc reads (another pwfc version?)")
                }
            }
        }
        let elapsed = last_report.elapsed();
        if elapsed >= Duration::from_secs_f64(link::ANNOUNCE_INTERVAL_S) {
            last_report = Instant::now();
            peers.retain(|zid, (heard, r)| {
                let alive = heard.elapsed().as_secs_f64() < link::PEER_SILENT_S;
                if !alive {
                    peers_lost += 1;
                    tracing::warn!(zid = %zid, role = %r.role, host = %r.host, silent_s = link::PEER_SILENT_S, "a far side went silent: the link lost it");
                }
                alive
            });
            match client.as_mut().map(Client::status) {
                None => {}
                Some(Ok(st)) => {
                    if daemon_lost {
                        tracing::info!("the daemon answers again");
                        daemon_lost = false;
                    }
                    announce.settings = st.settings.clone();
                    announce.takes_filters = st.worker.trainer != "local";
                    announce.frame_rate_hz = st.window.frame_rate_hz;
                }
                Some(Err(e)) => {
                    if !daemon_lost {
                        tracing::warn!(error = %e, "the daemon does not answer; the link goes on");
                        daemon_lost = true;
                    }
                    if let Ok(c) = Client::connect(socket, &prefix, 2.0) {
                        client = Some(c);
                    }
                }
            }
            let json = serde_json::to_vec(&announce).expect("an announcement serialises");
            let _ = session.put(link::announce_key(&prefix), json).wait();
            let secs = elapsed.as_secs_f64();
            let status = LinkStatus {
                listen: cfg.link.listen.clone(),
                tls: cfg.link.uses_tls(),
                mtls: cfg.link.mtls,
                zid: session.zid().to_string(),
                peers: peers.values().map(|(_, r)| r.clone()).collect(),
                services: lanes
                    .iter_mut()
                    .map(|l| {
                        let (s0, b0) = std::mem::replace(&mut l.reported, (l.sent, l.bytes));
                        ForwardedService {
                            service: l.service.key().into(),
                            forwarded: l.sent,
                            missed: l.missed,
                            failed: l.failed,
                            bytes: l.bytes,
                            samples_per_s: (l.sent - s0) as f64 / secs,
                            mbytes_per_s: (l.bytes - b0) as f64 / secs / 1e6,
                        }
                    })
                    .collect(),
                last_filter: shared.lock().unwrap().last_filter.clone(),
                peers_lost,
                report_age_s: 0.0,
            };
            if let (false, Some(client)) = (daemon_lost, client.as_mut()) {
                if let Err(e) = client.call(&Command::LinkReport {
                    link: Box::new(status),
                }) {
                    if matches!(e, Failure::Reply(_)) {
                        tracing::warn!(error = %e, "the daemon refused the link's report");
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    offer_thread.1.store(true, Ordering::Relaxed);
    let _ = offer_thread.0.join();
    tracing::info!(
        forwarded = lanes.iter().map(|l| l.sent).sum::<u64>(),
        "the link stops"
    );
    drop(lanes);
    drop(node_kept);
    Ok(())
}

/// Take the offers a trainer sends: check each as a package against this
/// loop (size, checksum, geometry, actuators) before anything is written,
/// write it new into the link's own directory and hand it to the daemon
/// (`offer-filter`), which validates it on its own newest POL.
fn take_offers(
    offers: zenoh::pubsub::Subscriber<zenoh::handlers::RingChannelHandler<zenoh::sample::Sample>>,
    dir: &OfferDir,
    socket: Option<&Path>,
    prefix: &str,
    shared: &Mutex<Shared>,
    stop: &AtomicBool,
) {
    let mut n = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let sample = match offers.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(_) => break,
        };
        let bytes = sample.payload().to_bytes();
        let from = sample
            .attachment()
            .map(|a| String::from_utf8_lossy(&a.to_bytes()).into_owned())
            .unwrap_or_else(|| "an unnamed trainer".into());
        let offered_id = telemetry::package::offered_id(&bytes).unwrap_or(0);
        let expect = shared.lock().unwrap().expect.clone().expect("set at start");
        let mut outcome = RemoteFilter {
            offered_id,
            from: from.clone(),
            received_unix_s: link::unix_ns() as f64 * 1e-9,
            bytes: bytes.len(),
            accepted: false,
            message: String::new(),
        };
        let checked = telemetry::package::decode(&bytes, &expect).map(drop);
        outcome.message = match checked {
            Err(e) => {
                let why = format!("refused by the link: {e:#}");
                tracing::warn!(from = %from, offered_id, bytes = bytes.len(), "a remote filter {why}");
                why
            }
            Ok(()) => {
                n += 1;
                let path = dir.0.join(format!("offer-{n}.pwfcf"));
                match hand_over(&path, &bytes, socket, prefix, &from) {
                    Ok(message) => {
                        outcome.accepted = true;
                        tracing::info!(from = %from, offered_id, "a remote filter was validated by the daemon and swapped in: {message}");
                        message
                    }
                    Err(e) => {
                        let why = format!("refused by the daemon: {e:#}");
                        tracing::warn!(from = %from, offered_id, "a remote filter {why}");
                        why
                    }
                }
            }
        };
        shared.lock().unwrap().last_filter = Some(outcome);
    }
}

fn hand_over(
    path: &Path,
    bytes: &[u8],
    socket: Option<&Path>,
    prefix: &str,
    from: &str,
) -> anyhow::Result<String> {
    {
        use std::io::Write;
        let mut f = plumbing::outputs::create_new(path)?;
        f.write_all(bytes)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let result = Client::connect(socket, prefix, 180.0)
        .and_then(|mut c| {
            c.call(&Command::OfferFilter {
                path: path.display().to_string(),
                from: from.to_string(),
            })
        })
        .map_err(|e| anyhow!("{e}"));
    let _ = std::fs::remove_file(path);
    let v = result?;
    Ok(v["message"].as_str().unwrap_or("accepted").to_string())
}
