"""The live rig's HTTP server: the page, the state, the stream and the control API (aiohttp, on its own thread).

:func:`serve` starts an aiohttp application on a thread of its own with an event loop of its own,
and returns a :class:`LiveServer` (``.url``, ``.close()``). The emulator's loop never waits for
it: the server only reads the snapshots ``LiveMonitor.state()``/``Steering.state()`` hand out
and calls Steering's request methods, which queue an action and return at once.

Endpoints (every error is ``{"error": "one line"}`` with its status; the loop goes on):

* ``GET /`` the page, ``GET /static/{file}`` its files (hil/live/static; nothing outside it);
* ``GET /api/info``: mode, control, clock, scenario, period_s, fault_kinds;
* ``GET /api/state``: the monitor's state, the steering's under ``"control"``;
* ``GET /api/series?start_s=&end_s=&max_points=``: decimated columns of a time window;
* ``WS /api/stream?hz=``: ``{"type": "series", ...}`` and ``{"type": "state", ...}`` pushed at ``hz``
  (default 10, at most 30) times a second; a client that does not keep up is dropped (close code
  1013 and the reason), never waited for;
* control, with a Steering (or forwarded to ``proxy_control``, ``etcs-hil monitor --control URL``):
  ``PUT/DELETE /api/stimulus``, ``POST /api/faults`` (201 ``{"id"}``), ``DELETE /api/faults[/{id}]``,
  ``POST /api/simulation/{pause,resume,step}``, ``POST /api/events``, ``POST /api/captures``,
  ``DELETE /api/captures/{name}``, ``GET /api/steering``.

Safety. Loopback by default; any other address needs a token (:func:`etcs_common.cli.check_control_bind`). With a token,
every ``/api`` request needs ``Authorization: Bearer TOKEN`` (compared with hmac.compare_digest),
or the page's cookie: the page is opened once as ``http://HOST:PORT/?token=TOKEN``, which sets an
HttpOnly, SameSite=Strict cookie and redirects to ``/`` (the token leaves the address bar and the
history); the page's own requests and its WebSocket then carry the cookie. On a loopback bind the
Host header must name the loopback (DNS rebinding); a request from another origin (``Origin``,
``Sec-Fetch-Site: cross-site``) is refused (cross-site request forgery, WebSocket hijacking). Bodies
are at most 16 KiB, JSON objects of known keys and finite numbers, shallow; each client has a token
bucket (429); a body that does not arrive in time gets 408, and a connection that never completes
its request line and headers is closed at the idle timeout (slowloris); WebSocket clients are
bounded in number (503) and in what waits to be sent to each.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import mimetypes
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlsplit

from aiohttp import ClientSession, ClientTimeout, WSCloseCode, WSMsgType, web

from emulator.steering import fault_kinds
from etcs_common.cli import check_control_bind, is_loopback
from etcs_common.errors import ConfigError

STATIC_DIR = Path(__file__).with_name("static")
DEFAULT_HOST = "127.0.0.1"
#: The cookie the page carries the token in (set by ``GET /?token=``).
TOKEN_COOKIE = "etcs_control_token"
MAX_ERROR_CHARS = 300
MAX_STREAM_HZ = 30.0
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
#: A Steering's kinds of refusal (SteeringError.refusal) as HTTP statuses.
REFUSAL_STATUS = {"invalid": 400, "not_found": 404, "conflict": 409, "busy": 429}
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


class MonitorLike(Protocol):
    """What the server reads of a LiveMonitor (hil.live.monitor): snapshots, never its internals."""

    def state(self) -> dict[str, Any]: ...
    def series_since(self, cursor: int, max_points: int = 2000) -> tuple[dict[str, Any], int]: ...
    def series_window(self, start_s: float, end_s: float, max_points: int = 2000) -> dict[str, Any]: ...


class SteeringLike(Protocol):
    """What the server calls of a Steering (emulator.steering): its thread-safe, non-blocking request side."""

    def set_stimulus(self, data: Mapping[str, Any]) -> dict[str, Any]: ...
    def clear_stimulus(self) -> dict[str, Any]: ...
    def inject_fault(self, data: Mapping[str, Any]) -> dict[str, Any]: ...
    def clear_fault(self, fault_id: int | None) -> dict[str, Any]: ...
    def mark(self, label: str) -> dict[str, Any]: ...
    def start_capture(self, name: str) -> dict[str, Any]: ...
    def stop_capture(self, name: str) -> dict[str, Any]: ...
    def pause(self) -> dict[str, Any]: ...
    def resume(self) -> dict[str, Any]: ...
    def step(self, periods: int = 1) -> dict[str, Any]: ...
    def state(self) -> dict[str, Any]: ...
    def record(self) -> list[dict[str, Any]]: ...


@dataclass(frozen=True)
class Limits:
    """The server's bounds (tests shrink them; the defaults suit a page and a script or two)."""

    body_bytes: int = 16 * 1024
    depth: int = 3  # nesting of a body: an object of lists of numbers is 2
    rate_per_s: float = 50.0  # each client's token bucket: refill rate and size
    burst: float = 100.0
    clients_tracked: int = 1024  # buckets kept (the least recently seen go first)
    body_timeout_s: float = 10.0  # a body that has not arrived by then: 408
    idle_timeout_s: float = 15.0  # a connection idle, or still sending its headers, this long is closed
    stream_clients: int = 8
    stream_hz: float = 10.0
    stream_queue: int = 8  # messages waiting for one client
    stream_buffer_bytes: int = 256 * 1024  # bytes its socket may hold unsent, past which it is dropped
    proxy_timeout_s: float = 5.0


