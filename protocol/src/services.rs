//! The iceoryx2 services of one pwfc system and the payloads they carry.
//!
//! Every service name starts with a configurable prefix (`service.prefix`,
//! default `pwfc`), so that several systems can share a machine:
//!
//! | service                    | pattern        | payload, user header            | who publishes          |
//! |----------------------------|----------------|---------------------------------|------------------------|
//! | `PREFIX/wfs/frames`        | publish-subscribe + event | [`crate::CameraFrame`], [`FrameInfo`] | the camera (simulated or real) |
//! | `PREFIX/dm/commands`       | publish-subscribe | `[f32]` actuators (nm), [`crate::CommandHeader`] | pwfcd, to an external DM |
//! | `PREFIX/hardware/control`  | publish-subscribe | [`HardwareControl`]           | pwfcd, to an external camera |
//! | `PREFIX/hardware/geometry` | publish-subscribe | [`HardwareGeometry`]          | an external camera and DM |
//! | `PREFIX/trs/pol`           | publish-subscribe | `[f32]` POL at each actuator (nm), [`TelemetryHeader`] | the TRS |
//! | `PREFIX/trs/residual`      | publish-subscribe | `[f32]` residual at each actuator (nm), [`TelemetryHeader`] | the TRS |
//! | `PREFIX/trs/slopes`        | publish-subscribe | `[f32]` slopes (px: x of every valid subaperture, then y), [`TelemetryHeader`] | the TRS |
//! | `PREFIX/trs/commands`      | publish-subscribe | `[f32]` actuators (nm), [`crate::CommandHeader`] (as applied; for a frame observed without a command, the one in force) | the TRS |
//! | `PREFIX/trs/metrics`       | publish-subscribe | [`FrameMetrics`]              | the TRS                |
//!
//! The slices have the geometry's length (349 actuators and 616 slopes on
//! Keck-II today, 2 724 and 4 300 at HAKA's order) in every sample of a
//! run, announced as the service attribute `pwfc.slice_len`. Each sample
//! carries the frame counter of the camera frame it came from, so a
//! subscriber detects a lost sample as a gap.

use crate::hardware::{CameraDescription, WfsGeometry};
use crate::{StepMetrics, TruthMetrics};
use iceoryx2::prelude::ZeroCopySend;

/// The default service prefix.
pub const DEFAULT_PREFIX: &str = "pwfc";

/// Which controller produced a frame's command (in telemetry), or which one
/// an operator asks for (the control socket: integrator or predictor).
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerMode {
    /// The leaky integrator alone (m = 0 or no filter).
    Integrator = 0,
    /// The predictor mixed in with m > 0.
    Predictor = 1,
    /// The loop is open: the mirrors are held flat, nothing is integrated.
    Open = 2,
}

impl ControllerMode {
    pub fn from_u32(v: u32) -> Option<ControllerMode> {
        match v {
            0 => Some(ControllerMode::Integrator),
            1 => Some(ControllerMode::Predictor),
            2 => Some(ControllerMode::Open),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ControllerMode::Integrator => "integrator",
            ControllerMode::Predictor => "predictor",
            ControllerMode::Open => "open loop",
        }
    }
}

/// The user header of every TRS sample but the commands' (and the first
/// field of [`FrameMetrics`]).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::TelemetryHeader")]
pub struct TelemetryHeader {
    /// The camera frame this sample belongs to.
    pub frame_counter: u64,
    /// CLOCK_MONOTONIC ns when the camera published that frame.
    pub timestamp_ns: u64,
    /// Id of the filter mixed into the command; 0 with the integrator.
    pub filter_id: u64,
    /// [`ControllerMode`] as u32.
    pub mode: u32,
    /// The mixing factor m in force for this frame.
    pub mix: f32,
}

