//! Bench mode: integrator g = 0.5 against the pure predictor trained on POL
//! gathered while the integrator ran. `cargo run --release -p pwfc-rtc --example bench_predictor -- [frames_train] [alpha]`
use rtc::filter::{train, PolRecord};
use rtc::predictor::TrainingParams;
use rtc::runner::run_unpaced;
use rtc::{Calibration, ControlLaw, Pipeline};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let l: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(20000);
    let alpha: f64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(1e-4);
    let profile = args.get(3).cloned().unwrap_or("kaon303".into());
    let cfg = config::Config::embedded(&[
        "sim.mode=bench".into(),
        "sim.noise=false".into(),
        format!("sim.turbulence.profile={profile}"),
    ])
    .unwrap();
    let mut hw = sim::SimulatedAo::new(&cfg);
    let cal = Calibration::measure(&mut hw, &cfg).unwrap();
    let mut p = Pipeline::new(cal, ControlLaw::from_config(&cfg), 10);
    let mut rec = PolRecord::new(349, 0, l + 6000);
    let mut integ = Vec::new();
    let t = std::time::Instant::now();
    run_unpaced(&mut hw, &mut p, 500, |_, _| {}).unwrap();
    run_unpaced(&mut hw, &mut p, (l + 5000) as u64, |r, p| {
        rec.push(p.pol_nm());
        integ.push(r.step.residual_rms_nm as f64);
    })
    .unwrap();
    println!(
        "gathered {} frames in {:.1} s",
        rec.frames(),
        t.elapsed().as_secs_f64()
    );
    let params = TrainingParams::open_loop(10, 2.0, alpha);
    let f = train(&rec, &params, 5000, 1).unwrap();
    println!(
        "filter built in {:.2} s, validation {:?}",
        f.meta.build_seconds, f.meta.validation
    );
    p.swap_filter(Some(Box::new(f))).ok();
    p.set_law(ControlLaw {
        gain: 1.0,
        mix: 1.0,
        leak: 1.0,
        ..*p.law()
    })
    .unwrap();
    p.set_mode(protocol::services::ControllerMode::Predictor);
    let mut pred = Vec::new();
    let t = std::time::Instant::now();
    run_unpaced(&mut hw, &mut p, 3000, |r, _| {
        pred.push(r.step.residual_rms_nm as f64)
    })
    .unwrap();
    println!(
        "predictor frames: {:.2} ms each",
        t.elapsed().as_secs_f64() / 3.0
    );
    let med = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let (mi, mp) = (
        med(&mut integ[integ.len() - 3000..].to_vec()),
        med(&mut pred[500..].to_vec()),
    );
    println!(
        "integrator {mi:.2} nm, predictor {mp:.2} nm, ratio {:.2}",
        mi / mp
    );
}
