//! Diagnostic: training and held-out prediction error against α on bench POL.
use protocol::hardware::AoHardware;
use rtc::filter::{train, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::{Calibration, ControlLaw, Pipeline};
fn main() {
    let cfg =
        config::Config::embedded(&["sim.mode=bench".into(), "sim.noise=false".into()]).unwrap();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    let mut rec = PolRecord::new(349, 0, 9000);
    let mut frame = protocol::CameraFrame::new_boxed();
    let mut cmd = protocol::MirrorCommand::flat(protocol::N_ACTUATORS);
    for k in 0..9500 {
        hw.read_frame(&mut frame).unwrap();
        p.step(&frame, &mut cmd);
        hw.apply_command(&cmd).unwrap();
        if k >= 500 {
            rec.push(p.pol_nm());
        }
    }
    for a in [1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0] {
        let params = TrainingParams::open_loop(2, 2.0, a);
        let f = match train(&rec, &params, 1000, 1) {
            Ok(f) => f,
            Err(e) => {
                println!("α {a:e}: {e}");
                continue;
            }
        };
        let tr = f.validate(&rec, 0, 7990, 2.0);
        println!(
            "α {a:e}: train {:.2} nm (delay {:.2}), held out {:.2} (delay {:.2})",
            tr.filter_rms_nm,
            tr.delay_rms_nm,
            f.meta.validation.filter_rms_nm,
            f.meta.validation.delay_rms_nm
        );
    }
}
