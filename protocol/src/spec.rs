//! The hardware interface as tables made from the code itself: the
//! services a camera and DM driver meet, and the byte layout of every type
//! on them (offsets by `offset_of!`, sizes by `size_of`, type names as
//! iceoryx2 sees them). docs/hardware.md holds [`hardware_markdown`]; a
//! test checks that it does, so the page cannot drift from the code.

use crate::services::{
    FrameInfo, HardwareControl, HardwareGeometry, INTERFACE_VERSION, MAX_ACTUATORS,
    MAX_PIXELS_PER_SUBAPERTURE, MAX_SUBAPERTURES, MIRROR_FLAT, NO_MIRROR_REPORT,
};
use crate::{CameraFrame, CommandHeader, TruthMetrics, MAX_FRAME_PIXELS, MAX_FRAME_SIDE};
use iceoryx2::prelude::ZeroCopySend;
use std::mem::{offset_of, size_of};

/// How long the daemon waits for a frame that echoes a light-source
/// request ([`FrameInfo::control_sequence`]) before it gives up.
pub const HANDSHAKE_TIMEOUT_MS: u64 = 5000;

/// One field of a wire type: name, offset, size, type, meaning and unit.
#[derive(serde::Serialize)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    pub ty: &'static str,
    pub meaning: &'static str,
}

/// A wire type: its name in iceoryx2, its size and alignment, its fields.
#[derive(serde::Serialize)]
pub struct Layout {
    pub rust: &'static str,
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

fn name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: type_name only returns the name the derive gave the type.
    unsafe { <T as ZeroCopySend>::type_name() }
}

macro_rules! field {
    ($t:ty, $f:ident, $ft:ty, $ty:expr, $meaning:expr) => {
        Field {
            name: stringify!($f),
            offset: offset_of!($t, $f),
            size: size_of::<$ft>(),
            ty: $ty,
            meaning: $meaning,
        }
    };
}

