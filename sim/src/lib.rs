//! The simulated Keck-II AO hardware, a chain of small physical parts as in
//! HCIPy: atmosphere → pupil → (DM, tip/tilt mirror after the loop latency)
//! → SHWFS → OCAM2k. [`SimulatedAo`] puts them behind the
//! [`protocol::hardware::AoHardware`] trait.
//!
//! What it must never do: be called by the pipeline except through
//! `AoHardware`, or let the pipeline see its truth except as the
//! `TruthMetrics` a real camera leaves at zero.

pub mod atmosphere;
pub mod camera;
pub mod dm;
pub mod pupil;
pub mod random;
pub mod screen;
pub mod shwfs;
pub mod spot;
pub mod system;
pub mod theory;
pub mod turbulence;

pub use system::SimulatedAo;
