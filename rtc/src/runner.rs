//! Driving the step against hardware: one frame at a time ([`LoopStep`],
//! used by the paced service and the experiments) or unpaced, as fast as the
//! CPU goes ([`run_unpaced`]).

use crate::pipeline::Pipeline;
use protocol::hardware::{AoHardware, HardwareError};
use protocol::{monotonic_ns, CameraFrame, MirrorCommand, StepMetrics, TruthMetrics};
use std::sync::mpsc;

/// One frame's record: what the pipeline measured and, from a simulator, the truth.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameRecord {
    pub step: StepMetrics,
    pub truth: Option<TruthMetrics>,
    /// CLOCK_MONOTONIC when the camera frame was in hand (before the step).
    pub frame_ready_ns: u64,
}

/// The buffers of one loop iteration: read a frame, run the step, send the command.
pub struct LoopStep {
    frame: Box<CameraFrame>,
    command: MirrorCommand,
}

impl LoopStep {
    /// Buffers for a loop of `actuators` ([`Pipeline::actuators`]).
    pub fn new(actuators: usize) -> LoopStep {
        LoopStep {
            frame: CameraFrame::new_boxed(),
            command: MirrorCommand::flat(actuators),
        }
    }

    /// Read a frame, compute the command (the critical path, timed into
    /// `compute_ns`), apply it, then complete the step and prepare the next.
    pub fn run<H: AoHardware + ?Sized>(
        &mut self,
        hw: &mut H,
        pipeline: &mut Pipeline,
    ) -> Result<FrameRecord, HardwareError> {
        hw.read_frame(&mut self.frame)?;
        let mirror = hw.mirror_command_frame();
        let (step, frame_ready_ns) =
            step_on(pipeline, &self.frame, mirror, &mut self.command, |c| {
                hw.apply_command(c)
            })?;
        Ok(FrameRecord {
            step,
            truth: hw.truth(),
            frame_ready_ns,
        })
    }

    /// The command sent by the last [`LoopStep::run`].
    pub fn command(&self) -> &MirrorCommand {
        &self.command
    }
}

/// The step on a frame in hand: the command (the critical path, timed into
/// `compute_ns` from now until it is ready), `send` it, then complete the
/// step and prepare the next. Returns the metrics and when the frame was in hand.
fn step_on<E>(
    pipeline: &mut Pipeline,
    frame: &CameraFrame,
    mirror: Option<Option<u64>>,
    command: &mut MirrorCommand,
    send: impl FnOnce(&MirrorCommand) -> Result<(), E>,
) -> Result<(StepMetrics, u64), E> {
    let frame_ready_ns = monotonic_ns();
    pipeline.report_mirror(mirror);
    pipeline.command(frame, command);
    command.timestamp_ns = monotonic_ns();
    send(command)?;
    let mut step = pipeline.complete();
    step.compute_ns = (command.timestamp_ns - frame_ready_ns) as u32;
    pipeline.prepare_next();
    Ok((step, frame_ready_ns))
}

