"""Debian's headless Chromium through its chromedriver, as the browser test
and scripts/web_haka.sh drive it (scripts/test.sh installs both)."""

from selenium import webdriver
from selenium.webdriver.chrome.service import Service


def driver(window="1300,1900"):
    """A headless Chromium with a window of `window` pixels (w,h)."""
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", f"--window-size={window}"):
        options.add_argument(a)
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
