//! The Telemetry Recording Server thread: takes every frame's telemetry from
//! the hard-real-time thread's ring and publishes it on `PREFIX/trs/*`
//! (POL, residual, slopes, applied command, metrics); keeps the latency
//! histograms and writes the status line; cleans up after subscribers that
//! died (SIGKILL) so their slots are free for new ones.

use crate::rt::{Telemetry, TelemetryValues};
use crate::slab::SlabConsumer;
use crate::status::Sources;
use anyhow::anyhow;
use config::Config;
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use plumbing::iox::{self, Qos, Widths};
use protocol::control::{LoopWindow, Percentiles};
use protocol::services::{
    ControllerMode, FrameMetrics, Payload, ServiceNames, TelemetryHeader, Trs,
};
use protocol::stat::{Stat, WhiteNoise};
use protocol::{monotonic_ns, CommandHeader};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Latency histograms, ns, 3 significant digits up to 10 s.
pub struct Latencies {
    /// Frame available → command published.
    pub compute: Histogram<u64>,
    /// Camera published → frame in the pipeline's hands (wake-up and transport).
    pub wake: Histogram<u64>,
    /// Between consecutive camera frames.
    pub interval: Histogram<u64>,
    /// Compute in the RT thread's CPU time (with `realtime.measure_cpu_time`).
    pub compute_cpu: Histogram<u64>,
}

impl Default for Latencies {
    fn default() -> Self {
        let h = || Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds");
        Latencies {
            compute: h(),
            wake: h(),
            interval: h(),
            compute_cpu: h(),
        }
    }
}

impl Latencies {
    fn record(&mut self, m: &FrameMetrics, previous_camera_ns: Option<u64>) {
        let clamp = |v: u64| v.clamp(1, 10_000_000_000);
        let _ = self.compute.record(clamp(m.compute_latency_ns()));
        let _ = self.wake.record(clamp(m.wake_delay_ns()));
        if m.compute_cpu_ns > 0 {
            let _ = self.compute_cpu.record(clamp(m.compute_cpu_ns));
        }
        if let Some(p) = previous_camera_ns {
            let _ = self
                .interval
                .record(clamp(m.header.timestamp_ns.saturating_sub(p)));
        }
    }

    fn clear(&mut self) {
        self.compute.reset();
        self.wake.reset();
        self.interval.reset();
        self.compute_cpu.reset();
    }

    pub fn merge(&mut self, other: &Latencies) {
        let _ = self.compute.add(&other.compute);
        let _ = self.wake.add(&other.wake);
        let _ = self.interval.add(&other.interval);
        let _ = self.compute_cpu.add(&other.compute_cpu);
    }
}

/// Per-frame values over a window: the status line's, and the last second's
/// that the control socket and systemd's STATUS= read.
struct Window {
    lat: Latencies,
    /// The measurement noise in the POL (protocol::stat::WhiteNoise).
    noise: WhiteNoise,
    residuals: Vec<f64>,
    truths: Vec<f64>,
    strehls: Vec<f64>,
    frames: u64,
    /// Kept across windows: the interval before a window's first frame counts.
    previous_camera: Option<u64>,
}

impl Window {
    fn new(actuators: usize) -> Window {
        Window {
            lat: Latencies::default(),
            noise: WhiteNoise::new(actuators),
            residuals: Vec::new(),
            truths: Vec::new(),
            strehls: Vec::new(),
            frames: 0,
            previous_camera: None,
        }
    }

    fn record(&mut self, m: &FrameMetrics) {
        self.lat.record(m, self.previous_camera);
        self.previous_camera = Some(m.header.timestamp_ns);
        self.residuals.push(m.step.residual_rms_nm as f64);
        if m.has_truth != 0 {
            self.truths.push(m.truth.residual_rms_nm as f64);
            self.strehls.push(m.truth.strehl_k as f64);
        }
        self.frames += 1;
    }

    fn clear(&mut self) {
        self.lat.clear();
        self.residuals.clear();
        self.truths.clear();
        self.strehls.clear();
        self.noise.clear();
        self.frames = 0;
    }

