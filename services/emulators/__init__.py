"""Device emulators that speak the real byte protocols, for testing the bridge without a robot."""

import sys
import threading


def run_as_process(name: str, info: str, run, close, command) -> int:
    """An emulator as a process: ``command(words)`` answers each line of standard input (a fault
    to inject; it returns the reply line, or None for ``ok <line>``; a ValueError, KeyError or
    IndexError replies ``bad command``), ``READY <name> <info>`` tells the parent it is up, and
    ``run()`` goes on until Ctrl-C, then ``close()``."""
    def commands():
        for line in sys.stdin:
            try:
                reply = command(line.split())
            except (IndexError, KeyError, ValueError):
                reply = f"bad command {line.strip()!r}"
            print(reply if reply is not None else f"ok {line.strip()}", flush=True)

    threading.Thread(target=commands, name=f"{name}-stdin", daemon=True).start()
    print(f"READY {name} {info}", flush=True)
    try:
        run()
    except KeyboardInterrupt:
        pass
    finally:
        close()
    return 0


class EmulatorThread:
    """An emulator run in a thread of this process (tests): ``start``/``close`` or ``with``. The
    subclass has ``run()`` (until ``self._stop`` is set) and ``_release()`` (its port or bus)."""

    _thread: threading.Thread | None = None

    def start(self):
        self._thread = threading.Thread(target=self.run, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._release()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
