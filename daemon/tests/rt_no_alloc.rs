//! The hard-real-time thread of the service allocates and frees nothing: a
//! counting global allocator watches that thread (from just before its loop
//! to just after it) over 10 000 frames of the running service, embedded
//! simulator on its own thread, predictor on, the filter worker rebuilding
//! and the pipeline swapping filters in the middle.

use pwfc_e2e_tests::alloc_count::{take_events, unwatch, watch, CountingAllocator};
use pwfcd::service::{self, rt::RtHooks};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn the_rt_thread_allocates_nothing_over_10000_frames_with_filter_swaps() {
    // The counter itself works: one Box is one allocation and one free.
    watch();
    drop(std::hint::black_box(Box::new(7u64)));
    unwatch();
    assert_eq!(take_events(), 2);

    let overrides: Vec<String> = [
        format!("service.prefix=noalloc-{}", std::process::id()),
        "sim.samples_per_subaperture=4".into(),
        "service.camera_buffer_frames=128".into(),
        "predictor.training_frames=3000".into(),
        "predictor.validation_frames=1000".into(),
        "predictor.history=2".into(),
        "predictor.alpha_relative=0.1".into(),
        // Short windows do not beat the delay on this atmosphere; the test is
        // about the swap, so accept them (see tests/tests/service.rs).
        "predictor.max_validation_score=3".into(),
        "predictor.mix=0.3".into(),
        "predictor.rebuild_interval_s=1.5".into(),
    ]
    .into();
    let cfg = config::Config::embedded(&overrides).unwrap();
    let report = service::run(
        &cfg,
        service::Options {
            max_frames: Some(10_000),
            rt_hooks: Some(RtHooks {
                start: watch,
                end: unwatch,
            }),
        },
    )
    .unwrap();
    let events = take_events();
    println!(
        "{} frames, {} filter swaps, {} allocations + frees on the RT thread",
        report.frames, report.filter_swaps, events
    );
    assert_eq!(report.frames, 10_000);
    assert!(
        report.filter_swaps >= 2,
        "only {} filter swaps: the test must swap mid-run",
        report.filter_swaps
    );
    assert_eq!(events, 0, "the hard-real-time thread allocated or freed");
}
