//! The hard-real-time thread: wait for a camera frame on shared memory, run
//! the step on it in place, send the command, hand the telemetry to the TRS
//! thread through a preallocated ring, then, before the next frame, adopt a
//! new filter and compute the part of the next prediction that does not
//! need the next frame (so a frame's critical path holds only F_0 x_k). Nothing here allocates, frees, locks, logs or touches a disk
//! (the allocation test in daemon/service/tests/rt_no_alloc.rs watches this thread).

use crate::slab::SlabProducer;
use anyhow::anyhow;
use config::Config;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use plumbing::iox::{self, Pub, Qos, Sub, Widths};
use protocol::hardware::CameraDescription;
use protocol::services::{
    ControllerMode, FrameInfo, FrameMetrics, ServiceNames, TelemetryHeader, Trs,
};
use protocol::{monotonic_ns, CameraFrame, CommandHeader, MirrorCommand, StepMetrics};
use rtc::filter::Filter;
use rtc::{ControlLaw, Pipeline};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The fixed part of one frame's telemetry, from the RT thread to the TRS
/// thread; its values follow in the slab ([`TelemetryValues`]).
#[derive(Clone, Copy)]
pub struct Telemetry {
    pub metrics: FrameMetrics,
    pub command: CommandHeader,
}

/// Values a telemetry record carries: the POL, the residual, the slopes
/// and the command's actuators, one after another.
pub fn telemetry_width(w: Widths) -> usize {
    3 * w.actuators + w.slopes
}

/// A telemetry record's values, split.
pub struct TelemetryValues<'a> {
    pub pol_nm: &'a [f32],
    pub residual_nm: &'a [f32],
    pub slopes_px: &'a [f32],
    pub command_nm: &'a [f32],
}

impl<'a> TelemetryValues<'a> {
    /// The parts of `values` (of [`telemetry_width`]).
    pub fn split(values: &'a [f32], w: Widths) -> TelemetryValues<'a> {
        let (pol_nm, rest) = values.split_at(w.actuators);
        let (residual_nm, rest) = rest.split_at(w.actuators);
        let (slopes_px, command_nm) = rest.split_at(w.slopes);
        TelemetryValues {
            pol_nm,
            residual_nm,
            slopes_px,
            command_nm,
        }
    }

    /// The values a TRS service carries.
    pub fn of(&self, service: Trs) -> &'a [f32] {
        match service {
            Trs::Pol => self.pol_nm,
            Trs::Residual => self.residual_nm,
            Trs::Slopes => self.slopes_px,
            Trs::Commands => self.command_nm,
            Trs::Metrics => &[],
        }
    }
}

/// Where the RT thread sends its commands.
pub enum CommandSink {
    /// To the embedded simulator's thread, through a lock-free ring.
    Ring(SlabProducer<CommandHeader>),
    /// To `PREFIX/dm/commands` for a DM in another process. iceoryx2 0.10
    /// allocates a small object per loan (upstream issue #101): this path is
    /// not allocation-free; the embedded default is.
    Service,
}

/// A change to the loop, from the control server, applied between frames.
/// Plain data: nothing to allocate or free on the RT thread.
#[derive(Clone, Copy, Debug)]
pub enum Request {
    /// The configured law, and whether the predictor follows its filter's
    /// chosen g and m (predictor.choose_law).
    Law(ControlLaw, bool),
    Mode(ControllerMode),
    OpenLoop,
    CloseLoop,
    /// Zero the integrators once.
    Flatten,
}

