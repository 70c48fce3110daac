"""Teleop input sources: the gamepad (a fake joystick, or real pygame without a device) and the
keyboard's key logic."""

import io
import os

import pytest

from clients.gamepad import GamepadNotFoundError, GamepadSource, MappingError
from clients.keyboard import KeyboardSource
from whleaper.modes.teleop import TeleopLimits
from whleaper.resources import SCENARIOS_DIR
from whleaper.wire.messages import Mode

# Standard Xbox layout under SDL2 (clients/gamepad.toml).
LX, LY, LT, RX, RY, RT = range(6)
A, B, X, Y, LB, RB, BACK, START = range(8)


class FakeJoystick:
    """Axes at rest (triggers -1), no button, d-pad centred; tests set ``axes``/``buttons``/``hat``."""

    def __init__(self):
        self.axes = [0.0, 0.0, -1.0, 0.0, 0.0, -1.0]
        self.buttons = [False] * 11
        self.hat = (0, 0)

    def get_axis(self, i):
        return self.axes[i]

    def get_button(self, i):
        return self.buttons[i]

    def get_hat(self, i):
        return self.hat

    def get_numaxes(self):
        return len(self.axes)


@pytest.fixture
def pad():
    js = FakeJoystick()
    return js, GamepadSource(joystick=js)


def test_left_stick_speed_dead_zone_and_scale(pad):
    js, src = pad
    js.axes[LY] = -1.0  # fully up
    assert src.poll()["speed_m_s"] == pytest.approx(1.5)
    js.axes[LY] = 1.0
    assert src.poll()["speed_m_s"] == pytest.approx(-1.5)
    js.axes[LY] = -0.05  # inside the 0.1 dead-zone
    assert src.poll()["speed_m_s"] == 0.0
    js.axes[LY], js.axes[LX] = -0.06, 0.06  # radial: |(0.06, 0.06)| = 0.085 is still inside
    assert src.poll()["speed_m_s"] == 0.0
    js.axes[LX] = 0.0
    js.axes[LY] = -0.11  # just outside: (0.11 - 0.1) / 0.9 of full scale, not a jump
    assert src.poll()["speed_m_s"] == pytest.approx(0.01 / 0.9 * 1.5)
    js.axes[LY] = -0.55  # half way between the edge and full deflection
    assert src.poll()["speed_m_s"] == pytest.approx(0.75)


def test_right_stick_right_turns_right(pad):
    js, src = pad
    js.axes[RX] = 1.0
    assert src.poll()["yaw_rate_rad_s"] == pytest.approx(-2.0)
    js.axes[RX] = -0.5
    assert src.poll()["yaw_rate_rad_s"] == pytest.approx(0.4 / 0.9 * 2.0)


def test_triggers_set_height_within_range(pad):
    js, src = pad
    assert src.poll()["height_m"] == pytest.approx(0.52)
    js.axes[RT] = 1.0
    assert src.poll()["height_m"] == pytest.approx(0.58)
    js.axes[RT], js.axes[LT] = -1.0, 1.0
    assert src.poll()["height_m"] == pytest.approx(0.34)
    js.axes[LT] = 0.0  # half pressed: 0.5 of the travel -> (0.5 - 0.1) / 0.9 of 0.18 m down
    assert src.poll()["height_m"] == pytest.approx(0.52 - 0.4 / 0.9 * 0.18)


def test_trigger_reading_zero_before_first_event_is_released():
    js = FakeJoystick()
    js.axes[LT] = js.axes[RT] = 0.0  # what SDL may report until a trigger first moves
    src = GamepadSource(joystick=js)
    assert src.poll()["height_m"] == pytest.approx(0.52)
    js.axes[RT] = 1.0
    assert src.poll()["height_m"] == pytest.approx(0.58)


def test_mode_button_is_edge_triggered(pad):
    js, src = pad
    js.buttons[A] = True
    requests = [src.poll().get("mode_request") for _ in range(5)]  # held for 5 polls
    assert requests == [Mode.STAND, None, None, None, None]
    js.buttons[A] = False
    src.poll()
    js.buttons[B] = True
    assert src.poll()["mode_request"] == Mode.DAMP


def test_take_control_is_one_shot(pad):
    js, src = pad
    js.buttons[LB] = True
    assert [src.poll().get("take_control", False) for _ in range(3)] == [True, False, False]


def test_stick_clicks_release_and_reset_the_simulators_support_once_per_press(pad):
    js, src = pad
    js.buttons[10] = True  # right stick click
    assert [src.poll().get("sim") for _ in range(2)] == [{"op": "release"}, None]
    js.buttons[10], js.buttons[9] = False, True
    assert src.poll().get("sim") == {"op": "reset", "hold": True}


