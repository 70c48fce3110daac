"""The operator dashboard: a real stack (simulator, controller), the dashboard process, and a
headless Chromium on its page: the 3D view is there, the numbers follow the telemetry live, and the
page's emergency stop puts the controller in DAMP. Plus the page's own bookkeeping: the 100 Hz
telemetry decimated for display, the planar pose integrated from the speed, the base orientation."""

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until

from clients.browser import BrowserNotFoundError, find_chromium, headless_chromium, tree_threads
from clients.dashboard import PLOTTED, History, PoseEstimate
from whleaper.net.client import StackClient
from whleaper.net.processes import Stack, free_port

ARTIFACTS = Path(__file__).resolve().parents[1] / "out" / "test-artifacts"


def _tel(t, pitch=0.0, speed=0.0, yaw=0.0):
    return {"t_s": t, "pitch_rad": pitch, "roll_rad": 0.0, "yaw_rad": yaw, "lqr_state": np.array([0.0, speed, 0.0, 0.0]),
            "speed_command": np.array([speed, 0.0]), "wheel_torque_nm": np.zeros(2), "compute_us": np.array([50.0, 90.0, 120.0])}


def test_the_history_keeps_the_last_seconds_of_telemetry_at_the_display_rate():
    h = History(seconds=10.0, rate_hz=20.0)
    kept = sum(h.add(_tel(k * 0.01, pitch=math.radians(k * 0.01))) for k in range(3000))  # 30 s at 100 Hz
    assert kept == 600  # one sample in five
    rel, pitch, roll = h.data(PLOTTED[0][1])
    assert len(rel) == 201 and rel[0] == pytest.approx(-10.0, abs=0.05) and rel[-1] == 0.0
    assert pitch[-1] == pytest.approx(29.95, abs=0.01)  # degrees on the plot
    h.add(_tel(0.5))  # the simulator was reset: the clock went back
    assert len(h.t) == 1


def test_the_pose_is_the_forward_speed_integrated_along_the_yaw():
    p = PoseEstimate()
    for k in range(201):  # 2 s at 1 m/s heading +y
        p.update(_tel(k * 0.01, speed=1.0, yaw=math.pi / 2))
    assert (p.x, p.y) == pytest.approx((0.0, 2.0), abs=1e-6)


def _telemetry_payload(seq: int, t: float, pitch: float) -> bytes:
    from whleaper.wire.messages import TELEMETRY
    f = np.zeros(TELEMETRY.num_floats)
    f[TELEMETRY.slices["pitch_rad"]] = pitch
    f[TELEMETRY.slices["pendulum"]] = (11.2, 0.16, 0.42, 0.0)
    f[TELEMETRY.slices["compute_us"]] = (60.0, 90.0, 140.0)
    return TELEMETRY.pack(0, seq, t, f, (3, 7, seq, seq, 0, 0, 0, 0))


@pytest.mark.process
def test_every_telemetry_message_reaches_the_page_and_junk_is_counted_not_fatal():
    """100 Hz telemetry and 1000 junk payloads on the telemetry key, through a real router: the
    dashboard takes every message, counts every junk one, and shows the newest."""
    from clients.dashboard import Dashboard
    with Stack(controller=False, simulator=False) as stack, StackClient(stack.robot_id, [stack.connect]) as client:
        dash = Dashboard(client, port=free_port())
        try:
            pub = client.session.declare_publisher(client.keys.telemetry)
            wait_until(lambda: pub.matching_status.matching, 10.0)
            rng = np.random.default_rng(3)
            for k in range(1, 301):
                pub.put(_telemetry_payload(k, 0.01 * k, math.radians(0.01 * k)))
                if k % 30 == 0:
                    for _ in range(100):
                        pub.put(rng.integers(0, 256, int(rng.integers(0, 500)), dtype=np.uint8).tobytes())
                    dash.refresh()
                time.sleep(0.002)
            wait_until(lambda: dash.received + dash.decode_errors >= 1300, 10.0)
            dash.refresh()
            assert (dash.received, dash.decode_errors) == (300, 1000)
            dash.draw(dash.last_tel)  # (drawn only while a browser is connected)
            assert dash.last_tel["seq"] == 300 and dash.numbers["pitch"].value == pytest.approx(3.0, abs=1e-3)
            assert len(dash.history.t) == 60  # 3 s of robot time (0.01 … 3.00 s) at the display's 20 Hz
            dash._draw_text(dash.last_tel)  # (the text panels refresh at a quarter of the page's rate)
            assert "m_p **11.20** kg" in dash.pendulum.content and "p99 **90** µs" in dash.timing.content
        finally:
            dash.close()


