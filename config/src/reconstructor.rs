//! `[reconstructor]`: how calibration pokes the DM and inverts the
//! interaction matrix.

use crate::Validator;
use serde::{Deserialize, Serialize};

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

impl ReconstructorConfig {
    pub(crate) fn validate(&self, v: &mut Validator) {
        let r = self;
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
    }
}
