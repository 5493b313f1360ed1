//! `pwfcd hardware`: the simulated camera and DM as their own process, on
//! `PREFIX/wfs/frames` and `PREFIX/dm/commands`, for a daemon with
//! `service.hardware = "external"`.

use crate::{camera, join, StopOnExit};
use config::Config;
use plumbing::iox;
use protocol::services::ServiceNames;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// `pwfcd hardware`: the simulated camera and DM as their own process.
pub fn run_hardware(cfg: &Config) -> anyhow::Result<()> {
    iox::init(&cfg.service, iox::Role::Owner)?;
    let names = ServiceNames::new(&cfg.service.prefix);
    // A crashed camera's publisher would hold the camera service's one slot.
    iox::remove_stale_nodes()?;
    iox::remove_hung_services(&[names.camera_frames(), names.hardware_geometry()])?;
    let mut hw = sim::SimulatedAo::new(cfg);
    tracing::info!(
        prefix = %names.prefix,
        valid_subapertures = hw.valid_subapertures(),
        "simulated camera and DM publishing; SIGINT or SIGTERM stops them"
    );
    let stop = Arc::new(AtomicBool::new(false));
    let serving = {
        let (cfg, names, stop) = (cfg.clone(), names.clone(), stop.clone());
        std::thread::Builder::new()
            .name("pwfc-camera".into())
            .spawn(move || {
                let _stop = StopOnExit(stop.clone());
                let counters = camera::CameraCounters::default();
                camera::serve(
                    &mut hw,
                    &cfg,
                    &names,
                    camera::Commands::Service,
                    &stop,
                    &counters,
                )
            })?
    };
    plumbing::signals::wait_for_stop(&stop)?;
    stop.store(true, Ordering::Relaxed);
    let report = join(serving, "camera")?;
    tracing::info!(
        frames = report.counts.frames,
        mirror = if report.mirror_flat {
            "flat"
        } else {
            "not flat"
        },
        flattened_after_silence = report.counts.mirror_flattened_idle,
        "hardware stopped"
    );
    Ok(())
}
