//! The step's parts at Keck size (308 subapertures, 616 slopes, M = 349,
//! n = 10, m = 0.4) on frames rendered once: the critical path (frame →
//! command), what follows it, and the mat-vecs alone, best of five blocks:
//! `cargo run --release -p pwfc-rtc --example critical_path [-- --precision f32|f16|bf16] [--gap US]`.
use protocol::hardware::AoHardware;
use protocol::{CameraFrame, MirrorCommand};
use rtc::filter::Filter;
use rtc::{Calibration, ControlLaw, Pipeline};
use std::time::Instant;

fn main() {
    let cfg = config::Config::embedded(&[
        "sim.pupil.shape=circular".into(),
        "sim.pupil.circular_diameter_m=10.95".into(),
        "sim.pupil.circular_obscuration_m=0".into(),
        "predictor.mix=0.4".into(),
    ])
    .unwrap();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let reconstructor = cal.reconstructor.clone();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    let args: Vec<String> = std::env::args().collect();
    // --precision: how K is stored (realtime.gain_precision).
    let precision: config::GainPrecision = args
        .iter()
        .position(|a| a == "--precision")
        .map(|i| match args.get(i + 1).map(String::as_str) {
            Some("f32") => config::GainPrecision::F32,
            Some("f16") => config::GainPrecision::F16,
            Some("bf16") => config::GainPrecision::Bf16,
            _ => panic!("--precision takes f32, f16 or bf16"),
        })
        .unwrap_or_default();
    // --gap US: idle that long after each frame's preparation, as the
    // service does until the next frame arrives (0: back to back).
    let gap_ns = args
        .iter()
        .position(|a| a == "--gap")
        .map(|i| {
            let us: f64 = args
                .get(i + 1)
                .and_then(|v| v.parse().ok())
                .expect("--gap takes microseconds");
            (us * 1e3) as u64
        })
        .unwrap_or(0);
    p.set_gain_precision(precision);
    let mut frames = Vec::new();
    let mut cmd = MirrorCommand::flat(protocol::N_ACTUATORS);
    for _ in 0..256 {
        let mut f = CameraFrame::new_boxed();
        hw.read_frame(&mut f).unwrap();
        p.step(&f, &mut cmd);
        hw.apply_command(&cmd).unwrap();
        frames.push(f);
    }
    let mut filter = Filter::persistence(349, 10);
    filter.meta.id = 1;
    filter.attach_reconstructor(&reconstructor);
    p.swap_filter(Some(Box::new(filter))).ok().unwrap();
    let slopes = p.slopes_px().len();
    let mut frame = CameraFrame::new_boxed();
    let (mut best_cmd, mut best_after, mut best_prep) =
        (f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let mut counter = 1_000_000u64;
    for _ in 0..5 {
        let (mut c, mut a, mut q) = (0u64, 0u64, 0u64);
        let n = 5000;
        for i in 0..n {
            frame
                .pixels
                .copy_from_slice(&frames[i % frames.len()].pixels);
            frame.frame_counter = counter;
            counter += 1;
            let t0 = protocol::monotonic_ns();
            p.command(&frame, &mut cmd);
            let t1 = protocol::monotonic_ns();
            p.complete();
            let t2 = protocol::monotonic_ns();
            p.prepare_next();
            let t3 = protocol::monotonic_ns();
            while protocol::monotonic_ns() < t3 + gap_ns {
                std::hint::spin_loop();
            }
            c += t1 - t0;
            a += t2 - t1;
            q += t3 - t2;
        }
        best_cmd = best_cmd.min(c as f64 / n as f64 / 1e3);
        best_after = best_after.min(a as f64 / n as f64 / 1e3);
        best_prep = best_prep.min(q as f64 / n as f64 / 1e3);
    }
    let k: Vec<f32> = reconstructor.clone();
    let s = vec![0.1f32; slopes];
    let mut y = vec![0.0f32; 349];
    let t = Instant::now();
    for _ in 0..5000 {
        kernels::matvec(&k, &s, &mut y);
        std::hint::black_box(&y);
    }
    let hot = t.elapsed().as_secs_f64() / 5000.0 * 1e6;
    let h: Vec<half::f16> = k.iter().map(|&v| half::f16::from_f32(v)).collect();
    let t = Instant::now();
    for _ in 0..5000 {
        kernels::matvec_f16(&h, &s, &mut y);
        std::hint::black_box(&y);
    }
    let hot_f16 = t.elapsed().as_secs_f64() / 5000.0 * 1e6;
    let mut b = kernels::Bf16Matrix::new(349, slopes);
    // Repacking K (a filter swap or a law change, on the real-time thread).
    let t = Instant::now();
    for _ in 0..100 {
        b.pack(&k);
        std::hint::black_box(&b);
    }
    let pack = t.elapsed().as_secs_f64() / 100.0 * 1e6;
    let t = Instant::now();
    for _ in 0..5000 {
        b.matvec(&s, &mut y);
        std::hint::black_box(&y);
    }
    let hot_bf16 = t.elapsed().as_secs_f64() / 5000.0 * 1e6;
    // Each reduced K's error on the loop's own slopes: ‖K̃s − Ks‖ / ‖Ks‖
    // over the 256 frames.
    let (mut e16, mut eb16, mut norm) = (0.0f64, 0.0f64, 0.0f64);
    let (mut y16, mut yb) = (vec![0.0f32; 349], vec![0.0f32; 349]);
    for f in &frames {
        p.step(f, &mut cmd);
        let s = p.slopes_px();
        kernels::matvec(&k, s, &mut y);
        kernels::matvec_f16(&h, s, &mut y16);
        b.matvec(s, &mut yb);
        for i in 0..349 {
            norm += (y[i] as f64).powi(2);
            e16 += ((y16[i] - y[i]) as f64).powi(2);
            eb16 += ((yb[i] - y[i]) as f64).powi(2);
        }
    }
    let (err_f16, err_bf16) = ((e16 / norm).sqrt(), (eb16 / norm).sqrt());
    let t = Instant::now();
    let mut sl = vec![0.0f32; slopes];
    for i in 0..5000 {
        p.calibration()
            .centroider
            .centroids(&frames[i % 256], &mut sl);
        std::hint::black_box(&sl);
    }
    let centroids = t.elapsed().as_secs_f64() / 5000.0 * 1e6;
    let t = Instant::now();
    for _ in 0..5000 {
        p.calibration().centroider.centroids(&frames[0], &mut sl);
        std::hint::black_box(&sl);
    }
    let centroids_hot = t.elapsed().as_secs_f64() / 5000.0 * 1e6;
    println!(
        "{{\"gain_precision\": \"{precision:?}\", \"gap_us\": {}, \"slopes\": {slopes}, \"command_us\": {best_cmd:.1}, \"after_command_us\": {best_after:.1}, \"prepare_next_us\": {best_prep:.1}, \"matvec_349x{slopes}_hot_us\": {hot:.1}, \"matvec_f16_hot_us\": {hot_f16:.1}, \"matvec_bf16_hot_us\": {hot_bf16:.1}, \"bf16_pack_us\": {pack:.1}, \"ks_relative_error_f16\": {err_f16:.2e}, \"ks_relative_error_bf16\": {err_bf16:.2e}, \"centroids_us\": {centroids:.1}, \"centroids_hot_us\": {centroids_hot:.1}, \"one_matrix_steps\": {}}}",
        gap_ns / 1000,
        p.one_matrix_steps()
    );
}