/// Every fixed-size type a camera and DM driver read or write.
pub fn layouts() -> Vec<Layout> {
    vec![
        Layout {
            rust: "CameraFrame",
            type_name: name_of::<CameraFrame>(),
            size: size_of::<CameraFrame>(),
            align: std::mem::align_of::<CameraFrame>(),
            fields: vec![
                field!(CameraFrame, frame_counter, u64, "u64", "from 0 at the camera's start, +1 a frame; a gap is a lost frame"),
                field!(CameraFrame, timestamp_ns, u64, "u64", "CLOCK_MONOTONIC ns when the frame became available (the host's clock, not the camera's)"),
                field!(CameraFrame, width, u32, "u32", "pixels across: the announced `frame_width` (a frame of another size is refused)"),
                field!(CameraFrame, height, u32, "u32", "rows: the announced `frame_height`"),
                field!(CameraFrame, pixels, [u16; crate::MAX_FRAME_PIXELS], "[u16; 65536]", "row-major and packed, pixels[y·width + x], ADU; the first width·height are the frame, the rest unused"),
            ],
        },
        Layout {
            rust: "FrameInfo",
            type_name: name_of::<FrameInfo>(),
            size: size_of::<FrameInfo>(),
            align: std::mem::align_of::<FrameInfo>(),
            fields: vec![
                field!(FrameInfo, truth, TruthMetrics, "TruthMetrics", "a simulator's truth (below); zeros from a real camera"),
                field!(FrameInfo, has_truth, u32, "u32", "1 when `truth` holds a simulator's truth, else 0"),
                field!(FrameInfo, light_source, u32, "u32", "the light source of this exposure: 0 dark, 1 flat, 2 science"),
                field!(FrameInfo, control_sequence, u64, "u64", "the `sequence` of the last HardwareControl the hardware applied (the handshake)"),
                field!(FrameInfo, mirror_command_frame, u64, "u64", "frame_counter of the newest DM command on the mirror during this exposure; 2^64−1: not known; 2^64−2: flat mirror"),
            ],
        },
        Layout {
            rust: "TruthMetrics",
            type_name: name_of::<TruthMetrics>(),
            size: size_of::<TruthMetrics>(),
            align: std::mem::align_of::<TruthMetrics>(),
            fields: vec![
                field!(TruthMetrics, residual_rms_nm, f32, "f32", "piston-removed RMS of the true residual OPD over the pupil, nm"),
                field!(TruthMetrics, residual_rms_no_tt_nm, f32, "f32", "the same, tip/tilt removed too, nm"),
                field!(TruthMetrics, open_loop_rms_nm, f32, "f32", "piston-removed RMS of the uncorrected OPD, nm"),
                field!(TruthMetrics, open_loop_rms_no_tt_nm, f32, "f32", "the same, tip/tilt removed too, nm"),
                field!(TruthMetrics, strehl_k, f32, "f32", "Strehl ratio at 2.19 µm by Maréchal"),
            ],
        },
        Layout {
            rust: "CommandHeader",
            type_name: name_of::<CommandHeader>(),
            size: size_of::<CommandHeader>(),
            align: std::mem::align_of::<CommandHeader>(),
            fields: vec![
                field!(CommandHeader, frame_counter, u64, "u64", "the camera frame this command was computed from"),
                field!(CommandHeader, timestamp_ns, u64, "u64", "CLOCK_MONOTONIC ns when it was published"),
                field!(CommandHeader, tip_tilt_nm_per_m, [f32; 2], "[f32; 2]", "tip/tilt mirror (x, y): wavefront gradient, nm of OPD per m of pupil (1 nm/m = 1 nrad = 0.206 mas)"),
            ],
        },
        Layout {
            rust: "HardwareControl",
            type_name: name_of::<HardwareControl>(),
            size: size_of::<HardwareControl>(),
            align: std::mem::align_of::<HardwareControl>(),
            fields: vec![
                field!(HardwareControl, sequence, u64, "u64", "increases with every request"),
                field!(HardwareControl, light_source, u32, "u32", "what to put in front of the WFS: 0 dark, 1 flat, 2 science"),
                field!(HardwareControl, _reserved, u32, "u32", "0"),
            ],
        },
        Layout {
            rust: "HardwareGeometry",
            type_name: name_of::<HardwareGeometry>(),
            size: size_of::<HardwareGeometry>(),
            align: std::mem::align_of::<HardwareGeometry>(),
            fields: vec![
                field!(HardwareGeometry, version, u32, "u32", "the interface version the hardware was built for: 2 (another is refused by name)"),
                field!(HardwareGeometry, flags, u32, "u32", "1: a separate tip/tilt mirror takes `tip_tilt_nm_per_m` (else the DM corrects tip/tilt); 2: lock-step (a frame only after the command for the one before)"),
                field!(HardwareGeometry, frame_width, u32, "u32", "pixels across a frame (1 to the most a side, below)"),
                field!(HardwareGeometry, frame_height, u32, "u32", "rows of a frame; width × height at most the most pixels, below"),
                field!(HardwareGeometry, bits_per_pixel, u32, "u32", "bits the camera delivers, 1 to 16"),
                field!(HardwareGeometry, saturation_adu, u32, "u32", "the value at and above which a pixel is saturated, ADU (1 to 2^bits − 1)"),
                field!(HardwareGeometry, frame_rate_hz, f64, "f64", "frames per second the camera runs at; 0 only with lock-step (no rate of its own)"),
                field!(HardwareGeometry, electrons_per_adu, f32, "f32", "photo-electrons per ADU, EM gain included; 0: not known"),
                field!(HardwareGeometry, _reserved_c, u32, "u32", "0"),
                field!(HardwareGeometry, pixels_per_subaperture, u32, "u32", "pixels on a side of one subaperture (1 to the most, below)"),
                field!(HardwareGeometry, subapertures, u32, "u32", "valid subapertures: the first this many `origins` are used"),
                field!(HardwareGeometry, origins, [[u16; 2]; MAX_SUBAPERTURES], "[[u16; 2]; 3600]", "top-left pixel (x, y) of each valid subaperture, inside the frame, not overlapping"),
                field!(HardwareGeometry, actuators, u32, "u32", "DM actuators: the first this many positions are used; every command has this many values"),
                field!(HardwareGeometry, _reserved_a, u32, "u32", "0"),
                field!(HardwareGeometry, actuator_positions_m, [[f64; 2]; MAX_ACTUATORS], "[[f64; 2]; 3721]", "actuator positions (x, y) on the primary, m, in command order"),
                field!(HardwareGeometry, stroke_nm, f32, "f32", "largest DM command, nm of wavefront (> 0)"),
                field!(HardwareGeometry, tt_stroke_nm_per_m, f32, "f32", "largest tip/tilt command, nm per m (> 0 with a tip/tilt mirror; ignored without)"),
                field!(HardwareGeometry, settle_frames, u32, "u32", "frames between a command and its full effect on a frame (1 to the most, below)"),
                field!(HardwareGeometry, _reserved, u32, "u32", "0"),
            ],
        },
    ]
}

