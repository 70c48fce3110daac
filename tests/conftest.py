"""Shared fixtures: the robot model is loaded once per test session; small helpers; the test kinds.

Every test is of a kind (pyproject.toml registers the markers): ``process`` (it starts the stack's
processes or opens zenoh sessions: a module's ``pytestmark`` or the test's own mark), ``slow`` (a
long run, of either kind: deselect with ``-m "not slow"``), or else ``unit``, given here: the
library alone, in this process. A unit test that starts a Python process of the stack (this
interpreter, ``sys.executable``) fails, so ``-m unit`` stays what it says; tools such as the
linters may run.
"""

import math
import subprocess
import sys
import time

import numpy as np
import pytest

from whleaper.model.robot import load_whleaper
from whleaper.sim.inprocess import InProcessLoop


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("process") is None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.unit)


class ProcessStartedInUnitTest(AssertionError):
    """A test left to the ``unit`` kind started a Python process: mark it ``process``."""


@pytest.fixture(autouse=True)
def _unit_tests_start_no_process(request, monkeypatch):
    if request.node.get_closest_marker("unit") is None:
        return
    popen_init = subprocess.Popen.__init__

    def guarded(self, args, *a, **kw):
        argv = [args] if isinstance(args, (str, bytes)) else list(args)
        if argv and str(argv[0]) == sys.executable:
            raise ProcessStartedInUnitTest(f"{request.node.nodeid} starts {argv[:4]}: mark it process (or slow)")
        popen_init(self, args, *a, **kw)

    monkeypatch.setattr(subprocess.Popen, "__init__", guarded)


@pytest.fixture(scope="session")
def robot():
    return load_whleaper()


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def leg_pose(robot, hip_pitch_deg, knee_deg, hip_roll_deg=0.0, hip_yaw_deg=0.0, right=None):
    """Joint vector with the same leg angles on both legs (or ``right`` = (roll, yaw, pitch, knee))."""
    values = {}
    right = right or (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)
    for side, angles in (("left", (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)), ("right", right)):
        for kind, deg in zip(("hip_roll", "hip_yaw", "hip_pitch", "knee"), angles):
            values[f"{side}_{kind}"] = math.radians(deg)
    return robot.joint_vector(values)


def wait_until(predicate, timeout_s: float = 10.0, poll_s: float = 0.01):
    """``predicate()``'s first truthy value, polled until ``timeout_s``; AssertionError after."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = predicate()
        if out:
            return out
        time.sleep(poll_s)
    raise AssertionError(f"condition not reached within {timeout_s} s")


Loop = InProcessLoop  # the simulator's world and the controller in one process


class DrainedProcess:
    """A process whose output (stdout and stderr) a thread collects into :attr:`lines`, so its
    pipe never fills; ``stdin=True`` gives it a pipe to write lines to (:meth:`send`)."""

    def __init__(self, argv: list[str], stdin: bool = False, **kwargs):
        import threading
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     stdin=subprocess.PIPE if stdin else None, **kwargs)
        self.lines: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def printed(self, text: str) -> str | None:
        return next((line for line in list(self.lines) if text in line), None)

    def wait_printed(self, text: str, timeout_s: float) -> str:
        """The first line holding ``text``, waited for (AssertionError, with the output, if the
        process ends or the time runs out first)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            line = self.printed(text)
            if line is not None:
                return line
            if self.proc.poll() is not None:
                time.sleep(0.2)  # the last lines drained
                line = self.printed(text)
                if line is not None:
                    return line
                break
            time.sleep(0.05)
        raise AssertionError(f"{text!r} not printed (exit {self.proc.poll()}):\n{self.tail()}")

    def send(self, line: str) -> None:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def tail(self, n: int = 30) -> str:
        return "".join(list(self.lines)[-n:])

    def stop(self, grace_s: float = 30.0) -> int:
        """SIGINT, then SIGKILL after ``grace_s``; the exit code."""
        from whleaper.net.processes import interrupt_then_kill
        return interrupt_then_kill(self.proc, grace_s)
