"""The control API against hostile clients: each gets one clear error, and the server (and the run) go on.

Real clients (raw sockets, urllib, aiohttp) against a real server on 127.0.0.1. Most tests put a
stand-in steering and monitor behind it (the server's own checks come before either is called); the
last ones steer a real lock-step emulator on a real python-can bus while the hostile requests come.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from etcs_common.errors import ConfigError
from hil.live.client import ControlClient, ControlError
from hil.live.server import Limits, LiveServer, serve
from tests.conftest import ROOT

TOKEN = "a-test-token-of-enough-characters"
#: Generous wall bounds for things that happen "soon" (never asserted as durations).
PATIENCE_S = 20.0


class FakeMonitor:
    """A LiveMonitor's read side: a state that grows, series rows by cursor."""

    def __init__(self, state_pad: int = 0) -> None:
        self.rows = 0
        self.pad = "x" * state_pad

    def state(self) -> dict[str, Any]:
        self.rows += 1
        return {"t_s": self.rows * 0.001, "plant": {"angle_rad": float("nan")}, "pad": self.pad}

    def series_since(self, cursor: int, max_points: int = 2000) -> tuple[dict[str, Any], int]:
        return {"t_s": [cursor * 0.001], "angle_rad": [0.1]}, cursor + 1

    def series_window(self, start_s: float, end_s: float, max_points: int = 2000) -> dict[str, Any]:
        return {"t_s": [start_s], "angle_rad": [0.1], "max_points": max_points}


class FakeSteering:
    """A Steering's request side: records each call, refuses what a scenario would (ConfigError)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.lock = threading.Lock()

    def _did(self, name: str, value: Any = None) -> dict[str, Any]:
        with self.lock:
            self.calls.append((name, value))
            return {"queued": True, "id": len(self.calls)}

    def set_stimulus(self, data: Mapping[str, Any]) -> dict[str, Any]:
        if not -1 <= data.get("target_rad", 0) <= 3:
            raise ConfigError(["stimulus: key 'target_rad': expected -1 <= x <= 3"])
        return self._did("set_stimulus", dict(data))

    def clear_stimulus(self) -> dict[str, Any]:
        return self._did("clear_stimulus")

    def inject_fault(self, data: Mapping[str, Any]) -> dict[str, Any]:
        return self._did("inject_fault", dict(data))

    def clear_fault(self, fault_id: int | None) -> dict[str, Any]:
        return self._did("clear_fault", fault_id)

    def mark(self, label: str) -> dict[str, Any]:
        return self._did("mark", label)

    def start_capture(self, name: str) -> dict[str, Any]:
        return self._did("start_capture", name)

    def stop_capture(self, name: str) -> dict[str, Any]:
        return self._did("stop_capture", name)

    def pause(self) -> dict[str, Any]:
        return self._did("pause")

    def resume(self) -> dict[str, Any]:
        return self._did("resume")

    def step(self, periods: int = 1) -> dict[str, Any]:
        return self._did("step", periods)

    def state(self) -> dict[str, Any]:
        return {"paused": False, "t_s": 0.0, "tick": 0}

    def record(self) -> list[dict[str, Any]]:
        with self.lock:
            return [{"action": name} for name, _ in self.calls]


INFO = {"mode": "emulator", "clock": "lockstep", "scenario": "fake", "period_s": 0.001}


@pytest.fixture
def steering() -> FakeSteering:
    return FakeSteering()


@contextlib.contextmanager
def running(steering: Any = None, monitor: Any = None, **options: Any) -> Iterator[LiveServer]:
    before = set(threading.enumerate())
    server = serve(monitor if monitor is not None else FakeMonitor(), steering, info=options.pop("info", INFO),
                   **options)  # fmt: skip
    try:
        yield server
    finally:
        server.close()
        assert set(threading.enumerate()) <= before, "the server left a thread behind"
        with pytest.raises(OSError), socket.create_connection(("127.0.0.1", server.port), timeout=2):
            pass  # the port is closed


def raw(server: LiveServer, request: bytes, *, read_timeout_s: float = PATIENCE_S) -> tuple[int, dict[str, str], bytes]:
    """One request as bytes on a fresh connection; the answer's status, headers and body (status 0: closed)."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=read_timeout_s) as sock:
        with contextlib.suppress(OSError):
            sock.sendall(request)
        data = b""
        with contextlib.suppress(OSError):
            while chunk := sock.recv(65536):
                data += chunk
                if b"\r\n\r\n" in data:
                    head, _, body = data.partition(b"\r\n\r\n")
                    length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n")
                                   if line.lower().startswith(b"content-length:")), None)  # fmt: skip
                    if length is not None and len(body) >= length:
                        break
    if not data:
        return 0, {}, b""
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, body