    /// The window's figures; `last` is its newest frame.
    fn summary(&mut self, seconds: f64, last: Option<&FrameMetrics>) -> LoopWindow {
        let us = |h: &Histogram<u64>| Percentiles {
            p50: h.value_at_quantile(0.5) as f64 / 1e3,
            p99: h.value_at_quantile(0.99) as f64 / 1e3,
            p999: h.value_at_quantile(0.999) as f64 / 1e3,
            max: h.max() as f64 / 1e3,
        };
        let r = Stat::of(&mut self.residuals);
        // Real hardware has no truth: None rather than NaN.
        let finite = |v: f64| v.is_finite().then_some(v);
        LoopWindow {
            frame: last.map_or(0, |m| m.header.frame_counter),
            frame_rate_hz: self.frames as f64 / seconds,
            window_s: seconds,
            residual_median_nm: r.median,
            residual_std_nm: r.std,
            true_residual_median_nm: finite(Stat::of(&mut self.truths).median),
            noise_nm: self.noise.rms(),
            strehl_k_median: finite(Stat::of(&mut self.strehls).median),
            compute_us: us(&self.lat.compute),
            wake_up_us: us(&self.lat.wake),
            interval_max_ms: self.lat.interval.max() as f64 / 1e6,
            dark_subapertures: last.map_or(0, |m| m.step.dark_subapertures),
            clipped_actuators: last.map_or(0, |m| m.step.clipped_actuators),
        }
    }
}

/// What the TRS thread returns when the service stops.
#[derive(Default)]
pub struct TrsReport {
    pub frames: u64,
    pub latencies: Latencies,
}

/// What the TRS thread reads from and writes to.
pub struct Links {
    /// Every frame's telemetry from the RT thread.
    pub ring: SlabConsumer<Telemetry>,
    /// The widths of its values (and of the services' slices).
    pub widths: Widths,
    /// What status is made of: the TRS writes the last second's figures
    /// into it and renders its log line from it.
    pub sources: Arc<Sources>,
    /// The loop-health supervisor (None: supervisor.enabled = false).
    pub watch: Option<crate::health::Watch>,
    pub stop: Arc<AtomicBool>,
}

