"""``etcs-hil``: run a scenario over the bus, or simulate it without one.

Imports at the top stay light (the standard library and :mod:`etcs_common.cli`): numpy,
cantools, python-can and matplotlib take a second or more to import, and the signal
handlers must be in place before that (see :func:`etcs_common.cli.run_cli`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import (
    add_bus_arguments,
    add_log_argument,
    add_mapping_argument,
    add_realtime_arguments,
    add_verdict_arguments,
    bus_argv,
    channel_of,
    log_channel,
    open_bus,
    prepare_out_dir,
    run_cli,
    stop_on_signals,
)
from etcs_common.heartbeat import add_heartbeat_argument, heartbeat_from

if TYPE_CHECKING:
    from controller.params import ControllerParams
    from dbc.mapping import BusMapping
    from emulator.node import Abort
    from emulator.scenario import Scenario
    from emulator.trace import Trace

PROG = "etcs-hil"


def _parser() -> argparse.ArgumentParser:
    from controller.params import LAWS
    from emulator.runner import CLOCKS
    from hil import doctor
    from hil.verdict import OPTIONAL_CHECKS

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Electronic throttle HIL: close the loop between the emulated throttle body and a controller.",
    )
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="{run,simulate,report,replay,resim,diff,record,mapping,sweep,doctor}"
    )
    for name, help_text in (
        ("run", "emulator and controller nodes against each other over a python-can bus"),
        ("simulate", "plant and control law called directly, no bus, law at every RK4 step (the paper's method)"),
    ):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("scenario", type=Path, help="scenario YAML, e.g. scenarios/case1.yaml")
        p.add_argument("--controller", choices=LAWS, default=None, help="control law (default: the scenario's)")
        p.add_argument("--out", type=Path, default=None, help="output folder (default: out/<scenario>-<mode>-<law>)")
        p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
        if name == "simulate":
            p.add_argument(
                "--reference", action="store_true",
                help="the pure-Python plant and law (the readable definition) instead of the compiled kernels; "
                "the results are the same bit for bit, about 80x slower",
            )  # fmt: skip
        if name == "run":
            p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (default) or realtime")
            add_log_argument(p)
            add_mapping_argument(p)
            add_realtime_arguments(p)
            add_heartbeat_argument(p)
            add_bus_arguments(p)
        add_verdict_arguments(p, OPTIONAL_CHECKS, clock=name == "run")
        p.add_argument("--quiet", action="store_true", help="print only the output folder")
        p.add_argument("--no-plot", action="store_true", help="do not write plot.png (matplotlib is slow to start)")
    for module in _COMMAND_MODULES.values():
        importlib.import_module(module).add_parser(sub)
    doctor.add_parser(sub)
    return parser


#: Subcommands in modules of their own, each with ``add_parser(subparsers)`` and
#: ``run(args) -> exit code`` (light imports at module level: the parser imports them all).
_COMMAND_MODULES = {
    "report": "hil.logreport", "replay": "hil.replay", "resim": "hil.resim", "diff": "hil.diff", "record": "hil.record",
    "mapping": "hil.mapping_cmd", "sweep": "hil.sweep",
}  # fmt: skip


def _body(args: argparse.Namespace) -> int:
    if args.command == "doctor":
        from hil import doctor

        return doctor.run(args)
    if args.command in _COMMAND_MODULES:
        return int(importlib.import_module(_COMMAND_MODULES[args.command]).run(args))
    from controller.params import load_controller_params
    from emulator.scenario import load_scenario
    from hil.outputs import OUTPUT_FILES

    scenario = load_scenario(args.scenario, duration_s=args.duration)
    controller = load_controller_params(args.scenario).with_law(args.controller)
    mapping = getattr(args, "mapping", None)
    layout = _layout(mapping, scenario)
    layout_name = f"-{mapping.stem}" if mapping is not None else ""
    out_dir = prepare_out_dir(
        args.out or Path("out") / f"{scenario.name}-{args.command}-{controller.law}{layout_name}", files=OUTPUT_FILES
    )
    if args.command == "simulate":
        return _simulate(args, scenario, controller, out_dir)
    return _run(args, scenario, controller, out_dir, layout)


def _layout(path: Path | None, scenario: Scenario) -> BusMapping | None:
    """``--mapping``'s layout, checked for a closed loop and against the scenario (before any output)."""
    from dbc.layout import load_layout
    from emulator.node import check_layout_fits

    layout = load_layout(path, "run")
    if layout is not None:
        check_layout_fits(scenario, layout)
    return layout