def request(server: LiveServer, method: str, path: str, body: bytes = b"", *,
            headers: Mapping[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:  # fmt: skip
    fields = {"Host": f"127.0.0.1:{server.port}", "Connection": "close", **(headers or {})}
    if body and "Content-Type" not in fields:
        fields["Content-Type"] = "application/json"
    if body or method in ("POST", "PUT"):
        fields.setdefault("Content-Length", str(len(body)))
    head = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in fields.items()) + "\r\n"
    return raw(server, head.encode() + body)


def error_of(answer: tuple[int, dict[str, str], bytes]) -> str:
    status, headers, body = answer
    assert headers.get("content-type", "").startswith("application/json"), (status, headers, body[:200])
    message = json.loads(body)["error"]
    assert isinstance(message, str) and "\n" not in message and 0 < len(message) <= 300
    return message


def still_serving(server: LiveServer, steering: FakeSteering | None = None) -> None:
    client = ControlClient(server.url)
    assert client.info()["scenario"] == "fake"
    if steering is not None:
        before = len(steering.calls)
        client.mark("still here")
        assert steering.calls[before:] == [("mark", "still here")]


# -- bodies ---------------------------------------------------------------------------------------


def test_a_huge_body_is_refused_by_its_length_before_it_is_read(steering: FakeSteering) -> None:
    with running(steering) as server:
        head = (f"POST /api/events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {64 * 1024 * 1024}\r\nConnection: close\r\n\r\n").encode()  # fmt: skip
        answer = raw(server, head + b"{" * 1000)
        assert answer[0] == 413
        assert "16384 bytes" in error_of(answer)
        still_serving(server, steering)
        assert steering.calls[:-1] == []


def test_a_huge_chunked_body_is_cut_at_the_limit(steering: FakeSteering) -> None:
    with running(steering) as server:
        chunk = b'{"label": "' + b"a" * 30000 + b'"}'
        head = (f"POST /api/events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
                "Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n").encode()  # fmt: skip
        answer = raw(server, head + f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n0\r\n\r\n")
        assert answer[0] == 413
        error_of(answer)
        still_serving(server, steering)


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (b"this is not json <script>", "does not parse"),
        (b'{"label": "unterminated', "does not parse"),
        (b"\xff\xfe\x00garbage", "not UTF-8"),
        (b"[1, 2, 3]", "got a JSON list"),
        (b'"a string"', "got a JSON str"),
        (b"[" * 8000 + b"]" * 8000, "deep"),
        (b'{"label": ' + b"[" * 5000 + b"]" * 5000 + b"}", "deep"),
        (b'{"label": {"a": {"b": {"c": 1}}}}', "deep"),
        (b'{"label": NaN}', "does not parse"),
        (b'{"label": Infinity}', "does not parse"),
        (b'{"label": -Infinity}', "does not parse"),
        (b'{"label": 1e999}', "does not parse"),
        (b'{"label": ' + b"9" * 5000 + b"}", "does not parse"),
        (b'{"label": "x", "label2": 1}', "unknown key 'label2'"),
        (b'{"label": "x", "\\u0000\\n<b>": 1}', "an unknown key"),
        (b'{"label": 5}', "expected a string, but got a JSON number"),
        (b'{"label": null}', "expected a string"),
        (b"{}", "expected a string, but got nothing"),
        (b"", "got none"),
    ],
)
def test_hostile_json_gets_one_line_quoting_nothing_of_it(steering: FakeSteering, body: bytes, expected: str) -> None:
    with running(steering) as server:
        answer = request(server, "POST", "/api/events", body)
        assert answer[0] == 400, answer
        message = error_of(answer)
        assert expected in message
        for quoted in (b"script", b"unterminated", b"garbage", b"<b>"):
            assert quoted.decode() not in message or quoted not in body
        assert steering.calls == []
        still_serving(server, steering)


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ({"target_rad": "0.5", "bounds_rad": [0, 1]}, "key 'target_rad': expected a number, but got a JSON string"),
        ({"target_rad": True, "bounds_rad": [0, 1]}, "expected a number, but got a JSON boolean"),
        ({"target_rad": 0.5, "bounds_rad": 3}, "key 'bounds_rad': expected [low, high]"),
        ({"target_rad": 0.5, "bounds_rad": [0, 1, 2]}, "expected [low, high]"),
        ({"target_rad": 0.5, "bounds_rad": [0, "1"]}, "expected [low, high]"),
        ({"target_rad": 0.5, "bounds_rad": [0, 1], "envelope": [0, 1]}, "unknown key 'envelope'"),
        ({"target_rad": 9.0, "bounds_rad": [0, 1]}, "stimulus: key 'target_rad': expected -1 <= x <= 3"),
    ],
)
def test_wrong_types_and_values_of_a_stimulus(steering: FakeSteering, body: dict[str, Any], expected: str) -> None:
    with running(steering) as server:
        with pytest.raises(ControlError) as caught:
            ControlClient(server.url)._call("PUT", "/api/stimulus", body)
        assert caught.value.status == 400
        assert expected in str(caught.value)
        assert steering.calls == []


