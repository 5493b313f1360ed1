//! The modal-gain integrator in the pipeline: each frame's command is
//! c_k = leak·c_{k−1} + G·R·s_k (G = B·diag(g)·Bᵀ) computed the slow way in
//! f64, on the one-matrix path and on the two products; and the controlled
//! modes all at one gain are the scalar integrator at that gain.

use config::Config;
use protocol::hardware::AoHardware;
use protocol::{CameraFrame, MirrorCommand};
use rtc::filter::PolRecord;
use rtc::modal_gain::ModalGains;
use rtc::runner::run_unpaced;
use rtc::{Calibration, ControlLaw, Pipeline};
use sim::SimulatedAo;

fn config() -> Config {
    Config::embedded(&[
        "sim.samples_per_subaperture=4".to_string(),
        "sim.noise=false".to_string(),
    ])
    .unwrap()
}

/// Modal gains chosen for the controlled modes on 3000 frames of this
/// loop's POL under the scalar integrator (noise-free: the gains run high).
fn gains(cfg: &Config, cal: &Calibration, law: &ControlLaw) -> ModalGains {
    let mut hw = SimulatedAo::new(cfg);
    let mut p = Pipeline::new(cal.clone(), *law, 10);
    let mut record = PolRecord::new(p.actuators(), 0, 3000);
    run_unpaced(&mut hw, &mut p, 3000, |_, p| record.push(p.pol_nm())).unwrap();
    ModalGains::optimise(
        &record,
        law,
        0.9,
        1000,
        Some(cal.controlled_modes.as_ref()),
        faer::Par::Seq,
    )
    .unwrap()
}

#[test]
fn the_modal_gain_integrator_runs_its_law_on_both_paths() {
    let cfg = config();
    let mut hw0 = SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw0, &cfg).unwrap();
    let law = ControlLaw {
        mix: 0.0,
        ..ControlLaw::from_config(&cfg)
    };
    let mg = gains(&cfg, &cal, &law);
    println!("{}", mg.describe());
    // G is not the scalar law's: the modes' gains differ from its g.
    let apart = mg
        .gains
        .iter()
        .map(|g| (g - law.gain).abs())
        .fold(0.0, f64::max);
    assert!(
        apart > 0.1,
        "the gains are the law's: {:?}",
        &mg.gains[..10]
    );
    assert!(mg.validated(), "{}", mg.describe());
    let g = mg.matrix();
    let k = mg.integrator_reconstructor(&cal.reconstructor);
    let (m, n2) = (349, cal.reference_slopes_px.len());

    // One loop prepares b between frames (the one matrix), the other never
    // does (the two products); each frame's command is checked against
    // leak·c + G·(R·s) in f64 from the slopes that frame measured.
    for one_matrix in [true, false] {
        let mut hw = SimulatedAo::new(&cfg);
        let mut p = Pipeline::new(cal.clone(), law, 10);
        p.set_modal_gains(Some((1, k.clone()))).unwrap();
        assert_eq!(p.modal_gains(), Some(1));
        let mut frame = CameraFrame::new_boxed();
        let mut out = MirrorCommand::flat(m);
        let mut worst = 0.0f64;
        for _ in 0..400 {
            let before: Vec<f64> = p.command_nm().iter().map(|&c| c as f64).collect();
            hw.read_frame(&mut frame).unwrap();
            p.step(&frame, &mut out);
            let s = p.slopes_px();
            let r: Vec<f64> = (0..m)
                .map(|i| {
                    (0..n2)
                        .map(|j| cal.reconstructor[i * n2 + j] as f64 * s[j] as f64)
                        .sum()
                })
                .collect();
            for a in 0..m {
                let gr: f64 = (0..m).map(|b| g[(a, b)] * r[b]).sum();
                let want =
                    (law.leak * before[a] + gr).clamp(-cal.stroke_nm as f64, cal.stroke_nm as f64);
                worst = worst.max((out.actuators_nm[a] as f64 - want).abs());
            }
            hw.apply_command(&out).unwrap();
            if one_matrix {
                p.prepare_next();
            }
        }
        let path = if one_matrix {
            "one matrix"
        } else {
            "two products"
        };
        println!("{path}: largest difference from the slow law {worst:.2e} nm");
        assert!(worst < 0.05, "{path}: commands {worst} nm from the law");
        if one_matrix {
            assert!(p.one_matrix_steps() > 350, "{}", p.one_matrix_steps());
        } else {
            assert_eq!(p.one_matrix_steps(), 0);
        }
    }

    // Every controlled mode at 0.7 (the law's g = 0.5 outside them): the
    // scalar integrator at 0.7, to rounding, since R·s lies in the
    // controlled modes' span.
    let flat = ModalGains {
        gains: vec![0.7; mg.gains.len()],
        ..mg
    };
    let (mut hw_a, mut hw_b) = (SimulatedAo::new(&cfg), SimulatedAo::new(&cfg));
    let mut a = Pipeline::new(cal.clone(), ControlLaw { gain: 0.7, ..law }, 10);
    let mut b = Pipeline::new(cal.clone(), law, 10);
    b.set_modal_gains(Some((2, flat.integrator_reconstructor(&cal.reconstructor))))
        .unwrap();
    let (mut fa, mut fb) = (CameraFrame::new_boxed(), CameraFrame::new_boxed());
    let (mut ca, mut cb) = (MirrorCommand::flat(m), MirrorCommand::flat(m));
    let mut largest = 0.0f32;
    for _ in 0..400 {
        hw_a.read_frame(&mut fa).unwrap();
        hw_b.read_frame(&mut fb).unwrap();
        a.step(&fa, &mut ca);
        b.step(&fb, &mut cb);
        for (x, y) in ca.actuators_nm.iter().zip(&cb.actuators_nm) {
            largest = largest.max((x - y).abs());
        }
        hw_a.apply_command(&ca).unwrap();
        hw_b.apply_command(&cb).unwrap();
        a.prepare_next();
        b.prepare_next();
    }
    println!("modal gains all 0.7: commands within {largest} nm of the scalar 0.7's");
    assert!(largest < 1.0, "{largest} nm");
    // And a K of the wrong shape is refused.
    assert!(b.set_modal_gains(Some((3, vec![0.0; 10]))).is_err());
}
