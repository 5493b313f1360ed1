//! `pwfcd link mirror`: on another host, the loop's TRS services as local
//! iceoryx2 services under a prefix of this host (`link.mirror_prefix`),
//! with the same types, slice lengths and quality of service, so that
//! `pwfcd record --set service.prefix=…`, the Python subscriber and
//! anything else that reads the TRS work here unchanged.

use crate::{decode_values, Side};
use anyhow::anyhow;
use config::Config;
use plumbing::iox::{self, Pub, Qos};
use protocol::link::{self, Announce, PeerReport, ReceivedService, SampleStamp};
use protocol::services::{FrameMetrics, Payload, ServiceNames, TelemetryHeader, Trs};
use protocol::CommandHeader;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// A FIFO, not a ring: when this side falls behind, Zenoh's receiving
/// thread waits, the network backs up, and the serving link's own buffer
/// takes the overflow, counted there as missed; nothing is lost here
/// without a count.
type Queue = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Where a service's samples go on this host.
enum Output {
    Values(Pub<[f32], TelemetryHeader>),
    Command(Pub<[f32], CommandHeader>),
    Metrics(Pub<FrameMetrics>),
}

/// One service as a far side receives it: its own counters, and the
/// latency from the serving link's send to this side's receive.
pub struct Lane {
    pub service: Trs,
    pub slice_len: usize,
    subscriber: Queue,
    pub received: u64,
    pub lost: u64,
    pub refused: u64,
    pub bytes: u64,
    next_sequence: Option<u64>,
    latency: hdrhistogram::Histogram<u64>,
    reported: (u64, u64),
}

impl Lane {
    pub fn new(
        session: &zenoh::Session,
        prefix: &str,
        service: Trs,
        slice_len: usize,
        buffer: usize,
    ) -> anyhow::Result<Lane> {
        let subscriber = session
            .declare_subscriber(link::key(prefix, service.tail()))
            .with(zenoh::handlers::FifoChannel::new(buffer.max(1)))
            .wait()
            .map_err(|e| anyhow!("cannot subscribe to {}: {e}", service.key()))?;
        Ok(Lane {
            service,
            slice_len,
            subscriber,
            received: 0,
            lost: 0,
            refused: 0,
            bytes: 0,
            next_sequence: None,
            latency: crate::histogram(),
            reported: (0, 0),
        })
    }

    /// The next sample that arrived, counted: its bytes. A gap in the
    /// serving link's sequence is samples lost on the way (the network, or
    /// this side's buffer overflowing); a sequence that starts again is a
    /// restarted link.
    pub fn take(&mut self) -> Option<Vec<u8>> {
        let sample = self.subscriber.try_recv().ok()??;
        let now = link::unix_ns();
        let bytes = sample.payload().to_bytes().into_owned();
        self.received += 1;
        self.bytes += bytes.len() as u64;
        if let Some(stamp) = sample
            .attachment()
            .and_then(|a| SampleStamp::from_bytes(&a.to_bytes()))
        {
            if let Some(expected) = self.next_sequence {
                if stamp.sequence > expected {
                    self.lost += stamp.sequence - expected;
                }
            }
            self.next_sequence = Some(stamp.sequence + 1);
            let _ = self.latency.record(
                now.saturating_sub(stamp.sent_unix_ns)
                    .clamp(1, 100_000_000_000),
            );
        }
        Some(bytes)
    }

    /// Its figures since the start, the rates over `secs` since the last call.
    pub fn report(&mut self, secs: f64) -> ReceivedService {
        let (r0, b0) = std::mem::replace(&mut self.reported, (self.received, self.bytes));
        ReceivedService {
            service: self.service.key().into(),
            received: self.received,
            lost: self.lost,
            refused: self.refused,
            bytes: self.bytes,
            samples_per_s: (self.received - r0) as f64 / secs.max(1e-9),
            mbytes_per_s: (self.bytes - b0) as f64 / secs.max(1e-9) / 1e6,
            latency_us: crate::latency_us(&self.latency),
        }
    }
}

/// A far side's report to the serving link (`prefix`: the loop's).
/// Best effort: a lost report only ages the peer in the link's status.
pub fn send_report(session: &zenoh::Session, prefix: &str, report: &PeerReport) {
    let _ = session
        .put(
            link::report_key(prefix, &report.zid),
            serde_json::to_vec(report).expect("a report serialises"),
        )
        .wait();
}

/// Wait for the serving link's announcement (until `stop`), checking its
/// interface version.
pub fn await_announce(
    session: &zenoh::Session,
    cfg: &Config,
    stop: &AtomicBool,
) -> anyhow::Result<Option<Announce>> {
    let prefix = &cfg.service.prefix;
    let sub = session
        .declare_subscriber(link::announce_key(prefix))
        .with(zenoh::handlers::RingChannel::new(4))
        .wait()
        .map_err(|e| anyhow!("cannot subscribe to the link's announcement: {e}"))?;
    let t0 = Instant::now();
    let mut said = Instant::now() - Duration::from_secs(60);
    while !stop.load(Ordering::Relaxed) {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200)) {
            let a: Announce = serde_json::from_slice(&s.payload().to_bytes()).map_err(|e| {
                anyhow!("the serving link's announcement is not one this pwfc reads ({e}): run the same pwfc version on both hosts")
            })?;
            if a.interface_version != protocol::services::INTERFACE_VERSION {
                return Err(anyhow!(
                    "the loop's host speaks version {} of the pwfc interface, this host version {}: run the same pwfc version on both",
                    a.interface_version,
                    protocol::services::INTERFACE_VERSION
                ));
            }
            return Ok(Some(a));
        }
        if said.elapsed() > Duration::from_secs(5) {
            tracing::info!(
                connect = %cfg.link.connect.join(", "),
                prefix = %prefix,
                waited_s = t0.elapsed().as_secs(),
                "waiting for the loop's link (pwfcd link serve) to announce the prefix"
            );
            said = Instant::now();
        }
    }
    Ok(None)
}

