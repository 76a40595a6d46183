"""``etcs-hil report LOG``: a recorded bus judged as ``run`` judges its own, from any CAN log.

The log is decoded through the contract (:func:`hil.logs.decode.decode_log`: every frame
checked as a receiver checks it, frames outside the contract counted by kind), the trace
rebuilt one row per ETC_Status (:func:`hil.logs.trace.trace_of`), and the same files as
``run`` written: ``trace.csv``, ``report.json``, ``plot.png``. With ``--scenario`` the
metrics use the scenario's windows and settling band; without, one window over the whole
log and a 2 % band, the control period from the log (see ``time_base``).

Besides the metrics, ``report.json`` holds ``verdict``, ``reasons``, ``violations`` and
``timeouts`` (:mod:`hil.results.verdict`), ``receive``, ``foreign``, ``cycle_times``, ``provenance``,
``time_base`` and ``channel``. The ``cycle_times`` check: a cyclic message keeps its
``GenMsgCycleTime`` T when its mean period is within 10 % of T and the 99th percentile of
its intervals' deviation from T is at most T / 2 (for a ``CyclicAndOnChange`` message only
lateness counts, an early frame being a change); ``OnEvent`` messages are not checked, nor
is any message of a lock-step capture (its timestamps are wall time of a loop that waits
for each answer, not the period).

Exit code: 0 when every gating check held, 1 when not (all files still written), 2 for
bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import (
    add_late_share_argument,
    add_log_input_arguments,
    add_mapping_argument,
    add_verdict_arguments,
    log_out_dir,
    log_stem,
    prepare_out_dir,
    prepare_out_file,
    received_signal,
    stop_on_signals,
)

if TYPE_CHECKING:
    from dbc.contract import Contract
    from emulator.scenario import Scenario
    from emulator.trace import Trace
    from hil.logs.decode import DecodedLog
    from hil.results.verdict import Check

#: The longest stretch without a status that still counts as covered [s]: five times the
#: emulator's 20 ms command timeout, so a few lost frames or a loaded recorder pass.
MAX_COVERAGE_HOLE_S = 0.1
#: Checks --fail-on may name for a log (a log has no real-time clock of ours to judge).
REPORT_CHECKS = ("command_timeouts", "rejected_frames", "cycle_times", "coverage")
#: The cycle-time check's tolerances, as shares of the message's GenMsgCycleTime.
CYCLE_MEAN_SHARE = 0.10
CYCLE_JITTER_SHARE = 0.5
OUTPUT_FILES = ("trace.csv", "report.json", "plot.png")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    help_text = "judge a recorded CAN log (candump -L, .asc, .blf, .trc, .csv, .gz): metrics, verdict, exit code"
    p: argparse.ArgumentParser = subparsers.add_parser("report", help=help_text, description=help_text)
    p.add_argument("log", type=Path, help="the CAN log, e.g. out/case1-run-ablf/bus.log or a candump -L capture")
    p.add_argument("--dbc", type=Path, default=None, help="another copy of the contract (default: the packaged one)")
    add_mapping_argument(p)
    p.add_argument(
        "--scenario", type=Path, default=None,
        help="the scenario the log ran: its windows, settling band and period (default: one window over the log)",
    )  # fmt: skip
    add_log_input_arguments(p, channel_help="the channel to decode (default: the one carrying the contract)")
    p.add_argument(
        "--time-base", choices=("auto", "log", "cycle"), default="auto",
        help="plant time from the log's timestamps, or from the status count x the period (default: auto, "
        "which takes 'cycle' for a lock-step capture)",
    )  # fmt: skip
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default: out/<log's folder>-<log name>-report)"
    )
    p.add_argument("--junit", type=Path, default=None, metavar="FILE", help="also write the checks as JUnit XML")
    add_verdict_arguments(p, REPORT_CHECKS, clock=False)
    add_late_share_argument(p)
    p.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    p.add_argument("--quiet", action="store_true", help="print only the output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from dbc.contract import COMMAND, STATUS, load_contract
    from dbc.layout import layout_summary, load_layout
    from emulator.answers import EcuAnswers
    from emulator.scenario import load_scenario
    from etcs_common.errors import ConfigError
    from hil.logs.decode import decode_log
    from hil.logs.trace import log_trace
    from hil.logs.translate import translate_log
    from hil.results.conformance import (
        answers_from_log,
        answers_summary,
        conformance_checks,
        ecu_checks,
        undriven_rows,
    )
    from hil.results.expectations import expectation_checks
    from hil.results.metrics import DEFAULT_SETTLING_BAND_FRACTION, compute_metrics, metrics_of, whole_window
    from hil.results.outputs import provenance, write_outputs
    from hil.results.tables import metrics_table
    from hil.results.verdict import Check, judge, write_junit

    path: Path = args.log
    contract = load_contract(args.dbc)
    layout = load_layout(args.mapping, "monitor")
    if "coverage" in args.fail_on and args.scenario is None:
        raise ConfigError(["--fail-on coverage: expected --scenario FILE too (the log is judged against its duration)"])
    scenario = load_scenario(args.scenario) if args.scenario is not None else None
    out_dir = prepare_out_dir(args.out or log_out_dir(path, "report"), files=OUTPUT_FILES)
    if args.junit is not None:
        prepare_out_file(args.junit, flag="--junit")
    stop = stop_on_signals()
    with tempfile.TemporaryDirectory(prefix="etcs-report-") as tmp:
        translated = None
        if layout is not None:  # the layout's frames, read as the contract's (hil.logs.translate)
            translated = translate_log(path, layout, contract, Path(tmp) / "contract.log", skip_bad=args.skip_bad,
                                       stop=stop.is_set)  # fmt: skip
        decoded = decode_log(
            translated.path if translated is not None else path, contract, channel=args.channel,
            time_base=args.time_base, skip_bad=args.skip_bad,
            cycle_s=scenario.control_period_s if scenario is not None else None, stop=stop.is_set,
        )  # fmt: skip
    if stop.is_set():  # a verdict on the part read would judge a log nobody recorded: nothing is written
        print(f"etcs-hil report: stopped by {received_signal() or 'a signal'} while reading the log; nothing written",
              file=sys.stderr)  # fmt: skip
        return 0  # run_cli turns it into 130/143
    receive, foreign = decoded.receive, decoded.foreign
    frames, malformed, unreadable = decoded.frames, decoded.malformed_lines, decoded.unreadable
    if translated is not None:
        receive, foreign = translated.receive, {"outside_layout": translated.unknown_frames}
        frames, malformed, unreadable = translated.frames, translated.malformed_lines, translated.unreadable
    logged = log_trace(decoded)
    trace, reference_source = with_scenario_reference(logged.trace, scenario)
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
        checks += ecu_checks(scenario, trace, answers, receive, clock=clock, roles_known=False,
                             late_share=args.max_late_share)
    else:
        checks += [c for c in conformance_checks(answers, receive, clock=clock, late_share=args.max_late_share)
                   if c.name != "ecu_role"]
    if scenario is not None and statuses:
        checks.append(coverage_check(trace["t"], period, scenario.duration_s))
    verdict = judge(trace, period, extra=checks, fail_on=args.fail_on, undriven=undriven_rows(answers, trace))
    t = trace["t"]
    report: dict[str, Any] = {
        **verdict.as_dict(),
        "scenario": scenario.name if scenario is not None else log_stem(path),
        "mode": "report",
        "controller": _law(decoded),
        "completed": unreadable is None,
        "data_end_s": float(t[-1]) if len(t) else None,
        "rows": len(trace),
        "plant_profile": scenario.plant.profile if scenario is not None else "recorded",
        "control_period_s": period,
        "metrics": metrics,
        "time_base": decoded.time_base,
        "channel": decoded.channel,
        "frames": frames,
        "layout": layout_summary(layout),
        "receive": receive,
        "foreign": foreign,
        "channels": decoded.channels,
        "unreadable": unreadable,
        "malformed_lines": malformed,
        "cycle_times": cycles,
        "reference_source": reference_source,
        "ecu_answers": answers_summary(answers),
        "provenance": provenance(path),
    }
    files = write_outputs(out_dir, trace, report, plot_png=not args.no_plot)
    if args.junit is not None:
        write_junit(str(args.junit), verdict, suite=f"report.{log_stem(path)}")
    if args.quiet:
        print(out_dir)
    else:
        print(metrics_table(report))
        outside = sum(foreign.values())
        print(f"frames: {frames} read, {sum(receive['accepted'].values())} accepted, "
              f"{sum(receive['rejected'].values())} rejected, {outside} outside the layout "
              f"(channel {decoded.channel}, time base {decoded.time_base})")  # fmt: skip
        print(f"bounds from {_said(reference_source['bounds'])}, target from {_said(reference_source['target'])}")
        print("wrote " + ", ".join([*files.values(), *([str(args.junit)] if args.junit else [])]))
    return 0 if verdict.passed else 1


#: The trace columns each reference message fills: ETC_Limits' bounds and envelope, ETC_Target's target.
_REFERENCE_COLUMNS = {
    "bounds": ("bound_low", "bound_high", "envelope_low", "envelope_high"),
    "target": ("theta_ref", "theta_ref_dot"),
}


def with_scenario_reference(trace: Trace, scenario: Scenario | None) -> tuple[Trace, dict[str, Any]]:
    """The trace with the scenario's bounds and target on the rows the log gave none, and where each came from.

    A log's own ETC_Limits and ETC_Target win; a row before the first of them (a capture that
    joined late, a layout that carries no limits) takes the scenario's at its plant time, and
    without a scenario stays unknown (NaN), which the verdict does not take for a bound held.
    Per part (``bounds``, ``target``): ``source`` ("log", "scenario", "log+scenario" or
    "none") and the rows from each and still unknown.
    """
    import numpy as np

    from emulator.trace import COLUMNS, Trace

    data = trace.data.copy(order="F")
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


def _said(part: dict[str, Any]) -> str:
    """One part of ``reference_source`` in words, for the console."""
    words = {"log": "the log", "scenario": "the scenario",
             "log+scenario": f"the log (the scenario on {part['scenario_rows']} rows without)",
             "none": "nowhere (not in the log: --scenario FILE gives the scenario's)"}  # fmt: skip
    unknown = f" ({part['unknown_rows']} rows unknown)" if part["unknown_rows"] and part["source"] != "none" else ""
    return words[part["source"]] + unknown


def coverage_check(t: Any, period_s: float, duration_s: float) -> Check:
    """Whether the log spans the scenario it is judged against: a part of a run proves nothing of the rest.

    A recorder that joined late, or a capture cut short, would otherwise pass on the part it
    saw. The span is from the first status to the last, plus one period; half a period of slack.
    Listed in the reasons when it fails, gating with ``--fail-on coverage`` (a run made with
    ``--duration`` shorter than its scenario's is judged against the scenario all the same).
    A hole counts too: statuses more than :data:`MAX_COVERAGE_HOLE_S` apart leave the time
    between them unjudged (a log with a jump of 10⁶ s in its stamps spans any scenario).
    """
    import numpy as np

    from hil.results.verdict import Check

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


def _law(decoded: DecodedLog) -> str:
    """The law the ECU reports in ETC_ControllerDiag (the most frequent), else "ecu"."""
    import numpy as np

    from controller.params import LAWS
    from dbc.contract import CONTROLLER_DIAG
    from dbc.messages import DIAG_LAW

    codes = decoded.messages[CONTROLLER_DIAG].signals.get(DIAG_LAW)
    if codes is None or not len(codes):
        return "ecu"
    values, counts = np.unique(codes.astype(int), return_counts=True)
    code = int(values[np.argmax(counts)])
    return LAWS[code - 1] if 1 <= code <= len(LAWS) else "ecu"


def lockstep_capture(decoded: DecodedLog) -> bool:
    """Whether the statuses' log intervals are far from the period: a lock-step loop stamped on wall time."""
    from dbc.contract import COUNTER_SIGNAL, STATUS
    from hil.logs.decode import off_the_cycle

    status = decoded.messages[STATUS]
    return off_the_cycle(status.timestamp, status.signals[COUNTER_SIGNAL], decoded.cycle_s)


def cycle_times(decoded: DecodedLog, contract: Contract) -> dict[str, Any]:
    """Per contract message: mean period and jitter (p99, max) of its accepted frames against GenMsgCycleTime."""
    import numpy as np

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
                "jitter_p99_ms": float(np.percentile(deviation, 99)) * 1e3,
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
    from hil.results.verdict import Check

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