/// Everything measured about one frame, for status, recording and tests.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::FrameMetrics")]
pub struct FrameMetrics {
    pub header: TelemetryHeader,
    pub step: StepMetrics,
    /// From a simulated camera; zeros from real hardware (`has_truth` = 0).
    pub truth: TruthMetrics,
    pub has_truth: u32,
    /// 1 if the command was published later than one frame period after the
    /// camera published the frame.
    pub deadline_missed: u32,
    /// Zero: the four bytes the u64 below is aligned after, named so that
    /// every byte of a sample is a field (the link copies samples as bytes).
    pub reserved_a: u32,
    /// CLOCK_MONOTONIC ns when the pipeline had the frame in hand.
    pub frame_available_ns: u64,
    /// CLOCK_MONOTONIC ns when the command was published; 0 for a frame a
    /// newer one overtook while it waited (the loop behind the camera): it
    /// was observed (slopes, POL, telemetry) and sent no command, and
    /// `deadline_missed` is 1.
    pub command_published_ns: u64,
    /// Camera frames lost before this one (gap in the frame counter).
    pub frames_lost_before: u64,
    /// CPU time the RT thread spent from frame in hand to command published,
    /// ns (CLOCK_THREAD_CPUTIME_ID: without preemption or hypervisor steal);
    /// 0 unless `realtime.measure_cpu_time` is on.
    pub compute_cpu_ns: u64,
    /// Advances with every change made through the control socket (a
    /// setting, the mode, the loop opened or closed, a filter loaded): a
    /// recording shows when the settings changed; the log says what.
    pub settings_generation: u64,
    /// The integrator's gain and leak for this frame (loop.gain, loop.leak; the
    /// predictor may run at its own g, and m is in the header).
    pub loop_gain: f32,
    pub loop_leak: f32,
    /// The WFS measurement noise in the residual, nm RMS over the
    /// actuators, as the TRS estimated it over the last whole second from
    /// the POL's white part (`protocol::stat::WhiteNoise`); NaN before the
    /// first second.
    pub wfs_noise_nm: f32,
    pub reserved: u32,
}

impl FrameMetrics {
    /// Frame available → command published, ns: the compute latency.
    pub fn compute_latency_ns(&self) -> u64 {
        self.command_published_ns
            .saturating_sub(self.frame_available_ns)
    }

    /// Camera published → pipeline has the frame, ns: transport and wake-up delay.
    pub fn wake_delay_ns(&self) -> u64 {
        self.frame_available_ns
            .saturating_sub(self.header.timestamp_ns)
    }
}

/// What a camera says about a frame besides its pixels (the user header of
/// `PREFIX/wfs/frames`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::FrameInfo")]
pub struct FrameInfo {
    /// A simulator's truth for this frame; real cameras leave `has_truth` 0.
    pub truth: TruthMetrics,
    pub has_truth: u32,
    /// [`crate::hardware::LightSource`] as u32 ([`light_source_code`]).
    pub light_source: u32,
    /// Sequence number of the last [`HardwareControl`] the camera obeyed.
    pub control_sequence: u64,
    /// Frame counter of the newest DM command that was on the mirror during
    /// this exposure, [`NO_MIRROR_REPORT`] when the hardware cannot tell. A
    /// command that reached the DM late shows here as an older frame, and the
    /// POL then uses it instead of the one the latency implies.
    pub mirror_command_frame: u64,
}

/// [`FrameInfo::mirror_command_frame`] when the hardware does not report it.
pub const NO_MIRROR_REPORT: u64 = u64::MAX;
/// [`FrameInfo::mirror_command_frame`] for a flat mirror (no command yet).
pub const MIRROR_FLAT: u64 = u64::MAX - 1;

/// [`crate::hardware::AoHardware::mirror_command_frame`] on the wire.
pub fn encode_mirror_report(report: Option<Option<u64>>) -> u64 {
    match report {
        None => NO_MIRROR_REPORT,
        Some(None) => MIRROR_FLAT,
        Some(Some(j)) => j.min(MIRROR_FLAT - 1),
    }
}

/// The inverse of [`encode_mirror_report`].
pub fn decode_mirror_report(code: u64) -> Option<Option<u64>> {
    match code {
        NO_MIRROR_REPORT => None,
        MIRROR_FLAT => Some(None),
        j => Some(Some(j)),
    }
}

/// A request to an external camera: what to put in front of the WFS.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("pwfc::HardwareControl")]
pub struct HardwareControl {
    /// Increases with every request.
    pub sequence: u64,
    pub light_source: u32,
    pub _reserved: u32,
}

/// The wire code of a light source.
pub fn light_source_code(s: crate::hardware::LightSource) -> u32 {
    use crate::hardware::LightSource::*;
    match s {
        Dark => 0,
        Flat => 1,
        Science => 2,
    }
}

/// The light source of a wire code.
pub fn light_source_from_code(c: u32) -> Option<crate::hardware::LightSource> {
    use crate::hardware::LightSource::*;
    match c {
        0 => Some(Dark),
        1 => Some(Flat),
        2 => Some(Science),
        _ => None,
    }
}

