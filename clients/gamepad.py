"""Xbox-style gamepad input of the teleop client, read through pygame (SDL2).

    python -m clients.teleop --gamepad [--mapping FILE]

:class:`GamepadSource` is the input source of :func:`clients.teleop.run_interactive`: every
:meth:`GamepadSource.poll` reads the sticks, triggers, d-pad and buttons and returns the teleop
fields to send. Which axis or button does what, the scales and the dead-zone come from a TOML
mapping, ``clients/gamepad.toml`` by default (it documents the layout); a file given with
``--mapping`` only needs the keys it changes.

pygame runs headless (SDL's dummy video and audio drivers): no window opens, and joystick events
arrive without focus. Tests inject a ``joystick`` (any object with ``get_axis(i)``,
``get_button(i)``, ``get_hat(i)``, optionally ``get_numaxes()``, ``get_numbuttons()``,
``get_numhats()``) and need neither pygame nor a device.
"""

from __future__ import annotations

import math
import os
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from whleaper.errors import InvalidInputError
from whleaper.modes.teleop import TeleopLimits
from whleaper.wire.messages import Mode

DEFAULT_MAPPING = Path(__file__).parent / "gamepad.toml"
LIMITS = TeleopLimits().fields  # the controller's range of every teleop field
POSE_FIELDS = {"roll": "roll_rad", "split": "split_m", "heading": "heading_rad", "twist": "twist_rad"}
# Simulator only: take the robot off its support (after SLIDE), or put it back on (after a fall).
SIM_BUTTONS = {"release_support": {"op": "release"}, "reset_support": {"op": "reset", "hold": True}}
# Mode buttons in priority order: pressed in the same poll, DAMP wins.
MODE_BUTTONS = {"damp": Mode.DAMP, "stand": Mode.STAND, "slide": Mode.SLIDE, "walk": Mode.WALK, "jump": Mode.JUMP}

# Every key of a mapping file and the kind of value it takes (checked by :func:`_check_value`).
_SCHEMA: dict[str, str | dict[str, str]] = {
    "deadzone": "fraction",
    "axes": {name: "index" for name in ("left_x", "left_y", "left_trigger", "right_x", "right_y", "right_trigger")},
    "scales": {name: "nonnegative" for name in ("speed_m_s", "yaw_rate_rad_s", "lateral_speed_m_s", "height_m",
                                                "height_up_m", "height_down_m")},
    "hat": {"index": "optional_index", "x": "pose", "x_step": "number", "y": "pose", "y_step": "number"},
    "buttons": {name: "optional_index" for name in (*MODE_BUTTONS, "take_control", "reset_pose", "estop",
                                                    "clear_estop", *SIM_BUTTONS)},
}


class GamepadNotFoundError(RuntimeError):
    """pygame sees no gamepad (joystick 0)."""


class MappingError(InvalidInputError):
    """A gamepad mapping file is unreadable or malformed: unknown key, wrong type, bad value."""


@dataclass(frozen=True)
class GamepadMapping:
    """A validated mapping: SDL indices (-1: not mapped), scales in SI units, dead-zone fraction."""

    source: str  # the file(s) it came from, for messages
    deadzone: float
    axes: dict[str, int]
    scales: dict[str, float]
    hat: dict[str, int | float | str]
    buttons: dict[str, int]


def _check_value(value, kind: str, where: str) -> None:
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind in ("index", "optional_index"):
        lowest = 0 if kind == "index" else -1
        if not isinstance(value, int) or isinstance(value, bool) or value < lowest:
            raise MappingError(f"{where} must be an integer index >= {lowest}, got {value!r}")
    elif kind == "pose":
        if value not in (*POSE_FIELDS, "none"):
            raise MappingError(f"{where} must be one of {', '.join(map(repr, (*POSE_FIELDS, 'none')))}, got {value!r}")
    elif not is_number or not math.isfinite(value):
        raise MappingError(f"{where} must be a finite number, got {value!r}")
    elif kind == "nonnegative" and value < 0:
        raise MappingError(f"{where} must be >= 0, got {value!r}")
    elif kind == "fraction" and not 0 <= value < 1:
        raise MappingError(f"{where} must be in [0, 1), got {value!r}")