def test_wrong_fault_and_step_bodies(steering: FakeSteering) -> None:
    client_calls: list[tuple[str, str, dict[str, Any] | None, int, str]] = [
        ("POST", "/api/faults", {"kind": 3}, 400, "key 'kind': expected a string"),
        ("POST", "/api/faults", {"kind": "tps_offset", "offset_v": "big"}, 400, "key 'offset_v': expected a number"),
        ("POST", "/api/faults", {"kind": "tps_offset", "start_s": 1.0}, 400, "unknown key 'start_s'"),
        ("POST", "/api/faults", {"kind": "tps_offset", "trigger": {}}, 400, "unknown key 'trigger'"),
        ("POST", "/api/simulation/step", {"periods": 0}, 400, "whole number in 1..1000000"),
        ("POST", "/api/simulation/step", {"periods": 2.5}, 400, "whole number"),
        ("POST", "/api/simulation/step", {"periods": True}, 400, "whole number"),
        ("POST", "/api/simulation/pause", {"periods": 1}, 400, "unknown key 'periods'"),
        ("POST", "/api/simulation/rewind", None, 404, "no such endpoint"),
        ("DELETE", "/api/faults/-1", None, 404, "no such id"),
        ("DELETE", "/api/faults/1e3", None, 404, "no such id"),
        ("DELETE", "/api/faults/99999999999999", None, 404, "no such id"),
        ("PATCH", "/api/faults", None, 405, "not allowed here (allowed: DELETE, POST)"),
        ("GET", "/api/nothing-here", None, 404, "no such endpoint"),
        ("GET", "/api/series?start_s=nan", None, 400, "finite number"),
        ("GET", "/api/series?start_s=2&end_s=1", None, 400, "start_s <= end_s"),
        ("GET", "/api/series?max_points=1e9", None, 400, "max_points"),
        ("GET", "/api/series?evil=1", None, 400, "unknown query parameter"),
    ]
    with running(steering) as server:
        client = ControlClient(server.url)
        for method, path, body, status, expected in client_calls:
            with pytest.raises(ControlError) as caught:
                client._call(method, path, body)
            assert (caught.value.status, expected in str(caught.value)) == (status, True), (path, str(caught.value))
        assert steering.calls == []
        still_serving(server, steering)


def test_a_body_not_marked_json_is_refused_a_browser_form_cannot_post(steering: FakeSteering) -> None:
    with running(steering) as server:
        for kind in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x"):
            answer = request(server, "POST", "/api/events", b'{"label": "x"}', headers={"Content-Type": kind})
            assert answer[0] == 415
            assert "application/json" in error_of(answer)
        assert steering.calls == []


def test_a_steering_refusal_is_its_one_line(steering: FakeSteering) -> None:
    with running(steering) as server, pytest.raises(ControlError) as caught:
        ControlClient(server.url).set_stimulus(5.0, (0.0, 1.0))
    assert caught.value.status == 400
    assert str(caught.value) == "PUT /api/stimulus: stimulus: key 'target_rad': expected -1 <= x <= 3"


def test_pause_and_step_on_a_realtime_run_conflict(steering: FakeSteering) -> None:
    with running(steering, info={**INFO, "clock": "realtime"}) as server:
        client = ControlClient(server.url)
        for action in (client.pause, client.resume, client.step):
            with pytest.raises(ControlError) as caught:
                action()
            assert caught.value.status == 409
            assert "only a lock-step run" in str(caught.value)
        assert steering.calls == []


