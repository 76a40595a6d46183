"""``etcs-hil report LOG``: a recorded bus judged as ``run`` judges its own, from any CAN log.

The log is decoded through the contract (:func:`hil.logs.decode.decode_log`: every frame
checked as a receiver checks it, frames outside the contract counted by kind), the trace
rebuilt one row per ETC_Status (:func:`hil.logs.trace.trace_of`), and the same files as
``run`` written: ``trace.csv``, ``report.json``, ``plot.png``. With ``--scenario`` the
metrics use the scenario's windows and settling band; without, one window over the whole
log and a 2 % band, the control period from the log (see ``time_base``).

Besides the metrics, ``report.json`` holds ``verdict``, ``reasons``, ``violations`` and
``timeouts`` (:mod:`hil.results.verdict`), ``receive``, ``foreign``, ``cycle_times``, ``provenance``,
``time_base`` and ``channel``. The judging is :func:`hil.logs.judge.judge_decoded` (the live
monitor's too, so its figures are these); the ``cycle_times`` check is described there.

Exit code: 0 when every gating check held, 1 when not (all files still written), 2 for
bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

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

#: Checks --fail-on may name for a log (a log has no real-time clock of ours to judge).
REPORT_CHECKS = ("command_timeouts", "rejected_frames", "cycle_times", "coverage")
OUTPUT_FILES = ("trace.csv", "report.json", "plot.png")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    help_text = "judge a recorded CAN log (candump -L, .asc, .blf, .trc, .csv, .gz): metrics, verdict, exit code"
    p: argparse.ArgumentParser = subparsers.add_parser("report", help=help_text, description=help_text)
    p.add_argument(
        "log",
        type=Path,
        help="the CAN log, e.g. out/case1-run-ablf/bus.log or a candump -L capture; "
        "or a run's trace.csv / trace.parquet (with --scenario)",
    )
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
    from dbc.contract import load_contract
    from dbc.layout import load_layout
    from emulator.scenario import load_scenario
    from emulator.trace import is_trace_file
    from etcs_common.errors import ConfigError
    from hil.logs.decode import decode_log
    from hil.logs.judge import LogCounts, judge_decoded
    from hil.logs.translate import translate_log
    from hil.results.outputs import write_outputs
    from hil.results.tables import metrics_table
    from hil.results.verdict import write_junit

    path: Path = args.log
    if is_trace_file(path):
        return _report_trace(args, path)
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
    counts = None
    if translated is not None:
        counts = LogCounts(translated.frames, translated.receive, {"outside_layout": translated.unknown_frames},
                           translated.malformed_lines, translated.unreadable)  # fmt: skip
    trace, report, verdict, _ = judge_decoded(
        decoded, contract, scenario=scenario, layout=layout, fail_on=args.fail_on, late_share=args.max_late_share,
        source=path, counts=counts,
    )  # fmt: skip
    # Judged: the decoded frames and the answer record are not held while the outputs are written
    # (on 2 M frames, some 90 MB the trace's writer and the figure no longer add to).
    channel, time_base = decoded.channel, decoded.time_base
    del decoded, _
    receive, foreign, frames = report["receive"], report["foreign"], report["frames"]
    reference_source = report["reference_source"]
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
              f"(channel {channel}, time base {time_base})")  # fmt: skip
        print(f"bounds from {_said(reference_source['bounds'])}, target from {_said(reference_source['target'])}")
        print("wrote " + ", ".join([*files.values(), *([str(args.junit)] if args.junit else [])]))
    return 0 if verdict.passed else 1


def _report_trace(args: argparse.Namespace, path: Path) -> int:
    """A run's trace.csv or trace.parquet judged against ``--scenario``: report.json, plot.png, the verdict.

    The trace carries no frames, so only what a trace holds is judged (the bounds, the
    metrics, the command timeouts, whether it reaches the scenario's end); its copy in the
    output folder keeps its format.
    """
    from emulator.scenario import load_scenario
    from emulator.trace import Trace
    from etcs_common.errors import ConfigError
    from hil.results.outputs import build_report, write_outputs
    from hil.results.tables import metrics_table
    from hil.results.verdict import write_junit

    if args.scenario is None:
        raise ConfigError([f"{path}: a trace is judged against its scenario: expected --scenario FILE too"])
    frame_checks = sorted(set(args.fail_on) - {"command_timeouts"})
    if frame_checks:
        raise ConfigError([f"--fail-on {','.join(frame_checks)}: a trace holds no frames to check (it does not apply)"])
    if args.mapping is not None or args.channel is not None:
        raise ConfigError([f"{path}: --mapping and --channel read a CAN log; a trace has neither"])
    scenario = load_scenario(args.scenario)
    trace = Trace.read(path)
    out_dir = prepare_out_dir(args.out or log_out_dir(path, "report"), files=(*OUTPUT_FILES, "trace.parquet"))
    if args.junit is not None:
        prepare_out_file(args.junit, flag="--junit")
    t = trace["t"]
    completed = bool(len(t)) and float(t[-1]) >= scenario.duration_s - 1.5 * scenario.control_period_s
    report = build_report(
        trace, scenario, mode="report", law="trace", completed=completed,
        aborted=None if completed else "the trace ends before the scenario does",
        fail_on=args.fail_on, source=path,
    )  # fmt: skip
    trace_format = "parquet" if path.suffix.lower() == ".parquet" else "csv"
    files = write_outputs(out_dir, trace, report, plot_png=not args.no_plot, trace_format=trace_format)
    if args.junit is not None:
        from hil.results.verdict import Check, Verdict

        checks = tuple(Check(name, c["passed"], c["message"], gating=c["gating"], time_s=c.get("time_s"))
                       for name, c in report["checks"].items())  # fmt: skip
        write_junit(str(args.junit), Verdict(checks, (), ()), suite=f"report.{log_stem(path)}")
    if args.quiet:
        print(out_dir)
    else:
        print(metrics_table(report))
        print(f"trace: {len(trace)} rows of {path}")
        print("wrote " + ", ".join([*files.values(), *([str(args.junit)] if args.junit else [])]))
    return 0 if report["verdict"] == "pass" else 1


def _said(part: dict[str, Any]) -> str:
    """One part of ``reference_source`` in words, for the console."""
    words = {"log": "the log", "scenario": "the scenario",
             "log+scenario": f"the log (the scenario on {part['scenario_rows']} rows without)",
             "none": "nowhere (not in the log: --scenario FILE gives the scenario's)"}  # fmt: skip
    unknown = f" ({part['unknown_rows']} rows unknown)" if part["unknown_rows"] and part["source"] != "none" else ""
    return words[part["source"]] + unknown
