#!/usr/bin/env bash
# The browser view at HAKA's size, by hand: a daemon on deploy/haka.toml
# (2 724 actuators), its web view, and the page in headless Chromium for
# SECONDS; prints the maps' draw times and the page's frame time as JSON.
# Needs the release binaries, chromium, chromium-driver and selenium
# (scripts/test.sh installs them). Calibrating HAKA takes minutes here.
# Usage: bash scripts/web_haka.sh [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_EACH=${1:-20}
BIN=./target/release
PREFIX="haka-view-$$"
DIR=$(mktemp -d)
SOCK="$DIR/pwfcd.sock"
trap 'kill $(jobs -p) 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$DIR"' EXIT
"$BIN/pwfcd" --config deploy/haka.toml --set service.prefix="$PREFIX" --set control.socket="$SOCK" run > "$DIR/daemon.log" 2>&1 &
until grep -q "loop closed" "$DIR/daemon.log"; do sleep 1; done
"$BIN/pwfcd" --config deploy/haka.toml --set service.prefix="$PREFIX" --set control.socket="$SOCK" web --bind 127.0.0.1:0 > "$DIR/web.log" 2>&1 &
until grep -q "following the TRS slices" "$DIR/web.log"; do sleep 0.2; done
URL=$(grep -o 'http://127.0.0.1:[0-9]*/' "$DIR/web.log" | head -1)
python3 - "$URL" "$SECONDS_EACH" <<'PY'
import json, sys, time
sys.path.insert(0, "tests/python")
import chromium
url, seconds = sys.argv[1], float(sys.argv[2])
d = chromium.driver()
try:
    d.get(url)
    t0 = time.monotonic()
    while d.execute_script("return document.body.dataset.actuators") is None:
        if time.monotonic() - t0 > 60:
            raise SystemExit("no geometry on the page after 60 s")
        time.sleep(0.5)
    d.execute_script("window.pwfcMapTimes.length = 0;")
    maps0 = int(d.execute_script("return document.body.dataset.maps || 0"))
    time.sleep(seconds)
    times = sorted(d.execute_script("return window.pwfcMapTimes.slice();"))
    maps1 = int(d.execute_script("return document.body.dataset.maps || 0"))
    frame_ms = d.execute_script(
        "const t0 = performance.now(); let n = 0;"
        "return new Promise(r => { function f() { n++; if (performance.now() - t0 < 1000)"
        " requestAnimationFrame(f); else r((performance.now() - t0) / n); } requestAnimationFrame(f); });")
    print(json.dumps({
        "actuators": int(d.execute_script("return document.body.dataset.actuators")),
        "seconds": seconds, "maps_received_hz": (maps1 - maps0) / seconds,
        "maps_drawn": len(times),
        "draw_ms_median": times[len(times) // 2] if times else None,
        "draw_ms_max": times[-1] if times else None,
        "page_frame_ms": frame_ms,
    }))
finally:
    d.quit()
PY
