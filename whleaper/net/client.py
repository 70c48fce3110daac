"""A small client of the stack over zenoh: RPC calls, teleop, telemetry and events.

Used by the teleop client, the kinematics query tool, the launcher, the benchmarks and the tests::

    with StackClient("whleaper") as client:
        client.mode("stand")
        client.sim("release")
        print(client.kinematics("pendulum", q=[...]))
"""

from __future__ import annotations

import argparse
import os
import time
from collections import deque
from dataclasses import replace

import zenoh

from whleaper.net.transport import make_config
from whleaper.wire.keys import Keys
from whleaper.wire.messages import DecodeError, Teleop, decode_json, decode_telemetry, encode_json, encode_teleop


class RpcError(RuntimeError):
    """An RPC answered with an error reply (``type`` is the service's error class)."""

    def __init__(self, type_: str, message: str):
        super().__init__(f"{type_}: {message}")
        self.type, self.message = type_, message


def _error_reply(key: str, timeout_s: float, payload: bytes) -> Exception:
    """The exception of an error reply: a service's JSON error as :class:`RpcError`; zenoh's own
    error replies are plain text: its querier's ``Timeout`` (the service did not answer in time) as
    TimeoutError, any other as ``RpcError("TransportError", text)``."""
    try:
        err = decode_json(payload, "error reply").get("error", {})
    except DecodeError:
        text = payload.decode("utf-8", "replace").strip()
        if text.lower() == "timeout":
            return TimeoutError(f"no reply from {key} within {timeout_s} s (zenoh: {text})")
        return RpcError("TransportError", text)
    if not isinstance(err, dict):
        return RpcError("Error", str(err))
    return RpcError(str(err.get("type", "Error")), str(err.get("message", "")))


#: The last teleop seq sent per client id by this process (shared by its StackClients).
_TELEOP_SEQ: dict[int, int] = {}


