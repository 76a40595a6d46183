"""LiveMonitor: a bus decoded and judged while the run goes on, with ``report``'s own code.

A passive third node (a ``can.Listener``): every frame the bus delivers is appended to a
deque (:meth:`LiveMonitor.on_message_received`, O(1), never blocks the bus's thread). A
worker thread drains the deque every ``refresh_s``, feeds the frames to the streaming decoder
``report`` reads a log with (:class:`hil.logs.decode.LogDecoder`; a mapped layout's frames
first become the contract's, :class:`hil.logs.translate.LayoutTranslator`), and judges the
whole run so far with ``report``'s judging (:func:`hil.logs.judge.judge_decoded`). So the
figures are the offline ones: :meth:`LiveMonitor.final_report` after :meth:`stop` is the
report ``etcs-hil report`` makes of the same frames.

**Cost.** Decoding is incremental, but each re-judge runs over the whole run (the trace,
the metrics, the checks: O(rows)). The re-judges are spaced so that they take at most
``judge_share`` (20 %) of the worker's time: the interval is the last judge's cost divided by
that share, and at least ``refresh_s``. A short run is re-judged every refresh; an hours-long
run at 1 kHz (millions of rows) every several seconds to a minute, and the page's plots and
panels update as often. Memory is the decoder's (24 bytes an accepted frame, as ``report``)
plus the display columns (8 bytes a value, :data:`SERIES_COLUMNS` per row).

**Display.** :meth:`series_since` and :meth:`series_window` give the trace's columns for the
page, decimated to at most ``max_points`` rows per answer: per bucket of rows, each column's
minimum and maximum in the order they came (peaks and dips survive), at the bucket's first
and last time. The whole run is kept; only the display is decimated, never the checks. The
2 % band is ``settling_band_fraction`` x |target| around the target (the scenario's fraction,
else 2 %); the barrier on z1 is (-k_a1, k_b1) = (envelope_low - bound_low, bound_high -
envelope_high), as the error-bound check reads it.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from dbc.contract import (
    COMMAND,
    COMMAND_ENABLE,
    CONTROLLER_DIAG,
    DIAG_FAIL_SAFE,
    FAULT_STATUS,
    FAULT_STATUS_ACTIVE,
    FAULT_STATUS_COUNT,
    FAULT_STATUS_LAST_COMMAND,
    FAULT_STATUS_RIG_CONTROL,
    RIG_FAULT_COMMAND,
    RIG_KIND,
    Contract,
)
from hil.logs.decode import LogDecoder
from hil.logs.judge import Judgement, LogCounts, judge_decoded
from hil.results.verdict import Check

if TYPE_CHECKING:
    from dbc.mapping import BusMapping
    from emulator.scenario import Scenario

#: The columns of the page's series, in order (``t`` first): the trace's, the band, the barrier, the latency.
SERIES_COLUMNS = (
    "t", "theta", "theta_ref", "bound_low", "bound_high", "envelope_low", "envelope_high", "band_low", "band_high",
    "z1", "barrier_low", "barrier_high", "u_request", "u_applied", "latency_ms", "faults_active", "ecu_fail_safe",
    "omega",
)  # fmt: skip
DEFAULT_MAX_POINTS = 2000
#: The share of the worker's time re-judging may take.
JUDGE_SHARE = 0.2
#: Frames turned into arrays at once (a backlog is fed in chunks of this many).
FEED_CHUNK = 1 << 15
#: Checks that can only be decided at the end of a run: "pending" while it goes on.
DECIDED_AT_THE_END = ("coverage",)
#: A cursor of :meth:`LiveMonitor.series_since` counts rows below this; above, the series' generation.
_GENERATION = 1 << 40


def pending(check: Check, data_end_s: float | None, period_s: float, *, final: bool) -> bool:
    """Whether a failed check may still pass as the run goes on: not a failure yet, while the run is live.

    The coverage check (the run has not spanned its scenario yet), and a scenario expectation
    whose window has not come ("not judged": its anchor not yet seen, no period in it) or whose
    failure is at the data's end (a "within" rule not yet held at the window's end).
    """
    if final or check.passed:
        return False
    if check.name in DECIDED_AT_THE_END:
        return True
    if not check.name.startswith("expect."):
        return False
    if "not judged" in check.message:
        return True
    edge = (data_end_s if data_end_s is not None else 0.0) - 1.5 * period_s
    return check.time_s is not None and check.time_s >= edge


class LiveMonitor(can.Listener):
    """A bus watched live: decoded and judged by ``report``'s code, its state and series for the page.

    Thread-safe: the bus's thread calls :meth:`on_message_received`; any thread reads
    :meth:`state`, :meth:`series_since` and :meth:`series_window` (snapshots the worker
    published, never its working state).
    """

    def __init__(
        self,
        contract: Contract,
        *,
        layout: BusMapping | None = None,
        scenario: Scenario | None = None,
        late_share: float = 0.01,
        refresh_s: float = 0.1,
        fail_on: Sequence[str] = (),
        name: str | None = None,
        judge_share: float = JUDGE_SHARE,
    ) -> None:
        if not refresh_s > 0 or not 0 < judge_share <= 1:
            raise ValueError(f"expected refresh_s > 0 and judge_share in (0, 1], got {refresh_s}, {judge_share}")
        self.contract = contract
        self.layout = layout
        self.scenario = scenario
        self.late_share = late_share
        self.refresh_s = refresh_s
        self.fail_on = tuple(fail_on)
        self.name = name
        self.judge_share = judge_share
        self._queue: deque[can.Message] = deque()
        self._decoder = LogDecoder(contract, cycle_s=scenario.control_period_s if scenario is not None else None)
        self._translator = None
        if layout is not None:
            from hil.logs.translate import LayoutTranslator

            self._translator = LayoutTranslator(layout, contract)
        self._received = 0  # frames taken off the queue (the bus's, before any translation)
        self._judged_frames = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._final: Judgement | None = None
        self._first_failed: dict[str, float] = {}
        self._started_wall = time.monotonic()
        self._judge_cost_s = 0.0
        self._judges = 0
        self._error: str | None = None
        band = scenario.metrics.settling_band_fraction if scenario is not None else None
        from hil.results.metrics import DEFAULT_SETTLING_BAND_FRACTION

        self.band_fraction = band if band is not None else DEFAULT_SETTLING_BAND_FRACTION
        self._names = _value_names(contract)
        # Published by the worker, read by any thread (replaced whole, never changed in place).
        self._series = np.zeros((0, len(SERIES_COLUMNS)))
        self._complete_rows = 0
        self._generation = 0  # bumped when a re-judge changes rows already published (a new time base)
        self._state: dict[str, Any] = self._empty_state()

    # -- the bus's side ---------------------------------------------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        self._queue.append(msg)  # deque.append is atomic: no lock, no wait

    # -- life ----------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the worker (drains, decodes, judges every ``refresh_s``)."""
        if self._thread is not None:
            raise RuntimeError("LiveMonitor.start: already started")
        self._started_wall = time.monotonic()
        self._thread = threading.Thread(target=self._work, name="etcs-live-monitor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the worker: every frame received so far is decoded and judged once more (the final checks)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        if self._final is None:  # never started, or the worker ended on an error
            self._drain()
            self._final = self._judge(final=True)

    @property
    def frames(self) -> int:
        """Frames taken off the bus's queue so far."""
        return self._received

    def final_report(self) -> dict[str, Any]:
        """After :meth:`stop`: the report dict ``etcs-hil report`` makes of the same frames (without ``files``)."""
        return self.final_judgement().report

    def final_judgement(self) -> Judgement:
        """After :meth:`stop`: the trace, report and verdict of the whole run."""
        if self._final is None:
            raise RuntimeError("LiveMonitor.final_report: call stop() first")
        return self._final

    def _work(self) -> None:
        next_judge = 0.0
        try:
            while not self._stop.wait(self.refresh_s):
                self._drain()
                now = time.monotonic()
                if now >= next_judge and self._decoder.frames != self._judged_frames:
                    start = time.perf_counter()
                    self._judge(final=False)
                    cost = time.perf_counter() - start
                    # Re-judging the whole run takes at most judge_share of the time (see the module).
                    next_judge = now + max(self.refresh_s, cost / self.judge_share)
            self._drain()
            self._final = self._judge(final=True)
        except Exception as exc:  # a bug must not pass silently: the page and stop() say it
            self._error = f"{type(exc).__name__}: {exc}"[:300]
            with self._lock:
                self._state = {**self._state, "monitor_error": self._error}

    def _drain(self) -> None:
        """Everything queued so far into the decoder (a layout's frames translated first), in chunks."""
        queue = self._queue
        while queue:
            batch = []
            pop = queue.popleft
            for _ in range(min(len(queue), FEED_CHUNK)):
                batch.append(pop())
            self._received += len(batch)
            if self._translator is not None:
                batch = [frame for msg in batch for frame in self._translator.translate(msg)]
            self._decoder.feed_messages(batch)

    # -- judging ---------------------------------------------------------------------------------

    def _judge(self, *, final: bool) -> Judgement:
        start = time.perf_counter()
        decoded = self._decoder.snapshot()
        counts = None
        if self._translator is not None:
            counts = LogCounts(self._received, self._translator.receive(),
                               {"outside_layout": self._translator.unknown_frames})  # fmt: skip
        judged = judge_decoded(
            decoded, self.contract, scenario=self.scenario, layout=self.layout, fail_on=self.fail_on,
            late_share=self.late_share, name=self.name, counts=counts,
        )  # fmt: skip
        self._judged_frames = self._decoder.frames
        series = _series_of(judged, self.band_fraction)
        self._note_failures(judged)
        state = self._state_of(judged, decoded, series, final=final)
        self._judges += 1
        self._judge_cost_s = time.perf_counter() - start
        state["monitor"]["judge_cost_s"] = round(self._judge_cost_s, 6)
        # The last row may still get its answer (the command after the status): shown once the next status came.
        complete = len(series) if final else max(len(series) - 1, 0)
        old, shown = self._series, self._complete_rows
        kept = min(shown, complete)
        changed = shown > complete or not np.array_equal(old[:kept, 0], series[:kept, 0])
        with self._lock:
            self._series, self._complete_rows, self._state = series, complete, state
            if changed:
                self._generation += 1
        return judged

    def _note_failures(self, judged: Judgement) -> None:
        """When each check first failed: its own time where it has one, else the data's end when it was seen."""
        verdict, report = judged.verdict, judged.report
        if not report["rows"]:
            return  # no status yet: nothing is judged, nothing failed
        seen_at = report["data_end_s"] if report["data_end_s"] is not None else 0.0
        period = report["control_period_s"]
        first_episode: dict[str, float] = {}
        for episode in (*verdict.violations, *verdict.timeouts):
            kind = "command_timeouts" if episode.kind == "command_timeout" else episode.kind
            first_episode[kind] = min(first_episode.get(kind, math.inf), episode.start_s)
        for check in verdict.checks:
            if check.passed or check.name in self._first_failed or pending(check, seen_at, period, final=False):
                continue
            when = check.time_s if check.time_s is not None else first_episode.get(check.name, seen_at)
            self._first_failed[check.name] = float(when)

    # -- the published state ------------------------------------------------------------------

    def _empty_state(self) -> dict[str, Any]:
        return {
            "t_s": None, "rows": 0, "frames": 0, "running": True, "verdict": "pending", "checks": [], "reasons": [],
            "plant": {}, "reference": {}, "command": {}, "z1": {}, "ecu": {}, "receive": {},
            "frames_per_message": {}, "rejections": {}, "rejections_by_reason": {}, "cycle_times": {},
            "faults": {"active": [], "mask": 0}, "monitor": self._monitor_info(final=False),
        }  # fmt: skip

    def _monitor_info(self, *, final: bool) -> dict[str, Any]:
        return {
            "refresh_s": self.refresh_s, "judges": self._judges, "judge_cost_s": round(self._judge_cost_s, 6),
            "layout": str(self.layout.path) if self.layout is not None else None,
            "scenario": self.scenario.name if self.scenario is not None else None, "final": final,
            "queued": len(self._queue),
        }  # fmt: skip

    def _state_of(self, judged: Judgement, decoded: Any, series: np.ndarray, *, final: bool) -> dict[str, Any]:
        report, verdict = judged.report, judged.verdict
        # The last row may still wait for its answer: the panels read the one before it while the run goes on.
        row = len(series) - 1 if final or len(series) < 2 else len(series) - 2
        last = dict(zip(SERIES_COLUMNS, series[row].tolist(), strict=True)) if len(series) else {}
        receive = report["receive"]
        by_reason: dict[str, int] = {}
        for key, n in receive.get("rejected", {}).items():
            reason = key.rpartition(":")[2]
            by_reason[reason] = by_reason.get(reason, 0) + n
        shown = ("cycle_ms", "mean_period_ms", "jitter_p99_ms", "jitter_max_ms", "kept", "note", "frames")
        cycles = {name: {k: entry.get(k) for k in shown} for name, entry in report["cycle_times"].items()}
        checks = []
        data_end, period = report["data_end_s"], report["control_period_s"]
        for check in verdict.checks:
            waiting = pending(check, data_end, period, final=final)
            checks.append({
                "name": check.name, "passed": check.passed, "gating": check.gating, "message": check.message,
                "pending": waiting, "first_failed_s": None if waiting else self._first_failed.get(check.name),
            })  # fmt: skip
        passed = all(c["passed"] or c["pending"] for c in checks if c["gating"])
        answers = report["ecu_answers"]
        return _json_ready({
            "t_s": last.get("t"),
            "rows": report["rows"],
            "frames": report["frames"],
            "running": not final,
            "verdict": ("pass" if passed else "fail") if report["rows"] else "pending",
            "reasons": [c["message"] for c in sorted(checks, key=lambda c: not c["gating"])
                        if not c["passed"] and not c["pending"]],
            "checks": checks,
            "violations": report["violations"][:20],
            "episode_counts": report["episode_counts"],
            "plant": {"angle_rad": last.get("theta"), "rate_rad_s": last.get("omega"),
                      "applied_v": last.get("u_applied")},
            "reference": {
                "target_rad": last.get("theta_ref"),
                "bounds_rad": [last.get("bound_low"), last.get("bound_high")],
                "envelope_rad": [last.get("envelope_low"), last.get("envelope_high")],
                "band_rad": [last.get("band_low"), last.get("band_high")],
                "band_fraction": self.band_fraction,
                "source": report["reference_source"],
            },
            "command": {"request_v": last.get("u_request"), "enable": _last_value(decoded, COMMAND, COMMAND_ENABLE)},
            "z1": {"z1_rad": last.get("z1"), "barrier_rad": [last.get("barrier_low"), last.get("barrier_high")]},
            "ecu": {
                "latency_ms": last.get("latency_ms"),
                **{key.removesuffix("_s") + "_ms": value * 1e3 for key, value in answers.items()
                   if key.startswith("latency_") and isinstance(value, float)},
                "answers": answers,
                "law": report["controller"],
                "fail_safe": self._fail_safe(decoded),
            },
            "receive": receive,
            "frames_per_message": {name: entry.get("frames", 0) for name, entry in report["cycle_times"].items()},
            "rejections": receive.get("rejected", {}),
            "rejections_by_reason": by_reason,
            "lost_frames": receive.get("lost_frames", 0),
            "foreign": report["foreign"],
            "cycle_times": cycles,
            "faults": self._faults(decoded),
            "metrics": report["metrics"],
            "time_base": report["time_base"],
            "channel": report["channel"],
            "monitor": self._monitor_info(final=final),
        })

    def _fail_safe(self, decoded: Any) -> dict[str, Any]:
        code = _last_value(decoded, CONTROLLER_DIAG, DIAG_FAIL_SAFE)
        if code is None:
            return {"code": None, "name": "no ETC_ControllerDiag", "safe": None}
        return {"code": int(code), "name": self._names["fail_safe"].get(int(code), f"code {int(code)}"),
                "safe": int(code) != 0}  # fmt: skip

    def _faults(self, decoded: Any) -> dict[str, Any]:
        mask = _last_value(decoded, FAULT_STATUS, FAULT_STATUS_ACTIVE)
        if mask is None:
            return {"active": [], "mask": None, "count": None, "note": "no ETC_FaultStatus on the bus"}
        bits = int(mask)
        kinds = self._names["fault_kind"]
        active = [kinds.get(bit + 1, f"kind {bit + 1}") for bit in range(32) if bits >> bit & 1]
        last_command = _last_value(decoded, FAULT_STATUS, FAULT_STATUS_LAST_COMMAND)
        return {
            "active": active, "mask": bits, "count": _int(_last_value(decoded, FAULT_STATUS, FAULT_STATUS_COUNT)),
            "rig_control": _int(_last_value(decoded, FAULT_STATUS, FAULT_STATUS_RIG_CONTROL)),
            "last_rig_command": self._names["last_command"].get(int(last_command), None)
            if last_command is not None else None,
        }  # fmt: skip

    # -- reading (any thread) --------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """The latest plant, reference, command and check values, JSON-ready (see the module's docstring)."""
        with self._lock:
            state = self._state
        return {**state, "monitor": {**state["monitor"], "queued": len(self._queue), "received": self._received}}

    def series_since(self, cursor: int, max_points: int = DEFAULT_MAX_POINTS) -> tuple[dict[str, Any], int]:
        """The rows after ``cursor`` (0: the whole run), decimated to ``max_points``; and the next cursor.

        The cursor is opaque (the rows seen and the series' generation). When a re-judge changed
        rows already given (the time base found anew as the run went on), the answer starts again
        at the first row and has ``"reset": true``: the rows given before are to be dropped.
        """
        with self._lock:
            series, complete, generation = self._series, self._complete_rows, self._generation
        seen, of = cursor % _GENERATION, cursor // _GENERATION
        reset = cursor != 0 and (of != generation or seen > complete or cursor < 0)
        start = 0 if reset else seen
        block = series[start:complete]
        out = _columns(decimate(block, max_points), rows=len(block), first_row=start, reset=reset)
        return out, generation * _GENERATION + complete

    def series_window(self, start_s: float, end_s: float, max_points: int = DEFAULT_MAX_POINTS) -> dict[str, Any]:
        """The rows with ``start_s <= t <= end_s``, decimated to ``max_points`` (scroll-back and zoom)."""
        with self._lock:
            series, complete = self._series, self._complete_rows
        t = series[:complete, 0]
        first = int(np.searchsorted(t, start_s, side="left"))
        last = int(np.searchsorted(t, end_s, side="right"))
        block = series[first:last]
        out = _columns(decimate(block, max_points), rows=len(block), first_row=first, reset=False)
        out["start_s"], out["end_s"] = start_s, end_s if math.isfinite(end_s) else None
        out["run_end_s"] = float(t[-1]) if len(t) else None
        return out


# -- helpers ------------------------------------------------------------------------------------


def _series_of(judged: Judgement, band_fraction: float) -> np.ndarray:
    """The display columns (:data:`SERIES_COLUMNS`) of a judged run, one row per trace row."""
    trace = judged.trace
    n = len(trace)
    out = np.full((n, len(SERIES_COLUMNS)), np.nan)
    col = {c: i for i, c in enumerate(SERIES_COLUMNS)}
    for name in ("t", "theta", "theta_ref", "bound_low", "bound_high", "envelope_low", "envelope_high", "z1",
                 "u_request", "u_applied", "faults_active", "ecu_fail_safe", "omega"):  # fmt: skip
        out[:, col[name]] = trace[name]
    ref = trace["theta_ref"]
    half = band_fraction * np.abs(ref)
    out[:, col["band_low"]], out[:, col["band_high"]] = ref - half, ref + half
    out[:, col["barrier_low"]] = -(trace["envelope_low"] - trace["bound_low"])
    out[:, col["barrier_high"]] = trace["bound_high"] - trace["envelope_high"]
    latency = judged.answers["latency_s"]
    rows = min(n, len(latency))
    out[:rows, col["latency_ms"]] = latency[:rows] * 1e3
    return out


def decimate(block: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` rows of ``block`` (rows x columns, time first): min and max of each column per bucket.

    Buckets of equal size; each gives two rows, at its first and its last time, holding each
    column's minimum and maximum in the order they came in the bucket (NaN where a column has
    no value there). Fewer rows than ``max_points``: ``block`` itself.
    """
    n = len(block)
    if n <= max_points:
        return block
    buckets = max(max_points // 2, 1)
    size = -(-n // buckets)
    buckets = -(-n // size)
    padded = np.concatenate([block, np.repeat(block[-1:], buckets * size - n, axis=0)])  # edge rows: same extremes
    shaped = padded.reshape(buckets, size, block.shape[1])
    values = shaped[:, :, 1:]
    missing = np.isnan(values)
    low_at = np.argmin(np.where(missing, np.inf, values), axis=1)
    high_at = np.argmax(np.where(missing, -np.inf, values), axis=1)
    take = np.take_along_axis
    low = take(values, low_at[:, None, :], axis=1)[:, 0, :]
    high = take(values, high_at[:, None, :], axis=1)[:, 0, :]
    first = np.where(low_at <= high_at, low, high)
    second = np.where(low_at <= high_at, high, low)
    out = np.empty((2 * buckets, block.shape[1]))
    out[0::2, 0] = shaped[:, 0, 0]
    ends = np.minimum(np.arange(1, buckets + 1) * size, n) - 1
    out[1::2, 0] = block[ends, 0]
    out[0::2, 1:] = first
    out[1::2, 1:] = second
    return out


def _columns(block: np.ndarray, *, rows: int, first_row: int, reset: bool) -> dict[str, Any]:
    """Rows as JSON-ready columns (NaN as None), and what they stand for."""
    columns = {name: _finite_list(block[:, i]) for i, name in enumerate(SERIES_COLUMNS)}
    return {"columns": columns, "points": len(block), "rows": rows, "first_row": first_row,
            "decimated": len(block) < rows, "reset": reset}  # fmt: skip


def _finite_list(values: np.ndarray) -> list[float | None]:
    listed: list[float | None] = values.tolist()
    if not np.isfinite(values).all():
        listed = [v if v is not None and math.isfinite(v) else None for v in listed]
    return listed


def _last_value(decoded: Any, message: str, signal: str) -> float | None:
    frames = decoded.messages[message]
    if not len(frames):
        return None
    value = float(frames.signals[signal][-1])
    return value if math.isfinite(value) else None


def _int(value: float | None) -> int | None:
    return int(value) if value is not None else None


def _value_names(contract: Contract) -> dict[str, dict[int, str]]:
    """The DBC's value tables the panels name codes by: fail-safe reasons, fault kinds, rig command answers."""

    def table(message: str, signal: str) -> dict[int, str]:
        choices: Mapping[Any, Any] = contract.message(message).get_signal_by_name(signal).choices or {}
        return {int(code): str(name) for code, name in choices.items()}

    return {
        "fail_safe": table(CONTROLLER_DIAG, DIAG_FAIL_SAFE),
        "fault_kind": table(RIG_FAULT_COMMAND, RIG_KIND),
        "last_command": table(FAULT_STATUS, FAULT_STATUS_LAST_COMMAND),
    }


def _json_ready(value: Any) -> Any:
    """``value`` with numpy scalars as Python numbers and non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value
