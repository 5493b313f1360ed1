//! Helpers for the end-to-end tests: find the built `pwfcd` next to the test
//! executable (cargo builds every workspace binary before it runs tests).

use std::path::PathBuf;
use std::process::Command;

pub fn pwfcd_path() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let bin = dir.join("pwfcd");
    assert!(
        bin.exists(),
        "{} not found: build it first with `cargo build --release -p pwfcd` (or run `cargo test --workspace`)",
        bin.display()
    );
    bin
}

pub fn pwfcd() -> Command {
    let mut c = Command::new(pwfcd_path());
    c.env_remove("RUST_LOG");
    c
}
