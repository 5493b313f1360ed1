//! The data types every pwfc process shares: camera frames, DM commands and
//! per-frame telemetry records, plus the hardware interface a camera and a
//! mirror driver implement.
//!
//! This crate does no I/O. The payload and header types are `#[repr(C)]`
//! and [`ZeroCopySend`]: they go into iceoryx2 shared memory unchanged.
//! What scales with the geometry (actuators, slopes) travels as a slice
//! after a fixed header, so one wire serves Keck-II's 349 actuators and
//! HAKA's 2 724 (see [`services`] for the service names and the telemetry
//! types).
//!
//! What it must never do: I/O, allocation inside the wire types, or know of
//! any backend (the simulator, a camera driver): every process links it.

pub mod control;
pub mod hardware;
pub mod link;
pub mod render;
pub mod services;
pub mod spec;
pub mod stat;

use iceoryx2::prelude::ZeroCopySend;

/// FNV-1a, 64 bits: the checksum of filter files and packages and the
/// geometry's fingerprint (integrity against corruption and mix-ups; the
/// link's TLS is what authenticates).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h = Fnv1a64::default();
    h.update(bytes);
    h.0
}

/// [`fnv1a64`] over bytes given piece by piece.
#[derive(Clone, Copy, Debug)]
pub struct Fnv1a64(pub u64);

