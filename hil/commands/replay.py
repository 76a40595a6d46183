"""``etcs-hil replay LOG``: the command line of :mod:`hil.logs.replay` (the timing core is there).

Its flags and their argparse types, the start line with the plan, and the end-of-replay
summary; the log is read and the plan refused or said before the bus is opened.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import number

if TYPE_CHECKING:
    from hil.logs.replay import IdFilter, Pacing, ReplayPlan


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from etcs_common.cli import add_bus_arguments
    from hil.logs.replay import MAX_GAP_S

    p = subparsers.add_parser(
        "replay",
        help="put a recorded CAN log's frames back onto a bus, with their recorded timing",
        description="Replay LOG (candump -L .log, .asc, .blf, .trc, .csv, each optionally .gz) onto a python-can "
        "bus, each frame at its recorded time after the first on absolute deadlines of a monotonic clock, and "
        "report how late the frames went out. A virtual bus (the default) reaches only buses of this process: "
        "use -i socketcan -c vcan0 (or a real adapter) to reach another program.",
    )
    p.add_argument("log", type=Path, metavar="LOG", help="the CAN log to replay")
    p.add_argument(
        "--speed",
        type=number(gt=0.0),
        default=1.0,
        metavar="X",
        help="play X times as fast as recorded (default 1; 0.5 is half speed)",
    )
    p.add_argument(
        "--max-gap",
        type=_max_gap,
        default=MAX_GAP_S,
        metavar="S",
        help=f"shorten every pause of more than S seconds of log time to S (default {MAX_GAP_S:g}; 'none' keeps "
        "them all); they are counted in the summary",
    )
    p.add_argument(
        "--ignore-timestamps",
        action="store_true",
        help="send the frames as fast as the bus takes them, in order, ignoring their times",
    )
    p.add_argument(
        "--loop",
        type=_count,
        default=1,
        metavar="N",
        help="play the log N times (default 1); each pass starts one mean frame interval after the previous one",
    )
    p.add_argument(
        "--filter",
        type=_filters,
        action="extend",
        default=[],
        metavar="ID[:MASK]",
        help="send only frames matching one of these (repeat, or separate with commas); hexadecimal as candump -f: "
        "0F0 is the standard ID 0x0F0, 0F0:7F0 any of 0F0-0FF, 8 digits (18DAF110) an extended ID",
    )
    p.add_argument(
        "--start",
        type=number(ge=0.0),
        default=0.0,
        metavar="S",
        help="skip the frames before S seconds after the log's first frame",
    )
    p.add_argument(
        "--stop",
        type=number(ge=0.0),
        default=math.inf,
        metavar="S",
        help="end at S seconds after the log's first frame",
    )
    p.add_argument(
        "--log-channel",
        default=None,
        metavar="CH",
        help="replay only the frames recorded on this channel of the log (candump: can0; .asc/.blf/.trc: the "
        "channel number as python-can reads it, 0 for .asc's first); they go out on the bus's own channel",
    )
    p.add_argument(
        "--no-spin",
        action="store_true",
        help="sleep until each deadline instead of spinning its last 0.3 ms (less CPU, ~0.1 ms later)",
    )
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip lines of the log that cannot be parsed (counted) instead of stopping with exit 2",
    )
    p.add_argument("--report", type=Path, default=None, metavar="FILE", help="also write the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    add_bus_arguments(p)
    return p


def _max_gap(text: str) -> float:
    if text.strip().lower() == "none":
        return math.inf
    try:
        return number(gt=0.0)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0 or 'none', but got {text[:40]!r}") from None


def _count(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, but got {text[:40]!r}")
    return int(text)


def _filters(text: str) -> list[IdFilter]:
    from hil.logs.replay import parse_filters

    try:
        return list(parse_filters(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from etcs_common.cli import channel_of, log_channel, open_bus, prepare_out_file, received_signal, stop_on_signals
    from etcs_common.errors import EXIT_FAILED, ConfigError
    from etcs_common.text import shorten, shorten_path
    from hil.logs.reader import LogFrames
    from hil.logs.replay import SPIN_S, LogPasses, Pacing, Selection, bus_sender, check_plan, plan_replay, replay
    from hil.results.tables import write_json

    if args.start >= args.stop:
        raise ConfigError([f"--start {args.start:g}: expected a time before --stop {args.stop:g}"])
    if args.report is not None:
        prepare_out_file(args.report, flag="--report")
    LogFrames(args.log).close()  # a file that cannot be opened at all is one line before the bus is opened
    selection = Selection(tuple(args.filter), args.start, args.stop, args.log_channel)
    pacing = Pacing(None if args.ignore_timestamps else args.speed, 0.0 if args.no_spin else SPIN_S,
                    max_gap_s=args.max_gap)  # fmt: skip
    # One pass read first (a signal now unwinds at once, nothing sent): the plan is said, or refused, before the bus.
    planning = LogPasses(args.log, args.skip_bad)
    plan = plan_replay(planning(), selection, pacing.max_gap_s)
    if planning.fatal is not None:
        raise ConfigError([planning.fatal])
    planned_s = check_plan(plan, args.log, pacing, args.loop)
    source = LogPasses(args.log, args.skip_bad)
    bus = open_bus(args)
    where = f"{args.interface} '{shorten(log_channel(args))}'"
    try:
        stop = stop_on_signals()  # before the start line: a signal after it stops the replay, summary and all
        source.stop = stop
        if not args.quiet:
            passes = f"{args.loop} passes" if args.loop > 1 else "1 pass"
            pace = "as fast as the bus takes them" if pacing.speed is None else f"speed {pacing.speed:g}"
            print(
                f"etcs-hil replay: {shorten_path(args.log)} onto {where} ({pace}, {passes}): "
                f"{plan_text(plan, planned_s, pacing)}; Ctrl-C stops",
                file=sys.stderr,
                flush=True,
            )
        result = replay(source, bus_sender(bus), selection, pacing, passes=args.loop, stop=stop)
    finally:
        bus.shutdown()
    report = {
        "log": str(args.log),
        "bus": {"interface": args.interface, "channel": channel_of(args)},
        "speed": pacing.speed,
        "spin_s": pacing.spin_s,
        "selection": {
            "filters": [f"{f.can_id:0{8 if f.extended else 3}X}:{f.mask:X}" for f in selection.filters],
            "start_s": selection.start_s,
            "stop_s": selection.stop_s if math.isfinite(selection.stop_s) else None,
            "log_channel": selection.log_channel,
        },
        **result.as_dict(pacing),
        "max_gap_s": pacing.max_gap_s if math.isfinite(pacing.max_gap_s) else None,
        "planned_s": round(planned_s, 6) if planned_s is not None else None,
        "stopped_by": received_signal() if result.stopped else None,
        "malformed_lines": source.malformed,
        "unreadable": source.unreadable,
        "bad_input": source.fatal,
        "completed": not (result.stopped or result.aborted or source.fatal),
    }
    if args.report is not None:
        write_json(args.report, report)
    if not args.quiet and (result.read or source.fatal is None):
        print(summary_text(report, where))
    if source.fatal is not None:
        raise ConfigError([source.fatal])
    if result.stopped:
        return 0  # run_cli turns it into 130/143
    return EXIT_FAILED if result.aborted or result.refused_data else 0


def plan_text(plan: ReplayPlan, planned_s: float | None, pacing: Pacing) -> str:
    """The start line's plan: frames per pass, log time, the planned wall time, and the gaps shortened."""
    text = f"{plan.frames} frame{'s' * (plan.frames != 1)} a pass"
    if planned_s is not None:
        hours = f" = {planned_s / 3600:.3g} h" if planned_s >= 3600 else ""
        text += f", {plan.span_s:.3f} s of log, planned {planned_s:.3f} s{hours}"
    if plan.gaps_shortened:
        text += (f", {plan.gaps_shortened} gap{'s' * (plan.gaps_shortened != 1)} over {pacing.max_gap_s:g} s "
                 f"shortened ({plan.gap_time_removed_s:.6g} s of log left out)")  # fmt: skip
    return text


