//! The hard-real-time thread: wait for a camera frame on shared memory, run
//! the step on it in place, send the command, hand the telemetry to the TRS
//! thread through a preallocated ring, then, before the next frame, adopt a
//! new filter and compute the part of the next prediction that does not
//! need the next frame (so a frame's critical path holds only F_0 x_k). Nothing here allocates, frees, locks, logs or touches a disk
//! (the allocation test in daemon/tests/rt_no_alloc.rs watches this thread).

use super::iox::{self, Pub, Qos, Sub};
use anyhow::anyhow;
use config::Config;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use protocol::services::{
    ControllerMode, FrameInfo, FrameMetrics, ServiceNames, TelemetryHeader, MAX_SLOPES,
};
use protocol::{monotonic_ns, CameraFrame, DmCommand, N_ACTUATORS};
use rtc::filter::Filter;
use rtc::Pipeline;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// One frame of telemetry, from the RT thread to the TRS thread.
#[derive(Clone, Copy)]
pub struct Telemetry {
    pub metrics: FrameMetrics,
    pub pol_nm: [f32; N_ACTUATORS],
    pub residual_nm: [f32; N_ACTUATORS],
    pub slopes: u32,
    pub slopes_px: [f32; MAX_SLOPES],
    pub command: DmCommand,
}

/// Where the RT thread sends its commands.
pub enum CommandSink {
    /// To the embedded simulator's thread, through a lock-free ring.
    Ring(rtrb::Producer<DmCommand>),
    /// To `PREFIX/dm/commands` for a DM in another process. iceoryx2 0.10
    /// allocates a small object per loan (upstream issue #101): this path is
    /// not allocation-free; the embedded default is.
    Service,
}

/// Counters the RT thread keeps and the status line reads.
#[derive(Default)]
pub struct RtCounters {
    pub frames: AtomicU64,
    /// Camera frames that never reached the pipeline (gaps in the frame counter).
    pub frames_lost: AtomicU64,
    pub deadline_misses: AtomicU64,
    /// Telemetry records the TRS ring had no room for.
    pub telemetry_dropped: AtomicU64,
    pub filter_swaps: AtomicU64,
    /// Filters refused at the boundary (wrong size for the history buffer).
    pub filters_refused: AtomicU64,
    pub receive_errors: AtomicU64,
}

pub struct RtContext {
    pub pipeline: Pipeline,
    pub telemetry: rtrb::Producer<Telemetry>,
    /// New filters from the worker.
    pub filters_in: rtrb::Consumer<Box<Filter>>,
    /// Filters taken out of service, to be freed by the worker.
    pub filters_out: rtrb::Producer<Box<Filter>>,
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
    dm: Option<Pub<DmCommand>>,
}

fn open_ports(cfg: &Config, names: &ServiceNames, external_dm: bool) -> anyhow::Result<Ports> {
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
    let dm = if external_dm {
        let f = iox::pubsub::<DmCommand, ()>(&node, &names.dm_commands(), Qos::control())?;
        Some(iox::publisher(&f)?)
    } else {
        None
    };
    Ok(Ports {
        _node: node,
        frames,
        listener,
        dm,
    })
}

