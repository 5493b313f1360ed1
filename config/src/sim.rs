//! `[sim]` and its subsections: the simulated Keck-II (or HAKA) — the
//! geometry, the pupil, the atmosphere, the star, the SHWFS, the OCAM2k
//! camera and the DM.

use crate::Validator;
use serde::{Deserialize, Serialize};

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

    pub(crate) fn validate(&self, v: &mut Validator) {
        v.range(
            "sim.geometry.subapertures",
            self.subapertures as f64,
            2.0,
            protocol::services::MAX_LENSLETS_ACROSS as f64,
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
    /// Every layer's wind speed times this (the grid's ×0.5, ×1, ×2).
    pub wind_scale: f64,
}

impl Default for TurbulenceConfig {
    fn default() -> Self {
        TurbulenceConfig {
            profile: Profile::Kaon303,
            r0_m: 0.20,
            l0_m: 20.0,
            single_layer_wind_m_s: 10.0,
            wind_directions_deg: Vec::new(),
            wind_scale: 1.0,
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

impl SimConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let s = self;
        v.range(
            "sim.samples_per_subaperture",
            s.samples_per_subaperture as f64,
            2.0,
            32.0,
            "phase samples across one subaperture: fewer cannot show a slope, more is slow",
        );
        s.geometry.validate(v);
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
        v.range(
            "sim.turbulence.wind_scale",
            t.wind_scale,
            0.05,
            10.0,
            "every layer's wind speed is multiplied by it",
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
    }
}