/// What the samples of a TRS service carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Payload {
    /// A [`TelemetryHeader`] and a `[f32]` slice of the service's [`Width`].
    Values,
    /// A [`crate::CommandHeader`] and a `[f32]` slice of the actuators.
    Command,
    /// One [`FrameMetrics`] (fixed size, no slice).
    Metrics,
}

/// What sets the length of a service's slice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Width {
    /// The DM's actuators (349 on Keck-II, 2 724 at HAKA's order).
    Actuators,
    /// Two slopes of every valid subaperture (x of each, then y).
    Slopes,
    /// A fixed-size sample.
    Fixed,
}

/// The quality of service a service is created with (the settings behind
/// each are `service.*` in the config; the plumbing maps them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QosClass {
    /// `PREFIX/trs/*`: service.max_subscribers, subscriber_buffer_frames,
    /// history_frames.
    Telemetry,
    /// `PREFIX/wfs/frames`: the pipeline and one viewer, no history.
    Camera,
    /// DM commands and hardware control: one consumer, a short buffer.
    Control,
}

/// The widths of the slices the services carry: the geometry's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Widths {
    pub actuators: usize,
    pub slopes: usize,
}

impl Widths {
    /// The slice length of `w` (0 for a fixed-size sample).
    pub fn of(self, w: Width) -> usize {
        match w {
            Width::Actuators => self.actuators,
            Width::Slopes => self.slopes,
            Width::Fixed => 0,
        }
    }
}

/// The Telemetry Recording Server's services, the one list of them: the
/// TRS publishes each, the recorder subscribes to any, the shared-memory
/// footprint adds them up and docs/telemetry.md tabulates them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trs {
    Pol,
    Residual,
    Slopes,
    Commands,
    Metrics,
}

impl Trs {
    /// Every TRS service, in the order the TRS publishes a frame's samples.
    pub const ALL: [Trs; 5] = [
        Trs::Pol,
        Trs::Residual,
        Trs::Slopes,
        Trs::Commands,
        Trs::Metrics,
    ];

    /// The short name (`pwfcd record --service pol`, the file `pol.fits`).
    pub fn key(self) -> &'static str {
        match self {
            Trs::Pol => "pol",
            Trs::Residual => "residual",
            Trs::Slopes => "slopes",
            Trs::Commands => "commands",
            Trs::Metrics => "metrics",
        }
    }

    /// The service's name after the prefix.
    pub fn tail(self) -> &'static str {
        match self {
            Trs::Pol => "trs/pol",
            Trs::Residual => "trs/residual",
            Trs::Slopes => "trs/slopes",
            Trs::Commands => "trs/commands",
            Trs::Metrics => "trs/metrics",
        }
    }

    /// The service of a short name.
    pub fn from_key(key: &str) -> Option<Trs> {
        Trs::ALL.into_iter().find(|t| t.key() == key)
    }

    pub fn payload(self) -> Payload {
        match self {
            Trs::Pol | Trs::Residual | Trs::Slopes => Payload::Values,
            Trs::Commands => Payload::Command,
            Trs::Metrics => Payload::Metrics,
        }
    }

    pub fn width(self) -> Width {
        match self {
            Trs::Pol | Trs::Residual | Trs::Commands => Width::Actuators,
            Trs::Slopes => Width::Slopes,
            Trs::Metrics => Width::Fixed,
        }
    }

    pub fn qos(self) -> QosClass {
        QosClass::Telemetry
    }

    /// What one sample holds, in words (for the docs and `--help`).
    pub fn carries(self) -> &'static str {
        match self {
            Trs::Pol => "the pseudo-open-loop wavefront at each actuator, nm",
            Trs::Residual => "the reconstructed residual at each actuator, nm",
            Trs::Slopes => "the slopes, px: x of every valid subaperture, then y",
            Trs::Commands => "the DM command as applied (for a frame observed without a command, the one in force), nm, and tip/tilt",
            Trs::Metrics => "everything measured about the frame: residual RMS, latencies, deadline, lost frames, the simulator's truth",
        }
    }

    /// Bytes of one sample for slices of `w`: the header, then the slice,
    /// each at its alignment.
    pub fn sample_bytes(self, w: Widths) -> usize {
        let slice = |header: usize, len: usize| {
            header.next_multiple_of(std::mem::align_of::<f32>()) + len * std::mem::size_of::<f32>()
        };
        match self.payload() {
            Payload::Values => slice(std::mem::size_of::<TelemetryHeader>(), w.of(self.width())),
            Payload::Command => slice(
                std::mem::size_of::<crate::CommandHeader>(),
                w.of(self.width()),
            ),
            Payload::Metrics => std::mem::size_of::<FrameMetrics>(),
        }
    }
}

