//! The Telemetry Recording Server thread: takes every frame's telemetry from
//! the hard-real-time thread's ring and publishes it on `PREFIX/trs/*`
//! (POL, residual, slopes, applied command, metrics); keeps the latency
//! histograms and writes the status line; cleans up after subscribers that
//! died (SIGKILL) so their slots are free for new ones.

use super::iox::{self, Qos, Widths};
use super::rt::{RtCounters, Telemetry, TelemetryValues};
use super::slab::SlabConsumer;
use super::worker::WorkerStatus;
use crate::summary::Stat;
use anyhow::anyhow;
use config::Config;
use hdrhistogram::Histogram;
use protocol::control::{LoopWindow, Percentiles};
use protocol::services::{ControllerMode, FrameMetrics, ServiceNames, TelemetryHeader};
use protocol::{monotonic_ns, CommandHeader};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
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
#[derive(Default)]
struct Window {
    lat: Latencies,
    residuals: Vec<f64>,
    truths: Vec<f64>,
    strehls: Vec<f64>,
    frames: u64,
    /// Kept across windows: the interval before a window's first frame counts.
    previous_camera: Option<u64>,
}

impl Window {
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
            strehl_k_median: finite(Stat::of(&mut self.strehls).median),
            compute_us: us(&self.lat.compute),
            wake_up_us: us(&self.lat.wake),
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
    pub counters: Arc<RtCounters>,
    pub worker: Arc<super::worker::WorkerControl>,
    /// The last second's figures, for status.
    pub live: Arc<Mutex<LoopWindow>>,
    /// The loop-health supervisor (None: supervisor.enabled = false).
    pub watch: Option<super::health::Watch>,
    pub stop: Arc<AtomicBool>,
}