def test_estop_latches_until_clear(pad):
    js, src = pad
    assert src.poll()["estop"] is False
    js.buttons[BACK] = True
    assert src.poll()["estop"] is True
    js.buttons[BACK] = False
    for _ in range(3):
        fields = src.poll()
        assert fields["estop"] is True and "clear_estop" not in fields
    js.buttons[BACK] = js.buttons[START] = True  # clear refused while the stop is held
    assert src.poll()["estop"] is True
    js.buttons[BACK] = js.buttons[START] = False
    src.poll()
    js.buttons[START] = True
    fields = src.poll()
    assert fields["estop"] is False and fields["clear_estop"] is True
    fields = src.poll()  # still held: no second clear
    assert fields["estop"] is False and "clear_estop" not in fields


def test_dpad_steps_roll_and_split_once_per_press(pad):
    js, src = pad
    js.hat = (1, 0)
    for _ in range(3):  # held: one step
        assert src.poll()["roll_rad"] == pytest.approx(0.03)
    for _ in range(40):  # presses beyond the range clamp at the controller's limit
        js.hat = (0, 1)
        src.poll()
        js.hat = (0, 0)
        fields = src.poll()
    assert fields["split_m"] == pytest.approx(TeleopLimits().fields["split_m"].upper)
    js.buttons[RB] = True
    fields = src.poll()
    assert fields["roll_rad"] == 0.0 and fields["split_m"] == 0.0


def test_mapping_file_overrides_keys(tmp_path):
    path = tmp_path / "pad.toml"
    path.write_text("deadzone = 0.2\n[scales]\nspeed_m_s = 1.0\n[buttons]\nstand = 3\nwalk = -1\n")
    js = FakeJoystick()
    src = GamepadSource(path, joystick=js)
    js.axes[LY] = -0.15
    assert src.poll()["speed_m_s"] == 0.0
    js.axes[LY] = -1.0
    assert src.poll()["speed_m_s"] == pytest.approx(1.0)
    js.buttons[Y] = True
    assert src.poll()["mode_request"] == Mode.STAND
    assert src.mapping.scales["yaw_rate_rad_s"] == 2.0  # untouched keys keep the defaults


@pytest.mark.parametrize("text, key", [
    ("[buttons]\nestopp = 6\n", "buttons.estopp"),
    ("deadzone = -0.1\n", "deadzone"),
    ("[axes]\nleft_y = 'one'\n", "axes.left_y"),
    ("[scales]\nspeed_m_s = true\n", "scales.speed_m_s"),
    ("[hat]\nx = 'yaw'\n", "hat.x"),
    ("speed = 1.5\n", "speed"),
    ("buttons = 3\n", "buttons"),
])
def test_bad_mapping_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"bad.toml.*'{key}'") as info:
        GamepadSource(path, joystick=FakeJoystick())
    assert isinstance(info.value, MappingError)


def test_mapping_index_beyond_device_axes(tmp_path):
    path = tmp_path / "pad.toml"
    path.write_text("[axes]\nright_trigger = 7\n")
    with pytest.raises(MappingError, match="axes.right_trigger.*6 axes"):
        GamepadSource(path, joystick=FakeJoystick())


def test_missing_gamepad_raises_typed_error(monkeypatch):
    import pygame
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)  # whatever this machine has plugged in
    with pytest.raises(GamepadNotFoundError, match="no gamepad found.*connected.*--keyboard"):
        GamepadSource()
    assert not pygame.joystick.get_init()  # the source gave back what it initialised


def test_real_pygame_quit_event_ends_polling(monkeypatch):
    import pygame
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    js = FakeJoystick()
    js.get_name, js.get_numbuttons, js.get_numhats = (lambda: "fake pad"), (lambda: 11), (lambda: 1)
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 1)
    monkeypatch.setattr(pygame.joystick, "Joystick", lambda i: js)
    src = GamepadSource()
    try:
        js.axes[LY] = -1.0
        assert src.poll()["speed_m_s"] == pytest.approx(1.5)
        pygame.event.post(pygame.event.Event(pygame.QUIT))
        assert src.poll() is None
    finally:
        src.close()
    assert not pygame.joystick.get_init()


@pytest.fixture
def keys():
    return KeyboardSource(stdin=io.StringIO(), out=io.StringIO())


