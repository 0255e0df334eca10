"""The page's HTTP and WebSocket server: aiohttp, on its own thread and event loop.

Why aiohttp: one well-kept library serves the static page, ``GET /status`` and a WebSocket
from one asyncio loop, with no framework around it and no C build (it ships wheels); starlette
would need uvicorn besides it. No HTTP is parsed here.

Routes: ``/`` (the page), ``/static/<file>`` (its assets, from the package), ``/status`` (the
document as JSON), ``/cells`` (the 320 display cells' unit vectors, for the coverage maps),
``/ws`` (each message a whole document; the latest on connecting, so a page that reconnects
has caught up with its first message). A page may send ``{"type": "stop"}``: stop collecting
now, as Enter at the terminal does; nothing a page sends writes to the vehicle.

With a ``token``, every request must carry ``?token=…`` (the page passes it on to its assets,
``/status`` and ``/ws``); a missing or wrong one gets 403 and nothing else. Slow pages never
hold up the session: :meth:`WebServer.publish` only wakes the loop, and each WebSocket sends
the newest document when it is ready for one (older ones are skipped).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import hmac
import json
import threading
import time
from collections.abc import Callable
from importlib import resources
from typing import Any

from aiohttp import WSMsgType, web

from gcs_magcal.errors import ExitCode, GcsMagcalError

ASSETS = ("index.html", "app.js", "style.css")
_TYPES = {"html": "text/html", "js": "text/javascript", "css": "text/css"}


class WebPortError(GcsMagcalError):
    """The page's address cannot be listened on (in use, or not this machine's): a choice on
    the command line to change, before anything was done."""

    exit_code = ExitCode.USAGE


def _asset(name: str) -> bytes:
    return resources.files("gcs_magcal.web").joinpath("assets", name).read_bytes()


def _cells_json() -> bytes:
    from gcs_magcal.coach.coverage import DISPLAY_CENTRES

    return json.dumps([[round(float(v), 4) for v in c] for c in DISPLAY_CENTRES]).encode()


class WebServer:
    """Serves the page for ``document()`` (called on the server's loop; returns the JSON text of
    the newest document and its sequence number). ``on_stop``: a page asked to stop collecting."""

    def __init__(self, host: str, port: int, document: Callable[[], tuple[int, str]], *, token: str | None = None,
                 on_stop: Callable[[], None] | None = None) -> None:
        self.host, self.port, self.token = host, port, token
        self._document, self._on_stop = document, on_stop
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._fresh: asyncio.Event | None = None  # set by publish; each socket keeps its own seq
        self._sockets: dict[web.WebSocketResponse, int] = {}  # each open page: the seq it was sent last
        self._assets = {name: _asset(name) for name in ASSETS}
        self._cells = _cells_json()
        self.native_thread_id: int | None = None  # for the benchmark's CPU count

    # -- lifetime ------------------------------------------------------------------------------
    def start(self) -> WebServer:
        """Listen (raises :class:`WebPortError` when the address cannot be had), then serve on a
        daemon thread until :meth:`close`."""
        ready: dict[str, Any] = {}
        started = threading.Event()

        def run() -> None:
            self.native_thread_id = threading.get_native_id()
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._listen())
            except OSError as err:
                ready["error"] = err
                started.set()
                loop.close()
                return
            self._loop = loop
            started.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._shutdown())
                loop.close()

        self._thread = threading.Thread(target=run, name="web-page", daemon=True)
        self._thread.start()
        started.wait(10.0)
        if "error" in ready:
            self._thread.join(2.0)
            raise self._port_error(ready["error"])
        return self

    def _port_error(self, err: OSError) -> WebPortError:
        where = f"{self.host}:{self.port}"
        if err.errno == errno.EADDRINUSE:
            return WebPortError(f"cannot serve the page on {where}: the port is in use (another gcs-magcal?)",
                                hint=f"pick another port: --web {self.host}:{self.port + 1}, or stop the "
                                     f"program using it (ss -ltnp | grep {self.port})")
        return WebPortError(f"cannot serve the page on {where}: {err.strerror or err}",
                            hint="give an address of this machine (--web 0.0.0.0:8765 for every network)")

    async def _listen(self) -> None:
        app = web.Application()
        app.middlewares.append(self._check_token)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/status", self._status)
        app.router.add_get("/cells", self._cells_route)
        app.router.add_get("/ws", self._ws)
        self._fresh = asyncio.Event()
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        # SO_REUSEADDR: a new session may listen at once where the last one's pages were
        # connected (their sockets linger in TIME_WAIT); a port someone listens on stays refused
        site = web.TCPSite(self._runner, self.host, self.port, reuse_address=True)
        try:
            await site.start()
        except OSError:
            await self._runner.cleanup()
            raise
        server = getattr(site, "_server", None)
        if self.port == 0 and server is not None and server.sockets:
            self.port = int(server.sockets[0].getsockname()[1])

    async def _shutdown(self) -> None:
        for ws in list(self._sockets):
            with contextlib.suppress(Exception):
                await ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def close(self) -> None:
        loop, self._loop = self._loop, None
        if loop is not None:
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def wait_sent(self, seq: int, timeout_s: float = 2.0) -> bool:
        """Wait (any thread) until every open page has been sent document ``seq`` or newer: the
        last state ("verified") reaches the pages before the server closes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(sent >= seq for sent in list(self._sockets.values())):
                return True
            time.sleep(0.02)
        return False

    def publish(self) -> None:
        """A new document is ready (from any thread): the pages will fetch it."""
        loop = self._loop
        if loop is not None and self._fresh is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        assert self._fresh is not None
        self._fresh.set()
        self._fresh = asyncio.Event()

    # -- routes --------------------------------------------------------------------------------
    @web.middleware
    async def _check_token(self, request: web.Request, handler: Callable[..., Any]) -> web.StreamResponse:
        if self.token is not None:
            given = request.query.get("token", "")
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return web.Response(status=403, text="403: this page needs the link printed by gcs-magcal "
                                                     "(with its ?token=…)\n")
        response = await handler(request)
        response.headers["Cache-Control"] = "no-store"
        return response

    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(body=self._assets["index.html"], content_type="text/html", charset="utf-8")

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in self._assets:
            raise web.HTTPNotFound()
        return web.Response(body=self._assets[name], content_type=_TYPES[name.rsplit(".", 1)[1]], charset="utf-8")

    async def _status(self, request: web.Request) -> web.Response:
        _, text = self._document()
        return web.Response(text=text, content_type="application/json")

    async def _cells_route(self, request: web.Request) -> web.Response:
        return web.Response(body=self._cells, content_type="application/json")

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self._sockets[ws] = -1
        reader = asyncio.ensure_future(self._read(ws))
        sent = -1
        try:
            while not ws.closed and not reader.done():
                fresh = self._fresh
                seq, text = self._document()
                if seq != sent:
                    await ws.send_str(text)
                    sent = self._sockets[ws] = seq
                assert fresh is not None
                waiter = asyncio.ensure_future(fresh.wait())
                await asyncio.wait({waiter, reader}, timeout=5.0, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
        except (ConnectionError, RuntimeError):
            pass  # the page went away mid-send: it reconnects and catches up
        finally:
            reader.cancel()
            self._sockets.pop(ws, None)
            await ws.close()
        return ws

    async def _read(self, ws: web.WebSocketResponse) -> None:
        async for msg in ws:
            if msg.type is not WSMsgType.TEXT:
                continue
            try:
                what = json.loads(msg.data)
            except ValueError:
                continue
            if isinstance(what, dict) and what.get("type") == "stop" and self._on_stop is not None:
                self._on_stop()

    @property
    def pages(self) -> int:
        """WebSockets open now."""
        return len(self._sockets)
