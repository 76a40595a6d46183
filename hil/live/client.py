"""The scripts' side of the control API (:mod:`hil.live.server`): standard library only (urllib).

Example, against ``etcs-emulator scenarios/case1.yaml --clock lockstep --control 8765``::

    from hil.live.client import ControlClient

    rig = ControlClient("http://127.0.0.1:8765")   # token=... (or ETCS_CONTROL_TOKEN) beyond loopback
    rig.wait_until(lambda s: s["control"]["t_s"] >= 0.5)
    fault = rig.inject_fault("tps_offset", "tps1", offset_v=0.4)
    rig.mark("tps1 offset on")
    rig.wait_until(lambda s: s["control"]["t_s"] >= 1.0)
    rig.clear_fault(fault)

Every refusal raises :class:`ControlError` carrying the server's one line and its HTTP status.
"""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping
from typing import Any

TOKEN_ENV = "ETCS_CONTROL_TOKEN"
#: Answers longer than this are not read (the state of a run is a few kilobytes).
MAX_ANSWER_BYTES = 8 * 1024 * 1024


class ControlError(Exception):
    """The server refused a request, or could not be reached: its one line, and the HTTP status (None: no answer)."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


class ControlTimeoutError(ControlError, TimeoutError):
    """:meth:`ControlClient.wait_until` did not see its predicate hold in time."""


class ControlClient:
    """A client of one rig's control API (``etcs-emulator --control``, ``etcs-hil run --control``)."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 10.0) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"expected a URL such as http://127.0.0.1:8765, but got {url[:80]!r}")
        self.url = url.rstrip("/")
        self.token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        self.timeout_s = timeout_s
        # No proxy from the environment: the rig is on this machine, or named by its address.
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}), _NoRedirect())

    def __repr__(self) -> str:
        return f"ControlClient({self.url!r})"

    # -- reading -------------------------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        """The run: mode, control, clock, scenario, period_s, fault_kinds."""
        return self._call("GET", "/api/info")

    def state(self) -> dict[str, Any]:
        """The latest plant, command and check values; the steering's under ``"control"``."""
        return self._call("GET", "/api/state")

    def series(self, start_s: float = 0.0, end_s: float | None = None, max_points: int = 2000) -> dict[str, Any]:
        """Decimated columns of the window [start_s, end_s] (a monitor's)."""
        query: dict[str, Any] = {"start_s": start_s, "max_points": max_points}
        if end_s is not None:
            query["end_s"] = end_s
        return self._call("GET", "/api/series?" + urllib.parse.urlencode(query))

    def steering(self) -> list[dict[str, Any]]:
        """Every action applied so far, with its tick and plant time."""
        return list(self._call("GET", "/api/steering").get("record", []))

    def wait_until(self, predicate: Callable[[dict[str, Any]], Any], timeout_s: float = 30.0,
                   interval_s: float = 0.05) -> dict[str, Any]:  # fmt: skip
        """Poll the state until ``predicate(state)`` holds; that state (ControlTimeoutError after timeout_s)."""
        deadline = time.monotonic() + timeout_s
        state: dict[str, Any] = {}
        while True:
            try:
                state = self.state()
            except ControlError as error:
                if error.status != 429:
                    raise
            else:
                if predicate(state):
                    return state
            if time.monotonic() >= deadline:
                raise ControlTimeoutError(f"wait_until: did not hold within {timeout_s:g} s; last t_s = "
                                     f"{_t_of(state)}")  # fmt: skip
            time.sleep(interval_s)

    # -- MAPort: stimulus, simulation, capture, events --------------------------------------------

    def set_stimulus(self, target_rad: float, bounds_rad: tuple[float, float] | list[float],
                     envelope_rad: tuple[float, float] | list[float] | None = None) -> dict[str, Any]:  # fmt: skip
        """Hold this target and bounds (and envelope: default ``[target, target]``) from the next period."""
        body: dict[str, Any] = {"target_rad": target_rad, "bounds_rad": list(bounds_rad)}
        if envelope_rad is not None:
            body["envelope_rad"] = list(envelope_rad)
        return self._call("PUT", "/api/stimulus", body)

    def clear_stimulus(self) -> dict[str, Any]:
        """Back to the scenario's phases."""
        return self._call("DELETE", "/api/stimulus")

    def pause(self) -> dict[str, Any]:
        return self._call("POST", "/api/simulation/pause")

    def resume(self) -> dict[str, Any]:
        return self._call("POST", "/api/simulation/resume")

    def step(self, periods: int = 1) -> dict[str, Any]:
        """A paused lock-step run: advance ``periods`` control periods, then pause again."""
        return self._call("POST", "/api/simulation/step", {"periods": periods})

    def mark(self, label: str) -> dict[str, Any]:
        """An event mark: into the trace, report.json and the bus log (as a comment where the format has one)."""
        return self._call("POST", "/api/events", {"label": label})

    def start_capture(self, name: str) -> dict[str, Any]:
        """An extra log of the bus from now: ``<out>/captures/<name>.log``."""
        return self._call("POST", "/api/captures", {"name": name})

    def stop_capture(self, name: str) -> dict[str, Any]:
        return self._call("DELETE", f"/api/captures/{urllib.parse.quote(name, safe='')}")

    # -- EESPort: faults ------------------------------------------------------------------------------

    def inject_fault(self, kind: str, target: str = "", duration_s: float | None = None,
                     **parameter: float | int) -> int:  # fmt: skip
        """Switch a fault on from the next period (as a scenario's ``faults:`` entry, without its start); its id."""
        body: dict[str, Any] = {"kind": kind, "target": target, **parameter}
        if duration_s is not None:
            body["duration_s"] = duration_s
        answer = self._call("POST", "/api/faults", body)
        return int(answer["id"])

    def clear_fault(self, fault_id: int | None = None) -> dict[str, Any]:
        """Switch a fault injected through the API off (None: every one of them)."""
        if fault_id is None:
            return self._call("DELETE", "/api/faults")
        return self._call("DELETE", f"/api/faults/{int(fault_id)}")

    # -- the wire --------------------------------------------------------------------------------------

    def _call(self, method: str, path: str, body: Mapping[str, Any] | None = None) -> dict[str, Any]:
        data = json.dumps(body, allow_nan=False).encode() if body is not None else None
        headers = {"Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        request = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        what = f"{method} {path.split('?', maxsplit=1)[0]}"
        try:
            with self._opener.open(request, timeout=self.timeout_s) as response:
                return _object(response.read(MAX_ANSWER_BYTES), what)
        except urllib.error.HTTPError as error:
            with error:
                raw = error.read(64 * 1024)
            try:
                message = str(json.loads(raw)["error"])
            except (ValueError, KeyError, TypeError):
                message = f"HTTP {error.code} {error.reason}"
            raise ControlError(f"{what}: {message}", error.code) from None
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise ControlError(f"{what}: cannot reach {self.url}: {reason}") from None


def _object(raw: bytes, what: str) -> dict[str, Any]:
    try:
        value = json.loads(raw)
    except ValueError:
        raise ControlError(f"{what}: the answer is not JSON") from None
    if not isinstance(value, dict):
        raise ControlError(f"{what}: expected a JSON object, but got a {type(value).__name__}")
    return value


def _t_of(state: Mapping[str, Any]) -> Any:
    control = state.get("control")
    if isinstance(control, Mapping) and "t_s" in control:
        return control["t_s"]
    return state.get("t_s")


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """A redirect is an answer of its own (the page's ``?token=``), never followed with the token in tow."""

    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None
