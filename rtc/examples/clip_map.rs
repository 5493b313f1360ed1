//! Which actuators sit at the stroke limit after a sky run (a diagnostic):
//! `cargo run --release -p pwfc-rtc --example clip_map`.
use protocol::hardware::AoHardware;
fn main() {
    let cfg = config::Config::default();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = rtc::Calibration::measure(&mut hw, &cfg).unwrap();
    let slaved = cal.slaved.clone();
    let mut p = rtc::Pipeline::new(cal, rtc::ControlLaw::from_config(&cfg), 10);
    let mut last = protocol::MirrorCommand::flat(protocol::N_ACTUATORS);
    rtc::runner::run_unpaced(&mut hw, &mut p, 3000, |_, _| {}).unwrap();
    last.actuators_nm.clone_from(&hw.on_mirror().actuators_nm);
    let pos = hw.geometry().actuator_positions_m;
    for (a, c) in last.actuators_nm.iter().enumerate() {
        if c.abs() > 2000.0 {
            println!(
                "actuator {a} at ({:.2}, {:.2}) m: {c:.0} nm, slaved {}",
                pos[a].0,
                pos[a].1,
                slaved.contains(&a)
            );
        }
    }
    println!(
        "slaved: {:?}",
        slaved
            .iter()
            .map(|&a| (pos[a].0, pos[a].1))
            .collect::<Vec<_>>()
    );
}