class RequestError(Exception):
    """One request refused: its status and one line (never a quote of the body)."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.headers = dict(headers or {})


def one_line(text: str) -> str:
    """``text`` on one line, printable, within MAX_ERROR_CHARS."""
    line = " ".join("".join(c if c.isprintable() else " " for c in text).split())
    return line if len(line) <= MAX_ERROR_CHARS else line[: MAX_ERROR_CHARS - 1] + "…"


def error_response(status: int, message: str, headers: Mapping[str, str] | None = None) -> web.Response:
    return web.json_response({"error": one_line(message)}, status=status, headers=headers)


def finite(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON has no NaN; the page's JSON.parse refuses it)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(item) for item in value]
    return value


def dumps(value: Any) -> str:
    try:
        return json.dumps(value, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(finite(value), allow_nan=False, separators=(",", ":"))


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON has")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError("a number out of range")
    return value


def parse_body(raw: bytes, depth: int) -> dict[str, Any]:
    """A request body: a JSON object of finite numbers, at most ``depth`` deep (RequestError 400 otherwise)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise RequestError(400, "body: expected UTF-8 JSON, but got bytes that are not UTF-8") from None
    try:
        data = json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except RecursionError:
        raise RequestError(400, f"body: expected a JSON object at most {depth} deep, but got deeper") from None
    except ValueError as exc:  # JSONDecodeError, NaN/Infinity, a float out of range, an int of 4300+ digits
        where = f" at character {exc.pos}" if isinstance(exc, json.JSONDecodeError) else ""
        raise RequestError(400, f"body: expected a JSON object, but it does not parse{where}") from None
    if not isinstance(data, dict):
        raise RequestError(400, f"body: expected a JSON object, but got a JSON {type(data).__name__}")
    if _depth(data, depth + 1) > depth:
        raise RequestError(400, f"body: expected a JSON object at most {depth} deep, but got deeper")
    return data


def _depth(value: Any, cap: int) -> int:
    if cap <= 0 or not isinstance(value, (dict, list)):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_depth(item, cap - 1) for item in items), default=0)


def check_keys(data: Mapping[str, Any], allowed: Sequence[str], what: str) -> None:
    unknown = [key for key in data if key not in allowed]
    if unknown:
        named = [repr(key) for key in unknown if key.isidentifier() and len(key) <= 40]
        which = f"unknown key {', '.join(named)}" if named and len(named) == len(unknown) else "an unknown key"
        raise RequestError(400, f"{what}: {which} (expected {', '.join(allowed)})")


