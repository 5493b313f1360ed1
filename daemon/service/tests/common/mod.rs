//! The simulated camera on its own thread, serving `PREFIX/wfs/frames` and
//! taking DM commands from a ring, with a subscriber to its frames: the
//! harness of the camera-thread tests (camera_stall.rs, dead_man.rs).

// Each test binary uses the part it needs.
#![allow(dead_code)]
use plumbing::iox;
use protocol::services::{FrameInfo, ServiceNames};
use protocol::{CameraFrame, CommandHeader};
use service::camera;
use service::slab::SlabProducer;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub struct Camera {
    /// Its frames, as a subscriber with room for 1 000.
    pub frames: iox::Sub<CameraFrame, FrameInfo>,
    /// The DM commands it takes (a ring of `command_ring` records).
    pub commands: SlabProducer<CommandHeader>,
    pub actuators: usize,
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<camera::ServeReport>,
    _node: iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
}

impl Camera {
    /// A camera on a prefix of its own (`tag` and the pid) with `settings`
    /// on top of a 1 000-frame camera buffer.
    pub fn start(tag: &str, settings: &[String], command_ring: usize) -> Camera {
        let prefix = format!("{tag}-{}", std::process::id());
        let mut all = vec![
            format!("service.prefix={prefix}"),
            // The test's reader may be held back too: room for all its frames.
            "service.camera_buffer_frames=1000".to_string(),
        ];
        all.extend(settings.iter().cloned());
        let cfg = config::Config::embedded(&all).unwrap();
        iox::init(&cfg.service, iox::Role::Owner).unwrap();
        let names = ServiceNames::new(&prefix);
        let node = iox::node(&format!("{tag}-test")).unwrap();
        let factory = iox::pubsub::<CameraFrame, FrameInfo>(
            &node,
            &names.camera_frames(),
            iox::Qos::camera(&cfg.service),
        )
        .unwrap();
        let frames = iox::subscriber(&factory, 1000, 0).unwrap();
        let actuators = cfg.sim.geometry.valid_actuators().len();
        let (commands, rx) = service::slab::slab::<CommandHeader>(command_ring, actuators);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut hw = sim::SimulatedAo::new(&cfg);
                let counters = camera::CameraCounters::default();
                camera::serve(
                    &mut hw,
                    &cfg,
                    &names,
                    camera::Commands::Ring(rx),
                    &stop,
                    &counters,
                )
                .unwrap()
            })
        };
        Camera {
            frames,
            commands,
            actuators,
            stop,
            thread,
            _node: node,
        }
    }

    /// Stop it; what it reports.
    pub fn stop(self) -> camera::ServeReport {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap()
    }
}