/// Faults injected for the tests of failing safe (environment
/// `PWFC_TEST_FAULT=KIND@N[,KIND@N…]`; docs/operations.md, "Faults and their
/// responses"). Each is off (None) unless named.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Faults {
    /// `rt-stall@N`: stop the RT loop (and its heartbeat) after N frames, as a hung thread would.
    pub rt_stall: Option<u64>,
    /// `rt-panic@N`: panic on the RT thread after N frames.
    pub rt_panic: Option<u64>,
    /// `rt-pause@N`: the RT thread stalls for 50 ms once, after N frames.
    pub rt_pause: Option<u64>,
    /// `camera-panic@N`: panic on the camera thread after it published N frames.
    pub camera_panic: Option<u64>,
    /// `camera-stall@N`: the camera thread stalls for 20 ms once, after it
    /// published N frames (sim.after_stall says what becomes of the slots).
    pub camera_stall: Option<u64>,
    /// `camera-freeze@N`: the camera thread stalls for 700 ms once, after it
    /// published N frames: longer than the mirror's command timeout, which
    /// must not take the camera's own silence for the loop's.
    pub camera_freeze: Option<u64>,
    /// `pol-gap@N`: the filter worker loses every POL frame whose counter is
    /// a multiple of N (gaps in the stream it trains on).
    pub pol_gap: Option<u64>,
    /// `repeat-frame@N`: the camera publishes every N-th frame of the loop twice.
    pub repeat_frame: Option<u64>,
    /// `timestamp-jump@N`: from the N-th frame of the loop on, the camera's
    /// timestamps are 10 s ahead of the clock.
    pub timestamp_jump: Option<u64>,
    /// `dead-subaperture@S`: subaperture S reads zero (a dead readout: no
    /// light, below the dark).
    pub dead_subaperture: Option<u64>,
    /// `stuck-actuator@A`: actuator A stays flat whatever it is commanded.
    pub stuck_actuator: Option<u64>,
    /// `hot-pixel@S`: the first pixel of subaperture S reads full scale.
    pub hot_pixel: Option<u64>,
    /// `no-echo@0`: the camera obeys light-source requests but never echoes
    /// their sequence in `FrameInfo::control_sequence` (a hardware
    /// integration that forgot the handshake).
    pub no_echo: Option<u64>,
}

impl Faults {
    pub const ENV: &'static str = "PWFC_TEST_FAULT";

    /// The faults named in the environment; one it cannot read is reported
    /// (a test that means to inject one must not pass without it).
    pub fn from_env() -> Faults {
        let mut f = Faults::default();
        let Ok(v) = std::env::var(Self::ENV) else {
            return f;
        };
        for item in v.split(',').filter(|s| !s.is_empty()) {
            let parsed = item
                .split_once('@')
                .and_then(|(kind, n)| Some((kind, n.parse::<u64>().ok()?)));
            let slot = match parsed {
                Some(("rt-stall", _)) => &mut f.rt_stall,
                Some(("rt-panic", _)) => &mut f.rt_panic,
                Some(("rt-pause", _)) => &mut f.rt_pause,
                Some(("camera-panic", _)) => &mut f.camera_panic,
                Some(("camera-stall", _)) => &mut f.camera_stall,
                Some(("camera-freeze", _)) => &mut f.camera_freeze,
                Some(("pol-gap", n)) if n > 0 => &mut f.pol_gap,
                Some(("repeat-frame", n)) if n > 0 => &mut f.repeat_frame,
                Some(("timestamp-jump", _)) => &mut f.timestamp_jump,
                Some(("dead-subaperture", _)) => &mut f.dead_subaperture,
                Some(("stuck-actuator", _)) => &mut f.stuck_actuator,
                Some(("hot-pixel", _)) => &mut f.hot_pixel,
                Some(("no-echo", _)) => &mut f.no_echo,
                _ => {
                    tracing::error!(
                        fault = item,
                        "{} names a fault pwfcd does not know: ignored",
                        Self::ENV
                    );
                    continue;
                }
            };
            *slot = parsed.map(|p| p.1);
        }
        f
    }
}

