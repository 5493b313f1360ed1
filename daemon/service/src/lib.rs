//! The pwfcd service (`pwfcd` / `pwfcd run`): the threads of the daemon
//! and the iceoryx2 services between them.
//!
//! ```text
//!  camera thread (embedded sim)  ──PREFIX/wfs/frames──▶  RT thread (pinned)
//!      ▲  DM commands: slab ring (embedded) or PREFIX/dm/commands  │ slab ring
//!      └──────────────────────────────────────────────────────────┤
//!                                                    TRS thread ──▶ PREFIX/trs/*
//!  filter worker ◀── PREFIX/trs/pol;  new filters ──SPSC ring──▶ RT thread
//! ```
//!
//! Modules, each importing only those listed before it: [`clock`],
//! [`realtime`], [`slab`], [`gains`], [`rt`] (the hard-real-time thread),
//! [`camera`] (the hardware side of shared memory), [`worker`] (the filter
//! worker), [`health`] (the loop-health supervisor's thread side),
//! [`status`] (the one builder of `protocol::control::Status`), [`trs`]
//! (the telemetry thread), [`control`] (the control socket and systemd),
//! [`startup`] (calibration and the pipeline), [`hardware`] (`pwfcd
//! hardware`), [`conformance`] (`pwfcd hardware-check`); this file starts
//! the threads and waits for a stop.
//!
//! What it must never do: put work on the real-time thread that is not the
//! step, the frame wait and the command; allocate, lock, log or touch disk
//! there; let a slow subscriber, the worker or the control socket hold the
//! loop up; put a filter in service that failed validation.

pub mod camera;
pub mod clock;
pub mod conformance;
pub mod control;
pub mod gains;
pub mod hardware;
pub mod health;
pub mod realtime;
pub mod rt;
pub mod slab;
pub mod startup;
pub mod status;
pub mod trs;
pub mod worker;

/// How long a stopping daemon waits for the filter worker to finish a build.
const WORKER_STOP_WAIT: Duration = Duration::from_secs(1);

pub use hardware::run_hardware;

use anyhow::{anyhow, Context};
use config::{Config, HardwarePlacement};
use plumbing::iox;
use protocol::control::WorkerStatus;
use protocol::hardware::{AoHardware, LightSource};
use protocol::services::ServiceNames;
use rt::{CommandSink, RtContext, RtCounters};
use rtc::Pipeline;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use worker::WorkerControl;

/// How a caller other than systemd runs the service (tests, benchmarks).
#[derive(Default, Clone, Copy)]
pub struct Options {
    /// Stop after this many frames instead of waiting for a signal.
    pub max_frames: Option<u64>,
    /// Called on the RT thread just before and just after its loop.
    pub rt_hooks: Option<rt::RtHooks>,
}

/// What a finished run measured.
#[derive(Default)]
pub struct ServiceReport {
    pub frames: u64,
    pub frames_lost: u64,
    /// Of those, skipped by the RT thread after its own stalls.
    pub frames_skipped: u64,
    pub deadline_misses: u64,
    pub telemetry_dropped: u64,
    pub filter_swaps: u64,
    pub latencies: trs::Latencies,
    pub worker: WorkerStatus,
    /// The embedded camera's pacing (None with external hardware).
    pub camera: Option<camera::ServeReport>,
}

/// Sets `stop` when dropped: when the thread that holds it ends, by
/// returning or by a panic, the daemon stops (a dead camera or telemetry
/// thread must not leave a live daemon behind a frozen loop).
pub(crate) struct StopOnExit(Arc<AtomicBool>);

