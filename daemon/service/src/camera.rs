//! The hardware side of shared memory: a camera that publishes frames on
//! `PREFIX/wfs/frames` at the frame rate and mirrors that take the DM
//! commands. The simulated Keck-II runs here, either on a thread of pwfcd
//! (embedded: commands arrive through a lock-free ring) or as its own process,
//! `pwfcd hardware` (external: commands arrive on `PREFIX/dm/commands`, the
//! light source on `PREFIX/hardware/control`, and the geometry is announced
//! on `PREFIX/hardware/geometry`).
//!
//! [`RemoteHardware`] is the daemon's view of an external camera and DM: it
//! implements [`AoHardware`] over the same services, for calibration.

use crate::clock::Pacer;
use crate::rt::Faults;
use crate::slab::SlabConsumer;
use anyhow::{anyhow, bail};
use config::{AfterStall, Config};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use plumbing::iox::{self, Pub, Qos, Sub};
use protocol::hardware::{AoHardware, HardwareError, LightSource, WfsGeometry};
use protocol::services::{
    decode_mirror_report, encode_mirror_report, light_source_code, light_source_from_code,
    FrameInfo, HardwareControl, HardwareGeometry, ServiceNames,
};
use protocol::{monotonic_ns, CameraFrame, CommandHeader, MirrorCommand};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

/// Where the DM commands come from.
pub enum Commands {
    /// From the pipeline in this process.
    Ring(SlabConsumer<CommandHeader>),
    /// From `PREFIX/dm/commands` (another process).
    Service,
}

/// How long the mirror holds a command once the commands stop: then it is
/// flattened. The loop commands every frame (1 ms at 1 kHz), open or closed;
/// silence this long means its pwfcd hung or was killed, which it cannot
/// answer itself (on every other ending its real-time thread sends a flat
/// command, `rt::run`). Longer than this VM's worst stalls (tens of ms), and
/// counted only while the camera runs: a stall of the camera's own thread,
/// or of the whole machine, restarts it, as the loop had no frames to answer.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(500);

/// The camera's counts as it runs, for status (read from other threads).
#[derive(Default, Debug)]
pub struct CameraCounters {
    pub frames: AtomicU64,
    pub frames_burst: AtomicU64,
    pub frames_lost: AtomicU64,
    pub mirror_flattened_idle: AtomicU64,
}

impl CameraCounters {
    pub fn status(&self) -> protocol::control::CameraStatus {
        protocol::control::CameraStatus {
            frames: self.frames.load(Ordering::Relaxed),
            frames_burst: self.frames_burst.load(Ordering::Relaxed),
            frames_lost: self.frames_lost.load(Ordering::Relaxed),
            mirror_flattened_idle: self.mirror_flattened_idle.load(Ordering::Relaxed),
        }
    }
}

/// What the camera measured about itself.
pub struct ServeReport {
    /// Its counters at the end: frames published, exposures made late after
    /// stalls of this thread and delivered back to back (sim.after_stall =
    /// "burst"), exposures lost to those stalls.
    pub counts: protocol::control::CameraStatus,
    /// How late the camera's clock wake-ups were, ns: the OS's jitter.
    pub wake_late: hdrhistogram::Histogram<u64>,
    /// The mirror was flat when the camera stopped.
    pub mirror_flat: bool,
}