/// Run until `stop`: the loop's services, republished here.
pub fn mirror(cfg: &Config, stop: &AtomicBool) -> anyhow::Result<()> {
    let remote = cfg.service.prefix.clone();
    let local = if cfg.link.mirror_prefix.is_empty() {
        format!("{remote}-remote")
    } else {
        cfg.link.mirror_prefix.clone()
    };
    iox::init(&cfg.service, iox::Role::Owner)?;
    let Some(session) = crate::open(&cfg.link, Side::Connect, stop)? else {
        return Ok(());
    };
    let zid = session.zid().to_string();
    let Some(announce) = await_announce(&session, cfg, stop)? else {
        return Ok(());
    };
    let names = ServiceNames::new(&local);
    let node = iox::node(&format!("pwfc-mirror:{local}"))?;
    let qos = Qos::telemetry(&cfg.service);
    let mut lanes = Vec::new();
    for a in &announce.services {
        let Some(t) = Trs::from_key(&a.service) else {
            tracing::warn!(service = %a.service, "the loop's link carries a service this pwfc does not know; left out");
            continue;
        };
        let name = names.trs(t);
        let output = match t.payload() {
            Payload::Values => {
                let f = iox::pubsub_slice::<f32, TelemetryHeader>(&node, &name, qos, a.slice_len)?;
                Output::Values(iox::slice_publisher(&f, a.slice_len)?)
            }
            Payload::Command => {
                let f = iox::pubsub_slice::<f32, CommandHeader>(&node, &name, qos, a.slice_len)?;
                Output::Command(iox::slice_publisher(&f, a.slice_len)?)
            }
            Payload::Metrics => {
                let f = iox::pubsub::<FrameMetrics, ()>(&node, &name, qos)?;
                Output::Metrics(iox::publisher(&f)?)
            }
        };
        let lane = Lane::new(
            &session,
            &remote,
            t,
            a.slice_len,
            cfg.link.buffer_frames as usize,
        )?;
        lanes.push((lane, output));
    }
    tracing::info!(
        from = %cfg.link.connect.join(", "),
        remote = %remote,
        local = %local,
        services = %lanes.iter().map(|l| l.0.service.key()).collect::<Vec<_>>().join(", "),
        "the loop's TRS services appear here under the local prefix"
    );
    let host = crate::host_name();
    let mut values = Vec::new();
    let mut last_report = Instant::now();
    let started = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut idle = true;
        for (lane, out) in lanes.iter_mut() {
            while let Some(bytes) = lane.take() {
                idle = false;
                let len = lane.slice_len;
                let sent = match out {
                    Output::Values(p) => decode_values::<TelemetryHeader>(&bytes, len, &mut values)
                        .map(|h| iox::send_slice(p, h, &values)),
                    Output::Command(p) => decode_values::<CommandHeader>(&bytes, len, &mut values)
                        .map(|h| iox::send_slice(p, h, &values)),
                    Output::Metrics(p) => decode_values::<FrameMetrics>(&bytes, 0, &mut values)
                        .map(|m| p.send_copy(m).map(drop).map_err(|e| anyhow!("{e:?}"))),
                };
                match sent {
                    Some(Ok(())) => {}
                    Some(Err(e)) => {
                        return Err(
                            e.context(format!("cannot publish {} here", names.trs(lane.service)))
                        )
                    }
                    None => lane.refused += 1,
                }
            }
        }
        let secs = last_report.elapsed().as_secs_f64();
        if secs >= link::ANNOUNCE_INTERVAL_S {
            last_report = Instant::now();
            let report = PeerReport {
                zid: zid.clone(),
                role: "mirror".into(),
                host: host.clone(),
                local_prefix: local.clone(),
                services: lanes.iter_mut().map(|(l, _)| l.report(secs)).collect(),
                last_offer: None,
            };
            send_report(&session, &remote, &report);
        }
        if idle {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    let secs = started.elapsed().as_secs_f64();
    for (l, _) in lanes.iter_mut() {
        let r = l.report(1.0);
        tracing::info!(
            service = %r.service,
            received = r.received,
            lost = r.lost,
            refused = r.refused,
            samples_per_s = format!("{:.1}", r.received as f64 / secs),
            mbytes_per_s = format!("{:.2}", r.bytes as f64 / secs / 1e6),
            p50_us = format!("{:.0}", r.latency_us.p50),
            p99_us = format!("{:.0}", r.latency_us.p99),
            max_us = format!("{:.0}", r.latency_us.max),
            "mirrored over the run"
        );
    }
    Ok(())
}
