//! `pwfcd hardware-check`: the hardware interface's rules checked against a
//! running camera and DM process of someone else's, one by one, each a pass
//! or a failure with what to fix (docs/hardware.md is the specification).
//! It plays the daemon's part without calibrating: it reads the geometry,
//! subscribes to the frames as the loop does (with the configured
//! `service.camera_buffer_frames`), listens for the frame event, asks for a
//! light source and waits for the echo, and answers every frame with a flat
//! command (which keeps lock-step hardware going).

use crate::camera::HANDSHAKE_TIMEOUT;
use config::Config;
use iceoryx2::prelude::*;
use plumbing::iox::{self, Qos};
use protocol::services::{
    light_source_code, FrameInfo, HardwareControl, HardwareGeometry, ServiceNames,
};
use protocol::{monotonic_ns, CameraFrame, MirrorCommand};
use std::time::{Duration, Instant};

/// One rule's outcome.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Finding {
    pub rule: &'static str,
    pub pass: bool,
    /// What was seen.
    pub detail: String,
    /// What to change (empty on a pass).
    pub fix: String,
}

fn pass(rule: &'static str, detail: String) -> Finding {
    Finding {
        rule,
        pass: true,
        detail,
        fix: String::new(),
    }
}

fn fail(rule: &'static str, detail: String, fix: &str) -> Finding {
    Finding {
        rule,
        pass: false,
        detail,
        fix: fix.to_string(),
    }
}

