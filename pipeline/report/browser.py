"""Open a report in real headless Chromium (Debian's ``chromium`` + ``chromium-driver``, driven by
selenium) and check what a reader would see: every image decoded, nothing logged to the console.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
DRIVERS = ("chromedriver", "chromium-driver")


@dataclass
class PageCheck:
    """What the browser saw: images (total, and the alt text of any with naturalWidth 0), console
    messages of level SEVERE, the page's full height in CSS pixels, and the screenshot written."""

    images: int
    broken: list[str] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    height: int = 0
    screenshot: str | None = None

    @property
    def ok(self) -> bool:
        return self.images > 0 and not self.broken and not self.console_errors


def find_browser() -> tuple[str, str] | None:
    """(browser binary, chromedriver binary) found on PATH (or /usr/lib/chromium), else None."""
    browser = next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
    driver = next((shutil.which(d) for d in DRIVERS if shutil.which(d)), None)
    if driver is None and os.path.exists("/usr/lib/chromium/chromedriver"):
        driver = "/usr/lib/chromium/chromedriver"
    return (browser, driver) if browser and driver else None


def check_page(html_path: str, screenshot: str | None = None, width: int = 1400, max_height: int = 16000) -> PageCheck:
    """Load ``html_path`` from disk in headless Chromium (network off) and check it; optionally save
    a full-page PNG screenshot (at most ``max_height`` pixels tall).

    Raises FileNotFoundError when no Chromium with its driver is installed.
    """
    found = find_browser()
    if found is None:
        raise FileNotFoundError("no headless Chromium found: install Debian's `chromium` and `chromium-driver` "
                           "(`make browser`)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = found[0]
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},1000", "--hide-scrollbars", "--proxy-server=127.0.0.1:9",
                "--proxy-bypass-list=<-loopback>"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=found[1]), options=options)
    try:
        driver.get(Path(html_path).resolve().as_uri())
        info = driver.execute_script(
            "const imgs = Array.from(document.images);"
            "return {n: imgs.length, broken: imgs.filter(i => !i.complete || i.naturalWidth === 0).map(i => i.alt),"
            " height: Math.ceil(document.documentElement.scrollHeight)};")
        errors = [e["message"] for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
        check = PageCheck(images=int(info["n"]), broken=list(info["broken"]), console_errors=errors,
                          height=int(info["height"]))
        if screenshot:
            driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {  # the whole page as the viewport
                "width": width, "height": min(check.height, max_height), "deviceScaleFactor": 1, "mobile": False})
            os.makedirs(os.path.dirname(os.path.abspath(screenshot)), exist_ok=True)
            driver.save_screenshot(screenshot)
            check.screenshot = screenshot
        return check
    finally:
        driver.quit()