/// The interface in a form a program reads (`pwfcd hardware --describe
/// --json`): the version, every layout, the limits and codes. The Python
/// SDK's test checks its ctypes structures against it.
#[derive(serde::Serialize)]
pub struct Interface {
    pub version: u32,
    pub layouts: Vec<Layout>,
    pub max_frame_pixels: usize,
    pub max_frame_side: usize,
    pub max_subapertures: usize,
    pub max_pixels_per_subaperture: usize,
    pub max_actuators: usize,
    pub max_settle_frames: u32,
    pub no_mirror_report: u64,
    pub mirror_flat: u64,
    pub flag_tip_tilt_mirror: u32,
    pub flag_lock_step: u32,
    pub handshake_timeout_ms: u64,
    pub slice_len_attribute: &'static str,
}

/// The interface as [`Interface`].
pub fn interface() -> Interface {
    Interface {
        version: INTERFACE_VERSION,
        layouts: layouts(),
        max_frame_pixels: MAX_FRAME_PIXELS,
        max_frame_side: MAX_FRAME_SIDE,
        max_subapertures: MAX_SUBAPERTURES,
        max_pixels_per_subaperture: MAX_PIXELS_PER_SUBAPERTURE,
        max_actuators: MAX_ACTUATORS,
        max_settle_frames: HardwareGeometry::MAX_SETTLE_FRAMES,
        no_mirror_report: NO_MIRROR_REPORT,
        mirror_flat: MIRROR_FLAT,
        flag_tip_tilt_mirror: crate::services::FLAG_TIP_TILT_MIRROR,
        flag_lock_step: crate::services::FLAG_LOCK_STEP,
        handshake_timeout_ms: HANDSHAKE_TIMEOUT_MS,
        slice_len_attribute: SLICE_LEN_ATTRIBUTE,
    }
}

/// [`interface`] as pretty JSON.
pub fn interface_json() -> String {
    serde_json::to_string_pretty(&interface()).expect("the interface serialises")
}

/// The attribute of a slice service that gives its slice length, decimal.
pub const SLICE_LEN_ATTRIBUTE: &str = "pwfc.slice_len";

/// One service a camera and DM driver meet.
pub struct ServiceSpec {
    pub tail: &'static str,
    pub direction: &'static str,
    pub payload: String,
    pub header: String,
    pub qos: &'static str,
    pub attributes: &'static str,
    pub event: &'static str,
}