/// Run the hard-real-time loop on this thread until `stop` (or `max_frames`).
pub fn run(cfg: &Config, names: &ServiceNames, mut ctx: RtContext) -> anyhow::Result<()> {
    crate::realtime::apply(&cfg.realtime);
    let ports = open_ports(cfg, names, matches!(ctx.commands, CommandSink::Service))?;
    let period = cfg.frame_period_ns();
    let measure_cpu = cfg.realtime.measure_cpu_time;
    let mut command = DmCommand::default();
    let mut last_counter: Option<u64> = None;
    let counters = ctx.counters.clone();
    // The subscriber connects to the camera's publisher on its first
    // receive after the publisher appears, and that allocates (iceoryx2
    // builds the connection): do it here, before the loop. A camera that
    // reconnects later costs those allocations once more.
    let mut pending = first_frame(&ports, &ctx.stop);
    if let Some(h) = ctx.hooks {
        (h.start)();
    }
    let result = loop {
        if ctx.stop.load(Ordering::Relaxed)
            || ctx
                .max_frames
                .is_some_and(|m| counters.frames.load(Ordering::Relaxed) >= m)
        {
            break Ok(());
        }
        // 1. Wait for the next camera frame (spin, or block on the event).
        let received = match pending.take() {
            Some(s) => Ok(Some(s)),
            None => ports.frames.receive(),
        };
        let sample = match received {
            Ok(Some(s)) => s,
            other => {
                // Nothing yet (or a receive error, counted): wait, do not spin hot
                // unless spinning was asked for.
                if other.is_err() {
                    counters.receive_errors.fetch_add(1, Ordering::Relaxed);
                }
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
        let available = monotonic_ns();
        let cpu_start = if measure_cpu { thread_cpu_ns() } else { 0 };
        let frame: &CameraFrame = sample.payload();
        let info = *sample.user_header();
        let k = frame.frame_counter;
        let lost = match last_counter {
            Some(prev) if k > prev + 1 => k - prev - 1,
            _ => 0,
        };
        last_counter = Some(k);

        // 2. The step, on the frame in shared memory (told which command the
        //    hardware had on the mirror, so a late one does not corrupt the POL).
        ctx.pipeline
            .report_mirror(protocol::services::decode_mirror_report(
                info.mirror_command_frame,
            ));
        let step = ctx.pipeline.step(frame, &mut command);
        let camera_ns = frame.timestamp_ns;
        drop(sample);

        // 3. The command out.
        command.timestamp_ns = monotonic_ns();
        match &mut ctx.commands {
            CommandSink::Ring(ring) => {
                let _ = ring.push(command);
            }
            CommandSink::Service => {
                if let Some(dm) = &ports.dm {
                    let _ = dm.send_copy(command);
                }
            }
        }
        let published = monotonic_ns();
        let compute_cpu_ns = if measure_cpu {
            thread_cpu_ns().saturating_sub(cpu_start)
        } else {
            0
        };
        let missed = published > camera_ns + period;
        counters.frames.fetch_add(1, Ordering::Relaxed);
        if lost > 0 {
            counters.frames_lost.fetch_add(lost, Ordering::Relaxed);
        }
        if missed {
            counters.deadline_misses.fetch_add(1, Ordering::Relaxed);
        }

        // 4. Telemetry to the TRS thread, written in place in the ring.
        let mut step = step;
        step.compute_ns = (published - available) as u32;
        let running = ctx.pipeline.running();
        let header = TelemetryHeader {
            frame_counter: k,
            timestamp_ns: camera_ns,
            filter_id: step.filter_id,
            mode: running as u32,
            mix: if running == ControllerMode::Predictor {
                ctx.pipeline.law().mix as f32
            } else {
                0.0
            },
        };
        let metrics = FrameMetrics {
            header,
            step,
            truth: info.truth,
            has_truth: info.has_truth,
            deadline_missed: missed as u32,
            frame_available_ns: available,
            command_published_ns: published,
            frames_lost_before: lost,
            compute_cpu_ns,
        };
        if push_telemetry(&mut ctx.telemetry, &ctx.pipeline, &metrics, &command).is_err() {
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

        ctx.pipeline.prepare_next();
    };
    if let Some(h) = ctx.hooks {
        (h.end)();
    }
    result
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

/// Write one record straight into the ring's memory (no 7 kB copy on the stack).
fn push_telemetry(
    ring: &mut rtrb::Producer<Telemetry>,
    p: &Pipeline,
    metrics: &FrameMetrics,
    command: &DmCommand,
) -> Result<(), ()> {
    let mut chunk = ring.write_chunk_uninit(1).map_err(|_| ())?;
    let (first, _) = chunk.as_mut_slices();
    let t = first[0].as_mut_ptr();
    let slopes = p.slopes_px();
    // SAFETY: `t` points at one slot of the ring that we own until commit;
    // every field is written through raw pointers before the commit makes
    // the slot visible, and all fields are plain data.
    unsafe {
        std::ptr::addr_of_mut!((*t).metrics).write(*metrics);
        std::ptr::addr_of_mut!((*t).command).write(*command);
        std::ptr::addr_of_mut!((*t).slopes).write(slopes.len().min(MAX_SLOPES) as u32);
        let pol = std::ptr::addr_of_mut!((*t).pol_nm) as *mut f32;
        std::ptr::copy_nonoverlapping(p.pol_nm().as_ptr(), pol, N_ACTUATORS);
        let res = std::ptr::addr_of_mut!((*t).residual_nm) as *mut f32;
        std::ptr::copy_nonoverlapping(p.residual_nm().as_ptr(), res, N_ACTUATORS);
        let s = std::ptr::addr_of_mut!((*t).slopes_px) as *mut f32;
        let n = slopes.len().min(MAX_SLOPES);
        std::ptr::copy_nonoverlapping(slopes.as_ptr(), s, n);
        std::ptr::write_bytes(s.add(n), 0, MAX_SLOPES - n);
        chunk.commit_all();
    }
    Ok(())
}