def _read_mapping(path: Path, complete: bool) -> dict:
    """The checked tables of mapping file ``path``; ``complete``: every key must be there."""
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise MappingError(f"{path}: cannot read the gamepad mapping ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise MappingError(f"{path}: not valid TOML ({exc})") from None
    for key, value in doc.items():
        if key not in _SCHEMA:
            raise MappingError(f"{path}: unknown key '{key}' (expected {', '.join(_SCHEMA)})")
        schema = _SCHEMA[key]
        if isinstance(schema, str):
            _check_value(value, schema, f"{path}: '{key}'")
            continue
        if not isinstance(value, dict):
            raise MappingError(f"{path}: '{key}' must be a table ([{key}])")
        for sub, v in value.items():
            if sub not in schema:
                raise MappingError(f"{path}: unknown key '{key}.{sub}' (expected {', '.join(schema)})")
            _check_value(v, schema[sub], f"{path}: '{key}.{sub}'")
    if complete:
        for key, schema in _SCHEMA.items():
            if key not in doc:
                raise MappingError(f"{path}: missing key '{key}'")
            for sub in schema if isinstance(schema, dict) else ():
                if sub not in doc[key]:
                    raise MappingError(f"{path}: missing key '{key}.{sub}'")
    return doc


def load_mapping(path: Path | None = None) -> GamepadMapping:
    """The default mapping (``clients/gamepad.toml``) with the keys of ``path`` replacing its own."""
    doc = _read_mapping(DEFAULT_MAPPING, complete=True)
    source = str(DEFAULT_MAPPING)
    if path is not None and Path(path).resolve() != DEFAULT_MAPPING.resolve():
        for key, value in _read_mapping(Path(path), complete=False).items():
            if isinstance(value, dict):
                doc[key].update(value)
            else:
                doc[key] = value
        source = str(path)
    return GamepadMapping(source=source, deadzone=float(doc["deadzone"]), axes=dict(doc["axes"]),
                          scales={k: float(v) for k, v in doc["scales"].items()}, hat=dict(doc["hat"]),
                          buttons=dict(doc["buttons"]))


def radial_deadzone(x: float, y: float, deadzone: float) -> tuple[float, float]:
    """Stick deflection (``x``, ``y``, each -1..1) after a radial dead-zone: 0 within radius
    ``deadzone``, beyond it the magnitude rescaled to rise continuously from 0 at the edge to 1 at
    full deflection (clamped at 1, for pads whose corners read beyond the unit circle)."""
    r = math.hypot(x, y)
    if r <= deadzone:
        return 0.0, 0.0
    gain = min(1.0, (r - deadzone) / (1.0 - deadzone)) / r
    return x * gain, y * gain


def trigger_press(raw: float, deadzone: float) -> float:
    """How far a trigger is pressed, 0..1, from its SDL axis (-1 released .. 1 fully pressed), with
    an axial dead-zone rescaled like the sticks'."""
    t = min(1.0, max(0.0, (raw + 1.0) / 2.0))
    return 0.0 if t <= deadzone else (t - deadzone) / (1.0 - deadzone)


def _clamp(name: str, value: float) -> float:
    """``value`` within the controller's range of teleop field ``name`` (never -0.0)."""
    lim = LIMITS[name]
    return min(max(value, lim.lower), lim.upper) + 0.0


class GamepadSource:
    """Teleop fields from a gamepad, read at each :meth:`poll` (see ``clients/gamepad.toml``).

    Sticks and triggers give absolute values (speed [m/s], yaw rate [rad/s], lateral speed [m/s],
    height [m]); each d-pad press steps a pose value (roll [rad], split [m], heading or twist
    [rad]); mode, take-control, reset-pose and clear-estop buttons act on their press edge only;
    the emergency stop latches here until the clear button.
    """

    def __init__(self, mapping_path: Path | None = None, joystick=None):
        self.mapping = load_mapping(mapping_path)
        self._pygame = None  # the pygame module, when this source reads a real gamepad
        self._initialised: list = []  # pygame subsystems this source initialised (quit by close)
        self.joystick = joystick if joystick is not None else self._open_joystick()
        try:
            self._check_device()
        except MappingError:
            self.close()
            raise
        self._held = {name: False for name in self.mapping.buttons}
        self._hat = (0, 0)
        # SDL may report a trigger as 0 (half pressed) until its first event: trust it once it moved.
        self._trigger_seen = {"left_trigger": False, "right_trigger": False}
        self._estop = False
        self._pose = {name: 0.0 for name in POSE_FIELDS.values()}

    def _open_joystick(self):
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # stdout carries the READY line
        try:
            import pygame
        except ModuleNotFoundError as exc:
            raise ModuleNotFoundError("the gamepad needs pygame (pip install pygame); or use --keyboard") from exc
        for subsystem in (pygame.display, pygame.joystick):  # the display subsystem runs the event queue
            if not subsystem.get_init():
                subsystem.init()
                self._initialised.append(subsystem)
        self._pygame = pygame
        if pygame.joystick.get_count() == 0:
            self.close()
            raise GamepadNotFoundError(
                "no gamepad found: pygame (SDL) sees no joystick. Check that the controller is switched on and "
                "connected (USB cable, or Bluetooth paired and connected), that this user may read it (Linux: "
                "/dev/input/event* and /dev/input/js*, usually the 'input' group) and that no other program "
                "grabs it; or drive with --keyboard")
        js = pygame.joystick.Joystick(0)
        print(f"[gamepad] {js.get_name()}: {js.get_numaxes()} axes, {js.get_numbuttons()} buttons, "
              f"{js.get_numhats()} hats; mapping {self.mapping.source}", file=sys.stderr, flush=True)
        return js

    def _check_device(self) -> None:
        """Every mapped index exists on the device (where it tells its counts)."""
        m = self.mapping
        for table, method, indices in (("axes", "get_numaxes", m.axes), ("buttons", "get_numbuttons", m.buttons),
                                       ("hat", "get_numhats", {"index": m.hat["index"]})):
            count = getattr(self.joystick, method, None)
            if count is None:
                continue
            n = count()
            for key, i in indices.items():
                if i >= n:
                    raise MappingError(f"{m.source}: '{table}.{key}' = {i}, but the gamepad has {n} "
                                       f"{method.removeprefix('get_num')} (indices 0..{n - 1})")

    def _trigger(self, name: str) -> float:
        raw = self.joystick.get_axis(self.mapping.axes[name])
        if not self._trigger_seen[name]:
            if raw == 0.0:
                return 0.0
            self._trigger_seen[name] = True
        return trigger_press(raw, self.mapping.deadzone)

    def _step_pose(self) -> None:
        """One step of the d-pad's pose values on each new press of a d-pad direction."""
        hat = self.mapping.hat
        if hat["index"] < 0:
            return
        now = tuple(self.joystick.get_hat(hat["index"]))
        for axis, value, before in zip("xy", now, self._hat):
            if value != 0 and value != before and hat[axis] != "none":
                name = POSE_FIELDS[hat[axis]]
                self._pose[name] = _clamp(name, self._pose[name] + value * hat[f"{axis}_step"])
        self._hat = now

    def poll(self) -> dict | None:
        """The teleop fields to send now (every value, each poll), or None to quit (pygame's QUIT
        event, or the gamepad unplugged: the controller then ramps the speeds to zero)."""
        if self._pygame is not None:
            for event in self._pygame.event.get():
                if event.type == self._pygame.QUIT:
                    return None
                if (event.type == self._pygame.JOYDEVICEREMOVED
                        and event.instance_id == self.joystick.get_instance_id()):
                    print("[gamepad] gamepad disconnected: quitting", file=sys.stderr, flush=True)
                    return None
        js, axes, scales, dz = self.joystick, self.mapping.axes, self.mapping.scales, self.mapping.deadzone
        lx, ly = radial_deadzone(js.get_axis(axes["left_x"]), js.get_axis(axes["left_y"]), dz)
        rx, _ = radial_deadzone(js.get_axis(axes["right_x"]), js.get_axis(axes["right_y"]), dz)
        height = (scales["height_m"] + self._trigger("right_trigger") * scales["height_up_m"]
                  - self._trigger("left_trigger") * scales["height_down_m"])
        fields = {  # stick up and stick left read negative: forward and left are positive commands
            "speed_m_s": _clamp("speed_m_s", -ly * scales["speed_m_s"]),
            "yaw_rate_rad_s": _clamp("yaw_rate_rad_s", -rx * scales["yaw_rate_rad_s"]),
            "lateral_speed_m_s": _clamp("lateral_speed_m_s", -lx * scales["lateral_speed_m_s"]),
            "height_m": _clamp("height_m", height),
        }
        held = {name: i >= 0 and bool(js.get_button(i)) for name, i in self.mapping.buttons.items()}
        pressed = {name for name, down in held.items() if down and not self._held[name]}
        self._held = held
        self._step_pose()
        if "reset_pose" in pressed:
            self._pose = {name: 0.0 for name in self._pose}
        fields.update(self._pose)
        mode = next((mode for name, mode in MODE_BUTTONS.items() if name in pressed), None)
        if mode is not None:
            fields["mode_request"] = mode
        if "take_control" in pressed:
            fields["take_control"] = True
        for name, request in SIM_BUTTONS.items():
            if name in pressed:
                fields["sim"] = dict(request)
        if held["estop"]:
            self._estop = True
        elif "clear_estop" in pressed:
            self._estop = False
            fields["clear_estop"] = True
        fields["estop"] = self._estop
        return fields

    def close(self) -> None:
        """Quits the pygame subsystems this source initialised (none for an injected joystick)."""
        while self._initialised:
            self._initialised.pop().quit()
