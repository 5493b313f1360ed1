//! The DM's fitting error (`SimulatedAo::fitting_error_nm`): exact for a
//! phase the DM can make, blind to what it cannot (a checkerboard at the
//! phase grid's pitch), and on the simulated turbulence below the classical
//! law σ²_fit = a_F·(d/r0)^(5/3) rad² with a_F ≈ 0.28 (Hudgin 1977; Hardy
//! 1998, §9.2, continuous face-sheet DMs), d the actuator pitch.

use protocol::hardware::AoHardware;
use protocol::CameraFrame;
use rand::{Rng, SeedableRng};
use sim::turbulence::NM_PER_RAD;
use sim::SimulatedAo;

fn sim() -> (config::Config, SimulatedAo) {
    let cfg = config::Config::embedded(&["sim.noise=false".to_string()]).unwrap();
    let hw = SimulatedAo::new(&cfg);
    (cfg, hw)
}

#[test]
fn the_fit_is_exact_for_a_mirror_shape_and_blind_to_a_checkerboard() {
    let (cfg, mut hw) = sim();
    let m = cfg.sim.geometry.valid_actuators().len();
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let command: Vec<f32> = (0..m).map(|_| rng.random_range(-200.0..200.0)).collect();
    let shape = hw.dm_surface(&command);
    let size = hw.pupil_rms_no_tt(&shape);
    let left = hw.fitting_error_of(&shape);
    println!("a mirror shape of {size:.1} nm: {left:.2e} nm left");
    assert!(left < 1e-3 * size, "{left} nm left of {size} nm");
    // A checkerboard of ±30 nm at the phase grid's pitch: no Gaussian
    // influence an actuator pitch wide projects onto it, so all of it stays.
    let n = (shape.len() as f64).sqrt() as usize;
    let board: Vec<f32> = (0..n * n)
        .map(|i| {
            if (i / n + i % n).is_multiple_of(2) {
                30.0
            } else {
                -30.0
            }
        })
        .collect();
    let both: Vec<f32> = shape.iter().zip(&board).map(|(a, b)| a + b).collect();
    let (want, got) = (hw.pupil_rms_no_tt(&board), hw.fitting_error_of(&both));
    println!("mirror shape + checkerboard of {want:.2} nm: {got:.2} nm left");
    assert!(
        (got / want - 1.0).abs() < 0.02,
        "{got} nm left, {want} nm expected"
    );
}

#[test]
fn the_fitting_error_on_the_simulated_sky_is_below_the_pitch_law() {
    let (cfg, mut hw) = sim();
    let (d, r0) = (cfg.sim.geometry.pitch_m, cfg.sim.turbulence.r0_m);
    let mut frame = CameraFrame::new_boxed();
    let (mut sum_sq, mut samples) = (0.0, 0);
    for k in 0..2000 {
        hw.read_frame(&mut frame).unwrap();
        if k % 50 == 0 {
            sum_sq += hw.fitting_error_nm().powi(2);
            samples += 1;
        }
    }
    let rms_rad = (sum_sq / samples as f64).sqrt() / NM_PER_RAD;
    let a_f = rms_rad.powi(2) / (d / r0).powf(5.0 / 3.0);
    println!(
        "fitting error {:.1} nm ({rms_rad:.3} rad at 500 nm): a_F = {a_f:.3}",
        rms_rad * NM_PER_RAD
    );
    // The simulated screens are sampled 6 times an actuator pitch and
    // shifted by interpolation, both of which take power from the smallest
    // scales, so the fitting error falls below the law's; a fit that missed
    // the DM's span would land far above it.
    assert!((0.12..0.34).contains(&a_f), "a_F = {a_f}");
}
