//! Filter build time at Keck size: M = 349, n = 10, l = 60 000, τ = 2, the
//! fast lag-covariance formation against the direct D Dᵀ, plus the Cholesky
//! solve, and the closed-loop training for the control law g = 0.5, m = 1
//! (filtering the POL once through the law's denominator, then one GEMM per
//! lag of that one sequence, `normal_law`; beside it the formation on the
//! two filtered sequences it replaced, and the direct formation on them). Beside the build: its GFLOP/s against faer's own matmul on the
//! same shapes in the same run (the limit on this machine), and the filter's
//! relative difference from the one the direct formation gives. Prints one
//! JSON object.
//! `cargo run --release -p pwfc-rtc --example filter_build_bench [-- --skip-direct]`
use faer::{Mat, Par};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rtc::predictor::{
    normal_direct, normal_fast, normal_law, solve, ControlLaw, Regularisation, TrainingParams,
};
use std::time::Instant;

fn main() {
    let skip_direct = std::env::args().any(|a| a == "--skip-direct");
    let (m, n, l) = (349, 10, 60_000);
    let p = TrainingParams {
        history: n,
        horizon: 2.0,
        alpha_relative: 1e-3,
        regularisation: Regularisation::Persistence,
        remove_mean: false,
        law: None,
        max_score: 1.0,
        modes: 0,
        block_modes: 0,
    };
    let frames = l + n - 1 + p.lookahead();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(1);
    // A slowly varying random walk, like POL data.
    let mut x = Mat::<f64>::zeros(m, frames);
    for k in 1..frames {
        for r in 0..m {
            let w: f64 = StandardNormal.sample(&mut rng);
            x[(r, k)] = 0.99 * x[(r, k - 1)] + w;
        }
    }
    let w = p.full_window(frames).unwrap();
    let par = Par::rayon(0);
    let t = Instant::now();
    let fast = normal_fast(x.as_ref(), x.as_ref(), &p, w, par);
    let fast_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (f, _) = solve(&fast, &p).unwrap();
    let solve_s = t.elapsed().as_secs_f64();
    std::hint::black_box(&f);
    // The machine's limit on the same shapes: faer's matmul of the
    // formation's products (one M × l × M per lag, 0 … n−1+⌈τ⌉), without
    // the rank-one slides and the copies into D Dᵀ.
    let lags = n + p.lookahead();
    let mut c = Mat::<f64>::zeros(m, m);
    let t = Instant::now();
    for lag in 0..lags {
        faer::linalg::matmul::matmul(
            c.as_mut(),
            faer::Accum::Replace,
            x.subcols(lags - 1, w.count),
            x.subcols(lags - 1 - lag, w.count).transpose(),
            1.0,
            par,
        );
        std::hint::black_box(&c);
    }
    let matmul_s = t.elapsed().as_secs_f64();
    let formation_flop = 2.0 * (lags * m * m) as f64 * w.count as f64;
    let (direct_s, filter_error) = if skip_direct {
        (f64::NAN, f64::NAN)
    } else {
        let t = Instant::now();
        let direct = normal_direct(x.as_ref(), x.as_ref(), &p, w);
        let s = t.elapsed().as_secs_f64();
        // The filter from the f64 direct formation is the truth.
        let (fd, _) = solve(&direct, &p).unwrap();
        let diff = (&f - &fd).norm_l2() / fd.norm_l2();
        (s, diff)
    };
    // Closed-loop training: the same solve on two filtered copies of the POL.
    let law = ControlLaw {
        gain: 0.5,
        leak: 0.99,
        mix: 1.0,
        latency_frames: 2.0,
        tip_tilt: Default::default(),
    };
    let pl = TrainingParams {
        law: Some(law),
        ..p
    };
    let record: Vec<f32> = (0..frames)
        .flat_map(|k| (0..m).map(move |r| (k, r)))
        .map(|(k, r)| x[(r, k)] as f32)
        .collect();
    drop(x);
    // The two filtered copies as two sequences (2n GEMMs), the way the
    // closed-loop training formed them before normal_law, for the ratio.
    let (xt, u) = law.sequences(&record, m, &vec![0.0; m]);
    let wl = pl.full_window(frames).unwrap();
    let t = Instant::now();
    let two = normal_fast(xt.as_ref(), u.as_ref(), &pl, wl, par);
    let two_sequence_s = t.elapsed().as_secs_f64();
    drop(two);
    // What the service runs: the one sequence w = x/A, one GEMM per lag.
    let t = Instant::now();
    let wseq = law.common_sequence(&record, m, &vec![0.0; m]);
    let filter_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let normal = normal_law(wseq.as_ref(), &law, &pl, wl, par);
    let law_formation_s = t.elapsed().as_secs_f64();
    let (law_direct_s, law_filter_error) = if skip_direct {
        (f64::NAN, f64::NAN)
    } else {
        let t = Instant::now();
        let direct = normal_direct(xt.as_ref(), u.as_ref(), &pl, wl);
        let s = t.elapsed().as_secs_f64();
        let (fd, _) = solve(&direct, &pl).unwrap();
        let (fl, _) = solve(&normal, &pl).unwrap();
        (s, (&fl - &fd).norm_l2() / fd.norm_l2())
    };
    println!(
        "{{\"actuators\": {m}, \"history\": {n}, \"training_frames\": {}, \"threads\": {}, \"fast_formation_s\": {fast_s:.3}, \"cholesky_solve_s\": {solve_s:.3}, \"total_build_s\": {:.3}, \"direct_formation_s\": {direct_s:.3}, \"speedup\": {:.2}, \"filter_relative_error_vs_direct\": {filter_error:.2e}, \"formation_gflops\": {:.1}, \"matmul_same_shapes_s\": {matmul_s:.3}, \"matmul_same_shapes_gflops\": {:.1}, \"formation_over_matmul\": {:.2}, \"closed_loop_filtering_s\": {filter_s:.3}, \"closed_loop_formation_s\": {law_formation_s:.3}, \"closed_loop_two_sequence_formation_s\": {two_sequence_s:.3}, \"closed_loop_direct_formation_s\": {law_direct_s:.3}, \"closed_loop_speedup\": {:.2}, \"closed_loop_filter_relative_error_vs_direct\": {law_filter_error:.2e}, \"closed_loop_total_build_s\": {:.3}}}",
        w.count,
        rayon_threads(),
        fast_s + solve_s,
        direct_s / fast_s,
        formation_flop / fast_s / 1e9,
        formation_flop / matmul_s / 1e9,
        fast_s / matmul_s,
        law_direct_s / law_formation_s,
        filter_s + law_formation_s + solve_s
    );
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
