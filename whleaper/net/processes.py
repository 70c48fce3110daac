"""Starting and stopping the stack's processes: used by ``whleaper up``, the benchmarks and the
integration tests.

Each child is ``python -m <module> …`` with its stdout read by a thread: the line ``READY <name>``
marks it live (no sleeping), and every other line is kept (and echoed with a prefix if asked).
:class:`Stack` starts a router, the simulator and the controller on a free loopback port with a
robot id of its own, and always tears them down: SIGINT first (the services close their zenoh
sessions), SIGKILL after a grace period.

``control_cpus`` pins the control processes (router, simulator or bridge, controller) to those CPUs
and every other child (dashboard, recorder, teleop) to the rest, from before exec so that every
thread a child makes (zenoh's, pybullet's) inherits it: a dashboard, or a browser started with
:func:`other_cpus`, then cannot take the control loop's core.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from pathlib import Path

from whleaper.resources import REPO_ROOT


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM when the parent dies, even by SIGKILL (Linux), so a
    killed launcher or test leaves no stray process behind."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


#: The IMU noise the stack tests and the walking bench give the simulator (gyro rad/s, accelerometer m/s²).
TEST_IMU_NOISE = ("--gyro-noise", "0.005", "--accel-noise", "0.05")


def parse_ranges(text: str, what: str = "integers") -> list[int]:
    """``"0,4,6,80-94"`` → [0, 4, 6, 80, …, 94], in order: non-negative integers and ascending
    ranges (ValueError for anything else, naming ``what`` they are)."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi or lo)  # "-1", "" and "x" raise here
        except ValueError:
            raise ValueError(f"{what} {text!r}: expected e.g. 0,4,6,80-94") from None
        if last < first:
            raise ValueError(f"{what} {text!r}: {part.strip()!r} is not a range of non-negative {what}")
        out.extend(range(first, last + 1))
    return out


def parse_cpus(text: str) -> frozenset[int]:
    """``"0"``, ``"0,2"``, ``"0-3"`` → CPU numbers; each must be one this process may run on."""
    try:
        cpus = set(parse_ranges(text))
    except ValueError:
        raise ValueError(f"CPU list {text!r}: expected e.g. 0, 0,2 or 0-3") from None
    return _usable(cpus, f"CPU list {text!r}")


def _usable(cpus, what: str) -> frozenset[int]:
    """``cpus`` if this process may run on every one of them (ValueError otherwise)."""
    allowed = os.sched_getaffinity(0)
    if not cpus or not set(cpus) <= allowed:
        raise ValueError(f"{what}: this process may run on CPUs {sorted(allowed)} only")
    return frozenset(cpus)


def format_cpus(cpus) -> str:
    """``{0, 2}`` → ``"0,2"`` (as ``taskset -c`` and ``--control-cpus`` take them)."""
    return ",".join(str(c) for c in sorted(cpus))


def other_cpus(control_cpus: frozenset[int] | None) -> frozenset[int] | None:
    """The CPUs left to everything but the control processes (all of them if none are left)."""
    if control_cpus is None:
        return None
    return frozenset(os.sched_getaffinity(0) - control_cpus) or frozenset(control_cpus)


def _child_setup(cpus: frozenset[int] | None):
    def setup() -> None:
        if cpus is not None:
            os.sched_setaffinity(0, cpus)
        _die_with_parent()
    return setup


CPU_LATENCY_FILE = "/dev/cpu_dma_latency"


