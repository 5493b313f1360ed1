//! The mirror's dead-man (`camera::COMMAND_TIMEOUT`): the simulated camera
//! flattens the mirror when the loop stops answering its frames, and never
//! for a silence of its own. The camera thread freezes once for 700 ms
//! (`PWFC_TEST_FAULT=camera-freeze@N`), longer than the 500 ms timeout, as a
//! whole-VM stall freezes it; a loop that answers every frame it gets must
//! keep its mirror. The control case: the same loop falling silent for
//! 800 ms while the camera runs has its mirror flattened, once.

mod common;

use protocol::CommandHeader;
use std::time::{Duration, Instant};

const FREEZE_AFTER: u64 = 300;

/// Run the camera with a loop that answers each frame with a non-flat
/// command one frame late, except for `silent` (seconds) from its frame `silent_from` on.
/// Returns how often the camera flattened the mirror, and the slots it
/// missed (delivered in a burst or lost: the freeze shows there).
fn answered(name: &str, frames: usize, silent_from: usize, silent: f64) -> (u64, u64) {
    let mut camera = common::Camera::start(&format!("deadman-{name}"), &[], 2048);
    let actuators = camera.actuators;
    let shape = vec![5.0f32; actuators];
    let mut received = 0usize;
    let mut quiet_until: Option<Instant> = None;
    let mut pending: Option<u64> = None;
    let t0 = Instant::now();
    while received < frames {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{name}: frames stopped"
        );
        let Some(sample) = camera.frames.receive().unwrap() else {
            std::thread::sleep(Duration::from_micros(100));
            continue;
        };
        received += 1;
        if received == silent_from {
            quiet_until = Some(Instant::now() + Duration::from_secs_f64(silent));
        }
        // The machine froze with the camera, after its frame FREEZE_AFTER:
        // the loop answers that frame only after the freeze, so the camera
        // wakes to no command, 700 ms after the last.
        if received as u64 == FREEZE_AFTER {
            std::thread::sleep(Duration::from_millis(720));
        }
        // Each frame is answered when the next arrives.
        let previous = pending.replace(sample.payload().frame_counter);
        if quiet_until.is_some_and(|t| Instant::now() < t) {
            continue;
        }
        if let Some(frame_counter) = previous {
            let header = CommandHeader {
                frame_counter,
                timestamp_ns: protocol::monotonic_ns(),
                tip_tilt_nm_per_m: [0.0; 2],
            };
            camera
                .commands
                .push(header, &[&shape])
                .expect("the camera takes every command");
        }
    }
    let c = camera.stop().counts;
    (c.mirror_flattened_idle, c.frames_burst + c.frames_lost)
}

#[test]
fn the_mirror_is_flattened_when_the_loop_falls_silent_and_never_when_the_camera_froze() {
    // SAFETY: set before any thread of this test binary reads the
    // environment (this binary has this one test).
    unsafe { std::env::set_var("PWFC_TEST_FAULT", format!("camera-freeze@{FREEZE_AFTER}")) };

    // The loop answers every frame; the camera's own 700 ms freeze is no
    // silence of the loop's.
    let (flattened, missed) = answered("answering", 1500, usize::MAX, 0.0);
    println!("answering loop: flattened {flattened} times; {missed} slots missed in the freeze");
    assert!(
        missed >= 650,
        "the camera did not freeze: {missed} slots missed"
    );
    assert_eq!(flattened, 0, "the camera's own freeze flattened the mirror");

    // The loop falls silent for 800 ms after its 1000th frame while the
    // camera runs: flattened once, then the commands take the mirror back.
    let (flattened, _) = answered("silent", 2200, 1000, 0.8);
    println!("loop silent 0.8 s: flattened {flattened} times");
    assert_eq!(
        flattened, 1,
        "a silent loop's mirror was not flattened once"
    );
}