# -- the page's files -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path",
    [
        "/static/../server.py", "/static/%2e%2e/server.py", "/static/..%2fserver.py", "/static/%2e%2e%2fserver.py",
        "/static/vendor/../../server.py", "/static/./../server.py", "/static//etc/passwd", "/static/%2fetc%2fpasswd",
        "/static/..\\server.py", "/static/..%5cserver.py", "/static/%00", "/static/", "/static/.hidden",
        "/static/vendor", "/../hil/live/server.py", "/static/../../../../../../etc/passwd",
    ],
)  # fmt: skip
def test_path_traversal_on_static_reaches_nothing_outside_it(path: str) -> None:
    with running() as server:
        status, _, body = answer = request(server, "GET", path)
        assert status in (400, 404), answer
        assert b"import" not in body and b"root:" not in body
        if status == 404:
            error_of(answer)


# -- who may ask ----------------------------------------------------------------------------------


def test_a_token_is_needed_for_every_api_request(steering: FakeSteering) -> None:
    with running(steering, token=TOKEN) as server:
        for headers in ({}, {"Authorization": "Bearer wrong-token-of-some-length"}, {"Authorization": TOKEN},
                        {"Authorization": f"Basic {TOKEN}"}, {"Authorization": f"Bearer {TOKEN}x"},
                        {"Cookie": "etcs_control_token=nope"}):  # fmt: skip
            for method, path in (("GET", "/api/state"), ("GET", "/api/info"), ("POST", "/api/events"),
                                 ("GET", "/api/stream")):  # fmt: skip
                answer = request(server, method, path, b'{"label": "x"}' if method == "POST" else b"", headers=headers)
                assert answer[0] == 401, (headers, path)
                assert "Bearer" in error_of(answer)
                assert answer[1].get("www-authenticate", "").startswith("Bearer")
        assert steering.calls == []
        with pytest.raises(ControlError) as caught:
            ControlClient(server.url, token="").state()
        assert caught.value.status == 401
        client = ControlClient(server.url, token=TOKEN)
        assert client.info()["control"] is True
        client.mark("with the token")
        assert steering.calls == [("mark", "with the token")]


def test_the_page_takes_the_token_once_into_a_strict_http_only_cookie(steering: FakeSteering) -> None:
    with running(steering, token=TOKEN) as server:
        assert request(server, "GET", "/?token=wrong-token-of-some-length")[0] == 401
        status, headers, _ = request(server, "GET", f"/?token={TOKEN}")
        assert status == 303 and headers["location"] == "/"
        cookie = headers["set-cookie"]
        assert cookie.startswith(f"etcs_control_token={TOKEN};")
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        answer = request(server, "GET", "/api/state", headers={"Cookie": f"etcs_control_token={TOKEN}"})
        assert answer[0] == 200 and "control" in json.loads(answer[2])


def test_a_non_loopback_bind_without_a_token_is_refused() -> None:
    for host in ("0.0.0.0", "::", "192.0.2.1", "example.org", "127.0.0.1.example.org"):
        with pytest.raises(ConfigError, match="binding beyond the loopback needs a bearer token"):
            serve(FakeMonitor(), None, host=host, info=INFO)
    with pytest.raises(ConfigError, match="at least 16 printable ASCII characters"):
        serve(FakeMonitor(), None, token="short", info=INFO)


def test_a_port_in_use_is_one_line() -> None:
    with running() as first, pytest.raises(ConfigError, match=r"cannot listen there"):
        serve(FakeMonitor(), None, port=first.port, info=INFO)


def test_dns_rebinding_and_other_origins_are_refused(steering: FakeSteering) -> None:
    with running(steering) as server:
        port = server.port
        for headers in ({"Host": f"evil.example:{port}"}, {"Host": "evil.example"}, {"Host": f"127.0.0.1:{port + 1}"},
                        {"Host": ""}, {"Origin": "http://evil.example"}, {"Origin": "null"},
                        {"Origin": f"http://localhost:{port}"}, {"Sec-Fetch-Site": "cross-site"}):  # fmt: skip
            answer = request(server, "POST", "/api/events", b'{"label": "x"}', headers=headers)
            assert answer[0] == 403, headers
            error_of(answer)
        assert steering.calls == []
        for host in (f"localhost:{port}", f"[::1]:{port}", "127.0.0.1"):
            answer = request(server, "GET", "/api/info", headers={"Host": host})
            assert answer[0] == 200, host
        answer = request(server, "POST", "/api/events", b'{"label": "ok"}',
                         headers={"Origin": f"http://127.0.0.1:{port}"})  # fmt: skip
        assert answer[0] == 201 and steering.calls == [("mark", "ok")]