class CpuLatencyHold:
    """Keeps this machine's CPUs out of idle states slower to leave than ``us`` microseconds for
    as long as it is held: Linux's PM QoS request (``/dev/cpu_dma_latency`` open, holding the value).

    The loop's processes sleep between their messages (docs/design.md §2); a CPU that went into a
    deep idle state meanwhile, or a virtual CPU the hypervisor descheduled on its halt, takes tens to
    hundreds of microseconds to answer the next message. 0 keeps idle CPUs polling: the lowest
    wake-up latency, at the price of the power an idle CPU would save (a robot on battery may
    prefer a few tens of µs). Without the right to the file (not root), nothing is held, and
    :attr:`held` says so."""

    def __init__(self, us: int):
        if us < 0:
            raise ValueError(f"CPU latency {us} µs: expected 0 or more")
        self.us, self._fd = us, None
        try:
            self._fd = os.open(CPU_LATENCY_FILE, os.O_WRONLY)
            os.write(self._fd, int(us).to_bytes(4, sys.byteorder, signed=True))
        except OSError:
            self.close()

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # the request ends with the file
            self._fd = None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_cpu_s(pid: int) -> float:
    """CPU seconds process ``pid`` has used, user and system, from ``/proc/PID/stat`` (NaN where
    there is none)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


class CpuMeter:
    """Each child's share of one CPU over a window: ``meter = CpuMeter(stack.children)`` at its
    start, ``meter.shares()`` at its end ({name: CPU seconds / wall seconds}; 1.0 is a whole core)."""

    def __init__(self, children: dict):
        self.children = dict(children)
        self.t0 = time.monotonic()
        self.cpu0 = {name: child.cpu_s() for name, child in self.children.items()}

    def shares(self) -> dict[str, float]:
        wall = max(time.monotonic() - self.t0, 1e-9)
        return {name: round((child.cpu_s() - self.cpu0[name]) / wall, 3) for name, child in self.children.items()}


def interrupt_then_kill(popen: subprocess.Popen, grace_s: float) -> int:
    """SIGINT (a clean shutdown), then SIGKILL if it has not exited after ``grace_s``; the exit code."""
    if popen.poll() is None:
        popen.send_signal(signal.SIGINT)
        try:
            popen.wait(grace_s)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait()
    return popen.returncode


class ChildProcess:
    """One child process; ``ready`` is set when it prints ``READY <name>``."""

    def __init__(self, name: str, module: str, args: list[str], echo: bool = False, env: dict | None = None,
                 capture: bool = True, stdin: bool = False, cpus: frozenset[int] | None = None):
        """``capture=False``: the child writes to this terminal itself (an interactive client
        drawing a status line); it counts as ready at once. ``stdin``: a pipe to the child's
        standard input (:meth:`send_line`). ``cpus``: the child and all its threads run on these
        CPUs only (Linux)."""
        self.name, self.echo = name, echo
        self.module, self.args = module, list(args)
        self._spawn = {"echo": echo, "env": env, "capture": capture, "stdin": stdin, "cpus": cpus}
        self.lines: deque[str] = deque(maxlen=5000)
        self.ready = threading.Event()
        self.ready_line = ""
        pipe = subprocess.PIPE if capture else None
        self.popen = subprocess.Popen([sys.executable, "-u", "-m", module, *args], stdout=pipe,
                                      stdin=subprocess.PIPE if stdin else None,
                                      stderr=subprocess.STDOUT if capture else None, text=True, bufsize=1,
                                      env={**os.environ, **(env or {})}, cwd=REPO_ROOT,
                                      preexec_fn=_child_setup(cpus) if sys.platform.startswith("linux") else None)
        self._reader = threading.Thread(target=self._read, name=f"{name}-stdout", daemon=True)
        if capture:
            self._reader.start()
        else:
            self.ready.set()

    def _read(self) -> None:
        for line in self.popen.stdout:
            line = line.rstrip("\n")
            if line == f"READY {self.name}" or line.startswith(f"READY {self.name} "):
                self.ready_line = line
                self.ready.set()
                continue
            if "leaked" in line or "nanobind" in line or line.startswith(" - ") or "pybullet build time" in line:
                continue  # noise some bindings print at interpreter exit
            self.lines.append(line)
            if self.echo:
                print(line if line.startswith("[") else f"[{self.name}] {line}", flush=True)

    def respawn(self, args: list[str] | None = None) -> ChildProcess:
        """The same child started again (``args``: other arguments), as a new process."""
        return ChildProcess(self.name, self.module, self.args if args is None else args, **self._spawn)

    def send_line(self, line: str) -> None:
        """One line to the child's standard input (started with ``stdin=True``)."""
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()

    def wait_ready(self, timeout_s: float) -> str:
        """Waits for the child's ``READY`` line and returns it."""
        deadline = time.monotonic() + timeout_s
        while not self.ready.wait(0.05):
            if self.popen.poll() is not None:
                raise RuntimeError(f"{self.name} exited with code {self.popen.returncode} before it was ready:\n"
                                   + "\n".join(list(self.lines)[-20:]))
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name} not ready within {timeout_s:.0f} s:\n" + "\n".join(list(self.lines)[-20:]))
        return self.ready_line

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def cpu_s(self) -> float:
        """CPU seconds the child has used so far, all its threads, user and system (Linux; NaN
        elsewhere or once it has exited)."""
        return process_cpu_s(self.popen.pid)

    def stop(self, grace_s: float = 5.0) -> int:
        interrupt_then_kill(self.popen, grace_s)
        if self._reader.is_alive():
            self._reader.join(1.0)
        return self.popen.returncode

    def kill(self) -> None:
        """SIGKILL, no cleanup (what a crash looks like to the others)."""
        self.popen.kill()
        self.popen.wait()


