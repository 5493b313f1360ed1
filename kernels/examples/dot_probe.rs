fn main() {
    let n = 14400;
    let a: Vec<f32> = (0..n).map(|i| (i as f32).sin()).collect();
    let b: Vec<f32> = (0..n).map(|i| (i as f32).cos()).collect();
    for _ in 0..5 {
        let t = std::time::Instant::now();
        let mut s = 0.0;
        for _ in 0..10000 {
            s += kernels::dot(std::hint::black_box(&a), &b);
        }
        let us = t.elapsed().as_secs_f64() / 10000.0 * 1e6;
        println!(
            "dot 14400: {us:.2} us ({:.1} GFLOP/s) {s}",
            2.0 * n as f64 / us / 1e3
        );
    }
}
