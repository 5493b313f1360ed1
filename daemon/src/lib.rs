//! The pwfcd daemon as a library: the service and its threads, the
//! recorder, the unpaced simulations and experiments. `main.rs` is the
//! command line over it; the tests drive it directly.

pub mod aot;
pub mod benchmark;
pub mod client;
pub mod clock;
pub mod experiment;
pub mod filter_file;
pub mod fits;
pub mod outputs;
pub mod plots;
pub mod realtime;
pub mod record;
pub mod service;
pub mod summary;