pub fn run(cfg: &Config, names: &ServiceNames, links: Links) -> anyhow::Result<TrsReport> {
    let Links {
        mut ring,
        widths,
        sources,
        mut watch,
        stop,
    } = links;
    let counters = &sources.counters;
    let node = iox::node(&format!("pwfc-trs:{}", names.prefix))?;
    let (ports, total) = Ports::open(&node, names, &cfg.service, widths)?;
    tracing::info!(
        mebibytes = format!("{:.1}", total as f64 / (1u64 << 20) as f64),
        "telemetry publishers ready (size them with service.max_subscribers, subscriber_buffer_frames, history_frames)"
    );

    let interval_ns = (cfg.realtime.status_interval_s * 1e9) as u64;
    let mut report = TrsReport::default();
    let mut window = Window::new(widths.actuators);
    let mut last_status = monotonic_ns();
    let mut last_cleanup = last_status;
    let mut filter_in_service = 0u64;
    let (mut last_change_logged, mut changes_unlogged) = (0u64, 0u64);
    let mut last: Option<FrameMetrics> = None;
    let mut second = Window::new(widths.actuators);
    // The last whole second's noise estimate, carried by each metrics frame.
    let mut noise_nm = f32::NAN;
    let mut last_live = last_status;
    loop {
        let finished = stop.load(Ordering::Relaxed);
        let mut any = false;
        while let Some(r) = ring.pop(|t, values| {
            let v = TelemetryValues::split(values, widths);
            window.noise.push(v.pol_nm);
            second.noise.push(v.pol_nm);
            let published = ports.publish(t, &v, noise_nm);
            if let Some(w) = watch.as_mut() {
                w.observe(t, &v, counters);
            }
            published.map(|()| *t)
        }) {
            let t = r?;
            any = true;
            let m = &t.metrics;
            window.record(m);
            second.record(m);
            if m.header.filter_id != filter_in_service {
                // Logged at most once a second: after lost or overtaken
                // frames the integrator makes a few commands and the
                // predictor returns, which on a loaded machine is many
                // changes a second (the telemetry has each one).
                let now = monotonic_ns();
                if now.saturating_sub(last_change_logged) >= 1_000_000_000 {
                    let mode = ControllerMode::from_u32(m.header.mode)
                        .unwrap_or(ControllerMode::Integrator);
                    tracing::info!(
                        frame = m.header.frame_counter,
                        filter = m.header.filter_id,
                        mode = mode.name(),
                        changes_not_logged = changes_unlogged,
                        "controller changed"
                    );
                    last_change_logged = now;
                    changes_unlogged = 0;
                } else {
                    changes_unlogged += 1;
                }
                filter_in_service = m.header.filter_id;
            }
            report.frames += 1;
            last = Some(*m);
        }
        let now = monotonic_ns();
        if now - last_live >= 1_000_000_000 {
            let seconds = (now - last_live) as f64 * 1e-9;
            let live = second.summary(seconds, last.as_ref());
            noise_nm = live.noise_nm.map_or(f32::NAN, |n| n as f32);
            *sources.live.lock().unwrap() = live;
            if let Some(w) = &watch {
                w.publish();
            }
            second.clear();
            last_live = now;
        }
        if now - last_cleanup > 1_000_000_000 {
            // A subscriber killed with SIGKILL leaves its port behind; free it.
            let c = node.try_cleanup_dead_nodes();
            if c.cleanups > 0 {
                tracing::info!(nodes = c.cleanups, "cleaned up after subscribers that died");
            }
            last_cleanup = now;
        }
        if now - last_status >= interval_ns || (finished && window.frames > 0) {
            status_line(
                (now - last_status) as f64 * 1e-9,
                &mut window,
                last.as_ref(),
                &sources,
            );
            report.latencies.merge(&window.lat);
            window.clear();
            last_status = now;
        }
        if finished {
            break;
        }
        if !any {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    Ok(report)
}

/// The TRS's publishers, one per service of the list (protocol::services::Trs).
struct Ports {
    /// The services whose samples are a TelemetryHeader and values.
    values: Vec<(Trs, iox::Pub<[f32], TelemetryHeader>)>,
    commands: iox::Pub<[f32], CommandHeader>,
    metrics: iox::Pub<FrameMetrics>,
}

impl Ports {
    /// Every TRS service's publisher; the shared memory they preallocate, bytes.
    fn open(
        node: &Node<ipc::Service>,
        names: &ServiceNames,
        s: &config::ServiceConfig,
        widths: Widths,
    ) -> anyhow::Result<(Ports, usize)> {
        let (mut values, mut commands, mut metrics) = (Vec::new(), None, None);
        let mut total = 0;
        for t in Trs::ALL {
            let name = names.trs(t);
            let qos = Qos::of(t.qos(), s);
            let len = widths.of(t.width());
            match t.payload() {
                Payload::Values => {
                    let f = iox::pubsub_slice::<f32, TelemetryHeader>(node, &name, qos, len)?;
                    values.push((t, iox::slice_publisher(&f, len)?));
                }
                Payload::Command => {
                    let f = iox::pubsub_slice::<f32, CommandHeader>(node, &name, qos, len)?;
                    commands = Some(iox::slice_publisher(&f, len)?);
                }
                Payload::Metrics => {
                    metrics = Some(iox::publisher(&iox::pubsub::<FrameMetrics, ()>(
                        node, &name, qos,
                    )?)?);
                }
            }
            total += iox::report_footprint(&name, qos, t.sample_bytes(widths));
        }
        let ports = Ports {
            values,
            commands: commands.ok_or_else(|| anyhow!("no commands service in the TRS list"))?,
            metrics: metrics.ok_or_else(|| anyhow!("no metrics service in the TRS list"))?,
        };
        Ok((ports, total))
    }

    /// Publish one frame's telemetry; its metrics carry `noise_nm`, the
    /// WFS noise the TRS estimated over the last whole second.
    fn publish(&self, t: &Telemetry, v: &TelemetryValues, noise_nm: f32) -> anyhow::Result<()> {
        let header = t.metrics.header;
        for (service, p) in &self.values {
            iox::send_slice(p, header, v.of(*service))
                .map_err(|e| e.context(format!("cannot publish {}", service.key())))?;
        }
        iox::send_slice(&self.commands, t.command, v.command_nm)
            .map_err(|e| e.context("cannot publish the command"))?;
        let metrics = FrameMetrics {
            wfs_noise_nm: noise_nm,
            ..t.metrics
        };
        self.metrics
            .send_copy(metrics)
            .map_err(|e| anyhow!("cannot publish the metrics: {e:?}"))?;
        Ok(())
    }
}

/// The log line every realtime.status_interval_s: the status model over
/// that window, rendered (protocol::render::log_line).
fn status_line(seconds: f64, window: &mut Window, last: Option<&FrameMetrics>, sources: &Sources) {
    let (Some(last), true) = (last, window.frames > 0) else {
        let silent = sources.rt_silent_s();
        if silent > protocol::control::RT_STALL_S {
            tracing::error!("no frames in the last {seconds:.1} s: the real-time thread has not run for {silent:.1} s (hung), so the camera's frames are not read; under systemd its watchdog restarts pwfcd, otherwise restart it");
        } else {
            tracing::warn!("no frames from the camera in the last {seconds:.1} s");
        }
        return;
    };
    let status = sources.status_over(window.summary(seconds, Some(last)));
    tracing::info!("{}", protocol::render::log_line(&status));
}
