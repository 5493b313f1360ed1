//! Filter build time at Keck size: M = 349, n = 10, l = 60 000, τ = 2, the
//! fast lag-covariance formation against the direct D Dᵀ, plus the Cholesky
//! solve, and the closed-loop training for the control law g = 0.5, m = 1
//! (filtering the POL once through the law's denominator, then the lag
//! products of that one sequence, `normal_law`; beside it the formation on
//! the two filtered sequences it replaced, and the direct formation on them).
//! Beside the build, its rates against faer's own matmul in the same run
//! (the limit on this machine): the GEMM-equivalent rate (one M × l × M
//! GEMM per lag, the flops the formation replaces) against matmul on those
//! shapes, and the actual rate (the flops the chosen method spends,
//! `LagMethod::flops`) against matmul on the FFT's spectral shapes; and the
//! filter's relative difference from the one the direct formation gives.
//! Prints one JSON object.
//! The open-loop formations, fast and direct, are timed `--repeat` times
//! (3 unless told) and their medians compared; every run's time is printed.
//! `cargo run --release -p pwfc-rtc --example filter_build_bench [-- --skip-direct] [--repeat R]`
use faer::{Mat, Par};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rtc::lags::LagMethod;
use rtc::predictor::{normal_direct, normal_fast, normal_law, solve, ControlLaw, TrainingParams};
use std::time::Instant;

#[path = "common/mod.rs"]
mod common;
use common::{arg, median};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let skip_direct = args.iter().any(|a| a == "--skip-direct");
    let repeat: usize = arg(&args, "--repeat", 3);
    if repeat == 0 {
        eprintln!("--repeat takes a whole number of runs, 1 or more");
        std::process::exit(2);
    }
    let (m, n, l) = (349, 10, 60_000);
    let p = TrainingParams::open_loop(n, 2.0, 1e-3);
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
    // The VM's speed varies run to run: the open-loop formations are timed
    // `repeat` times each and their medians compared (the spread printed).
    let (fast, fast_runs) = timed(repeat, || normal_fast(x.as_ref(), x.as_ref(), &p, w, par));
    let fast_s = median(&fast_runs);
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
    // The GEMM-per-lag flops (what "effective" rates count), and what the
    // method the formation chose spends.
    let formation_flop = LagMethod::Gemm.flops(m, m, w.count, lags - 1);
    let method = LagMethod::choose(m, m, w.count, lags - 1);
    let method_flop = method.flops(m, m, w.count, lags - 1);
    // The machine's limit on the FFT's own shapes: its spectral GEMMs,
    // M × tiles × M, the whole window in one group (8 per frequency timed:
    // twice the formation's 4, for a longer measurement).
    let (spectral_s, spectral_flop) = match method {
        LagMethod::Gemm => (f64::NAN, f64::NAN),
        LagMethod::Fft { size } => {
            let tiles = rtc::lags::tiles(w.count, lags - 1, size);
            let gemms = 8 * (size / 2 + 1);
            let a = Mat::<f64>::from_fn(m, tiles, |i, j| ((i * 7 + j * 3) % 11) as f64);
            let t = Instant::now();
            for _ in 0..gemms {
                faer::linalg::matmul::matmul(
                    c.as_mut(),
                    faer::Accum::Replace,
                    a.as_ref(),
                    a.transpose(),
                    1.0,
                    par,
                );
                std::hint::black_box(&c);
            }
            let flop = gemms as f64 * 2.0 * (m * m * tiles) as f64;
            (t.elapsed().as_secs_f64(), flop)
        }
    };
    let mut direct_runs = Vec::new();
    let (direct_s, filter_error) = if skip_direct {
        (f64::NAN, f64::NAN)
    } else {
        let (direct, runs) = timed(repeat, || normal_direct(x.as_ref(), x.as_ref(), &p, w));
        let s = median(&runs);
        direct_runs = runs;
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
    // What the service runs: the one sequence w = x/A, its lag products.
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
    // Figures not measured (--skip-direct) are NaN: JSON has null for them.
    let json = format!(
        "{{\"actuators\": {m}, \"history\": {n}, \"training_frames\": {}, \"threads\": {}, \"repeat\": {repeat}, \"fast_formation_s\": {fast_s:.3}, \"fast_formation_runs_s\": {fast_runs:.3?}, \"direct_formation_runs_s\": {direct_runs:.3?}, \"cholesky_solve_s\": {solve_s:.3}, \"total_build_s\": {:.3}, \"direct_formation_s\": {direct_s:.3}, \"speedup\": {:.2}, \"filter_relative_error_vs_direct\": {filter_error:.2e}, \"formation_method\": \"{method:?}\", \"formation_gflops_gemm_equivalent\": {:.1}, \"formation_gflop_actual\": {:.1}, \"formation_gflops_actual\": {:.1}, \"matmul_same_shapes_s\": {matmul_s:.3}, \"matmul_same_shapes_gflops\": {:.1}, \"formation_time_over_matmul_time\": {:.2}, \"matmul_fft_shapes_s\": {spectral_s:.3}, \"matmul_fft_shapes_gflops\": {:.1}, \"formation_actual_gflops_over_matmul_fft_shapes\": {:.2}, \"closed_loop_filtering_s\": {filter_s:.3}, \"closed_loop_formation_s\": {law_formation_s:.3}, \"closed_loop_two_sequence_formation_s\": {two_sequence_s:.3}, \"closed_loop_direct_formation_s\": {law_direct_s:.3}, \"closed_loop_speedup\": {:.2}, \"closed_loop_filter_relative_error_vs_direct\": {law_filter_error:.2e}, \"closed_loop_total_build_s\": {:.3}}}",
        w.count,
        rayon_threads(),
        fast_s + solve_s,
        direct_s / fast_s,
        formation_flop / fast_s / 1e9,
        method_flop / 1e9,
        method_flop / fast_s / 1e9,
        formation_flop / matmul_s / 1e9,
        fast_s / matmul_s,
        spectral_flop / spectral_s / 1e9,
        (method_flop / fast_s) / (spectral_flop / spectral_s),
        law_direct_s / law_formation_s,
        filter_s + law_formation_s + solve_s
    );
    println!("{}", json.replace("NaN", "null"));
}

/// `f` run `repeat` times (at least once): its last result and every run's
/// seconds.
fn timed<T>(repeat: usize, mut f: impl FnMut() -> T) -> (T, Vec<f64>) {
    let mut runs = Vec::new();
    let mut last = None;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        last = Some(f());
        runs.push(t.elapsed().as_secs_f64());
    }
    (last.expect("at least one run"), runs)
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}