/// The TRS services as a Markdown table (docs/telemetry.md holds it; a test
/// checks that it does): service, payload, width and quality of service,
/// from [`Trs::ALL`].
pub fn trs_table_markdown() -> String {
    let mut t = String::from(
        "| `--service` | iceoryx2 service | user header | payload | slice length | QoS | one sample |\n|---|---|---|---|---|---|---|\n",
    );
    for s in Trs::ALL {
        let (header, payload) = match s.payload() {
            Payload::Values => (
                format!(
                    "`TelemetryHeader` ({} B)",
                    std::mem::size_of::<TelemetryHeader>()
                ),
                "`[f32]`".to_string(),
            ),
            Payload::Command => (
                format!(
                    "`CommandHeader` ({} B)",
                    std::mem::size_of::<crate::CommandHeader>()
                ),
                "`[f32]`".to_string(),
            ),
            Payload::Metrics => (
                "none".to_string(),
                format!("`FrameMetrics` ({} B)", std::mem::size_of::<FrameMetrics>()),
            ),
        };
        let width = match s.width() {
            Width::Actuators => "the actuators (`pwfc.slice_len`)",
            Width::Slopes => "2 × the valid subapertures (`pwfc.slice_len`)",
            Width::Fixed => "fixed size",
        };
        let qos = match s.qos() {
            QosClass::Telemetry => {
                "telemetry: `service.max_subscribers`, `subscriber_buffer_frames`, `history_frames`"
            }
            QosClass::Camera => "camera",
            QosClass::Control => "control",
        };
        t += &format!(
            "| `{}` | `PREFIX/{}` | {header} | {payload} | {width} | {qos} | {} |\n",
            s.key(),
            s.tail(),
            s.carries()
        );
    }
    t
}

/// Most lenslets across a SHWFS pwfc drives: 4 pixels each on the
/// 240-pixel OCAM2k frame (the limit of `sim.geometry.subapertures`).
pub const MAX_LENSLETS_ACROSS: usize = 60;

/// Most pixels on a side of one subaperture a camera can announce.
pub const MAX_PIXELS_PER_SUBAPERTURE: usize = 32;

/// Most valid subapertures a camera can announce: the full grid.
pub const MAX_SUBAPERTURES: usize = MAX_LENSLETS_ACROSS * MAX_LENSLETS_ACROSS;

/// Most actuators a DM can announce: the Fried grid over those, one more across.
pub const MAX_ACTUATORS: usize = (MAX_LENSLETS_ACROSS + 1) * (MAX_LENSLETS_ACROSS + 1);

/// The version of the hardware interface (the types on `PREFIX/wfs/frames`,
/// `PREFIX/dm/commands`, `PREFIX/hardware/*`): [`HardwareGeometry::version`]
/// carries it, and a peer of another version is refused by name. Version 1
/// had a fixed 240 × 240 frame and no camera description.
pub const INTERFACE_VERSION: u32 = 2;

/// [`HardwareGeometry::flags`]: a separate tip/tilt mirror takes the
/// commands' `tip_tilt_nm_per_m` (without it the DM corrects tip/tilt).
pub const FLAG_TIP_TILT_MIRROR: u32 = 1;
/// [`HardwareGeometry::flags`]: lock-step hardware (a frame only after the
/// command for the one before): no deadlines, no stale frames.
pub const FLAG_LOCK_STEP: u32 = 2;

