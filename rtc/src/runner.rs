//! Driving the step against hardware: one frame at a time ([`LoopStep`],
//! used by the paced service and the experiments) or unpaced, as fast as the
//! CPU goes ([`run_unpaced`]).

use crate::pipeline::Pipeline;
use protocol::hardware::{AoHardware, HardwareError};
use protocol::{monotonic_ns, CameraFrame, DmCommand, StepMetrics, TruthMetrics};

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
    command: DmCommand,
}

impl Default for LoopStep {
    fn default() -> Self {
        LoopStep {
            frame: CameraFrame::new_boxed(),
            command: DmCommand::default(),
        }
    }
}

impl LoopStep {
    /// Read a frame, compute the command (the critical path, timed into
    /// `compute_ns`), apply it, then complete the step and prepare the next.
    pub fn run(
        &mut self,
        hw: &mut dyn AoHardware,
        pipeline: &mut Pipeline,
    ) -> Result<FrameRecord, HardwareError> {
        hw.read_frame(&mut self.frame)?;
        let frame_ready_ns = monotonic_ns();
        pipeline.report_mirror(hw.mirror_command_frame());
        pipeline.command(&self.frame, &mut self.command);
        self.command.timestamp_ns = monotonic_ns();
        hw.apply_command(&self.command)?;
        let mut step = pipeline.complete();
        step.compute_ns = (self.command.timestamp_ns - frame_ready_ns) as u32;
        pipeline.prepare_next();
        Ok(FrameRecord {
            step,
            truth: hw.truth(),
            frame_ready_ns,
        })
    }

    /// The command sent by the last [`LoopStep::run`].
    pub fn command(&self) -> &DmCommand {
        &self.command
    }
}

/// Run `frames` frames unpaced; `on_frame` sees every record and the pipeline
/// after its step (for its POL, residual, slopes).
pub fn run_unpaced(
    hw: &mut dyn AoHardware,
    pipeline: &mut Pipeline,
    frames: u64,
    mut on_frame: impl FnMut(&FrameRecord, &Pipeline),
) -> Result<(), HardwareError> {
    let mut step = LoopStep::default();
    for _ in 0..frames {
        let record = step.run(hw, pipeline)?;
        on_frame(&record, pipeline);
    }
    Ok(())
}
