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
//! cargo run --release -p pwfc-rtc --example haka_build -- [--modes K]
//!     [--frames L] [--history N] [--grid G] [--json FILE]

use faer::{Mat, Par};
use rtc::modal::train_modal;
use rtc::predictor::{Regularisation, TrainingParams};
use std::time::Instant;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .map(|i| {
            args.get(i + 1)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("{name} takes a number"))
        })
        .unwrap_or(default)
}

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

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let modes: usize = arg(&args, "--modes", 800);
    let frames: usize = arg(&args, "--frames", 60_000);
    let history: usize = arg(&args, "--history", 10);
    let grid: usize = arg(&args, "--grid", 60);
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
    let p = TrainingParams {
        history,
        horizon: 2.0,
        alpha_relative: 1e-4,
        regularisation: Regularisation::Persistence,
        remove_mean: false,
        law: None,
        max_score: 1.0,
    };
    let total = frames + p.lead_in().unwrap() + p.lookahead();

    // The POL: the atmosphere at the actuators, plus measurement noise.
    let t0 = Instant::now();
    let cfg = config::Config::default();
    let mut atmosphere = sim::atmosphere::Atmosphere::new(
        &cfg.sim.turbulence,
        grid,
        pitch,
        cfg.control.frame_rate_hz,
        7,
    );
    let mut opd = vec![0.0f32; grid * grid];
    let mut rng = <rand::rngs::SmallRng as rand::SeedableRng>::seed_from_u64(11);
    let normal = rand_distr::Normal::new(0.0, 10.0).unwrap();
    let mut x = Mat::<f64>::zeros(m, total);
    for k in 0..total {
        atmosphere.sample(&mut opd);
        for (a, &i) in valid.iter().enumerate() {
            x[(a, k)] = opd[i] as f64 + rand_distr::Distribution::sample(&normal, &mut rng);
        }
        atmosphere.advance();
    }
    // The POL without its mean over the window (piston and any offset).
    for a in 0..m {
        let mean = (0..total).map(|k| x[(a, k)]).sum::<f64>() / total as f64;
        for k in 0..total {
            x[(a, k)] -= mean;
        }
    }
    let generate_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "POL: {m} actuators ({grid} × {grid} at {pitch:.3} m), {total} frames, made in {generate_s:.1} s"
    );

    let w = p.full_window(total).unwrap();
    let t0 = Instant::now();
    let filter = train_modal(x.as_ref(), &p, w, modes, Par::rayon(0)).expect("the modal build");
    let rebuild_s = t0.elapsed().as_secs_f64();
    let peak = peak_rss();
    let variance = filter.basis.variance_fraction();

    // The real-time form's per-frame products in f32: y = Bᵀx (K × M), the
    // prediction F_y·h_y (K × nK), ŷ = B·ŷ_y (M × K).
    let bt: Vec<f32> = (0..modes)
        .flat_map(|j| (0..m).map(move |a| (j, a)))
        .map(|(j, a)| filter.basis.modes[(a, j)] as f32)
        .collect();
    let b: Vec<f32> = (0..m)
        .flat_map(|a| (0..modes).map(move |j| (a, j)))
        .map(|(a, j)| filter.basis.modes[(a, j)] as f32)
        .collect();
    let fy: Vec<f32> = (0..modes)
        .flat_map(|r| (0..modes * history).map(move |c| (r, c)))
        .map(|(r, c)| filter.f[(r, c)] as f32)
        .collect();
    let (xs, mut ys, hs, mut yhat, mut out) = (
        vec![0.1f32; m],
        vec![0.0f32; modes],
        vec![0.1f32; modes * history],
        vec![0.0f32; modes],
        vec![0.0f32; m],
    );
    kernels::init();
    let reps = 200;
    let t0 = Instant::now();
    for _ in 0..reps {
        kernels::matvec(&bt, std::hint::black_box(&xs), &mut ys);
        kernels::matvec(&fy, std::hint::black_box(&hs), &mut yhat);
        kernels::matvec(&b, std::hint::black_box(&yhat), &mut out);
        std::hint::black_box(&out);
    }
    let per_frame_us = t0.elapsed().as_secs_f64() / reps as f64 * 1e6;

    println!("HAKA-size modal EOF rebuild (2026-12-17 build of rtc::modal)");
    println!("  actuators M = {m}, modes K = {modes}, history n = {history}, l = {frames}");
    println!("  the modes hold {:.4} of the POL variance", variance);
    let st = filter.seconds;
    println!(
        "  basis {:.1} s, projection {:.1} s, normal equations {:.1} s, solve {:.1} s",
        st.basis, st.project, st.normal, st.solve
    );
    println!(
        "  rebuild {rebuild_s:.1} s (target < 120 s), peak memory {:.2} GiB (target < 16 GiB)",
        peak as f64 / (1u64 << 30) as f64
    );
    println!(
        "  real-time form in f32 (Bᵀx, F_y·h, B·ŷ: {:.1} M multiply-adds): {per_frame_us:.0} µs a frame on one core",
        (2 * modes * m + modes * modes * history) as f64 / 1e6
    );
    let figures = format!(
        "{{\"benchmark\":\"haka_build\",\"actuators\":{m},\"grid\":{grid},\"modes\":{modes},\"history\":{history},\"frames\":{frames},\"generate_s\":{generate_s:.2},\"rebuild_s\":{rebuild_s:.2},\"basis_s\":{:.2},\"project_s\":{:.2},\"normal_s\":{:.2},\"solve_s\":{:.2},\"peak_memory_bytes\":{peak},\"variance_fraction\":{variance:.6},\"alpha\":{:.6e},\"realtime_form_us_per_frame\":{per_frame_us:.1},\"rebuild_under_120s\":{},\"memory_under_16gib\":{}}}",
        st.basis,
        st.project,
        st.normal,
        st.solve,
        filter.alpha,
        rebuild_s < 120.0,
        peak < 16 << 30
    );
    println!("{figures}");
    if let Some(path) = json {
        std::fs::write(&path, format!("{figures}\n")).expect("write the JSON");
    }
}