class StackClient:
    def __init__(self, robot_id: str = "whleaper", connect: list[str] | None = None, config=None,
                 listen: list[str] | None = None, telemetry: bool = False, events: bool = False,
                 truth: bool = False, certs=None):
        """``config``: a zenoh json5 file (default local.json5, network.json5 with ``certs``);
        ``certs``: this station's bundle, to reach a robot over mutual TLS (docs/security.md)."""
        self.keys = Keys(robot_id)
        self.session = zenoh.open(make_config(config, connect, listen, certs=certs))
        self._teleop_pub = None
        self.telemetry: deque = deque(maxlen=2000)  # decoded telemetry, newest last
        self.events: deque = deque(maxlen=2000)
        self.truth: deque = deque(maxlen=2000)  # the simulator's ground truth (sim/truth), newest last
        #: while not None, every telemetry and truth sample is also appended here (record())
        self.recording: tuple[list, list] | None = None
        self._subs = []
        self._queriers: dict[str, zenoh.Querier] = {}
        if telemetry:
            self._subs.append(self.session.declare_subscriber(self.keys.telemetry, self._on_telemetry))
        if events:
            self._subs.append(self.session.declare_subscriber(
                self.keys.events, lambda s: self.events.append(decode_json(s.payload.to_bytes(), "event"))))
        if truth:
            self._subs.append(self.session.declare_subscriber(self.keys.truth, self._on_truth))

    def record(self) -> tuple[list, list]:
        """Starts keeping every telemetry and truth sample from now on; returns the two lists."""
        self.recording = ([], [])
        return self.recording

    @classmethod
    def from_args(cls, args: argparse.Namespace, **kwargs) -> StackClient:
        return cls(args.robot_id, args.connect, args.config, args.listen, certs=args.certs, **kwargs)

    def _on_telemetry(self, sample) -> None:
        try:
            tel = decode_telemetry(sample.payload.to_bytes())
        except ValueError:
            return
        self.telemetry.append(tel)
        if self.recording is not None:
            self.recording[0].append(tel)

    def _on_truth(self, sample) -> None:
        try:
            truth = decode_json(sample.payload.to_bytes(), "truth")
        except ValueError:
            return
        self.truth.append(truth)
        if self.recording is not None:
            self.recording[1].append(truth)

    def querier(self, key: str, timeout_s: float = 5.0) -> zenoh.Querier:
        q = self._queriers.get(key)
        if q is None:
            # No consolidation: a reply is handed over as it arrives (zenoh's default holds
            # replies until the query is complete, which with several routes can be the timeout).
            q = self._queriers[key] = self.session.declare_querier(
                key, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        return q

    def call(self, key: str, body: dict | None = None, timeout_s: float = 5.0) -> dict:
        """One JSON query; returns the reply's body, raises :class:`RpcError` on an error reply and
        TimeoutError when nobody answers. Waits (within the timeout) until a service serving
        ``key`` is known: a query sent before the routes are known would go nowhere."""
        deadline = time.monotonic() + timeout_s
        querier = self.querier(key, timeout_s)
        while not querier.matching_status.matching:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no service serves {key} (waited {timeout_s} s)")
            time.sleep(0.002)
        replies = querier.get(payload=encode_json(body or {}))
        # Poll rather than block: a blocked thread's wake-up costs more than the query itself.
        while True:
            reply = replies.try_recv()
            if reply is None:
                if time.monotonic() > deadline + 1.0:
                    break
                os.sched_yield()
                continue
            if reply.ok is not None:
                return decode_json(reply.ok.payload.to_bytes(), "reply")
            raise _error_reply(key, timeout_s, reply.err.payload.to_bytes())
        raise TimeoutError(f"no reply from {key} within {timeout_s} s")

    def sim(self, op: str, **fields) -> dict:
        return self.call(self.keys.sim, {"op": op, **fields})

    def mode(self, mode: str | None = None, **fields) -> dict:
        body = dict(fields)
        if mode is not None:
            body["mode"] = mode
        return self.call(self.keys.mode, body)

    def kinematics(self, query: str, **fields) -> dict:
        return self.call(self.keys.kinematics(query), fields)

    def send_teleop(self, msg: Teleop) -> Teleop:
        """Sends ``msg`` stamped as the controller requires (docs/protocol.md): ``t_s`` this
        machine's UNIX time, and ``seq`` the next of its client id in this process (or the
        message's own, if it set one, and later stamps go on past it). Returns what was sent."""
        if self._teleop_pub is None:
            self._teleop_pub = self.session.declare_publisher(self.keys.teleop)
        seq = msg.seq or _TELEOP_SEQ.get(msg.client_id, 0) + 1
        _TELEOP_SEQ[msg.client_id] = max(seq, _TELEOP_SEQ.get(msg.client_id, 0))
        sent = replace(msg, seq=seq, t_s=time.time())
        self._teleop_pub.put(encode_teleop(sent))
        return sent

    def emergency_stop(self, source: str = "") -> None:
        """Puts the emergency stop (key ``estop``): the controller latches it and damps. Every
        authenticated role may, an observer too; ``source`` goes into the controller's event."""
        self.session.put(self.keys.estop, encode_json({"source": source} if source else {}))

    def wait_telemetry(self, predicate, timeout_s: float) -> dict | None:
        """The first telemetry (newest first) satisfying ``predicate``, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.telemetry and predicate(self.telemetry[-1]):
                return self.telemetry[-1]
            time.sleep(0.005)
        return None

    def robot_time(self, timeout_s: float = 10.0) -> float:
        """The controller's latest robot time (needs ``telemetry=True``)."""
        tel = self.wait_telemetry(lambda t: True, timeout_s)
        if tel is None:
            raise TimeoutError("no telemetry from the controller")
        return tel["t_s"]

    def wait_robot_time(self, seconds: float, timeout_s: float | None = None) -> None:
        """Waits until ``seconds`` of robot time have passed."""
        end = self.robot_time() + seconds
        if self.wait_telemetry(lambda t: t["t_s"] >= end, timeout_s or 20.0 + 3.0 * seconds) is None:
            raise TimeoutError(f"robot time did not advance by {seconds} s")

    def start_balancing(self, pose: dict | None = None, pitch_rad: float = 0.0, client_id: int = 4242) -> dict:
        """From anything to balancing: DAMP, flat terrain, robot reset on its support (``pose``,
        extra ``pitch_rad``), STAND for 0.5 s, SLIDE, support released. Returns the ground truth
        at release. Needs ``telemetry=True``."""
        self.mode("damp", clear_estop=True)
        self.sim("terrain", kind="flat")
        self.sim("reset", hold=True, pitch_rad=pitch_rad, **({"pose": pose} if pose else {}))
        self.send_teleop(Teleop(client_id=client_id, take_control=True, height_m=(pose or {}).get("height_m", 0.52)))
        for mode, wait in (("stand", 0.5), ("slide", 0.05)):
            reply = self.mode(mode)
            if not reply["ok"]:
                raise RuntimeError(f"{mode} refused: {reply['reason']}")
            self.wait_robot_time(wait)
        self.sim("release")
        return self.sim("status")["truth"]

    def alive(self) -> set[str]:
        """Names of the services whose liveliness tokens are present."""
        names = set()
        for reply in self.session.liveliness().get(f"{self.keys.prefix}/alive/*", timeout=1.0):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return names

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> StackClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
