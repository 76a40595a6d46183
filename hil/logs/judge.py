"""A decoded log judged: the trace, the report dict and the verdict ``etcs-hil report`` writes.

:func:`judge_decoded` is ``report``'s judging, taken out of the command so that the live
monitor (:mod:`hil.live.monitor`) judges a bus with the same code, and its figures are the
offline ones. From a :class:`~hil.logs.decode.DecodedLog`: the trace one row per ETC_Status
(:func:`hil.logs.trace.log_trace`), the scenario's reference on the rows the log gave none
(:func:`with_scenario_reference`), the metrics, the cycle times (:func:`cycle_times`), the
ECU's answers, the scenario's expectations and coverage, and the verdict
(:func:`hil.results.verdict.judge`).

The ``cycle_times`` check: a cyclic message keeps its ``GenMsgCycleTime`` T when its mean
period is within 10 % of T and the 99th percentile of its intervals' deviation from T is at
most T / 2 (for a ``CyclicAndOnChange`` message only lateness counts, an early frame being a
change); ``OnEvent`` messages are not checked, nor is any message of a lock-step capture
(its timestamps are wall time of a loop that waits for each answer, not the period).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from dbc.contract import COMMAND, CONTROLLER_DIAG, COUNTER_SIGNAL, STATUS, Contract
from emulator.trace import COLUMNS, Trace
from etcs_common.quantiles import percentile
from hil.results.verdict import Check, Verdict

if TYPE_CHECKING:
    from collections.abc import Sequence

    from dbc.mapping import BusMapping
    from emulator.answers import EcuAnswers
    from emulator.scenario import Scenario
    from hil.logs.decode import DecodedLog

#: The longest stretch without a status that still counts as covered [s]: five times the
#: emulator's 20 ms command timeout, so a few lost frames or a loaded recorder pass.
MAX_COVERAGE_HOLE_S = 0.1
#: The cycle-time check's tolerances, as shares of the message's GenMsgCycleTime.
CYCLE_MEAN_SHARE = 0.10
CYCLE_JITTER_SHARE = 0.5


@dataclass(frozen=True)
class LogCounts:
    """What was read, where it is not the decoded log's own: a mapped layout's frames, counted by its receiver."""

    frames: int
    receive: dict[str, Any]
    foreign: dict[str, int]
    malformed_lines: int = 0
    unreadable: str | None = None


class Judgement(NamedTuple):
    trace: Trace
    report: dict[str, Any]
    verdict: Verdict
    answers: EcuAnswers  # the ECU's answer per period (its latency among them)


def judge_decoded(
    decoded: DecodedLog,
    contract: Contract,
    *,
    scenario: Scenario | None,
    layout: BusMapping | None = None,
    fail_on: Sequence[str] = (),
    late_share: float = 0.01,
    name: str | None = None,
    source: Path | None = None,
    counts: LogCounts | None = None,
) -> Judgement:
    """The trace, report dict (report.json's keys but ``files``) and verdict of a decoded log.

    ``name``: the report's ``scenario`` without a scenario (default: the source's stem, else
    ``bus``); ``source``: the log file, for ``provenance`` (left out without it);
    ``counts``: a mapped layout's counts (:func:`hil.logs.translate.translate_log`), which
    replace the decoded log's ``frames``, ``receive`` and ``foreign``.
    """
    from dbc.layout import layout_summary
    from emulator.answers import EcuAnswers
    from etcs_common.cli import log_stem
    from hil.logs.trace import log_trace
    from hil.results.conformance import answers_from_log, answers_summary, conformance_checks, ecu_checks, undriven_rows
    from hil.results.expectations import expectation_checks
    from hil.results.metrics import DEFAULT_SETTLING_BAND_FRACTION, compute_metrics, metrics_of, whole_window
    from hil.results.outputs import provenance
    from hil.results.verdict import judge

    if counts is None:
        counts = LogCounts(decoded.frames, decoded.receive, decoded.foreign, decoded.malformed_lines,
                           decoded.unreadable)  # fmt: skip
    receive = counts.receive
    trace, reference_source = with_scenario_reference(log_trace(decoded).trace, scenario)
    period = decoded.cycle_s if decoded.cycle_s > 0 else 1e-3
    if scenario is not None:
        metrics = compute_metrics(trace, scenario)
    else:
        metrics = metrics_of(
            trace, period_s=period, windows=whole_window(trace), settling_band_fraction=DEFAULT_SETTLING_BAND_FRACTION
        )
    cycles = cycle_times(decoded, contract)
    statuses = len(decoded.messages[STATUS])
    checks = [
        Check("statuses", statuses > 0, f"{statuses} ETC_Status frames accepted" if statuses else
              "no ETC_Status accepted in the log: nothing to judge the bounds by", gating=True),
        cycle_check(cycles),
    ]  # fmt: skip
    # The last status of a log is the run's final state, which no ECU is waited for: not in the answer record.
    clock = "lockstep" if lockstep_capture(decoded) else "realtime"
    answers = answers_from_log(decoded.messages[STATUS], decoded.messages[COMMAND], realtime=clock == "realtime")
    answers = EcuAnswers(answers.data[:-1]) if len(answers) else answers
    if not len(decoded.messages[COMMAND]):  # a capture of the throttle's side only: nothing says what the ECU did
        checks.append(Check("ecu_answers", False, "no ETC_Command in the log: the ECU's answers are not judged"))
        if scenario is not None:
            checks += expectation_checks(scenario.expect, trace, answers, scenario)
    elif scenario is not None:
        checks += ecu_checks(scenario, trace, answers, receive, clock=clock, roles_known=False, late_share=late_share)
    else:
        checks += [c for c in conformance_checks(answers, receive, clock=clock, late_share=late_share)
                   if c.name != "ecu_role"]  # fmt: skip
    if scenario is not None and statuses:
        checks.append(coverage_check(trace["t"], period, scenario.duration_s))
    verdict = judge(trace, period, extra=checks, fail_on=fail_on, undriven=undriven_rows(answers, trace))
    t = trace["t"]
    if name is None:
        name = log_stem(source) if source is not None else "bus"
    report: dict[str, Any] = {
        **verdict.as_dict(),
        "scenario": scenario.name if scenario is not None else name,
        "mode": "report",
        "controller": law_of(decoded),
        "completed": counts.unreadable is None,
        "data_end_s": float(t[-1]) if len(t) else None,
        "rows": len(trace),
        "plant_profile": scenario.plant.profile if scenario is not None else "recorded",
        "control_period_s": period,
        "metrics": metrics,
        "time_base": decoded.time_base,
        "channel": decoded.channel,
        "frames": counts.frames,
        "layout": layout_summary(layout),
        "receive": receive,
        "foreign": counts.foreign,
        "channels": decoded.channels,
        "unreadable": counts.unreadable,
        "malformed_lines": counts.malformed_lines,
        "cycle_times": cycles,
        "reference_source": reference_source,
        "ecu_answers": answers_summary(answers),
    }
    if source is not None:
        report["provenance"] = provenance(source)
    return Judgement(trace, report, verdict, answers)


#: The trace columns each reference message fills: ETC_Limits' bounds and envelope, ETC_Target's target.
_REFERENCE_COLUMNS = {
    "bounds": ("bound_low", "bound_high", "envelope_low", "envelope_high"),
    "target": ("theta_ref", "theta_ref_dot"),
}


def with_scenario_reference(trace: Trace, scenario: Scenario | None) -> tuple[Trace, dict[str, Any]]:
    """The trace with the scenario's bounds and target on the rows the log gave none, and where each came from.

    The rows are filled in place when the trace's columns are contiguous (a log's trace is made
    so, for this), so a long log's trace is held once, not twice (55 MB on 2 M frames); any other
    trace is copied first.

    A log's own ETC_Limits and ETC_Target win; a row before the first of them (a capture that
    joined late, a layout that carries no limits) takes the scenario's at its plant time, and
    without a scenario stays unknown (NaN), which the verdict does not take for a bound held.
    Per part (``bounds``, ``target``): ``source`` ("log", "scenario", "log+scenario" or
    "none") and the rows from each and still unknown.
    """
    data = trace.data if trace.data.flags.f_contiguous and trace.data.flags.writeable else trace.data.copy(order="F")
    col = {c: i for i, c in enumerate(COLUMNS)}
    t = data[:, col["t"]]
    known = {part: np.isfinite(data[:, col[columns[0]]]) for part, columns in _REFERENCE_COLUMNS.items()}
    indices = {part: [col[c] for c in columns] for part, columns in _REFERENCE_COLUMNS.items()}
    fill = (~known["bounds"]) | (~known["target"]) if scenario is not None else np.zeros(len(t), dtype=bool)
    for row in np.flatnonzero(fill):
        ref = scenario.reference(float(t[row]))  # type: ignore[union-attr]
        values = {"bounds": (ref.bound_low_rad, ref.bound_high_rad, ref.envelope_low_rad, ref.envelope_high_rad),
                  "target": (ref.angle_rad, ref.rate_rad_s)}  # fmt: skip
        for part, where in indices.items():
            if not known[part][row]:
                data[row, where] = values[part]
    data[:, col["z1"]] = data[:, col["theta"]] - data[:, col["theta_ref"]]
    source: dict[str, Any] = {}
    for part in _REFERENCE_COLUMNS:
        from_log = int(known[part].sum())
        from_scenario = int((fill & ~known[part]).sum())
        named = [name for name, rows in (("log", from_log), ("scenario", from_scenario)) if rows]
        source[part] = {"source": "+".join(named) or "none", "log_rows": from_log, "scenario_rows": from_scenario,
                        "unknown_rows": len(t) - from_log - from_scenario}  # fmt: skip
    return Trace(data), source


def coverage_check(t: Any, period_s: float, duration_s: float) -> Check:
    """Whether the log spans the scenario it is judged against: a part of a run proves nothing of the rest.

    A recorder that joined late, or a capture cut short, would otherwise pass on the part it
    saw. The span is from the first status to the last, plus one period; half a period of slack.
    Listed in the reasons when it fails, gating with ``--fail-on coverage`` (a run made with
    ``--duration`` shorter than its scenario's is judged against the scenario all the same).
    A hole counts too: statuses more than :data:`MAX_COVERAGE_HOLE_S` apart leave the time
    between them unjudged (a log with a jump of 10⁶ s in its stamps spans any scenario).
    """
    covered_s = float(t[-1] - t[0]) + period_s if len(t) else 0.0
    hole_s = float(np.max(np.diff(t))) if len(t) > 1 else 0.0
    if covered_s < duration_s - 0.5 * period_s:
        message = (f"the log spans {covered_s:.3f} s of the scenario's {duration_s:g} s: a partial capture cannot "
                   "show that the bounds held over the whole run")  # fmt: skip
        return Check("coverage", False, message)
    if not hole_s <= MAX_COVERAGE_HOLE_S:
        at = float(t[int(np.argmax(np.diff(t)))])
        message = (f"the log has no status for {hole_s:.4g} s after t = {at:.3f} s (at most "
                   f"{MAX_COVERAGE_HOLE_S:g} s): the bounds are not judged there")  # fmt: skip
        return Check("coverage", False, message)
    return Check("coverage", True, f"the log spans the scenario's {duration_s:g} s")


def law_of(decoded: DecodedLog) -> str:
    """The law the ECU reports in ETC_ControllerDiag (the most frequent), else "ecu"."""
    from controller.params import LAWS
    from dbc.messages import DIAG_LAW

    codes = decoded.messages[CONTROLLER_DIAG].signals.get(DIAG_LAW)
    if codes is None or not len(codes):
        return "ecu"
    values, counts = np.unique(codes.astype(int), return_counts=True)
    code = int(values[np.argmax(counts)])
    return LAWS[code - 1] if 1 <= code <= len(LAWS) else "ecu"


def lockstep_capture(decoded: DecodedLog) -> bool:
    """Whether the statuses' log intervals are far from the period: a lock-step loop stamped on wall time."""
    from hil.logs.decode import off_the_cycle

    status = decoded.messages[STATUS]
    return off_the_cycle(status.timestamp, status.signals[COUNTER_SIGNAL], decoded.cycle_s)


def cycle_times(decoded: DecodedLog, contract: Contract) -> dict[str, Any]:
    """Per contract message: mean period and jitter (p99, max) of its accepted frames against GenMsgCycleTime."""
    lockstep = lockstep_capture(decoded)
    out: dict[str, Any] = {}
    for name, frames in decoded.messages.items():
        message = contract.message(name)
        cycle_s = (message.cycle_time or 0) / 1000.0
        send_type = str(message.send_type or "Cyclic")
        entry: dict[str, Any] = {"cycle_ms": cycle_s * 1e3, "send_type": send_type, "frames": len(frames)}
        note = None
        if cycle_s <= 0 or send_type == "OnEvent":
            note = "sent on event: no cycle time to keep"
        elif len(frames) < 2:
            note = "fewer than 2 frames"
        elif lockstep:
            note = "lock-step capture: the log's timestamps are the loop's wall time, not the period"
        if len(frames) >= 2:
            intervals = np.diff(frames.timestamp)
            deviation = intervals - cycle_s
            if send_type == "CyclicAndOnChange":
                deviation = np.maximum(deviation, 0.0)  # an early frame is a change, not jitter
            deviation = np.abs(deviation)
            entry.update({
                "mean_period_ms": float(np.mean(intervals)) * 1e3,
                "jitter_p99_ms": percentile(deviation, 99) * 1e3,
                "jitter_max_ms": float(np.max(deviation)) * 1e3,
            })  # fmt: skip
        entry["meaningful"] = note is None
        if note is not None:
            entry["note"] = note
        else:
            mean_ok = (
                send_type != "Cyclic" or abs(entry["mean_period_ms"] / 1e3 - cycle_s) <= CYCLE_MEAN_SHARE * cycle_s
            )
            entry["kept"] = bool(mean_ok and entry["jitter_p99_ms"] / 1e3 <= CYCLE_JITTER_SHARE * cycle_s)
        out[name] = entry
    return out


def cycle_check(cycles: dict[str, Any]) -> Check:
    checked = {name: entry for name, entry in cycles.items() if entry["meaningful"]}
    late = {name: entry for name, entry in checked.items() if not entry["kept"]}
    if not checked:
        notes = sorted({entry.get("note", "") for entry in cycles.values()})
        return Check("cycle_times", True, "cycle times not checked: " + "; ".join(notes)[:160])
    if not late:
        return Check("cycle_times", True, f"{len(checked)} messages kept their DBC cycle times")
    detail = ", ".join(
        f"{name} mean {e['mean_period_ms']:.3g} ms, p99 jitter {e['jitter_p99_ms']:.3g} ms against {e['cycle_ms']:g} ms"
        for name, e in list(late.items())[:3]
    )
    return Check("cycle_times", False, f"{len(late)} messages missed their DBC cycle times ({detail})")