pub fn run(cfg: &Config, names: &ServiceNames, links: Links) -> anyhow::Result<TrsReport> {
    let Links {
        mut ring,
        widths,
        counters,
        worker,
        live,
        mut watch,
        stop,
    } = links;
    let node = iox::node(&format!("pwfc-trs:{}", names.prefix))?;
    let qos = Qos::telemetry(&cfg.service);
    let values = |name: &str, len: usize| -> anyhow::Result<_> {
        let f = iox::pubsub_slice::<f32, TelemetryHeader>(&node, name, qos, len)?;
        iox::slice_publisher(&f, len)
    };
    let ports = Ports {
        pol: values(&names.pol(), widths.actuators)?,
        residual: values(&names.residual(), widths.actuators)?,
        slopes: values(&names.slopes(), widths.slopes)?,
        commands: iox::slice_publisher(
            &iox::pubsub_slice::<f32, CommandHeader>(
                &node,
                &names.commands(),
                qos,
                widths.actuators,
            )?,
            widths.actuators,
        )?,
        metrics: iox::publisher(&iox::pubsub::<FrameMetrics, ()>(
            &node,
            &names.metrics(),
            qos,
        )?)?,
    };
    let values_bytes = iox::slice_sample_bytes::<f32, TelemetryHeader>;
    let total = iox::report_footprint(&names.pol(), qos, values_bytes(widths.actuators))
        + iox::report_footprint(&names.residual(), qos, values_bytes(widths.actuators))
        + iox::report_footprint(&names.slopes(), qos, values_bytes(widths.slopes))
        + iox::report_footprint(
            &names.commands(),
            qos,
            iox::slice_sample_bytes::<f32, CommandHeader>(widths.actuators),
        )
        + iox::report_footprint(&names.metrics(), qos, std::mem::size_of::<FrameMetrics>());
    tracing::info!(
        mebibytes = format!("{:.1}", total as f64 / (1u64 << 20) as f64),
        "telemetry publishers ready (size them with service.max_subscribers, subscriber_buffer_frames, history_frames)"
    );

    let interval_ns = (cfg.realtime.status_interval_s * 1e9) as u64;
    let mut report = TrsReport::default();
    let mut window = Window::default();
    let mut last_status = monotonic_ns();
    let mut last_cleanup = last_status;
    let mut filter_in_service = 0u64;
    let (mut last_change_logged, mut changes_unlogged) = (0u64, 0u64);
    let mut last: Option<FrameMetrics> = None;
    let mut second = Window::default();
    let mut last_live = last_status;
    loop {
        let finished = stop.load(Ordering::Relaxed);
        let mut any = false;
        while let Some(r) = ring.pop(|t, values| {
            let v = TelemetryValues::split(values, widths);
            let published = ports.publish(t, &v);
            if let Some(w) = watch.as_mut() {
                w.observe(t, &v, &counters);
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
            *live.lock().unwrap() = second.summary(seconds, last.as_ref());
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
                &counters,
                &worker.status.lock().unwrap(),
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

/// The TRS's publishers.
struct Ports {
    pol: iox::Pub<[f32], TelemetryHeader>,
    residual: iox::Pub<[f32], TelemetryHeader>,
    slopes: iox::Pub<[f32], TelemetryHeader>,
    commands: iox::Pub<[f32], CommandHeader>,
    metrics: iox::Pub<FrameMetrics>,
}

impl Ports {
    fn publish(&self, t: &Telemetry, v: &TelemetryValues) -> anyhow::Result<()> {
        let header = t.metrics.header;
        let err = |what: &'static str| {
            move |e: anyhow::Error| e.context(format!("cannot publish {what}"))
        };
        iox::send_slice(&self.pol, header, v.pol_nm).map_err(err("POL"))?;
        iox::send_slice(&self.residual, header, v.residual_nm).map_err(err("the residual"))?;
        iox::send_slice(&self.slopes, header, v.slopes_px).map_err(err("the slopes"))?;
        iox::send_slice(&self.commands, t.command, v.command_nm).map_err(err("the command"))?;
        self.metrics
            .send_copy(t.metrics)
            .map_err(|e| anyhow!("cannot publish the metrics: {e:?}"))?;
        Ok(())
    }
}

fn status_line(
    seconds: f64,
    window: &mut Window,
    last: Option<&FrameMetrics>,
    c: &RtCounters,
    w: &WorkerStatus,
) {
    let (Some(last), true) = (last, window.frames > 0) else {
        tracing::warn!("no frames from the camera in the last {seconds:.1} s");
        return;
    };
    let s = window.summary(seconds, Some(last));
    let mode = ControllerMode::from_u32(last.header.mode).unwrap_or(ControllerMode::Integrator);
    let filter = match &w.last {
        Some(m) => {
            let age = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64())
                - m.built_unix_s;
            format!(
                "filter {} ({:.0} s old, built in {:.1} s, score {:.3})",
                m.id, age, m.build_seconds, m.validation.score
            )
        }
        None => format!(
            "no filter yet ({} of {} POL frames)",
            w.frames_held, w.frames_needed
        ),
    };
    let or_na = |v: Option<f64>, digits: usize| v.map_or("n/a".into(), |v| format!("{v:.digits$}"));
    tracing::info!(
        "frame {} | {:.1} Hz | {} m={:.2} | residual {:.1} nm | true {} nm | Strehl(K) {} | compute µs p50 {:.0} p99 {:.0} p99.9 {:.0} max {:.0} | wake-up µs p50 {:.0} max {:.0} | interval max {:.2} ms | misses {} | lost frames {} | telemetry dropped {} | {} | rebuilds {} rejected {} | POL gaps {} | receive errors {} | filters refused {}",
        s.frame,
        s.frame_rate_hz,
        mode.name(),
        last.header.mix,
        s.residual_median_nm,
        or_na(s.true_residual_median_nm, 1),
        or_na(s.strehl_k_median, 3),
        s.compute_us.p50,
        s.compute_us.p99,
        s.compute_us.p999,
        s.compute_us.max,
        s.wake_up_us.p50,
        s.wake_up_us.max,
        window.lat.interval.max() as f64 / 1e6,
        c.deadline_misses.load(Ordering::Relaxed),
        c.frames_lost.load(Ordering::Relaxed),
        c.telemetry_dropped.load(Ordering::Relaxed),
        filter,
        w.builds,
        w.rejected,
        w.pol_gaps,
        c.receive_errors.load(Ordering::Relaxed),
        c.filters_refused.load(Ordering::Relaxed),
    );
}
