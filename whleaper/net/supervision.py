"""What ``whleaper up`` does when one of the stack's processes dies: one policy per process
(docs/operating.md, "When a process dies"), followed by :class:`Supervisor` in the launcher.

- The **router** only routes for clients: the loop's processes are linked peer to peer (gossip
  made the links), so the loop goes on without it. It is restarted at once on the same
  endpoints, and every process and client, whose sessions keep trying the router's endpoint,
  reconnects by itself.
- The **controller** is restarted; it comes up in DAMP whatever it did before. Meanwhile the
  robot side's watchdog damps the motors (20 ticks without a valid command).
- The **simulator** or the **bridge** is the robot: nothing the launcher starts can bring back
  its state, so its death ends the run, non-zero.
- The **dashboard** and the **recorder** are restarted (the recorder into a new file beside the
  first, which keeps what was written); a scripted **teleop** is reported and ends the run
  non-zero (replaying a script from its start would drive the robot where nobody asked), an
  interactive one (gamepad, keyboard) is restarted, and the operator takes control again.

A process restarted :data:`MAX_RESTARTS` times within :data:`RESTART_WINDOW_S` is not restarted
again: the launcher reports it and, for the router or the controller, ends the run. Every death
and restart is an event on ``events`` (source ``launcher``), with the exit code.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

RESTART, END, REPORT = "restart", "end", "report"
MAX_RESTARTS = 3
RESTART_WINDOW_S = 60.0


@dataclass(frozen=True)
class Policy:
    on_death: str  # RESTART, END or REPORT
    robot: str  # what the robot does meanwhile
    then: str  # what comes after
    essential: bool = False  # given up on (too many restarts): the run ends


POLICIES: dict[str, Policy] = {
    "router": Policy(RESTART, "goes on: the loop's processes are linked peer to peer",
                     "restarted on the same endpoints; processes and clients reconnect by themselves", essential=True),
    "simulator": Policy(END, "the simulated robot is gone", "the run ends, exit code 1"),
    "bridge": Policy(END, "no command reaches the motors: over EtherCAT the microcontrollers' 50 ms watchdog damps "
                     "them; on CAN they hold their last command unless their own CAN timeout is set (docs/hardware.md)",
                     "the run ends, exit code 1"),
    "controller": Policy(RESTART, "damps: the robot side's watchdog, 20 ticks without a valid command",
                         "restarted; it comes up in DAMP", essential=True),
    "teleop": Policy(RESTART, "held: the controller's teleop timeout brings the commands to zero",
                     "interactive (gamepad, keyboard): restarted; scripted: reported, the run ends, exit code 1"),
    "dashboard": Policy(RESTART, "unaffected", "restarted on the same address"),
    "recorder": Policy(RESTART, "unaffected", "restarted into a new file beside the first (NAME.2.mcap, …); "
                       "the first keeps what was written"),
}


def policy_table() -> str:
    """The policies as the Markdown table of docs/operating.md."""
    rows = ["| process | on its death | the robot meanwhile | then |", "| --- | --- | --- | --- |"]
    rows += [f"| {name} | {p.on_death} | {p.robot} | {p.then} |" for name, p in POLICIES.items()]
    return "\n".join(rows)


def next_recording(path: Path, n: int) -> Path:
    """The ``n``-th file of a recording restarted ``n - 1`` times: ``run.mcap`` → ``run.2.mcap``."""
    return path.with_name(f"{path.stem}.{n}{path.suffix}")


class Supervisor:
    """Applies :data:`POLICIES` to the children of a :class:`~whleaper.net.processes.Stack`:
    :meth:`check` (called by the launcher's loop) restarts, reports or ends; ``event(kind,
    message, **fields)`` publishes on ``events``. ``restart_args``: per process, a function of the
    restart's number giving its new arguments (None: the same)."""

    def __init__(self, stack, event, interactive_teleop: bool = False, restart_args: dict | None = None,
                 log=print, clock=time.monotonic):
        self.stack, self.event, self.log, self.clock = stack, event, log, clock
        self.interactive_teleop = interactive_teleop
        self.restart_args = restart_args or {}
        self.restarts: dict[str, deque] = {}
        self.given_up: set[str] = set()
        self.deaths: list[dict] = []

    def _died(self, name: str, child) -> bool:
        code = child.popen.returncode
        if code is None or name in self.given_up:
            return False
        if name == "teleop":
            return code < 0  # killed; an exit of its own (the script done, the operator quit) is its finish
        return True

    def check(self) -> int | None:
        """Handles every child that died since the last call; returns the exit code the run ends
        with, or None while it goes on."""
        for name, child in list(self.stack.children.items()):
            child.popen.poll()
            if not self._died(name, child):
                continue
            code = child.popen.returncode
            policy = POLICIES.get(name, Policy(REPORT, "", "reported"))
            action = policy.on_death
            if name == "teleop" and not self.interactive_teleop:
                action = END
            recent = self.restarts.setdefault(name, deque())
            now = self.clock()
            while recent and now - recent[0] > RESTART_WINDOW_S:
                recent.popleft()
            if action == RESTART and len(recent) >= MAX_RESTARTS:
                action = END if policy.essential else REPORT
                why = f"restarted {len(recent)} times within {RESTART_WINDOW_S:g} s: not again"
            else:
                why = {RESTART: "restarting it", END: "ending the run", REPORT: "the stack goes on"}[action]
            self.deaths.append({"process": name, "exit_code": code, "action": action})
            self.log(f"[up] {name} died (exit code {code}): {why}")
            self.event("process_died", f"{name} died (exit code {code}): {why}", process=name, exit_code=code,
                       action=action)
            if action == END:
                self.given_up.add(name)
                return 1
            if action == REPORT:
                self.given_up.add(name)
                continue
            recent.append(now)
            args_of = self.restart_args.get(name)
            t0 = self.clock()
            try:
                new = self.stack.restart(name, args_of(len(recent) + 1) if args_of else None)
            except (RuntimeError, TimeoutError) as exc:
                action = END if policy.essential else REPORT
                self.log(f"[up] {name} did not come back: {exc}")
                self.event("process_died", f"{name} did not come back: {exc}", process=name, exit_code=None,
                           action=action)
                self.given_up.add(name)
                if action == END:
                    return 1
                continue
            self.log(f"[up] {name} restarted (pid {new.popen.pid}, ready in {self.clock() - t0:.1f} s)")
            self.event("process_restarted", f"{name} restarted", process=name, pid=new.popen.pid,
                       restarts=len(recent), exit_code=code)
        return None
