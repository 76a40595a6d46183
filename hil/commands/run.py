"""``etcs-hil run SCENARIO``: the emulator and the controller nodes against each other over a python-can bus."""

from __future__ import annotations

import argparse
from typing import Any

from etcs_common.cli import (
    IN_PROCESS_INTERFACES,
    add_bus_arguments,
    add_log_argument,
    add_mapping_argument,
    add_realtime_arguments,
    bus_argv,
    bus_report,
    channel_of,
    log_channel,
    open_bus,
    stop_on_signals,
)
from etcs_common.heartbeat import add_heartbeat_argument, heartbeat_from
from hil.commands.scenario_args import Outcome, add_case_outputs, add_case_parser, finish, load_case, run_laws


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from emulator.runner import CLOCKS

    p = add_case_parser(subparsers, "run", "emulator and controller nodes against each other over a python-can bus")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (default) or realtime")
    add_log_argument(p)
    add_mapping_argument(p)
    add_realtime_arguments(p)
    add_heartbeat_argument(p)
    add_bus_arguments(p)
    add_case_outputs(p, clock=True)
    return p


def run(args: argparse.Namespace) -> int:
    return run_laws(args, "run", run_one)


def run_one(args: argparse.Namespace) -> Outcome:
    """One law's run (``args.controller`` names one law, or None for the scenario's)."""
    from dbc.contract import load_contract
    from dbc.layout import bus_options, layout_summary
    from emulator.clocks import RealTimeOptions
    from hil.progress import Progress
    from hil.results.conformance import answers_summary, ecu_checks, undriven_rows
    from hil.results.outputs import build_report, log_path_of
    from hil.results.verdict import clock_check
    from hil.rig.closed_loop import RunResult, run_two_processes, run_virtual

    case = load_case(args, "run", mapping=args.mapping)
    scenario, controller, layout = case.scenario, case.controller, case.layout
    contract = load_contract()
    stop = stop_on_signals()
    log_path = log_path_of(args, case.out_dir)
    realtime = RealTimeOptions(args.rt_priority, args.busy_wait)
    bar = Progress(scenario.ticks, unit="period", desc=scenario.name, enabled=not args.quiet)
    progress = bar.to if bar.shown else None
    try:
        if args.interface in IN_PROCESS_INTERFACES:
            run: RunResult = run_virtual(
                scenario, controller, contract, args.clock, log_path=log_path,
                channel=args.channel, stop=stop, realtime=realtime, interface=args.interface,
                heartbeat=heartbeat_from(args.heartbeat), layout=layout, progress=progress,
            )  # fmt: skip
        else:
            if args.interface == "udp_multicast" and args.channel is None and "port" not in args.bus_kwargs:
                from etcs_common.cli import private_multicast_group

                args.channel, args.bus_kwargs["port"] = private_multicast_group()
            bus = open_bus(args, **bus_options(layout))
            try:
                run = run_two_processes(
                    args.scenario, scenario, contract, args.clock, bus, bus_argv(args), law=controller.law,
                    log_path=log_path, channel_name=log_channel(args), stop=stop, realtime=realtime,
                    heartbeat=heartbeat_from(args.heartbeat), layout=layout, progress=progress,
                )  # fmt: skip
            finally:
                bus.shutdown()
    finally:
        bar.close()
    abort = run.emulator.abort
    clock = run.emulator.clock.summary()
    checks = ecu_checks(scenario, run.emulator.trace, run.emulator.answers, run.emulator.receive, clock=args.clock,
                        late_share=args.max_late_share)
    if args.clock == "realtime":
        checks.append(clock_check(clock, args.max_overrun_share))
    report = build_report(
        run.emulator.trace, scenario, mode="run", law=controller.law, completed=run.emulator.completed,
        aborted=abort.reason if abort else None, faults=run.emulator.faults,
        extra={
            "interface": args.interface,
            "channel": channel_of(args) if args.interface not in IN_PROCESS_INTERFACES else args.channel,
            "bus_kwargs": args.bus_kwargs,
            **bus_report(args, **bus_options(layout)),
            "layout": layout_summary(layout),
            "clock": clock,
            "bus": run.emulator.summary(), "ecu_answers": answers_summary(run.emulator.answers),
            "controller_node": run.controller,
        },
        checks=checks, fail_on=args.fail_on, source=args.scenario,
        undriven=undriven_rows(run.emulator.answers, run.emulator.trace),
    )  # fmt: skip
    return finish(args, case, run.emulator.trace, report, abort, log_path)
