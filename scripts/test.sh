#!/usr/bin/env bash
# The test suite: every unit, physics and end-to-end test, in release mode
# (the physics tests simulate tens of thousands of frames).
# Needs the Rust toolchain and Python 3 with pip; installs the Python
# packages the recording tests open files with, the Python subscriber example
# and the browser test use (tests/python/requirements.txt), and Debian's
# chromium and chromium-driver for the browser test (apt, as root or by sudo).
set -euo pipefail
cd "$(dirname "$0")/.."
command -v cargo >/dev/null || { echo "cargo not found: install Rust (https://rustup.rs)" >&2; exit 1; }
command -v python3 >/dev/null || { echo "python3 not found: install Python 3 (apt install python3 python3-pip)" >&2; exit 1; }
# The browser test drives Debian's Chromium through its chromedriver.
if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then
    echo "installing Debian's chromium and chromium-driver (the browser test, tests/tests/web.rs)" >&2
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium chromium-driver >/dev/null
fi
if ! python3 -c "import astropy, numpy, iceoryx2, aotpy, selenium" 2>/dev/null; then
    echo "installing the tests' Python packages (tests/python/requirements.txt)" >&2
    python3 -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
fi
python3 scripts/module_graph.py --check
cargo build --release --workspace --bins
cargo test --release --workspace -- --test-threads 2 "$@"