/// Counters the RT thread keeps and the status line reads.
#[derive(Default)]
pub struct RtCounters {
    /// The monotonic time (ns) of the RT loop's last turn, frame or no
    /// frame (it waits at most 20 ms for one): the watchdog's pulse, and
    /// status's `rt_silent_s`.
    pub heartbeat: AtomicU64,
    /// Requests from the control server applied so far.
    pub requests_applied: AtomicU64,
    /// Changes made through the control socket ([`FrameMetrics::settings_generation`]).
    pub settings_generation: AtomicU64,
    /// The pipeline's state after the last request or filter swap.
    pub state: RtState,
    pub frames: AtomicU64,
    /// Camera frames that never reached the pipeline (gaps in the frame counter).
    pub frames_lost: AtomicU64,
    /// Of those, the stale frames this thread skipped after a stall of its
    /// own (realtime.stale_after_frames).
    pub frames_skipped: AtomicU64,
    /// Frames whose exposure the hardware reported with an older command on
    /// the mirror than the latency implies (their commands arrived late).
    pub late_commands: AtomicU64,
    /// Frames a newer one overtook while they waited (the loop fell behind
    /// the camera): observed — slopes, POL, telemetry — but not commanded;
    /// the newest frame's command went out instead.
    pub frames_overtaken: AtomicU64,
    /// Frames commanded by the one matrix K ([`Pipeline::one_matrix_steps`]).
    pub one_matrix_frames: AtomicU64,
    /// Frames that arrived again with the counter of the frame before
    /// (stepped once, the copy dropped).
    pub frames_repeated: AtomicU64,
    /// Frames whose timestamp lay ahead of this thread's clock or further
    /// behind it than the camera buffer reaches: the receive time replaced it.
    pub timestamp_faults: AtomicU64,
    /// Pixels at the camera's full scale in the valid subapertures of the
    /// newest frame (counted after its command is out).
    pub saturated_pixels: AtomicU32,
    /// Frames that held any.
    pub frames_saturated: AtomicU64,
    pub deadline_misses: AtomicU64,
    /// Telemetry records the TRS ring had no room for.
    pub telemetry_dropped: AtomicU64,
    pub filter_swaps: AtomicU64,
    /// Filters refused at the boundary (wrong size for the history buffer).
    pub filters_refused: AtomicU64,
    pub receive_errors: AtomicU64,
}

/// What the pipeline is doing, as the control server reads it.
#[derive(Default)]
pub struct RtState {
    /// [`ControllerMode`] the operator asked for.
    pub mode_requested: AtomicU32,
    /// [`ControllerMode`] that produces the commands.
    pub mode_running: AtomicU32,
    pub loop_closed: AtomicBool,
    /// Id of the filter in the pipeline (0: none).
    pub filter_id: AtomicU64,
    /// Whether that filter fits the law in force.
    pub filter_fits: AtomicBool,
    /// Whether the loop-health supervisor took that filter out of service.
    pub filter_vetoed: AtomicBool,
    /// Camera frame counter of the last frame stepped (the telemetry's).
    pub last_frame: AtomicU64,
    /// The last frame stepped before the latest request took effect: the
    /// request holds from the frame after it.
    pub applied_after_frame: AtomicU64,
}

impl RtState {
    pub fn publish(&self, p: &Pipeline) {
        self.mode_requested
            .store(p.mode() as u32, Ordering::Relaxed);
        self.mode_running
            .store(p.running() as u32, Ordering::Relaxed);
        self.loop_closed.store(p.loop_closed(), Ordering::Relaxed);
        self.filter_id
            .store(p.filter().map_or(0, |f| f.meta.id), Ordering::Relaxed);
        self.filter_fits.store(p.filter_fits(), Ordering::Relaxed);
        self.filter_vetoed
            .store(p.filter_vetoed(), Ordering::Relaxed);
    }
}

pub struct RtContext {
    pub pipeline: Pipeline,
    pub telemetry: SlabProducer<Telemetry>,
    /// New filters from the worker.
    pub filters_in: rtrb::Consumer<Box<Filter>>,
    /// Filters taken out of service, to be freed by the worker.
    pub filters_out: rtrb::Producer<Box<Filter>>,
    /// Changes from the control server.
    pub requests: rtrb::Consumer<Request>,
    /// From the loop-health supervisor (on the telemetry thread): filters
    /// to take out of service (the integrator runs until another filter
    /// arrives, or the operator asks for the predictor again).
    pub vetoes: rtrb::Consumer<u64>,
    /// To and from the thread that prepares K (None: the pipeline
    /// prepares it itself, between frames).
    pub gains: Option<crate::gains::RtEnd>,
    pub commands: CommandSink,
    pub counters: Arc<RtCounters>,
    pub stop: Arc<AtomicBool>,
    /// Stop after this many frames (tests and benchmarks).
    pub max_frames: Option<u64>,
    pub hooks: Option<RtHooks>,
}