def test_keyboard_speed_steps_and_space(keys):
    for _ in range(5):
        fields = keys.handle_key("w")
    assert fields == {"speed_m_s": pytest.approx(0.5)}
    for _ in range(30):
        keys.handle_key("w")
    assert keys.handle_key("w")["speed_m_s"] == pytest.approx(1.5)
    assert keys.handle_key("a")["yaw_rate_rad_s"] == pytest.approx(0.2)  # a: turn left, positive
    assert keys.handle_key(" ") == {"speed_m_s": 0.0, "yaw_rate_rad_s": 0.0}
    assert keys.handle_key("s")["speed_m_s"] == pytest.approx(-0.1)


def test_keyboard_pose_clamps(keys):
    for _ in range(30):
        fields = keys.handle_key("r")
    assert fields["height_m"] == pytest.approx(0.58)
    for _ in range(30):
        fields = keys.handle_key("f")
    assert fields["height_m"] == pytest.approx(0.34)
    for _ in range(30):
        fields = keys.handle_key("c")
    assert fields["split_m"] == 0.0
    assert keys.handle_key("q")["roll_rad"] == pytest.approx(0.02)


def test_keyboard_commands(keys):
    assert keys.handle_key("2") == {"mode_request": Mode.STAND}
    assert keys.handle_key("1") == {"mode_request": Mode.DAMP}
    assert keys.handle_key("x") == {"estop": True}
    assert keys.handle_key("u") == {"estop": False, "clear_estop": True}
    assert keys.handle_key("t") == {"take_control": True}
    assert keys.handle_key("g") == {"sim": {"op": "release"}}  # simulator: off the support
    assert keys.handle_key("h") == {"sim": {"op": "reset", "hold": True}}
    assert keys.handle_key("6") == {"manoeuvre": {"name": "twist"}}  # through the mode RPC
    assert keys.handle_key("m") == {"manoeuvre": "stop"}
    assert keys.handle_key("?") == {}
    assert keys.handle_key("\x03") is None
    assert keys.handle_key("\x1b") is None


def test_keyboard_poll_reads_pending_keys_without_blocking():
    r, w = os.pipe()
    with os.fdopen(r) as stdin, os.fdopen(w, "w") as typed:
        src = KeyboardSource(stdin=stdin, out=io.StringIO())
        assert src.poll() == {}  # nothing typed: returns at once
        typed.write("www2\x1b[A")  # three w, STAND, arrow up (another w), in one read
        typed.flush()
        assert src.poll() == {"speed_m_s": pytest.approx(0.4), "mode_request": Mode.STAND}
        assert src.poll() == {}
        typed.write("\x1b")
        typed.flush()
        assert src.poll() is None
        src.close()


def test_keyboard_status_line():
    import numpy as np
    out = io.StringIO()
    src = KeyboardSource(stdin=io.StringIO(), out=out)
    tel = {"mode": Mode.SLIDE, "flags": 0, "lqr_state": np.array([1.25, 0.5, 0.01, 0.0]),
           "pose_command": np.array([0.5, 0, 0, 0, 0]), "speed_command": np.array([0.5, -0.2])}
    src.show(tel)
    line = out.getvalue().split("\n")[-1]
    assert line.startswith("\rSLIDE") and "+1.25 m" in line and "height 0.500 m" in line and "-0.20 rad/s" in line


def test_a_scenario_asks_a_same_meaning_request_again_once_when_it_timed_out(capsys):
    """A lock or slope request whose answer did not come in time is asked once more (and said);
    a second timeout is the run's error."""
    from clients.teleop import _again_on_timeout
    calls = []

    def slow_once():
        calls.append(1)
        if len(calls) == 1:
            raise TimeoutError("no reply from whleaper/x/rpc/mode within 5.0 s")
        return {"ok": True}
    assert _again_on_timeout(slow_once, "controller lock") == {"ok": True} and len(calls) == 2
    assert "[teleop] controller lock: no reply" in capsys.readouterr().err

    def never():
        raise TimeoutError("no reply")
    with pytest.raises(TimeoutError):
        _again_on_timeout(never, "sim lock")


def test_a_scenario_variant_says_the_lock_it_plays_not_the_one_its_script_was_written_with():
    """The 8-DOF obstacle course (hip yaw locked by ``with_locks``) said 'all joints free' at its
    start: each entry with a lock now says what it locks."""

    from clients.teleop import _describe, with_locks
    from whleaper.analysis.timeline import load_timeline
    course = load_timeline(SCENARIOS_DIR / "obstacle_avoidance.toml")
    assert "lock none" in _describe(course.entries[0])
    first = with_locks(course, ("hip_yaw",)).entries[0]
    assert "lock hip_yaw" in _describe(first) and "free" not in _describe(first)
