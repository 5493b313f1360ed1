//! The pwfcd configuration: one TOML file, every key with a documented
//! default (see [`DEFAULT_TOML`]), unknown keys rejected, every value checked
//! against its allowed range with a reason. Nothing starts on a bad config.

mod control;
mod stability;

pub use control::{runtime_effect, ControlConfig, RuntimeEffect, RUNTIME_KEYS};

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;

pub use stability::{integrator_gain_limit, integrator_is_stable};

/// The longest POL history n a filter may have (predictor.history); the
/// pipeline's history buffer is sized for it, so n can change at run time.
pub const MAX_HISTORY: u32 = 16;

/// The online CPUs (/sys/devices/system/cpu/online, a list like "0-3,6"),
/// whatever this process's affinity; None where the file cannot be read.
pub fn online_cpus() -> Option<Vec<usize>> {
    parse_cpu_list(
        std::fs::read_to_string("/sys/devices/system/cpu/online")
            .ok()?
            .trim(),
    )
}

/// A kernel CPU list ("0-3,6") as CPU numbers.
pub fn parse_cpu_list(text: &str) -> Option<Vec<usize>> {
    let mut cpus = Vec::new();
    for part in text.split(',').filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().ok()?, b.parse().ok()?);
                if b < a || b - a > 65_536 {
                    return None;
                }
                cpus.extend(a..=b);
            }
            None => cpus.push(part.parse().ok()?),
        }
    }
    Some(cpus)
}

fn cpu_list_text(cpus: &[usize]) -> String {
    match (cpus.first(), cpus.last()) {
        (Some(a), Some(b)) if b - a + 1 == cpus.len() => format!("{a}-{b}"),
        _ => cpus
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(","),
    }
}

/// The fewest held-out frames a filter is validated on (0.1 s at 1 kHz).
pub const MIN_VALIDATION_FRAMES: u32 = 100;

/// The complete default configuration, with a comment on every key.
/// `pwfcd config default` prints it; a test checks it equals [`Config::default`].
pub const DEFAULT_TOML: &str = include_str!("default.toml");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    #[serde(rename = "loop")]
    pub control: LoopConfig,
    pub reconstructor: ReconstructorConfig,
    pub predictor: PredictorConfig,
    pub realtime: RealtimeConfig,
    pub service: ServiceConfig,
    #[serde(rename = "control")]
    pub control_socket: ControlConfig,
    pub logging: LoggingConfig,
    pub hardware: HardwareConfig,
    pub supervisor: SupervisorConfig,
    pub sim: SimConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    pub frame_rate_hz: f64,
    pub latency_frames: f64,
    pub gain: f64,
    pub leak: f64,
    pub tt_gain: f64,
    pub tt_leak: f64,
    pub centroid_threshold_adu: f64,
    pub allow_unstable: bool,
    pub anti_windup: bool,
}

