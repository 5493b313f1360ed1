//! The critical path's mat-vec at Keck size (349 × 616, the one matrix
//! K·s): f32 and half-precision storage, hot in cache and after 8 MB of
//! other data went through it (as the between-frames products do), best of
//! five: `cargo run --release -p pwfc-kernels --example matvec_bench`.
use std::time::Instant;

fn best_us(mut f: impl FnMut(), evict: &mut [f32], n: usize) -> (f64, f64) {
    let (mut hot, mut cold) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        hot = hot.min(t.elapsed().as_secs_f64() / n as f64 * 1e6);
        let mut total = 0.0;
        for _ in 0..50 {
            for v in evict.iter_mut() {
                *v += 1.0;
            }
            let t = Instant::now();
            f();
            total += t.elapsed().as_secs_f64();
        }
        cold = cold.min(total / 50.0 * 1e6);
    }
    (hot, cold)
}

fn main() {
    let (rows, cols) = (349, 616);
    let m: Vec<f32> = (0..rows * cols).map(|i| (i as f32 * 0.001).sin()).collect();
    let h: Vec<half::f16> = m.iter().map(|&v| half::f16::from_f32(v)).collect();
    let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.01).cos()).collect();
    let mut y = vec![0.0f32; rows];
    let mut yh = vec![0.0f32; rows];
    kernels::init();
    let mut evict = vec![0.0f32; 2 << 20];
    let (f32_hot, f32_cold) = best_us(
        || {
            kernels::matvec(&m, &x, &mut y);
            std::hint::black_box(&y);
        },
        &mut evict,
        5000,
    );
    let (f16_hot, f16_cold) = best_us(
        || {
            kernels::matvec_f16(&h, &x, &mut yh);
            std::hint::black_box(&yh);
        },
        &mut evict,
        5000,
    );
    let norm = y.iter().map(|v| v * v).sum::<f32>().sqrt();
    let err = y
        .iter()
        .zip(&yh)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f32>()
        .sqrt();
    let gflops = |us: f64| 2.0 * (rows * cols) as f64 / us / 1e3;
    println!(
        "{{\"shape\": [{rows}, {cols}], \"f32_hot_us\": {f32_hot:.2}, \"f32_cold_us\": {f32_cold:.2}, \"f32_hot_gflops\": {:.1}, \"f16_hot_us\": {f16_hot:.2}, \"f16_cold_us\": {f16_cold:.2}, \"f16_relative_error\": {:.2e}}}",
        gflops(f32_hot),
        err / norm
    );
}
