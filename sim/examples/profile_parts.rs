//! Time each part of the simulator per frame (sky mode, default config):
//! `cargo run --release -p pwfc-sim --example profile_parts`.
use protocol::hardware::AoHardware;
use std::time::Instant;

fn main() {
    let cfg = config::Config::default();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let mut frame = protocol::CameraFrame::new_boxed();
    let frames = 2000;
    let t = Instant::now();
    for _ in 0..frames {
        hw.read_frame(&mut frame).unwrap();
    }
    let total = t.elapsed().as_secs_f64() / frames as f64 * 1e6;
    let parts: Vec<String> = ["atmosphere", "wavefront", "truth", "shwfs", "camera"]
        .iter()
        .zip(hw.part_ns)
        .map(|(name, ns)| format!("\"{name}_us\": {:.1}", ns as f64 / frames as f64 / 1e3))
        .collect();
    println!("{{{}}}", parts.join(", "));
    let mut atm = sim::atmosphere::Atmosphere::new(&cfg.sim.turbulence, 160, 0.0703125, 1000.0, 1);
    let t = Instant::now();
    for _ in 0..frames {
        atm.advance();
    }
    let advance = t.elapsed().as_secs_f64() / frames as f64 * 1e6;
    let mut out = vec![0.0f32; 160 * 160];
    let t = Instant::now();
    for _ in 0..frames {
        atm.sample(&mut out);
    }
    let sample = t.elapsed().as_secs_f64() / frames as f64 * 1e6;
    let mut cam = sim::camera::Ocam2k::new(&cfg.sim.camera, true, 1000.0, 3, vec![true; 80 * 80]);
    let photons = vec![1.0f32; 80 * 80];
    let t = Instant::now();
    for _ in 0..frames {
        cam.expose(&photons, &mut frame);
    }
    let camera = t.elapsed().as_secs_f64() / frames as f64 * 1e6;
    println!("{{\"read_frame_us\": {total:.1}, \"atmosphere_advance_us\": {advance:.1}, \"atmosphere_sample_us\": {sample:.1}, \"camera_us\": {camera:.1}}}");
}