/// Called on the RT thread just before its loop and just after it (the
/// allocation test switches its counter here).
#[derive(Clone, Copy)]
pub struct RtHooks {
    pub start: fn(),
    pub end: fn(),
}

struct Ports {
    _node: Node<ipc::Service>,
    frames: Sub<CameraFrame, FrameInfo>,
    listener: Option<Listener<ipc::Service>>,
    dm: Option<Pub<[f32], CommandHeader>>,
}

fn open_ports(
    cfg: &Config,
    names: &ServiceNames,
    external_dm: Option<usize>,
) -> anyhow::Result<Ports> {
    let node = iox::node(&format!("pwfc-rt:{}", names.prefix))?;
    let f = iox::pubsub::<CameraFrame, FrameInfo>(
        &node,
        &names.camera_frames(),
        Qos::camera(&cfg.service),
    )?;
    let frames = iox::subscriber(&f, cfg.service.camera_buffer_frames as usize, 0)?;
    let listener = if cfg.realtime.spin_wait {
        None
    } else {
        Some(
            iox::event(&node, &names.camera_frames())?
                .listener_builder()
                .create()
                .map_err(|e| anyhow!("cannot listen for camera frames: {e:?}"))?,
        )
    };
    let dm = match external_dm {
        Some(actuators) => Some(iox::slice_publisher(
            &iox::dm_commands(&node, names, actuators)?,
            actuators,
        )?),
        None => None,
    };
    Ok(Ports {
        _node: node,
        frames,
        listener,
        dm,
    })
}

/// Run the hard-real-time loop on this thread until `stop` (or `max_frames`).
///
/// However the loop ends — a stop (signal, shutdown, another thread's
/// failure), an error, or a panic, which is caught here — the mirrors are
/// flattened (a zero command: the frozen last command would keep correcting
/// an atmosphere that has moved on, a flat mirror is the state the optics
/// are aligned for) and the log says why. An error or a panic is returned,
/// so the daemon exits non-zero and systemd's `Restart=on-failure` acts. (A
/// process killed outright cannot do this: the camera side flattens the
/// mirror when the commands stop, `camera::COMMAND_TIMEOUT`.)
pub fn run(cfg: &Config, names: &ServiceNames, mut ctx: RtContext) -> anyhow::Result<()> {
    crate::realtime::apply(&cfg.realtime);
    if ctx.gains.is_some() {
        ctx.pipeline.prepare_gains_elsewhere();
    }
    let external = matches!(ctx.commands, CommandSink::Service);
    let ports = open_ports(cfg, names, external.then(|| ctx.pipeline.actuators()))?;
    let hooks = ctx.hooks;
    // The pipeline's command: made (and freed) outside the watched loop.
    let mut command = MirrorCommand::flat(ctx.pipeline.actuators());
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run_loop(cfg, &ports, &mut ctx, &mut command)
    }));
    if let Some(h) = hooks {
        (h.end)();
    }
    // The frame after the last one commanded, so that the mirror takes it
    // as the newest command.
    command.flatten();
    command.timestamp_ns = monotonic_ns();
    command.frame_counter = command.frame_counter.wrapping_add(1);
    send(
        &mut ctx.commands,
        &ports,
        &command.header(),
        &command.actuators_nm,
    );
    ctx.stop.store(true, Ordering::Relaxed);
    match result {
        Ok(Ok(())) => {
            tracing::info!("the real-time loop stopped: mirrors flattened");
            Ok(())
        }
        Ok(Err(e)) => {
            tracing::error!("the real-time loop failed: mirrors flattened");
            Err(e.context("the real-time loop failed; the mirrors were flattened"))
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(anyhow!(
                "the real-time thread panicked ({what}); the mirrors were flattened"
            ))
        }
    }
}

fn send(sink: &mut CommandSink, ports: &Ports, header: &CommandHeader, actuators_nm: &[f32]) {
    match sink {
        CommandSink::Ring(ring) => {
            let _ = ring.push(*header, &[actuators_nm]);
        }
        CommandSink::Service => {
            if let Some(dm) = &ports.dm {
                let _ = iox::send_slice(dm, *header, actuators_nm);
            }
        }
    }
}