def test_too_many_requests_get_429_and_the_others_go_on(steering: FakeSteering) -> None:
    limits = Limits(rate_per_s=0.5, burst=5)
    with running(steering, limits=limits) as server:
        client = ControlClient(server.url)
        answers: list[int | None] = []
        for _ in range(20):
            try:
                client.mark("flood")
                answers.append(201)
            except ControlError as error:
                answers.append(error.status)
                assert "too many requests" in str(error)
        assert answers.count(201) <= 6 and answers.count(429) >= 14
        status, headers, _ = request(server, "GET", "/api/info")
        assert status == 429 and int(headers["retry-after"]) >= 1


# -- slow and rude clients -------------------------------------------------------------------------


def test_half_a_request_line_is_closed_at_the_idle_timeout(steering: FakeSteering) -> None:
    with running(steering, limits=Limits(idle_timeout_s=0.5)) as server:
        with socket.create_connection(("127.0.0.1", server.port), timeout=PATIENCE_S) as sock:
            sock.sendall(f"POST /api/events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Le".encode())
            assert sock.recv(1024) == b""  # closed by the server, not by us
        still_serving(server, steering)
        assert steering.calls == [("mark", "still here")]


def test_half_a_body_gets_408(steering: FakeSteering) -> None:
    with running(steering, limits=Limits(body_timeout_s=0.5)) as server:
        head = (f"POST /api/events HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: application/json\r\n"
                "Content-Length: 100\r\nConnection: close\r\n\r\n").encode()  # fmt: skip
        answer = raw(server, head + b'{"label": "half')
        assert answer[0] == 408
        assert "did not arrive within 0.5 s" in error_of(answer)
        still_serving(server, steering)
        assert steering.calls == [("mark", "still here")]


