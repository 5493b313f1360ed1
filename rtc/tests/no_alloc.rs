//! The hard-real-time step allocates and frees nothing: a counting global
//! allocator watches this thread over 10 000 frames with the predictor on and
//! a filter swap in the middle (the old filter is handed back, not freed),
//! and the between-frames preparation of the next prediction.

use protocol::hardware::AoHardware;
use protocol::{CameraFrame, MirrorCommand};
use pwfc_e2e_tests::alloc_count::{take_events, unwatch, watch, CountingAllocator};
use rtc::filter::Filter;
use rtc::pipeline::GainPrecision;
use rtc::{Calibration, ControlLaw, Pipeline};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn step_allocates_nothing_with_the_predictor_and_a_filter_swap() {
    // The counter itself works: one Box is one allocation and one free.
    watch();
    drop(std::hint::black_box(Box::new(7u64)));
    unwatch();
    assert_eq!(take_events(), 2);
    steps_allocate_nothing(GainPrecision::F32, false);
}

/// The same with K stored in bfloat16 and in binary16: rounding the new K
/// after the swap and the law change allocates nothing either.
#[test]
fn step_allocates_nothing_with_a_reduced_precision_gain() {
    steps_allocate_nothing(GainPrecision::Bf16, false);
    steps_allocate_nothing(GainPrecision::F16, false);
}

/// The same with K prepared off the step's thread, as the service does:
/// asking for it, preparing it and installing it allocate nothing.
#[test]
fn installing_k_prepared_elsewhere_allocates_nothing() {
    steps_allocate_nothing(GainPrecision::Bf16, true);
}

fn steps_allocate_nothing(precision: GainPrecision, elsewhere: bool) {
    let cfg = config::Config::embedded(&["sim.samples_per_subaperture=4".into()]).unwrap();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let p_reconstructor = cal.reconstructor.clone();
    let mut p = Pipeline::new(
        cal,
        ControlLaw {
            mix: 0.4,
            ..ControlLaw::from_config(&cfg)
        },
        10,
    );
    p.set_gain_precision(precision);
    let mut spare = p.spare_gains();
    if elsewhere {
        p.prepare_gains_elsewhere();
    }
    // Both filters carry F₀R, so the steps take the one-matrix path, and the
    // swap and the law change rebuild K, all while watching.
    let attached = |n: usize| {
        let mut f = Filter::persistence(349, n);
        f.attach_reconstructor(&p_reconstructor);
        Box::new(f)
    };
    p.swap_filter(Some(attached(10))).ok().unwrap();
    let mut next = Some(attached(5));
    // F₀R by filter id, for K prepared here.
    let heads = [
        attached(10).head_reconstructor,
        next.as_ref().unwrap().head_reconstructor.clone(),
    ];
    if let Some(request) = p.take_gain_request() {
        spare.prepare(request, &p_reconstructor, Some(&heads[0]), None);
        spare = p.install_gains(spare);
    }
    let mut retired = None;
    // Frames are produced ahead of time so that only the step runs while watching.
    let mut frames: Vec<Box<CameraFrame>> = Vec::new();
    let mut cmd = MirrorCommand::flat(protocol::N_ACTUATORS);
    let (mut total, mut steps) = (0u64, 0u64);
    for block in 0..20 {
        frames.clear();
        for _ in 0..500 {
            let mut f = CameraFrame::new_boxed();
            hw.read_frame(&mut f).unwrap();
            hw.apply_command(&cmd).unwrap();
            frames.push(f);
        }
        watch();
        for f in &frames {
            if block == 10 && retired.is_none() {
                retired = Some(p.swap_filter(next.take()).ok().unwrap());
            }
            if block == 15 && steps % 500 == 0 {
                let law = ControlLaw {
                    gain: 0.3,
                    ..*p.law()
                };
                p.set_law(law).unwrap();
            }
            if let Some(request) = p.take_gain_request() {
                let head = if retired.is_some() {
                    &heads[1]
                } else {
                    &heads[0]
                };
                spare.prepare(request, &p_reconstructor, Some(head), None);
                spare = p.install_gains(spare);
            }
            p.step(f, &mut cmd);
            p.prepare_next();
            steps += 1;
        }
        unwatch();
        total += take_events();
    }
    assert_eq!(steps, 10_000);
    assert!(
        !elsewhere || p.gains_fit(),
        "the last K prepared elsewhere is in"
    );
    assert!(
        p.one_matrix_steps() > 9_900,
        "{} of 10 000 steps took the one matrix",
        p.one_matrix_steps()
    );
    assert!(
        retired.is_some_and(|r| r.is_some()),
        "the swap handed back the old filter"
    );
    assert_eq!(
        total, 0,
        "{precision:?}: {total} allocations or frees in 10 000 steps"
    );
}
