"""Keyboard input of the teleop client, from the terminal it runs in.

    python -m clients.teleop --keyboard

:class:`KeyboardSource` is the input source of :func:`clients.teleop.run_interactive`. Each key
steps a command held in the source (:data:`HELP` lists them); the terminal is put in cbreak mode
without echo or signals while it runs, so keys arrive one by one and Ctrl-C quits through the
source like Esc, and :meth:`KeyboardSource.close` restores it. The key logic is
:meth:`KeyboardSource.handle_key`, a pure function of the source's state (tests call it directly).
"""

from __future__ import annotations

import math
import os
import select
import sys
import termios
from typing import TextIO

from whleaper.modes.teleop import TeleopLimits
from whleaper.wire.messages import TELEMETRY_ESTOP, Mode, Teleop

LIMITS = TeleopLimits().fields  # the controller's range of every teleop field
SPEED_STEP_M_S, SPEED_MAX_M_S = 0.1, 1.5
YAW_STEP_RAD_S, YAW_MAX_RAD_S = 0.2, 2.0
HEIGHT_STEP_M, ROLL_STEP_RAD, SPLIT_STEP_M = 0.02, 0.02, 0.01
ESC, CTRL_C = "\x1b", "\x03"
ARROWS = {"A": "w", "B": "s", "C": "d", "D": "a"}  # ESC [ A..D: up, down, right, left

# key: (field, step, lower, upper)
STEPS = {
    "w": ("speed_m_s", SPEED_STEP_M_S, -SPEED_MAX_M_S, SPEED_MAX_M_S),
    "s": ("speed_m_s", -SPEED_STEP_M_S, -SPEED_MAX_M_S, SPEED_MAX_M_S),
    "a": ("yaw_rate_rad_s", YAW_STEP_RAD_S, -YAW_MAX_RAD_S, YAW_MAX_RAD_S),
    "d": ("yaw_rate_rad_s", -YAW_STEP_RAD_S, -YAW_MAX_RAD_S, YAW_MAX_RAD_S),
    "r": ("height_m", HEIGHT_STEP_M, LIMITS["height_m"].lower, LIMITS["height_m"].upper),
    "f": ("height_m", -HEIGHT_STEP_M, LIMITS["height_m"].lower, LIMITS["height_m"].upper),
    "q": ("roll_rad", ROLL_STEP_RAD, LIMITS["roll_rad"].lower, LIMITS["roll_rad"].upper),
    "e": ("roll_rad", -ROLL_STEP_RAD, LIMITS["roll_rad"].lower, LIMITS["roll_rad"].upper),
    "z": ("split_m", SPLIT_STEP_M, LIMITS["split_m"].lower, LIMITS["split_m"].upper),
    "c": ("split_m", -SPLIT_STEP_M, LIMITS["split_m"].lower, LIMITS["split_m"].upper),
}
MODES = {"1": Mode.DAMP, "2": Mode.STAND, "3": Mode.SLIDE, "4": Mode.WALK, "5": Mode.JUMP}
# Manoeuvres (in SLIDE; whleaper/modes/manoeuvres.py), started through the controller's mode RPC.
MANOEUVRE_KEYS = {"6": {"name": "twist"}, "7": {"name": "obstacle_avoidance"}, "8": {"name": "skate_turn"},
                  "9": {"name": "knee_swing"}, "0": {"name": "squat"}, "m": "stop"}
# Simulator only: take the robot off its support (after SLIDE), or put it back on (after a fall).
SIM_KEYS = {"g": {"op": "release"}, "h": {"op": "reset", "hold": True}}

HELP = f"""\
keyboard teleop:
  w / s   speed +/- {SPEED_STEP_M_S} m/s (up to +/-{SPEED_MAX_M_S})    arrows: same as w a s d
  a / d   yaw rate +/- {YAW_STEP_RAD_S} rad/s (a: turn left)   space: speed and yaw rate to 0
  r / f   height +/- {HEIGHT_STEP_M} m    q / e  roll +/- {ROLL_STEP_RAD} rad    z / c  split +/- {SPLIT_STEP_M} m
  1 DAMP  2 STAND  3 SLIDE  4 WALK  5 JUMP    t  take control
  manoeuvres (in SLIDE): 6 twist  7 obstacle avoidance  8 skate turn (needs speed)  9 knee swing  0 squat  m stop
  x  EMERGENCY STOP    u  clear the emergency stop    Esc / Ctrl-C  quit
  simulator: g  release the support (after 3 SLIDE)    h  back onto the support (reset)"""


