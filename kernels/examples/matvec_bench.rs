//! Keck-size reconstructor mat-vec (349 × 488, f32): `cargo run --release -p pwfc-kernels --example matvec_bench`.
use std::time::Instant;
fn main() {
    let (rows, cols) = (349, 488);
    let m: Vec<f32> = (0..rows * cols).map(|i| (i as f32 * 0.001).sin()).collect();
    let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.01).cos()).collect();
    let mut y = vec![0.0f32; rows];
    kernels::init();
    let n = 20000;
    let t = Instant::now();
    for _ in 0..n {
        kernels::matvec(&m, &x, &mut y);
        std::hint::black_box(&y);
    }
    let us = t.elapsed().as_secs_f64() / n as f64 * 1e6;
    println!(
        "{{\"matvec_349x488_us\": {us:.2}, \"gflops\": {:.2}}}",
        2.0 * (rows * cols) as f64 / us / 1e3
    );
}