def _simulate(args: argparse.Namespace, scenario: Scenario, controller: ControllerParams, out_dir: Path) -> int:
    from hil.outputs import build_report
    from hil.simulate import simulate

    result = simulate(scenario, controller, stop=stop_on_signals(), reference=args.reference)
    if result.engine_note:
        print(f"{PROG}: note: {result.engine_note}", file=sys.stderr)
    report = build_report(
        result.trace, scenario, mode="simulate", law=controller.law, completed=result.completed,
        aborted=result.abort.reason if result.abort else None,
        extra={"barrier_exits": result.barrier_exits, "engine": result.engine, "engine_note": result.engine_note},
        fail_on=args.fail_on, source=args.scenario,
    )  # fmt: skip
    return _finish(args, scenario, out_dir, result.trace, report, result.abort, None)


def _run(
    args: argparse.Namespace, scenario: Scenario, controller: ControllerParams, out_dir: Path,
    layout: BusMapping | None,
) -> int:  # fmt: skip
    from dbc.contract import load_contract
    from dbc.layout import bus_options, layout_summary
    from emulator.clocks import RealTimeOptions
    from etcs_common.cli import IN_PROCESS_INTERFACES
    from hil.outputs import build_report, log_path_of
    from hil.run import RunResult, run_two_processes, run_virtual
    from hil.verdict import clock_check, rejected_check

    contract = load_contract()
    stop = stop_on_signals()
    log_path = log_path_of(args, out_dir)
    realtime = RealTimeOptions(args.rt_priority, args.busy_wait)
    if args.interface in IN_PROCESS_INTERFACES:
        run: RunResult = run_virtual(
            scenario, controller, contract, args.clock, log_path=log_path,
            channel=args.channel, stop=stop, realtime=realtime, interface=args.interface,
            heartbeat=heartbeat_from(args.heartbeat), layout=layout,
        )  # fmt: skip
    else:
        if args.interface == "udp_multicast" and args.channel is None and "port" not in args.bus_kwargs:
            args.channel, args.bus_kwargs["port"] = private_multicast_group()
        bus = open_bus(args, **bus_options(layout))
        try:
            run = run_two_processes(
                args.scenario, scenario, contract, args.clock, bus, bus_argv(args), law=controller.law,
                log_path=log_path, channel_name=log_channel(args), stop=stop, realtime=realtime,
                heartbeat=heartbeat_from(args.heartbeat), layout=layout,
            )  # fmt: skip
        finally:
            bus.shutdown()
    abort = run.emulator.abort
    clock = run.emulator.clock.summary()
    checks = [rejected_check(run.emulator.receive["rejected"])]
    if args.clock == "realtime":
        checks.append(clock_check(clock, args.max_overrun_share))
    report = build_report(
        run.emulator.trace, scenario, mode="run", law=controller.law, completed=run.emulator.completed,
        aborted=abort.reason if abort else None, faults=run.emulator.faults,
        extra={
            "interface": args.interface,
            "channel": channel_of(args) if args.interface not in IN_PROCESS_INTERFACES else args.channel,
            "bus_kwargs": args.bus_kwargs,
            "layout": layout_summary(layout),
            "clock": clock,
            "bus": run.emulator.summary(),
            "controller_node": run.controller,
        },
        checks=checks, fail_on=args.fail_on, source=args.scenario,
    )  # fmt: skip
    return _finish(args, scenario, out_dir, run.emulator.trace, report, abort, log_path)


def private_multicast_group() -> tuple[str, int]:
    """A multicast group and UDP port for one run's two processes, so concurrent runs never meet.

    Both are needed: on Linux a socket bound to a port receives the datagrams of every group
    joined on that port (IP_MULTICAST_ALL), so two groups on python-can's one default port
    cross-talk (measured: a frame sent to 239.74.1.1 arrived at a bus on 239.74.1.2).
    """
    import secrets

    group = f"239.74.{secrets.randbelow(254) + 1}.{secrets.randbelow(254) + 1}"
    return group, 43200 + secrets.randbelow(20000)


def _finish(
    args: argparse.Namespace,
    scenario: Scenario,
    out_dir: Path,
    trace: Trace,
    report: dict[str, Any],
    abort: Abort | None,
    log_path: Path | None,
) -> int:
    """Write the files (whatever happened), print the table, and say why the run ended early, if it did."""
    from hil.outputs import end_of_run, write_outputs
    from hil.report import metrics_table

    files = write_outputs(out_dir, trace, report, plot_png=not args.no_plot, bus_log=log_path)
    if args.quiet:
        print(out_dir)
    else:
        print(metrics_table(report))
        print("wrote " + ", ".join(files.values()))
    foreign = report.get("bus", {}).get("emulator_receive", {}).get("foreign_own_frames")
    return end_of_run(
        PROG, trace, scenario.duration_s, abort, written=True, foreign_frames=foreign,
        verdict_passed=report["verdict"] == "pass",
    )  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_body, _parser, argv, prog=PROG)


if __name__ == "__main__":
    raise SystemExit(main())
