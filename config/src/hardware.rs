//! `[hardware]`: the hardware backend (the simulator).

use serde::{Deserialize, Serialize};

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
