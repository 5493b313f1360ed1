//! The predictor's per-frame work in the pipeline at HAKA's order (issue
//! 14), dense against factored ([`rtc::factored`]): a filter trained in K
//! modes, predicted in blocks, its outputs restricted to the controlled
//! modes, as the service builds it; each form does what the pipeline asks
//! of a filter every frame — x_k joins the history (push_history), the next
//! frame's Σ_{j≥1} F_j x (predict_rest) and F₀c̄ (lag0). The two forms'
//! outputs are compared on every timed frame.
//!
//! The modes and the modal filter are random (orthonormal B, a block
//! filter near persistence): the cost and the agreement do not depend on
//! what was learnt.
//!
//! cargo run --release -p pwfc-rtc --example realtime_forms -- [--actuators M]
//!     [--modes K] [--history N] [--block B] [--seen C] [--frames F]
//!     [--json FILE]

use faer::{Mat, Par};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rtc::factored::Factored;
use rtc::filter::Filter;
use rtc::modal::ModalBasis;
use std::time::Instant;

#[path = "common/mod.rs"]
mod common;
use common::{arg, median};

/// Per-frame seconds of the pipeline's three calls, over `frames` frames,
/// and the outputs of the last (rest, F₀c̄).
fn time(f: &mut Filter, frames: &[Vec<f32>], n: usize) -> (Vec<f64>, Vec<Vec<f32>>) {
    let m = f.meta.actuators;
    let mut history: Vec<f32> = frames[..n].iter().rev().flatten().copied().collect();
    f.prime_history(&history);
    let (mut rest, mut head) = (vec![0.0f32; m], vec![0.0f32; m]);
    let mut times = Vec::new();
    let mut outputs = Vec::new();
    for k in n..frames.len() {
        history.copy_within(0..(n - 1) * m, m);
        history[..m].copy_from_slice(&frames[k]);
        let t0 = Instant::now();
        f.push_history(&frames[k]);
        f.predict_rest(&history, &mut rest);
        f.lag0(&frames[k - 1], &mut head);
        times.push(t0.elapsed().as_secs_f64());
        outputs.push(rest.iter().chain(&head).copied().collect());
    }
    (times, outputs)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let m = arg(&args, "--actuators", 2724);
    let k = arg(&args, "--modes", 800);
    let n = arg(&args, "--history", 10);
    let block = arg(&args, "--block", 50);
    let seen = arg(&args, "--seen", 2205);
    let frames = arg(&args, "--frames", 60);
    let json = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1));
    let mut rng = rand::rngs::SmallRng::seed_from_u64(14);
    let mut gaussian = |r: usize, c: usize| -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| StandardNormal.sample(&mut rng))
    };
    let t0 = Instant::now();
    let modes = gaussian(m, k).qr().compute_thin_Q();
    let noise = gaussian(k, n * k);
    let b = block.max(1).min(k);
    let f_y = Mat::from_fn(k, n * k, |r, c| {
        let (j, col) = (c / k, c % k);
        if block > 0 && r / b != col / b {
            return 0.0;
        }
        0.02 * noise[(r, c)] + if j == 0 && r == col { 0.8 } else { 0.0 }
    });
    let basis = ModalBasis {
        modes,
        variance: vec![1.0; k],
        total_variance: k as f64,
    };
    let dense = basis.expand_with_persistence(f_y.as_ref(), Par::rayon(0));
    let mut filter = Filter::persistence(m, n);
    for r in 0..m {
        for c in 0..n * m {
            filter.matrix[r * n * m + c] = dense[(r, c)] as f32;
        }
    }
    drop(dense);
    filter.factored = Some(Factored::new(basis.modes.as_ref(), f_y.as_ref(), block));
    let controlled = gaussian(m, seen);
    filter.restrict_outputs(controlled.as_ref());
    let setup = t0.elapsed().as_secs_f64();
    let pol: Vec<Vec<f32>> = (0..frames + n)
        .map(|_| {
            (0..m)
                .map(|_| 100.0 * gaussian(1, 1)[(0, 0)] as f32)
                .collect()
        })
        .collect();
    let mut factored = filter.clone();
    let multiply_adds = factored.factored.as_ref().map_or(0, |f| f.multiply_adds());
    filter.factored = None;
    let (dense_t, dense_out) = time(&mut filter, &pol, n);
    let (fac_t, fac_out) = time(&mut factored, &pol, n);
    let mut worst = 0.0f32;
    for (a, b) in fac_out.iter().zip(&dense_out) {
        let scale = b.iter().fold(0.0f32, |s, v| s.max(v.abs()));
        let diff = a
            .iter()
            .zip(b)
            .fold(0.0f32, |s, (x, y)| s.max((x - y).abs()));
        worst = worst.max(diff / scale);
    }
    let (d, f) = (median(&dense_t), median(&fac_t));
    let dense_mads = n * m * m;
    println!(
        "M = {m}, K = {k}, n = {n}, blocks of {block}, outputs in {seen} controlled modes; set-up {setup:.1} s"
    );
    println!(
        "per frame (push + rest + F₀c̄, one core, f32, median of {frames}): dense {:.0} µs ({:.1} M multiply-adds), factored {:.0} µs ({:.2} M): {:.1}× less time",
        d * 1e6,
        dense_mads as f64 / 1e6,
        f * 1e6,
        multiply_adds as f64 / 1e6,
        d / f
    );
    println!("largest difference between the two forms' outputs: {worst:.2e} of the largest value");
    if let Some(path) = json {
        let out = serde_json::json!({
            "benchmark": "the predictor's per-frame work in the pipeline, dense against factored",
            "actuators": m, "modes": k, "history": n, "block_modes": block,
            "controlled_modes": seen, "frames": frames,
            "dense_us_median": d * 1e6, "factored_us_median": f * 1e6,
            "speed_up": d / f,
            "dense_multiply_adds": dense_mads, "factored_multiply_adds": multiply_adds,
            "largest_relative_difference": worst,
        });
        std::fs::write(path, serde_json::to_string_pretty(&out).unwrap() + "\n")
            .expect("write the JSON");
    }
}