class TokenBuckets:
    """A token bucket per client address; the least recently seen are forgotten past ``size`` (bounded memory)."""

    def __init__(self, rate_per_s: float, burst: float, size: int, clock: Callable[[], float] = time.monotonic):
        self._rate, self._burst, self._size, self._clock = rate_per_s, burst, size, clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def take(self, client: str) -> float:
        """0 if the request may go; else the seconds until it may."""
        now = self._clock()
        tokens, then = self._buckets.pop(client, (self._burst, now))
        tokens = min(self._burst, tokens + (now - then) * self._rate)
        wait = 0.0
        if tokens >= 1.0:
            tokens -= 1.0
        else:
            wait = (1.0 - tokens) / self._rate
        self._buckets[client] = (tokens, now)
        while len(self._buckets) > self._size:
            self._buckets.popitem(last=False)
        return wait


# -- the routes' bodies ------------------------------------------------------------------------

STIMULUS_KEYS = ("target_rad", "bounds_rad", "envelope_rad")
STEP_KEYS = ("periods",)
EVENT_KEYS = ("label",)
CAPTURE_KEYS = ("name",)
#: The simulation actions a real-time run refuses (409): only a lock-step clock waits.
LOCKSTEP_ACTIONS = ("pause", "resume", "step")


def fault_keys() -> tuple[str, ...]:
    from emulator.faults import PARAMETERS

    return ("kind", "target", "duration_s", *PARAMETERS)


def _number(data: Mapping[str, Any], key: str, what: str) -> None:
    value = data.get(key)
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise RequestError(400, f"{what}: key '{key}': expected a number, but got a JSON {_json_type(value)}")


def _pair(data: Mapping[str, Any], key: str, what: str) -> None:
    value = data.get(key)
    if value is None:
        return
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):  # fmt: skip
        raise RequestError(400, f"{what}: key '{key}': expected [low, high], two numbers")


def _text(data: Mapping[str, Any], key: str, what: str, *, required: bool = True) -> None:
    value = data.get(key)
    if value is None and not required:
        return
    if not isinstance(value, str):
        got = "nothing" if key not in data else f"a JSON {_json_type(value)}"
        raise RequestError(400, f"{what}: key '{key}': expected a string, but got {got}")


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    names: dict[type, str] = {str: "string", list: "array", dict: "object"}
    return names.get(type(value), type(value).__name__)


# -- the server --------------------------------------------------------------------------------


class LiveServer:
    """The aiohttp app on its own thread; :meth:`close` stops it and leaves no thread or socket behind."""

    def __init__(self, app: _App, thread: threading.Thread, loop: asyncio.AbstractEventLoop, host: str, port: int):
        self._app, self._thread, self._loop = app, thread, loop
        self.host, self.port = host, port
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{port}"
        self._closed = False

    @property
    def stream_clients(self) -> int:
        """How many WebSocket clients are connected now."""
        return len(self._app.sockets)

    def close(self) -> None:
        """Stop serving: every connection closed, the port released, the thread joined (safe to call twice)."""
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._app.stopping.set)
            self._thread.join()

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(
    monitor: MonitorLike | None,
    steering: SteeringLike | None,
    *,
    host: str = DEFAULT_HOST,
    port: int = 0,
    token: str | None = None,
    proxy_control: str | None = None,
    proxy_token: str | None = None,
    info: Mapping[str, Any],
    limits: Limits = Limits(),  # frozen: one shared default is safe
    flag: str = "--control",
) -> LiveServer:
    """Serve the page, the state and (with ``steering`` or ``proxy_control``) the control API; see the module.

    ConfigError (one line, exit 2) for a non-loopback ``host`` without ``token``, a bad
    ``proxy_control`` URL, or an address that cannot be listened on (named by ``flag``).
    """
    check_control_bind(host, token, flag=flag)
    if steering is not None and proxy_control is not None:
        raise ValueError("serve: a steering or a proxied control URL, not both")
    if proxy_control is not None:
        parts = urlsplit(proxy_control)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ConfigError([f"--control {proxy_control[:80]!r}: expected a URL such as http://127.0.0.1:8765"])
    app = _App(monitor, steering, token=token, proxy=proxy_control.rstrip("/") if proxy_control else None,
               proxy_token=proxy_token, info=dict(info), limits=limits, loopback=is_loopback(host))  # fmt: skip
    loop = asyncio.new_event_loop()
    started = threading.Event()
    outcome: dict[str, Any] = {}

    def run() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(app.run(host, port, started, outcome))
        finally:
            started.set()
            with contextlib.suppress(Exception):
                loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    thread = threading.Thread(target=run, name="etcs-live-server", daemon=True)
    thread.start()
    started.wait()
    if "port" not in outcome:
        thread.join()
        error = outcome.get("error")
        reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)
        raise ConfigError([f"{flag} {host}:{port}: cannot listen there ({reason})"])
    return LiveServer(app, thread, loop, host, outcome["port"])


