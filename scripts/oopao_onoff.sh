#!/usr/bin/env bash
# The predictor against OOPAO: the OOPAO bridge (examples/python/oopao_bridge.py)
# as the hardware, pwfcd on it in lock-step, and the paper's on/off experiment
# (pwfcctl experiment onoff) once a filter has validated. Not part of the test
# suite: at OOPAO's ≈ 30 frames a second on a 2-core VM the training window
# alone takes minutes.
#
#   bash scripts/oopao_onoff.sh OUT [--set KEY=VALUE …]
#
# OUT gets the on/off report (summary.md, timeseries.png, histogram.png, the
# per-frame data), the daemon's and the bridge's logs, and bridge.json (OOPAO's
# own truth over the last frames). The windows (training 12 000 frames,
# validation 2 000) and the blocks (4 × 90 s) suit ≈ 30 frames a second; extra
# --set arguments go to pwfcd, and $BRIDGE_ARGS to the bridge (e.g.
# BRIDGE_ARGS="--rate-hz 250" for OOPAO's time at 250 Hz). Needs the tests' Python environment
# (bash scripts/test.sh makes target/test-venv) and a release build.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:?usage: bash scripts/oopao_onoff.sh OUT [--set KEY=VALUE …]}"
shift
VENV="${PWFC_TEST_VENV:-$PWD/target/test-venv}"
[ -x "$VENV/bin/python3" ] || { echo "no $VENV: run bash scripts/test.sh once (it installs oopao there)" >&2; exit 1; }
[ -x target/release/pwfcd ] || cargo build --release --bins
mkdir -p "$OUT"
PREFIX="oopao-$$"
# OOPAO on one core (its FFTs and numba would take both), the loop and the
# filter worker on the other.
OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \
"$VENV/bin/python3" examples/python/oopao_bridge.py --prefix "$PREFIX" --last 3000 ${BRIDGE_ARGS:-} \
    > "$OUT/bridge.json" 2> "$OUT/bridge.log" &
BRIDGE=$!
DAEMON=""
cleanup() {
    [ -n "$DAEMON" ] && kill -TERM "$DAEMON" 2>/dev/null || true
    kill -TERM "$BRIDGE" 2>/dev/null || true
    wait 2>/dev/null || true
}
trap cleanup EXIT
for _ in $(seq 1 900); do
    grep -q "OOPAO bridge publishing" "$OUT/bridge.log" && break
    kill -0 "$BRIDGE" 2>/dev/null || { cat "$OUT/bridge.log" >&2; exit 1; }
    sleep 0.2
done
./target/release/pwfcd --set "service.prefix=$PREFIX" --set service.hardware=external \
    --set loop.latency_frames=1 --set reconstructor.frames_per_poke=4 \
    --set predictor.training_frames=12000 --set predictor.validation_frames=2000 \
    --set predictor.rebuild_interval_s=60 "$@" run 2> "$OUT/pwfcd.log" &
DAEMON=$!
echo "OOPAO and pwfcd started (prefix $PREFIX): calibrating through OOPAO (minutes)" >&2
until ./target/release/pwfcctl --prefix "$PREFIX" status > /dev/null 2>&1; do
    kill -0 "$DAEMON" 2>/dev/null || { tail -20 "$OUT/pwfcd.log" >&2; exit 1; }
    sleep 2
done
echo "loop closed; the on/off begins once a filter validates (pwfcctl --prefix $PREFIX status)" >&2
./target/release/pwfcctl --prefix "$PREFIX" experiment onoff --out "$OUT/onoff" \
    --blocks 4 --block-seconds 90 --wait-filter 3600
kill -TERM "$BRIDGE"
wait "$BRIDGE" || true
cat "$OUT/bridge.json"
