"""The browser view in a real headless Chromium (Debian's chromium and
chromium-driver), driven by Selenium: the page's mode, residual and frame
rate match `pwfcctl status --json`; the maps update on the daemon's own
grid (349 actuators) and show its slices; the filter's timeline holds the
filter in service; the predictor button is refused without the operator
credential and switches the daemon with it; maps at HAKA's size (2 724
actuators) are drawn and timed; a screenshot.

Usage: browser_test.py URL PWFCCTL SOCKET TOKEN SCREENSHOT
Prints one JSON line of what it measured; exits non-zero on a failed check.
"""

import json
import subprocess
import sys
import time

from selenium.webdriver.common.by import By

import chromium

url, pwfcctl, socket, token, screenshot = sys.argv[1:6]


def status():
    out = subprocess.run(
        [pwfcctl, "--socket", socket, "--json", "status"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out)


def wait(what, predicate, seconds=20.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


driver = chromium.driver()
try:
    driver.get(url)
    body = driver.find_element(By.TAG_NAME, "body")
    data = lambda key: body.get_attribute(f"data-{key}")
    # The traces fill from the stream, and the status arrives.
    wait("20 intervals on the trace", lambda: int(data("intervals") or 0) >= 20)
    wait("the status", lambda: data("status-frame") not in (None, "", "undefined"))
    first = int(data("last-frame"))
    wait("the trace to move on", lambda: int(data("last-frame")) > first + 500)
    # The page against pwfcctl, within a second's window: the page shows the
    # status of the last second, so a second that held a catch-up burst (a
    # loaded machine) is followed by another comparison, five at most.
    pairs = []
    for _ in range(5):
        page_mode = driver.find_element(By.ID, "mode").text
        page_residual = float(driver.find_element(By.ID, "residual").text)
        page_rate = float(driver.find_element(By.ID, "rate").text)
        s = status()
        pairs.append((page_mode, s["mode_running"], page_rate, s["frame_rate_hz"],
                      page_residual, s["residual_median_nm"]))
        if (page_mode == s["mode_running"]
                and abs(page_rate - s["frame_rate_hz"]) < 0.1 * s["frame_rate_hz"]
                and abs(page_residual - s["residual_median_nm"]) < 0.25 * s["residual_median_nm"]):
            break
        time.sleep(1.0)
    else:
        raise AssertionError(f"the page and pwfcctl disagree: {pairs}")
    # The predictor button without the credential: refused, nothing changes.
    driver.find_element(By.ID, "predictor").click()
    wait("the refusal", lambda: data("reply") == "refused")
    refusal = driver.find_element(By.ID, "reply").text
    assert "credential" in refusal, refusal
    assert status()["mode_requested"] != "predictor"
    # With it: the daemon switches.
    driver.find_element(By.ID, "token").send_keys(token)
    driver.find_element(By.ID, "predictor").click()
    wait("the switch", lambda: data("reply") == "ok")
    wait("pwfcctl to show the predictor", lambda: status()["mode_requested"] == "predictor", 5.0)
    wait("the page to show the predictor", lambda: data("mode") == "predictor", 5.0)
    # The maps: they update, on the daemon's grid, from its slices.
    wait("the geometry", lambda: data("actuators") == "349")
    seen = int(data("maps") or 0)
    wait("five more sets of maps", lambda: int(data("maps") or 0) >= seen + 5)
    maps = driver.execute_script("return lastMaps;")
    assert len(maps["command_nm"]) == 349 and len(maps["pol_nm"]) == 349, list(maps)
    assert len(maps["slopes_px"]) % 2 == 0 and maps["slopes_px"], "no slopes"
    # The map shows the command: the centre cell's colour is the diverging
    # scale of the centre actuator's value (a flat map would be white).
    painted = driver.execute_script(
        "const c = document.getElementById('map-command').getContext('2d');"
        "const d = c.getImageData(0, 0, 220, 220).data; let n = 0;"
        "for (let k = 0; k < d.length; k += 4) if (!(d[k] === 255 && d[k+1] === 255 && d[k+2] === 255)"
        " && !(d[k] === 238 && d[k+1] === 238 && d[k+2] === 238)) n++; return n;")
    assert painted > 1000, f"the command map has only {painted} coloured pixels"
    command_rms = (sum(v * v for v in maps["command_nm"]) / 349) ** 0.5
    assert command_rms > 1.0, f"the command map is flat ({command_rms} nm RMS) in a closed loop"
    # The timeline holds the filter in service (seen at start or swapped in).
    wait("the filter on the timeline", lambda: int(data("timeline") or 0) >= 1)
    timeline_text = driver.find_element(By.ID, "timeline").text
    assert "filter" in timeline_text, timeline_text
    # The on/off experiment of web.onoff_dir, its summary and its plots.
    wait("the on/off experiment", lambda: data("onoff") == "shown")
    onoff_text = driver.find_element(By.ID, "onoff").text
    assert onoff_text.startswith("# Predictor on/off"), onoff_text[:200]
    wait("the on/off plots to load", lambda: min(driver.execute_script(
        "return [document.getElementById('onoff-ts').naturalWidth, document.getElementById('onoff-hist').naturalWidth];")) > 100)
    map_ms = driver.execute_script("return pwfcMapTimes.slice(-20);")
    # HAKA's size: 2 724 actuators on a 60-across grid and 2 480
    # subapertures, random values, drawn 20 times (the real grids are put
    # back after).
    haka_ms = driver.execute_script(
        "const disk = (n) => { const p = []; for (let y = -40; y <= 40; y++) for (let x = -40; x <= 40; x++) p.push([x, y]);"
        " p.sort((a, b) => (a[0]*a[0] + a[1]*a[1]) - (b[0]*b[0] + b[1]*b[1]) || a[1] - b[1] || a[0] - b[0]); return p.slice(0, n); };"
        "const saved = grids;"
        "const act = disk(2724).map(p => [p[0] * 0.18, p[1] * 0.18]);"
        "const sub = disk(2480).map(p => [(p[0] + 40) * 4, (p[1] + 40) * 4]);"
        "pwfcMakeGrids({geometry: {actuator_positions_m: act, subaperture_origins: sub}, frame_width: 240, frame_height: 240});"
        "const r = () => Array.from({length: 2724}, () => Math.random() * 200 - 100);"
        "const m = {command_nm: r(), pol_nm: r(), residual_nm: r(),"
        " slopes_px: Array.from({length: 4960}, () => Math.random() - 0.5), camera: lastMaps.camera, frames: {}};"
        "const times = []; for (let k = 0; k < 20; k++) times.push(pwfcDrawMaps(m));"
        "const haka = document.body.dataset.actuators; grids = saved; document.body.dataset.actuators = 349;"
        "return {times: times, actuators: haka};")
    assert haka_ms["actuators"] == "2724", haka_ms
    haka_sorted = sorted(haka_ms["times"])
    # Draw time of the trace: frames the page rendered in a second.
    frame_ms = driver.execute_script(
        "const t0 = performance.now(); let n = 0;"
        "return new Promise(r => { function f() { n++; if (performance.now() - t0 < 1000)"
        " requestAnimationFrame(f); else r((performance.now() - t0) / n); } requestAnimationFrame(f); });"
    )
    driver.save_screenshot(screenshot)
    print(json.dumps({
        "page_mode": page_mode, "page_residual_nm": page_residual, "page_rate_hz": page_rate,
        "status_residual_nm": s["residual_median_nm"], "status_rate_hz": s["frame_rate_hz"],
        "refusal": refusal, "frame_ms": frame_ms,
        "keck_map_draw_ms_median": sorted(map_ms)[len(map_ms) // 2] if map_ms else None,
        "haka_map_draw_ms_median": haka_sorted[len(haka_sorted) // 2],
        "haka_map_draw_ms_max": haka_sorted[-1],
        "command_rms_nm": command_rms, "timeline": timeline_text.splitlines()[:3],
    }))
finally:
    driver.quit()