/// What a camera and DM driver announce about themselves on
/// `PREFIX/hardware/geometry` (history 1: a daemon that starts later gets
/// it). Sized for the largest geometry (75 KiB). `pwfcd hardware` sends it
/// at start and again every 0.5 s (a daemon that joins later, or after a
/// restart of the service, gets it either way); the daemon reads the first.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("pwfc::HardwareGeometry")]
pub struct HardwareGeometry {
    /// [`INTERFACE_VERSION`] of the hardware's build.
    pub version: u32,
    /// [`FLAG_TIP_TILT_MIRROR`] | [`FLAG_LOCK_STEP`].
    pub flags: u32,
    pub frame_width: u32,
    pub frame_height: u32,
    pub bits_per_pixel: u32,
    pub saturation_adu: u32,
    /// 0: no rate of its own (lock-step).
    pub frame_rate_hz: f64,
    /// 0: not known.
    pub electrons_per_adu: f32,
    pub _reserved_c: u32,
    pub pixels_per_subaperture: u32,
    pub subapertures: u32,
    /// Top-left pixel (x, y) of each valid subaperture; `subapertures` used.
    pub origins: [[u16; 2]; MAX_SUBAPERTURES],
    pub actuators: u32,
    pub _reserved_a: u32,
    /// Actuator positions (x, y) in metres, in command order; `actuators` used.
    pub actuator_positions_m: [[f64; 2]; MAX_ACTUATORS],
    pub stroke_nm: f32,
    pub tt_stroke_nm_per_m: f32,
    /// Frames between a command and its full effect.
    pub settle_frames: u32,
    pub _reserved: u32,
}

impl HardwareGeometry {
    pub fn from_geometry(
        g: &WfsGeometry,
        settle_frames: usize,
    ) -> Result<HardwareGeometry, String> {
        if g.subaperture_origins.len() > MAX_SUBAPERTURES {
            return Err(format!(
                "{} subapertures: at most {MAX_SUBAPERTURES} fit the geometry message",
                g.subaperture_origins.len()
            ));
        }
        if g.actuator_positions_m.len() > MAX_ACTUATORS {
            return Err(format!(
                "{} actuators: at most {MAX_ACTUATORS} fit the geometry message",
                g.actuator_positions_m.len()
            ));
        }
        let c = &g.camera;
        let mut out = HardwareGeometry {
            version: INTERFACE_VERSION,
            flags: if c.tip_tilt_mirror {
                FLAG_TIP_TILT_MIRROR
            } else {
                0
            } | if c.lock_step { FLAG_LOCK_STEP } else { 0 },
            frame_width: c.width as u32,
            frame_height: c.height as u32,
            bits_per_pixel: c.bits,
            saturation_adu: u32::from(c.saturation_adu),
            frame_rate_hz: c.frame_rate_hz,
            electrons_per_adu: c.electrons_per_adu,
            _reserved_c: 0,
            pixels_per_subaperture: g.pixels_per_subaperture as u32,
            subapertures: g.subaperture_origins.len() as u32,
            origins: [[0; 2]; MAX_SUBAPERTURES],
            actuators: g.actuator_positions_m.len() as u32,
            _reserved_a: 0,
            actuator_positions_m: [[0.0; 2]; MAX_ACTUATORS],
            stroke_nm: g.stroke_nm,
            tt_stroke_nm_per_m: g.tt_stroke_nm_per_m,
            settle_frames: settle_frames as u32,
            _reserved: 0,
        };
        for (o, &(x, y)) in out.origins.iter_mut().zip(&g.subaperture_origins) {
            *o = [x as u16, y as u16];
        }
        for (o, &(x, y)) in out
            .actuator_positions_m
            .iter_mut()
            .zip(&g.actuator_positions_m)
        {
            *o = [x, y];
        }
        Ok(out)
    }

    /// The most settle frames a camera may announce (a second at 1 kHz):
    /// calibration waits this long after each of its ≈ 1 400 pokes.
    pub const MAX_SETTLE_FRAMES: u32 = 1000;