/// Publish camera frames from `hw` at the frame rate until `stop`.
pub fn serve(
    hw: &mut dyn AoHardware,
    cfg: &Config,
    names: &ServiceNames,
    commands: Commands,
    stop: &AtomicBool,
    counters: &CameraCounters,
) -> anyhow::Result<ServeReport> {
    let external = matches!(commands, Commands::Service);
    // The simulator stands in for camera hardware, which never waits for a CPU.
    crate::realtime::sched_fifo(
        cfg.realtime.camera_sched_fifo_priority,
        "simulated camera",
        "realtime.camera_sched_fifo_priority",
    );
    let node = iox::node(&format!("pwfc-camera:{}", names.prefix))?;
    let camera_qos = Qos::camera(&cfg.service);
    let frames = iox::pubsub::<CameraFrame, FrameInfo>(&node, &names.camera_frames(), camera_qos)?;
    iox::report_footprint(
        &names.camera_frames(),
        camera_qos,
        std::mem::size_of::<CameraFrame>(),
    );
    let publisher = iox::publisher(&frames)?;
    let notifier = iox::event(&node, &names.camera_frames())?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("cannot create the frame notifier: {e:?}"))?;
    let actuators = hw.geometry().actuator_positions_m.len();
    let mut inputs = match commands {
        Commands::Ring(ring) => Inputs::Ring(ring),
        Commands::Service => Inputs::Service {
            dm: iox::subscriber(&iox::dm_commands(&node, names, actuators)?, 16, 0)?,
            control: iox::subscriber(
                &iox::pubsub::<HardwareControl, ()>(
                    &node,
                    &names.hardware_control(),
                    Qos::control(),
                )?,
                16,
                1,
            )?,
        },
    };
    let geometry: Option<(Pub<HardwareGeometry>, HardwareGeometry)> = if external {
        let f =
            iox::pubsub::<HardwareGeometry, ()>(&node, &names.hardware_geometry(), Qos::control())?;
        let g = HardwareGeometry::from_geometry(&hw.geometry(), hw.settle_frames())
            .map_err(|e| anyhow!(e))?;
        Some((iox::publisher(&f)?, g))
    } else {
        None
    };

    let mut requested = Requested {
        source: if external {
            LightSource::Dark
        } else {
            LightSource::Science
        },
        control_sequence: 0,
    };
    hw.set_light_source(requested.source);
    let mut pacer = Pacer::new(cfg.frame_period_ns());
    let mut published = 0u64;
    let ring = u64::from(cfg.sim.grabber_ring_frames);
    let mut last_geometry = 0u64;
    let mut wake_late = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)?;
    let faults = Faults::from_env();
    let mut stall = faults.camera_stall;
    let mut freeze = faults.camera_freeze;
    let stuck = match faults.stuck_actuator {
        Some(a) if a as usize >= actuators => {
            anyhow::bail!("test fault stuck-actuator@{a}: there are {actuators} actuators")
        }
        a => a.map(|a| a as usize),
    };
    // A hot pixel: the first of its subaperture; a dead subaperture: all.
    let hot = match faults.hot_pixel {
        Some(s) => Some(subaperture_rows(&*hw, "hot-pixel", s)?.0[0]),
        None => None,
    };
    let full_scale = hw.geometry().camera.saturation_adu;
    let dead = match faults.dead_subaperture {
        Some(s) => Some(subaperture_rows(&*hw, "dead-subaperture", s)?),
        None => None,
    };
    // The wire's commands as the hardware takes them (reused: no allocation per frame).
    let mut applied = MirrorCommand::flat(actuators);
    // When the last command came or this thread last woke from a stall of
    // its own (None: no command yet), and the newest exposure.
    let mut last_command: Option<std::time::Instant> = None;
    let mut last_frame = 0u64;
    while !stop.load(Ordering::Relaxed) {
        if let Some(n) = faults.camera_panic {
            assert!(published < n, "test fault: camera-panic after {n} frames");
        }
        if stall.is_some_and(|n| published >= n) {
            stall = None;
            std::thread::sleep(Duration::from_millis(20));
        }
        if freeze.is_some_and(|n| published >= n) {
            freeze = None;
            std::thread::sleep(Duration::from_millis(700));
        }
        let (late, skipped) = pacer.wait();
        let _ = wake_late.record(late.clamp(1, 10_000_000_000));
        // This thread stalled (or the whole machine did): the loop had no
        // frames to answer meanwhile, so its silence counts from now.
        if skipped > 0 && last_command.is_some() {
            last_command = Some(std::time::Instant::now());
        }
        // This thread stalled past `skipped` slots (sim.after_stall).
        let (backlog, lost) = after_stall(cfg.sim.after_stall, skipped, ring);
        if lost > 0 {
            // The oldest first: a ring that overflows keeps the newest.
            hw.skip_frames(lost);
            counters.frames_lost.fetch_add(lost, Ordering::Relaxed);
        }
        if backlog > 0 {
            counters.frames_burst.fetch_add(backlog, Ordering::Relaxed);
        }
        // The backlog's exposures, oldest first, then this slot's.
        for back in (0..=backlog).rev() {
            if back == backlog || back == 0 {
                // Commands computed since the last frame reach the mirror model
                // first. Through a backlog the mirror holds the command it had
                // when the stall began, as it did while those exposures were
                // made; the loop's commands for them land before this slot's.
                if inputs.take(hw, stuck, &mut applied, &mut requested)? > 0 {
                    last_command = Some(std::time::Instant::now());
                } else if last_command.is_some_and(|t| t.elapsed() > COMMAND_TIMEOUT)
                    && !applied.is_flat()
                {
                    applied.flatten();
                    applied.frame_counter = last_frame;
                    applied.timestamp_ns = monotonic_ns();
                    hw.apply_command(&applied)
                        .map_err(|e| anyhow!("the mirrors refused a flat command: {e}"))?;
                    counters
                        .mirror_flattened_idle
                        .fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "no DM command for {} ms (the loop's pwfcd hung or was killed): the mirror is flattened",
                        COMMAND_TIMEOUT.as_millis()
                    );
                }
            }
            let mut sample = publisher
                .loan_uninit()
                .map_err(|e| anyhow!("cannot loan a camera frame: {e:?}"))?;
            let frame_ptr = sample.payload_mut().as_mut_ptr();
            // SAFETY: the loaned sample is ours until sent; zeroing makes every
            // byte of the plain-data frame initialised before a reference is made.
            let frame = unsafe {
                std::ptr::write_bytes(frame_ptr, 0, 1);
                &mut *frame_ptr
            };
            hw.read_frame(frame)
                .map_err(|e| anyhow!("camera read-out failed: {e}"))?;
            last_frame = frame.frame_counter;
            // A backlog's frames carry their slots' times, as a grabber stamps
            // a frame when it lands in the ring.
            frame.timestamp_ns = if back > 0 {
                pacer.slot_ns(back)
            } else {
                monotonic_ns()
            };
            if faults.timestamp_jump.is_some_and(|n| published >= n) {
                frame.timestamp_ns += 10_000_000_000;
            }
            if let Some((rows, p)) = &dead {
                for &r in rows {
                    frame.pixels[r..r + p].fill(0);
                }
            }
            if let Some(i) = hot {
                frame.pixels[i] = full_scale;
            }
            let truth = hw.truth();
            *sample.user_header_mut() = FrameInfo {
                truth: truth.unwrap_or_default(),
                has_truth: truth.is_some() as u32,
                light_source: light_source_code(requested.source),
                control_sequence: if faults.no_echo.is_some() {
                    0
                } else {
                    requested.control_sequence
                },
                mirror_command_frame: encode_mirror_report(hw.mirror_command_frame()),
            };
            // SAFETY: every byte was initialised above.
            let sample = unsafe { sample.assume_init() };
            // The repeat-frame fault: a second sample with the same frame.
            let again = match faults.repeat_frame {
                Some(n) if published.is_multiple_of(n) => {
                    let mut copy = publisher
                        .loan_uninit()
                        .map_err(|e| anyhow!("cannot loan a camera frame: {e:?}"))?;
                    // SAFETY: the loaned sample is ours until sent; the copy
                    // writes every byte of the plain-data frame before it is
                    // assumed initialised.
                    let copy = unsafe {
                        std::ptr::copy_nonoverlapping(
                            sample.payload(),
                            copy.payload_mut().as_mut_ptr(),
                            1,
                        );
                        *copy.user_header_mut() = *sample.user_header();
                        copy.assume_init()
                    };
                    Some(copy)
                }
                _ => None,
            };
            sample
                .send()
                .map_err(|e| anyhow!("cannot publish a camera frame: {e:?}"))?;
            if let Some(copy) = again {
                copy.send()
                    .map_err(|e| anyhow!("cannot publish a camera frame: {e:?}"))?;
            }
            notify(&notifier);
            published += 1;
            counters.frames.store(published, Ordering::Relaxed);
            if let Some((p, g)) = &geometry {
                let now = monotonic_ns();
                if now - last_geometry > 500_000_000 {
                    p.send_copy(*g)
                        .map_err(|e| anyhow!("cannot publish the geometry: {e:?}"))?;
                    last_geometry = now;
                }
            }
        }
    }
    Ok(ServeReport {
        counts: counters.status(),
        wake_late,
        mirror_flat: applied.is_flat(),
    })
}

