//! `pwfcctl experiment onoff`: the paper's on-sky experiment against the
//! running daemon, through its control socket and PREFIX/trs/metrics.

use anyhow::bail;
use plumbing::client::Client;
use protocol::services::ControllerMode as Controller;
use report::{write_onoff, OnOff, Row};
use std::path::PathBuf;

/// What the live on/off runs.
pub struct LiveOnOffArgs {
    pub out: PathBuf,
    /// Blocks, starting with the predictor.
    pub blocks: u32,
    pub block_seconds: f64,
    /// Frames left out of the statistics after each switch.
    pub discard: u64,
    /// Seconds to wait for a validated filter before the first block.
    pub wait_filter_s: f64,
    /// Metrics frames the subscriber may fall behind (≤ the daemon's
    /// service.subscriber_buffer_frames).
    pub buffer_frames: usize,
    /// Let the worker rebuild during the experiment (default: frozen, so
    /// every predictor block runs one filter).
    pub keep_rebuilding: bool,
}

/// Alternate predictor and integrator blocks on the running daemon
/// (`pwfcctl mode`), read every frame's metrics from PREFIX/trs/metrics, and
/// write the same report as `pwfcd experiment onoff` ([`write_onoff`]), with
/// the achieved frame rate, deadline misses and lost frames beside it. The
/// mode and the rebuild setting the daemon had are restored at the end.
pub fn onoff_live(client: &mut Client, prefix: &str, a: &LiveOnOffArgs) -> anyhow::Result<f64> {
    use plumbing::client::Failure;
    use protocol::control::{Command, ErrorCode};
    use protocol::services::{FrameMetrics, ServiceNames, Trs};
    use std::time::{Duration, Instant};
    if a.blocks < 2 {
        bail!(
            "--blocks {}: at least 2 (one predictor, one integrator block)",
            a.blocks
        );
    }
    if !(a.block_seconds.is_finite() && (1.0..=3600.0).contains(&a.block_seconds)) {
        bail!("--block-seconds {}: allowed 1 to 3600", a.block_seconds);
    }
    if !(a.wait_filter_s.is_finite() && a.wait_filter_s >= 0.0) {
        bail!("--wait-filter {}: a number of seconds ≥ 0", a.wait_filter_s);
    }
    plumbing::outputs::directory(&a.out, "--out")?;
    // SIGINT or SIGTERM end the blocks early; the daemon still gets its
    // mode and rebuild setting back.
    let signals = plumbing::signals::Watch::start()?;
    let interrupted = || {
        anyhow::anyhow!("stopped by SIGINT or SIGTERM: no report written; the daemon's mode and rebuild setting are restored")
    };
    let before = client.status()?;
    // The daemon's iceoryx2 root, as its status gives it.
    let service = config::ServiceConfig {
        iceoryx2_root: if before.iceoryx2_root.is_empty() {
            config::ServiceConfig::default().iceoryx2_root
        } else {
            before.iceoryx2_root.clone()
        },
        ..Default::default()
    };
    plumbing::iox::init(&service, plumbing::iox::Role::Reader)?;
    let names = ServiceNames::new(prefix);
    let node = plumbing::iox::node(&format!("pwfcctl-onoff-{}", std::process::id()))?;
    // The telemetry publishers appear just after the socket: wait for them too.
    let t_open = Instant::now();
    let metrics = loop {
        if let Some(f) =
            plumbing::iox::open_existing::<FrameMetrics, ()>(&node, &names.trs(Trs::Metrics))?
        {
            break f;
        }
        if t_open.elapsed().as_secs_f64() > a.wait_filter_s.max(10.0) {
            bail!(
                "no {} service: is pwfcd running with service.prefix = {prefix:?}?",
                names.trs(Trs::Metrics)
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let sub = plumbing::iox::subscriber(&metrics, a.buffer_frames, 0)?;
    let drain = |into: &mut Vec<FrameMetrics>| -> anyhow::Result<()> {
        while let Some(s) = sub
            .receive()
            .map_err(|e| anyhow::anyhow!("metrics: {e:?}"))?
        {
            into.push(*s.payload());
        }
        Ok(())
    };
    let mode = |c: &mut Client, m: Controller| {
        c.call(&Command::Mode { mode: m })
            .map(|r| r["from_frame"].as_u64().unwrap_or(0))
    };
    // The first block needs a validated filter that fits the law.
    let t0 = Instant::now();
    let mut said = None::<Instant>;
    let mut frames: Vec<FrameMetrics> = Vec::new();
    let first_switch = loop {
        match mode(client, Controller::Predictor) {
            Ok(f) => break f,
            Err(Failure::Reply(r))
                if r.error
                    .as_ref()
                    .is_some_and(|e| e.code == ErrorCode::Refused)
                    && t0.elapsed().as_secs_f64() < a.wait_filter_s =>
            {
                if signals.stopping() {
                    return Err(interrupted());
                }
                if said.is_none_or(|t| t.elapsed() > Duration::from_secs(15)) {
                    eprintln!(
                        "waiting for a filter ({:.0} s of {:.0}): {}",
                        t0.elapsed().as_secs_f64(),
                        a.wait_filter_s,
                        Failure::Reply(r)
                    );
                    said = Some(Instant::now());
                }
                std::thread::sleep(Duration::from_secs(2));
                frames.clear();
                drain(&mut frames)?;
                frames.clear();
            }
            Err(e) => return Err(anyhow::anyhow!("the first predictor block: {e}")),
        }
    };
    let froze = !a.keep_rebuilding && !before.worker.frozen;
    if froze {
        client.call(&Command::Freeze)?;
    }
    let status = client.status()?;
    let mut switches = vec![(first_switch, Controller::Predictor)];
    let run = |client: &mut Client,
               frames: &mut Vec<FrameMetrics>,
               switches: &mut Vec<(u64, Controller)>|
     -> anyhow::Result<()> {
        for b in 0..a.blocks {
            if b > 0 {
                let c = if b % 2 == 0 {
                    Controller::Predictor
                } else {
                    Controller::Integrator
                };
                switches.push((mode(client, c)?, c));
            }
            eprintln!(
                "block {} of {}: {} for {} s",
                b + 1,
                a.blocks,
                switches.last().unwrap().1.name(),
                a.block_seconds
            );
            // A block longer than the daemon's control.idle_timeout_s finds
            // the connection closed: the client connects again (Client::call).
            let t = Instant::now();
            while t.elapsed().as_secs_f64() < a.block_seconds {
                if signals.stopping() {
                    return Err(interrupted());
                }
                drain(frames)?;
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(())
    };
    let outcome = run(client, &mut frames, &mut switches);
    // The frame the last block ended at; then give the daemon its settings back.
    let end = client.status().map(|s| s.window.frame).unwrap_or(u64::MAX);
    if froze {
        let _ = client.call(&Command::Thaw);
    }
    if let Some(m) = before.mode_requested {
        let _ = mode(client, m);
    }
    outcome?;
    std::thread::sleep(Duration::from_millis(300));
    drain(&mut frames)?;
    frames.retain(|m| m.header.frame_counter > first_switch && m.header.frame_counter <= end);
    frames.sort_by_key(|m| m.header.frame_counter);
    if frames.is_empty() {
        bail!("no metrics frames arrived from {}", names.trs(Trs::Metrics));
    }
    // Each frame as a row; the first `discard` frames after a switch are flagged.
    let filter = status.filter.clone().unwrap_or_default();
    let rows: Vec<Row> = frames
        .iter()
        .map(|m| {
            let k = m.header.frame_counter;
            let since = switches
                .iter()
                .rev()
                .find(|s| s.0 < k)
                .map_or(u64::MAX, |s| k - s.0);
            let mode = Controller::from_u32(m.header.mode).unwrap_or(Controller::Integrator);
            Row {
                frame: k,
                phase: "onoff",
                controller: mode,
                mix: m.header.mix as f64,
                history: filter.history as u32,
                training_frames: filter.training_frames as u32,
                alpha_relative: filter.alpha_relative,
                filter_id: m.header.filter_id,
                residual_nm: m.step.residual_rms_nm as f64,
                true_nm: m.truth.residual_rms_nm as f64,
                true_no_tt_nm: m.truth.residual_rms_no_tt_nm as f64,
                strehl: m.truth.strehl_k as f64,
                clipped: m.step.clipped_actuators,
                discarded: since <= a.discard || mode == Controller::Open,
            }
        })
        .collect();
    let (first, last) = (frames[0], frames[frames.len() - 1]);
    let seconds = (last.header.timestamp_ns - first.header.timestamp_ns) as f64 * 1e-9;
    let span = last.header.frame_counter - first.header.frame_counter + 1;
    let lost_in_daemon: u64 = frames.iter().skip(1).map(|m| m.frames_lost_before).sum();
    let missed = frames.iter().filter(|m| m.deadline_missed != 0).count();
    let not_received = span - frames.len() as u64;
    let rate = (frames.len() as f64 - 1.0) / seconds.max(1e-9);
    let filters: std::collections::BTreeSet<u64> = frames
        .iter()
        .map(|m| m.header.filter_id)
        .filter(|&id| id != 0)
        .collect();
    let notes = format!(
        "Live on the running daemon (prefix {prefix}): {} frames over {seconds:.1} s, {rate:.1} Hz of the nominal {} Hz; {missed} deadline misses ({:.2}%), {lost_in_daemon} camera frames lost by the pipeline, {not_received} metrics frames this client missed. Filter{} {} ({}; n = {}, l = {}, α = {:e} of the mean diagonal){}.",
        frames.len(),
        status.nominal_rate_hz,
        100.0 * missed as f64 / frames.len() as f64,
        if filters.len() == 1 { "" } else { "s" },
        filters.iter().map(|id| id.to_string()).collect::<Vec<_>>().join(", "),
        filter.validation,
        filter.history,
        filter.training_frames,
        filter.alpha_relative,
        if froze { "; automatic rebuilds frozen during the run" } else { "" }
    );
    let m = status
        .settings
        .get("predictor.mix")
        .and_then(|v| v.as_f64())
        .unwrap_or(f64::NAN);
    let g = status
        .settings
        .get("loop.gain")
        .and_then(|v| v.as_f64())
        .unwrap_or(f64::NAN);
    write_onoff(
        &OnOff {
            out: &a.out,
            title: format!(
                "Predictor on/off, live on pwfcd (prefix {prefix}): {} blocks of {} s; gain {g}, the integrator blocks at m = 0",
                a.blocks, a.block_seconds
            ),
            m,
            n: filter.history as u32,
            l: filter.training_frames as u32,
            alpha_relative: filter.alpha_relative,
            discard_per_switch: a.discard,
            notes,
            json: serde_json::json!({
                "live": {
                    "prefix": prefix,
                    "frames": frames.len(),
                    "seconds": seconds,
                    "frame_rate_hz": rate,
                    "nominal_rate_hz": status.nominal_rate_hz,
                    "deadline_misses": missed,
                    "frames_lost": lost_in_daemon,
                    "metrics_frames_missed": not_received,
                    "filters": filters,
                    "switch_frames": switches.iter().map(|s| s.0).collect::<Vec<_>>(),
                },
                "filter": filter,
                "settings": status.settings,
            }),
            // The daemon's own estimate over its last second.
            noise_nm: client.status().ok().and_then(|s| s.window.noise_nm),
            // The live daemon's hardware does not say its fitting error.
            fitting_nm: None,
            fitting_every: 0,
        },
        &rows,
    )
}
