"""The stack's zenoh router: every other process connects to it, learns about the others through
it (gossip) and then talks to them directly. Since zenoh 1.9 peers do not relay for each other, so
without a router (or a full mesh of connections) a client would miss processes it is not connected
to.

    python -m services.router [--listen tcp/127.0.0.1:7447]
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

import zenoh

from whleaper.net.transport import DEFAULT_ROUTER, log


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper router", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER}: loopback only)")
    args = parser.parse_args(argv)
    endpoints = args.listen or [DEFAULT_ROUTER]
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/queue/size/data", "16")  # as whleaper/net/config/local.json5
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(config)
    try:
        log("router", f"listening on {', '.join(endpoints)}")
        print("READY router", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