/// Check the hardware on `cfg`'s prefix for `seconds` of frames.
pub fn check(cfg: &Config, seconds: f64) -> anyhow::Result<Vec<Finding>> {
    iox::init(&cfg.service, iox::Role::Reader)?;
    let names = ServiceNames::new(&cfg.service.prefix);
    let node = iox::node(&format!("pwfcd-hardware-check:{}", names.prefix))?;
    let mut out = Vec::new();

    // 1. The announcement: there, of this interface's layout, valid.
    let deadline = Instant::now() + Duration::from_secs(10);
    let factory = loop {
        match iox::open_existing::<HardwareGeometry, ()>(&node, &names.hardware_geometry()) {
            Ok(Some(f)) => break f,
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Ok(None) => {
                out.push(fail(
                    "geometry announced",
                    format!("no service {} within 10 s", names.hardware_geometry()),
                    "start the hardware first, on the same service.prefix and service.iceoryx2_root, and publish a HardwareGeometry on PREFIX/hardware/geometry (history 1)",
                ));
                return Ok(out);
            }
            Err(e) => {
                out.push(fail(
                    "geometry layout",
                    format!("{e:#}"),
                    "build the hardware's HardwareGeometry with the layout of docs/hardware.md (pwfcd hardware --describe --json)",
                ));
                return Ok(out);
            }
        }
    };
    let sub = iox::subscriber(&factory, 1, 1)?;
    let announced = loop {
        if let Some(s) = sub
            .receive()
            .map_err(|e| anyhow::anyhow!("geometry: {e:?}"))?
        {
            break *s.payload();
        }
        if Instant::now() > deadline {
            out.push(fail(
                "geometry announced",
                "the service exists but no HardwareGeometry came within 10 s".into(),
                "send the HardwareGeometry at start (history 1 keeps it for a daemon that comes later)",
            ));
            return Ok(out);
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let geometry = match announced.to_geometry() {
        Ok(g) => {
            let c = g.camera;
            out.push(pass(
                "geometry valid",
                format!(
                    "version {}, {} × {} frame, {} bits, saturation {} ADU, {} Hz{}{}, {} subapertures of {} px, {} actuators, settle {} frames",
                    announced.version,
                    c.width,
                    c.height,
                    c.bits,
                    c.saturation_adu,
                    c.frame_rate_hz,
                    if c.lock_step { ", lock-step" } else { "" },
                    if c.tip_tilt_mirror { ", tip/tilt mirror" } else { ", no tip/tilt mirror" },
                    g.subaperture_origins.len(),
                    g.pixels_per_subaperture,
                    g.actuator_positions_m.len(),
                    announced.settle_frames
                ),
            ));
            g
        }
        Err(e) => {
            out.push(fail(
                "geometry valid",
                e,
                "correct the field the message names (docs/hardware.md, HardwareGeometry)",
            ));
            return Ok(out);
        }
    };

    // 2. The frames service, opened as the loop opens it.
    let frames_f = match iox::pubsub::<CameraFrame, FrameInfo>(
        &node,
        &names.camera_frames(),
        Qos::camera(&cfg.service),
    ) {
        Ok(f) => {
            out.push(pass(
                "frame service",
                format!(
                    "{} opens with service.camera_buffer_frames = {}",
                    names.camera_frames(),
                    cfg.service.camera_buffer_frames
                ),
            ));
            f
        }
        Err(e) => {
            out.push(fail(
                "frame service",
                format!("{e:#}"),
                "make PREFIX/wfs/frames with pwfc's layout and QoS: the subscriber buffer service.camera_buffer_frames (the same on both sides), 2 subscribers, history 0, 1 publisher (docs/hardware.md, Services)",
            ));
            return Ok(out);
        }
    };
    let frames = iox::subscriber(&frames_f, cfg.service.camera_buffer_frames as usize, 0)?;
    let listener = iox::event(&node, &names.camera_frames())?
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot listen for camera frames: {e:?}"))?;
    let actuators = geometry.actuator_positions_m.len();
    let dm_f = iox::dm_commands(&node, &names, actuators);
    let dm = match &dm_f {
        Ok(f) => Some(iox::slice_publisher(f, actuators)?),
        Err(e) => {
            out.push(fail(
                "command service",
                format!("{e:#}"),
                "make PREFIX/dm/commands for slices of the announced actuator count (attribute pwfc.slice_len), or leave it to pwfc",
            ));
            None
        }
    };
    let control_f =
        iox::pubsub::<HardwareControl, ()>(&node, &names.hardware_control(), Qos::control())?;
    let control = iox::publisher(&control_f)?;

    // 3. Frames, the event, the clock, the counter, the handshake, the rate.
    let mut flat = MirrorCommand::flat(actuators);
    let (mut received, mut events, mut wrong_size) = (0u64, 0u64, 0u64);
    let (mut worst_clock_ns, mut gaps, mut repeats) = (0i128, 0u64, 0u64);
    let mut last_counter: Option<u64> = None;
    let mut first_at: Option<(Instant, u64)> = None;
    let mut last_at = (Instant::now(), 0u64);
    let mut request_sent: Option<(u64, Instant)> = None;
    let mut echoed: Option<Duration> = None;
    let mut last_echo = 0u64;
    let mut echo_failed = false;
    let sequence = 1_000_000 + u64::from(std::process::id());
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(seconds);
    while Instant::now() < end {
        let _ = listener.timed_wait(|_| events += 1, Duration::from_millis(5));
        while let Some(s) = frames
            .receive()
            .map_err(|e| anyhow::anyhow!("camera frames: {e:?}"))?
        {
            let now_ns = monotonic_ns();
            let f = s.payload();
            let info = *s.user_header();
            received += 1;
            if geometry.camera.check_frame(f).is_err() {
                wrong_size += 1;
            }
            let off = now_ns as i128 - f.timestamp_ns as i128;
            if off.abs() > worst_clock_ns.abs() {
                worst_clock_ns = off;
            }
            match last_counter {
                Some(p) if f.frame_counter == p => repeats += 1,
                Some(p) if f.frame_counter > p + 1 => gaps += f.frame_counter - p - 1,
                _ => {}
            }
            last_counter = Some(f.frame_counter);
            first_at.get_or_insert((Instant::now(), f.frame_counter));
            last_at = (Instant::now(), f.frame_counter);
            last_echo = info.control_sequence;
            if let Some((seq, at)) = request_sent {
                if echoed.is_none() && info.control_sequence >= seq {
                    echoed = Some(at.elapsed());
                }
            }
            // Every frame answered, as the loop does (lock-step hardware waits for it).
            if let Some(dm) = &dm {
                flat.frame_counter = f.frame_counter;
                flat.timestamp_ns = monotonic_ns();
                let _ = iox::send_slice(dm, flat.header(), &flat.actuators_nm);
            }
        }
        // The handshake, once a few frames came.
        if request_sent.is_none() && received >= 3 {
            control
                .send_copy(HardwareControl {
                    sequence,
                    light_source: light_source_code(protocol::hardware::LightSource::Dark),
                    _reserved: 0,
                })
                .map_err(|e| anyhow::anyhow!("cannot send the light-source request: {e:?}"))?;
            request_sent = Some((sequence, Instant::now()));
        }
        if let Some((_, at)) = request_sent {
            if echoed.is_none() && at.elapsed() > HANDSHAKE_TIMEOUT {
                echo_failed = true;
            }
        }
    }
    // The handshake may still be waited for past `seconds`, up to its timeout.
    while request_sent.is_some() && echoed.is_none() && !echo_failed {
        while let Some(s) = frames.receive().ok().flatten() {
            let info = *s.user_header();
            last_echo = info.control_sequence;
            if let Some(dm) = &dm {
                flat.frame_counter = s.payload().frame_counter;
                let _ = iox::send_slice(dm, flat.header(), &flat.actuators_nm);
            }
            if info.control_sequence >= sequence {
                echoed = request_sent.map(|(_, at)| at.elapsed());
            }
        }
        if request_sent.is_some_and(|(_, at)| at.elapsed() > HANDSHAKE_TIMEOUT) {
            echo_failed = true;
        }
        std::thread::sleep(Duration::from_millis(1));
    }

    if received == 0 {
        out.push(fail(
            "frames arrive",
            format!("no frame on {} in {seconds:.0} s", names.camera_frames()),
            "publish CameraFrame samples (with a FrameInfo user header) on PREFIX/wfs/frames; lock-step hardware publishes its first frame without waiting for a command",
        ));
        return Ok(out);
    }
    out.push(pass(
        "frames arrive",
        format!("{received} frames in {seconds:.0} s"),
    ));
    out.push(if wrong_size == 0 {
        pass(
            "frame size",
            format!(
                "every frame {} × {}",
                geometry.camera.width, geometry.camera.height
            ),
        )
    } else {
        fail(
            "frame size",
            format!(
                "{wrong_size} of {received} frames not the announced {} × {}",
                geometry.camera.width, geometry.camera.height
            ),
            "set CameraFrame.width and height to the announced frame_width and frame_height, pixels packed row after row",
        )
    });
    out.push(if events * 2 >= received {
        pass("frame event", format!("{events} notifications for {received} frames"))
    } else {
        fail(
            "frame event",
            format!("{events} notifications for {received} frames"),
            "notify the event service PREFIX/wfs/frames after every frame (without it the loop wakes every 20 ms to look)",
        )
    });
    out.push(if worst_clock_ns.abs() < 1_000_000_000 && worst_clock_ns > -5_000_000 {
        pass(
            "clock",
            format!(
                "timestamps within {:.1} ms of CLOCK_MONOTONIC",
                worst_clock_ns.abs() as f64 / 1e6
            ),
        )
    } else {
        fail(
            "clock",
            format!(
                "a frame's timestamp_ns was {:.3} s {} this host's CLOCK_MONOTONIC",
                worst_clock_ns.abs() as f64 / 1e9,
                if worst_clock_ns < 0 { "ahead of" } else { "behind" }
            ),
            "stamp CameraFrame.timestamp_ns with clock_gettime(CLOCK_MONOTONIC) in ns when the frame reaches the host (not the wall clock, not the camera's own clock)",
        )
    });
    out.push(if gaps == 0 && repeats == 0 {
        pass("frame counter", "frame_counter up by one a frame".into())
    } else {
        fail(
            "frame counter",
            format!("{gaps} frames missing and {repeats} repeated"),
            "count frames from 0 up by one each; publish each frame once (missing frames are lost to the loop)",
        )
    });
    out.push(match (echoed, echo_failed) {
        (Some(t), _) => pass(
            "light-source handshake",
            format!("request {sequence} echoed in {:.0} ms", t.as_secs_f64() * 1e3),
        ),
        _ => fail(
            "light-source handshake",
            format!(
                "request {sequence} not echoed within {:.0} s: FrameInfo.control_sequence stayed at {last_echo}",
                HANDSHAKE_TIMEOUT.as_secs_f64()
            ),
            "after applying a HardwareControl sample, copy its `sequence` into FrameInfo.control_sequence of every frame from then on",
        ),
    });
    if let (Some(_), Ok(f)) = (&dm, &dm_f) {
        let listening = f.dynamic_config().number_of_subscribers();
        out.push(if listening >= 1 {
            pass(
                "commands taken",
                format!("{listening} subscriber(s) on {}", names.dm_commands()),
            )
        } else {
            fail(
                "commands taken",
                format!("nothing subscribes to {}", names.dm_commands()),
                "subscribe to PREFIX/dm/commands (CommandHeader and a [f32] slice of the actuators) and apply every command",
            )
        });
    }
    if let Some((t0, k0)) = first_at {
        let dt = last_at.0.duration_since(t0).as_secs_f64();
        let rate = if dt > 0.0 {
            (last_at.1 - k0) as f64 / dt
        } else {
            0.0
        };
        let c = geometry.camera;
        out.push(if c.lock_step {
            pass("rate", format!("{rate:.1} Hz in lock-step"))
        } else if (rate - c.frame_rate_hz).abs() <= 0.1 * c.frame_rate_hz {
            pass(
                "rate",
                format!("{rate:.1} Hz against {} announced", c.frame_rate_hz),
            )
        } else {
            fail(
                "rate",
                format!("{rate:.1} Hz measured against {} Hz announced", c.frame_rate_hz),
                "announce the rate the camera runs at (HardwareGeometry.frame_rate_hz), or the lock-step flag for hardware that waits for each command",
            )
        });
    }
    Ok(out)
}

/// The findings as a table for a person.
pub fn render(findings: &[Finding]) -> String {
    let mut t = String::new();
    for f in findings {
        t += &format!(
            "{}  {:<24} {}\n",
            if f.pass { "pass" } else { "FAIL" },
            f.rule,
            f.detail
        );
        if !f.pass {
            t += &format!("      {:<24} fix: {}\n", "", f.fix);
        }
    }
    let failed = findings.iter().filter(|f| !f.pass).count();
    t += &if failed == 0 {
        format!("all {} rules hold\n", findings.len())
    } else {
        format!("{failed} of {} rules broken\n", findings.len())
    };
    t
}

/// The findings as JSON.
pub fn render_json(findings: &[Finding]) -> String {
    serde_json::to_string_pretty(findings).expect("findings serialise")
}
