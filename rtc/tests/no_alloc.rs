//! The hard-real-time step allocates and frees nothing: a counting global
//! allocator watches this thread over 10 000 frames with the predictor on and
//! a filter swap in the middle (the old filter is handed back, not freed),
//! and the between-frames preparation of the next prediction.

use protocol::hardware::AoHardware;
use protocol::{CameraFrame, DmCommand};
use rtc::filter::Filter;
use rtc::{Calibration, Gains, Pipeline};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
    static EVENTS: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // try_with: the thread-locals may be gone while a thread shuts down.
    let _ = WATCHING.try_with(|w| {
        if w.get() {
            let _ = EVENTS.try_with(|e| e.set(e.get() + 1));
        }
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

#[test]
fn step_allocates_nothing_with_the_predictor_and_a_filter_swap() {
    // The counter itself works: one Box is one allocation and one free.
    WATCHING.with(|w| w.set(true));
    drop(std::hint::black_box(Box::new(7u64)));
    WATCHING.with(|w| w.set(false));
    assert_eq!(EVENTS.with(|e| e.replace(0)), 2);

    let cfg = config::Config::embedded(&["sim.samples_per_subaperture=4".into()]).unwrap();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let mut p = Pipeline::new(
        cal,
        Gains {
            mix: 0.4,
            ..Gains::from(&cfg)
        },
        cfg.control.latency_frames,
        10,
    );
    p.swap_filter(Some(Box::new(Filter::persistence(349, 10))))
        .ok()
        .unwrap();
    let mut next = Some(Box::new(Filter::persistence(349, 5)));
    let mut retired = None;
    // Frames are produced ahead of time so that only the step runs while watching.
    let mut frames: Vec<Box<CameraFrame>> = Vec::new();
    let mut cmd = DmCommand::default();
    let (mut total, mut steps) = (0u64, 0u64);
    for block in 0..20 {
        frames.clear();
        for _ in 0..500 {
            let mut f = CameraFrame::new_boxed();
            hw.read_frame(&mut f).unwrap();
            hw.apply_command(&cmd).unwrap();
            frames.push(f);
        }
        WATCHING.with(|w| w.set(true));
        for f in &frames {
            if block == 10 && retired.is_none() {
                retired = Some(p.swap_filter(next.take()).ok().unwrap());
            }
            p.step(f, &mut cmd);
            p.prepare_next();
            steps += 1;
        }
        WATCHING.with(|w| w.set(false));
        total += EVENTS.with(|e| e.replace(0));
    }
    assert_eq!(steps, 10_000);
    assert!(
        retired.is_some_and(|r| r.is_some()),
        "the swap handed back the old filter"
    );
    assert_eq!(total, 0, "{total} allocations or frees in 10 000 steps");
}
