"""A client written from docs/protocol.md alone: zenoh and the standard library, nothing of the
project. It takes control, brings the robot from its support to balancing (STAND, SLIDE,
release), drives it forward, asks the kinematics RPC, and prints one JSON line of what it saw.

    python plain_client.py ENDPOINT ROBOT_ID

tests/test_plain_client.py runs it against a stack and checks what it printed. Everything here
(keys, byte offsets, flags, the nominal pose, the start-up steps, the RPC fields) is taken from the
document, not from the code, so a wrong or missing line in the document fails that test.
"""

import json
import struct
import sys
import threading
import time

import zenoh

ENDPOINT, ROBOT_ID = sys.argv[1], sys.argv[2]
PREFIX = f"whleaper/{ROBOT_ID}"

# Teleop (kind 3, 85 bytes): header u8 version, u8 kind, u16 flags, u32 seq, f64 t_s; eight f64
# (speed, yaw rate, height, roll, split, heading, twist, lateral speed); u32 client_id; u8 mode_request.
TELEOP = struct.Struct("<BBHId8dIB")
TAKE_CONTROL = 1 << 2
CLIENT_ID = 7001
NOMINAL = dict(speed=0.0, yaw_rate=0.0, height=0.52, roll=0.0, split=0.0, heading=0.0, twist=0.0, lateral=0.0)
# Telemetry (kind 4, 501 bytes): t_s at 8, lqr_state (4 f64) at 40, mode (u8) at 472.
TELEMETRY_SIZE = 501
MODES = {1: "DAMP", 2: "STAND", 3: "SLIDE", 4: "WALK", 5: "JUMP"}


def teleop_payload(seq: int, speed: float = 0.0) -> bytes:
    v = dict(NOMINAL, speed=speed)
    return TELEOP.pack(1, 3, TAKE_CONTROL, seq, time.time(), v["speed"], v["yaw_rate"], v["height"], v["roll"],
                       v["split"], v["heading"], v["twist"], v["lateral"], CLIENT_ID, 0)


class Telemetry:
    def __init__(self):
        self.lock = threading.Lock()
        self.last = None
        self.count = 0

    def __call__(self, sample):  # zenoh's callback: decode and store, nothing that blocks
        data = sample.payload.to_bytes()
        if len(data) != TELEMETRY_SIZE or data[0] != 1 or data[1] != 4:
            return
        t_s = struct.unpack_from("<d", data, 8)[0]
        x, x_dot, theta, theta_dot = struct.unpack_from("<4d", data, 40)
        with self.lock:
            self.last = {"t_s": t_s, "x_m": x, "x_dot_m_s": x_dot, "theta_rad": theta, "mode": MODES.get(data[472])}
            self.count += 1

    def get(self):
        with self.lock:
            return self.last


def query(session, key: str, body: dict, timeout_s: float = 2.0, tries: int = 10) -> dict:
    """One JSON query. Sent again when it got no reply: just after the session opens, zenoh may not
    know the route to the service yet (the document says so)."""
    for _ in range(tries):
        replies = session.get(f"{PREFIX}/{key}", payload=json.dumps(body).encode(), timeout=timeout_s,
                              consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            text = reply.err.payload.to_bytes().decode(errors="replace")
            if text.startswith("{"):  # the service's error reply
                raise RuntimeError(f"{key} {body}: {json.loads(text)['error']['type']}")
            break  # zenoh's own (a timeout): try again
    raise TimeoutError(f"{key} {body}: no reply in {tries} tries")


def main() -> int:
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps([ENDPOINT]))
    config.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    telemetry = Telemetry()
    sub = session.declare_subscriber(f"{PREFIX}/telemetry", telemetry)
    pub = session.declare_publisher(f"{PREFIX}/teleop")
    out = {}
    seq = [0]
    speed = [0.0]
    stop = threading.Event()

    def send_teleop():  # ~50 Hz, every message the whole command
        while not stop.is_set():
            seq[0] += 1
            pub.put(teleop_payload(seq[0], speed[0]))
            time.sleep(0.02)

    sender = threading.Thread(target=send_teleop, daemon=True)
    sender.start()
    try:
        def wait(predicate, timeout_s=60.0):
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                t = telemetry.get()
                if t is not None and predicate(t):
                    return t
                time.sleep(0.01)
            raise TimeoutError(f"telemetry never satisfied the condition; last {telemetry.get()}")

        first = wait(lambda t: True)
        out["start_mode"] = first["mode"]
        out["stand"] = query(session, "rpc/mode", {"mode": "stand"})["ok"]
        t0 = wait(lambda t: t["mode"] == "STAND")["t_s"]
        wait(lambda t: t["t_s"] >= t0 + 0.5)
        out["slide"] = query(session, "rpc/mode", {"mode": "slide"})["ok"]
        wait(lambda t: t["mode"] == "SLIDE")
        query(session, "rpc/sim", {"op": "release"})
        released = wait(lambda t: True)
        t1 = wait(lambda t: t["t_s"] >= released["t_s"] + 1.0)  # balancing on its wheels
        speed[0] = 0.5
        t2 = wait(lambda t: t["t_s"] >= t1["t_s"] + 3.0)
        speed[0] = 0.0
        t3 = wait(lambda t: t["t_s"] >= t2["t_s"] + 1.5)
        out["driven_m"] = t3["x_m"] - t1["x_m"]
        out["end_mode"] = t3["mode"]
        out["max_speed_seen"] = t2["x_dot_m_s"]
        status = query(session, "rpc/mode", {})
        out["holder"] = status["teleop_holder"]
        pendulum = query(session, "rpc/kinematics/pendulum", {})
        out["pendulum_keys"] = sorted(pendulum)
        out["l_p"] = pendulum["l_p"]
        try:
            query(session, "rpc/mode", {"mode": 3})
            out["mode_3"] = "accepted"
        except RuntimeError as exc:
            out["mode_3"] = str(exc)
        out["telemetry_messages"] = telemetry.count
        out["project_modules"] = sorted(m for m in sys.modules if m.split(".")[0] in ("whleaper", "services", "clients"))
    finally:
        stop.set()
        sender.join(1.0)
        sub.undeclare()
        pub.undeclare()
        session.close()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
