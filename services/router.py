"""The stack's zenoh router: every other process connects to it, learns about the others through
it (gossip) and then talks to them directly. Since zenoh 1.9 peers do not relay for each other, so
without a router (or a full mesh of connections) a client would miss processes it is not connected
to.

    python -m services.router [--listen tcp/127.0.0.1:7447]
    python -m services.router --robot-id R --certs certs/robot --listen tcp/127.0.0.1:7447 --listen tls/0.0.0.0:7448

Plain TCP is for loopback only: a non-loopback ``tcp/…`` endpoint is refused. A ``tls/…``
endpoint needs ``--certs`` (the robot's bundle): it takes only clients whose certificate the
robot's authority signed (mutual TLS), and the router applies each role's rights per key, default
deny, for robot id ``--robot-id`` (whleaper/net/security.py, docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path

import zenoh

from whleaper.errors import InvalidInputError
from whleaper.net.transport import DEFAULT_ROUTER, is_loopback, log
from whleaper.wire.keys import check_robot_id


def router_config(endpoints: list[str], certs: Path | None = None, robot_id: str | None = None) -> zenoh.Config:
    """The router's configuration: refuses plain TCP off loopback, and with ``certs`` takes TLS
    clients with the robot's rights table (a typed error for any other combination)."""
    from whleaper.net import security
    for ep in endpoints:
        protocol = ep.split("/", 1)[0]
        if protocol == "tls":
            if certs is None:
                raise InvalidInputError(f"{ep}: a TLS endpoint needs --certs (the robot's bundle from `whleaper certs`)")
        elif not is_loopback(ep):
            raise InvalidInputError(f"{ep}: plain {protocol} off loopback lets anyone on the network drive the robot; "
                                    "listen on tls/… with --certs instead (docs/security.md)")
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/queue/size/data", "16")  # as whleaper/net/config/local.json5
    if certs is not None:
        if robot_id is None:
            raise InvalidInputError("--certs needs --robot-id: the rights are per key of one robot")
        config.insert_json5("transport/link/tls", json.dumps(security.tls_settings(security.Bundle(Path(certs)), listen=True)))
        config.insert_json5("access_control", json.dumps(security.router_access_control(check_robot_id(robot_id))))
    return config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper router", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER}: loopback only; "
                             "tls/0.0.0.0:7448 for operator stations, with --certs)")
    parser.add_argument("--certs", type=Path, metavar="DIR", help="the robot's certificate bundle (whleaper certs)")
    parser.add_argument("--robot-id", help="the robot whose keys the rights apply to (with --certs)")
    args = parser.parse_args(argv)
    endpoints = args.listen or [DEFAULT_ROUTER]
    try:
        config = router_config(endpoints, args.certs, args.robot_id)
    except InvalidInputError as exc:
        parser.error(str(exc))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(config)
    try:
        secured = f"; TLS clients by certificate, rights per role for robot {args.robot_id!r}" if args.certs else ""
        log("router", f"listening on {', '.join(endpoints)}{secured}")
        print("READY router", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
