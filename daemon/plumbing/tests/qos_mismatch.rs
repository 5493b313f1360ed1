//! Two processes on a prefix that size a service differently (a camera
//! buffer of 64 against the daemon's 128): the error names the setting both
//! must share, not only iceoryx2's variant.

use plumbing::iox;

#[test]
fn a_service_sized_by_another_setting_names_the_setting() {
    let small = config::Config::embedded(&[
        format!("service.prefix=qos-{}", std::process::id()),
        "service.camera_buffer_frames=64".to_string(),
        "sim.grabber_ring_frames=32".to_string(),
    ])
    .unwrap();
    let mut large = small.clone();
    large.service.camera_buffer_frames = 128;
    iox::init(&small.service, iox::Role::Owner).unwrap();
    let node = iox::node(&format!("qos-test-{}", std::process::id())).unwrap();
    let name = format!("{}/wfs/frames", small.service.prefix);
    let made = iox::pubsub::<u64, ()>(&node, &name, iox::Qos::camera(&small.service)).unwrap();
    let e = iox::pubsub::<u64, ()>(&node, &name, iox::Qos::camera(&large.service))
        .expect_err("a larger buffer than the service's is refused");
    let text = format!("{e:#}");
    assert!(
        text.contains("service.camera_buffer_frames")
            && text.contains("(128, from service.camera_buffer_frames)")
            && text.contains("same service.camera_buffer_frames"),
        "{text}"
    );
    // The same sizes open it.
    iox::pubsub::<u64, ()>(&node, &name, iox::Qos::camera(&small.service)).unwrap();
    drop(made);
}