/// The hardware's services under `PREFIX/`.
pub fn services() -> Vec<ServiceSpec> {
    vec![
        ServiceSpec {
            tail: "wfs/frames",
            direction: "hardware → pwfc",
            payload: format!("`{}`", name_of::<CameraFrame>()),
            header: format!("`{}`", name_of::<FrameInfo>()),
            qos: "2 subscribers (the loop and one viewer), buffer `service.camera_buffer_frames` (both sides the same), history 0, safe overflow, 1 publisher, 2 borrowed samples a subscriber, 6 nodes",
            attributes: "none",
            event: "`PREFIX/wfs/frames` (event service of the same name; 4 listeners, 2 notifiers): notify after every frame; without it the loop polls every 20 ms",
        },
        ServiceSpec {
            tail: "dm/commands",
            direction: "pwfc → hardware",
            payload: "`[f32]`: the actuators, nm of wavefront, command order".into(),
            header: format!("`{}`", name_of::<CommandHeader>()),
            qos: "2 subscribers, buffer 16, history 1, safe overflow, 1 publisher, 2 borrowed samples a subscriber, 6 nodes",
            attributes: "`pwfc.slice_len` = the actuator count, decimal (required to open)",
            event: "none",
        },
        ServiceSpec {
            tail: "hardware/control",
            direction: "pwfc → hardware",
            payload: format!("`{}`", name_of::<HardwareControl>()),
            header: "`()`".into(),
            qos: "2 subscribers, buffer 16, history 1, safe overflow, 1 publisher, 2 borrowed samples a subscriber, 6 nodes",
            attributes: "none",
            event: "none",
        },
        ServiceSpec {
            tail: "hardware/geometry",
            direction: "hardware → pwfc",
            payload: format!("`{}`", name_of::<HardwareGeometry>()),
            header: "`()`".into(),
            qos: "2 subscribers, buffer 16, history 1 (a daemon that starts later gets it), safe overflow, 1 publisher, 2 borrowed samples a subscriber, 6 nodes",
            attributes: "none",
            event: "none",
        },
    ]
}

/// docs/hardware.md's generated part: the services, the layouts, the codes.
pub fn hardware_markdown() -> String {
    let mut t = String::from(
        "### Services\n\n| service | direction | payload | user header | QoS | attributes | event |\n|---|---|---|---|---|---|---|\n",
    );
    for s in services() {
        t += &format!(
            "| `PREFIX/{}` | {} | {} | {} | {} | {} | {} |\n",
            s.tail, s.direction, s.payload, s.header, s.qos, s.attributes, s.event
        );
    }
    for l in layouts() {
        t += &format!(
            "\n### `{}` (iceoryx2 type name `{}`, {} bytes, aligned to {})\n\n| field | offset | bytes | type | meaning |\n|---|---|---|---|---|\n",
            l.rust, l.type_name, l.size, l.align
        );
        for f in &l.fields {
            t += &format!(
                "| `{}` | {} | {} | `{}` | {} |\n",
                f.name, f.offset, f.size, f.ty, f.meaning
            );
        }
    }
    t += &format!(
        "\n### Constants\n\n| name | value |\n|---|---|\n| interface version | {INTERFACE_VERSION} |\n| most pixels a side of a frame | {MAX_FRAME_SIDE} |\n| most pixels in a frame | {MAX_FRAME_PIXELS} (256 × 256, 320 × 204, …), u16 |\n| most subapertures | {MAX_SUBAPERTURES} |\n| most pixels per subaperture | {MAX_PIXELS_PER_SUBAPERTURE} |\n| most settle frames | {} |\n| most actuators | {MAX_ACTUATORS} |\n| `mirror_command_frame`: not known | {NO_MIRROR_REPORT} (2^64 − 1) |\n| `mirror_command_frame`: flat mirror | {MIRROR_FLAT} (2^64 − 2) |\n| light sources | 0 dark, 1 flat, 2 science |\n| handshake timeout | {HANDSHAKE_TIMEOUT_MS} ms |\n",
        HardwareGeometry::MAX_SETTLE_FRAMES
    );
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each table lists every byte of its type but alignment padding: its
    /// fields in order, none overlapping, no gap a field could hide in,
    /// ending at the type's end.
    #[test]
    fn every_layout_covers_its_type() {
        for l in layouts() {
            let mut end = 0;
            for f in &l.fields {
                assert!(f.offset >= end, "{}.{} overlaps", l.rust, f.name);
                assert!(
                    f.offset - end < l.align.min(8),
                    "{}: {} bytes before {} are in no field",
                    l.rust,
                    f.offset - end,
                    f.name
                );
                end = f.offset + f.size;
            }
            assert!(
                l.size - end < l.align,
                "{}: the last {} bytes are in no field",
                l.rust,
                l.size - end
            );
        }
    }

    /// docs/hardware.md holds the tables the code makes.
    #[test]
    fn the_hardware_page_holds_the_generated_tables() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/hardware.md");
        let page = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            page.contains(&hardware_markdown()),
            "{} does not hold protocol::spec::hardware_markdown(): regenerate it with `pwfcd hardware --describe`",
            path.display()
        );
    }
}
