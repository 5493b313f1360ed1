"""The browser view in a real headless Chromium (Debian's chromium and
chromium-driver), driven by Selenium: the page's mode, residual and frame
rate match `pwfcctl status --json`; the predictor button is refused without
the operator credential and switches the daemon with it; a screenshot.

Usage: browser_test.py URL PWFCCTL SOCKET TOKEN SCREENSHOT
Prints one JSON line of what it measured; exits non-zero on a failed check.
"""

import json
import subprocess
import sys
import time

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By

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


options = webdriver.ChromeOptions()
options.binary_location = "/usr/bin/chromium"
for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1300,900"):
    options.add_argument(a)
driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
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
    }))
finally:
    driver.quit()
