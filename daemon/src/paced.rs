//! The service: the step paced at the frame rate from an absolute
//! monotonic clock on its own thread, a reporter thread that prints a status
//! line every few seconds, and tokio waiting for SIGINT/SIGTERM.
//!
//! The loop thread hands each frame's record to the reporter through a
//! preallocated lock-free ring (rtrb); if the reporter falls behind, records
//! are counted as dropped, never waited for.

use crate::summary::{build, Stat};
use config::Config;
use protocol::monotonic_ns;
use rtc::runner::{FrameRecord, LoopStep};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Clone, Copy, Default)]
struct Report {
    record: FrameRecord,
    /// How late the thread woke after the frame's deadline (scheduling delay), ns.
    wake_late_ns: u64,
    /// Simulated camera: time to produce the frame, ns.
    camera_ns: u64,
    deadline_missed: bool,
}

/// Spin on the clock until the deadline (no scheduler wake-up in the way).
fn spin_until(deadline_ns: u64) {
    while monotonic_ns() < deadline_ns {
        std::hint::spin_loop();
    }
}

fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: ts outlives the call; TIMER_ABSTIME needs no remainder pointer.
    unsafe {
        while libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        ) == libc::EINTR
        {}
    }
}

pub fn run(cfg: &Config) -> anyhow::Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let dropped = Arc::new(AtomicU64::new(0));
    let (mut producer, mut consumer) = rtrb::RingBuffer::<Report>::new(1 << 14);
    let (mut hw, mut pipeline) = build(cfg)?;
    let period = cfg.frame_period_ns();
    let rt = cfg.realtime.clone();
    tracing::info!(
        frame_rate_hz = cfg.control.frame_rate_hz,
        "loop closing; SIGINT or SIGTERM stops it"
    );

    let loop_stop = stop.clone();
    let loop_dropped = dropped.clone();
    let rt_thread = std::thread::Builder::new()
        .name("pwfc-rt".into())
        .spawn(move || {
            crate::realtime::apply(&rt);
            let mut loop_step = LoopStep::default();
            let start = monotonic_ns() + period;
            let mut k: u64 = 0;
            while !loop_stop.load(Ordering::Relaxed) {
                let deadline = start + k * period;
                if rt.spin_wait {
                    spin_until(deadline);
                } else {
                    sleep_until(deadline);
                }
                let woke = monotonic_ns();
                let record = match loop_step.run(&mut hw, &mut pipeline) {
                    Ok(r) => r,
                    Err(e) => {
                        tracing::error!(error = %e, "hardware failed; the loop stops");
                        loop_stop.store(true, Ordering::Relaxed);
                        break;
                    }
                };
                let report = Report {
                    record,
                    wake_late_ns: woke.saturating_sub(deadline),
                    camera_ns: record.frame_ready_ns - woke,
                    deadline_missed: loop_step.command().timestamp_ns > deadline + period,
                };
                if producer.push(report).is_err() {
                    loop_dropped.fetch_add(1, Ordering::Relaxed);
                }
                k += 1;
                // If we fell more than a frame behind, skip the lost slots rather than burst.
                let now = monotonic_ns();
                if now > start + (k + 1) * period {
                    k = (now - start) / period;
                }
            }
        })?;

    let interval = Duration::from_secs_f64(cfg.realtime.status_interval_s);
    let reporter_stop = stop.clone();
    let rate = cfg.control.frame_rate_hz;
    let reporter = std::thread::Builder::new()
        .name("pwfc-status".into())
        .spawn(move || {
            let mut window: Vec<Report> = Vec::with_capacity((rate * 120.0) as usize);
            let mut last = monotonic_ns();
            let mut total_frames = 0u64;
            let mut total_misses = 0u64;
            loop {
                let finished = reporter_stop.load(Ordering::Relaxed);
                while let Ok(r) = consumer.pop() {
                    window.push(r);
                }
                let now = monotonic_ns();
                if now - last >= interval.as_nanos() as u64 || (finished && !window.is_empty()) {
                    total_frames += window.len() as u64;
                    total_misses += window.iter().filter(|r| r.deadline_missed).count() as u64;
                    status_line(
                        &window,
                        (now - last) as f64 * 1e-9,
                        total_frames,
                        total_misses,
                        dropped.load(Ordering::Relaxed),
                    );
                    window.clear();
                    last = now;
                }
                if finished {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        })?;

    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        let watch = stop.clone();
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM: stopping"),
            _ = int.recv() => tracing::info!("SIGINT: stopping"),
            _ = async move { while !watch.load(Ordering::Relaxed) { tokio::time::sleep(Duration::from_millis(50)).await } } => {},
        }
        Ok::<(), std::io::Error>(())
    })?;
    stop.store(true, Ordering::Relaxed);
    rt_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the real-time thread panicked"))?;
    reporter
        .join()
        .map_err(|_| anyhow::anyhow!("the status thread panicked"))?;
    tracing::info!("stopped cleanly");
    Ok(())
}

/// One status line: this window's statistics; misses and frames count since the loop closed.
fn status_line(window: &[Report], seconds: f64, total: u64, misses: u64, dropped: u64) {
    if window.is_empty() {
        tracing::warn!("no frames in the last {seconds:.1} s");
        return;
    }
    let stat = |f: &dyn Fn(&Report) -> f64| Stat::of(&mut window.iter().map(f).collect::<Vec<_>>());
    let residual = stat(&|r| r.record.step.residual_rms_nm as f64);
    let truth = stat(&|r| {
        r.record
            .truth
            .map_or(f64::NAN, |t| t.residual_rms_nm as f64)
    });
    let strehl = stat(&|r| r.record.truth.map_or(f64::NAN, |t| t.strehl_k as f64));
    let compute = stat(&|r| r.record.step.compute_ns as f64 / 1e3);
    let camera = stat(&|r| r.camera_ns as f64 / 1e3);
    let late_max = window.iter().map(|r| r.wake_late_ns).max().unwrap_or(0) as f64 / 1e3;
    let clipped = window
        .iter()
        .map(|r| r.record.step.clipped_actuators)
        .max()
        .unwrap_or(0);
    tracing::info!(
        "frame {} | {:.1} Hz | residual {:.1} nm | true {:.1} nm | Strehl(K) {:.3} | step {:.0} µs (median) | sim camera {:.0} µs | wake-up late ≤ {:.0} µs | deadline misses {} of {} frames | dropped reports {} | clipped ≤ {}",
        window.last().map_or(0, |r| r.record.step.frame_counter),
        window.len() as f64 / seconds,
        residual.median,
        truth.median,
        strehl.median,
        compute.median,
        camera.median,
        late_max,
        misses,
        total,
        dropped,
        clipped,
    );
}
