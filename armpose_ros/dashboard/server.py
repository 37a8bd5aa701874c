"""The dashboard's web server (aiohttp), without ROS: one page, its assets from the package, a WebSocket that pushes
the state (JSON) and the live view (JPEG, binary), and read-only JSON for the history.

It runs its own asyncio loop in a thread: :meth:`DashboardServer.notify` and :meth:`DashboardServer.push_frame`
may be called from any thread (the ROS callbacks).  Nothing it serves changes anything: every route is a GET.

Security: :func:`check_bind` refuses a non-loopback address without a token; with a token every request must
carry it (``?token=``, ``Authorization: Bearer``, or the cookie that the page's first load sets), else 401.  The
page is served with a Content-Security-Policy that allows only its own scripts (no inline script, no other
origin), and the page writes every text from a message with ``textContent``.
"""
from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import math
import threading
import time
from pathlib import Path

from aiohttp import WSMsgType, web

from .state import DashboardState

STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "armpose_dashboard_token"
MIN_TOKEN_LENGTH = 16
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


class BindError(ValueError):
    """The dashboard must not serve this address as configured."""


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str) -> None:
    """Raise :class:`BindError` for a non-loopback ``host`` without a token (or with a short one)."""
    if is_loopback(host):
        return
    if not token:
        raise BindError(f"refusing to serve the dashboard on {host}: it is not a loopback address, and no token is "
                        f"set. Set the token parameter (or the ARMPOSE_DASHBOARD_TOKEN environment variable) to a "
                        f"secret of at least {MIN_TOKEN_LENGTH} characters, or keep host 127.0.0.1")
    if len(token) < MIN_TOKEN_LENGTH:
        raise BindError(f"refusing to serve the dashboard on {host}: the token is {len(token)} characters long, "
                        f"at least {MIN_TOKEN_LENGTH} are needed")


def _json(obj) -> str:
    """JSON with NaN / inf as null (the page's JSON.parse would refuse them)."""
    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [clean(v) for v in o]
        return o
    return json.dumps(clean(obj), separators=(",", ":"))


class _Client:
    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.frame_ready = asyncio.Event()


