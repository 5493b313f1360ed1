#!/usr/bin/env bash
# 20 viewers of the web view for 60 s against none, in one run on one
# daemon: the loop's deadline misses and lost frames in each minute, and the
# web view's CPU time. Prints a table and one JSON line. Needs the release
# binaries (cargo build --release --workspace --bins) and curl.
# Usage: bash scripts/web_viewers.sh [VIEWERS] [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
VIEWERS=${1:-20}
SECONDS_EACH=${2:-60}
BIN=./target/release
PREFIX="viewers-$$"
DIR=$(mktemp -d)
SOCK="$DIR/pwfcd.sock"
trap 'kill $(jobs -p) 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$DIR"' EXIT
"$BIN/pwfcd" --set service.prefix="$PREFIX" --set control.socket="$SOCK" run > "$DIR/daemon.log" 2>&1 &
until grep -q "loop closed" "$DIR/daemon.log"; do sleep 0.2; done
"$BIN/pwfcd" --set service.prefix="$PREFIX" --set control.socket="$SOCK" web --bind 127.0.0.1:0 > "$DIR/web.log" 2>&1 &
WEB=$!
until grep -q "following the metrics" "$DIR/web.log"; do sleep 0.2; done
URL=$(grep -o 'http://127.0.0.1:[0-9]*/' "$DIR/web.log" | head -1)
counts() { "$BIN/pwfcctl" --socket "$SOCK" --json status | python3 -c 'import json,sys; s=json.load(sys.stdin); print(s["deadline_misses"], s["frames_lost"])'; }
cpu() { awk '{print $14 + $15}' "/proc/$WEB/stat"; }
TICK=$(getconf CLK_TCK)
sleep 5
read -r m0 l0 < <(counts); c0=$(cpu)
sleep "$SECONDS_EACH"
read -r m1 l1 < <(counts); c1=$(cpu)
for _ in $(seq "$VIEWERS"); do curl -sN "${URL}api/events" > /dev/null & done
( while true; do curl -s "${URL}api/status" > /dev/null; curl -s "${URL}api/trace" > /dev/null; sleep 1; done ) &
sleep 2
read -r m2 l2 < <(counts); c2=$(cpu)
sleep "$SECONDS_EACH"
read -r m3 l3 < <(counts); c3=$(cpu)
python3 - "$m0" "$l0" "$c0" "$m1" "$l1" "$c1" "$m2" "$l2" "$c2" "$m3" "$l3" "$c3" "$TICK" "$VIEWERS" "$SECONDS_EACH" <<'PY'
import json, sys
m0, l0, c0, m1, l1, c1, m2, l2, c2, m3, l3, c3, tick, viewers, secs = map(float, sys.argv[1:])
none = {"misses": m1 - m0, "lost": l1 - l0, "web_cpu_percent": 100 * (c1 - c0) / tick / secs}
some = {"misses": m3 - m2, "lost": l3 - l2, "web_cpu_percent": 100 * (c3 - c2) / tick / secs}
print(f"| viewers | seconds | deadline misses | lost frames | web view CPU (% of one core) |")
print(f"|---|---|---|---|---|")
print(f"| 0 | {secs:.0f} | {none['misses']:.0f} | {none['lost']:.0f} | {none['web_cpu_percent']:.1f} |")
print(f"| {viewers:.0f} | {secs:.0f} | {some['misses']:.0f} | {some['lost']:.0f} | {some['web_cpu_percent']:.1f} |")
print(json.dumps({"viewers": viewers, "seconds": secs, "none": none, "with_viewers": some}))
PY