/// Where the mirror commands and light-source requests come from, opened.
enum Inputs {
    /// The pipeline in this process (no light-source requests).
    Ring(SlabConsumer<CommandHeader>),
    /// Another process: `PREFIX/dm/commands` and `PREFIX/hardware/control`.
    Service {
        dm: Sub<[f32], CommandHeader>,
        control: Sub<HardwareControl>,
    },
}

/// What the light-source requests set, kept across frames (each frame's
/// header says it).
struct Requested {
    source: LightSource,
    /// Sequence number of the last request obeyed.
    control_sequence: u64,
}

impl Inputs {
    /// Apply every command and light-source request waiting: commands
    /// reach the mirror model before the next exposure. Returns how many
    /// commands came.
    fn take(
        &mut self,
        hw: &mut dyn AoHardware,
        stuck: Option<usize>,
        applied: &mut MirrorCommand,
        requested: &mut Requested,
    ) -> anyhow::Result<usize> {
        let mut commands = 0;
        match self {
            Inputs::Ring(ring) => {
                while let Some(r) = ring.pop(|h, values| apply(hw, h, values, stuck, applied)) {
                    r?;
                    commands += 1;
                }
            }
            Inputs::Service { dm, control } => {
                while let Some(s) = dm.receive().map_err(|e| anyhow!("DM commands: {e:?}"))? {
                    apply(hw, s.user_header(), s.payload(), stuck, applied)?;
                    commands += 1;
                }
                while let Some(s) = control
                    .receive()
                    .map_err(|e| anyhow!("hardware control: {e:?}"))?
                {
                    let c = *s.payload();
                    match light_source_from_code(c.light_source) {
                        Some(l) => {
                            requested.source = l;
                            hw.set_light_source(l);
                            requested.control_sequence = c.sequence;
                        }
                        None => tracing::warn!(
                            code = c.light_source,
                            "ignored a hardware control request with an unknown light source"
                        ),
                    }
                }
            }
        }
        Ok(commands)
    }
}

