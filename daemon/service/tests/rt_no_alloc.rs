//! The hard-real-time thread of the service allocates and frees nothing: a
//! counting global allocator watches that thread (from just before its loop
//! to just after it) over 10 000 frames of the running service, embedded
//! simulator on its own thread, predictor on, the filter worker rebuilding
//! and the pipeline swapping filters in the middle, and an operator on the
//! control socket changing the law and toggling the mode every 500 frames.

use pwfc_e2e_tests::alloc_count::{take_events, unwatch, watch, CountingAllocator};
use pwfc_e2e_tests::SHORT_TRAINING;
use service::rt::RtHooks;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn the_rt_thread_allocates_nothing_over_10000_frames_with_filter_swaps() {
    // The counter itself works: one Box is one allocation and one free.
    watch();
    drop(std::hint::black_box(Box::new(7u64)));
    unwatch();
    assert_eq!(take_events(), 2);

    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("pwfcd.sock");
    // The service tests' short training windows (filters accepted up to 3×
    // the delay's error: the test is about the swaps, not the optics).
    let overrides: Vec<String> = [
        format!("service.prefix=noalloc-{}", std::process::id()),
        "service.camera_buffer_frames=128".into(),
        "predictor.rebuild_interval_s=1.5".into(),
        format!("control.socket={}", socket.display()),
    ]
    .into_iter()
    .chain(SHORT_TRAINING.iter().map(|s| s.to_string()))
    .collect();
    let cfg = config::Config::embedded(&overrides).unwrap();
    // The operator: every 0.5 s (500 frames at 1 kHz) a new gain, a new m, or
    // a mode switch, through the socket as pwfcctl sends them.
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let operator = {
        let (socket, done) = (socket.clone(), done.clone());
        std::thread::spawn(move || {
            use std::io::{BufRead, Write};
            let t0 = std::time::Instant::now();
            let stream = loop {
                if let Ok(s) = std::os::unix::net::UnixStream::connect(&socket) {
                    break s;
                }
                assert!(t0.elapsed().as_secs() < 60, "no control socket");
                std::thread::sleep(std::time::Duration::from_millis(50));
            };
            let mut reader = std::io::BufReader::new(stream.try_clone().unwrap());
            let mut writer = stream;
            let mut applied = 0u32;
            for i in 0u64.. {
                if done.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(500));
                let body = match i % 4 {
                    0 => r#""cmd":"set","key":"loop.gain","value":0.45"#.to_string(),
                    1 => r#""cmd":"mode","mode":"integrator""#.to_string(),
                    2 => r#""cmd":"set","key":"loop.gain","value":0.5"#.to_string(),
                    _ => r#""cmd":"mode","mode":"predictor""#.to_string(),
                };
                if writeln!(writer, "{{\"v\":1,\"id\":{i},{body}}}").is_err() {
                    break;
                }
                let mut reply = String::new();
                if reader.read_line(&mut reply).unwrap_or(0) == 0 {
                    break;
                }
                if reply.contains("\"ok\":true") {
                    applied += 1;
                }
            }
            applied
        })
    };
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
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let changes = operator.join().unwrap();
    println!(
        "{} frames, {} filter swaps, {changes} settings changes and mode switches, {} allocations + frees on the RT thread",
        report.frames, report.filter_swaps, events
    );
    assert!(changes >= 10, "only {changes} changes reached the loop");
    assert_eq!(report.frames, 10_000);
    assert!(
        report.filter_swaps >= 2,
        "only {} filter swaps: the test must swap mid-run",
        report.filter_swaps
    );
    assert_eq!(events, 0, "the hard-real-time thread allocated or freed");
}
