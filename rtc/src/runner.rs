//! Running the step against hardware, unpaced: as fast as the CPU goes.

use crate::pipeline::Pipeline;
use protocol::hardware::{AoHardware, HardwareError};
use protocol::{monotonic_ns, CameraFrame, DmCommand, StepMetrics, TruthMetrics};

/// One frame's record: what the pipeline measured and, from a simulator, the truth.
#[derive(Clone, Copy, Debug, Default)]
pub struct FrameRecord {
    pub step: StepMetrics,
    pub truth: Option<TruthMetrics>,
}

/// Run `frames` frames unpaced; `on_frame` sees every record.
pub fn run_unpaced(
    hw: &mut dyn AoHardware,
    pipeline: &mut Pipeline,
    frames: u64,
    mut on_frame: impl FnMut(&FrameRecord),
) -> Result<(), HardwareError> {
    let mut frame = CameraFrame::new_boxed();
    let mut command = DmCommand::default();
    for _ in 0..frames {
        hw.read_frame(&mut frame)?;
        let t0 = monotonic_ns();
        let mut step = pipeline.step(&frame, &mut command);
        command.timestamp_ns = monotonic_ns();
        step.compute_ns = (command.timestamp_ns - t0) as u32;
        hw.apply_command(&command)?;
        on_frame(&FrameRecord {
            step,
            truth: hw.truth(),
        });
    }
    Ok(())
}