fn run_loop(
    cfg: &Config,
    ports: &Ports,
    ctx: &mut RtContext,
    command: &mut MirrorCommand,
) -> anyhow::Result<()> {
    let period = cfg.frame_period_ns();
    let measure_cpu = cfg.realtime.measure_cpu_time;
    let camera = ctx.pipeline.calibration().camera;
    // Lock-step hardware exposes a frame only after the command for the one
    // before: a frame is never stale and never late, however slow.
    let (stale_ns, oldest_ns) = if camera.lock_step {
        (u64::MAX, u64::MAX)
    } else {
        (
            u64::from(cfg.realtime.stale_after_frames) * period,
            // The oldest a frame can be and still be in the camera buffer.
            (u64::from(cfg.service.camera_buffer_frames) + 2) * period,
        )
    };
    let mut paused = false;
    let full_scale = camera.saturation_adu;
    let mut last_counter: Option<u64> = None;
    let counters = ctx.counters.clone();
    // The subscriber connects to the camera's publisher on its first
    // receive after the publisher appears, and that allocates (iceoryx2
    // builds the connection): do it here, before the loop. A camera that
    // reconnects later costs those allocations once more.
    let mut pending = first_frame(ports, &ctx.stop);
    let faults = Faults::from_env();
    if let Some(h) = ctx.hooks {
        (h.start)();
    }
    loop {
        counters.heartbeat.store(monotonic_ns(), Ordering::Relaxed);
        let frames_so_far = counters.frames.load(Ordering::Relaxed);
        match faults {
            Faults {
                rt_stall: Some(n), ..
            } if frames_so_far >= n => {
                // Hung: no frames, no heartbeat, until told to stop.
                while !ctx.stop.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
            Faults {
                rt_panic: Some(n), ..
            } if frames_so_far >= n => {
                panic!("test fault {}: rt-panic after {n} frames", Faults::ENV)
            }
            Faults {
                rt_pause: Some(n), ..
            } if !paused && frames_so_far >= n => {
                paused = true;
                std::thread::sleep(Duration::from_millis(50));
            }
            _ => {}
        }
        if ctx.stop.load(Ordering::Relaxed)
            || ctx
                .max_frames
                .is_some_and(|m| counters.frames.load(Ordering::Relaxed) >= m)
        {
            return Ok(());
        }
        // 1. Wait for the next camera frame (spin, or block on the event).
        let received = match pending.take() {
            Some(s) => Ok(Some(s)),
            None => ports.frames.receive(),
        };
        let sample = match received {
            // After a stall, frames older than realtime.stale_after_frames
            // are skipped to the first young one (or the newest): their
            // commands could only arrive later still. They are counted, and
            // the pipeline sees the gap in the frame counter.
            Ok(Some(s)) if age(&s) > stale_ns => {
                let (s, skipped) = newest(&ports.frames, s, stale_ns);
                // (Frames before the loop's first were never the loop's to lose.)
                if skipped > 0 && last_counter.is_some() {
                    counters
                        .frames_skipped
                        .fetch_add(skipped, Ordering::Relaxed);
                }
                s
            }
            Ok(Some(s)) => s,
            other => {
                // Nothing yet (or a receive error, counted): wait, do not spin hot
                // unless spinning was asked for.
                if other.is_err() {
                    counters.receive_errors.fetch_add(1, Ordering::Relaxed);
                }
                apply_requests(ctx);
                match &ports.listener {
                    Some(l) => {
                        if l.timed_wait(|_| {}, Duration::from_millis(20)).is_err() {
                            counters.receive_errors.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    None => std::hint::spin_loop(),
                }
                continue;
            }
        };
        // A newer frame already waits: this one was overtaken while it
        // waited (the loop is behind the camera). Its command would be
        // replaced by the newer one's at once, and would land later than the
        // latency allows; so it is observed — slopes, POL, history,
        // telemetry — and the newest waiting frame is commanded.
        let mut sample = sample;
        let mut behind = false;
        while let Ok(Some(newer)) = ports.frames.receive() {
            if newer.payload().frame_counter == sample.payload().frame_counter {
                counters.frames_repeated.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            behind = true;
            let Some(admitted) = admit(
                &sample,
                &mut last_counter,
                &counters,
                period,
                oldest_ns,
                &camera,
            )?
            else {
                sample = newer;
                continue;
            };
            let frame: &CameraFrame = sample.payload();
            let info = *sample.user_header();
            ctx.pipeline
                .report_mirror(protocol::services::decode_mirror_report(
                    info.mirror_command_frame,
                ));
            let mut step = ctx.pipeline.observe(frame);
            count_saturated(&ctx.pipeline, frame, full_scale, &counters);
            drop(sample);
            sample = newer;
            let done = monotonic_ns();
            counters.frames_overtaken.fetch_add(1, Ordering::Relaxed);
            if !camera.lock_step {
                counters.deadline_misses.fetch_add(1, Ordering::Relaxed);
            }
            step.compute_ns = (done - admitted.available) as u32;
            // No command for this frame: command_published_ns = 0, and the
            // command recorded for it is the one in force (its timestamp the
            // time that one was sent).
            let metrics = frame_metrics(
                ctx,
                &counters,
                &admitted,
                &info,
                step,
                0,
                !camera.lock_step,
                0,
            );
            let in_force = CommandHeader {
                frame_counter: admitted.k,
                ..command.header()
            };
            if push_telemetry(
                &mut ctx.telemetry,
                &ctx.pipeline,
                &metrics,
                &in_force,
                command,
            )
            .is_err()
            {
                counters.telemetry_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        let cpu_start = if measure_cpu { thread_cpu_ns() } else { 0 };
        let Some(admitted) = admit(
            &sample,
            &mut last_counter,
            &counters,
            period,
            oldest_ns,
            &camera,
        )?
        else {
            // The camera sent this frame again: it was stepped once.
            continue;
        };
        let frame: &CameraFrame = sample.payload();
        let info = *sample.user_header();

        // 2. The step, on the frame in shared memory (told which command the
        //    hardware had on the mirror, so a late one does not corrupt the POL).
        ctx.pipeline
            .report_mirror(protocol::services::decode_mirror_report(
                info.mirror_command_frame,
            ));
        ctx.pipeline.command(frame, command);

        // 3. The command out; then what it did not need (the residual, the
        //    POL and the history, the frame's saturated pixels).
        command.timestamp_ns = monotonic_ns();
        send(
            &mut ctx.commands,
            ports,
            &command.header(),
            &command.actuators_nm,
        );
        let published = monotonic_ns();
        count_saturated(&ctx.pipeline, frame, full_scale, &counters);
        drop(sample);
        let compute_cpu_ns = if measure_cpu {
            thread_cpu_ns().saturating_sub(cpu_start)
        } else {
            0
        };
        let mut step = ctx.pipeline.complete();
        counters
            .late_commands
            .store(ctx.pipeline.late_commands(), Ordering::Relaxed);
        counters
            .one_matrix_frames
            .store(ctx.pipeline.one_matrix_steps(), Ordering::Relaxed);
        let missed = !camera.lock_step && (behind || published > admitted.camera_ns + period);
        if missed {
            counters.deadline_misses.fetch_add(1, Ordering::Relaxed);
        }

        // 4. Telemetry to the TRS thread, written in place in the ring.
        step.compute_ns = (published - admitted.available) as u32;
        let metrics = frame_metrics(
            ctx,
            &counters,
            &admitted,
            &info,
            step,
            published,
            missed,
            compute_cpu_ns,
        );
        let sent = command.header();
        if push_telemetry(&mut ctx.telemetry, &ctx.pipeline, &metrics, &sent, command).is_err() {
            counters.telemetry_dropped.fetch_add(1, Ordering::Relaxed);
        }

        // 5. Between frames: adopt a new filter, if one waits and the old one
        //    can be handed back to be freed elsewhere; then the part of the
        //    next prediction that does not need the next frame.
        if !ctx.filters_out.is_full() {
            if let Ok(new) = ctx.filters_in.pop() {
                match ctx.pipeline.swap_filter(Some(new)) {
                    Ok(old) => {
                        counters.filter_swaps.fetch_add(1, Ordering::Relaxed);
                        counters.state.publish(&ctx.pipeline);
                        if let Some(old) = old {
                            let _ = ctx.filters_out.push(old);
                        }
                    }
                    Err(refused) => {
                        counters.filters_refused.fetch_add(1, Ordering::Relaxed);
                        if let Some(f) = refused {
                            let _ = ctx.filters_out.push(f);
                        }
                    }
                }
            }
        }

        // 6. Changes from the control server take effect at this frame boundary.
        apply_requests(ctx);

        // 7. K for the law and filter in force: install what the gain thread
        //    made, and ask it for what a change needs.
        if let Some(g) = &mut ctx.gains {
            g.serve(&mut ctx.pipeline);
        }

        ctx.pipeline.prepare_next();
    }
}

/// A frame taken from the camera buffer, as the loop accounts for it.
struct Admitted {
    k: u64,
    /// The camera's timestamp, or the receive time where that cannot be right.
    camera_ns: u64,
    /// Frames lost before it (a jump in the counter).
    lost: u64,
    /// When this thread had it in hand.
    available: u64,
}

/// Account for the frame in `sample`: None for a copy of the frame before
/// (a camera that sent it twice: it was stepped once); otherwise its
/// counter, a timestamp this clock can use, and the frames lost before it,
/// all counted. A frame of another size than the `camera` announced ends
/// the loop: the hardware broke the interface.
fn admit(
    sample: &FrameSample,
    last_counter: &mut Option<u64>,
    counters: &RtCounters,
    period: u64,
    oldest_ns: u64,
    camera: &CameraDescription,
) -> anyhow::Result<Option<Admitted>> {
    let available = monotonic_ns();
    let frame: &CameraFrame = sample.payload();
    let k = frame.frame_counter;
    camera.check_frame(frame).map_err(anyhow::Error::msg)?;
    if *last_counter == Some(k) {
        counters.frames_repeated.fetch_add(1, Ordering::Relaxed);
        return Ok(None);
    }
    // A timestamp that cannot be right (ahead of this clock, or older
    // than the camera buffer reaches) is replaced by the receive time,
    // so deadlines and the telemetry stay on this machine's clock.
    let camera_ns = match frame.timestamp_ns {
        t if t > available.saturating_add(period) || available.saturating_sub(t) > oldest_ns => {
            counters.timestamp_faults.fetch_add(1, Ordering::Relaxed);
            available
        }
        t => t,
    };
    counters.state.last_frame.store(k, Ordering::Relaxed);
    let lost = match *last_counter {
        Some(prev) if k > prev + 1 => k - prev - 1,
        _ => 0,
    };
    *last_counter = Some(k);
    counters.frames.fetch_add(1, Ordering::Relaxed);
    if lost > 0 {
        counters.frames_lost.fetch_add(lost, Ordering::Relaxed);
    }
    Ok(Some(Admitted {
        k,
        camera_ns,
        lost,
        available,
    }))
}

/// The frame's pixels at full scale in the valid subapertures (after its
/// command is out, or with no command: an observed frame).
fn count_saturated(p: &Pipeline, frame: &CameraFrame, full_scale: u16, counters: &RtCounters) {
    let saturated = p
        .calibration()
        .centroider
        .saturated_pixels(frame, full_scale);
    counters
        .saturated_pixels
        .store(saturated, Ordering::Relaxed);
    if saturated > 0 {
        counters.frames_saturated.fetch_add(1, Ordering::Relaxed);
    }
}

/// The frame's metrics for the TRS: what produced its command (after lost
/// frames the integrator runs until the predictor's history is contiguous
/// again); `published` 0 for a frame observed without a command.
#[allow(clippy::too_many_arguments)]
fn frame_metrics(
    ctx: &RtContext,
    counters: &RtCounters,
    admitted: &Admitted,
    info: &FrameInfo,
    step: StepMetrics,
    published: u64,
    missed: bool,
    compute_cpu_ns: u64,
) -> FrameMetrics {
    let running = match ctx.pipeline.running() {
        ControllerMode::Predictor if !ctx.pipeline.last_predicted() => ControllerMode::Integrator,
        r => r,
    };
    let header = TelemetryHeader {
        frame_counter: admitted.k,
        timestamp_ns: admitted.camera_ns,
        filter_id: step.filter_id,
        mode: running as u32,
        mix: if running == ControllerMode::Predictor {
            ctx.pipeline.predictor_law().mix as f32
        } else {
            0.0
        },
    };
    FrameMetrics {
        header,
        step,
        truth: info.truth,
        has_truth: info.has_truth,
        deadline_missed: missed as u32,
        reserved_a: 0,
        frame_available_ns: admitted.available,
        command_published_ns: published,
        frames_lost_before: admitted.lost,
        compute_cpu_ns,
        settings_generation: counters.settings_generation.load(Ordering::Relaxed),
        loop_gain: ctx.pipeline.law().gain as f32,
        loop_leak: ctx.pipeline.law().leak as f32,
        // Filled in by the TRS, which estimates it.
        wfs_noise_nm: f32::NAN,
        reserved: 0,
    }
}

/// Apply the control server's requests (allocation-free: plain values).
fn apply_requests(ctx: &mut RtContext) {
    while let Ok(id) = ctx.vetoes.pop() {
        ctx.pipeline.veto_filter(id);
        ctx.counters.state.publish(&ctx.pipeline);
    }
    while let Ok(r) = ctx.requests.pop() {
        match r {
            // The server checked the law against the configuration's rules;
            // the only refusal left (a latency change) it never sends.
            Request::Law(law, follow) => {
                let _ = ctx.pipeline.set_law(law);
                ctx.pipeline.set_follow_law_choice(follow);
            }
            Request::Mode(m) => {
                // Asking for the predictor re-admits a filter the
                // supervisor took out of service.
                if m == ControllerMode::Predictor {
                    ctx.pipeline.clear_veto();
                }
                ctx.pipeline.set_mode(m)
            }
            Request::OpenLoop => ctx.pipeline.open_loop(),
            Request::CloseLoop => ctx.pipeline.close_loop(),
            Request::Flatten => ctx.pipeline.reset(),
        }
        let state = &ctx.counters.state;
        state
            .applied_after_frame
            .store(state.last_frame.load(Ordering::Relaxed), Ordering::Relaxed);
        ctx.counters
            .requests_applied
            .fetch_add(1, Ordering::Release);
        state.publish(&ctx.pipeline);
    }
}

/// CPU time of this thread, ns (a system call: only with `realtime.measure_cpu_time`).
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

type FrameSample = iceoryx2::sample::Sample<ipc::Service, CameraFrame, FrameInfo>;

/// How long ago the frame was exposed, ns (0 for a timestamp ahead of the
/// clock: such a frame is stepped, and its timestamp replaced).
fn age(sample: &FrameSample) -> u64 {
    monotonic_ns().saturating_sub(sample.payload().timestamp_ns)
}

/// From the stale `sample` on, the first frame waiting that is not stale
/// (older than `stale_ns`), or the newest: the ones before it are released
/// unstepped. Returns it with the number of distinct frames skipped.
fn newest(
    frames: &Sub<CameraFrame, FrameInfo>,
    mut sample: FrameSample,
    stale_ns: u64,
) -> (FrameSample, u64) {
    let mut skipped = 0;
    while age(&sample) > stale_ns {
        match frames.receive() {
            Ok(Some(newer)) => {
                // A copy of the frame just passed (a camera that sent it
                // twice) is not another frame skipped.
                if newer.payload().frame_counter != sample.payload().frame_counter {
                    skipped += 1;
                }
                sample = newer;
            }
            _ => break,
        }
    }
    (sample, skipped)
}

/// Wait for the camera's first frame (or `stop`).
fn first_frame(ports: &Ports, stop: &AtomicBool) -> Option<FrameSample> {
    while !stop.load(Ordering::Relaxed) {
        if let Ok(Some(s)) = ports.frames.receive() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    None
}

/// Write one record straight into the ring's memory: `header`, and the
/// actuators of `command` (the one sent, or for a frame observed without
/// one, the one in force).
fn push_telemetry(
    ring: &mut SlabProducer<Telemetry>,
    p: &Pipeline,
    metrics: &FrameMetrics,
    header: &CommandHeader,
    command: &MirrorCommand,
) -> Result<(), crate::slab::Full> {
    ring.push(
        Telemetry {
            metrics: *metrics,
            command: *header,
        },
        &[
            p.pol_nm(),
            p.residual_nm(),
            p.slopes_px(),
            &command.actuators_nm,
        ],
    )
}
