"""The console's web server: one page and one websocket, behind a per-session token (``websockets``).

The server runs its own asyncio loop in a daemon thread. ``GET /?token=T`` serves the page
(and ``/console.js``); ``/ws?token=T`` opens the websocket. Every request (page, script and
websocket handshake) must name this server in its ``Host`` header (``127.0.0.1``,
``localhost`` or ``[::1]``, the configured host, or the address it arrived at, with the
server's port), which shuts out DNS rebinding, and a request that carries an ``Origin`` must
come from the server's own origin (``http://`` and such a host), which shuts out other web
pages; a request that fails either check or lacks the token is refused (403, one line) and
counted in :attr:`ConsoleServer.refused`. Every message the page sends is a JSON object
carrying the token; a message that is not JSON (or nested too deeply to read), not an
object, without the right token or of an unknown type is refused (answered
``{"type": "refused"}``) and counted, as is one over 4 KiB (its connection is closed). What
passes goes to ``on_message`` (called in the server's thread); what the session publishes
(:meth:`ConsoleServer.send_json`, :meth:`ConsoleServer.send_frame`) is broadcast to every page.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import secrets
import threading
from collections.abc import Callable
from http import HTTPStatus
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from fdtorchrl.operators.teleop import short_repr

log = logging.getLogger(__name__)

MESSAGE_TYPES = ("device", "pause")
_STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/console.js": ("console.js", "text/javascript; charset=utf-8")}
_MAX_MESSAGE = 4096  # bytes: a control message is a few numbers
_LOOPBACK = ("127.0.0.1", "localhost", "::1")
_WILDCARD = ("", "0.0.0.0", "::")


def _websockets():
    try:
        import websockets.asyncio.server as ws_server
    except ImportError as err:
        raise ImportError("the console needs the package 'websockets' (>=13): pip install -e \".[console]\"") from err
    return ws_server


class ConsoleServer:
    """Serve the console page on ``host:port``; control messages must carry :attr:`token`.

    Args:
        on_message: called with each message that passed the token and type checks (a dict with
            ``"type"`` in :data:`MESSAGE_TYPES`); returns ``None``, or why it refuses the message.

    Keyword Args:
        host, port: where to listen (port 0: a free one, see :attr:`port` after :meth:`start`).
        hello: called for each new page; returns the first message it gets (the console's layout).
        token: the session's secret (default: ``secrets.token_urlsafe(16)``).
    """

    def __init__(self, on_message: Callable[[dict[str, Any]], str | None], *, host: str = "127.0.0.1", port: int = 8765, hello: Callable[[], dict[str, Any]] | None = None, token: str | None = None):
        self.on_message, self.host, self.port, self.hello = on_message, host, port, hello
        self.token = token or secrets.token_urlsafe(16)
        self.refused = 0
        self.accepted = 0
        self.frames_sent = 0
        self._clients: set = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Future | None = None
        self._pages = {path: resources.files("fdtorchrl.console").joinpath("static", name).read_text() for path, (name, _) in _STATIC.items()}

    @property
    def url(self) -> str:
        """The page's address, token included (what a person opens)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    # --- lifecycle -------------------------------------------------------------
    def start(self) -> ConsoleServer:
        """Bind and serve in a daemon thread; returns once listening (an ``OSError`` if the port is taken)."""
        ws_server = _websockets()
        ready: asyncio.Future | None = None
        started = threading.Event()
        error: list[BaseException] = []

        async def main() -> None:
            nonlocal ready
            self._stop = asyncio.get_running_loop().create_future()
            try:
                server = await ws_server.serve(self._handler, self.host, self.port, process_request=self._process_request, max_size=_MAX_MESSAGE, compression=None)
            except BaseException as err:  # noqa: BLE001 - handed to the starting thread
                error.append(err)
                started.set()
                return
            self.port = server.sockets[0].getsockname()[1]
            started.set()
            async with server:
                await self._stop

        def run() -> None:
            self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(main())
            self._loop.close()

        self._thread = threading.Thread(target=run, name="fdtorchrl-console", daemon=True)
        self._thread.start()
        started.wait()
        if error:
            raise OSError(f"the console cannot listen on {self.host}:{self.port}: {error[0]}") from error[0]
        return self

    def stop(self) -> None:
        """Close every page's connection and stop serving."""
        if self._loop is not None and self._stop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
            self._thread.join(timeout=5)

    # --- publishing (any thread) ------------------------------------------------
    def send_json(self, message: dict[str, Any]) -> None:
        self._broadcast(json.dumps(message, separators=(",", ":")))

    def send_frame(self, jpeg: bytes) -> None:
        self.frames_sent += 1
        self._broadcast(jpeg)

    def _broadcast(self, data: str | bytes) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self._send_all, data)

    def _send_all(self, data: str | bytes) -> None:
        _websockets().broadcast(self._clients, data)

    # --- HTTP and websocket -------------------------------------------------------
    def _authorized(self, query: str) -> bool:
        given = parse_qs(query).get("token", [""])[0]
        return secrets.compare_digest(given.encode(), self.token.encode())

    def _hosts(self, connection) -> set[str]:
        """The names a request may give this server by: loopback, the configured host, the address it arrived at."""
        names = {*_LOOPBACK, self.host.lower()} - set(_WILDCARD)
        local = getattr(connection, "local_address", None)
        if local:
            names.add(str(local[0]).lower().removeprefix("::ffff:"))  # an IPv4 client of a dual-stack socket
        return names

    def _names_this_server(self, netloc: str, connection) -> bool:
        """``netloc`` (a ``Host`` header, an ``Origin``'s host) is ``host:port`` of this server."""
        try:
            url = urlsplit("//" + netloc.strip())
            return "@" not in netloc and url.port == self.port and (url.hostname or "") in self._hosts(connection)
        except ValueError:  # a port that is not a number, an unclosed [
            return False

    def _own_origin(self, origin: str, connection) -> bool:
        try:
            url = urlsplit(origin.strip())
        except ValueError:
            return False
        return url.scheme == "http" and not (url.path or url.query or url.fragment) and self._names_this_server(url.netloc, connection)

    def _foreign(self, connection, request) -> str | None:
        """Why the request's ``Host`` or ``Origin`` is not this server's, else ``None``."""
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        expected = f"this console's address with port {self.port} (127.0.0.1, localhost, [::1] or --console.host)"
        if len(hosts) != 1 or not self._names_this_server(hosts[0], connection):
            return f"Host {short_repr(hosts[0] if len(hosts) == 1 else hosts)} is not {expected}"
        if origins and (len(origins) != 1 or not self._own_origin(origins[0], connection)):
            return f"Origin {short_repr(origins[0] if len(origins) == 1 else origins)} is not this console's page (http:// and {expected})"
        return None

    def _process_request(self, connection, request):
        url = urlsplit(request.path)
        foreign = self._foreign(connection, request)
        if foreign is not None:
            self.refused += 1
            log.warning("console refused a request: %s", foreign)
            return connection.respond(HTTPStatus.FORBIDDEN, foreign + "\n")
        if not self._authorized(url.query):
            self.refused += 1
            return connection.respond(HTTPStatus.FORBIDDEN, "a valid ?token= is required (printed when the console started)\n")
        if url.path == "/ws":
            return None  # the websocket handshake goes on
        if url.path not in _STATIC:
            return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")
        body = self._pages[url.path].replace('src="console.js"', f'src="console.js?token={self.token}"')  # every request carries it
        response = connection.respond(HTTPStatus.OK, body)
        del response.headers["Content-Type"]
        response.headers["Content-Type"] = _STATIC[url.path][1]
        response.headers["Cache-Control"] = "no-store"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Content-Security-Policy"] = "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; style-src 'self' 'unsafe-inline'"
        return response

    async def _handler(self, connection) -> None:
        self._clients.add(connection)
        try:
            if self.hello is not None:
                await connection.send(json.dumps(self.hello()))
            async for raw in connection:
                try:
                    reason = self._dispatch(raw)
                except Exception as err:  # noqa: BLE001 - no message stops the server
                    reason = f"unreadable message ({type(err).__name__})"
                if reason is not None:
                    self.refused += 1
                    if self.refused <= 10 or self.refused % 1000 == 0:  # a flood of bad messages is not a flood of log lines
                        log.warning("console refused a message (%d so far): %s", self.refused, reason)
                    await connection.send(json.dumps({"type": "refused", "reason": reason, "refused": self.refused}))
        except Exception as err:  # noqa: BLE001 - a page that went away, or sent a message over the size limit
            if getattr(getattr(err, "sent", None), "code", None) == 1009:  # websockets closed it: message too big
                self.refused += 1
                log.warning("console refused a message over %d bytes and closed its connection", _MAX_MESSAGE)
            log.debug("console connection closed: %s", err)
        finally:
            self._clients.discard(connection)

    def _dispatch(self, raw: str | bytes) -> str | None:
        """Hand an accepted message to ``on_message``; else why it is refused."""
        if isinstance(raw, bytes):
            return "binary message: expected a JSON object"
        try:
            msg = json.loads(raw)
        except (ValueError, RecursionError):  # RecursionError: nested deeper than Python's JSON reader goes
            return f"not JSON: {raw[:40]!r}"
        if not isinstance(msg, dict):
            return f"expected a JSON object, got {type(msg).__name__}"
        token = msg.get("token")
        if not isinstance(token, str) or not secrets.compare_digest(token.encode(), self.token.encode()):
            return "missing or wrong token"
        if msg.get("type") not in MESSAGE_TYPES:
            return f"type {short_repr(msg.get('type'))}: expected one of {list(MESSAGE_TYPES)}"
        reason = self.on_message(msg)
        self.accepted += reason is None
        return reason
