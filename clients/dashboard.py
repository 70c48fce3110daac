"""``whleaper dashboard``: the operator's page in a browser (viser), live from the controller's
telemetry.

    whleaper dashboard                                # http://127.0.0.1:8080, robot id 'whleaper'
    ssh -L 8080:127.0.0.1:8080 robot.local            # the operator's machine: the page over SSH
    whleaper dashboard --host 0.0.0.0 --token new     # or served on the network behind a token

Off loopback the page needs an access token (``--token``; clients/webgate.py): a ``--host`` that
is not this machine only is refused without one (docs/security.md).

It shows the robot in 3D in its estimated pose (joint angles from telemetry; base orientation from
roll, pitch, yaw; position integrated from the forward speed along the yaw; the wheels on the
ground), the mode, the attitude and speed, the equivalent pendulum and the LQR state, every joint's
angle and commanded torque against its limits, the controller's timing and fault counters, and
plots of the last ``--history`` seconds. Controls: the mode buttons (mode RPC), sliders for height,
roll, split and heading (sent as teleop once "drive from this page" takes control), and an
emergency stop that needs nothing but this process: a teleop emergency stop (any client may send
one) and the mode RPC's.

Telemetry arrives at 100 Hz and is only decoded and queued in zenoh's callback; the page is
refreshed at ``--rate`` (10 Hz), the plots at a quarter of that, from histories decimated to
20 Hz; the 3D scene is sent only when something visible moved, and nothing is drawn while no
browser is connected. Neither the controller nor the network sees more than one extra telemetry
subscriber.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import threading
import time
from collections import deque

import numpy as np

from clients.teleop import TeleopSender
from clients.webgate import TokenGate, new_token
from whleaper.model.joints import JOINT_NAMES
from whleaper.model.params import DEFAULT_URDF_FILE
from whleaper.model.robot import load_whleaper
from whleaper.modes.motors import CommandLimits
from whleaper.modes.teleop import TeleopLimits
from whleaper.net.client import StackClient
from whleaper.net.processes import free_port
from whleaper.net.transport import add_common_arguments, interrupt_on_sigint, is_loopback, log
from whleaper.rotations import rpy_matrix, rpy_to_wxyz
from whleaper.wire.messages import Mode, decode_telemetry

NAME = "dashboard"
PLOTTED = (  # (title, [(series label, telemetry field, index or None, scale)])
    ("attitude [°]", [("pitch", "pitch_rad", None, 180 / math.pi), ("roll", "roll_rad", None, 180 / math.pi)]),
    ("forward speed [m/s]", [("measured", "lqr_state", 1, 1.0), ("command", "speed_command", 0, 1.0)]),
    ("wheel torque [N·m]", [("left", "wheel_torque_nm", 0, 1.0), ("right", "wheel_torque_nm", 1, 1.0)]),
    ("controller compute [µs]", [("p50", "compute_us", 0, 1.0), ("p99", "compute_us", 1, 1.0)]),
)


class History:
    """The last ``seconds`` of telemetry fields, one sample per ``1/rate_hz`` of robot time (the
    100 Hz telemetry decimated for display)."""

    def __init__(self, seconds: float = 10.0, rate_hz: float = 20.0):
        self.seconds, self.period = seconds, 1.0 / rate_hz
        n = int(seconds * rate_hz) + 1
        self.t: deque = deque(maxlen=n)
        self.series = {(f, i): deque(maxlen=n) for _, lines in PLOTTED for _, f, i, _ in lines}
        self._next_t = -math.inf

    def add(self, tel: dict) -> bool:
        t = tel["t_s"]
        if t < self._next_t - 1.0:  # the robot's clock went back (a simulator reset): start over
            self.clear()
        if t < self._next_t - 0.1 * self.period:  # (a tolerance: sample times are not exact multiples)
            return False
        self._next_t = t + self.period
        self.t.append(t)
        for (f, i), values in self.series.items():
            v = tel[f]
            values.append(float(v if i is None else v[i]))
        return True

    def clear(self) -> None:
        self.t.clear()
        for values in self.series.values():
            values.clear()
        self._next_t = -math.inf

    def data(self, lines) -> tuple[np.ndarray, ...]:
        """uPlot data for a panel: time relative to now [s], then one array per line."""
        t = np.asarray(self.t, float)
        rel = t - (t[-1] if len(t) else 0.0)
        return (rel, *(np.asarray(self.series[(f, i)], float) * k for _, f, i, k in lines))


class PoseEstimate:
    """The base's planar position, integrated from the telemetry's forward speed along its yaw
    (the controller estimates speed, not position: this drifts like any odometry)."""

    def __init__(self):
        self.x = self.y = 0.0
        self._t = None

    def update(self, tel: dict) -> None:
        t = tel["t_s"]
        if self._t is not None and 0.0 < t - self._t < 0.5:
            v, yaw = float(tel["lqr_state"][1]), tel["yaw_rad"]
            self.x += v * math.cos(yaw) * (t - self._t)
            self.y += v * math.sin(yaw) * (t - self._t)
        elif self._t is not None and t < self._t:  # reset
            self.x = self.y = 0.0
        self._t = t


class Dashboard:
    def __init__(self, client: StackClient, host: str = "127.0.0.1", port: int = 8080, rate_hz: float = 10.0,
                 history_s: float = 10.0, client_id: int | None = None, token: str | None = None):
        """``token``: the page is served on ``host:port`` behind this access token
        (:class:`clients.webgate.TokenGate`), viser itself on a loopback port."""
        import viser
        import yourdfpy
        from viser.extras import ViserUrdf

        self.client, self.rate_hz = client, rate_hz
        self.robot = load_whleaper()
        self.limits = CommandLimits.for_robot(self.robot)
        self.teleop_limits = TeleopLimits().fields
        self.client_id = client_id or random.Random(time.time_ns()).randrange(1, 2 ** 31)
        self.latest: deque = deque(maxlen=256)  # decoded telemetry, from zenoh's callback
        self.history = History(history_s, 20.0)
        self.pose = PoseEstimate()
        self.received = self.decode_errors = self.refreshes = self.backlog_drops = 0
        self.events: deque = deque(maxlen=6)
        self.last_tel: dict | None = None
        self._drawn = None  # the joint angles and base pose last drawn
        self._stop = threading.Event()
        self.teleop = TeleopSender(client, self.client_id, take_control=False)  # takes control on "drive"

        self.gate = None
        if token is None:
            self.server = viser.ViserServer(host=host, port=port, label="Whleaper", verbose=False)
            self.port = self.server.get_port()
        else:
            self.server = viser.ViserServer(host="127.0.0.1", port=free_port(), label="Whleaper", verbose=False)
            self.gate = TokenGate(host, port, self.server.get_port(), token)
            self.port = self.gate.start()
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = (1.3, -1.3, 0.9)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.35)
        self.server.scene.add_grid("/ground", width=20.0, height=20.0, cell_size=0.25, section_size=1.0)
        self.base_frame = self.server.scene.add_frame("/robot", show_axes=False)
        self.urdf = yourdfpy.URDF.load(str(DEFAULT_URDF_FILE), load_meshes=False, build_scene_graph=True)
        self.viser_urdf = ViserUrdf(self.server, self.urdf, root_node_name="/robot", mesh_color_override=(0.35, 0.45, 0.6))
        self._urdf_joints = list(self.viser_urdf.get_actuated_joint_names())
        self._urdf_order = [JOINT_NAMES.index(j) for j in self._urdf_joints]
        self.wheel_radius = self.robot.wheel_radius_m
        self._build_gui()
        self._subs = [client.session.declare_subscriber(client.keys.telemetry, self._on_telemetry),
                      client.session.declare_subscriber(client.keys.events, self._on_event)]

    # --- zenoh callbacks: decode, queue, return -----------------------------------------------

    def _on_telemetry(self, sample) -> None:
        try:
            tel = decode_telemetry(sample.payload.to_bytes())
        except ValueError:
            self.decode_errors += 1
            return
        if len(self.latest) == self.latest.maxlen:
            self.backlog_drops += 1  # the page fell that far behind: the oldest goes unseen
        self.latest.append(tel)
        self.received += 1

    def _on_event(self, sample) -> None:
        try:
            import json
            ev = json.loads(sample.payload.to_bytes())
            self.events.append(f"{ev.get('service', '?')}: {ev.get('kind', '?')}: {ev.get('message', '')}")
        except (ValueError, AttributeError):
            self.decode_errors += 1

    # --- the page -----------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False)
        self.estop_button = gui.add_button("EMERGENCY STOP", color="red", icon=None,
                                           hint="latches DAMP; needs only this page")
        self.estop_button.on_click(lambda _: self._in_thread(self.emergency_stop))
        self.status = gui.add_markdown("**waiting for telemetry**")
        with gui.add_folder("Mode"):
            self.mode_text = gui.add_text("mode", "—", disabled=True)
            self.mode_buttons = gui.add_button_group("set mode", ("DAMP", "STAND", "SLIDE", "JUMP"))
            self.mode_buttons.on_click(lambda ev: self._in_thread(lambda: self._call_mode(mode=ev.target.value.lower())))
            clear = gui.add_button("clear emergency stop")
            clear.on_click(lambda _: self._in_thread(lambda: self._call_mode(clear_estop=True)))
            self.action = gui.add_markdown("")
        with gui.add_folder("Drive"):
            self.drive = gui.add_checkbox("drive from this page", False, hint="take teleop control; sliders apply")
            self.drive.on_update(lambda _: self._take_control())
            lim = self.teleop_limits
            self.sliders = {
                "height_m": gui.add_slider("height [m]", lim["height_m"].lower, lim["height_m"].upper, 0.01, 0.52),
                "roll_rad": gui.add_slider("roll [rad]", lim["roll_rad"].lower, lim["roll_rad"].upper, 0.01, 0.0),
                "split_m": gui.add_slider("split [m]", lim["split_m"].lower, lim["split_m"].upper, 0.01, 0.0),
                "heading_rad": gui.add_slider("heading [rad]", lim["heading_rad"].lower, lim["heading_rad"].upper,
                                              0.005, 0.0),
            }
        with gui.add_folder("Attitude and speed"):
            self.numbers = {name: gui.add_number(label, 0.0, disabled=True, step=0.01) for name, label in (
                ("pitch", "pitch [°]"), ("roll", "roll [°]"), ("yaw", "yaw [°]"), ("speed", "forward speed [m/s]"),
                ("height", "height command [m]"))}
        with gui.add_folder("Pendulum and LQR"):
            self.pendulum = gui.add_markdown("")
        with gui.add_folder("Joints (angle and commanded torque against limits)", expand_by_default=False):
            self.joints = gui.add_markdown("")
            self.torque_bars = {j: gui.add_progress_bar(0.0, color="blue") for j in JOINT_NAMES}
        with gui.add_folder("Timing and faults"):
            self.timing = gui.add_markdown("")
        with gui.add_folder("Plots"):
            from viser import uplot
            # x: seconds before now. Each chart starts with two points: one created empty never draws
            # (viser's uPlot component), whatever data it gets later.
            scales = {"x": uplot.Scale(time=False, range=(-self.history.seconds, 0.0)), "y": uplot.Scale(auto=True)}
            start = (np.array([-self.history.seconds, 0.0]),)
            self.plots = [gui.add_uplot(start + tuple(np.zeros(2) for _ in lines), self._series(lines), title=title,
                                        aspect=2.0, scales=scales) for title, lines in PLOTTED]

    @staticmethod
    def _series(lines):
        from viser import uplot
        colours = ("#d9480f", "#1971c2", "#2f9e44", "#7048e8")
        return (uplot.Series(label="t [s]"),
                *(uplot.Series(label=label, stroke=colours[k], width=2) for k, (label, *_) in enumerate(lines)))

    def _in_thread(self, fn) -> None:
        """A button's action off viser's event loop (an RPC waits for its reply)."""
        threading.Thread(target=fn, daemon=True).start()

    def _call_mode(self, **body) -> None:
        try:
            out = self.client.mode(**body)
            self.action.content = f"mode RPC {body}: **{out.get('mode')}**"
        except Exception as exc:  # noqa: BLE001 - shown on the page, the dashboard goes on
            self.action.content = f"mode RPC {body} failed: `{exc}`"

    def emergency_stop(self) -> None:
        """The ``estop`` key's emergency stop (an observer's certificate may put it), the teleop
        one (three messages: one may be lost) and the mode RPC's."""
        self.client.emergency_stop(f"dashboard {self.client_id}")
        self.teleop.update(estop=True)
        for _ in range(3):
            self._send_teleop()
        self.teleop.update(estop=False)
        self._call_mode(estop=True)
        log(NAME, "emergency stop sent")

    def _take_control(self) -> None:
        if self.drive.value:
            self.teleop.update(take_control=True)

    def _send_teleop(self) -> None:
        """One teleop message with the sliders' values (a take-over while one is pending)."""
        self.teleop.update(**{name: float(s.value) for name, s in self.sliders.items()})
        self.teleop.send()

    # --- the refresh loop ---------------------------------------------------------------------

    def refresh(self) -> None:
        """Takes the queued telemetry into the histories and draws the newest."""
        got = None
        while self.latest:
            got = self.latest.popleft()
            self.history.add(got)
            self.pose.update(got)
        if got is None:
            return
        self.last_tel = got
        if self.server.get_clients():  # nobody looking: the histories are kept, nothing is drawn or sent
            self.draw(got)

    def draw(self, tel: dict) -> None:
        """The page from one telemetry message (its 3D scene, numbers; every 4th time the text panels
        and the plots)."""
        self.refreshes += 1
        deg = 180.0 / math.pi
        mode = tel["mode"].name if isinstance(tel["mode"], Mode) else str(tel["mode"])
        estop = bool(tel["flags"] & 1)
        self.mode_text.value = mode + (" (EMERGENCY STOP)" if estop else "")
        self.numbers["pitch"].value = round(tel["pitch_rad"] * deg, 3)
        self.numbers["roll"].value = round(tel["roll_rad"] * deg, 3)
        self.numbers["yaw"].value = round(tel["yaw_rad"] * deg, 3)
        self.numbers["speed"].value = round(float(tel["lqr_state"][1]), 3)
        self.numbers["height"].value = round(float(tel["pose_command"][0]), 3)
        holder = tel["control_holder"]
        self.status.content = (f"**{mode}**{' · **EMERGENCY STOP latched**' if estop else ''} · robot time "
                               f"{tel['t_s']:.2f} s · teleop held by "
                               f"{'this page' if holder == self.client_id else holder or 'nobody'}")
        self._draw_robot(tel)
        if self.refreshes % 4 == 0:
            self._draw_text(tel)
            for plot, (_, lines) in zip(self.plots, PLOTTED):
                plot.data = self.history.data(lines)

    def _draw_robot(self, tel: dict) -> None:
        q = np.asarray(tel["q_rad"], float)
        pose = np.array([tel["roll_rad"], tel["pitch_rad"], tel["yaw_rad"], self.pose.x, self.pose.y])
        if self._drawn is not None and np.abs(q - self._drawn[0]).max() < 2e-3 and np.abs(pose - self._drawn[1]).max() < 1e-3:
            return  # nothing visible moved: no scene update (the costliest part of a refresh)
        self._drawn = (q, pose)
        cfg = q[self._urdf_order]
        self.viser_urdf.update_cfg(cfg)
        r = rpy_matrix(tel["roll_rad"], tel["pitch_rad"], tel["yaw_rad"])
        lowest = min((r @ self.urdf.get_transform(f"{side}_wheel_center", "base")[:3, 3])[2] for side in ("left", "right"))
        self.base_frame.wxyz = rpy_to_wxyz(tel["roll_rad"], tel["pitch_rad"], tel["yaw_rad"])
        self.base_frame.position = (self.pose.x, self.pose.y, self.wheel_radius - lowest)

    def _draw_text(self, tel: dict) -> None:
        m, inertia, l, offset = tel["pendulum"]
        x, v, th, w = tel["lqr_state"]
        rx, rv, rth, rw = tel["lqr_reference"]
        k = tel["k_forward"]
        self.pendulum.content = (
            f"m_p **{m:.2f}** kg · I_p **{inertia:.3f}** kg·m² · l_p **{l:.3f}** m · offset {math.degrees(offset):.2f}°\n\n"
            "| | x [m] | ẋ [m/s] | θ [°] | θ̇ [°/s] |\n|---|---:|---:|---:|---:|\n"
            f"| state | {x:.3f} | {v:.3f} | {math.degrees(th):.2f} | {math.degrees(w):.1f} |\n"
            f"| reference | {rx:.3f} | {rv:.3f} | {math.degrees(rth):.2f} | {math.degrees(rw):.1f} |\n\n"
            f"K = [{', '.join(f'{g:.2f}' for g in k)}]")
        q, tau = np.asarray(tel["q_rad"]), np.asarray(tel["tau_cmd_nm"])
        rows = ["| joint | q [rad] | range | τ cmd [N·m] | peak |", "|---|---:|---|---:|---:|"]
        for i, name in enumerate(JOINT_NAMES):
            lo, hi, peak = self.limits.lower_rad[i], self.limits.upper_rad[i], self.limits.effort_nm[i]
            rng = "continuous" if not np.isfinite(lo) else f"{lo:.2f} … {hi:.2f}"
            rows.append(f"| {name} | {q[i]:.3f} | {rng} | {tau[i]:.2f} | {peak:.0f} |")
            self.torque_bars[name].value = float(min(100.0, 100.0 * abs(tau[i]) / peak))
        self.joints.content = "\n".join(rows)
        p50, p99, mx = tel["compute_us"]
        self.timing.content = (
            f"controller compute p50 **{p50:.0f}** µs · p99 **{p99:.0f}** µs · max {mx:.0f} µs\n\n"
            f"states {tel['states']} · decode errors {tel['decode_errors']} · stale states {tel['stale_states']} · "
            f"tick errors {tel['tick_errors']} · overruns {tel['overruns']}\n\n"
            f"page: telemetry received {self.received} · undecodable {self.decode_errors}\n\n"
            + ("**events**\n\n" + "\n".join(f"- {e}" for e in self.events) if self.events else ""))

    def report(self) -> str:
        seq = self.last_tel["seq"] if self.last_tel else 0
        return (f"telemetry received {self.received} (last seq {seq}), undecodable {self.decode_errors}, "
                f"backlog drops {self.backlog_drops}, page refreshes {self.refreshes}, "
                f"browsers {len(self.server.get_clients())}")

    def run(self, seconds: float | None = None, report_every_s: float = 0.0) -> None:
        period = 1.0 / self.rate_hz
        t_end = None if seconds is None else time.monotonic() + seconds
        next_t = last_report = time.monotonic()
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            if report_every_s > 0 and time.monotonic() - last_report >= report_every_s:
                last_report = time.monotonic()
                log(NAME, self.report())
            self.refresh()
            if self.drive.value:
                self._send_teleop()
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def close(self) -> None:
        self._stop.set()
        for sub in self._subs:
            sub.undeclare()
        if self.gate is not None:
            self.gate.stop()
        self.server.stop()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper dashboard", description=__doc__.splitlines()[0])
    add_common_arguments(parser)
    parser.add_argument("--host", default="127.0.0.1", help="address the page is served on (default: this machine "
                        "only, reached from elsewhere by an SSH tunnel; any other needs --token)")
    parser.add_argument("--token", default=os.environ.get("WHLEAPER_DASHBOARD_TOKEN") or None,
                        help="serve the page behind this access token ('new': make one; default "
                             "$WHLEAPER_DASHBOARD_TOKEN): the address to open is printed with it")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--rate", type=float, default=10.0, help="page refresh rate [Hz] (the plots: a quarter of it)")
    parser.add_argument("--history", type=float, default=10.0, help="seconds shown in the plots")
    parser.add_argument("--report-every", type=float, default=0.0, help="log the counters every this many seconds")
    parser.add_argument("--nice", type=int, default=10, help="scheduling niceness added to this process: the page "
                        "must never take a core from the control loop (0: none)")
    args = parser.parse_args(argv)
    if not is_loopback(args.host) and not args.token:
        parser.error(f"--host {args.host}: anyone who reaches that address would get the robot's controls; "
                     "give --token (--token new makes one), or keep the page on loopback and open it through "
                     "`ssh -L 8080:127.0.0.1:8080 <robot>` (docs/security.md)")
    token = new_token() if args.token == "new" else args.token
    interrupt_on_sigint()
    if args.nice:
        os.nice(args.nice)
    client = StackClient.from_args(args)
    try:
        dash = Dashboard(client, args.host, args.port, args.rate, args.history, token=token)
    except OSError as exc:  # the port taken
        log(NAME, f"cannot serve on {args.host}:{args.port}: {exc}")
        client.close()
        return 2
    query = f"/?token={token}" if token else ""
    print(f"READY {NAME} http://{args.host}:{dash.port}{query}", flush=True)
    shown = "<this machine's address>" if args.host in ("0.0.0.0", "::") else args.host
    log(NAME, f"open http://{shown}:{dash.port}{query} (robot id {args.robot_id!r})")
    try:
        dash.run(report_every_s=args.report_every)
    except KeyboardInterrupt:
        pass
    finally:
        log(NAME, dash.report())
        dash.close()
        client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
