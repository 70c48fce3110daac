"""Scripted teleop timelines: what the scripted teleop client plays, and what scenarios are made of.

A timeline is a TOML file of ``[[at]]`` entries, each at a robot time ``t`` [s] counted from the
start of the script. Values hold until an entry changes them (the controller's rate limits make the
ramps)::

    name = "drive course"
    [[at]]
    t = 0.0
    mode = "stand"                 # damp, stand, slide, walk, jump
    height_m = 0.52
    [[at]]
    t = 1.0
    mode = "slide"
    sim = { op = "release" }       # any simulator-control RPC (reset, push, terrain, lock, …)
    [[at]]
    t = 2.0
    speed_m_s = 0.5
    say = "forward 0.5 m/s"        # printed when the entry plays
    [[at]]
    t = 6.0
    end = true                     # the script ends here (default: at the last entry)

Fields of an entry: ``t``, the teleop values (``speed_m_s``, ``yaw_rate_rad_s``, ``height_m``,
``roll_rad``, ``split_m``, ``heading_rad``, ``twist_rad``, ``lateral_speed_m_s``), ``mode``,
``estop``, ``clear_estop``, ``sim`` (one request or a list), ``say``, ``end``, ``manoeuvre``
(``{name = "twist", …}`` or ``"stop"``: see :mod:`whleaper.modes.manoeuvres`), ``lock`` (joint kinds
locked in the simulator and the controller, ``[]`` frees them; play it in DAMP, after a reset),
``controller`` (other fields of the controller's mode RPC, e.g. ``{slope_deg = 15}``).

A scenario is a timeline with ``[[check]]`` pass criteria (:mod:`whleaper.analysis.scenario`).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from whleaper.errors import InvalidInputError
from whleaper.modes.teleop import parse_mode
from whleaper.wire.messages import TELEOP_VALUES, Mode

_ENTRY_FIELDS = {"t", "mode", "estop", "clear_estop", "sim", "say", "end", "manoeuvre", "lock", "controller", *TELEOP_VALUES}


@dataclass(frozen=True)
class Entry:
    t: float
    values: dict[str, float] = field(default_factory=dict)
    mode: Mode = Mode.NONE
    estop: bool | None = None
    clear_estop: bool = False
    sim: tuple[dict, ...] = ()
    say: str = ""
    end: bool = False
    manoeuvre: dict | str | None = None  # {"name", parameters…} or "stop" (the controller's mode RPC)
    lock: tuple[str, ...] | None = None  # joint kinds locked in the simulator and the controller
    controller: dict | None = None  # any other mode-RPC fields, e.g. {"slope_deg": 15}


@dataclass(frozen=True)
class Timeline:
    name: str
    entries: tuple[Entry, ...]
    checks: tuple = ()  # whleaper.analysis.scenario.Check: the pass criteria of a scenario

    @property
    def duration_s(self) -> float:
        ends = [e.t for e in self.entries if e.end]
        return ends[0] if ends else (self.entries[-1].t if self.entries else 0.0)

    def due(self, t_s: float, done: int) -> list[Entry]:
        """Entries not yet played (index ``done`` on) whose time has come at ``t_s``."""
        out = []
        for e in self.entries[done:]:
            if e.t > t_s + 1e-9:
                break
            out.append(e)
        return out


def parse_timeline(doc: dict, name: str = "timeline") -> Timeline:
    if not isinstance(doc, dict):
        raise InvalidInputError(f"{name}: expected a table")
    raw = doc.get("at", [])
    if not isinstance(raw, list) or not raw:
        raise InvalidInputError(f"{name}: expected [[at]] entries")
    entries = []
    for i, item in enumerate(raw):
        where = f"{name}: entry {i + 1}"
        if not isinstance(item, dict):
            raise InvalidInputError(f"{where}: expected a table")
        unknown = set(item) - _ENTRY_FIELDS
        if unknown:
            raise InvalidInputError(f"{where}: unknown field(s) {sorted(unknown)}; fields are {sorted(_ENTRY_FIELDS)}")
        t = item.get("t")
        if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t) or t < 0:
            raise InvalidInputError(f"{where}: 't' must be a time >= 0 s")
        if entries and t < entries[-1].t:
            raise InvalidInputError(f"{where}: times must not decrease ({t} after {entries[-1].t})")
        values = {}
        for k in TELEOP_VALUES:
            if k in item:
                v = item[k]
                if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                    raise InvalidInputError(f"{where}: {k} must be a finite number")
                values[k] = float(v)
        sim = item.get("sim", ())
        sim = (sim,) if isinstance(sim, dict) else tuple(sim)
        if not all(isinstance(s, dict) and isinstance(s.get("op"), str) for s in sim):
            raise InvalidInputError(f"{where}: 'sim' must be a table (or list of tables) with an 'op'")
        manoeuvre = item.get("manoeuvre")
        if manoeuvre is not None and manoeuvre != "stop" and not (
                isinstance(manoeuvre, dict) and isinstance(manoeuvre.get("name"), str)):
            raise InvalidInputError(f'{where}: \'manoeuvre\' must be {{name = …, parameters…}} or "stop"')
        lock = item.get("lock")
        if lock is not None and not (isinstance(lock, list) and all(isinstance(k, str) for k in lock)):
            raise InvalidInputError(f"{where}: 'lock' must be a list of joint kinds, e.g. [\"hip_yaw\"]")
        controller = item.get("controller")
        if controller is not None and not isinstance(controller, dict):
            raise InvalidInputError(f"{where}: 'controller' must be a table of mode-RPC fields, e.g. {{slope_deg = 15}}")
        entries.append(Entry(float(t), values, parse_mode(item["mode"]) if "mode" in item else Mode.NONE,
                             bool(item["estop"]) if "estop" in item else None, bool(item.get("clear_estop", False)),
                             sim, str(item.get("say", "")), bool(item.get("end", False)), manoeuvre,
                             None if lock is None else tuple(lock), controller))
    from whleaper.analysis.scenario import parse_checks
    return Timeline(str(doc.get("name", name)), tuple(entries), parse_checks(doc, name))


def load_timeline(path: Path | str) -> Timeline:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise InvalidInputError(f"timeline {path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError(f"timeline {path}: {exc}") from None
    return parse_timeline(doc, path.stem)