class _App:
    """The routes and middlewares, run on the server's loop."""

    def __init__(self, monitor: MonitorLike | None, steering: SteeringLike | None, *, token: str | None,
                 proxy: str | None, proxy_token: str | None, info: dict[str, Any], limits: Limits,
                 loopback: bool) -> None:  # fmt: skip
        self.monitor, self.steering = monitor, steering
        self.token = token.encode() if token is not None else None
        self.proxy, self.proxy_token = proxy, proxy_token
        self.limits = limits
        self.loopback = loopback
        self.control = steering is not None or proxy is not None
        self.info = {**info, "control": self.control, "fault_kinds": fault_kinds()}
        self.buckets = TokenBuckets(limits.rate_per_s, limits.burst, limits.clients_tracked)
        self.sockets: set[web.WebSocketResponse] = set()
        self.stopping = asyncio.Event()  # made on the caller's thread; used only on the loop's
        self.session: ClientSession | None = None
        self.port = 0
        self.host_names: set[str] = set()
        self._proxied_state: tuple[float, Any] = (-math.inf, None)

    # -- life ----------------------------------------------------------------------------------

    async def run(self, host: str, port: int, started: threading.Event, outcome: dict[str, Any]) -> None:
        app = web.Application(middlewares=[self.errors, self.guard], client_max_size=self.limits.body_bytes)
        self.routes(app)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0,
                               keepalive_timeout=self.limits.idle_timeout_s)  # fmt: skip
        await runner.setup()
        try:
            site = web.TCPSite(runner, host, port, reuse_address=True)
            try:
                await site.start()
            except OSError as exc:
                outcome["error"] = exc
                return
            self.port = runner.addresses[0][1] if runner.addresses else port
            self.host_names = {name for base in (*LOOPBACK_NAMES, host.strip("[]").lower())
                               for name in (base, f"[{base}]" if ":" in base else base)}  # fmt: skip
            if self.proxy is not None:
                self.session = ClientSession(timeout=ClientTimeout(total=self.limits.proxy_timeout_s))
            outcome["port"] = self.port
            started.set()
            await self.stopping.wait()
        finally:
            for ws in list(self.sockets):
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ws.close(code=WSCloseCode.GOING_AWAY, message=b"server closing"), 0.5)
            if self.session is not None:
                await self.session.close()
            await runner.cleanup()

    def routes(self, app: web.Application) -> None:
        get, add = app.router.add_get, app.router.add_route
        get("/", self.page, allow_head=False)
        get("/static/{path:.*}", self.static, allow_head=False)
        get("/api/info", self.get_info, allow_head=False)
        get("/api/state", self.get_state, allow_head=False)
        get("/api/series", self.get_series, allow_head=False)
        get("/api/stream", self.stream, allow_head=False)
        control: list[tuple[str, str, Handler]] = [
            ("PUT", "/api/stimulus", self.put_stimulus), ("DELETE", "/api/stimulus", self.delete_stimulus),
            ("POST", "/api/faults", self.post_fault), ("DELETE", "/api/faults", self.delete_faults),
            ("DELETE", "/api/faults/{id}", self.delete_fault),
            ("POST", "/api/simulation/{action}", self.simulation),
            ("POST", "/api/events", self.post_event),
            ("POST", "/api/captures", self.post_capture), ("DELETE", "/api/captures/{name}", self.delete_capture),
            ("GET", "/api/steering", self.get_steering),
        ]  # fmt: skip
        for method, path, handler in control:
            add(method, path, handler if self.proxy is None else self.forward)

    # -- middlewares -----------------------------------------------------------------------------

    @web.middleware
    async def errors(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Every refusal and failure as one JSON line; nothing a handler raises reaches aiohttp's HTML pages."""
        try:
            return await handler(request)
        except RequestError as exc:
            return error_response(exc.status, str(exc), exc.headers)
        except ConfigError as exc:  # a Steering's refusal: the scenario file's one-line problems, and its kind
            status = REFUSAL_STATUS.get(getattr(exc, "refusal", "invalid"), 400)
            return error_response(status, "; ".join(exc.problems) or str(exc))
        except web.HTTPException as exc:
            if exc.status < 400:
                raise
            if exc.status == 413:
                return error_response(413, f"body: expected at most {self.limits.body_bytes} bytes")
            if exc.status == 405:
                allowed = ", ".join(sorted(getattr(exc, "allowed_methods", ()) or ()))
                return error_response(405, f"method {request.method[:10]} not allowed here (allowed: {allowed})",
                                      {"Allow": allowed})  # fmt: skip
            if exc.status == 404:
                return error_response(404, "no such endpoint")
            return error_response(exc.status, exc.reason)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a bug of ours, or of a snapshot's producer: said, and the server goes on
            return error_response(500, f"internal error ({type(exc).__name__})")

    @web.middleware
    async def guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """Host, origin, rate and token, before any handler runs."""
        self.check_host(request)
        self.check_origin(request)
        wait = self.buckets.take(request.remote or "?")
        if wait > 0:
            limits = self.limits
            raise RequestError(429, f"too many requests: at most {limits.rate_per_s:g} a second (bursts of "
                                    f"{limits.burst:g})", {"Retry-After": str(math.ceil(wait))})  # fmt: skip
        if request.path.startswith("/api/") and not self.authorized(request):
            raise RequestError(401, "expected the header Authorization: Bearer TOKEN (the --control-token)",
                               {"WWW-Authenticate": 'Bearer realm="etcs-hil"'})  # fmt: skip
        response = await handler(request)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("X-Frame-Options", "DENY")
        response.headers.setdefault("Cache-Control", "no-store")
        return response

    def check_host(self, request: web.Request) -> None:
        """On a loopback bind the Host header must name it: a rebound DNS name reaches us, but says its own name."""
        if not self.loopback:
            return
        host = request.headers.get("Host", "")
        name, _, port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
        if not name:  # no port given
            name, port = host, ""
        if name.lower() not in self.host_names or (port and port != str(self.port)):
            raise RequestError(403, "Host header: expected the loopback address this server listens on "
                                    f"(e.g. 127.0.0.1:{self.port})")  # fmt: skip

    def check_origin(self, request: web.Request) -> None:
        """A browser's request from another site's page is refused (it sends Origin, or Sec-Fetch-Site)."""
        if request.headers.get("Sec-Fetch-Site", "").lower() == "cross-site":
            raise RequestError(403, "cross-site request refused")
        origin = request.headers.get("Origin")
        if origin is not None and origin.lower() != f"http://{request.headers.get('Host', '').lower()}":
            raise RequestError(403, "request from another origin refused")

    def authorized(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.headers.get("Authorization", "")
        scheme, _, value = given.partition(" ")
        if scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), self.token):
            return True
        cookie = request.cookies.get(TOKEN_COOKIE)
        return cookie is not None and hmac.compare_digest(cookie.encode(), self.token)

    # -- the page --------------------------------------------------------------------------------

    async def page(self, request: web.Request) -> web.StreamResponse:
        offered = request.query.get("token")
        if offered is not None and self.token is not None:
            if not hmac.compare_digest(offered.encode(), self.token):
                raise RequestError(401, "token: not this server's --control-token")
            response = web.Response(status=303, headers={"Location": "/"})
            response.set_cookie(TOKEN_COOKIE, offered, httponly=True, samesite="Strict", path="/")
            return response
        return self.file(STATIC_DIR / "index.html", page=True)

    async def static(self, request: web.Request) -> web.StreamResponse:
        relative = request.match_info["path"]
        parts = relative.split("/")
        if not relative or any(not p or p.startswith(".") or "\\" in p or "\0" in p for p in parts):
            raise RequestError(404, "no such file")
        root = STATIC_DIR.resolve()
        path = (root / relative).resolve()
        if not path.is_relative_to(root):
            raise RequestError(404, "no such file")
        return self.file(path)

    def file(self, path: Path, *, page: bool = False) -> web.StreamResponse:
        if not path.is_file():
            raise RequestError(404, "the page is not installed (hil/live/static)" if page else "no such file")
        kind, _ = mimetypes.guess_type(path.name)
        headers = {"Cache-Control": "no-cache"}
        if page:
            headers["Content-Security-Policy"] = "frame-ancestors 'none'"
        return web.Response(body=path.read_bytes(), content_type=kind or "application/octet-stream",
                            charset="utf-8" if (kind or "").startswith(("text/", "application/javascript")) else None,
                            headers=headers)  # fmt: skip

    # -- reading ---------------------------------------------------------------------------------

    async def get_info(self, request: web.Request) -> web.Response:
        return self.json(self.info)

    async def get_state(self, request: web.Request) -> web.Response:
        return self.json(await self.state())

    async def state(self) -> dict[str, Any]:
        state = dict(self.monitor.state()) if self.monitor is not None else {}
        if self.steering is not None:
            state["control"] = self.steering.state()
        elif self.proxy is not None:
            state["control"] = await self.proxied_control()
        return state

    async def proxied_control(self) -> Any:
        """The steered emulator's control state, asked at most five times a second (every stream shares it)."""
        then, value = self._proxied_state
        now = time.monotonic()
        if now - then < 0.2:
            return value
        self._proxied_state = (now, value)  # concurrent askers take the last one meanwhile
        try:
            status, body = await self.upstream("GET", "/api/state", b"")
            value = body.get("control") if status == 200 and isinstance(body, dict) else {"error": body.get(
                "error", f"status {status}") if isinstance(body, dict) else f"status {status}"}  # fmt: skip
        except RequestError as exc:
            value = {"error": str(exc)}
        self._proxied_state = (time.monotonic(), value)
        return value

    async def get_series(self, request: web.Request) -> web.Response:
        if self.monitor is None:
            raise RequestError(404, "series: this server has no monitor")
        query = request.query
        unknown = [key for key in query if key not in ("start_s", "end_s", "max_points")]
        if unknown:
            raise RequestError(400, "series: unknown query parameter (expected start_s, end_s, max_points)")
        start = self.query_number(query, "start_s", 0.0)
        end = self.query_number(query, "end_s", math.inf)
        points = self.query_number(query, "max_points", 2000.0)
        if end < start or points < 2 or points > 20000 or points != int(points):
            raise RequestError(400, "series: expected start_s <= end_s and a whole max_points in 2..20000")
        return self.json(self.monitor.series_window(start, end, int(points)))

    @staticmethod
    def query_number(query: Mapping[str, str], key: str, default: float) -> float:
        text = query.get(key)
        if text is None or text == "":
            return default
        try:
            value = float(text[:40])
        except ValueError:
            value = math.nan
        if not math.isfinite(value) and not (key == "end_s" and value == math.inf):
            raise RequestError(400, f"query parameter {key}: expected a finite number")
        return value

    @staticmethod
    def json(value: Any, status: int = 200) -> web.Response:
        return web.Response(text=dumps(value), status=status, content_type="application/json")

    # -- the stream ------------------------------------------------------------------------------

    async def stream(self, request: web.Request) -> web.StreamResponse:
        limits = self.limits
        hz = self.query_number(request.query, "hz", limits.stream_hz)
        if not 0 < hz <= MAX_STREAM_HZ:
            raise RequestError(400, f"stream: expected hz in (0, {MAX_STREAM_HZ:g}]")
        if len(self.sockets) >= limits.stream_clients:
            raise RequestError(503, f"stream: {limits.stream_clients} clients connected already, the most allowed")
        ws = web.WebSocketResponse(max_msg_size=4096, autoclose=True, autoping=True)
        await ws.prepare(request)
        sock = request.transport.get_extra_info("socket") if request.transport is not None else None
        if sock is not None:  # what waits unsent for this client is bounded in the kernel too
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 * 1024)
        self.sockets.add(ws)
        queue: asyncio.Queue[str] = asyncio.Queue(maxsize=limits.stream_queue)
        writer = asyncio.ensure_future(self.write_stream(ws, queue))
        reader = asyncio.ensure_future(self.read_stream(ws))
        try:
            cursor = 0
            while not ws.closed and not writer.done() and not reader.done():
                messages = []
                if self.monitor is not None:
                    series, new_cursor = self.monitor.series_since(cursor)
                    if new_cursor != cursor:
                        messages.append(dumps({**series, "type": "series"}))
                    cursor = new_cursor
                messages.append(dumps({**await self.state(), "type": "state"}))
                for text in messages:
                    unsent = request.transport.get_write_buffer_size() if request.transport is not None else 0
                    if queue.full() or unsent > limits.stream_buffer_bytes:
                        await self.drop(ws, request, f"too slow: {queue.qsize()} messages and {unsent} bytes unsent")
                        return ws
                    queue.put_nowait(text)
                await asyncio.wait({writer, reader}, timeout=1.0 / hz)
        finally:
            for task in (writer, reader):
                task.cancel()
            await asyncio.gather(writer, reader, return_exceptions=True)
            self.sockets.discard(ws)
            if not ws.closed:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ws.close(), 0.5)
        return ws

    @staticmethod
    async def write_stream(ws: web.WebSocketResponse, queue: asyncio.Queue[str]) -> None:
        with contextlib.suppress(ConnectionError, RuntimeError):
            while True:
                await ws.send_str(await queue.get())

    @staticmethod
    async def read_stream(ws: web.WebSocketResponse) -> None:
        """What the client sends is read (pings, its close) and ignored: the stream is one way."""
        with contextlib.suppress(Exception):
            async for message in ws:
                if message.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                    break

    @staticmethod
    async def drop(ws: web.WebSocketResponse, request: web.Request, reason: str) -> None:
        """Close a client that does not keep up, with the reason; abort it if even the close cannot go out."""
        try:
            await asyncio.wait_for(ws.close(code=WSCloseCode.TRY_AGAIN_LATER, message=reason.encode()[:120]), 0.5)
        except (asyncio.TimeoutError, ConnectionError, RuntimeError):
            if request.transport is not None:
                request.transport.abort()

    # -- control ---------------------------------------------------------------------------------

    async def body(self, request: web.Request, *, required: bool) -> dict[str, Any]:
        """The request's JSON object (empty: ``{}`` unless required), read within the body timeout."""
        limit = self.limits.body_bytes
        if request.content_length is not None and request.content_length > limit:
            raise RequestError(413, f"body: expected at most {limit} bytes, but got {request.content_length}")
        try:
            raw = await asyncio.wait_for(request.content.read(limit + 1), self.limits.body_timeout_s)
            while len(raw) <= limit and not request.content.at_eof():
                more = await asyncio.wait_for(request.content.read(limit + 1 - len(raw)), self.limits.body_timeout_s)
                if not more:
                    break
                raw += more
        except asyncio.TimeoutError:
            raise RequestError(408, f"body: did not arrive within {self.limits.body_timeout_s:g} s") from None
        if len(raw) > limit:
            raise RequestError(413, f"body: expected at most {limit} bytes")
        if not raw.strip():
            if required:
                raise RequestError(400, "body: expected a JSON object, but got none")
            return {}
        if request.content_type not in ("application/json", "application/octet-stream"):
            # A browser's cross-site form can send text/plain without asking first; JSON it cannot.
            raise RequestError(415, "body: expected Content-Type: application/json")
        return parse_body(raw, self.limits.depth)

    @property
    def steer(self) -> SteeringLike:
        if self.steering is None:
            raise RequestError(404, "no such endpoint")
        return self.steering

    async def put_stimulus(self, request: web.Request) -> web.Response:
        data = await self.body(request, required=True)
        check_keys(data, STIMULUS_KEYS, "stimulus")
        _number(data, "target_rad", "stimulus")
        _pair(data, "bounds_rad", "stimulus")
        _pair(data, "envelope_rad", "stimulus")
        return self.json(self.steer.set_stimulus(data))

    async def delete_stimulus(self, request: web.Request) -> web.Response:
        await self.body(request, required=False)
        return self.json(self.steer.clear_stimulus())

    async def post_fault(self, request: web.Request) -> web.Response:
        data = await self.body(request, required=True)
        check_keys(data, fault_keys(), "fault")
        _text(data, "kind", "fault")
        _text(data, "target", "fault", required=False)
        for key in data:
            if key not in ("kind", "target"):
                _number(data, key, "fault")
        return self.json(self.steer.inject_fault(data), status=201)

    async def delete_faults(self, request: web.Request) -> web.Response:
        await self.body(request, required=False)
        return self.json(self.steer.clear_fault(None))

    async def delete_fault(self, request: web.Request) -> web.Response:
        text = request.match_info["id"]
        if not (text.isascii() and text.isdigit() and len(text) <= 9):
            raise RequestError(404, "fault: no such id (expected the id POST /api/faults answered)")
        return self.json(self.steer.clear_fault(int(text)))

    async def simulation(self, request: web.Request) -> web.Response:
        action = request.match_info["action"]
        if action not in LOCKSTEP_ACTIONS:
            raise RequestError(404, "no such endpoint (expected /api/simulation/pause, resume or step)")
        data = await self.body(request, required=False)
        check_keys(data, STEP_KEYS if action == "step" else (), action)
        steering = self.steer
        if self.info.get("clock") == "realtime":
            raise RequestError(409, f"{action}: only a lock-step run can be paused and stepped (this clock is "
                                    "realtime)")  # fmt: skip
        if action == "pause":
            return self.json(steering.pause())
        if action == "resume":
            return self.json(steering.resume())
        periods = data.get("periods", 1)
        if isinstance(periods, bool) or not isinstance(periods, int) or not 1 <= periods <= 1_000_000:
            raise RequestError(400, "step: key 'periods': expected a whole number in 1..1000000")
        return self.json(steering.step(periods))

    async def post_event(self, request: web.Request) -> web.Response:
        data = await self.body(request, required=True)
        check_keys(data, EVENT_KEYS, "event")
        _text(data, "label", "event")
        return self.json(self.steer.mark(data["label"]), status=201)

    async def post_capture(self, request: web.Request) -> web.Response:
        data = await self.body(request, required=True)
        check_keys(data, CAPTURE_KEYS, "capture")
        _text(data, "name", "capture")
        return self.json(self.steer.start_capture(data["name"]), status=201)

    async def delete_capture(self, request: web.Request) -> web.Response:
        await self.body(request, required=False)
        return self.json(self.steer.stop_capture(request.match_info["name"]))

    async def get_steering(self, request: web.Request) -> web.Response:
        return self.json({"record": self.steer.record()})

    # -- forwarding (etcs-hil monitor --control URL) --------------------------------------------

    async def forward(self, request: web.Request) -> web.Response:
        """A control request, checked here as it would be there, then sent on with the emulator's token."""
        data = await self.body(request, required=False)
        raw = dumps(data).encode() if data else b""
        status, body = await self.upstream(request.method, request.rel_url.raw_path, raw)
        if not isinstance(body, dict):
            raise RequestError(502, "control: the emulator answered something other than a JSON object")
        return self.json(body, status=status)

    async def upstream(self, method: str, path: str, raw: bytes) -> tuple[int, Any]:
        assert self.session is not None and self.proxy is not None
        headers = {"Content-Type": "application/json"} if raw else {}
        if self.proxy_token:
            headers["Authorization"] = f"Bearer {self.proxy_token}"
        try:
            async with self.session.request(method, self.proxy + path, data=raw or None, headers=headers,
                                            allow_redirects=False) as response:  # fmt: skip
                text = await response.content.read(4 * 1024 * 1024 + 1)
                if len(text) > 4 * 1024 * 1024:
                    raise RequestError(502, "control: the emulator's answer is too long")
                try:
                    return response.status, json.loads(text or b"{}")
                except ValueError:
                    raise RequestError(502, f"control: the emulator answered {response.status} without JSON") from None
        except (OSError, asyncio.TimeoutError) as exc:
            reason = type(exc).__name__ if not str(exc) else str(exc)
            raise RequestError(502, f"control: cannot reach {self.proxy}: {reason}") from None
        except Exception as exc:  # aiohttp's ClientError family
            if isinstance(exc, RequestError):
                raise
            raise RequestError(502, f"control: cannot reach {self.proxy}: {type(exc).__name__}") from None
