//! Time each part of the simulator per frame (sky mode, default config),
//! best of five runs of 1000 frames (this VM is noisy):
//! `cargo run --release -p pwfc-sim --example profile_parts`.
use protocol::hardware::AoHardware;
use std::time::Instant;

fn main() {
    let cfg = config::Config::default();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let mut frame = protocol::CameraFrame::new_boxed();
    let frames = 1000;
    let names = ["atmosphere", "wavefront", "truth", "shwfs", "camera"];
    let mut best = [f64::INFINITY; 6];
    for _ in 0..5 {
        let before = hw.part_ns;
        let t = Instant::now();
        for _ in 0..frames {
            hw.read_frame(&mut frame).unwrap();
        }
        best[5] = best[5].min(t.elapsed().as_secs_f64() / frames as f64 * 1e6);
        for k in 0..5 {
            let us = (hw.part_ns[k] - before[k]) as f64 / frames as f64 / 1e3;
            best[k] = best[k].min(us);
        }
    }
    let parts: Vec<String> = names
        .iter()
        .zip(best)
        .map(|(name, us)| format!("\"{name}_us\": {us:.1}"))
        .collect();
    println!(
        "{{\"read_frame_us\": {:.1}, {}}}",
        best[5],
        parts.join(", ")
    );
}
