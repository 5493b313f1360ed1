#!/usr/bin/env bash
# The test suite: every unit, physics and end-to-end test, in release mode
# (the physics tests simulate tens of thousands of frames).
# Needs the Rust toolchain and Python 3 with pip and venv; installs the
# Python packages the recording tests open files with, the Python examples
# (subscriber, hardware SDK) and the browser test use
# (tests/python/requirements.txt) into target/test-venv, and Debian's
# chromium and chromium-driver for the browser test, iproute2 and openssl
# for the link's (apt, as root or by sudo).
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
# The link's tests (tests/tests/link.rs) make two hosts of network
# namespaces with iproute2's ip and their certificates with openssl.
if ! command -v ip >/dev/null || ! command -v openssl >/dev/null; then
    echo "installing Debian's iproute2 and openssl (the link's tests, tests/tests/link.rs)" >&2
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq iproute2 openssl >/dev/null
fi
# The tests' Python packages live in a virtual environment of their own
# (target/test-venv), not in the system's: OOPAO and the recording checks
# pull in numba, scipy and the rest at pinned versions. Installed once, and
# again whenever tests/python/requirements.txt changes.
VENV="${PWFC_TEST_VENV:-$PWD/target/test-venv}"
if [ ! -x "$VENV/bin/python3" ]; then
    echo "creating the tests' Python environment in $VENV" >&2
    if ! python3 -m venv "$VENV" 2>/dev/null; then
        echo "python3 -m venv failed: installing Debian's python3-venv" >&2
        SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
        $SUDO apt-get update -qq
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv >/dev/null
        rm -rf "$VENV"
        python3 -m venv "$VENV"
    fi
fi
WANT="$(sha256sum tests/python/requirements.txt | cut -d' ' -f1)"
if [ "$(cat "$VENV/.requirements.sha256" 2>/dev/null)" != "$WANT" ]; then
    echo "installing the tests' Python packages (tests/python/requirements.txt) into $VENV" >&2
    "$VENV/bin/python3" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
    echo "$WANT" > "$VENV/.requirements.sha256"
fi
# Every `python3` the tests start is the environment's.
export PATH="$VENV/bin:$PATH"
python3 scripts/module_graph.py --check
cargo build --release --workspace --bins
cargo test --release --workspace -- --test-threads 2 "$@"
