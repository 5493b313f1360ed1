//! A stall of the thread reading the simulated camera: the exposures it
//! missed are lost, as a real camera's unread frames are.

use protocol::hardware::AoHardware;
use protocol::CameraFrame;
use sim::SimulatedAo;

/// Reading 3 frames, skipping 5 and reading one more gives the frame a
/// camera that never stalled gives at its ninth read: counter 8 and the
/// same atmosphere (the open-loop truth depends on nothing else), bit for bit.
#[test]
fn skipped_frames_move_the_counter_and_the_atmosphere_on() {
    let cfg = config::Config::embedded(&["sim.samples_per_subaperture=4".to_string()]).unwrap();
    let mut frame = CameraFrame::new_boxed();
    let mut steady = SimulatedAo::new(&cfg);
    for _ in 0..9 {
        steady.read_frame(&mut frame).unwrap();
    }
    let (want_counter, want) = (frame.frame_counter, steady.truth().unwrap());
    let mut stalled = SimulatedAo::new(&cfg);
    for _ in 0..3 {
        stalled.read_frame(&mut frame).unwrap();
    }
    stalled.skip_frames(5);
    stalled.read_frame(&mut frame).unwrap();
    let got = stalled.truth().unwrap();
    assert_eq!(frame.frame_counter, want_counter);
    assert_eq!(want_counter, 8);
    assert_eq!(
        got.open_loop_rms_nm.to_bits(),
        want.open_loop_rms_nm.to_bits()
    );
    assert_eq!(
        got.open_loop_rms_no_tt_nm.to_bits(),
        want.open_loop_rms_no_tt_nm.to_bits()
    );
}
