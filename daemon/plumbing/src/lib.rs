//! The ground floor every pwfc process stands on: the iceoryx2 plumbing
//! ([`iox`]: nodes, services with pwfc's quality of service, the start-up
//! checks and the shared-memory footprint), the one answer to signals
//! ([`signals`]), the control socket's client ([`client`]) and the one
//! rule for every file pwfc writes ([`outputs`]: recordings, filters,
//! reports and figures alike).
//!
//! It must never know the pipeline, the simulator or faer: pwfcctl, the
//! recorder and the daemon all link it, and it stays small enough for a
//! camera driver to link too. It holds no policy of its own beyond the
//! rules stated in [`iox`] (one publisher per service, a slow subscriber
//! loses its oldest samples, the publisher never waits).

pub mod client;
pub mod iox;
pub mod outputs;
pub mod signals;
