#!/usr/bin/env bash
# The test suite: every unit, physics and end-to-end test, in release mode
# (the physics tests simulate tens of thousands of frames).
# Needs the Rust toolchain and Python 3 with pip; installs the Python
# packages the recording tests open files with and the Python subscriber example
# uses (tests/python/requirements.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 not found: install Python 3 (apt install python3 python3-pip)" >&2; exit 1; }
if ! python3 -c "import astropy, numpy, iceoryx2, aotpy" 2>/dev/null; then
    echo "installing the tests' Python packages (tests/python/requirements.txt)" >&2
    python3 -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi
python3 scripts/module_graph.py --check
cargo build --release --workspace --bins
cargo test --release --workspace -- --test-threads 2 "$@"
