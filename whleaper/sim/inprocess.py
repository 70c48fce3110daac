"""The simulator's world and the controller in one process: the loop the tests and the
controller-level walking checks (``training/evaluate_controller.py``) run, without zenoh.

Each tick the world's sensors go through the state message's codec to the controller, and its
command, clamped by the robot side's limits as the simulator process clamps it, back to the
world; the tick is 1 ms of simulated time. It is as fast as the CPU allows (about 1.5× real
time on this project's 2-core machine), which the process stack is not."""

from __future__ import annotations

import numpy as np

from whleaper.modes.controller import Controller
from whleaper.modes.motors import clamp_command
from whleaper.sim.world import SimWorld
from whleaper.wire.messages import Mode, Teleop, decode_state, encode_state


class InProcessLoop:
    """``world``: the :class:`SimWorld` to run (a fresh one of ``robot`` by default, held on its
    support); ``policies``: the controller's walking policies by key (``10dof``,
    ``10dof/sideways``); ``teleop`` (Teleop fields) is sent every 50 ticks by a client that holds
    control. ``max_excess`` is the most a command asked past a joint's range [rad]; ``events`` and
    ``event_times`` the controller's event messages; ``handovers`` (robot time [s], policy) each
    change in WALK between the walking and the sideways policy."""

    def __init__(self, robot, policies=None, world: SimWorld | None = None, settings=None):
        self.world = world or SimWorld(robot)
        self.ctl, self.seq = Controller(robot, settings, walk_policies=policies), 0
        self.world.reset(hold=True)
        self.max_excess = 0.0
        self.events, self.event_times = [], []
        self.handovers: list[tuple[float, str]] = []
        self.teleop_seq = 0

    def run(self, seconds: float, **teleop) -> None:
        w, ctl = self.world, self.ctl
        for k in range(int(round(seconds * 1000))):
            if teleop and k % 50 == 0:
                self.teleop_seq += 1
                ctl.on_teleop(Teleop(client_id=1, seq=self.teleop_seq, take_control=True, **teleop))
            s = w.read()
            self.seq += 1
            state = decode_state(encode_state(self.seq, w.t, s.quat_wxyz, s.gyro, s.accel, s.q, s.dq, w.applied_tau,
                                              None, w.faults()))
            ctl.accept(state)
            cmd = ctl.step(state)
            if cmd.enable:
                excess = np.maximum(cmd.q_des - w.limits.upper_rad, 0) + np.maximum(w.limits.lower_rad - cmd.q_des, 0)
                self.max_excess = max(self.max_excess, float(excess.max()))
            self.events += [e["message"] for e in ctl.events]
            self.event_times += [(e["t_s"], e["message"]) for e in ctl.events]
            self.handovers += [(e["t_s"], e["policy"]) for e in ctl.events if e["kind"] == "handover"]
            ctl.events.clear()
            w.step(s, clamp_command(w.limits, cmd.q_des, cmd.dq_des, cmd.kp, cmd.kd, cmd.tau_ff) if cmd.enable else None)

    def balance(self) -> None:
        """STAND on the support, SLIDE, released: balancing on the LQR after 1 s."""
        self.run(0.01)  # a state first: STAND needs one
        for mode in (Mode.STAND, Mode.SLIDE):
            ok, reason = self.ctl.request_mode(mode)
            if not ok:
                raise RuntimeError(f"{mode.name} refused: {reason}")
            self.run(0.5 if mode == Mode.STAND else 0.0)
        self.world.release()
        self.run(1.0)
