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
import threading
from collections import defaultdict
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


def process_tree(root: int) -> list[int]:
    """``root`` and every process descended from it (Linux ``/proc``)."""
    children: dict[int, list[int]] = defaultdict(list)
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    stat = f.read()
            except OSError:
                continue  # ended
            children[int(stat[stat.rindex(")") + 2:].split()[1])].append(int(entry))
    tree, todo = [], [root]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo.extend(children.get(pid, ()))
    return tree


def tree_threads(root: int) -> list[int]:
    """The thread ids of ``root`` and of every process descended from it (Linux ``/proc``)."""
    tids = []
    for pid in process_tree(root):
        try:
            tids.extend(map(int, os.listdir(f"/proc/{pid}/task")))
        except OSError:
            pass  # ended
    return tids


class CpuKeeper(threading.Thread):
    """Keeps every thread of a process tree on ``cpus``, checking every ``period_s``.

    ``taskset`` alone does not: a thread may set its own CPU set, and SwiftShader's worker
    threads (``Thread<00>``, ``Thread<01>`` … in Chromium's GPU process) pin themselves one to each
    CPU of the machine, the control CPU included. On 2 cores that worker took the control loop's
    core and 3-23 % of its states went unanswered. ``moved``: the threads put back so far."""

    def __init__(self, root_pid: int, cpus: frozenset[int], period_s: float = 0.25):
        super().__init__(name="browser-cpus", daemon=True)
        self.root_pid, self.cpus, self.period_s = root_pid, frozenset(cpus), period_s
        self.moved = 0
        self._stop_event = threading.Event()

    def run(self) -> None:
        os.sched_setaffinity(0, self.cpus)  # this thread too stays off the control CPUs
        while not self._stop_event.wait(self.period_s):
            self.apply()

    def apply(self) -> None:
        for tid in tree_threads(self.root_pid):
            try:
                if os.sched_getaffinity(tid) != self.cpus:
                    os.sched_setaffinity(tid, self.cpus)
                    self.moved += 1
            except OSError:
                pass  # a thread that just ended

    def stop(self) -> None:
        self._stop_event.set()


@contextmanager
def headless_chromium(url: str, width: int = 1400, height: int = 1000, nice: int = 19,
                      cpus: frozenset[int] | None = None, command_timeout_s: float = 600.0):
    """``nice``: the browser's scheduling niceness. The page renders its 3D view in software here
    (SwiftShader) at the display's frame rate, which on a small machine would take the cores from
    the control loop; niced, it gets what the loop leaves, but it still delays the loop's wake-ups
    (p99 3.8 ms on 2 cores). ``cpus``: run every browser process and thread on these CPUs only
    (``taskset``, and a :class:`CpuKeeper` for the threads that set their own; the driver's
    ``cpu_keeper``), e.g. :func:`whleaper.net.processes.other_cpus` of a stack with ``control_cpus``.
    ``command_timeout_s``: how long a WebDriver command may wait for the browser (selenium's
    default for Chromium is 120 s: a niced, software-rendering page on a loaded 2-core host once
    took longer than that to take a click, and the command failed although the browser was alive)."""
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
        from whleaper.net.processes import format_cpus
        pin = f'"{taskset}" -c {format_cpus(cpus)} '
    wrapper.write_text(f'#!/bin/sh\nexec {pin}{drop}nice -n {int(nice)} "{browser}" "$@"\n')
    wrapper.chmod(0o755)
    options = webdriver.ChromeOptions()
    options.binary_location = str(wrapper)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={width},{height}",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    driver.command_executor.client_config.timeout = float(command_timeout_s)
    keeper = None
    try:
        if cpus is not None:
            keeper = driver.cpu_keeper = CpuKeeper(driver.service.process.pid, cpus)
            keeper.apply()
            keeper.start()
        driver.get(url)
        yield driver
    finally:
        if keeper is not None:
            keeper.stop()
        driver.quit()
        wrapper_dir.cleanup()
