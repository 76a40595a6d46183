"""``etcs-hil diff LOG_A LOG_B``: the command line of :mod:`hil.logs.diff` (the comparison is there).

Its flags, the decoder options they ask for, the console table and the verdict line. The
runs differ (exit 1) when a signal differs beyond its tolerance or a frame is missing; bad
input is exit 2.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from signal import Signals
from typing import TYPE_CHECKING, Any

from etcs_common.cli import add_log_input_arguments, number

if TYPE_CHECKING:
    from dbc.contract import Contract
    from hil.logs.decode import DecodedLog
    from hil.logs.diff import DiffResult


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.logs.diff import MAX_PARTNERS, MAX_TIME_WINDOW_S

    description = (
        "Compare two recorded runs signal by signal, aligned in plant time: exit 0 when every signal agrees "
        "within tolerance and every frame has a partner, 1 when not, 2 for bad input."
    )
    p: argparse.ArgumentParser = subparsers.add_parser(
        "diff", help="signal-level comparison of two CAN logs", description=description
    )
    p.add_argument("log_a", type=Path, metavar="LOG_A", help="first log (any format python-can reads, by suffix)")
    p.add_argument("log_b", type=Path, metavar="LOG_B", help="second log")
    p.add_argument(
        "--tol", action="append", default=[], metavar="SIGNAL=VALUE",
        help="allowed |A - B| for a signal (Message.Signal, or a signal name unique in the contract; '*' for every "
        "scaled signal not named), in the signal's unit or as N lsb. Default: 1 lsb for scaled signals, 0 for flags "
        "and codes (scale 1), which '*' leaves alone",
    )  # fmt: skip
    p.add_argument("--messages", default=None, metavar="NAME,...", help="compare only these messages")
    p.add_argument(
        "--time-window", type=number(ge=0.0, le=MAX_TIME_WINDOW_S), default=None, metavar="S",
        help="a frame's partner is looked for within ±S seconds, at most 1 (default: half the message's cycle "
        f"time); of the frames in the window, the {MAX_PARTNERS} around the frame's place are compared",
    )  # fmt: skip
    p.add_argument(
        "--time-base", choices=("auto", "log", "cycle"), default=None,
        help="plant time from the log's timestamps or from the status count and cycle time (default: the decoder's)",
    )  # fmt: skip
    add_log_input_arguments(p, channel_help="the channel to compare in both logs (default: the contract's)")
    p.add_argument("--report", type=Path, default=None, metavar="FILE", help="write the comparison as JSON")
    p.add_argument("--quiet", action="store_true", help="print only the verdict line")
    return p


# --- the command -----------------------------------------------------------------------------------


def _decoder_options(args: argparse.Namespace, accepts: Callable[[str], bool]) -> dict[str, Any]:
    """The decoder's keyword options the flags ask for; a flag the decoder cannot honour is bad input."""
    from etcs_common.errors import ConfigError

    wanted = {"channel": args.channel, "skip_bad": args.skip_bad or None, "time_base": args.time_base}
    options: dict[str, Any] = {}
    for key, value in wanted.items():
        if value is None:
            continue
        if not accepts(key):
            raise ConfigError([f"--{key.replace('_', '-')}: this version's log decoder does not support it"])
        options[key] = value
    return options


def decode(path: Path, contract: Contract, options: Mapping[str, Any]) -> DecodedLog:
    from hil.logs.decode import decode_log

    return decode_log(path, contract, **options)


def summary_table(result: DiffResult) -> str:
    """The console table: one row per signal, and a line per message on frames compared."""
    from hil.logs.diff import value_text

    rows = [f"{'signal':<32} {'compared':>8} {'max |Δ|':>14} {'at t [s]':>10} {'tolerance':>14}  result"]
    for message in result.messages:
        for signal in message.signals:
            unit = signal.spec.unit
            top = signal.max_diff
            result_text = "ok" if signal.passed else f"FAIL ({signal.beyond} beyond)"
            rows.append(
                f"{signal.spec.name:<32} {signal.compared:>8} "
                f"{value_text(top.abs_diff, unit) if top else '-':>14} {f'{top.t_s:.6f}' if top else '-':>10} "
                f"{value_text(signal.tolerance_abs, unit):>14}  {result_text}"
            )
    for message in result.messages:
        (count_a, count_b), (matched_a, matched_b) = message.frames, message.matched
        rows.append(
            f"{message.name}: A {count_a} frames ({matched_a} matched), B {count_b} ({matched_b} matched), "
            f"window ±{message.window_s * 1e3:g} ms"
        )
    return "\n".join(rows)


