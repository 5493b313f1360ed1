//! The pwfc real-time controller: start-up calibration and the
//! hard-real-time step. The step is a pure function of its preallocated
//! state, so the same code runs paced (the service), unpaced (batch runs)
//! and in tests.
//!
//! What it must never do: allocate, lock, log, format or do I/O inside
//! `Pipeline::command`, `complete`, `prepare_next`, `install_gains` or
//! `Gains::prepare`; put a filter in service that failed validation.

pub mod calibration;
pub mod centroid;
pub mod factored;
pub mod filter;
pub mod gain;
pub mod lags;
pub mod law;
pub mod modal;
pub mod modal_gain;
pub mod pipeline;
pub mod predictor;
pub mod runner;
pub mod supervisor;

pub use calibration::Calibration;
pub use law::ControlLaw;
pub use pipeline::Pipeline;
