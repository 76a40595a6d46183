"""``etcs-emulator``: the emulated throttle body alone on a bus, for real ECU firmware.

Top-level imports stay light: the signal handlers go in (:func:`etcs_common.cli.run_cli`)
before numpy, cantools and python-can are imported.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import (
    add_bus_arguments,
    add_control_arguments,
    add_log_argument,
    add_mapping_argument,
    add_realtime_arguments,
    add_verdict_arguments,
    bus_report,
    channel_of,
    check_control_arguments,
    control_token,
    log_channel,
    number,
    open_bus,
    prepare_out_dir,
    refuse_in_process_bus,
    run_cli,
    stop_on_signals,
)
from etcs_common.heartbeat import add_heartbeat_argument, heartbeat_from

if TYPE_CHECKING:
    from dbc.contract import Contract
    from dbc.mapping import BusMapping
    from emulator.scenario import Scenario
    from hil.live.session import LiveSession

PROG = "etcs-emulator"
#: The steered run's replay (``--control`` with ``--out``).
STEERING_FILE = "steering.yaml"


def _parser() -> argparse.ArgumentParser:
    from emulator import CLOCKS
    from emulator.clocks import LOCKSTEP_COMMANDS
    from hil.results import OPTIONAL_CHECKS

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Emulated electronic throttle body: plays the scenario's targets and bounds, applies the ECU's "
        "ETC_Command, publishes ETC_Status/ETC_Sensors. Runs until the scenario ends or SIGINT/SIGTERM.",
    )
    parser.add_argument("scenario", type=Path, help="scenario YAML, e.g. scenarios/case1.yaml")
    parser.add_argument("--clock", choices=CLOCKS, default="realtime", help="realtime (default) or lockstep")
    parser.add_argument("--out", type=Path, default=None, help="write trace.csv, bus.log, report.json, plot.png here")
    add_log_argument(parser)
    add_mapping_argument(parser)
    parser.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    parser.add_argument(
        "--lockstep-timeout", type=number(gt=0.0), default=1.0,
        help="lock-step: wall seconds to wait for a command before advancing without one (default 1)",
    )  # fmt: skip
    parser.add_argument(
        "--lockstep-commands", choices=LOCKSTEP_COMMANDS, default="answers",
        help="lock-step: 'answers' (default) advances on a command sent after the period's status and drops "
        "older ones as stale; 'stream' advances once per command in arrival order (a recorded command "
        "stream, e.g. played by canplayer)",
    )  # fmt: skip
    add_realtime_arguments(parser)
    add_verdict_arguments(parser, OPTIONAL_CHECKS)
    parser.add_argument("--ready", action="store_true", help="print READY on stdout when the clock is about to start")
    add_heartbeat_argument(parser)
    add_control_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="do not print the metrics table")
    parser.add_argument("--no-plot", action="store_true", help="do not write plot.png (matplotlib is slow to start)")
    add_bus_arguments(parser)
    return parser


def _body(args: argparse.Namespace) -> int:
    from dbc.contract import load_contract
    from dbc.layout import load_layout
    from emulator.node import check_layout_fits
    from emulator.scenario import load_scenario
    from hil.results.outputs import OUTPUT_FILES, log_path_of

    scenario = load_scenario(args.scenario, duration_s=args.duration)
    layout = load_layout(args.mapping, "etb")
    if layout is not None:
        check_layout_fits(scenario, layout)
    refuse_in_process_bus(args, PROG)
    token = control_token(args)
    check_control_arguments(args)
    out_dir = args.out
    if out_dir is not None:
        prepare_out_dir(out_dir, files=(*OUTPUT_FILES, *((STEERING_FILE,) if args.control is not None else ())))
    log_path = log_path_of(args, out_dir)
    contract = load_contract()
    stop = stop_on_signals()
    session = None
    if args.control is not None:
        from hil.live.session import start_session

        session = start_session(args.control.host, args.control.port, token, scenario, args.clock,
                                layout=layout, late_share=args.max_late_share, prog=PROG,
                                paused=args.control_paused, rt_priority=args.rt_priority)  # fmt: skip
    try:
        return _run(args, scenario, contract, layout, out_dir, log_path, stop, session)
    finally:
        if session is not None:
            session.close()


def _run(args: argparse.Namespace, scenario: Scenario, contract: Contract, layout: BusMapping | None,
         out_dir: Path | None, log_path: Path | None, stop: threading.Event,
         session: LiveSession | None) -> int:  # fmt: skip
    from dbc.contract import COMMAND
    from dbc.layout import bus_options, layout_summary, message_carrying
    from emulator.clocks import RealTimeOptions
    from emulator.runner import run_emulator
    from hil.progress import Progress
    from hil.results.conformance import answers_summary, ecu_checks, undriven_rows
    from hil.results.outputs import build_report, end_of_run, write_outputs
    from hil.results.tables import metrics_table
    from hil.results.verdict import clock_check

    bus = open_bus(args, **bus_options(layout))
    bar = Progress(scenario.ticks, unit="period", desc=scenario.name, enabled=not args.quiet)
    progress = bar.to if bar.shown else None
    steered: dict[str, Any] = {"progress": progress}
    if session is not None:
        steered = session.emulator_options(out_dir / "captures" if out_dir is not None else None, progress)
    try:
        result = run_emulator(
            bus, scenario, contract, args.clock, log_path=log_path,
            channel_name=log_channel(args), stop=stop, lockstep_wall_timeout_s=args.lockstep_timeout,
            lockstep_commands=args.lockstep_commands, realtime=RealTimeOptions(args.rt_priority, args.busy_wait),
            on_ready=(lambda: print("READY", flush=True)) if args.ready else None,
            heartbeat=heartbeat_from(args.heartbeat), layout=layout, **steered,
        )  # fmt: skip
    finally:
        bar.close()
        bus.shutdown()
    clock = result.clock.summary()
    checks = ecu_checks(scenario, result.trace, result.answers, result.receive, clock=args.clock,
                        late_share=args.max_late_share)
    if args.clock == "realtime":
        checks.append(clock_check(clock, args.max_overrun_share))
    report = build_report(
        result.trace, scenario, mode="emulator", law="external", completed=result.completed,
        aborted=result.abort.reason if result.abort else None, faults=result.faults,
        extra={
            "interface": args.interface, "channel": channel_of(args), "bus_kwargs": args.bus_kwargs,
            **bus_report(args, **bus_options(layout)), "layout": layout_summary(layout), "clock": clock,
            "bus": result.summary(), "ecu_answers": answers_summary(result.answers),
            **(session.report_part() if session is not None else {}),
        },
        checks=checks, fail_on=args.fail_on, source=args.scenario,
        undriven=undriven_rows(result.answers, result.trace),
    )  # fmt: skip
    if out_dir is not None:
        write_outputs(out_dir, result.trace, report, plot_png=not args.no_plot, bus_log=log_path)
        if session is not None:
            session.write_replay(out_dir, args.scenario)
    if not args.quiet:
        print(metrics_table(report))
    command = message_carrying(layout, "voltage_request_v", COMMAND)
    if result.completed and not result.receive["accepted"].get(command):
        print(f"{PROG}: warning: no {command} arrived in the whole run: no ECU answered on {args.interface} "
              f"{log_channel(args)}", file=sys.stderr)  # fmt: skip
    return end_of_run(
        PROG, result.trace, scenario.duration_s, result.abort, written=out_dir is not None,
        foreign_frames=result.receive.get("foreign_own_frames"), verdict_passed=report["verdict"] == "pass",
    )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_body, _parser, argv, prog=PROG)


if __name__ == "__main__":
    raise SystemExit(main())