def _handshake(port: int, path: str = "/api/stream?hz=30") -> socket.socket:
    """A WebSocket opened by hand, with a tiny receive buffer, that will never read."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(PATIENCE_S)
    sock.connect(("127.0.0.1", port))
    head = (f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")  # fmt: skip
    sock.sendall(head.encode())
    answer = b""
    while b"\r\n\r\n" not in answer:
        answer += sock.recv(1)
    assert answer.startswith(b"HTTP/1.1 101"), answer
    return sock


def _until(condition: Any, what: str) -> None:
    deadline = time.monotonic() + PATIENCE_S
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_a_websocket_client_that_never_reads_is_dropped(steering: FakeSteering) -> None:
    limits = Limits(stream_queue=2, stream_buffer_bytes=64 * 1024)
    with running(steering, FakeMonitor(state_pad=20000), limits=limits) as server:
        sock = _handshake(server.port)
        try:
            _until(lambda: server.stream_clients == 1, "the client connected")
            _until(lambda: server.stream_clients == 0, "the server dropped the client that never reads")
            still_serving(server, steering)
        finally:
            sock.close()


def test_clients_that_disconnect_mid_stream_leave_nothing_behind(steering: FakeSteering) -> None:
    async def go(url: str) -> None:
        for how in ("close", "abort", "reset"):
            async with aiohttp.ClientSession() as session:
                ws = await session.ws_connect(url + "/api/stream?hz=30")
                first = await ws.receive_json()
                assert first["type"] in ("series", "state")
                if how == "close":
                    await ws.close()
                elif how == "abort":
                    ws._response.connection.transport.abort()  # type: ignore[union-attr]
                else:
                    ws._response.connection.transport.close()  # type: ignore[union-attr]

    with running(steering) as server:
        asyncio.run(go(server.url))
        _until(lambda: server.stream_clients == 0, "every stream ended")
        still_serving(server, steering)


def test_stream_clients_are_bounded_in_number(steering: FakeSteering) -> None:
    with running(steering, limits=Limits(stream_clients=2)) as server:
        socks = [_handshake(server.port, "/api/stream?hz=1") for _ in range(2)]
        try:
            _until(lambda: server.stream_clients == 2, "two clients")
            answer = request(server, "GET", "/api/stream", headers={
                "Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
                "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})  # fmt: skip
            assert answer[0] == 503
            assert "2 clients connected already" in error_of(answer)
            assert request(server, "GET", "/api/stream?hz=31")[0] == 400
        finally:
            for sock in socks:
                sock.close()
        _until(lambda: server.stream_clients == 0, "both gone")


def test_a_closed_server_leaves_no_thread_or_socket_and_closes_twice() -> None:
    before = set(threading.enumerate())
    server = serve(FakeMonitor(), FakeSteering(), info=INFO)
    sock = _handshake(server.port)
    try:
        _until(lambda: server.stream_clients == 1, "a stream client")
        server.close()
        server.close()
    finally:
        sock.close()
    assert set(threading.enumerate()) <= before
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", server.port), timeout=2):
        pass


# -- a real run under fire ------------------------------------------------------------------------


def test_hostile_requests_during_a_real_run_change_none_of_its_frames(tmp_path: Path) -> None:
    """A steered lock-step run (nothing steered but pause, step and resume) under every kind of hostile request
    writes the same trace.csv and bus.log, byte for byte, as the same run without --control."""
    base = [sys.executable, "-m", "hil", "run", str(ROOT / "scenarios" / "case1.yaml"), "--duration", "0.2",
            "--no-plot", "--quiet"]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "ETCS_CONTROL_TOKEN"}
    calm = subprocess.run([*base, "--out", str(tmp_path / "calm")], cwd=ROOT, capture_output=True, text=True,
                          timeout=PATIENCE_S * 6, check=False, env=env)  # fmt: skip
    assert calm.returncode == 0, calm.stderr
    steered = [*base, "--out", str(tmp_path / "steered"), "--control", "0", "--control-paused"]
    process = subprocess.Popen(steered, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               env=env)  # fmt: skip
    try:
        assert process.stderr is not None
        line = process.stderr.readline()
        url = line.strip().rsplit(" ", 1)[-1]
        assert url.startswith("http://127.0.0.1:"), line
        port = int(url.rsplit(":", 1)[1])
        client = ControlClient(url)
        client.wait_until(lambda s: s["control"]["held"], timeout_s=PATIENCE_S)
        _barrage(port)
        tick = client.state()["control"]["tick"]
        never_reads = _handshake(port)
        try:
            _barrage(port)
            assert client.state()["control"]["tick"] == tick  # still held where it was: nothing got through
            # Half the run is let through and the barrage starts while it runs (after a resume the
            # run could end, and its server close, before the barrage began).
            client.step(100)
            _barrage(port)
            client.resume()
        finally:
            never_reads.close()
        _, err = process.communicate(timeout=PATIENCE_S * 6)
        assert process.returncode == 0, err
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    for name in ("trace.csv", "bus.log"):
        assert (tmp_path / "steered" / name).read_bytes() == (tmp_path / "calm" / name).read_bytes(), name
    report = json.loads((tmp_path / "steered" / "report.json").read_text())
    assert [entry["action"] for entry in report["steering"]] == ["pause", "step", "resume"]


def _barrage(port: int) -> None:
    """One of each hostile request at a real server; each gets its one error (or is closed), none gets through."""

    class At:
        def __init__(self, port: int) -> None:
            self.port = port

    server: Any = At(port)
    bad_bodies = [b"not json", b"[" * 8000 + b"]" * 8000, b'{"label": NaN}', b'{"label": 1e999}',
                  b'{"label": "x", "evil": 1}', b"[1]", b'{"label": 7}']  # fmt: skip
    for body in bad_bodies:
        assert request(server, "POST", "/api/events", body)[0] == 400
    for body in (b'{"kind": "tps_offset", "target": "tps1"}', b'{"kind": "no_such_kind"}',
                 b'{"kind": "tps_offset", "target": "tps1", "offset_v": 99}'):  # fmt: skip
        answer = request(server, "POST", "/api/faults", body)
        assert answer[0] == 400, answer
        error_of(answer)
    head = (f"POST /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {10**9}\r\nConnection: close\r\n\r\n").encode()  # fmt: skip
    assert raw(server, head)[0] == 413
    assert request(server, "GET", "/static/../../../../etc/passwd")[0] == 404
    assert request(server, "GET", "/api/state", headers={"Host": "rebound.example"})[0] == 403
    assert request(server, "PUT", "/api/stimulus", b'{"target_rad": "high", "bounds_rad": [0, 1]}')[0] == 400

    async def disconnect_mid_stream() -> None:
        async with aiohttp.ClientSession() as session:
            ws = await session.ws_connect(f"http://127.0.0.1:{port}/api/stream?hz=30")
            await ws.receive()
            ws._response.connection.transport.abort()  # type: ignore[union-attr]

    asyncio.run(disconnect_mid_stream())