@pytest.fixture(scope="module")
def live():
    # Lockstep: the browser's software rendering competes for this machine's two cores, and a
    # real-time simulator starved of its answers would damp the motors; in lockstep the robot
    # waits for its controller, and the page's behaviour is what is tested (bench/dashboard.py
    # measures the real-time loop with the page open). The control processes on the first CPU and
    # the dashboard and browser on the others: a lockstep stack runs flat out (the simulator spins
    # for its answers), and on both cores it leaves the niced browser so little that a one-line
    # script can time out.
    cpus = sorted(os.sched_getaffinity(0))
    with Stack(timing="lockstep", control_cpus=frozenset(cpus[:1])) as stack, \
            StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
        client.start_balancing()
        port = free_port()
        dash = stack.start_child("dashboard", "clients.dashboard", stack.common() + ["--port", str(port)])
        dash.wait_ready(60.0)
        yield stack, client, f"http://127.0.0.1:{port}"


def _browser_cpu_sets(driver) -> set[frozenset[int]]:
    """The CPU sets of every thread of the browser's processes (chromedriver and its children)."""
    out = set()
    for tid in tree_threads(driver.service.process.pid):
        try:
            out.add(frozenset(os.sched_getaffinity(tid)))
        except OSError:
            pass  # ended
    return out


STATUS = "//p[contains(., 'robot time')]"  # the status line (its text split by bold parts)
PITCH = "//*[normalize-space(text())='pitch [°]']/following::input[1]"


def _page(driver) -> tuple[str, float, float] | None:
    """The status line, its robot time and the pitch shown, read in one go (one JS call: the page
    cannot change between them)."""
    from selenium.common.exceptions import TimeoutException
    try:
        got = driver.execute_script(
            "const x = (p) => document.evaluate(p, document, null, XPathResult.FIRST_ORDERED_NODE_TYPE, null).singleNodeValue;"
            f"const s = x(\"{STATUS}\"), p = x(\"{PITCH}\"); return s && p ? [s.innerText, p.value] : null;")
    except TimeoutException:
        return None  # the page's thread was busy past the script timeout: not read this time
    if not got:
        return None
    m = re.search(r"robot time ([0-9.]+) s", got[0])
    return (got[0], float(m.group(1)), float(got[1])) if m else None




