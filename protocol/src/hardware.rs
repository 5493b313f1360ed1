//! The interface between the pipeline and the AO hardware. The embedded
//! simulator implements it; a real OCAM2k + Xinetics driver would too.

use crate::{CameraFrame, MirrorCommand, TruthMetrics};

/// What is in front of the wavefront sensor. Calibration needs the first two.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LightSource {
    /// Shutter closed: darks and bias.
    Dark,
    /// The calibration source with a flat wavefront: reference slopes and pokes.
    Flat,
    /// The star through the turbulence (or the bench turbulence): observing.
    Science,
}

/// A hardware fault, reported with a sentence an operator can act on.
#[derive(Debug, Clone, PartialEq)]
pub struct HardwareError(pub String);

impl std::fmt::Display for HardwareError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for HardwareError {}

/// What a camera says about itself: the frame, the pixels, the rate; and
/// whether a separate tip/tilt mirror sits beside the DM. pwfc takes these
/// from the hardware (the simulator's from `sim.*`), never assumes them.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraDescription {
    /// Pixels across one frame.
    pub width: usize,
    /// Rows of one frame.
    pub height: usize,
    /// Bits per pixel the camera delivers (1 to 16; pixels are u16).
    pub bits: u32,
    /// The value at and above which a pixel is saturated, ADU.
    pub saturation_adu: u16,
    /// Photo-electrons per ADU (the conversion gain, EM gain included);
    /// 0 when the camera does not know.
    pub electrons_per_adu: f32,
    /// Frames per second the camera runs at; 0 when it does not keep a
    /// rate of its own (lock-step).
    pub frame_rate_hz: f64,
    /// A separate tip/tilt mirror takes `CommandHeader::tip_tilt_nm_per_m`;
    /// without one the DM corrects tip/tilt too.
    pub tip_tilt_mirror: bool,
    /// The hardware exposes a frame only after the command for the one
    /// before (a simulator slower than real time): the loop waits for each
    /// frame, and the deadline and stale-frame rules are off.
    pub lock_step: bool,
}

impl CameraDescription {
    /// Whether `frame` has the announced size: the one rule the loop,
    /// calibration and `pwfcd hardware-check` apply (no allocation unless
    /// it fails).
    pub fn check_frame(&self, frame: &crate::CameraFrame) -> Result<(), String> {
        if (frame.width as usize, frame.height as usize) == (self.width, self.height) {
            return Ok(());
        }
        Err(format!(
            "camera frame {} is {} × {} pixels (CameraFrame.width, height): the camera announced {} × {} (HardwareGeometry.frame_width, frame_height); every frame must have the announced size",
            frame.frame_counter, frame.width, frame.height, self.width, self.height
        ))
    }

    /// The OCAM2k behind the simulator: 240 × 240 at `bits` and the rate.
    pub fn ocam2k(bits: u32, saturation_adu: u16, electrons_per_adu: f32, rate_hz: f64) -> Self {
        CameraDescription {
            width: crate::FRAME_WIDTH,
            height: crate::FRAME_HEIGHT,
            bits,
            saturation_adu,
            electrons_per_adu,
            frame_rate_hz: rate_hz,
            tip_tilt_mirror: true,
            lock_step: false,
        }
    }
}

/// Geometry the pipeline needs to read the camera: the camera itself, where
/// each valid subaperture's pixels are, where the actuators are. The control
/// socket's `geometry` answers with it (the browser view draws its maps on it).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WfsGeometry {
    /// The camera and what it is paired with.
    pub camera: CameraDescription,
    /// Pixels on a side of one subaperture.
    pub pixels_per_subaperture: usize,
    /// Top-left pixel (x, y) in the frame of each valid subaperture.
    pub subaperture_origins: Vec<(usize, usize)>,
    /// Actuator positions (x, y) in metres on the primary, in command order.
    pub actuator_positions_m: Vec<(f64, f64)>,
    /// Largest actuator command the DM accepts, nm of wavefront.
    pub stroke_nm: f32,
    /// Largest tip/tilt command, nm of wavefront per metre.
    pub tt_stroke_nm_per_m: f32,
}

impl WfsGeometry {
    /// A short name of this geometry for comparing two hosts' (a filter
    /// carries the one it was trained for): [`crate::fnv1a64`] of the
    /// subapertures' size and origins and the actuators' positions, in hex.
    pub fn fingerprint(&self) -> String {
        let mut bytes = Vec::with_capacity(
            16 + 16 * self.subaperture_origins.len() + 16 * self.actuator_positions_m.len(),
        );
        bytes.extend((self.pixels_per_subaperture as u64).to_le_bytes());
        for &(x, y) in &self.subaperture_origins {
            bytes.extend((x as u64).to_le_bytes());
            bytes.extend((y as u64).to_le_bytes());
        }
        bytes.extend((self.actuator_positions_m.len() as u64).to_le_bytes());
        for &(x, y) in &self.actuator_positions_m {
            bytes.extend(x.to_bits().to_le_bytes());
            bytes.extend(y.to_bits().to_le_bytes());
        }
        format!("geometry:{:016x}", crate::fnv1a64(&bytes))
    }
}

/// A wavefront-sensor camera, a high-order DM and a tip/tilt mirror.
///
/// The real-time contract: `read_frame` and `apply_command` must not allocate.
pub trait AoHardware {
    /// Where the subapertures and actuators are.
    fn geometry(&self) -> WfsGeometry;
    /// Select what the WFS sees (calibration vs. observing).
    fn set_light_source(&mut self, source: LightSource);
    /// Block until the next frame is exposed and read out; fill `frame`.
    fn read_frame(&mut self, frame: &mut CameraFrame) -> Result<(), HardwareError>;
    /// Send a command; it reaches the mirrors after the loop latency.
    fn apply_command(&mut self, command: &MirrorCommand) -> Result<(), HardwareError>;
    /// Frames between a command and its full effect on a frame (ceil of the latency + 1).
    fn settle_frames(&self) -> usize;
    /// The true residual of the last frame read. Only a simulator knows it.
    fn truth(&self) -> Option<TruthMetrics> {
        None
    }
    /// Which command was on the DM during the last frame read: `Some(Some(j))`
    /// the command computed from frame j, `Some(None)` a flat mirror (none
    /// yet), `None` when the hardware cannot tell (the POL then assumes the
    /// configured latency).
    fn mirror_command_frame(&self) -> Option<Option<u64>> {
        None
    }
    /// How many frames this hardware can expose after frame k before it
    /// needs the command computed from frame k: 0 (the default) for a
    /// strict one-frame-one-command order. A simulator with a loop latency
    /// of L frames uses that command first in exposure k + ⌊L⌋, so it can
    /// render ⌊L⌋ − 1 frames ahead with the same result
    /// (the unpaced runner uses this to overlap the two on two threads).
    fn frames_ahead(&self) -> usize {
        0
    }
    /// The thread reading the camera fell `frames` frame periods behind: a
    /// real camera has overwritten those exposures unread, so its frame
    /// counter jumps by them and the next frame shows the atmosphere of now.
    /// A simulator moves its time on likewise (the default: nothing to do).
    fn skip_frames(&mut self, frames: u64) {
        let _ = frames;
    }
}