/// Of `missed` slots after a stall: how many exposures are made now
/// (delivered back to back before the current slot's) and how many are lost.
pub fn after_stall(policy: AfterStall, missed: u64, ring: u64) -> (u64, u64) {
    match policy {
        AfterStall::Pause => (0, 0),
        AfterStall::Drop => (0, missed),
        AfterStall::Burst => {
            let kept = missed.min(ring);
            (kept, missed - kept)
        }
    }
}

/// Subaperture `s`: the frame index of the first pixel of each of its rows,
/// and its pixels per row (for the test faults that act on it).
fn subaperture_rows(
    hw: &dyn AoHardware,
    fault: &str,
    s: u64,
) -> anyhow::Result<(Vec<usize>, usize)> {
    let g = hw.geometry();
    let &(x, y) = g.subaperture_origins.get(s as usize).ok_or_else(|| {
        anyhow!(
            "test fault {fault}@{s}: there are {} subapertures",
            g.subaperture_origins.len()
        )
    })?;
    let p = g.pixels_per_subaperture;
    Ok(((0..p).map(|r| (y + r) * g.camera.width + x).collect(), p))
}

/// Send a command to the mirrors; `stuck`: an actuator that stays flat
/// whatever it is told (a test fault; checked against the geometry at start).
fn apply(
    hw: &mut dyn AoHardware,
    header: &CommandHeader,
    actuators_nm: &[f32],
    stuck: Option<usize>,
    applied: &mut MirrorCommand,
) -> anyhow::Result<()> {
    if !applied.assign_wire(header, actuators_nm) {
        anyhow::bail!(
            "a DM command for {} actuators: this DM has {} (is the daemon configured for another geometry?)",
            actuators_nm.len(),
            applied.actuators_nm.len()
        );
    }
    if let Some(a) = stuck {
        applied.actuators_nm[a] = 0.0;
    }
    hw.apply_command(applied)
        .map_err(|e| anyhow!("the mirrors refused a command: {e}"))
}

fn notify(n: &Notifier<ipc::Service>) {
    // A listener that has gone away is not the camera's problem.
    let _ = n.notify();
}

