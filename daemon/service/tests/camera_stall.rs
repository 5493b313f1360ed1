//! The simulated camera after a stall of its own thread
//! (`PWFC_TEST_FAULT=camera-stall@N`: 20 ms once), in each `sim.after_stall`
//! policy, read off its frames on shared memory. The truths are the clock's:
//! a 20 ms stall at 1 kHz passes about 20 slots, and a camera on its own
//! clock keeps one frame per slot.

mod common;

use service::camera;
use std::time::{Duration, Instant};

const PERIOD: u64 = 1_000_000;
const STALL_AFTER: u64 = 300;
const FRAMES: usize = 700;

/// What one run of the camera delivered: frame counters and timestamps.
struct Delivered {
    counters: Vec<u64>,
    stamps: Vec<u64>,
    report: camera::ServeReport,
}

impl Delivered {
    /// Frames missing between consecutive deliveries (counter jumps).
    fn gaps(&self) -> u64 {
        self.counters.windows(2).map(|w| w[1] - w[0] - 1).sum()
    }
    /// Timestamp span in periods, less the counter span: how far the
    /// camera's time fell behind its clock (0 for a camera on its clock).
    fn time_behind_counter(&self) -> f64 {
        let n = self.counters.len() - 1;
        let t = (self.stamps[n] - self.stamps[0]) as f64 / PERIOD as f64;
        t - (self.counters[n] - self.counters[0]) as f64
    }
    /// The longest run of intervals exactly one period long: frames stamped
    /// with their slots' times, back to back.
    fn longest_exact_run(&self) -> usize {
        let (mut best, mut run) = (0, 0);
        for w in self.stamps.windows(2) {
            run = if w[1] - w[0] == PERIOD { run + 1 } else { 0 };
            best = best.max(run);
        }
        best
    }
}

fn deliver(policy: &str, ring: u32) -> Delivered {
    let camera = common::Camera::start(
        &format!("stall-{policy}-{ring}"),
        &[
            format!("sim.after_stall={policy}"),
            format!("sim.grabber_ring_frames={ring}"),
        ],
        4,
    );
    let (mut counters, mut stamps) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    while counters.len() < FRAMES {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{policy}: frames stopped"
        );
        match camera.frames.receive().unwrap() {
            Some(s) => {
                counters.push(s.payload().frame_counter);
                stamps.push(s.payload().timestamp_ns);
            }
            None => std::thread::sleep(Duration::from_micros(200)),
        }
    }
    let report = camera.stop();
    Delivered {
        counters,
        stamps,
        report,
    }
}

#[test]
fn after_its_own_stall_the_camera_bursts_drops_or_pauses_as_configured() {
    // SAFETY: set before any thread of this test binary reads the
    // environment (this binary has this one test).
    unsafe { std::env::set_var("PWFC_TEST_FAULT", format!("camera-stall@{STALL_AFTER}")) };

    // Burst: no frame lost, the time on the clock's grid, and the stall's
    // ≈ 19 missed slots delivered back to back at their slots' times.
    let burst = deliver("burst", 32);
    println!(
        "burst: gaps {} | behind {:.2} periods | exact run {} | burst {} lost {}",
        burst.gaps(),
        burst.time_behind_counter(),
        burst.longest_exact_run(),
        burst.report.counts.frames_burst,
        burst.report.counts.frames_lost
    );
    assert_eq!(burst.gaps(), 0);
    assert_eq!(burst.report.counts.frames_lost, 0);
    assert!(burst.time_behind_counter().abs() < 2.0);
    assert!(
        burst.longest_exact_run() >= 15,
        "{}",
        burst.longest_exact_run()
    );
    assert!(burst.report.counts.frames_burst >= 18);

    // A ring of 8: the 8 newest of the missed frames come late, the older
    // ≥ 10 are lost (the counter jumps), and the clock keeps its grid.
    let small = deliver("burst", 8);
    println!(
        "ring of 8: gaps {} | behind {:.2} | burst {} lost {}",
        small.gaps(),
        small.time_behind_counter(),
        small.report.counts.frames_burst,
        small.report.counts.frames_lost
    );
    assert!(small.gaps() >= 10, "{}", small.gaps());
    assert_eq!(small.gaps(), small.report.counts.frames_lost);
    assert!(small.longest_exact_run() >= 7);
    assert!(small.time_behind_counter().abs() < 2.0);

    // Drop: the ≈ 19 missed exposures are lost, none delivered late.
    let drop = deliver("drop", 32);
    println!(
        "drop: gaps {} | behind {:.2} | exact run {}",
        drop.gaps(),
        drop.time_behind_counter(),
        drop.longest_exact_run()
    );
    assert!(drop.gaps() >= 18, "{}", drop.gaps());
    assert_eq!(drop.gaps(), drop.report.counts.frames_lost);
    assert_eq!(drop.report.counts.frames_burst, 0);
    assert!(drop.time_behind_counter().abs() < 2.0);

    // Pause: nothing lost, and the camera's time falls ≈ 20 periods behind
    // its counter (simulated time stopped).
    let pause = deliver("pause", 32);
    println!(
        "pause: gaps {} | behind {:.2}",
        pause.gaps(),
        pause.time_behind_counter()
    );
    assert_eq!(pause.gaps(), 0);
    assert_eq!(pause.report.counts.frames_burst, 0);
    assert!(pause.time_behind_counter() >= 18.0);
}
