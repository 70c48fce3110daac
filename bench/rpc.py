"""Kinematics RPC over zenoh: latency of each query type and queries per second, from a client
process to the controller service (which is balancing nothing: the RPC alone).

Prints one JSON line: ``latency_us`` {p50, p99, max} over all queries, ``per_query_p50_us``,
``queries_per_s`` (sequential calls, one in flight; and ``pipelined_queries_per_s`` with 16 in
flight), and ``ik_new_pose_us``, IK queries of a new pose each (the mix asks the same pose
again). Targets: p50 <= 500 µs, >= 1000 queries/s.

``--tls`` adds, on the same controller in the same run, the two ways a station reaches the robot
(docs/security.md): ``tcp_client`` (a zenoh client through the router over plain TCP, as a
baseline for the router's hop) and ``tls_client`` (a client through the router over mutual TLS,
with the operator's rights checked), and ``tls_over_tcp_client``/``tls_over_peer`` as the ratios
of their latency p50 and p99 to those.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from common import percentiles, progress

from whleaper.net.client import StackClient
from whleaper.net.processes import Stack, free_port
from whleaper.wire.messages import encode_json

QUERIES = {
    "pendulum": {"q": {"left_knee": 1.2, "right_knee": 1.2}},
    "fk": {"frames": ["left_wheel_center", "right_wheel_center"]},
    "com": {},
    "limits": {},
    "gains": {"q": {"left_hip_roll": -0.1}},
    "ik": {"pose": {"height_m": 0.45, "split_m": 0.04}},
}


def measure(client: StackClient, queries: int) -> dict:
    """The figures of one client: the query mix, pipelined queries and new IK poses."""
    for name, body in QUERIES.items():  # warm up every path
        client.kinematics(name, **body)
    per, all_lat = {n: [] for n in QUERIES}, []
    names = list(QUERIES)
    t0 = time.perf_counter()
    for i in range(queries):
        name = names[i % len(names)]
        t = time.perf_counter()
        client.kinematics(name, **QUERIES[name])
        dt = 1e6 * (time.perf_counter() - t)
        per[name].append(dt)
        all_lat.append(dt)
    seq_rate = queries / (time.perf_counter() - t0)
    # Pipelined: 16 queries in flight (pendulum), replies counted by callbacks.
    querier = client.querier(client.keys.kinematics("pendulum"))
    payload = encode_json(QUERIES["pendulum"])
    n, done = 2000, [0]
    t0 = time.perf_counter()
    pending = []
    for _ in range(n):
        pending.append(querier.get(payload=payload))
        if len(pending) >= 16:
            for _ in pending.pop(0):
                done[0] += 1
                break
    for handler in pending:
        for _ in handler:
            done[0] += 1
            break
    pipelined = done[0] / (time.perf_counter() - t0)
    # IK of a new pose each time (the mix above asks the same one again: two QP steps).
    ik_new = []
    for i in range(200):
        pose = {"height_m": 0.40 + 0.0005 * i, "split_m": 0.0003 * (i % 150), "roll_rad": 0.0005 * (i % 100)}
        t = time.perf_counter()
        client.kinematics("ik", pose=pose)
        ik_new.append(1e6 * (time.perf_counter() - t))
    return {"latency_us": percentiles(all_lat), "per_query_p50_us": {k: percentiles(v)["p50"] for k, v in per.items()},
            "queries_per_s": round(seq_rate, 1), "pipelined_queries_per_s": round(pipelined, 1),
            "ik_new_pose_us": percentiles(ik_new)}


def _ratios(a: dict, b: dict) -> dict:
    return {k: round(a["latency_us"][k] / b["latency_us"][k], 2) for k in ("p50", "p99")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=3000)
    parser.add_argument("--tls", action="store_true", help="also measure a station's client over plain TCP and over "
                        "mutual TLS with access control, through the router, in the same run")
    args = parser.parse_args()
    progress(f"starting the controller; {args.queries} queries{' per client (peer, tcp client, tls client)' if args.tls else ''} ...")
    with tempfile.TemporaryDirectory(prefix="whleaper-bench-certs-") as tmp:
        extra = {}
        if args.tls:
            from whleaper.net.security import make_certificates
            make_certificates(Path(tmp), operators=["bench"])
            tls = f"tls/127.0.0.1:{free_port()}"
            extra = {"certs": Path(tmp) / "robot", "tls_listen": [tls]}
        with Stack(simulator=False, **extra) as stack:
            with StackClient(stack.robot_id, [stack.connect]) as client:
                result = {"queries": args.queries, **measure(client, args.queries)}
            if args.tls:
                from whleaper.net.transport import NETWORK_CONFIG
                progress("  a zenoh client through the router, plain TCP ...")
                with StackClient(stack.robot_id, [stack.connect], config=NETWORK_CONFIG) as client:
                    result["tcp_client"] = measure(client, args.queries)
                progress("  a zenoh client through the router, mutual TLS and the operator's rights ...")
                with StackClient(stack.robot_id, [tls.replace("127.0.0.1", "localhost")], certs=Path(tmp) / "operator-bench") as client:
                    result["tls_client"] = measure(client, args.queries)
                result["tls_over_tcp_client"] = _ratios(result["tls_client"], result["tcp_client"])
                result["tls_over_peer"] = _ratios(result["tls_client"], result)
    result["targets"] = {"latency_us.p50": "<= 500", "queries_per_s": ">= 1000"}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