@pytest.mark.slow
@pytest.mark.process
def test_the_page_shows_the_robot_live_and_its_emergency_stop_puts_the_controller_in_damp(live):
    stack, client, url = live
    try:
        find_chromium()
    except BrowserNotFoundError as exc:
        pytest.fail(f"the dashboard's browser test needs Chromium: {exc}")
    from selenium.common.exceptions import NoSuchElementException
    from selenium.webdriver.common.by import By
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    allowed = sorted(os.sched_getaffinity(0))
    others = frozenset(allowed[1:]) or frozenset(allowed)  # as Stack(control_cpus={first}) would give it
    with headless_chromium(url, cpus=others) as driver:
        # a starved page may take minutes to answer a command (longer than selenium's default 120 s)
        assert driver.command_executor.client_config.timeout == 600.0

        def found(xpath):
            try:
                return driver.find_element(By.XPATH, xpath)
            except NoSuchElementException:
                return None
        canvas = wait_until(lambda: found("//canvas"), 30.0)  # the 3D view
        assert canvas.size["width"] > 300 and canvas.size["height"] > 300
        assert driver.execute_script("const c = document.createElement('canvas'); return !!c.getContext('webgl2')")
        # Every thread of the browser stays off the control CPU, SwiftShader's workers too (they
        # pin themselves one to each CPU of the machine; on 2 cores that took the loop's core).
        try:
            wait_until(lambda: _browser_cpu_sets(driver) == {others}, 10.0, 0.2)
        except AssertionError:
            pytest.fail(f"browser threads on CPUs other than {sorted(others)}: {_browser_cpu_sets(driver)}")
        # Live: the page follows the robot's clock, and shows what the telemetry said at that time.
        # (The browser renders its 3D view in software, niced below the control loop: on this
        # 2-core machine it gets the CPU the loop leaves, and its page updates come in bursts; with
        # the machine loaded besides, a second of robot time can take minutes to reach the page.)
        first = wait_until(lambda: _page(driver), 180.0)
        later = wait_until(lambda: (p := _page(driver)) and p[1] > first[1] + 1.0 and p, 240.0)
        status, t_page, pitch_page = later
        assert status.startswith("SLIDE")
        tel = min(client.telemetry, key=lambda m: abs(m["t_s"] - t_page))
        assert abs(tel["t_s"] - t_page) < 0.006  # the telemetry of that moment (shown to 0.01 s)
        assert pitch_page == pytest.approx(math.degrees(tel["pitch_rad"]), abs=0.01)
        driver.save_screenshot(str(ARTIFACTS / "dashboard.png"))
        driver.find_element(By.XPATH, "//button[normalize-space(.)='EMERGENCY STOP']").click()
        st = wait_until(lambda: (s := client.mode())["mode"] == "DAMP" and s["estop"] and s, 120.0)
        assert st["estop"]
        wait_until(lambda: (p := _page(driver)) and "EMERGENCY STOP latched" in p[0], 240.0)
        driver.save_screenshot(str(ARTIFACTS / "dashboard-estop.png"))
    assert (ARTIFACTS / "dashboard.png").stat().st_size > 10_000
    assert "dashboard" not in stack.dead()


@pytest.mark.process
def test_the_dashboard_refuses_a_network_address_without_an_access_token():
    out = subprocess.run([sys.executable, "-m", "clients.dashboard", "--host", "0.0.0.0", "--port", str(free_port())],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--token" in out.stderr and "ssh -L" in out.stderr


@pytest.mark.slow
@pytest.mark.process
def test_the_page_behind_a_token_gives_no_controls_without_it():
    """The dashboard served behind an access token: a browser without the token gets the refusal
    page (no 3D view, no buttons); with ``?token=…`` it gets the controls, and its cookie then
    lets the page's own requests (its websocket) through."""
    try:
        find_chromium()
    except BrowserNotFoundError as exc:
        pytest.fail(f"the dashboard's browser test needs Chromium: {exc}")
    from selenium.webdriver.common.by import By
    token = "t0ken-" + os.urandom(8).hex()
    with Stack(controller=False, simulator=False) as stack:
        port = free_port()
        dash = stack.start_child("dashboard", "clients.dashboard", stack.common() + ["--port", str(port), "--token", token])
        url = dash.wait_ready(60.0).split()[-1]
        assert url == f"http://127.0.0.1:{port}/?token={token}"
        bare = f"http://127.0.0.1:{port}/"
        with headless_chromium(bare) as driver:
            assert "needs its access token" in driver.find_element(By.TAG_NAME, "body").text
            assert driver.find_elements(By.TAG_NAME, "button") == [] and driver.find_elements(By.TAG_NAME, "canvas") == []
            driver.get(f"{bare}?token=wrong")
            assert driver.find_elements(By.TAG_NAME, "button") == []
            driver.get(url)
            wait_until(lambda: driver.find_elements(By.XPATH, "//button[normalize-space(.)='EMERGENCY STOP']"), 180.0)
            assert driver.find_elements(By.TAG_NAME, "canvas")  # the 3D view, over the page's websocket
        assert "dashboard" not in stack.dead()