def summary_text(report: dict[str, Any], where: str) -> str:
    """The end-of-replay lines: what went out, how late, what was left out and why."""
    from etcs_common.text import shorten

    passes = report["passes_done"]
    lines = [
        f"replayed {report['sent']} of {report['read']} frames read ({passes} pass{'es' * (passes != 1)}) onto {where} "
        f"in {report['wall_s']:.3f} s for {report['log_s']:.3f} s of log"
        + (
            f" at speed {report['speed']:g} (wall/schedule {report['wall_over_schedule']})"
            if report["wall_over_schedule"] is not None
            else ""
        )
    ]
    if (late := report["lateness_us"]) is not None:
        lines.append(
            f"lateness after each deadline: p50 {late['p50_us']:g} µs, p99 {late['p99_us']:g} µs, "
            f"max {late['max_us']:g} µs"
        )
    if report["gaps_shortened"]:
        n = report["gaps_shortened"]
        lines.append(f"shortened {n} gap{'s' * (n != 1)} of more than {report['max_gap_s']:g} s to it "
                     f"({report['gap_time_removed_s']:.6g} s of log left out)")  # fmt: skip
    skipped = report["skipped"]
    if any(skipped.values()):
        lines.append("left out: " + ", ".join(f"{n} by {why.replace('_', ' ')}" for why, n in skipped.items() if n))
    if skipped["log_channel"] and not report["sent"]:
        shown = list(report["log_channels"].items())[:5]
        channels = ", ".join(f"'{shorten(name)}' ({n})" for name, n in shown)
        more = len(report["log_channels"]) - len(shown)
        channels += f" and {more} more" if more > 0 else ""
        lines.append(f"no frame on log channel '{shorten(report['selection']['log_channel'])}'; the log's channels: "
                     f"{channels}")  # fmt: skip
    not_sendable = {kind: n for kind, n in report["not_sendable"].items() if n}
    if not_sendable or report["refused_data"]:
        parts = [f"{n} {kind} frame{'s' * (n != 1)} the bus cannot carry" for kind, n in not_sendable.items()]
        if report["refused_data"]:
            parts.append(f"{report['refused_data']} data frames refused")
        lines.append(f"not sent: {', '.join(parts)} (first: {report['first_refusal']})")
    if report["bad_input"]:
        lines.append("stopped where the log is damaged (see the error below)")
    elif report["unreadable"]:
        lines.append(f"log: {report['unreadable']}")
    if report["aborted"]:
        lines.append(f"gave up: {report['aborted']}")
    if report["stopped_by"]:
        lines.append(f"stopped by {report['stopped_by']}")
    return "\n".join(lines)