def verdict_line(result: DiffResult) -> str:
    signals = result.signals
    if result.passed:
        compared = sum(m.matched[0] for m in result.messages)
        return (f"diff: pass: {len(signals)} signals of {len(result.messages)} messages equal within tolerance "
                f"({compared} frames of A compared)")  # fmt: skip
    failing = sum(not s.passed for s in signals)
    missing = sum(m.missing for m in result.messages)
    parts = [f"{failing} signal{'s' * (failing != 1)} beyond tolerance"] if failing else []
    parts += [f"{missing} message{'s' * (missing != 1)} with missing frames"] if missing else []
    line = "diff: fail: " + ", ".join(parts)
    if result.first is not None:
        first = result.first
        line += f"; first at t = {first.t_s:.6f} s, {first.message}.{first.signal} A {first.a:g} B {first.b:g}"
    return line


def run(args: argparse.Namespace) -> int:
    from dbc.contract import load_contract
    from etcs_common.cli import exit_code_of_signal, prepare_out_file, received_signal, stop_on_signals
    from etcs_common.errors import EXIT_FAILED, ConfigError
    from hil.logs.decode import decode_log
    from hil.logs.diff import (
        LOG_LABELS,
        StopRequestedError,
        compare_logs,
        diff_report,
        lsb_count,
        parse_messages,
        parse_tolerances,
    )
    from hil.results.tables import write_json

    contract = load_contract()
    tolerances = parse_tolerances(args.tol, contract)
    messages = parse_messages(args.messages, contract)
    parameters = inspect.signature(decode_log).parameters
    options = _decoder_options(args, lambda key: key in parameters)
    if args.report is not None:
        prepare_out_file(args.report, flag="--report")
    stop = stop_on_signals()
    if "stop" in parameters:
        options["stop"] = stop.is_set  # a long log's read ends at a signal instead of running on
    log_a = decode(args.log_a, contract, options)
    log_b = decode(args.log_b, contract, options) if not stop.is_set() else log_a
    signal_name = received_signal()
    if stop.is_set() and signal_name is not None:
        # Half-read logs would differ in their missing frames: nothing is compared.
        print(f"etcs-hil diff: stopped by {signal_name} while reading the logs; nothing compared", file=sys.stderr)
        return exit_code_of_signal(Signals[signal_name].value)
    try:
        result = compare_logs(log_a, log_b, contract, tolerances, messages=messages, window_s=args.time_window,
                              stop=stop.is_set)  # fmt: skip
    except StopRequestedError:
        signal_name = received_signal() or "SIGTERM"
        print(f"etcs-hil diff: stopped by {signal_name} while comparing the logs; nothing compared", file=sys.stderr)
        return exit_code_of_signal(Signals[signal_name].value)
    if not result.messages:
        which = f" of {', '.join(messages)}" if messages else ""
        raise ConfigError([f"{args.log_a} and {args.log_b}: expected accepted frames{which} of the contract in at "
                           "least one of them, but got none (nothing to compare)"])  # fmt: skip
    if args.report is not None:
        write_json(args.report, diff_report(result, log_a, log_b))
    if not args.quiet:
        print(summary_table(result))
        for line in result.reasons():
            print(f"  {line}")
        first, largest = result.first, result.largest
        if first is not None:
            print(f"first difference beyond tolerance: {first.line()}")
        if largest is not None and largest.max_diff is not None:
            print(f"largest difference beyond tolerance: {largest.max_diff.line()} = {lsb_count(largest):.0f} lsb")
        for label, log in zip(LOG_LABELS, (log_a, log_b), strict=True):
            if log.unreadable:
                print(f"  {label}: {log.unreadable}", file=sys.stderr)
    print(verdict_line(result))
    return 0 if result.passed else EXIT_FAILED