    /// The camera the announcement describes, checked: this interface's
    /// version, a frame of 1 to [`crate::MAX_FRAME_SIDE`] on a side and at
    /// most [`crate::MAX_FRAME_PIXELS`], 1 to 16 bits, a saturation level
    /// the bits can reach, a rate of 0 (lock-step only) to 100 kHz.
    pub fn to_camera(&self) -> Result<CameraDescription, String> {
        if self.version != INTERFACE_VERSION {
            return Err(format!(
                "the hardware speaks version {} of the pwfc hardware interface, this pwfc version {INTERFACE_VERSION}: update the hardware's side (docs/hardware.md; HardwareGeometry.version)",
                self.version
            ));
        }
        let (w, h) = (self.frame_width as usize, self.frame_height as usize);
        if !(1..=crate::MAX_FRAME_SIDE).contains(&w)
            || !(1..=crate::MAX_FRAME_SIDE).contains(&h)
            || w * h > crate::MAX_FRAME_PIXELS
        {
            return Err(format!(
                "the camera announced a {w} × {h} frame (frame_width, frame_height): pwfc takes 1 to {} pixels a side and at most {} pixels",
                crate::MAX_FRAME_SIDE,
                crate::MAX_FRAME_PIXELS
            ));
        }
        if !(1..=16).contains(&self.bits_per_pixel) {
            return Err(format!(
                "the camera announced {} bits per pixel (bits_per_pixel): pixels are u16, 1 to 16 bits",
                self.bits_per_pixel
            ));
        }
        let top = (1u64 << self.bits_per_pixel) - 1;
        if self.saturation_adu == 0 || u64::from(self.saturation_adu) > top {
            return Err(format!(
                "the camera announced saturation at {} ADU (saturation_adu): with {} bits it must be 1 to {top}",
                self.saturation_adu, self.bits_per_pixel
            ));
        }
        let lock_step = self.flags & FLAG_LOCK_STEP != 0;
        let rate_ok = self.frame_rate_hz.is_finite()
            && (self.frame_rate_hz > 0.0 && self.frame_rate_hz <= 100_000.0
                || self.frame_rate_hz == 0.0 && lock_step);
        if !rate_ok {
            return Err(format!(
                "the camera announced {} frames per second (frame_rate_hz): give its rate, 0 < rate ≤ 100 000, or 0 with the lock-step flag",
                self.frame_rate_hz
            ));
        }
        if !(self.electrons_per_adu.is_finite() && self.electrons_per_adu >= 0.0) {
            return Err(format!(
                "the camera announced {} electrons per ADU (electrons_per_adu): give its conversion gain, or 0 when not known",
                self.electrons_per_adu
            ));
        }
        let unknown = self.flags & !(FLAG_TIP_TILT_MIRROR | FLAG_LOCK_STEP);
        if unknown != 0 {
            return Err(format!(
                "the hardware announced flags {unknown:#x} this pwfc does not know (flags): 1 is a tip/tilt mirror, 2 lock-step"
            ));
        }
        Ok(CameraDescription {
            width: w,
            height: h,
            bits: self.bits_per_pixel,
            saturation_adu: self.saturation_adu as u16,
            electrons_per_adu: self.electrons_per_adu,
            frame_rate_hz: self.frame_rate_hz,
            tip_tilt_mirror: self.flags & FLAG_TIP_TILT_MIRROR != 0,
            lock_step,
        })
    }

    /// Back to the pipeline's form, checking what another process sent: the
    /// camera ([`Self::to_camera`]), a usable number of subapertures inside
    /// the frame and not overlapping, finite actuator positions, positive
    /// strokes, and 1 to [`Self::MAX_SETTLE_FRAMES`] settle frames.
    pub fn to_geometry(&self) -> Result<WfsGeometry, String> {
        let camera = self.to_camera()?;
        let (fw, fh) = (camera.width, camera.height);
        let n = self.subapertures as usize;
        let p = self.pixels_per_subaperture as usize;
        if n == 0 || n > MAX_SUBAPERTURES || p == 0 || p > MAX_PIXELS_PER_SUBAPERTURE {
            return Err(format!(
                "the camera announced {n} subapertures of {p} pixels: not a usable SHWFS"
            ));
        }
        let origins: Vec<(usize, usize)> = self.origins[..n]
            .iter()
            .map(|o| (o[0] as usize, o[1] as usize))
            .collect();
        if let Some((s, &(x, y))) = origins
            .iter()
            .enumerate()
            .find(|(_, &(x, y))| x + p > fw || y + p > fh)
        {
            return Err(format!(
                "the camera announced subaperture {s} at ({x}, {y}), {p} pixels a side: outside the {fw} × {fh} frame"
            ));
        }
        // Each pixel belongs to one subaperture at most.
        let mut owner = vec![u32::MAX; fw * fh];
        for (s, &(x, y)) in origins.iter().enumerate() {
            for row in y..y + p {
                for px in &mut owner[row * fw + x..row * fw + x + p] {
                    if *px != u32::MAX {
                        return Err(format!(
                            "the camera announced overlapping subapertures: {} and {s} share pixels (origins {:?} and {:?})",
                            *px,
                            origins[*px as usize],
                            (x, y)
                        ));
                    }
                    *px = s as u32;
                }
            }
        }
        let m = self.actuators as usize;
        if m == 0 || m > MAX_ACTUATORS {
            return Err(format!(
                "the DM announced {m} actuators: pwfc drives 1 to {MAX_ACTUATORS}"
            ));
        }
        let positions = &self.actuator_positions_m[..m];
        if let Some(a) = positions
            .iter()
            .position(|a| !(a[0].is_finite() && a[1].is_finite()))
        {
            return Err(format!(
                "the DM announced a position for actuator {a} that is not a finite number"
            ));
        }
        if !(1..=Self::MAX_SETTLE_FRAMES).contains(&self.settle_frames) {
            return Err(format!(
                "the camera announced {} settle frames: calibration needs 1 to {} (the frames between a command and its full effect)",
                self.settle_frames,
                Self::MAX_SETTLE_FRAMES
            ));
        }
        let positive = |v: f32| v.is_finite() && v > 0.0;
        if !positive(self.stroke_nm) || camera.tip_tilt_mirror && !positive(self.tt_stroke_nm_per_m)
        {
            return Err("the DM announced a stroke that is not a positive number".into());
        }
        Ok(WfsGeometry {
            camera,
            pixels_per_subaperture: p,
            subaperture_origins: origins,
            actuator_positions_m: positions.iter().map(|a| (a[0], a[1])).collect(),
            stroke_nm: self.stroke_nm,
            tt_stroke_nm_per_m: if camera.tip_tilt_mirror {
                self.tt_stroke_nm_per_m
            } else {
                0.0
            },
        })
    }
}

