#!/usr/bin/env bash
# The test suite: every unit, physics and end-to-end test, in release mode
# (the physics tests simulate tens of thousands of frames).
# Needs only the Rust toolchain; nothing else to install.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 1; }
cargo build --release --workspace --bins
cargo test --release --workspace -- --test-threads 2 "$@"