impl Default for LoopConfig {
    fn default() -> Self {
        LoopConfig {
            frame_rate_hz: 1000.0,
            latency_frames: 2.0,
            gain: 0.5,
            leak: 0.99,
            tt_gain: 0.4,
            tt_leak: 0.99,
            centroid_threshold_adu: 20.0,
            allow_unstable: false,
            anti_windup: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReconstructorConfig {
    pub svd_cutoff: f64,
    pub slave_threshold: f64,
    pub poke_nm: f64,
    pub frames_per_poke: u32,
    pub dark_frames: u32,
    pub pokes: Pokes,
}

/// How calibration pokes the DM (reconstructor.pokes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pokes {
    /// One actuator at a time, pushed and pulled.
    #[default]
    Single,
    /// Every actuator at once in ±1 Hadamard patterns, pushed and pulled:
    /// each column of the interaction matrix is measured in every pattern,
    /// for √P less noise (P the power of two ≥ M).
    Hadamard,
}

impl Default for ReconstructorConfig {
    fn default() -> Self {
        ReconstructorConfig {
            svd_cutoff: 0.05,
            slave_threshold: 0.5,
            poke_nm: 400.0,
            frames_per_poke: 10,
            dark_frames: 200,
            pokes: Pokes::Single,
        }
    }
}

/// How the critical path stores its one matrix K (realtime.gain_precision).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainPrecision {
    /// f32: exact to the f32 formula.
    #[default]
    F32,
    /// IEEE binary16 (11 significant bits), widened by F16C.
    F16,
    /// bfloat16 (8 significant bits), widened by a shift and a mask.
    Bf16,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Regularisation {
    /// Shrink F toward the persistence predictor [I 0 … 0]: large α → integrator-like.
    Persistence,
    /// The paper's form: shrink F toward 0 (a flat-wavefront prediction).
    Zero,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredictorConfig {
    pub mix: f64,
    pub history: u32,
    pub training_frames: u32,
    pub alpha_relative: f64,
    pub horizon_frames: f64,
    pub regularisation: Regularisation,
    pub remove_mean: bool,
    pub compensate_control_law: bool,
    pub validation_frames: u32,
    pub filter_file: String,
    pub rebuild_interval_s: f64,
    pub max_validation_score: f64,
    /// Lets max_validation_score exceed 1 (filters worse than the pure
    /// delay go live): for tests of the machinery, like loop.allow_unstable.
    pub allow_worse_than_delay: bool,
    /// Train in the POL's this many leading EOFs (0: the actuators' space).
    pub modes: u32,
    /// With `modes`: modes per block predicted from their own history (0: all at once).
    pub block_modes: u32,
}

impl Default for PredictorConfig {
    fn default() -> Self {
        PredictorConfig {
            mix: 0.0,
            history: 10,
            training_frames: 60000,
            alpha_relative: 1e-3,
            horizon_frames: 0.0,
            regularisation: Regularisation::Persistence,
            remove_mean: false,
            compensate_control_law: false,
            validation_frames: 5000,
            filter_file: String::new(),
            rebuild_interval_s: 120.0,
            max_validation_score: 1.0,
            allow_worse_than_delay: false,
            modes: 0,
            block_modes: 0,
        }
    }
}

impl PredictorConfig {
    /// The horizon in frames: `horizon_frames`, or the loop latency when it is 0.
    pub fn horizon(&self, latency_frames: f64) -> f64 {
        if self.horizon_frames > 0.0 {
            self.horizon_frames
        } else {
            latency_frames
        }
    }
}

/// The loop-health supervisor (DESIGN: rtc::supervisor): it compares the
/// predictor's residual with a shadow integrator run on the same POL and
/// takes the predictor out of service when the loop degrades.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    pub enabled: bool,
    pub window_frames: u32,
    pub max_residual_ratio: f64,
    pub max_command_ratio: f64,
    pub max_clipped_actuators: f64,
    pub settle_frames: u32,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        SupervisorConfig {
            enabled: true,
            window_frames: 500,
            max_residual_ratio: 1.1,
            max_command_ratio: 2.0,
            max_clipped_actuators: 2.0,
            settle_frames: 200,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    pub cpu: i32,
    pub spin_wait: bool,
    pub sched_fifo_priority: u32,
    /// SCHED_FIFO priority of the simulated camera's thread, embedded or in
    /// `pwfcd hardware` (0: normal scheduling): it stands in for hardware
    /// that never waits for a CPU.
    pub camera_sched_fifo_priority: u32,
    pub mlockall: bool,
    pub status_interval_s: f64,
    pub measure_cpu_time: bool,
    pub gain_precision: GainPrecision,
    pub stale_after_frames: u32,
}

impl Default for RealtimeConfig {
    fn default() -> Self {
        RealtimeConfig {
            cpu: -1,
            spin_wait: false,
            sched_fifo_priority: 0,
            camera_sched_fifo_priority: 0,
            mlockall: false,
            status_interval_s: 5.0,
            measure_cpu_time: false,
            gain_precision: GainPrecision::Bf16,
            stale_after_frames: 100,
        }
    }
}

/// Where the camera and the mirrors are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HardwarePlacement {
    /// The simulated hardware runs inside pwfcd (its own thread).
    Embedded,
    /// A separate process (`pwfcd hardware`, or a real camera and DM driver)
    /// publishes the camera frames and takes the DM commands.
    External,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    pub prefix: String,
    /// iceoryx2's root directory (node and service records), set by pwfc
    /// itself: never from iceoryx2's config files or the current directory.
    pub iceoryx2_root: String,
    pub hardware: HardwarePlacement,
    pub max_subscribers: u32,
    pub subscriber_buffer_frames: u32,
    pub history_frames: u32,
    pub telemetry_ring_frames: u32,
    pub camera_buffer_frames: u32,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            prefix: "pwfc".into(),
            iceoryx2_root: "/tmp/iceoryx2/".into(),
            hardware: HardwarePlacement::Embedded,
            max_subscribers: 8,
            subscriber_buffer_frames: 2000,
            history_frames: 1000,
            telemetry_ring_frames: 4096,
            camera_buffer_frames: 128,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoggingConfig {
    pub level: String,
    pub format: LogFormat,
}

impl Default for LoggingConfig {
    fn default() -> Self {
        LoggingConfig {
            level: "info".into(),
            format: LogFormat::Text,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    Sim,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareConfig {
    pub backend: Backend,
}

impl Default for HardwareConfig {
    fn default() -> Self {
        HardwareConfig {
            backend: Backend::Sim,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SimMode {
    /// Turbulence fitted onto the DM and injected as actuator shapes.
    Bench,
    /// The full screens through the pupil.
    Sky,
}

/// The simulated camera after its thread stalled past frame slots. The
/// simulator stands in for a camera on its own clock, which goes on
/// exposing whatever the host does; only the simulation needs a CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AfterStall {
    /// The missed exposures are made at once, stamped with their slots'
    /// times, and delivered back to back, as a frame grabber's ring hands a
    /// late host the frames it holds; the mirror holds its command through
    /// them. Beyond sim.grabber_ring_frames the oldest are lost, as in a
    /// ring that overflowed.
    Burst,
    /// The missed exposures are lost: the frame counter jumps and the
    /// atmosphere moves on (a camera with no ring).
    Drop,
    /// Simulated time stops during the stall: nothing is lost and the
    /// stall shows as a lower camera rate (no real camera does this).
    Pause,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub mode: SimMode,
    pub seed: u64,
    pub noise: bool,
    pub samples_per_subaperture: u32,
    /// The hardware's true WFS→DM latency in frames; 0: loop.latency_frames,
    /// the latency the RTC assumes for its POL.
    pub latency_frames: f64,
    /// What the simulated camera does with the frame slots its thread
    /// missed while it was held back (sim.after_stall).
    pub after_stall: AfterStall,
    /// Frames the simulated frame grabber's ring holds for a host that is
    /// late to read them (sim.after_stall = "burst").
    pub grabber_ring_frames: u32,
    pub geometry: GeometryConfig,
    pub pupil: PupilConfig,
    pub turbulence: TurbulenceConfig,
    pub star: StarConfig,
    pub shwfs: ShwfsConfig,
    pub camera: CameraConfig,
    pub dm: DmConfig,
}

impl SimConfig {
    /// The latency the simulated hardware has: sim.latency_frames, or the
    /// loop's when that is 0.
    pub fn true_latency_frames(&self, loop_latency_frames: f64) -> f64 {
        if self.latency_frames > 0.0 {
            self.latency_frames
        } else {
            loop_latency_frames
        }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            mode: SimMode::Sky,
            seed: 1,
            noise: true,
            samples_per_subaperture: 6,
            latency_frames: 0.0,
            after_stall: AfterStall::Burst,
            grabber_ring_frames: 100,
            geometry: GeometryConfig::default(),
            pupil: PupilConfig::default(),
            turbulence: TurbulenceConfig::default(),
            star: StarConfig::default(),
            shwfs: ShwfsConfig::default(),
            camera: CameraConfig::default(),
            dm: DmConfig::default(),
        }
    }
}

/// The lenslet array and the DM in front of it (Fried geometry: an actuator
/// at every corner of a subaperture, `subapertures + 1` across).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeometryConfig {
    /// Lenslets across the SHWFS (and DM pitches across the array).
    pub subapertures: u32,
    /// Subaperture and actuator pitch on the primary, m.
    pub pitch_m: f64,
    /// Actuators within this many pitches of the grid's centre are driven.
    pub actuator_radius_pitches: f64,
}

impl Default for GeometryConfig {
    /// Keck-II today: 20 × 20 lenslets at 0.5625 m, the Xinetics DM's 349
    /// actuators i² + j² ≤ 112 on its 21 × 21 grid.
    fn default() -> Self {
        GeometryConfig {
            subapertures: 20,
            pitch_m: 0.5625,
            actuator_radius_pitches: 10.6,
        }
    }
}

impl GeometryConfig {
    /// Actuators across the grid.
    pub fn actuators_across(&self) -> usize {
        self.subapertures as usize + 1
    }

    /// Grid indices (column, row) of the driven actuators, in command order
    /// (row-major): those within `actuator_radius_pitches` of the centre.
    pub fn valid_actuators(&self) -> Vec<(usize, usize)> {
        let g = self.actuators_across();
        let c = (g as f64 - 1.0) / 2.0;
        let r2 = self.actuator_radius_pitches * self.actuator_radius_pitches;
        (0..g)
            .flat_map(|j| (0..g).map(move |i| (i, j)))
            .filter(|&(i, j)| {
                let (x, y) = (i as f64 - c, j as f64 - c);
                x * x + y * y <= r2 + 1e-9
            })
            .collect()
    }

    /// Most lenslets across: 4 pixels each on the 240-pixel OCAM2k frame.
    pub const MAX_SUBAPERTURES: u32 = 60;

    pub(crate) fn validate(&self, v: &mut Validator) {
        v.range(
            "sim.geometry.subapertures",
            self.subapertures as f64,
            2.0,
            Self::MAX_SUBAPERTURES as f64,
            "lenslets across: each images onto 4 × 4 pixels of the 240 × 240 OCAM2k frame",
        );
        v.range(
            "sim.geometry.pitch_m",
            self.pitch_m,
            0.05,
            2.0,
            "subaperture and actuator pitch on the primary in metres (Keck-II 0.5625)",
        );
        let half = self.actuators_across() as f64 / 2.0;
        v.range(
            "sim.geometry.actuator_radius_pitches",
            self.actuator_radius_pitches,
            1.0,
            half * std::f64::consts::SQRT_2,
            "driven actuators lie within this many pitches of the grid's centre; past the grid's corners none are added",
        );
    }

    /// Position (x, y) on the primary of grid actuator (column, row), m.
    pub fn actuator_position_m(&self, (i, j): (usize, usize)) -> (f64, f64) {
        (self.actuator_offset_m(i), self.actuator_offset_m(j))
    }

    /// Position on the primary of grid column (or row) `index`, m: the
    /// grid is centred, one pitch between actuators.
    pub fn actuator_offset_m(&self, index: usize) -> f64 {
        (index as f64 - (self.actuators_across() as f64 - 1.0) / 2.0) * self.pitch_m
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PupilShape {
    Keck,
    Circular,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PupilConfig {
    pub shape: PupilShape,
    pub circular_diameter_m: f64,
    pub circular_obscuration_m: f64,
}

impl Default for PupilConfig {
    fn default() -> Self {
        PupilConfig {
            shape: PupilShape::Keck,
            circular_diameter_m: 10.0,
            circular_obscuration_m: 0.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Profile {
    /// KAON 303, Maunakea, seven layers.
    Kaon303,
    /// One layer at the ground with `single_layer_wind_m_s`.
    Single,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TurbulenceConfig {
    pub profile: Profile,
    pub r0_m: f64,
    pub l0_m: f64,
    pub single_layer_wind_m_s: f64,
    pub wind_directions_deg: Vec<f64>,
}

impl Default for TurbulenceConfig {
    fn default() -> Self {
        TurbulenceConfig {
            profile: Profile::Kaon303,
            r0_m: 0.20,
            l0_m: 20.0,
            single_layer_wind_m_s: 10.0,
            wind_directions_deg: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StarConfig {
    pub magnitude_v: f64,
    pub zero_point_photons_per_s_m2: f64,
    pub throughput: f64,
}

impl Default for StarConfig {
    fn default() -> Self {
        StarConfig {
            magnitude_v: 6.5,
            zero_point_photons_per_s_m2: 4.0e10,
            throughput: 0.25,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShwfsConfig {
    pub pixel_scale_arcsec: f64,
    pub spot: SpotModel,
    pub spot_fwhm_arcsec: f64,
    pub band_nm: [f64; 2],
    pub charge_diffusion_px: f64,
    pub valid_fraction: f64,
}

impl Default for ShwfsConfig {
    fn default() -> Self {
        ShwfsConfig {
            pixel_scale_arcsec: 0.8,
            spot: SpotModel::Physical,
            spot_fwhm_arcsec: 1.0,
            band_nm: [500.0, 900.0],
            charge_diffusion_px: 0.25,
            valid_fraction: 0.3,
        }
    }
}

/// How the simulated SHWFS forms its spots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpotModel {
    /// The lenslet's diffraction, the short-exposure seeing within the
    /// subaperture (from r0; none in bench mode) and charge diffusion,
    /// averaged over the WFS band.
    Physical,
    /// A Gaussian of `spot_fwhm_arcsec`.
    Gaussian,
}

impl CameraConfig {
    /// The camera's full scale, ADU: 2^bits − 1 (pixels there are saturated;
    /// frames are u16, bits ≤ 16 by validation).
    pub fn full_scale_adu(&self) -> u16 {
        ((1u32 << self.bits.min(16)) - 1) as u16
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub em_gain: f64,
    pub qe: f64,
    pub read_noise_e: f64,
    pub cic_e_per_px: f64,
    pub dark_e_per_px_s: f64,
    pub excess_noise: bool,
    pub bias_adu: f64,
    pub e_per_adu: f64,
    pub bits: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            em_gain: 100.0,
            qe: 0.9,
            read_noise_e: 0.36,
            cic_e_per_px: 0.0049,
            dark_e_per_px_s: 1.58,
            excess_noise: true,
            bias_adu: 408.0,
            e_per_adu: 28.0,
            bits: 14,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmConfig {
    pub coupling: f64,
    pub stroke_nm: f64,
    pub tt_stroke_mas: f64,
    /// The DM's response while observing relative to its response when it was
    /// calibrated (1: as calibrated). A model mismatch the POL cannot see.
    pub observing_gain: f64,
}

impl Default for DmConfig {
    fn default() -> Self {
        DmConfig {
            coupling: 0.15,
            stroke_nm: 4000.0,
            tt_stroke_mas: 3000.0,
            observing_gain: 1.0,
        }
    }
}

/// One value outside its allowed range.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub key: String,
    pub value: String,
    pub allowed: String,
    pub why: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} = {} is not allowed: allowed {}; {}",
            self.key,
            Clipped(&self.value),
            self.allowed,
            self.why
        )
    }
}

/// Text from outside (a value, a parser's message quoting the input) as an
/// error shows it: at most [`CLIPPED_CHARS`] characters and how many more
/// there were, so a huge array is not echoed back whole.
struct Clipped<'a>(&'a str);

const CLIPPED_CHARS: usize = 300;

impl fmt::Display for Clipped<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let total = self.0.chars().count();
        if total <= CLIPPED_CHARS {
            return f.write_str(self.0);
        }
        let head: String = self.0.chars().take(CLIPPED_CHARS).collect();
        write!(f, "{head}… ({} more characters)", total - CLIPPED_CHARS)
    }
}

/// Why a configuration could not be used.
#[derive(Debug)]
pub enum ConfigError {
    Io {
        path: String,
        error: std::io::Error,
    },
    Syntax {
        source: String,
        line: usize,
        column: usize,
        message: String,
    },
    Override {
        assignment: String,
        message: String,
    },
    Invalid {
        source: String,
        problems: Vec<Problem>,
    },
    /// A run-time `set` that cannot be applied.
    Setting {
        key: String,
        message: String,
    },
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfigError::Io { path, error } => {
                write!(f, "cannot read config file {path}: {error}")
            }
            ConfigError::Syntax {
                source,
                line,
                column,
                message,
            } => write!(f, "{source}:{line}:{column}: {}", Clipped(message)),
            ConfigError::Override {
                assignment,
                message,
            } => write!(
                f,
                "--set {}: {} (write it as section.key=value, e.g. loop.gain=0.3)",
                Clipped(assignment),
                Clipped(message)
            ),
            ConfigError::Setting { key, message } => write!(f, "{key}: {}", Clipped(message)),
            ConfigError::Invalid { source, problems } => {
                write!(f, "{source}: {} invalid value(s):", problems.len())?;
                for p in problems {
                    write!(f, "\n  - {p}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for ConfigError {}

impl Config {
    /// Read, parse and validate a config file.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Io {
            path: path.display().to_string(),
            error,
        })?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    /// The embedded default with optional `section.key=value` overrides.
    pub fn embedded(overrides: &[String]) -> Result<Config, ConfigError> {
        Self::parse("", "<embedded default>", overrides)
    }

    /// Parse TOML text named `source` (for messages), apply overrides, validate.
    pub fn parse(text: &str, source: &str, overrides: &[String]) -> Result<Config, ConfigError> {
        let config: Config = if overrides.is_empty() {
            toml::from_str(text).map_err(|e| syntax_error(text, source, &e))?
        } else {
            // The file on its own first: its own errors keep its name, line
            // and column instead of being blamed on the --set below.
            toml::from_str::<Config>(text).map_err(|e| syntax_error(text, source, &e))?;
            let mut table: toml::Table = text
                .parse()
                .map_err(|e: toml::de::Error| syntax_error(text, source, &e))?;
            for assignment in overrides {
                apply_override(&mut table, assignment)?;
            }
            let merged = toml::to_string(&table).expect("a TOML table serialises");
            toml::from_str(&merged).map_err(|e| ConfigError::Override {
                assignment: overrides.join(" "),
                message: with_retired_hint(e.message()),
            })?
        };
        let problems = config.validate();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid {
                source: source.to_string(),
                problems,
            })
        }
    }

    /// This configuration with one key changed at run time (the control
    /// socket's `set`): parsed and validated by the same code as the file,
    /// so combined limits (the integrator's stability at this m) are
    /// checked again. Only [`RUNTIME_KEYS`] may change.
    pub fn with_setting(&self, key: &str, value: toml::Value) -> Result<Config, ConfigError> {
        let refuse = |message: String| ConfigError::Setting {
            key: key.to_string(),
            message,
        };
        if runtime_effect(key).is_none() {
            let keys: Vec<&str> = RUNTIME_KEYS.iter().map(|(k, _)| *k).collect();
            let why = if self.get(key).is_some() {
                format!("{key} is fixed at start: change it in the config file and restart pwfcd")
            } else {
                format!("there is no key {key}")
            };
            return Err(refuse(format!(
                "{why}; keys that change while the loop runs: {}",
                keys.join(", ")
            )));
        }
        let mut table = toml::Table::try_from(self).expect("a config serialises");
        let (section, name) = key.split_once('.').expect("run-time keys have a section");
        let old = table
            .get(section)
            .and_then(|t| t.get(name))
            .cloned()
            .expect("a run-time key exists");
        // An integer for a float key is fine; anything else must match the type.
        let value = match (&old, value) {
            (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        if let toml::Value::Float(f) = value {
            if !f.is_finite() {
                return Err(refuse(format!("{key} must be a finite number")));
            }
        }
        if std::mem::discriminant(&old) != std::mem::discriminant(&value) {
            return Err(refuse(format!(
                "{key} takes a {}, not a {} (it is {old} now)",
                old.type_str(),
                value.type_str()
            )));
        }
        table
            .get_mut(section)
            .and_then(|t| t.as_table_mut())
            .expect("a section")
            .insert(name.to_string(), value);
        let config: Config = table
            .try_into()
            .map_err(|e: toml::de::Error| refuse(e.message().to_string()))?;
        let problems = config.validate();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid {
                source: format!("set {key}"),
                problems,
            })
        }
    }

    /// The value of `section.key`, as TOML.
    pub fn get(&self, key: &str) -> Option<toml::Value> {
        let table = toml::Table::try_from(self).ok()?;
        lookup(&table, key)
    }

    /// Every run-time key ([`RUNTIME_KEYS`]) with its value, from one serialisation.
    pub fn runtime_settings(&self) -> Vec<(&'static str, toml::Value)> {
        let table = toml::Table::try_from(self).expect("a config serialises");
        RUNTIME_KEYS
            .iter()
            .filter_map(|(k, _)| lookup(&table, k).map(|v| (*k, v)))
            .collect()
    }

    /// Frame period in nanoseconds.
    pub fn frame_period_ns(&self) -> u64 {
        (1e9 / self.control.frame_rate_hz).round() as u64
    }

    /// Every value outside its allowed range, each with the reason.
    pub fn validate(&self) -> Vec<Problem> {
        let mut v = Validator::default();
        let c = &self.control;
        v.range(
            "loop.frame_rate_hz",
            c.frame_rate_hz,
            1.0,
            3000.0,
            "the OCAM2k reads its SHWFS region at up to about 3 kHz",
        );
        v.range("loop.latency_frames", c.latency_frames, 1.0, 10.0,
            "a command cannot act on the frame it was computed from (latency ≥ 1), and beyond 10 frames the loop is useless");
        v.range(
            "loop.leak",
            c.leak,
            0.5,
            1.0,
            "the leak multiplies the previous command each frame",
        );
        v.range(
            "loop.tt_leak",
            c.tt_leak,
            0.5,
            1.0,
            "the leak multiplies the previous tip/tilt command each frame",
        );
        v.range(
            "loop.centroid_threshold_adu",
            c.centroid_threshold_adu,
            0.0,
            16383.0,
            "the threshold is subtracted from dark-subtracted pixels before the centre of gravity",
        );
        if c.latency_frames.is_finite()
            && (1.0..=10.0).contains(&c.latency_frames)
            && !c.allow_unstable
        {
            // With the predictor mixed in (m > 0) only the integrator share
            // g·(1−m) is bound by the integrator's limit; the predictor share is
            // checked at run time by filter validation.
            let mix = self.predictor.mix.clamp(0.0, 1.0);
            for (key, gain, leak, share) in [
                ("loop.gain", c.gain, c.leak, 1.0 - mix),
                ("loop.tt_gain", c.tt_gain, c.tt_leak, 1.0),
            ] {
                if !(0.5..=1.0).contains(&leak) {
                    continue;
                }
                let limit =
                    (integrator_gain_limit(c.latency_frames, leak) / share.max(1e-9)).min(2.0);
                if !(gain.is_finite() && gain > 0.0 && gain < limit) {
                    let with_mix = if key == "loop.gain" && mix > 0.0 {
                        format!(" with predictor.mix = {mix}")
                    } else {
                        String::new()
                    };
                    v.push(key, gain, &format!("0 < {key} < {limit:.3}"), &format!(
                        "a leaky integrator (leak {leak}) with a {} frame delay is unstable at gain ≥ {limit:.3}{with_mix} \
                         (set loop.allow_unstable = true only to study divergence)",
                        c.latency_frames
                    ));
                }
            }
        } else {
            v.range(
                "loop.gain",
                c.gain,
                0.0,
                4.0,
                "even with loop.allow_unstable a gain must be finite and positive",
            );
            v.range(
                "loop.tt_gain",
                c.tt_gain,
                0.0,
                4.0,
                "even with loop.allow_unstable a gain must be finite and positive",
            );
        }
        let r = &self.reconstructor;
        v.range("reconstructor.svd_cutoff", r.svd_cutoff, 1e-6, 0.9,
            "modes with singular value below cutoff × the largest are not controlled; 0 would invert noise");
        v.range("reconstructor.slave_threshold", r.slave_threshold, 0.0, 1.0,
            "actuators seen more weakly than this fraction of the median are slaved to their neighbours (0: none)");
        v.range(
            "reconstructor.poke_nm",
            r.poke_nm,
            1.0,
            2000.0,
            "pokes must be large against noise yet keep the spots in their linear range",
        );
        v.range(
            "reconstructor.frames_per_poke",
            r.frames_per_poke as f64,
            1.0,
            1000.0,
            "frames averaged per push and per pull",
        );
        v.range(
            "reconstructor.dark_frames",
            r.dark_frames as f64,
            1.0,
            100000.0,
            "frames averaged into the dark",
        );
        let p = &self.predictor;
        v.range(
            "predictor.mix",
            p.mix,
            0.0,
            1.0,
            "m mixes the integrator (0) and the predictor (1)",
        );
        v.range(
            "predictor.history",
            p.history as f64,
            1.0,
            MAX_HISTORY as f64,
            "n, frames of POL history the filter sees",
        );
        v.range(
            "predictor.training_frames",
            p.training_frames as f64,
            100.0,
            1_000_000.0,
            "l, POL frames the filter is trained on",
        );
        v.range(
            "predictor.alpha_relative",
            p.alpha_relative,
            0.0,
            1e6,
            "α as a fraction of the mean diagonal of D Dᵀ",
        );
        v.range(
            "predictor.horizon_frames",
            p.horizon_frames,
            0.0,
            10.0,
            "τ, frames ahead to predict (0: the loop latency)",
        );
        v.range(
            "predictor.validation_frames",
            p.validation_frames as f64,
            MIN_VALIDATION_FRAMES as f64,
            1_000_000.0,
            "held-out POL frames each new filter must predict better than the pure delay (no filter goes live unvalidated: 0 would turn the check off)",
        );
        v.range(
            "predictor.max_validation_score",
            p.max_validation_score,
            0.01,
            10.0,
            "a new filter is used only if its held-out error is below this fraction of the pure delay's",
        );
        if p.modes > 0 {
            v.range(
                "predictor.modes",
                p.modes as f64,
                1.0,
                100_000.0,
                "the POL's leading EOFs the filter is trained in (0: the actuators' space)",
            );
            if p.compensate_control_law {
                v.push(
                    "predictor.modes",
                    p.modes as f64,
                    "0 with predictor.compensate_control_law = true",
                    "training in modes is open-loop only (the filter predicts x_{k+τ}): set predictor.compensate_control_law = false",
                );
            }
        }
        if p.max_validation_score > 1.0 && !p.allow_worse_than_delay {
            v.push(
                "predictor.max_validation_score",
                p.max_validation_score,
                "≤ 1 (the filter must beat the pure delay), or set predictor.allow_worse_than_delay = true",
                "above 1 a filter that predicts worse than holding the last wavefront goes live, for new and loaded filters alike",
            );
        }
        let sv = &self.supervisor;
        v.range(
            "supervisor.window_frames",
            sv.window_frames as f64,
            20.0,
            100_000.0,
            "frames of the predictor the supervisor averages before it judges (and the bound on how long a degraded loop runs)",
        );
        v.range(
            "supervisor.max_residual_ratio",
            sv.max_residual_ratio,
            1.0,
            10.0,
            "the predictor is reverted when its residual over the window exceeds the shadow integrator's by this factor (below 1 it would revert a predictor that works)",
        );
        v.range(
            "supervisor.max_command_ratio",
            sv.max_command_ratio,
            1.0,
            100.0,
            "the predictor is reverted when its commands' RMS over the window exceeds the shadow integrator's by this factor",
        );
        v.range(
            "supervisor.max_clipped_actuators",
            sv.max_clipped_actuators,
            0.0,
            1000.0,
            "the predictor is reverted when more actuators than this are clipped per frame on average over the window",
        );
        v.range(
            "supervisor.settle_frames",
            sv.settle_frames as f64,
            0.0,
            100_000.0,
            "frames the shadow integrator runs before its residual is trusted (after the start, a lost frame or a change of gain)",
        );
        if p.rebuild_interval_s != 0.0 {
            v.range(
                "predictor.rebuild_interval_s",
                p.rebuild_interval_s,
                0.5,
                86400.0,
                "seconds between filter rebuilds (0: only on request); the paper rebuilt every 1–3 minutes",
            );
        }
        let s = &self.service;
        if s.prefix.is_empty()
            || s.prefix.len() > 64
            || !s
                .prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
        {
            v.push_str(
                "service.prefix",
                &format!("{:?}", s.prefix),
                "1 to 64 letters, digits, '-', '_' or '.'",
                "iceoryx2 service names become file names under /dev/shm",
            );
        }
        let root = &s.iceoryx2_root;
        if !root.starts_with('/')
            || !root.ends_with('/')
            || root.len() > 200
            || root.contains("//")
            || root.split('/').any(|part| part == "..")
            || !root
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "/-_.".contains(c))
        {
            v.push_str(
                "service.iceoryx2_root",
                &format!("{root:?}"),
                "an absolute directory ending in '/', of letters, digits, '-', '_', '.' (default \"/tmp/iceoryx2/\")",
                "every pwfc process and subscriber on this system must use the same directory",
            );
        }
        v.range(
            "service.max_subscribers",
            s.max_subscribers as f64,
            2.0,
            64.0,
            "subscribers per telemetry service, the filter worker included",
        );
        v.range(
            "service.subscriber_buffer_frames",
            s.subscriber_buffer_frames as f64,
            16.0,
            100_000.0,
            "frames a subscriber may fall behind before it loses its oldest",
        );
        v.range(
            "service.history_frames",
            s.history_frames as f64,
            0.0,
            100_000.0,
            "recent frames a late subscriber receives on connecting",
        );
        if s.history_frames > s.subscriber_buffer_frames {
            v.push(
                "service.history_frames",
                s.history_frames as f64,
                &format!(
                    "≤ service.subscriber_buffer_frames = {}",
                    s.subscriber_buffer_frames
                ),
                "a late subscriber's history must fit in its buffer",
            );
        }
        v.range(
            "service.telemetry_ring_frames",
            s.telemetry_ring_frames as f64,
            64.0,
            1_000_000.0,
            "frames between the hard-real-time thread and the telemetry thread",
        );
        v.range(
            "service.camera_buffer_frames",
            s.camera_buffer_frames as f64,
            1.0,
            1000.0,
            "camera frames the pipeline may fall behind before the oldest is lost",
        );
        let rt = &self.realtime;
        if rt.cpu != -1 {
            // The machine's online CPUs, not this process's affinity: an
            // isolated core (isolcpus) or one outside systemd's CPUAffinity=
            // is exactly where the RT thread belongs.
            match online_cpus() {
                Some(online) if rt.cpu < 0 || !online.contains(&(rt.cpu as usize)) => v.push_str(
                    "realtime.cpu",
                    &rt.cpu.to_string(),
                    &format!("an online CPU ({}) or -1", cpu_list_text(&online)),
                    "the hard-real-time thread is pinned to this CPU (-1: do not pin)",
                ),
                Some(_) => {}
                None => v.range(
                    "realtime.cpu",
                    rt.cpu as f64,
                    0.0,
                    1023.0,
                    "the hard-real-time thread is pinned to this CPU (-1: do not pin)",
                ),
            }
        }
        for (key, priority) in [
            ("realtime.sched_fifo_priority", rt.sched_fifo_priority),
            (
                "realtime.camera_sched_fifo_priority",
                rt.camera_sched_fifo_priority,
            ),
        ] {
            v.range(
                key,
                priority as f64,
                0.0,
                99.0,
                "SCHED_FIFO priorities run 1 to 99 (0: normal scheduling)",
            );
        }
        v.range(
            "realtime.status_interval_s",
            rt.status_interval_s,
            0.1,
            3600.0,
            "seconds between status lines",
        );
        self.control_socket.validate(&mut v);
        if !["error", "warn", "info", "debug", "trace"].contains(&self.logging.level.as_str()) {
            v.push_str(
                "logging.level",
                &format!("{:?}", self.logging.level),
                "one of error, warn, info, debug, trace",
                "the level names of tracing",
            );
        }
        let s = &self.sim;
        v.range(
            "sim.samples_per_subaperture",
            s.samples_per_subaperture as f64,
            2.0,
            32.0,
            "phase samples across one subaperture: fewer cannot show a slope, more is slow",
        );
        s.geometry.validate(&mut v);
        if s.after_stall == AfterStall::Burst {
            v.range(
                "sim.grabber_ring_frames",
                s.grabber_ring_frames as f64,
                1.0,
                self.service.camera_buffer_frames as f64,
                "the grabber's ring delivers its frames at once: more than service.camera_buffer_frames would overflow the loop's buffer",
            );
        }
        if s.latency_frames != 0.0 {
            v.range(
                "sim.latency_frames",
                s.latency_frames,
                1.0,
                10.0,
                "the simulated hardware's latency in frames (0: loop.latency_frames)",
            );
        }
        if s.pupil.shape == PupilShape::Circular {
            v.range(
                "sim.pupil.circular_diameter_m",
                s.pupil.circular_diameter_m,
                1.0,
                11.25,
                "the 20×20 lenslet array spans 11.25 m on the primary",
            );
            v.range(
                "sim.pupil.circular_obscuration_m",
                s.pupil.circular_obscuration_m,
                0.0,
                0.8 * s.pupil.circular_diameter_m,
                "the obscuration must leave light in the pupil",
            );
        }
        let t = &s.turbulence;
        v.range(
            "sim.turbulence.r0_m",
            t.r0_m,
            0.02,
            2.0,
            "Fried parameter at 500 nm; Maunakea is 0.1–0.3 m",
        );
        v.range(
            "sim.turbulence.l0_m",
            t.l0_m,
            1.0,
            1000.0,
            "outer scale of the von Kármán spectrum",
        );
        v.range(
            "sim.turbulence.single_layer_wind_m_s",
            t.single_layer_wind_m_s,
            0.0,
            100.0,
            "wind speed of the single layer",
        );
        let layers = match t.profile {
            Profile::Kaon303 => 7,
            Profile::Single => 1,
        };
        if !t.wind_directions_deg.is_empty() {
            if t.wind_directions_deg.len() != layers {
                v.push_str(
                    "sim.turbulence.wind_directions_deg",
                    &format!("{:?}", t.wind_directions_deg),
                    &format!("empty (seeded random) or {layers} angles"),
                    "one direction per layer of the profile",
                );
            }
            if t.wind_directions_deg.iter().any(|d| !d.is_finite()) {
                v.push_str(
                    "sim.turbulence.wind_directions_deg",
                    &format!("{:?}", t.wind_directions_deg),
                    "finite angles in degrees",
                    "a direction must be a number",
                );
            }
        }
        let st = &s.star;
        v.range(
            "sim.star.magnitude_v",
            st.magnitude_v,
            -2.0,
            20.0,
            "V magnitude of the guide star",
        );
        v.range(
            "sim.star.zero_point_photons_per_s_m2",
            st.zero_point_photons_per_s_m2,
            1e6,
            1e13,
            "photons per second per m² from a V = 0 star in the WFS band",
        );
        v.range(
            "sim.star.throughput",
            st.throughput,
            1e-4,
            1.0,
            "telescope, AO bench and dichroic transmission",
        );
        let w = &s.shwfs;
        v.range(
            "sim.shwfs.pixel_scale_arcsec",
            w.pixel_scale_arcsec,
            0.05,
            5.0,
            "arcsec per OCAM2k pixel",
        );
        v.range(
            "sim.shwfs.spot_fwhm_arcsec",
            w.spot_fwhm_arcsec,
            0.05,
            5.0,
            "spot full width at half maximum",
        );
        v.range(
            "sim.shwfs.band_nm[0]",
            w.band_nm[0],
            300.0,
            1100.0,
            "shortest wavelength the WFS detects, nm",
        );
        v.range(
            "sim.shwfs.band_nm[1]",
            w.band_nm[1],
            w.band_nm[0].max(300.0),
            1100.0,
            "longest wavelength the WFS detects, nm (not below the shortest)",
        );
        v.range(
            "sim.shwfs.charge_diffusion_px",
            w.charge_diffusion_px,
            0.0,
            2.0,
            "charge diffusion σ in the OCAM2k, pixels",
        );
        v.range(
            "sim.shwfs.valid_fraction",
            w.valid_fraction,
            0.01,
            1.0,
            "illuminated fraction for a subaperture to be used",
        );
        let cam = &s.camera;
        v.range(
            "sim.camera.em_gain",
            cam.em_gain,
            1.0,
            1000.0,
            "OCAM2k EM gain",
        );
        v.range("sim.camera.qe", cam.qe, 0.01, 1.0, "quantum efficiency");
        v.range(
            "sim.camera.read_noise_e",
            cam.read_noise_e,
            0.0,
            200.0,
            "input-referred read noise",
        );
        v.range(
            "sim.camera.cic_e_per_px",
            cam.cic_e_per_px,
            0.0,
            1.0,
            "clock-induced charge per pixel per frame",
        );
        v.range(
            "sim.camera.dark_e_per_px_s",
            cam.dark_e_per_px_s,
            0.0,
            1e4,
            "dark current",
        );
        v.range(
            "sim.camera.bias_adu",
            cam.bias_adu,
            0.0,
            8000.0,
            "bias level",
        );
        v.range(
            "sim.camera.e_per_adu",
            cam.e_per_adu,
            0.1,
            1000.0,
            "output electrons per ADU",
        );
        v.range(
            "sim.camera.bits",
            cam.bits as f64,
            8.0,
            16.0,
            "ADC depth; frames are u16",
        );
        let dm = &s.dm;
        v.range(
            "sim.dm.coupling",
            dm.coupling,
            0.01,
            0.6,
            "influence of an actuator at its neighbour",
        );
        v.range(
            "sim.dm.stroke_nm",
            dm.stroke_nm,
            100.0,
            20000.0,
            "largest command in nm of wavefront (twice the surface)",
        );
        v.range(
            "sim.dm.tt_stroke_mas",
            dm.tt_stroke_mas,
            10.0,
            100000.0,
            "tip/tilt mirror range in milliarcsec of tilt",
        );
        v.range(
            "sim.dm.observing_gain",
            dm.observing_gain,
            0.5,
            1.5,
            "the DM's response while observing over its response at calibration; 1 = as calibrated",
        );
        v.problems
    }
}

#[derive(Default)]
pub(crate) struct Validator {
    problems: Vec<Problem>,
}

impl Validator {
    pub(crate) fn range(&mut self, key: &str, value: f64, lo: f64, hi: f64, why: &str) {
        if !(value.is_finite() && value >= lo && value <= hi) {
            self.push(key, value, &format!("{lo} ≤ {key} ≤ {hi}"), why);
        }
    }
    pub(crate) fn push(&mut self, key: &str, value: f64, allowed: &str, why: &str) {
        self.push_str(key, &value.to_string(), allowed, why)
    }
    pub(crate) fn push_str(&mut self, key: &str, value: &str, allowed: &str, why: &str) {
        self.problems.push(Problem {
            key: key.into(),
            value: value.into(),
            allowed: allowed.into(),
            why: why.into(),
        });
    }
}

/// `section.key` in a serialised configuration.
fn lookup(table: &toml::Table, key: &str) -> Option<toml::Value> {
    let (section, name) = key.split_once('.')?;
    table.get(section)?.get(name).cloned()
}

/// Keys an earlier pwfc read, and what replaced them: a config file or a
/// `--set` that still names one is told what to write instead.
const RETIRED_KEYS: &[(&str, &str)] = &[
    (
        "realtime.half_precision_gain",
        "renamed on 2026-12-17: write realtime.gain_precision = \"f32\", \"f16\" or \"bf16\" (false was \"f32\", true \"f16\"; the default is now \"bf16\")",
    ),
    (
        "sim.drop_frames_after_stall",
        "replaced on 2026-12-21: write sim.after_stall = \"burst\", \"drop\" or \"pause\" (true was \"drop\", false \"pause\"; the default is now \"burst\")",
    ),
];

/// serde's message for an unknown field, with what replaced it if it is a
/// retired key (serde names the field without its section).
fn with_retired_hint(message: &str) -> String {
    let hint = RETIRED_KEYS.iter().find(|(key, _)| {
        let field = key.rsplit('.').next().unwrap_or(key);
        message.contains(&format!("unknown field `{field}`"))
    });
    match hint {
        Some((key, what)) => format!("{key} was {what}"),
        None => message.to_string(),
    }
}

fn syntax_error(text: &str, source: &str, e: &toml::de::Error) -> ConfigError {
    let (line, column) = match e.span() {
        Some(span) => line_column(text, span.start),
        None => (1, 1),
    };
    ConfigError::Syntax {
        source: source.to_string(),
        line,
        column,
        message: with_retired_hint(e.message().trim()),
    }
}

/// 1-based line and column (in characters) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), ConfigError> {
    let err = |message: &str| ConfigError::Override {
        assignment: assignment.to_string(),
        message: message.to_string(),
    };
    let (path, raw) = assignment
        .split_once('=')
        .ok_or_else(|| err("no '=' in the assignment"))?;
    let path: Vec<&str> = path.trim().split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(err("empty key"));
    }
    let raw = raw.trim();
    // A bare word that is not TOML (sky, kaon303) is taken as a string.
    let value = format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let (last, parents) = path.split_last().expect("non-empty path");
    let mut cursor = table;
    for part in parents {
        let entry = cursor
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cursor = entry
            .as_table_mut()
            .ok_or_else(|| err(&format!("`{part}` is a value, not a section")))?;
    }
    cursor.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests;