/// The full service names under one prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceNames {
    pub prefix: String,
}

impl ServiceNames {
    pub fn new(prefix: &str) -> ServiceNames {
        ServiceNames {
            prefix: prefix.to_string(),
        }
    }

    fn name(&self, tail: &str) -> String {
        format!("{}/{tail}", self.prefix)
    }

    pub fn camera_frames(&self) -> String {
        self.name("wfs/frames")
    }
    pub fn dm_commands(&self) -> String {
        self.name("dm/commands")
    }
    pub fn hardware_control(&self) -> String {
        self.name("hardware/control")
    }
    pub fn hardware_geometry(&self) -> String {
        self.name("hardware/geometry")
    }
    /// A TRS service's full name (`PREFIX/trs/pol`, …).
    pub fn trs(&self, service: Trs) -> String {
        self.name(service.tail())
    }

    /// Every service under this prefix: the camera's, the DM's, the
    /// hardware's and the TRS's (each also has an event service of the
    /// same name where it notifies: the camera frames).
    pub fn all(&self) -> Vec<String> {
        let mut v = vec![
            self.camera_frames(),
            self.dm_commands(),
            self.hardware_control(),
            self.hardware_geometry(),
        ];
        v.extend(Trs::ALL.iter().map(|t| self.trs(*t)));
        v
    }

