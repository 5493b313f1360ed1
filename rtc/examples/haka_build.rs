//! The EOF filter rebuild at HAKA size (issue 14), in the modal basis
//! (rtc::modal): a 60 × 60 Fried grid of actuators at 0.186 m pitch on the
//! 10.95 m Keck pupil (2 724 inside it: 7.8× today's 349; the paper's "up to
//! 7×" and the issue's 2 400–2 900), n = 10, l = 60 000, τ = 2, on a synthetic POL:
//! the simulator's KAON 303 atmosphere (sim::Atmosphere, frozen flow at
//! 1 kHz) sampled at the actuators, plus 10 nm of white measurement noise.
//! Prints each stage's time, the rebuild's total, the peak memory (VmHWM) and
//! the per-frame cost of the modal filter's three products; `--json FILE`
//! writes the same figures.
//!
//! Then the reduced real-time forms (the modes predicted in blocks, each
//! block from its own history: `--blocks 1,10,50`), each scored against the
//! whole modal filter and persistence on `--held-out` frames after the
//! training window (RMS error of x_{k+2} per actuator), with its per-frame
//! compute.
//!
//! With `--full`, then the full filter in the actuators' space (M × nM,
//! f64, the fast formation and Cholesky solve the service runs at Keck size):
//! its build time, the process's peak memory after it, its own prediction
//! error and per-frame compute (a dense f32 mat-vec), and what each reduced
//! form loses against it on the same held-out frames. At M = 2 724, n = 10
//! it needs ≈ 15 GiB (D Dᵀ and its Cholesky factor, 5.9 GB each).
//!
//! cargo run --release -p pwfc-rtc --example haka_build -- [--modes K]
//!     [--frames L] [--history N] [--grid G] [--blocks B,B] [--held-out H]
//!     [--full] [--full-alpha A] [--json FILE]

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use rtc::modal::{solve_blocks, ModalBasis};
use rtc::predictor::{
    absolute_alpha, normal_fast, solve, solve_regularised, Normal, TrainingParams,
};
use std::time::Instant;

#[path = "common/mod.rs"]
mod common;
use common::arg;

/// Peak resident memory of this process, bytes (VmHWM).
fn peak_rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

