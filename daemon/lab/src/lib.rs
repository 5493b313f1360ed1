//! pwfc's laboratory: the step run unpaced on the simulator and what is
//! measured with it. [`simulate`] is `pwfcd simulate` and `pwfcd train`;
//! [`experiment`] the paper's on/off experiment and the parameter scans;
//! [`benchmark`] the service at Keck size on a replayed camera.
//!
//! It must never be on the service's path: the daemon that runs the loop
//! starts nothing here (the benchmark starts the service the way systemd
//! does, through [`service::run_with`]).

pub mod benchmark;
pub mod experiment;
pub mod simulate;
