"""Headless Debian chromium through selenium + chromium-driver, for the dashboard's browser tests.

No selenium-manager download (the network is closed): the driver path is passed explicitly and
``SE_OFFLINE`` is set.  Every browser gets a fresh ``--user-data-dir`` in a temporary folder and is quit
(its chromedriver process stopped by selenium) when the context ends.

    with chromium(width=1280, height=900) as driver:
        driver.get(url)
        ...
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
SCREENSHOTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "screenshots"


def missing_reason() -> str | None:
    """Why browser tests cannot run here (None when they can)."""
    for exe in (CHROMIUM, CHROMEDRIVER):
        if not os.path.exists(exe):
            return f"{exe} is missing (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install selenium)"
    return None


@contextlib.contextmanager
def chromium(width: int = 1280, height: int = 900, mobile: bool = False) -> Iterator["object"]:
    """A headless chromium WebDriver with a window of ``width`` x ``height`` CSS pixels."""
    os.environ.setdefault("SE_OFFLINE", "true")      # selenium-manager must never try to download
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="helix-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--no-first-run", "--no-default-browser-check", "--disable-extensions",
              "--disable-features=Translate,MediaRouter", "--password-store=basic",
              f"--user-data-dir={profile}", f"--window-size={width},{height}"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=CHROMEDRIVER, log_output=os.devnull)
    driver = webdriver.Chrome(service=service, options=opts)
    try:
        if mobile:
            # emulate the phone's viewport exactly (the window size includes no browser chrome in headless)
            driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
                "width": width, "height": height, "deviceScaleFactor": 3, "mobile": True})
        else:
            driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
                "width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        yield driver
    finally:
        try:
            driver.quit()
        finally:
            shutil.rmtree(profile, ignore_errors=True)


def wait_for(cond: Callable[[], object], timeout: float = 10.0, interval: float = 0.1, what: str = "condition"):
    """Poll ``cond()`` until it returns something truthy (returned); on timeout raise with ``what``."""
    deadline = time.monotonic() + timeout
    last_exc = None
    while time.monotonic() < deadline:
        try:
            v = cond()
            if v:
                return v
        except Exception as e:  # element not there yet, stale, ...
            last_exc = e
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}" + (f" (last error: {last_exc})" if last_exc else ""))


def screenshot(driver, name: str) -> Path:
    """Save a PNG of the page into ``test-artifacts/screenshots/<name>.png`` and return its path."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


def console_errors(driver) -> list[str]:
    """SEVERE entries of the page's console log (JS exceptions, failed loads) since the last call.

    Raises RuntimeError when the log cannot be read: an empty list must mean "no errors", never "could
    not look" (a test asserting ``not console_errors(d)`` would then pass on any page)."""
    try:
        entries = driver.get_log("browser")
    except Exception as e:
        raise RuntimeError(f"cannot read the browser's console log ({type(e).__name__}: {e}); the driver needs "
                           f"the capability goog:loggingPrefs = {{'browser': 'ALL'}}") from e
    if not isinstance(entries, list):
        raise RuntimeError(f"the browser's console log is a {type(entries).__name__}, not a list of entries")
    return [e["message"] for e in entries if e.get("level") == "SEVERE"]


def text(driver, element_id: str) -> str:
    return driver.execute_script("const e = document.getElementById(arguments[0]); return e ? e.textContent : null;",
                                 element_id)


def visible(driver, element_id: str) -> bool:
    return bool(driver.execute_script(
        "const e = document.getElementById(arguments[0]); if (!e) return false;"
        "const r = e.getBoundingClientRect(); return !e.closest('[hidden]') && r.width > 0 && r.height > 0;",
        element_id))


def horizontal_overflow(driver) -> list[str]:
    """Elements (tag#id.class) whose right edge goes past the viewport, plus 'document' if the page scrolls sideways."""
    return driver.execute_script("""
        const vw = document.documentElement.clientWidth, out = [];
        if (document.documentElement.scrollWidth > vw + 1) out.push('document scrollWidth ' +
            document.documentElement.scrollWidth + ' > ' + vw);
        for (const e of document.querySelectorAll('body *')) {
          if (e.closest('[hidden]') || e.closest('.table-wrap') && e.tagName !== 'DIV' || e.tagName === 'DIALOG') continue;
          const r = e.getBoundingClientRect();
          if (r.width > 0 && r.right > vw + 1) out.push(e.tagName.toLowerCase() + (e.id ? '#' + e.id : '') +
              (e.className && typeof e.className === 'string' ? '.' + e.className.split(' ').join('.') : '') +
              ' right=' + Math.round(r.right));
        }
        return out.slice(0, 20);
    """)