/// A filter's predictions ŷ_k = Σ_j F_j s_(k−j) for the `count` frames of
/// `seq` from `first` on, F = [F_0 … F_(n−1)] with square blocks.
fn predict(
    f: &Mat<f64>,
    seq: faer::MatRef<'_, f64>,
    first: usize,
    count: usize,
    history: usize,
    par: Par,
) -> Mat<f64> {
    let rows = f.nrows();
    let mut pred = Mat::<f64>::zeros(rows, count);
    for j in 0..history {
        matmul(
            pred.as_mut(),
            Accum::Add,
            f.as_ref().subcols(j * rows, rows),
            seq.subcols(first - j, count),
            1.0,
            par,
        );
    }
    pred
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let modes: usize = arg(&args, "--modes", 800);
    let frames: usize = arg(&args, "--frames", 60_000);
    let history: usize = arg(&args, "--history", 10);
    let grid: usize = arg(&args, "--grid", 60);
    let held_out: usize = arg(&args, "--held-out", 5_000);
    // The full filter's regularisation, relative as predictor.alpha_relative
    // (the modal forms' 1e-4 unless told).
    let full_alpha: f64 = arg(&args, "--full-alpha", 1e-4);
    assert!(
        full_alpha.is_finite() && full_alpha >= 0.0,
        "--full-alpha takes a relative regularisation, 0 or more"
    );
    let blocks: Vec<usize> = args
        .iter()
        .position(|a| a == "--blocks")
        .and_then(|i| args.get(i + 1))
        .map_or(vec![1, 10, 50], |v| {
            v.split(',')
                .map(|b| b.parse().expect("--blocks takes sizes, e.g. 1,10,50"))
                .collect()
        });
    let json = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1).cloned());

    // The actuators: a grid × grid Fried grid across the pupil's diameter,
    // those within it valid.
    let diameter = 10.95;
    let pitch = diameter / (grid - 1) as f64;
    let centre = (grid - 1) as f64 / 2.0;
    let valid: Vec<usize> = (0..grid * grid)
        .filter(|&i| {
            let (x, y) = ((i % grid) as f64 - centre, (i / grid) as f64 - centre);
            (x * x + y * y).sqrt() * pitch <= diameter / 2.0 + 1e-9
        })
        .collect();
    let m = valid.len();
    let p = TrainingParams::open_loop(history, 2.0, 1e-4);
    let total = frames + p.lead_in().unwrap() + p.lookahead();

    // The POL: the atmosphere at the actuators, plus measurement noise.
    let t0 = Instant::now();
    let cfg = config::Config::default();
    let mut atmosphere = sim::atmosphere::Atmosphere::new(
        &cfg.sim.turbulence,
        grid,
        pitch,
        cfg.r#loop.frame_rate_hz,
        7,
    );
    let mut opd = vec![0.0f32; grid * grid];
    let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(11);
    let normal = rand_distr::Normal::new(0.0, 10.0).unwrap();
    let mut x = Mat::<f64>::zeros(m, total + held_out);
    for k in 0..total + held_out {
        atmosphere.sample(&mut opd);
        for (a, &i) in valid.iter().enumerate() {
            x[(a, k)] = opd[i] as f64 + rand_distr::Distribution::sample(&normal, &mut rng);
        }
        atmosphere.advance();
    }
    // The POL without its mean over the window (piston and any offset).
    for a in 0..m {
        let mean = (0..total).map(|k| x[(a, k)]).sum::<f64>() / total as f64;
        for k in 0..total + held_out {
            x[(a, k)] -= mean;
        }
    }
    let generate_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "POL: {m} actuators ({grid} × {grid} at {pitch:.3} m), {total} frames, made in {generate_s:.1} s"
    );

    // Training on the first `total` frames; the prediction is scored on the
    // `held_out` after them.
    let w = p.full_window(total).unwrap();
    let train = x.as_ref().subcols(0, total);
    let par = Par::rayon(0);
    let clock = Instant::now();
    let basis = ModalBasis::leading(train, modes, par).expect("the modal basis");
    let t_basis = clock.elapsed().as_secs_f64();
    let y_all = basis.project(x.as_ref(), par);
    let t_project = clock.elapsed().as_secs_f64();
    let normal = normal_fast(
        y_all.as_ref().subcols(0, total),
        y_all.as_ref().subcols(0, total),
        &p,
        w,
        par,
    );
    let t_normal = clock.elapsed().as_secs_f64();
    let (whole, alpha) = solve(&normal, &p).expect("the modal solve");
    let rebuild_s = clock.elapsed().as_secs_f64();
    let st = [
        t_basis,
        t_project - t_basis,
        t_normal - t_project,
        rebuild_s - t_normal,
    ];
    let peak = peak_rss();
    let variance = basis.variance_fraction();

    // Reduced real-time forms: the modes predicted in blocks. Each form:
    // (name, its K × nK filter, its block size, multiply-adds, extra solve s).
    let mut forms: Vec<(String, Mat<f64>, usize, usize, f64)> = vec![(
        format!("all {modes} modes together"),
        whole.clone(),
        modes,
        modes * modes * history,
        0.0,
    )];
    for &b in &blocks {
        let t0 = Instant::now();
        let f = solve_blocks(&normal, history, b, alpha, p.regularisation).expect("blocks");
        forms.push((
            format!("blocks of {b} modes"),
            f.dense(),
            b,
            f.multiply_adds(),
            t0.elapsed().as_secs_f64(),
        ));
    }
    drop(normal);

    // Scored on the held-out frames: the RMS error of x̂_{k+2} per actuator,
    // the form predicting the K modes and persistence the rest,
    // x̂ = x_k + B·(ŷ_y − y_k) (no product more than Bᵀx and B·ŷ). Its
    // error outside the modes is persistence's there.
    let first = total;
    let count = held_out - p.lookahead();
    let target = y_all.as_ref().subcols(first + 2, count);
    let rms = |sq: f64| (sq / (count * m) as f64).sqrt();
    let persistence: f64 = (0..count)
        .map(|c| {
            let k = first + c;
            (0..m)
                .map(|a| (x[(a, k + 2)] - x[(a, k)]).powi(2))
                .sum::<f64>()
        })
        .sum();
    let persistence_inside: f64 = (0..count)
        .map(|c| {
            let k = first + c;
            (0..modes)
                .map(|q| (y_all[(q, k + 2)] - y_all[(q, k)]).powi(2))
                .sum::<f64>()
        })
        .sum();
    let outside = persistence - persistence_inside;
    let score = |f: &Mat<f64>| {
        let pred = predict(f, y_all.as_ref(), first, count, history, par);
        let inside: f64 = (0..count)
            .flat_map(|c| (0..modes).map(move |q| (q, c)))
            .map(|(q, c)| (target[(q, c)] - pred[(q, c)]).powi(2))
            .sum();
        (rms(inside + outside), rms(inside))
    };

    // Per frame: y = Bᵀx and ŷ = B·ŷ_y in bf16 (the critical path's
    // storage), the prediction in f32 (dense, or block by block from each
    // block's own history).
    kernels::init();
    let packed = |rows: usize, cols: usize, at: &dyn Fn(usize, usize) -> f64| {
        let mut b = kernels::Bf16Matrix::new(rows, cols);
        b.pack(
            &(0..rows * cols)
                .map(|i| at(i / cols, i % cols) as f32)
                .collect::<Vec<f32>>(),
        );
        b
    };
    let bt = packed(modes, m, &|j, a| basis.modes[(a, j)]);
    let bm = packed(m, modes, &|a, j| basis.modes[(a, j)]);
    let reps = 200;
    let time = |predict: &mut dyn FnMut(&[f32], &mut [f32])| {
        let (xs, mut ys, mut yhat, mut out) = (
            vec![0.1f32; m],
            vec![0.0f32; modes],
            vec![0.0f32; modes],
            vec![0.0f32; m],
        );
        let t0 = Instant::now();
        for _ in 0..reps {
            bt.matvec(std::hint::black_box(&xs), &mut ys);
            predict(&ys, &mut yhat);
            bm.matvec(&yhat, &mut out);
            std::hint::black_box(&out);
        }
        t0.elapsed().as_secs_f64() / reps as f64 * 1e6
    };
    let mut rows = Vec::new();
    for (name, f, b, macs, solve_s) in &forms {
        let (error, inside) = score(f);
        // Each block's (or the whole) filter in f32 with its history
        // contiguous: one mat-vec per block.
        let b = *b;
        let parts: Vec<(usize, usize, Vec<f32>)> = (0..modes)
            .step_by(b)
            .map(|a| {
                let bb = b.min(modes - a);
                let v = (0..bb)
                    .flat_map(|r| (0..history * bb).map(move |c| (r, c)))
                    .map(|(r, c)| f[(a + r, (c / bb) * modes + a + c % bb)] as f32)
                    .collect();
                (a, bb, v)
            })
            .collect();
        let hist = vec![0.1f32; history * modes];
        let us = time(&mut |_ys, yhat| {
            let mut at = 0;
            for (a, bb, v) in &parts {
                kernels::matvec(v, &hist[at..at + history * bb], &mut yhat[*a..a + bb]);
                at += history * bb;
            }
        });
        rows.push((name.clone(), error, inside, *macs, us, *solve_s));
    }
    let (persistence_rms, persistence_inside_rms) = (rms(persistence), rms(persistence_inside));

    // The full filter in the actuators' space, scored on the same frames.
    let full = args.iter().any(|a| a == "--full").then(|| {
        eprintln!("the full filter: {m} × {} in f64 …", history * m);
        let clock = Instant::now();
        let normal = normal_fast(train, train, &p, w, par);
        let formation_s = clock.elapsed().as_secs_f64();
        let alpha = absolute_alpha(
            &normal,
            &TrainingParams {
                alpha_relative: full_alpha,
                ..p
            },
        );
        let Normal { ddt, pdt } = normal;
        let pdt_t = pdt.transpose().to_owned();
        drop(pdt);
        let f = solve_regularised(ddt, pdt_t, alpha, p.regularisation).expect("the full solve");
        let build_s = clock.elapsed().as_secs_f64();
        let peak = peak_rss();
        let pred = predict(&f, x.as_ref(), first, count, history, par);
        let sq: f64 = (0..count)
            .flat_map(|c| (0..m).map(move |a| (a, c)))
            .map(|(a, c)| (x[(a, first + c + 2)] - pred[(a, c)]).powi(2))
            .sum();
        // Per frame: the dense filter as the step streams it, f32 row-major.
        let dense: Vec<f32> = (0..m)
            .flat_map(|r| (0..history * m).map(move |c| (r, c)))
            .map(|(r, c)| f[(r, c)] as f32)
            .collect();
        drop(f);
        let (hist, mut out) = (vec![0.1f32; history * m], vec![0.0f32; m]);
        let reps = 20;
        let t0 = Instant::now();
        for _ in 0..reps {
            kernels::matvec(&dense, std::hint::black_box(&hist), &mut out);
            std::hint::black_box(&out);
        }
        let us = t0.elapsed().as_secs_f64() / reps as f64 * 1e6;
        (formation_s, build_s, peak, rms(sq), us)
    });
    println!("HAKA-size modal EOF rebuild (rtc::modal)");
    println!("  actuators M = {m}, modes K = {modes}, history n = {history}, l = {frames}, scored on {count} held-out frames");
    println!("  the modes hold {variance:.4} of the POL variance");
    println!(
        "  basis {:.1} s, projection {:.1} s, normal equations {:.1} s, solve {:.1} s",
        st[0], st[1], st[2], st[3]
    );
    println!(
        "  rebuild {rebuild_s:.1} s (target < 120 s), peak memory {:.2} GiB (target < 16 GiB)",
        peak as f64 / (1u64 << 30) as f64
    );
    println!(
        "  prediction of x(k+2), RMS per actuator (of it, in the K modes): persistence {persistence_rms:.2} nm ({persistence_inside_rms:.2} nm)"
    );
    if let Some((formation_s, build_s, peak, error, us)) = full {
        println!(
            "  the full filter ({m} × {}, α = {full_alpha:e} relative): formation {formation_s:.1} s, built in {build_s:.1} s, peak memory {:.2} GiB; {error:.2} nm; {us:.0} µs a frame (dense f32, one core)",
            history * m,
            peak as f64 / (1u64 << 30) as f64
        );
    }
    for (name, error, inside, macs, us, solve_s) in &rows {
        let against = full.map_or(String::new(), |f| {
            format!(", {:+.2} nm against the full filter", error - f.3)
        });
        println!(
            "  {name}: {error:.2} nm ({inside:.2} nm{against}); {macs} multiply-adds to predict, {us:.0} µs a frame with Bᵀx and B·ŷ in bf16 (one core); block solve {solve_s:.2} s"
        );
    }
    let forms_json: Vec<String> = rows
        .iter()
        .map(|(name, error, inside, macs, us, solve_s)| {
            let against = full.map_or("null".to_string(), |f| format!("{:.3}", error - f.3));
            format!("{{\"form\":\"{name}\",\"rms_error_nm\":{error:.3},\"loss_vs_full_nm\":{against},\"rms_error_in_modes_nm\":{inside:.3},\"predict_multiply_adds\":{macs},\"us_per_frame\":{us:.1},\"extra_solve_s\":{solve_s:.2}}}")
        })
        .collect();
    let figures = format!(
        "{{\"benchmark\":\"haka_build\",\"actuators\":{m},\"grid\":{grid},\"modes\":{modes},\"history\":{history},\"frames\":{frames},\"held_out\":{count},\"generate_s\":{generate_s:.2},\"rebuild_s\":{rebuild_s:.2},\"basis_s\":{:.2},\"project_s\":{:.2},\"normal_s\":{:.2},\"solve_s\":{:.2},\"peak_memory_bytes\":{peak},\"variance_fraction\":{variance:.6},\"alpha\":{alpha:.6e},\"persistence_rms_nm\":{persistence_rms:.3},\"persistence_in_modes_rms_nm\":{persistence_inside_rms:.3},\"forms\":[{}],\"full\":{},\"rebuild_under_120s\":{},\"memory_under_16gib\":{}}}",
        st[0],
        st[1],
        st[2],
        st[3],
        forms_json.join(","),
        full.map_or("null".to_string(), |(formation_s, build_s, peak, error, us)| format!(
            "{{\"alpha_relative\":{full_alpha:e},\"formation_s\":{formation_s:.2},\"build_s\":{build_s:.2},\"peak_memory_bytes\":{peak},\"rms_error_nm\":{error:.3},\"us_per_frame\":{us:.1}}}"
        )),
        rebuild_s < 120.0,
        peak < 16 << 30
    );
    println!("{figures}");
    if let Some(path) = json {
        std::fs::write(&path, format!("{figures}\n")).expect("write the JSON");
    }
}