class KeyboardSource:
    """Teleop fields from single key presses (see :data:`HELP`); values in SI units."""

    def __init__(self, stdin: TextIO | None = None, out: TextIO | None = None):
        self.stdin = stdin if stdin is not None else sys.stdin
        self.out = out if out is not None else sys.stdout
        self.values = {"speed_m_s": 0.0, "yaw_rate_rad_s": 0.0, "height_m": Teleop(client_id=1).height_m,
                       "roll_rad": 0.0, "split_m": 0.0}
        self._saved_tty = None  # terminal attributes to restore, when this source changed them
        if self.stdin.isatty():
            fd = self.stdin.fileno()
            self._saved_tty = termios.tcgetattr(fd)
            mode = termios.tcgetattr(fd)
            mode[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG)  # lflag: cbreak, no echo, Ctrl-C as a key
            mode[6][termios.VMIN], mode[6][termios.VTIME] = 1, 0
            termios.tcsetattr(fd, termios.TCSANOW, mode)
        print(HELP, file=self.out, flush=True)

    def handle_key(self, key: str) -> dict | None:
        """The teleop fields one key changes (``{}`` for an unknown key), or None to quit."""
        if key in (ESC, CTRL_C):
            return None
        key = key.lower()
        if key in STEPS:
            name, step, lower, upper = STEPS[key]
            self.values[name] = min(max(round(self.values[name] + step, 6), lower), upper) + 0.0
            return {name: self.values[name]}
        if key == " ":
            self.values["speed_m_s"] = self.values["yaw_rate_rad_s"] = 0.0
            return {"speed_m_s": 0.0, "yaw_rate_rad_s": 0.0}
        if key in MODES:
            return {"mode_request": MODES[key]}
        if key == "x":
            return {"estop": True}
        if key == "u":
            return {"estop": False, "clear_estop": True}
        if key == "t":
            return {"take_control": True}
        if key in SIM_KEYS:
            return {"sim": dict(SIM_KEYS[key])}
        if key in MANOEUVRE_KEYS:
            spec = MANOEUVRE_KEYS[key]
            return {"manoeuvre": dict(spec) if isinstance(spec, dict) else spec}
        return {}

    def _pending_keys(self) -> list[str]:
        """The keys typed since the last call (arrow keys translated to w a s d), without waiting."""
        fd = self.stdin.fileno()
        text = ""
        while select.select([fd], [], [], 0)[0]:
            chunk = os.read(fd, 1024)
            if not chunk:  # end of input
                break
            text += chunk.decode(errors="replace")
        keys, i = [], 0
        while i < len(text):
            if text[i] == ESC and text[i + 1:i + 2] in ("[", "O"):  # an escape sequence, not the Esc key
                end = i + 2
                while end < len(text) and not text[end].isalpha() and text[end] != "~":
                    end += 1
                if end < len(text) and text[end] in ARROWS:
                    keys.append(ARROWS[text[end]])
                i = end + 1
            else:
                keys.append(text[i])
                i += 1
        return keys

    def poll(self) -> dict | None:
        """The fields changed by the keys typed since the last poll (``{}``: none), or None to quit."""
        fields: dict = {}
        for key in self._pending_keys():
            changed = self.handle_key(key)
            if changed is None:
                return None
            fields.update(changed)
        return fields

    def show(self, tel: dict) -> None:
        """Overwrites the status line with telemetry ``tel`` (a decoded telemetry dict)."""
        mode = Mode(tel["mode"]).name if tel["mode"] in Mode._value2member_map_ else str(tel["mode"])
        x, v, tilt, _ = tel["lqr_state"]
        speed, yaw_rate = tel["speed_command"]
        estop = "  EMERGENCY STOP" if tel["flags"] & TELEMETRY_ESTOP else ""
        print(f"\r{mode:<5}  x {x:+7.2f} m  v {v:+5.2f} m/s  tilt {math.degrees(tilt):+5.1f} deg  "
              f"height {tel['pose_command'][0]:.3f} m  command {speed:+5.2f} m/s {yaw_rate:+5.2f} rad/s{estop:<16}",
              end="", file=self.out, flush=True)

    def close(self) -> None:
        """Restores the terminal (when this source changed it) and ends the status line."""
        if self._saved_tty is not None:
            termios.tcsetattr(self.stdin.fileno(), termios.TCSADRAIN, self._saved_tty)
            self._saved_tty = None
        print(file=self.out, flush=True)
