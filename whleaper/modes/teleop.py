"""Teleop commands inside the controller: who holds control, limits, rate limits, timeout.

Several clients may send teleop messages. Control is explicit: a client holds it after sending
``take_control`` (the latest such request wins); messages from other clients are ignored except
their emergency stop, which always counts. The holder's values pass through :class:`TeleopLimits`
(a range and a rate per field) in :class:`TeleopFilter`, once per control tick. If the holder sends
nothing for ``timeout_s`` the speeds ramp to zero at their rate limits and the pose holds.
Control is never handed back: the holder keeps it, silent or not, until another client sends
``take_control`` (there is no release; the controller starts with no holder, 0).

Time here is robot time (the state's stamp): the robot side is the clock, so limits, ramps and the
timeout behave the same in real time and in lockstep simulation.

Before a message reaches the filter, :class:`TeleopGate` drops a replayed one (its ``seq`` does not
advance past the client's last) and a stale one (its ``t_s``, the sender's UNIX time, further than
``TELEOP_CLOCK_BOUND_S`` from the controller's): both counted. An emergency stop passes the gate
whatever its stamp: stopping is always obeyed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from whleaper.control.ik import PoseCommand
from whleaper.errors import InvalidInputError
from whleaper.wire.messages import TELEOP_CLOCK_BOUND_S, TELEOP_LIMITS, TELEOP_TIMEOUT_S, Limit, Mode, Teleop


def _default_limits() -> dict[str, Limit]:
    return dict(TELEOP_LIMITS)  # the protocol's (docs/protocol.md's teleop table is generated from it)


@dataclass(frozen=True)
class TeleopLimits:
    """Range and rate limit of every teleop field (the defaults suit the nominal Whleaper: heading
    and twist are the hip-yaw range, height the squat range)."""

    fields: dict[str, Limit] = field(default_factory=_default_limits)
    timeout_s: float = TELEOP_TIMEOUT_S


class TeleopFilter:
    """The holder's command after limits and rate limits, advanced once per tick by :meth:`update`."""

    def __init__(self, limits: TeleopLimits | None = None, default: Teleop | None = None):
        self.limits = limits or TeleopLimits()
        self.default = default or Teleop(client_id=1)
        self.holder: int = 0
        self.latest: Teleop | None = None  # the holder's latest message
        self.latest_t: float | None = None  # robot time it arrived
        self.timed_out = False
        self.ignored = 0  # messages from clients not holding control (estops aside)
        self.values = {name: min(max(getattr(self.default, name), lim.lower), lim.upper)
                       for name, lim in self.limits.fields.items()}
        self._pose: PoseCommand = self._make_pose()
        self._last_mode: dict[int, Mode] = {}
        self._settled = False  # all values at their targets since the last message

    def receive(self, msg: Teleop, t_s: float) -> tuple[bool, bool, Mode]:
        """Takes one message received at robot time ``t_s``.

        Returns ``(estop, clear_estop, mode_request)``: ``estop`` from any client; the others only
        from the holder, and a mode request only on its rising edge (a client repeating the same
        request every message asks once).
        """
        if msg.take_control and msg.client_id != self.holder:
            self.holder = msg.client_id
        previous = self._last_mode.get(msg.client_id, Mode.NONE)
        self._last_mode[msg.client_id] = msg.mode_request
        if msg.client_id != self.holder:
            self.ignored += 0 if msg.estop else 1
            return msg.estop, False, Mode.NONE
        self.latest, self.latest_t, self.timed_out, self._settled = msg, t_s, False, False
        mode = msg.mode_request if msg.mode_request != previous else Mode.NONE
        return msg.estop, msg.clear_estop, mode

    def update(self, t_s: float, dt: float) -> None:
        """Advances the filtered values by one tick of ``dt`` at robot time ``t_s``."""
        if self.latest is not None and not self.timed_out and t_s - self.latest_t > self.limits.timeout_s:
            self.timed_out, self._settled = True, False
        if self._settled:  # every value at its target, nothing new: nothing to do (most ticks)
            return
        src = self.latest
        changed_pose = changed = False
        for name, lim in self.limits.fields.items():
            if src is None:
                target = self.values[name] if not name.endswith("_s") else 0.0
            elif self.timed_out and name.endswith("_s"):
                target = 0.0  # speeds ramp to zero; the pose holds
            else:
                target = getattr(src, name)
            target = min(max(target, lim.lower), lim.upper)
            v = self.values[name]
            if target != v:
                step = lim.rate * dt
                v = target if abs(target - v) <= step else v + math.copysign(step, target - v)
                self.values[name] = v
                changed = True
                if not name.endswith("_s"):
                    changed_pose = True
        if changed_pose:
            self._pose = self._make_pose()
        self._settled = not changed

    @property
    def pose(self) -> PoseCommand:
        """The filtered pose; the same object while it does not change (the core relies on that)."""
        return self._pose

    def _make_pose(self) -> PoseCommand:
        v = self.values
        return PoseCommand(base_height_m=v["height_m"], base_roll_rad=v["roll_rad"], leg_split_m=v["split_m"],
                           wheel_heading_rad=v["heading_rad"], base_twist_rad=v["twist_rad"])


