"""A TCP relay that makes a link slow and broken, for the operator-link tests (this machine's
kernel has no netem): every byte is held ``--delay-ms`` each way, and every ``--stall-every-s``
nothing moves for ``--stall-ms`` (both ways), as a congested radio link would do.

    python tests/lossy_relay.py --listen 10.77.0.1:7500 --to 127.0.0.1:7447 [--delay-ms 50] [--stall-ms 200]

Prints ``READY relay <host:port>`` once it listens. Each accepted connection gets its own
connection to ``--to``; the relay's threads only copy bytes, in order, never reordering or
dropping them (TCP's own behaviour under delay).
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from collections import deque


class Stalls:
    """The periodic stalls: :meth:`wait_open` returns once no stall is under way."""

    def __init__(self, every_s: float, stall_s: float):
        self.every_s, self.stall_s, self.t0 = every_s, stall_s, time.monotonic()

    def wait_open(self) -> None:
        if self.stall_s <= 0 or self.every_s <= 0:
            return
        phase = (time.monotonic() - self.t0) % self.every_s
        if phase < self.stall_s:
            time.sleep(self.stall_s - phase)


def _pipe(src: socket.socket, dst: socket.socket, delay_s: float, stalls: Stalls) -> None:
    """Copies src → dst, each chunk delivered ``delay_s`` after it was read (a reader thread and a
    writer thread, so the delay does not throttle the rate)."""
    held: deque[tuple[float, bytes]] = deque()
    ready = threading.Condition()
    done = threading.Event()

    def read() -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                with ready:
                    held.append((time.monotonic() + delay_s, data))
                    ready.notify()
        except OSError:
            pass
        finally:
            done.set()
            with ready:
                ready.notify()

    threading.Thread(target=read, daemon=True).start()
    try:
        while True:
            with ready:
                while not held and not done.is_set():
                    ready.wait(0.1)
                if not held and done.is_set():
                    break
                due, data = held.popleft()
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            stalls.wait_open()
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, help="host:port")
    parser.add_argument("--to", required=True, help="host:port")
    parser.add_argument("--delay-ms", type=float, default=50.0)
    parser.add_argument("--stall-ms", type=float, default=200.0)
    parser.add_argument("--stall-every-s", type=float, default=1.0)
    args = parser.parse_args(argv)
    host, port = args.listen.rsplit(":", 1)
    to_host, to_port = args.to.rsplit(":", 1)
    stalls = Stalls(args.stall_every_s, args.stall_ms / 1e3)
    server = socket.create_server((host, int(port)), reuse_port=False)
    print(f"READY relay {host}:{server.getsockname()[1]}", flush=True)
    while True:
        client, _ = server.accept()
        try:
            upstream = socket.create_connection((to_host, int(to_port)), timeout=5)
        except OSError:
            client.close()
            continue
        upstream.settimeout(None)
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for a, b in ((client, upstream), (upstream, client)):
            threading.Thread(target=_pipe, args=(a, b, args.delay_ms / 1e3, stalls), daemon=True).start()


if __name__ == "__main__":
    sys.exit(main())