impl Default for Fnv1a64 {
    fn default() -> Self {
        Fnv1a64(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv1a64 {
    pub fn update(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

/// OCAM2k full frame width in pixels (the simulated camera's).
pub const FRAME_WIDTH: usize = 240;
/// OCAM2k full frame height in pixels (the simulated camera's).
pub const FRAME_HEIGHT: usize = 240;
/// Pixels in one OCAM2k frame.
pub const FRAME_PIXELS: usize = FRAME_WIDTH * FRAME_HEIGHT;
/// Most pixels a camera frame may have (256 × 256, 320 × 204, …): the
/// size of [`CameraFrame::pixels`], whatever the camera's own size.
pub const MAX_FRAME_PIXELS: usize = 256 * 256;
/// Most pixels on either side of a camera frame.
pub const MAX_FRAME_SIDE: usize = 1024;
/// Actuators of the Keck-II Xinetics DM, i² + j² ≤ 112 on its 21×21 grid:
/// the default geometry's. Every command, in process and on the wire
/// (a [`CommandHeader`] and a slice), has the geometry's own count.
pub const N_ACTUATORS: usize = 349;

/// One camera read-out: `width` × `height` unsigned 16-bit pixels (the
/// OCAM2k's 240 × 240, 14 bits used), packed row after row at the start of
/// `pixels` (no padding: row y starts at `y * width`); the rest of the
/// array is unused.
#[repr(C)]
#[derive(Clone, ZeroCopySend)]
#[type_name("pwfc::CameraFrame")]
pub struct CameraFrame {
    /// Monotonically increasing from 0 at start; a gap means a lost frame.
    pub frame_counter: u64,
    /// CLOCK_MONOTONIC nanoseconds when the frame became available.
    pub timestamp_ns: u64,
    /// Pixels across, as the camera announced them.
    pub width: u32,
    /// Rows, as the camera announced them.
    pub height: u32,
    /// Row-major pixels, `pixels[y * width + x]`, in ADU.
    pub pixels: [u16; MAX_FRAME_PIXELS],
}

impl std::fmt::Debug for CameraFrame {
    /// The counters only: 57 600 pixels help nobody in a log.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraFrame")
            .field("frame_counter", &self.frame_counter)
            .field("timestamp_ns", &self.timestamp_ns)
            .finish_non_exhaustive()
    }
}

impl CameraFrame {
    /// A zeroed OCAM2k-sized frame on the heap (the frame is 128 kB: never
    /// put it on a small stack).
    pub fn new_boxed() -> Box<CameraFrame> {
        Self::new_boxed_sized(FRAME_WIDTH, FRAME_HEIGHT)
    }

    /// A zeroed frame of `width` × `height` on the heap (at most
    /// [`MAX_FRAME_PIXELS`]).
    pub fn new_boxed_sized(width: usize, height: usize) -> Box<CameraFrame> {
        assert!(
            width * height <= MAX_FRAME_PIXELS,
            "a {width} × {height} frame"
        );
        // Built in place: a 128 kB array on the stack first would overflow small stacks.
        let mut f: Box<std::mem::MaybeUninit<CameraFrame>> = Box::new_uninit();
        // SAFETY: every field is plain data, for which all zeros is a value.
        let mut f = unsafe {
            std::ptr::write_bytes(f.as_mut_ptr(), 0, 1);
            f.assume_init()
        };
        f.width = width as u32;
        f.height = height as u32;
        f
    }

    /// The frame's own pixels, `width × height` of them.
    pub fn image(&self) -> &[u16] {
        &self.pixels[..(self.width as usize * self.height as usize).min(MAX_FRAME_PIXELS)]
    }

    /// Become a copy of `other` (its header and its own pixels only).
    pub fn copy_from(&mut self, other: &CameraFrame) {
        self.frame_counter = other.frame_counter;
        self.timestamp_ns = other.timestamp_ns;
        self.width = other.width;
        self.height = other.height;
        let n = other.image().len();
        self.pixels[..n].copy_from_slice(&other.pixels[..n]);
    }
}

/// The fixed part of a DM command on the wire: the user header of
/// `PREFIX/dm/commands` and `PREFIX/trs/commands`, whose samples carry the
/// actuators as their `[f32]` payload (nm of wavefront, in command order;
/// as many as the geometry has).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::CommandHeader")]
pub struct CommandHeader {
    /// The camera frame this command was computed from.
    pub frame_counter: u64,
    /// CLOCK_MONOTONIC nanoseconds when the command was published.
    pub timestamp_ns: u64,
    /// Tip/tilt mirror: wavefront gradient in nm of OPD per metre of pupil (x, y).
    /// 1 nm/m is 1 nrad of tilt, 0.206 mas.
    pub tip_tilt_nm_per_m: [f32; 2],
}

/// A command for the high-order DM and the tip/tilt mirror as the pipeline
/// makes it and the hardware takes it: as many actuators as the geometry
/// has (349 on Keck-II today, 2 724 at HAKA's order). On the wire it is a
/// [`CommandHeader`] and the actuators as a slice.
#[derive(Clone, Debug, PartialEq)]
pub struct MirrorCommand {
    /// The camera frame this command was computed from.
    pub frame_counter: u64,
    /// CLOCK_MONOTONIC nanoseconds when the command was published.
    pub timestamp_ns: u64,
    /// Actuator commands in nm of wavefront (OPD), in command order.
    pub actuators_nm: Vec<f32>,
    /// Tip/tilt mirror: wavefront gradient in nm of OPD per metre of pupil (x, y).
    pub tip_tilt_nm_per_m: [f32; 2],
}

impl MirrorCommand {
    /// Both mirrors flat, for frame 0.
    pub fn flat(actuators: usize) -> MirrorCommand {
        MirrorCommand {
            frame_counter: 0,
            timestamp_ns: 0,
            actuators_nm: vec![0.0; actuators],
            tip_tilt_nm_per_m: [0.0; 2],
        }
    }

    /// Become a copy of `other`; allocation-free when the actuator counts agree.
    pub fn assign(&mut self, other: &MirrorCommand) {
        self.frame_counter = other.frame_counter;
        self.timestamp_ns = other.timestamp_ns;
        self.actuators_nm.clone_from(&other.actuators_nm);
        self.tip_tilt_nm_per_m = other.tip_tilt_nm_per_m;
    }

    /// Every actuator and the tip/tilt at zero.
    pub fn is_flat(&self) -> bool {
        self.actuators_nm.iter().all(|&a| a == 0.0) && self.tip_tilt_nm_per_m == [0.0; 2]
    }

    /// Both mirrors flat, keeping the frame counter and timestamp.
    pub fn flatten(&mut self) {
        self.actuators_nm.fill(0.0);
        self.tip_tilt_nm_per_m = [0.0; 2];
    }

    /// The fixed part of the wire form (the actuators go as the slice).
    pub fn header(&self) -> CommandHeader {
        CommandHeader {
            frame_counter: self.frame_counter,
            timestamp_ns: self.timestamp_ns,
            tip_tilt_nm_per_m: self.tip_tilt_nm_per_m,
        }
    }

    /// Take the wire form in place; false, and this command untouched, when
    /// `actuators_nm` does not have this command's count (so it never
    /// reallocates: a command of another geometry is refused, not adopted).
    pub fn assign_wire(&mut self, header: &CommandHeader, actuators_nm: &[f32]) -> bool {
        if actuators_nm.len() != self.actuators_nm.len() {
            return false;
        }
        self.frame_counter = header.frame_counter;
        self.timestamp_ns = header.timestamp_ns;
        self.actuators_nm.copy_from_slice(actuators_nm);
        self.tip_tilt_nm_per_m = header.tip_tilt_nm_per_m;
        true
    }
}

/// What the hard-real-time step measured on one frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::StepMetrics")]
pub struct StepMetrics {
    pub frame_counter: u64,
    /// RMS over the valid actuators of the reconstructed residual r = R·s, nm
    /// (piston and tip/tilt removed): the paper's figure of merit.
    pub residual_rms_nm: f32,
    /// Actuators held at the stroke limit this frame.
    pub clipped_actuators: u32,
    /// Valid subapertures whose thresholded flux was zero (centroid undefined).
    pub dark_subapertures: u32,
    /// Time spent in the step itself, nanoseconds.
    pub compute_ns: u32,
    /// Id of the predictive filter mixed into this frame's command; 0: integrator.
    pub filter_id: u64,
}

/// What only a simulator knows: the true residual wavefront over the pupil.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::TruthMetrics")]
pub struct TruthMetrics {
    /// Piston-removed RMS of the residual OPD over the pupil, nm.
    pub residual_rms_nm: f32,
    /// Piston- and tip/tilt-removed RMS of the residual OPD over the pupil, nm.
    pub residual_rms_no_tt_nm: f32,
    /// Piston-removed RMS of the open-loop (uncorrected) OPD over the pupil, nm.
    pub open_loop_rms_nm: f32,
    /// Piston- and tip/tilt-removed open-loop RMS, nm.
    pub open_loop_rms_no_tt_nm: f32,
    /// Strehl ratio by Maréchal, exp(-(2πσ/λ)²), at λ = 2.19 µm from `residual_rms_nm`.
    pub strehl_k: f32,
}

/// Maréchal's approximation of the Strehl ratio for an RMS wavefront error.
pub fn marechal_strehl(rms_nm: f64, wavelength_nm: f64) -> f64 {
    let phase = 2.0 * std::f64::consts::PI * rms_nm / wavelength_nm;
    (-phase * phase).exp()
}

/// Brγ, the wavelength at which pwfc reports Strehl (NIRC2's filter in the paper).
pub const STREHL_WAVELENGTH_NM: f64 = 2190.0;

/// CLOCK_MONOTONIC in nanoseconds: the time base of every timestamp.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A command goes to the wire (header and slice) and back unchanged, in
    /// place (its buffer reused), at Keck-II's count and HAKA's; one of
    /// another count is refused and leaves the command untouched.
    #[test]
    fn mirror_commands_cross_the_wire_unchanged() {
        for m in [N_ACTUATORS, 2724] {
            let mut c = MirrorCommand::flat(m);
            c.frame_counter = 7;
            c.timestamp_ns = 11;
            c.tip_tilt_nm_per_m = [1.5, -2.5];
            for (a, v) in c.actuators_nm.iter_mut().enumerate() {
                *v = a as f32 * 0.25 - 40.0;
            }
            let header = c.header();
            let mut back = MirrorCommand::flat(m);
            let buffer = back.actuators_nm.as_ptr();
            assert!(back.assign_wire(&header, &c.actuators_nm));
            assert_eq!(back, c);
            assert_eq!(
                back.actuators_nm.as_ptr(),
                buffer,
                "assign_wire reallocated"
            );
            let before = back.clone();
            assert!(!back.assign_wire(&header, &c.actuators_nm[1..]));
            assert_eq!(back, before);
        }
    }
}
