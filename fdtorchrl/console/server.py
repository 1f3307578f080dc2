"""The console's web server: one page and one websocket, behind a per-session token (``websockets``).

The server runs its own asyncio loop in a daemon thread. ``GET /?token=T`` serves the page
(and ``/console.js``); ``/ws?token=T`` opens the websocket. Every message the page sends is a
JSON object carrying the token; a message that is not JSON, not an object, without the
right token or of an unknown type is refused (answered ``{"type": "refused"}``) and counted
in :attr:`ConsoleServer.refused`, as is any request without the token. What passes goes to
``on_message`` (called in the server's thread); what the session publishes
(:meth:`ConsoleServer.send_json`, :meth:`ConsoleServer.send_frame`) is broadcast to every page.
"""
from __future__ import annotations

import asyncio
import json
import logging
import secrets
import threading
from http import HTTPStatus
from importlib import resources
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger(__name__)

MESSAGE_TYPES = ("device", "pause")
_STATIC = {"/": ("index.html", "text/html; charset=utf-8"), "/console.js": ("console.js", "text/javascript; charset=utf-8")}
_MAX_MESSAGE = 4096  # bytes: a control message is a few numbers


def _websockets():
    try:
        import websockets.asyncio.server as ws_server
    except ImportError as err:
        raise ImportError('the console needs the package \'websockets\' (>=13): pip install -e ".[console]"') from err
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

    def __init__(self, on_message: Callable[[dict[str, Any]], str | None], *, host: str = "127.0.0.1", port: int = 8765,
                 hello: Callable[[], dict[str, Any]] | None = None, token: str | None = None):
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
    def start(self) -> "ConsoleServer":
        """Bind and serve in a daemon thread; returns once listening (an ``OSError`` if the port is taken)."""
        ws_server = _websockets()
        ready: "asyncio.Future | None" = None
        started = threading.Event()
        error: list[BaseException] = []

        async def main() -> None:
            nonlocal ready
            self._stop = asyncio.get_running_loop().create_future()
            try:
                server = await ws_server.serve(self._handler, self.host, self.port, process_request=self._process_request,
                                               max_size=_MAX_MESSAGE, compression=None)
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
        try:
            loop.call_soon_threadsafe(self._send_all, data)
        except RuntimeError:  # the loop closed meanwhile
            pass

    def _send_all(self, data: str | bytes) -> None:
        _websockets().broadcast(self._clients, data)

    # --- HTTP and websocket -------------------------------------------------------
    def _authorized(self, query: str) -> bool:
        given = parse_qs(query).get("token", [""])[0]
        return secrets.compare_digest(given.encode(), self.token.encode())

    def _process_request(self, connection, request):
        url = urlsplit(request.path)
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
                reason = self._dispatch(raw)
                if reason is not None:
                    self.refused += 1
                    log.warning("console refused a message: %s", reason)
                    await connection.send(json.dumps({"type": "refused", "reason": reason, "refused": self.refused}))
        except Exception as err:  # noqa: BLE001 - a page that went away
            log.debug("console connection closed: %s", err)
        finally:
            self._clients.discard(connection)

    def _dispatch(self, raw: str | bytes) -> str | None:
        """Hand an accepted message to ``on_message``; else why it is refused."""
        if isinstance(raw, bytes):
            return "binary message: expected a JSON object"
        try:
            msg = json.loads(raw)
        except ValueError:
            return f"not JSON: {raw[:40]!r}"
        if not isinstance(msg, dict):
            return f"expected a JSON object, got {type(msg).__name__}"
        token = msg.get("token")
        if not isinstance(token, str) or not secrets.compare_digest(token.encode(), self.token.encode()):
            return "missing or wrong token"
        if msg.get("type") not in MESSAGE_TYPES:
            return f"type {msg.get('type')!r}: expected one of {list(MESSAGE_TYPES)}"
        reason = self.on_message(msg)
        self.accepted += reason is None
        return reason