    /// The node name of the daemon: a second daemon with the same prefix finds it.
    pub fn daemon_node(&self) -> String {
        format!("pwfcd:{}", self.prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What an external camera announces is checked before calibration
    /// trusts it: each bad announcement is refused, naming what is wrong.
    #[test]
    fn a_bad_geometry_announcement_is_refused_with_its_reason() {
        let good = WfsGeometry {
            camera: CameraDescription::ocam2k(14, 16383, 0.1, 1000.0),
            pixels_per_subaperture: 4,
            subaperture_origins: vec![(0, 0), (4, 0), (100, 200)],
            actuator_positions_m: vec![(0.5, -0.5); crate::N_ACTUATORS],
            stroke_nm: 4000.0,
            tt_stroke_nm_per_m: 1000.0,
        };
        let g = HardwareGeometry::from_geometry(&good, 3).unwrap();
        assert_eq!(g.to_geometry().unwrap(), good);
        let refused = |change: &dyn Fn(&mut HardwareGeometry), says: &str| {
            let mut bad = Box::new(g);
            change(&mut bad);
            let err = bad.to_geometry().expect_err(says);
            assert!(err.contains(says), "{err}");
        };
        refused(
            &|g| g.origins[1] = [2, 2],
            "overlapping subapertures: 0 and 1",
        );
        refused(&|g| g.origins[2] = [238, 0], "outside the 240 × 240 frame");
        refused(
            &|g| g.version = 1,
            "version 1 of the pwfc hardware interface",
        );
        refused(&|g| g.frame_width = 2000, "2000 × 240 frame");
        refused(
            &|g| g.frame_height = 200,
            "subaperture 2 at (100, 200), 4 pixels a side: outside the 240 × 200 frame",
        );
        refused(&|g| g.bits_per_pixel = 0, "0 bits per pixel");
        refused(
            &|g| g.saturation_adu = 20_000,
            "with 14 bits it must be 1 to 16383",
        );
        refused(&|g| g.frame_rate_hz = 0.0, "0 frames per second");
        refused(&|g| g.frame_rate_hz = f64::NAN, "NaN frames per second");
        refused(&|g| g.flags = 8, "flags 0x8");
        refused(&|g| g.electrons_per_adu = -1.0, "-1 electrons per ADU");
        refused(&|g| g.subapertures = 0, "not a usable SHWFS");
        refused(&|g| g.pixels_per_subaperture = 64, "not a usable SHWFS");
        refused(&|g| g.actuator_positions_m[7][1] = f64::NAN, "actuator 7");
        refused(&|g| g.actuators = 0, "0 actuators");
        refused(&|g| g.actuators = 5000, "5000 actuators");
        refused(&|g| g.stroke_nm = -1.0, "stroke");
        refused(&|g| g.settle_frames = 0, "0 settle frames");
        refused(&|g| g.settle_frames = 1_000_000, "1000000 settle frames");
        // Lock-step hardware may have no rate; a camera without a tip/tilt
        // mirror needs no tip/tilt stroke; a frame of another size is taken.
        let mut other = good.clone();
        other.camera = CameraDescription {
            width: 104,
            height: 210,
            frame_rate_hz: 0.0,
            tip_tilt_mirror: false,
            lock_step: true,
            ..good.camera
        };
        other.tt_stroke_nm_per_m = 0.0;
        let back = HardwareGeometry::from_geometry(&other, 2)
            .unwrap()
            .to_geometry()
            .unwrap();
        assert_eq!(back, other);
    }

    /// The list's names are the services' names, each once, and a short
    /// name finds its service.
    #[test]
    fn the_trs_list_names_each_service_once() {
        let names = ServiceNames::new("p");
        let all: std::collections::HashSet<String> =
            Trs::ALL.iter().map(|t| names.trs(*t)).collect();
        assert_eq!(all.len(), Trs::ALL.len());
        for t in Trs::ALL {
            assert_eq!(names.trs(t), format!("p/trs/{}", t.key()));
            assert_eq!(Trs::from_key(t.key()), Some(t));
        }
        let w = Widths {
            actuators: 349,
            slopes: 616,
        };
        assert_eq!(Trs::Pol.sample_bytes(w), 32 + 349 * 4);
        assert_eq!(Trs::Slopes.sample_bytes(w), 32 + 616 * 4);
        assert_eq!(Trs::Commands.sample_bytes(w), 24 + 349 * 4);
    }

    /// docs/telemetry.md tabulates the one list of TRS services.
    #[test]
    fn the_telemetry_page_holds_the_trs_list() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/telemetry.md");
        let page = std::fs::read_to_string(&path).unwrap();
        assert!(
            page.contains(&trs_table_markdown()),
            "{} does not hold protocol::services::trs_table_markdown(): regenerate it",
            path.display()
        );
    }

    #[test]
    fn headers_have_the_documented_sizes() {
        // The layout is part of the interface: a subscriber in another
        // language maps these bytes (the slice follows the header).
        assert_eq!(std::mem::size_of::<TelemetryHeader>(), 32);
        assert_eq!(std::mem::size_of::<crate::CommandHeader>(), 24);
    }

    #[test]
    fn mirror_reports_round_trip() {
        for r in [None, Some(None), Some(Some(0)), Some(Some(123_456_789))] {
            assert_eq!(decode_mirror_report(encode_mirror_report(r)), r);
        }
        assert_eq!(encode_mirror_report(None), NO_MIRROR_REPORT);
    }

    #[test]
    fn light_source_codes_round_trip() {
        use crate::hardware::LightSource::*;
        for s in [Dark, Flat, Science] {
            assert_eq!(light_source_from_code(light_source_code(s)), Some(s));
        }
        assert_eq!(light_source_from_code(7), None);
    }
}