/// Run `frames` frames unpaced; `on_frame` sees every record and the pipeline
/// after its step (for its POL, residual, slopes).
///
/// Where the hardware can expose a frame before it needs the last command
/// ([`AoHardware::frames_ahead`], a simulator with a latency of two frames
/// or more), the hardware runs on a second thread one frame ahead of the
/// pipeline: the same frames, commands and records as one frame at a time
/// (tested), in about the time of the slower of the two.
pub fn run_unpaced<H: AoHardware + Send + ?Sized>(
    hw: &mut H,
    pipeline: &mut Pipeline,
    frames: u64,
    mut on_frame: impl FnMut(&FrameRecord, &Pipeline),
) -> Result<(), HardwareError> {
    if hw.frames_ahead() == 0 || frames < 2 {
        return run_in_turn(hw, pipeline, frames, on_frame);
    }
    let ahead = hw.frames_ahead() as u64;
    // Frames in flight: the one the pipeline has, `ahead` more, one spare.
    let buffers = ahead as usize + 2;
    let (frame_tx, frame_rx) = mpsc::sync_channel::<Exposed>(buffers);
    let (empty_tx, empty_rx) = mpsc::sync_channel::<Box<CameraFrame>>(buffers);
    // Commands go to the hardware's thread and come back to be reused.
    let (command_tx, command_rx) = mpsc::sync_channel::<MirrorCommand>(buffers);
    let (used_tx, used_rx) = mpsc::sync_channel::<MirrorCommand>(buffers);
    let actuators = pipeline.actuators();
    for _ in 0..buffers {
        empty_tx
            .send(CameraFrame::new_boxed())
            .expect("receiver held here");
        used_tx
            .send(MirrorCommand::flat(actuators))
            .expect("receiver held here");
    }
    std::thread::scope(|scope| {
        let camera = std::thread::Builder::new()
            .name("pwfc-sim-hardware".into())
            .spawn_scoped(scope, move || -> Result<(), HardwareError> {
                for k in 0..frames {
                    // Before exposure k the hardware needs command k − 1 − ahead.
                    if k > ahead {
                        let Ok(command) = recv_spinning(&command_rx) else {
                            return Ok(()); // the pipeline stopped (its error is returned)
                        };
                        hw.apply_command(&command)?;
                        let _ = used_tx.send(command);
                    }
                    let Ok(mut frame) = recv_spinning(&empty_rx) else {
                        return Ok(());
                    };
                    hw.read_frame(&mut frame)?;
                    let exposed = Exposed {
                        frame,
                        truth: hw.truth(),
                        mirror: hw.mirror_command_frame(),
                    };
                    if frame_tx.send(exposed).is_err() {
                        return Ok(());
                    }
                }
                // The commands of the last frames, as the sequential loop
                // leaves them applied.
                for command in command_rx.iter() {
                    hw.apply_command(&command)?;
                }
                Ok(())
            })
            .expect("spawn the simulated hardware's thread");
        let mut command = MirrorCommand::flat(actuators);
        for _ in 0..frames {
            let Ok(exposed) = recv_spinning(&frame_rx) else {
                break; // the hardware's thread ended: its error below
            };
            let sent = step_on(
                pipeline,
                &exposed.frame,
                exposed.mirror,
                &mut command,
                |c| {
                    let mut copy = recv_spinning(&used_rx).map_err(|_| ())?;
                    copy.assign(c);
                    command_tx.send(copy).map_err(|_| ())
                },
            );
            let Ok((step, frame_ready_ns)) = sent else {
                break; // the hardware's thread ended: its error below
            };
            let _ = empty_tx.send(exposed.frame);
            on_frame(
                &FrameRecord {
                    step,
                    truth: exposed.truth,
                    frame_ready_ns,
                },
                pipeline,
            );
        }
        drop(command_tx);
        drop(frame_rx);
        drop(empty_tx);
        match camera.join() {
            Ok(result) => result,
            Err(panic) => std::panic::resume_unwind(panic),
        }
    })
}

/// Receive, spinning for up to two milliseconds before blocking: each thread
/// has a CPU of its own here, and a wake-up from a blocked receive cost more
/// than a frame's work on a loaded VM (most of the overlap was lost to it).
fn recv_spinning<T>(rx: &mpsc::Receiver<T>) -> Result<T, mpsc::RecvError> {
    let start = std::time::Instant::now();
    loop {
        for _ in 0..64 {
            match rx.try_recv() {
                Ok(v) => return Ok(v),
                Err(mpsc::TryRecvError::Disconnected) => return Err(mpsc::RecvError),
                Err(mpsc::TryRecvError::Empty) => std::hint::spin_loop(),
            }
        }
        if start.elapsed() > std::time::Duration::from_millis(2) {
            return rx.recv();
        }
    }
}

/// A frame from the hardware's thread with what the hardware knew of it.
struct Exposed {
    frame: Box<CameraFrame>,
    truth: Option<TruthMetrics>,
    mirror: Option<Option<u64>>,
}

/// [`run_unpaced`] one frame at a time on this thread.
pub fn run_in_turn<H: AoHardware + ?Sized>(
    hw: &mut H,
    pipeline: &mut Pipeline,
    frames: u64,
    mut on_frame: impl FnMut(&FrameRecord, &Pipeline),
) -> Result<(), HardwareError> {
    let mut step = LoopStep::new(pipeline.actuators());
    for _ in 0..frames {
        let record = step.run(hw, pipeline)?;
        on_frame(&record, pipeline);
    }
    Ok(())
}