class Stack:
    """Router + simulator (or the hardware bridge on emulated devices, ``robot_side="emulated-hardware"``)
    + controller as separate processes, on a free port with a unique robot id.

    ``with Stack(timing="lockstep") as stack:`` — ``stack.connect`` is the router endpoint for
    clients, ``stack.robot_id`` the key space. ``native_build``: with ``"wait"`` (tests, benches)
    the compiled tick is built before the controller starts, if it is not built yet; with
    ``"background"`` (``whleaper up``) the build starts in the background and the controller
    starts at once on the Python tick (the next start uses the compiled one).

    ``certs`` (the robot's bundle) and ``tls_listen`` (e.g. ``tls/0.0.0.0:7448``): the router also
    takes operator stations over mutual TLS, with the rights per role (docs/security.md); the
    stack's own processes stay on loopback TCP.

    ``cpu_latency_us`` (default 0): while the stack runs, the CPUs are kept out of idle states
    slower to leave than this (:class:`CpuLatencyHold`, where permitted); None leaves the power
    management alone."""

    def __init__(self, timing: str = "lockstep", robot_id: str | None = None, port: int | None = None,
                 sim_args: list[str] = (), controller_args: list[str] = (), echo: bool = False,
                 controller: bool = True, simulator: bool = True, ready_timeout_s: float = 60.0, config: Path | None = None,
                 router_listen: list[str] | None = None, robot_side: str = "simulator", bridge_args: list[str] = (),
                 control_cpus: frozenset[int] | None = None, native_build: str = "wait",
                 certs: Path | None = None, tls_listen: list[str] = (), cpu_latency_us: int | None = 0):
        if native_build not in ("wait", "background"):
            raise ValueError(f"native_build {native_build!r}: expected wait or background")
        self.native_build = native_build
        if robot_side not in ("simulator", "emulated-hardware", "hardware"):
            raise ValueError(f"robot_side {robot_side!r}: expected simulator, emulated-hardware or hardware")
        self.robot_side, self.bridge_args = robot_side, list(bridge_args)
        self.timing, self.echo, self.ready_timeout_s = timing, echo, ready_timeout_s
        self.robot_id = robot_id or f"test-{uuid.uuid4().hex[:8]}"
        self.port = port or free_port()
        self.connect = f"tcp/127.0.0.1:{self.port}"
        self.sim_args, self.controller_args = list(sim_args), list(controller_args)
        self.with_controller, self.with_simulator = controller, simulator
        self.config = config
        self.router_listen = router_listen or [self.connect]
        self.certs, self.tls_listen = certs, list(tls_listen)
        if self.tls_listen and certs is None:
            raise ValueError("tls_listen needs certs (the robot's bundle)")
        self.children: dict[str, ChildProcess] = {}
        self.cpu_latency_us = cpu_latency_us
        self.cpu_latency: CpuLatencyHold | None = None
        self.control_cpus = _usable(control_cpus, "control_cpus") if control_cpus is not None else None

    def common(self) -> list[str]:
        out = ["--robot-id", self.robot_id, "--connect", self.connect]
        if self.config is not None:
            out += ["--config", str(self.config)]
        return out

    CONTROL = ("router", "simulator", "bridge", "controller")

    def start_child(self, name: str, module: str, args: list[str], capture: bool = True) -> ChildProcess:
        cpus = self.control_cpus if name in self.CONTROL else other_cpus(self.control_cpus)
        child = ChildProcess(name, module, args, self.echo, capture=capture, cpus=cpus)
        self.children[name] = child
        return child

    def start_controller(self) -> ChildProcess:
        child = self.start_child("controller", "services.controller", self.common() + self.controller_args)
        child.wait_ready(self.ready_timeout_s)
        return child

    def __enter__(self) -> Stack:
        if self.with_controller:
            from whleaper.control import native
            native.load(background=self.native_build == "background")  # not inside the controller's start-up
        if self.cpu_latency_us is not None:
            self.cpu_latency = CpuLatencyHold(self.cpu_latency_us)
        try:
            router_args = [a for ep in self.router_listen + self.tls_listen for a in ("--listen", ep)]
            if self.certs is not None:
                router_args += ["--certs", str(self.certs), "--robot-id", self.robot_id]
            self.start_child("router", "services.router", router_args).wait_ready(self.ready_timeout_s)
            if not self.with_simulator:
                sim = None
            elif self.robot_side == "simulator":
                sim = self.start_child("simulator", "services.simulator", self.common() + ["--timing", self.timing] + self.sim_args)
            else:  # the hardware bridge, on the robot's devices or emulated ones (real byte protocols)
                emulate = ["--emulate"] if self.robot_side == "emulated-hardware" else []
                sim = self.start_child("bridge", "services.bridge", self.common() + emulate + self.bridge_args)
            ctl = self.start_child("controller", "services.controller", self.common() + self.controller_args) \
                if self.with_controller else None
            if sim is not None:
                sim.wait_ready(self.ready_timeout_s)
            if ctl is not None:
                ctl.wait_ready(self.ready_timeout_s)
        except BaseException:
            self.close()
            raise
        return self

    def play_scenario(self, script: Path, *extra: str, timeout_s: float = 240.0) -> tuple[int, dict | None, str]:
        """Plays a scenario script (``scenarios/NAME.toml``) through the scripted teleop client, a
        process of its own, against this stack; returns its exit code, the figures it printed
        ({check: value}; None when it printed none) and its output."""
        out = subprocess.run([sys.executable, "-m", "clients.teleop", *self.common(), "--script", str(script), *extra],
                             capture_output=True, text=True, timeout=timeout_s)
        lines = [line for line in out.stdout.splitlines() if line.startswith('{"scenario"')]
        figures = json.loads(lines[-1])["figures"] if lines else None
        return out.returncode, figures, out.stdout + out.stderr

    def restart(self, name: str, args: list[str] | None = None) -> ChildProcess:
        """Starts the child ``name`` (dead) again, with the same arguments or ``args``, and waits
        until it is ready."""
        old = self.children[name]
        if old.alive:
            raise RuntimeError(f"{name} is running: it cannot be restarted")
        child = self.children[name] = old.respawn(args)
        child.wait_ready(self.ready_timeout_s)
        return child

    def dead(self) -> list[str]:
        return [name for name, child in self.children.items() if not child.alive]

    def close(self) -> dict[str, int]:
        codes = {}
        for name in [n for n in self.children if n != "router"] + (["router"] if "router" in self.children else []):
            codes[name] = self.children[name].stop()
        if self.cpu_latency is not None:
            self.cpu_latency.close()
        return codes

    def __exit__(self, *exc) -> None:
        self.close()
