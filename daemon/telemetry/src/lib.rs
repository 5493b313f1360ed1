//! pwfc's telemetry on disk: what `pwfcd record` writes from the TRS
//! services (FITS binary tables or numpy structured arrays, one row type per
//! service, and the AOT 2.0.0 file), the filter files `pwfcd train` and the
//! control socket's `save-filter` write, and the POL readers training takes
//! its data from.
//!
//! Modules, each importing only those listed before it: [`fits`] (growing
//! FITS tables over cfitsio), [`aot`], [`inputs`] (how given files are
//! read; how they are written is `plumbing::outputs`), [`npy`], [`rows`] (the row types),
//! [`pol`] (POL recordings as training records), [`filter_file`],
//! [`record`] (the recorder).
//!
//! It must never lose a frame it was given without saying so (gaps are
//! counted in recording.json and the GAPS tables), never leave a file a
//! crash makes unreadable (FITS is flushed every half second), and never
//! touch the loop: it only subscribes.

pub mod aot;
pub mod filter_file;
pub mod fits;
pub mod inputs;
pub mod npy;
pub mod package;
pub mod pol;
pub mod record;
pub mod rows;
