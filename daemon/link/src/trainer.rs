//! `pwfcd trainer`: on another host (a bigger machine), build the filter
//! from the POL the loop's link carries, with the loop's running settings
//! (the announcement's), and offer it back. The daemon validates what it
//! gets on its own newest POL by the rule every filter meets; the trainer's
//! own validation only decides whether it is worth sending.

use crate::mirror::{await_announce, send_report, Lane};
use crate::{decode_values, Side};
use anyhow::{anyhow, Context};
use config::Config;
use protocol::link::{self, PeerReport};
use protocol::services::{TelemetryHeader, Trs};
use rtc::filter::{self, Filter};
use rtc::predictor::TrainingParams;
use service::worker::PolWindow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The configuration to train with: this host's, with the loop host's
/// `[loop]` and `[predictor]` sections in place of its own and the
/// daemon's running settings over them (the link announces both).
pub fn with_settings(base: &Config, announce: &link::Announce) -> anyhow::Result<Config> {
    let settings = &announce.settings;
    let mut table = toml::Table::try_from(base).context("the configuration serialises")?;
    for section in ["loop", "predictor"] {
        let v = announce.sections.get(section).ok_or_else(|| {
            anyhow!(
                "the loop's link announced no [{section}]: run the same pwfc version on both hosts"
            )
        })?;
        let v = toml::Value::try_from(v)
            .map_err(|e| anyhow!("the loop's [{section}] is not a configuration section: {e}"))?;
        table.insert(section.to_string(), v);
    }
    for (key, value) in settings {
        let (section, name) = key
            .split_once('.')
            .ok_or_else(|| anyhow!("the loop announced a setting without a section: {key}"))?;
        let v = service::control::json_to_toml(value)
            .ok_or_else(|| anyhow!("the loop announced {key} = {value}, not a setting's value"))?;
        let slot = table
            .get_mut(section)
            .and_then(|t| t.as_table_mut())
            .ok_or_else(|| anyhow!("the loop announced {key}, which this pwfc does not know: run the same version on both hosts"))?;
        let v = match (slot.get(name), v) {
            (Some(toml::Value::Float(_)), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        slot.insert(name.to_string(), v);
    }
    let text = toml::to_string(&table).context("the configuration serialises")?;
    Config::parse(&text, "<the loop's running settings>", &[])
        .map_err(|e| anyhow!("the loop's running settings do not make a configuration here: {e}"))
}

/// A damage done to every offer on purpose, for the tests of the refusals.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// One value changed after the checksum was taken.
    Checksum,
    /// The package names another geometry than the loop's.
    Geometry,
}

impl std::str::FromStr for Fault {
    type Err = String;
    fn from_str(s: &str) -> Result<Fault, String> {
        match s {
            "checksum" => Ok(Fault::Checksum),
            "geometry" => Ok(Fault::Geometry),
            _ => Err(format!("{s:?}: checksum or geometry")),
        }
    }
}

/// Run until `stop`. `threads`: the build's threads (0: every core).
pub fn trainer(
    cfg: &Config,
    threads: usize,
    fault: Option<Fault>,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let prefix = cfg.service.prefix.clone();
    let Some(session) = crate::open(&cfg.link, Side::Connect, stop)? else {
        return Ok(());
    };
    let zid = session.zid().to_string();
    let Some(mut announce) = await_announce(&session, cfg, stop)? else {
        return Ok(());
    };
    if !announce
        .services
        .iter()
        .any(|s| s.service == Trs::Pol.key())
    {
        return Err(anyhow!(
            "the loop's link does not carry the POL (link.services on the loop's host): add \"pol\" there"
        ));
    }
    let announcements = session
        .declare_subscriber(link::announce_key(&prefix))
        .with(zenoh::handlers::RingChannel::new(2))
        .wait()
        .map_err(|e| anyhow!("cannot subscribe to the link's announcement: {e}"))?;
    let m = announce.actuators;
    let mut pol = Lane::new(&session, &prefix, Trs::Pol, m, 60_000)?;
    let mut run_cfg = with_settings(cfg, &announce)?;
    let capacity =
        |c: &Config| (c.predictor.training_frames + c.predictor.validation_frames) as usize;
    let mut window = PolWindow::new(capacity(&run_cfg), m);
    let host = crate::host_name();
    let par = faer::Par::rayon(threads);
    tracing::info!(
        from = %cfg.link.connect.join(", "),
        prefix = %prefix,
        actuators = m,
        frames = capacity(&run_cfg),
        modes = run_cfg.predictor.modes,
        "the trainer listens to the loop's POL"
    );
    if !announce.takes_filters {
        tracing::warn!("the loop's daemon takes no remote filters (predictor.trainer = \"local\" there): its link will refuse what this trainer offers");
    }
    let (done_tx, done_rx) = mpsc::channel::<(u64, Result<Filter, String>, f64)>();
    let mut building = false;
    let mut last_build: Option<Instant> = None;
    let mut next_id = 1u64;
    let mut last_offer: Option<(u64, f64)> = None;
    let mut values = Vec::new();
    let mut last_report = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut idle = true;
        while let Some(bytes) = pol.take() {
            idle = false;
            match decode_values::<TelemetryHeader>(&bytes, m, &mut values) {
                Some(h) => {
                    window.push(h.frame_counter, &values);
                }
                None => pol.refused += 1,
            }
        }
        if let Ok(Some(s)) = announcements.try_recv() {
            if let Ok(a) = serde_json::from_slice::<link::Announce>(&s.payload().to_bytes()) {
                if a.settings != announce.settings || a.sections != announce.sections {
                    match with_settings(cfg, &a) {
                        Ok(c) => {
                            tracing::info!("the loop's settings changed: the next build uses them");
                            window.resize(capacity(&c));
                            run_cfg = c;
                            last_build = None;
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "the loop's new settings are not usable here; the trainer keeps the old")
                        }
                    }
                }
                announce = a;
            }
        }
        let interval = run_cfg.predictor.rebuild_interval_s;
        let due =
            last_build.is_none_or(|t| interval > 0.0 && t.elapsed().as_secs_f64() >= interval);
        if !building && due && window.full() {
            building = true;
            last_build = Some(Instant::now());
            let id = next_id;
            next_id += 1;
            let segments = window.snapshot();
            let params = TrainingParams::from_config(&run_cfg);
            let validation = run_cfg.predictor.validation_frames as usize;
            let tx = done_tx.clone();
            tracing::info!(id, frames = window.len(), "building a filter");
            std::thread::Builder::new()
                .name("pwfc-remote-train".into())
                .spawn(move || {
                    let t0 = Instant::now();
                    let f = filter::train_segments(&segments, &params, validation, id, par, None);
                    let _ = tx.send((id, f, t0.elapsed().as_secs_f64()));
                })?;
        }
        if let Ok((id, built, seconds)) = done_rx.try_recv() {
            building = false;
            match built {
                Ok(f) => {
                    let geometry = match fault {
                        Some(Fault::Geometry) => "geometry:0000000000000000",
                        _ => announce.geometry.as_str(),
                    };
                    let mut bytes = telemetry::package::encode(&f, geometry);
                    if fault == Some(Fault::Checksum) {
                        let last = bytes.len() - 1;
                        bytes[last] ^= 0x01;
                    }
                    tracing::info!(
                        id,
                        seconds,
                        bytes = bytes.len(),
                        form = if f.factored.is_some() { "factored" } else { "dense" },
                        validation = %f.meta.validation.describe(),
                        "filter built: offered to the loop"
                    );
                    // Block, not drop: a filter of megabytes in fragments
                    // must arrive whole (this is the trainer's thread).
                    session
                        .put(link::offer_key(&prefix), bytes)
                        .congestion_control(zenoh::qos::CongestionControl::Block)
                        .attachment(zid.clone().into_bytes())
                        .wait()
                        .map_err(|e| anyhow!("cannot offer the filter: {e}"))?;
                    last_offer = Some((id, link::unix_ns() as f64 * 1e-9));
                }
                Err(e) => {
                    tracing::warn!(id, reason = %e, "the build was rejected here; nothing offered")
                }
            }
        }
        let secs = last_report.elapsed().as_secs_f64();
        if secs >= link::ANNOUNCE_INTERVAL_S {
            last_report = Instant::now();
            let report = PeerReport {
                zid: zid.clone(),
                role: "trainer".into(),
                host: host.clone(),
                local_prefix: String::new(),
                services: vec![pol.report(secs)],
                last_offer,
            };
            send_report(&session, &prefix, &report);
        }
        if idle {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    Ok(())
}
