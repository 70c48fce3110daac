"""An access token in front of a web page: the dashboard off loopback (docs/security.md).

viser has no authentication of its own, so the page is served on a loopback port and
:class:`TokenGate` takes the public address. A connection whose first request carries the token
(``?token=…`` in the URL, the cookie this gate set, or ``Authorization: Bearer …``) is then relayed
both ways, the page's websocket included; any other gets ``401`` and a short page without the
dashboard's controls, and is closed. The token in the URL is answered with an ``HttpOnly`` cookie,
so the page's own later requests (its scripts, its websocket) pass without it.

The token is compared in constant time. Plain HTTP carries it in the clear: on a network, the
SSH tunnel of docs/security.md is the default way; the token keeps other people on the lab's
network off the page's buttons.
"""

from __future__ import annotations

import asyncio
import hmac
import secrets
import threading
from urllib.parse import parse_qs, urlsplit

COOKIE = "whleaper_dashboard"
MAX_HEADER = 16 * 1024
REFUSED_PAGE = (b"<!doctype html><html><head><title>Whleaper dashboard</title></head><body>"
                b"<h1>Whleaper dashboard</h1><p>This page needs its access token: open the address the "
                b"dashboard printed (it ends in <code>?token=&hellip;</code>), or reach the page through an "
                b"SSH tunnel (docs/security.md).</p></body></html>")


def new_token() -> str:
    return secrets.token_urlsafe(18)


def _token_of(head: bytes) -> tuple[str | None, bool]:
    """The token a request's head carries, and whether it came in the URL."""
    try:
        lines = head.decode("latin-1").split("\r\n")
        target = lines[0].split(" ")[1]
    except IndexError:
        return None, False
    query = parse_qs(urlsplit(target).query).get("token")
    if query:
        return query[0], True
    for line in lines[1:]:
        name, _, value = line.partition(":")
        name, value = name.strip().lower(), value.strip()
        if name == "cookie":
            for part in value.split(";"):
                k, _, v = part.strip().partition("=")
                if k == COOKIE:
                    return v, False
        elif name == "authorization" and value.lower().startswith("bearer "):
            return value[7:].strip(), False
    return None, False


class TokenGate:
    """Listens on ``host:port`` and relays to ``127.0.0.1:target_port`` the connections that carry
    ``token``. ``refused``/``admitted``: connections so far."""

    def __init__(self, host: str, port: int, target_port: int, token: str):
        if not token:
            raise ValueError("an empty token")
        self.host, self.port, self.target_port, self._token = host, port, target_port, token.encode()
        self.refused = self.admitted = 0
        self._loop = asyncio.new_event_loop()
        self._server = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="dashboard-gate", daemon=True)

    def start(self) -> int:
        """Starts serving; returns the port (the system's pick when ``port`` is 0)."""
        self._thread.start()
        self._started.wait(10.0)
        if self._error is not None:
            raise self._error
        return self.port

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._server = self._loop.run_until_complete(asyncio.start_server(self._serve, self.host, self.port))
            self.port = self._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._error = exc
            self._started.set()
            return
        self._started.set()
        self._loop.run_forever()

    def _allowed(self, token: str | None) -> bool:
        return token is not None and hmac.compare_digest(token.encode(), self._token)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError):
            writer.close()
            return
        token, in_url = _token_of(head[:MAX_HEADER])
        if not self._allowed(token):
            self.refused += 1
            writer.write(b"HTTP/1.1 401 Unauthorized\r\nContent-Type: text/html; charset=utf-8\r\n"
                         b"Cache-Control: no-store\r\nConnection: close\r\n"
                         + f"Content-Length: {len(REFUSED_PAGE)}\r\n\r\n".encode() + REFUSED_PAGE)
            await _close(writer)
            return
        self.admitted += 1
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.write(b"HTTP/1.1 502 Bad Gateway\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            await _close(writer)
            return
        up_writer.write(head)
        cookie = (f"Set-Cookie: {COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict\r\n".encode() if in_url else b"")
        await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer, cookie))

    def stop(self) -> None:
        if self._server is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(2.0)


async def _close(writer: asyncio.StreamWriter) -> None:
    try:
        await writer.drain()
    except ConnectionError:
        pass
    writer.close()


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, inject: bytes = b"") -> None:
    """Copies ``reader`` to ``writer`` until either ends; ``inject``: header lines put after the
    first response's status line."""
    try:
        if inject:
            status = await reader.readuntil(b"\r\n")
            writer.write(status + inject)
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError):
        pass
    finally:
        writer.close()
