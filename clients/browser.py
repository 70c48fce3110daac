"""A headless Chromium on a page (Selenium with Debian's ``chromium`` and ``chromium-driver``), for
the dashboard's browser test and benchmark: the page as an operator's browser would run it,
WebGL included (SwiftShader, in software).

    with headless_chromium("http://127.0.0.1:8080") as driver:
        driver.save_screenshot("out/dashboard.png")
"""

from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from whleaper.errors import WhleaperError

INSTALL_HINT = "apt-get install chromium chromium-driver (Debian), and pip install selenium"


class BrowserNotFoundError(WhleaperError):
    """No Chromium, chromedriver or Selenium here."""


def find_chromium() -> tuple[str, str]:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        missing = [name for name, path in (("chromium", browser), ("chromedriver", driver)) if path is None]
        raise BrowserNotFoundError(f"{' and '.join(missing)} not found: {INSTALL_HINT}")
    return browser, driver


@contextmanager
def headless_chromium(url: str, width: int = 1400, height: int = 1000, nice: int = 19,
                      cpus: frozenset[int] | None = None):
    """``nice``: the browser's scheduling niceness. The page renders its 3D view in software here
    (SwiftShader) at the display's frame rate, which on a small machine would take the cores from
    the control loop; niced, it gets what the loop leaves, but it still delays the loop's wake-ups
    (p99 3.8 ms on 2 cores). ``cpus``: run every browser process on these CPUs only (``taskset``),
    e.g. :func:`services.processes.other_cpus` of a stack with ``control_cpus``."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise BrowserNotFoundError(f"selenium not installed: {INSTALL_HINT}") from None
    browser, driver_path = find_chromium()
    wrapper_dir = tempfile.TemporaryDirectory(prefix="whleaper-chromium-")
    wrapper = Path(wrapper_dir.name) / "chromium"
    # Chromium raises its own display threads' priority where it may (as root it may): without
    # CAP_SYS_NICE it cannot, and the niceness holds for all its processes.
    setpriv = shutil.which("setpriv")
    drop = f'"{setpriv}" --bounding-set -sys_nice --inh-caps -sys_nice ' if setpriv and os.geteuid() == 0 else ""
    pin = ""
    if cpus is not None:
        taskset = shutil.which("taskset")
        if taskset is None:
            raise BrowserNotFoundError("taskset not found (util-linux): needed to keep the browser off the control CPUs")
        from services.processes import format_cpus
        pin = f'"{taskset}" -c {format_cpus(cpus)} '
    wrapper.write_text(f'#!/bin/sh\nexec {pin}{drop}nice -n {int(nice)} "{browser}" "$@"\n')
    wrapper.chmod(0o755)
    options = webdriver.ChromeOptions()
    options.binary_location = str(wrapper)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    try:
        driver.get(url)
        yield driver
    finally:
        driver.quit()
        wrapper_dir.cleanup()