impl Drop for StopOnExit {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

pub(crate) fn join<T>(
    h: std::thread::JoinHandle<anyhow::Result<T>>,
    what: &str,
) -> anyhow::Result<T> {
    h.join()
        .map_err(|_| anyhow!("the {what} thread panicked"))?
        .with_context(|| format!("the {what} thread failed"))
}

/// The camera and mirrors the service runs with.
pub enum Hardware {
    /// In this process, calibrated, with its pipeline: the simulator
    /// (`service.hardware = "embedded"`) or a benchmark's replayed frames.
    Embedded(Box<dyn AoHardware + Send>, Box<Pipeline>),
    /// Another process on `PREFIX/wfs/frames` and `PREFIX/dm/commands`.
    External,
}

/// Run the service until SIGINT/SIGTERM (or `opts.max_frames`) on the
/// hardware `service.hardware` names.
pub fn run(cfg: &Config, opts: Options) -> anyhow::Result<ServiceReport> {
    run_with(cfg, opts, |stop| match cfg.service.hardware {
        HardwarePlacement::Embedded => {
            let (mut hw, pipeline) = crate::startup::build_until(cfg, Some(stop))?;
            hw.set_light_source(LightSource::Science);
            Ok(Hardware::Embedded(Box::new(hw), Box::new(pipeline)))
        }
        HardwarePlacement::External => Ok(Hardware::External),
    })
}

/// Run the service on the hardware `make` sets up, once the single-daemon
/// check has passed and this daemon holds its prefix (so a second daemon is
/// refused even while this one calibrates).
pub fn run_with(
    cfg: &Config,
    opts: Options,
    make: impl FnOnce(&AtomicBool) -> anyhow::Result<Hardware>,
) -> anyhow::Result<ServiceReport> {
    iox::check_shared_memory(
        &cfg.service,
        iox::bound_widths(cfg),
        std::path::Path::new("/dev/shm"),
    )?;
    // Who may change the loop, resolved before the long calibration: an
    // operator or group that does not exist fails now.
    let access = control::Access::from_config(&cfg.control)?;
    iox::init(&cfg.service, iox::Role::Owner)?;
    let names = ServiceNames::new(&cfg.service.prefix);
    let preflight = iox::preflight(&names)?;
    // Holding this node's name is what makes a second daemon refuse to start.
    let _daemon_node = iox::node(&names.daemon_node())?;
    tracing::info!(
        prefix = %names.prefix,
        hardware = ?cfg.service.hardware,
        stale_removed = preflight.removed_stale,
        half_created_removed = preflight.removed_hung,
        "pwfcd starting"
    );
    let stop = Arc::new(AtomicBool::new(false));
    // Signals are handled from here on: SIGTERM during calibration stops cleanly.
    let worker_slot = control::WorkerSlot::default();
    let (serve_tx, serve_rx) = tokio::sync::oneshot::channel();
    let control_thread = control::spawn(stop.clone(), worker_slot.clone(), serve_rx)?;

    // The hardware, calibrated, and what serves it: one start for both
    // placements, so a stop or a failure during calibration ends alike.
    let camera_counters = Arc::new(camera::CameraCounters::default());
    let started = make(&stop).and_then(|hardware| match hardware {
        Hardware::Embedded(mut hw, pipeline) => {
            let geometry = hw.geometry();
            let (dm_tx, dm_rx) = slab::slab(64, pipeline.actuators());
            let (cfg, names, stop) = (cfg.clone(), names.clone(), stop.clone());
            let counters = camera_counters.clone();
            let camera = std::thread::Builder::new()
                .name("pwfc-camera".into())
                .spawn(move || {
                    let _stop = StopOnExit(stop.clone());
                    camera::serve(
                        hw.as_mut(),
                        &cfg,
                        &names,
                        camera::Commands::Ring(dm_rx),
                        &stop,
                        &counters,
                    )
                })?;
            Ok((*pipeline, Some(camera), CommandSink::Ring(dm_tx), geometry))
        }
        Hardware::External => {
            let mut remote = camera::RemoteHardware::connect(
                cfg,
                &names,
                Duration::from_secs(30),
                stop.clone(),
            )?;
            let pipeline = crate::startup::calibrated_pipeline(&mut remote, cfg, Some(&stop))?;
            remote.set_light_source(LightSource::Science);
            remote.healthy()?;
            Ok((pipeline, None, CommandSink::Service, remote.geometry()))
        }
    });
    let (pipeline, camera, sink, geometry) = match started {
        Ok(s) => s,
        Err(_) if stop.load(Ordering::Relaxed) => {
            tracing::info!("stopped during calibration");
            let _ = control_thread.join();
            return Ok(ServiceReport::default());
        }
        Err(e) => {
            stop.store(true, Ordering::Relaxed);
            let _ = control_thread.join();
            return Err(e);
        }
    };
    let embedded_camera = camera.is_some();
    // External hardware's own rate and pacing from here on.
    let adopted = startup::adopt_camera(cfg, &geometry.camera);
    let cfg = &adopted;
    let first_filter_id = pipeline.filter().map_or(0, |f| f.meta.id) + 1;

    // The rings between the threads, preallocated here.
    let widths = iox::Widths {
        actuators: pipeline.actuators(),
        slopes: pipeline.slopes_px().len(),
    };
    let (tel_tx, tel_rx) = slab::slab(
        cfg.service.telemetry_ring_frames as usize,
        rt::telemetry_width(widths),
    );
    let (filters_tx, filters_rx) = rtrb::RingBuffer::new(2);
    let (retired_tx, retired_rx) = rtrb::RingBuffer::new(4);
    let (requests_tx, requests_rx) = rtrb::RingBuffer::new(64);
    // K for the critical path, prepared on a thread of its own at every
    // change of the law or the filter (two boxes besides the pipeline's).
    let (heads_tx, heads_rx) = std::sync::mpsc::channel();
    if let Some(f) = pipeline
        .filter()
        .filter(|f| f.has_head_reconstructor(pipeline.calibration().reconstructor.len()))
    {
        let _ = heads_tx.send((f.meta.id, f.head_reconstructor.clone()));
    }
    let (gains_rt, gains_thread) = gains::spawn(
        pipeline.calibration().reconstructor.clone(),
        vec![pipeline.spare_gains(), pipeline.spare_gains()],
        heads_rx,
        stop.clone(),
    )?;
    let counters = Arc::new(RtCounters::default());
    // The state is readable (status, mode) from the moment the socket opens.
    counters.state.publish(&pipeline);
    let worker_control = Arc::new(WorkerControl::new(cfg));
    let _ = worker_slot.set(worker_control.clone());
    // The loop-health supervisor, on the telemetry thread.
    let (vetoes_tx, vetoes_rx) = rtrb::RingBuffer::new(16);
    let supervisor_status = Arc::new(Mutex::new(protocol::control::SupervisorStatus::default()));
    let watch = cfg.supervisor.enabled.then(|| {
        health::Watch::new(
            cfg,
            pipeline.actuators(),
            pipeline.calibration().stroke_nm,
            vetoes_tx,
            supervisor_status.clone(),
        )
    });

    // What status is made of: the one model the socket, systemd and the
    // log line render.
    let sources = Arc::new(status::Sources {
        cfg: Mutex::new(cfg.clone()),
        counters: counters.clone(),
        worker: worker_control.clone(),
        live: Mutex::new(protocol::control::LoopWindow::default()),
        supervisor: cfg.supervisor.enabled.then(|| supervisor_status.clone()),
        camera: embedded_camera.then(|| camera_counters.clone()),
        started: std::time::Instant::now(),
        geometry,
        link: Mutex::new(None),
    });
    let trs = {
        let (cfg, names, sources, stop) =
            (cfg.clone(), names.clone(), sources.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-trs".into())
            .spawn(move || {
                let _stop = StopOnExit(stop.clone());
                trs::run(
                    &cfg,
                    &names,
                    trs::Links {
                        ring: tel_rx,
                        widths,
                        sources,
                        watch,
                        stop: stop.clone(),
                    },
                )
            })?
    };
    let workers = worker::spawn(
        cfg,
        &names,
        worker::Links {
            filters_to_rt: filters_tx,
            heads_to_gains: heads_tx,
            retired: retired_rx,
            first_id: first_filter_id,
            control: worker_control.clone(),
            stop: stop.clone(),
            model: worker::LoopModel {
                seen_modes: pipeline.calibration().controlled_modes.clone(),
                reconstructor: pipeline.calibration().reconstructor.clone(),
            },
        },
    )?;
    let rt_thread = {
        let ctx = RtContext {
            pipeline,
            telemetry: tel_tx,
            filters_in: filters_rx,
            filters_out: retired_tx,
            requests: requests_rx,
            vetoes: vetoes_rx,
            gains: Some(gains_rt),
            commands: sink,
            counters: counters.clone(),
            stop: stop.clone(),
            max_frames: opts.max_frames,
            hooks: opts.rt_hooks,
        };
        let (cfg, names, stop) = (cfg.clone(), names.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-rt".into())
            .spawn(move || {
                let r = rt::run(&cfg, &names, ctx);
                stop.store(true, Ordering::Relaxed);
                r
            })?
    };
    // The control socket, now that there is a loop to control.
    let socket = if cfg.control.socket.is_empty() {
        protocol::control::default_socket(&cfg.service.prefix)
    } else {
        std::path::PathBuf::from(&cfg.control.socket)
    };
    match control::bind(&socket, &cfg.control) {
        Ok(listener) => {
            let shared = Arc::new(control::Shared {
                sources: sources.clone(),
                actuators: widths.actuators,
                requests: Mutex::new(requests_tx),
                stop: stop.clone(),
                access,
                clients: Default::default(),
                readers: Default::default(),
            });
            let _ = serve_tx.send((shared, listener, socket.clone()));
            tracing::info!(socket = %socket.display(), "control socket ready (pwfcctl status)");
        }
        Err(e) => {
            stop.store(true, Ordering::Relaxed);
            let _ = rt_thread.join();
            return Err(e);
        }
    }
    tracing::info!(
        frame_rate_hz = cfg.r#loop.frame_rate_hz,
        "loop closed; SIGINT or SIGTERM stops it"
    );

    // Wait for a stop (signal, shutdown, max_frames) or a thread that ends.
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let fatal_by = Duration::from_millis(500);
    let t_stop = std::time::Instant::now();
    while !rt_thread.is_finished() && t_stop.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let rt_result = join(rt_thread, "real-time");
    if let Err(e) = &rt_result {
        // Fail fast: the mirror is flat, the filter worker may be mid-build;
        // exit non-zero now so that systemd restarts the service.
        tracing::error!(error = %format!("{e:#}"), "fatal: the real-time loop ended with an error");
        let t = std::time::Instant::now();
        while camera.as_ref().is_some_and(|c| !c.is_finished()) && t.elapsed() < fatal_by {
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = control_thread.join();
        return Err(rt_result.unwrap_err());
    }
    let camera_report = match camera {
        Some(c) => match join(c, "camera") {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "fatal: the camera thread failed; the loop had no frames");
                let _ = control_thread.join();
                return Err(e);
            }
        },
        None => None,
    };
    let trs_report = match join(trs, "telemetry") {
        Ok(r) => r,
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "fatal: the telemetry thread failed");
            let _ = control_thread.join();
            return Err(e);
        }
    };
    // A build in progress is not waited for beyond WORKER_STOP_WAIT: it
    // holds nothing the process must release, and a stop should not take a
    // build's time (seconds at Keck size, a minute at HAKA's, more on a
    // loaded machine).
    let t = std::time::Instant::now();
    while workers.iter().any(|w| !w.is_finished()) && t.elapsed() < WORKER_STOP_WAIT {
        std::thread::sleep(Duration::from_millis(10));
    }
    for w in workers {
        if !w.is_finished() {
            tracing::info!("the filter worker is mid-build: its filter is abandoned");
            continue;
        }
        w.join()
            .map_err(|_| anyhow!("a filter worker thread panicked"))?;
    }
    gains_thread
        .join()
        .map_err(|_| anyhow!("the thread that prepares K panicked"))?;
    rt_result?;
    let _ = control_thread.join();
    let report = ServiceReport {
        frames: counters.frames.load(Ordering::Relaxed),
        frames_lost: counters.frames_lost.load(Ordering::Relaxed),
        frames_skipped: counters.frames_skipped.load(Ordering::Relaxed),
        deadline_misses: counters.deadline_misses.load(Ordering::Relaxed),
        telemetry_dropped: counters.telemetry_dropped.load(Ordering::Relaxed),
        filter_swaps: counters.filter_swaps.load(Ordering::Relaxed),
        latencies: trs_report.latencies,
        worker: sources.status().worker,
        camera: camera_report,
    };
    tracing::info!(
        frames = report.frames,
        camera_frames_skipped = report.camera.as_ref().map_or(0, |c| c.counts.frames_lost),
        camera_frames_burst = report.camera.as_ref().map_or(0, |c| c.counts.frames_burst),
        "stopped cleanly"
    );
    Ok(report)
}