class DashboardServer:
    """``start()`` binds (raising :class:`BindError` or ``OSError``), ``stop()`` closes; ``url`` is the page's."""

    def __init__(self, state: DashboardState, host: str = "127.0.0.1", port: int = 8080, token: str = "",
                 max_fps: float = 10.0, static_dir: Path = STATIC, clock=time.time):
        check_bind(host, token)
        self.state = state
        self.host, self.port, self.token = host, int(port), token
        self.min_frame_period = 1.0 / max_fps if max_fps > 0 else 0.1
        self.static_dir = Path(static_dir)
        self.clock = clock
        self.frames_sent = 0
        self._frame: tuple[bytes, str | None] | None = None  # (JPEG, its overlay as JSON)
        self._clients: set[_Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._broadcast_pending = False

    # --- thread-safe API -------------------------------------------------------------------
    @property
    def clients(self) -> int:
        return len(self._clients)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def notify(self) -> None:
        """The state changed: push it to every page (coalesced)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._schedule_broadcast)

    def push_frame(self, jpeg: bytes, overlay: dict | None = None) -> None:
        """A new live-view frame (JPEG) and what the page draws on it (``overlay``, sent as JSON just before the
        frame): each page gets the newest at most ``max_fps`` times a second."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._set_frame, (bytes(jpeg), None if overlay is None else _json(overlay)))

    def start(self, timeout: float = 10.0) -> str:
        ready, err = threading.Event(), []

        def run():
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            self._loop = loop
            try:
                loop.run_until_complete(self._start())
            except BaseException as e:  # noqa: BLE001 -- handed to the caller
                err.append(e)
                ready.set()
                loop.close()
                self._loop = None
                return
            ready.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._cleanup())
                loop.close()

        self._thread = threading.Thread(target=run, name="armpose_dashboard_http", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise TimeoutError("the dashboard's web server did not start")
        if err:
            raise err[0]
        return self.url

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._loop = None

    # --- the loop's side -------------------------------------------------------------------
    async def _start(self) -> None:
        app = web.Application(middlewares=[self._auth])
        app.on_response_prepare.append(self._headers)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/state", self._api_state)
        app.router.add_get("/api/history", self._api_history)
        app.router.add_static("/static/", self.static_dir, follow_symlinks=False)
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        if self.port == 0:  # the port the OS gave
            self.port = site._server.sockets[0].getsockname()[1]

    async def _cleanup(self) -> None:
        for c in list(self._clients):
            await c.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def _authorized(self, request: web.Request) -> bool:
        if not self.token:
            return True
        auth = request.headers.get("Authorization", "")
        given = request.query.get("token") or (auth[7:] if auth.startswith("Bearer ") else "") \
            or request.cookies.get(COOKIE, "")
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _auth(self, request: web.Request, handler):
        if not self._authorized(request):
            return web.Response(status=401, text="401 Unauthorized: this dashboard needs its token (?token=...)\n",
                                headers={"WWW-Authenticate": 'Bearer realm="armpose dashboard"'})
        resp = await handler(request)
        if self.token and request.path == "/" and request.query.get("token"):
            resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict", path="/")
        return resp

    async def _headers(self, request: web.Request, response: web.StreamResponse) -> None:
        if isinstance(response, web.WebSocketResponse):
            return
        response.headers["Content-Security-Policy"] = CSP
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers.setdefault("Cache-Control", "no-store")

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(self.static_dir / "index.html", headers={"Content-Type": "text/html; charset=utf-8"})

    async def _api_state(self, request: web.Request) -> web.Response:
        return web.Response(text=_json(self.state.snapshot(self.clock())), content_type="application/json")

    async def _api_history(self, request: web.Request) -> web.Response:
        try:
            seconds = float(request.query.get("seconds", "60"))
        except ValueError:
            raise web.HTTPBadRequest(text="seconds must be a number") from None
        if not (0 < seconds < math.inf):
            raise web.HTTPBadRequest(text="seconds must be > 0")
        return web.Response(text=_json(self.state.history_window(seconds, self.clock())),
                            content_type="application/json")

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and origin.split("://", 1)[-1] != request.host:  # another site's page
            raise web.HTTPForbidden(text="cross-origin WebSocket refused")
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        client = _Client(ws)
        self._clients.add(client)
        sender = asyncio.ensure_future(self._send_frames(client))
        try:
            now = self.clock()
            await ws.send_str(_json(self.state.history_window(60.0, now)))
            await ws.send_str(_json(self.state.snapshot(now)))
            if self._frame is not None:
                client.frame_ready.set()
            async for msg in ws:  # the page sends nothing that changes anything; read until it goes
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
        return ws

    async def _send_frames(self, client: _Client) -> None:
        try:
            while not client.ws.closed:
                await client.frame_ready.wait()
                client.frame_ready.clear()
                frame = self._frame
                if frame is None:
                    continue
                t = time.monotonic()
                jpeg, overlay = frame
                if overlay is not None:
                    await client.ws.send_str(overlay)  # the page draws it on the frame that follows
                await client.ws.send_bytes(jpeg)
                self.frames_sent += 1
                await asyncio.sleep(max(0.0, self.min_frame_period - (time.monotonic() - t)))
        except (ConnectionError, RuntimeError, asyncio.CancelledError):
            pass

    def _set_frame(self, frame: tuple[bytes, str | None]) -> None:
        self._frame = frame
        for c in self._clients:
            c.frame_ready.set()

    def _schedule_broadcast(self) -> None:
        if not self._broadcast_pending:
            self._broadcast_pending = True
            asyncio.ensure_future(self._broadcast())

    async def _broadcast(self) -> None:
        self._broadcast_pending = False
        if not self._clients:
            return
        text = _json(self.state.snapshot(self.clock()))
        for c in list(self._clients):
            try:
                await c.ws.send_str(text)
            except (ConnectionError, RuntimeError):
                self._clients.discard(c)