/// An external camera and DM seen through shared memory, for calibration.
pub struct RemoteHardware {
    _node: Node<ipc::Service>,
    frames: Sub<CameraFrame, FrameInfo>,
    commands: Pub<[f32], CommandHeader>,
    control: Pub<HardwareControl>,
    geometry: WfsGeometry,
    settle_frames: usize,
    sequence: u64,
    truth: Option<protocol::TruthMetrics>,
    mirror: Option<Option<u64>>,
    timeout: Duration,
    /// Set by SIGTERM or SIGINT: every wait ends.
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// Why the hardware cannot be used (a handshake it did not answer):
    /// every later read fails with it.
    failed: Option<String>,
}

/// How long a light-source request waits for a frame that echoes it
/// (the interface's, [`protocol::spec::HANDSHAKE_TIMEOUT_MS`]).
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_millis(protocol::spec::HANDSHAKE_TIMEOUT_MS);

impl RemoteHardware {
    /// Connect to the camera and DM on `names`; waits up to `timeout` for
    /// the hardware to announce itself, or until `stop` is set (then every
    /// later wait ends too).
    pub fn connect(
        cfg: &Config,
        names: &ServiceNames,
        timeout: Duration,
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ) -> anyhow::Result<RemoteHardware> {
        let stopped = || stop.load(std::sync::atomic::Ordering::Relaxed);
        let node = iox::node(&format!("pwfcd-calibration:{}", names.prefix))?;
        let deadline = monotonic_ns() + timeout.as_nanos() as u64;
        let missing = || {
            anyhow!(
                "no camera announced itself on {} within {:.0} s: start the hardware process first (`pwfcd hardware` with the same config), or set service.hardware = \"embedded\"",
                names.hardware_geometry(),
                timeout.as_secs_f64()
            )
        };
        // The geometry service exists once the hardware process runs.
        let geometry_factory = loop {
            if let Some(f) =
                iox::open_existing::<HardwareGeometry, ()>(&node, &names.hardware_geometry())?
            {
                break f;
            }
            if monotonic_ns() > deadline {
                return Err(missing());
            }
            if stopped() {
                bail!("stopped by a signal while waiting for the hardware");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let geometry_sub = iox::subscriber(&geometry_factory, 1, 1)?;
        let announced = loop {
            if let Some(s) = geometry_sub
                .receive()
                .map_err(|e| anyhow!("geometry: {e:?}"))?
            {
                break *s.payload();
            }
            if monotonic_ns() > deadline {
                return Err(missing());
            }
            if stopped() {
                bail!("stopped by a signal while waiting for the hardware");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let geometry = announced
            .to_geometry()
            .map_err(|e| anyhow!("{}: {e}", names.hardware_geometry()))?;
        let frames_f = iox::pubsub::<CameraFrame, FrameInfo>(
            &node,
            &names.camera_frames(),
            Qos::camera(&cfg.service),
        )?;
        let frames = iox::subscriber(&frames_f, cfg.service.camera_buffer_frames as usize, 0)?;
        let actuators = geometry.actuator_positions_m.len();
        let commands =
            iox::slice_publisher(&iox::dm_commands(&node, names, actuators)?, actuators)?;
        let control_f =
            iox::pubsub::<HardwareControl, ()>(&node, &names.hardware_control(), Qos::control())?;
        let c = geometry.camera;
        tracing::info!(
            subapertures = geometry.subaperture_origins.len(),
            actuators,
            frame = format!("{}x{}", c.width, c.height),
            bits = c.bits,
            saturation_adu = c.saturation_adu,
            frame_rate_hz = c.frame_rate_hz,
            tip_tilt_mirror = c.tip_tilt_mirror,
            lock_step = c.lock_step,
            "external camera and DM found"
        );
        Ok(RemoteHardware {
            frames,
            commands,
            control: iox::publisher(&control_f)?,
            geometry,
            settle_frames: announced.settle_frames as usize,
            sequence: 0,
            truth: None,
            mirror: None,
            timeout,
            stop: Some(stop),
            failed: None,
            _node: node,
        })
    }

    /// Whether the hardware answered every handshake so far; why not.
    pub fn healthy(&self) -> anyhow::Result<()> {
        match &self.failed {
            Some(why) => bail!("{why}"),
            None => Ok(()),
        }
    }

    fn stopping(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed))
    }

    fn next_frame(&mut self, frame: &mut CameraFrame) -> Result<FrameInfo, HardwareError> {
        if let Some(why) = &self.failed {
            return Err(HardwareError(why.clone()));
        }
        let deadline = monotonic_ns() + self.timeout.as_nanos() as u64;
        loop {
            if self.stopping() {
                return Err(HardwareError("stopped by a signal".into()));
            }
            match self.frames.receive() {
                Ok(Some(s)) => {
                    let f = s.payload();
                    self.geometry.camera.check_frame(f).map_err(HardwareError)?;
                    frame.copy_from(f);
                    return Ok(*s.user_header());
                }
                Ok(None) => {}
                Err(e) => return Err(HardwareError(format!("camera frames: {e:?}"))),
            }
            if monotonic_ns() > deadline {
                return Err(HardwareError(format!(
                    "no camera frame for {:.0} s: is the hardware process still running?",
                    self.timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }
}

impl AoHardware for RemoteHardware {
    fn geometry(&self) -> WfsGeometry {
        self.geometry.clone()
    }

    /// Ask for the light source and wait until a frame taken with it arrives.
    fn set_light_source(&mut self, source: LightSource) {
        self.sequence += 1;
        let request = HardwareControl {
            sequence: self.sequence,
            light_source: light_source_code(source),
            _reserved: 0,
        };
        if let Err(e) = self.control.send_copy(request) {
            tracing::error!(error = ?e, "cannot send the light-source request");
            return;
        }
        // Frames keep coming whether or not the hardware obeyed: the wait
        // has its own deadline, and a hardware that never echoes the request
        // fails every read after it, with what to fix.
        let mut scratch = CameraFrame::new_boxed();
        let deadline = monotonic_ns() + HANDSHAKE_TIMEOUT.as_nanos() as u64;
        let mut last_echo;
        loop {
            match self.next_frame(&mut scratch) {
                Ok(info) if info.control_sequence >= self.sequence => return,
                Ok(info) => last_echo = info.control_sequence,
                Err(e) => {
                    tracing::error!(error = %e.0, "the camera never confirmed the light-source change");
                    self.failed.get_or_insert(e.0);
                    return;
                }
            }
            if monotonic_ns() > deadline {
                let why = format!(
                    "the hardware did not answer the light-source request {} ({source:?}) within {:.0} s: its frames' FrameInfo.control_sequence stayed at {} — after applying a HardwareControl sample, the hardware must copy its `sequence` into control_sequence of every frame it exposes from then on (protocol::services::FrameInfo; docs/operations.md, \"External hardware: the handshake\")",
                    self.sequence,
                    HANDSHAKE_TIMEOUT.as_secs_f64(),
                    last_echo
                );
                tracing::error!("{why}");
                self.failed = Some(why);
                return;
            }
        }
    }

    fn read_frame(&mut self, frame: &mut CameraFrame) -> Result<(), HardwareError> {
        let info = self.next_frame(frame)?;
        self.truth = (info.has_truth != 0).then_some(info.truth);
        self.mirror = decode_mirror_report(info.mirror_command_frame);
        Ok(())
    }

    /// Send the command, then drop the frames already waiting: they were
    /// exposed before it and would make calibration attribute the previous
    /// poke's slopes to this one. (The settle frames then cover the latency.)
    fn apply_command(&mut self, command: &MirrorCommand) -> Result<(), HardwareError> {
        let m = self.geometry.actuator_positions_m.len();
        if command.actuators_nm.len() != m {
            return Err(HardwareError(format!(
                "a command for {} actuators: the DM announced {m}",
                command.actuators_nm.len()
            )));
        }
        iox::send_slice(&self.commands, command.header(), &command.actuators_nm)
            .map_err(|e| HardwareError(format!("cannot publish a DM command: {e:#}")))?;
        while let Ok(Some(_)) = self.frames.receive() {}
        Ok(())
    }

    fn settle_frames(&self) -> usize {
        self.settle_frames
    }

    fn truth(&self) -> Option<protocol::TruthMetrics> {
        self.truth
    }

    fn mirror_command_frame(&self) -> Option<Option<u64>> {
        self.mirror
    }
}