class TeleopGate:
    """Drops replayed and stale teleop messages, per client, before they are used.

    A client's messages must carry a ``seq`` that advances past its last admitted one (a repeat
    or an older one is a replay) and a ``t_s`` within ``bound_s`` of the controller's UNIX clock
    (``now_s``; the stations' clocks are kept synchronised, docs/security.md). A client that
    restarts counts its ``seq`` from 1 again: that is admitted when its ``t_s`` is more than
    ``bound_s`` after the client's last admitted message, which no recorded message can be. At
    most ``max_clients`` are remembered (the least recently admitted forgotten first), so a flood
    of client ids cannot grow the table."""

    def __init__(self, bound_s: float = TELEOP_CLOCK_BOUND_S, max_clients: int = 256):
        self.bound_s, self.max_clients = bound_s, max_clients
        self._last: dict[int, tuple[int, float]] = {}  # client id -> (seq, t_s) of its last admitted message
        self.replayed = 0
        self.stale = 0
        self.last_offset_s: float | None = None  # t_s - now_s of the latest stale message
        self._stale_reported = 0  # the stale count at the last report

    def admit(self, msg: Teleop, now_s: float) -> bool:
        """Whether ``msg``, arriving at controller time ``now_s`` (UNIX seconds), may be used. An
        emergency stop always may (a stale or replayed one is not counted as dropped)."""
        offset = msg.t_s - now_s
        if not abs(offset) <= self.bound_s:  # also NaN
            self.stale += not msg.estop
            self.last_offset_s = offset
            return msg.estop
        last = self._last.get(msg.client_id)
        if last is not None and msg.seq <= last[0] and msg.t_s <= last[1] + self.bound_s:
            self.replayed += not msg.estop
            return msg.estop
        self._last.pop(msg.client_id, None)
        self._last[msg.client_id] = (msg.seq, msg.t_s)
        if len(self._last) > self.max_clients:
            del self._last[next(iter(self._last))]
        return True

    def stale_report_due(self) -> bool:
        """Whether the stale messages so far should be told now: at the 1st, 2nd, 4th, 8th …, so
        a clock off by seconds is told, not flooded."""
        if self.stale > self._stale_reported and (self._stale_reported == 0 or self.stale >= 2 * self._stale_reported):
            self._stale_reported = self.stale
            return True
        return False

    def counters(self) -> dict:
        return {"replayed": self.replayed, "stale": self.stale}


def parse_mode(name) -> Mode:
    """A mode from its name (any case) or number, or a typed error."""
    if isinstance(name, str):
        try:
            return Mode[name.upper()]
        except KeyError:
            pass
    elif isinstance(name, int) and not isinstance(name, bool) and name in Mode._value2member_map_:
        return Mode(name)
    raise InvalidInputError(f"mode {name!r}: expected one of {', '.join(m.name.lower() for m in Mode if m)}")
