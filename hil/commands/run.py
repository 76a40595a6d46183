"""``etcs-hil run SCENARIO``: the emulator and the controller nodes against each other over a python-can bus.

Also what ``run`` and ``etcs-hil simulate`` (:mod:`hil.commands.simulate`) share: a scenario's
flags, its loading, the laws run one after another and compared, and the end of a run.
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import (
    DEFAULT_RUN_INTERFACE,
    IN_PROCESS_INTERFACES,
    add_bus_arguments,
    add_control_arguments,
    add_log_argument,
    add_mapping_argument,
    add_realtime_arguments,
    add_verdict_arguments,
    bus_argv,
    bus_report,
    channel_of,
    check_control_arguments,
    control_token,
    log_channel,
    open_bus,
    prepare_out_dir,
    received_signal,
    stop_on_signals,
)
from etcs_common.heartbeat import add_heartbeat_argument, heartbeat_from

if TYPE_CHECKING:
    import threading

    from controller.params import ControllerParams
    from dbc.contract import Contract
    from dbc.mapping import BusMapping
    from emulator.clocks import RealTimeOptions
    from emulator.scenario import Scenario
    from emulator.trace import Trace, TraceStream
    from etcs_common.errors import Abort
    from hil.live.session import LiveSession


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from emulator import CLOCKS

    p = add_case_parser(subparsers, "run", "emulator and controller nodes against each other over a python-can bus")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (default) or realtime")
    add_log_argument(p)
    add_mapping_argument(p)
    add_realtime_arguments(p)
    add_heartbeat_argument(p)
    add_bus_arguments(p, default_interface=DEFAULT_RUN_INTERFACE)  # the zero-copy in-process bus
    add_control_arguments(p)
    add_case_outputs(p, clock=True)
    return p


def run(args: argparse.Namespace) -> int:
    check_control_arguments(args)
    if args.control is not None:
        from etcs_common.errors import ConfigError

        if args.controller is not None and len(args.controller) > 1:
            raise ConfigError(["--control: steers one run, but several laws would run (give --controller one law)"])
    return run_laws(args, "run", run_one)


def run_one(args: argparse.Namespace) -> Outcome:
    """One law's run (``args.controller`` names one law, or None for the scenario's); steered with ``--control``."""
    from dbc.contract import load_contract
    from emulator.clocks import RealTimeOptions
    from hil.results.outputs import log_path_of

    case = load_case(args, "run", mapping=args.mapping)
    scenario, layout = case.scenario, case.layout
    contract = load_contract()
    stop = stop_on_signals()
    log_path = log_path_of(args, case.out_dir)
    realtime = RealTimeOptions(args.rt_priority, args.busy_wait)
    session = None
    if args.control is not None:
        from hil.live.session import start_session

        session = start_session(args.control.host, args.control.port, control_token(args), scenario,
                                args.clock, layout=layout, late_share=args.max_late_share, prog=PROG,
                                mode="run", paused=args.control_paused,
                                rt_priority=args.rt_priority)  # fmt: skip
    try:
        outcome = _run_one(args, case, contract, stop, log_path, realtime, session)
        if session is not None:
            session.write_replay(case.out_dir, args.scenario)
        return outcome
    finally:
        if session is not None:
            session.close()


def _run_one(args: argparse.Namespace, case: Case, contract: Contract, stop: threading.Event,
             log_path: Path | None, realtime: RealTimeOptions, session: LiveSession | None) -> Outcome:  # fmt: skip
    from dbc.layout import bus_options, layout_summary
    from hil.progress import Progress
    from hil.results.conformance import answers_summary, ecu_checks, undriven_rows
    from hil.results.outputs import build_report
    from hil.results.verdict import clock_check
    from hil.rig.closed_loop import RunResult, run_two_processes, run_virtual

    scenario, controller, layout = case.scenario, case.controller, case.layout
    bar = Progress(scenario.ticks, unit="period", desc=scenario.name, enabled=not args.quiet)
    steered: dict[str, Any] = {"progress": bar.to if bar.shown else None}
    if session is not None:  # the steering, and the monitor fed by the node's frames
        steered = session.emulator_options(case.out_dir / "captures", steered["progress"])
    try:
        if args.interface in IN_PROCESS_INTERFACES:
            run: RunResult = run_virtual(
                scenario, controller, contract, args.clock, log_path=log_path,
                channel=args.channel, stop=stop, realtime=realtime, interface=args.interface,
                heartbeat=heartbeat_from(args.heartbeat), layout=layout, **steered,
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
                    heartbeat=heartbeat_from(args.heartbeat), layout=layout, **steered,
                )  # fmt: skip
            finally:
                bus.shutdown()
    finally:
        bar.close()
    abort = run.emulator.abort
    clock = run.emulator.clock.summary()
    checks = ecu_checks(scenario, run.emulator.trace, run.emulator.answers, run.emulator.receive, clock=args.clock,
                        late_share=args.max_late_share)  # fmt: skip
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
            **(session.report_part() if session is not None else {}),
        },
        checks=checks, fail_on=args.fail_on, source=args.scenario,
        undriven=undriven_rows(run.emulator.answers, run.emulator.trace),
    )  # fmt: skip
    return finish(args, case, run.emulator.trace, report, abort, log_path)


# -- what run and simulate share: a scenario's flags, its loading, the end of the run -----------

PROG = "etcs-hil"


def add_case_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """The subcommand ``name`` with the flags of a scenario run; the caller adds its own."""
    from controller.params import LAWS

    p: argparse.ArgumentParser = subparsers.add_parser(name, help=help_text, description=help_text)
    p.add_argument("scenario", type=Path, help="scenario YAML, e.g. scenarios/case1.yaml")
    p.add_argument(
        "--controller", type=law_list(LAWS), default=None, metavar="LAW[,LAW...]",
        help=f"control law, or several to compare in one figure, e.g. ablf,qlf,pid ({', '.join(LAWS)}; default: "
        "the scenario's)",
    )  # fmt: skip
    p.add_argument(
        "--out", type=Path, default=None,
        help="output folder (default: out/<scenario>-<mode>-<law>; several laws: out/<scenario>-<mode>-<law>-<law>..., "
        "a folder per law inside)",
    )  # fmt: skip
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    return p


def add_case_outputs(p: argparse.ArgumentParser, *, clock: bool) -> None:
    from hil.results import OPTIONAL_CHECKS

    add_verdict_arguments(p, OPTIONAL_CHECKS, clock=clock)
    p.add_argument("--quiet", action="store_true", help="print only the output folder")
    p.add_argument("--no-plot", action="store_true", help="do not write plot.png (matplotlib is slow to start)")
    p.add_argument(
        "--trace-format", choices=("csv", "parquet"), default="csv",
        help="trace.csv (default) or trace.parquet (smaller and faster for long runs; needs pyarrow)",
    )  # fmt: skip


def law_list(laws: tuple[str, ...]) -> Callable[[str], list[str]]:
    """An argparse ``type``: one law or several, comma-separated, each once (one line naming what is allowed)."""

    def parse(text: str) -> list[str]:
        names = [name.strip().lower() for name in text.split(",")]
        if not all(name in laws for name in names) or len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(
                f"expected one of {', '.join(laws)} or several comma-separated, each once (e.g. "
                f"{','.join(laws)}), but got {text[:40]!r}"
            )
        return names

    return parse


@dataclass(frozen=True)
class Case:
    scenario: Scenario
    controller: ControllerParams
    out_dir: Path
    layout: BusMapping | None = None  # the bus layout a run speaks (None: the built-in contract's)


def load_case(args: argparse.Namespace, mode: str, *, mapping: Path | None = None) -> Case:
    """The scenario, controller and ``mapping``'s layout of ``args``, all checked before the output folder is made.

    A layout must carry what a closed loop needs and fit the scenario (no faults on the built-in messages).
    """
    from controller.params import load_controller_params
    from emulator.scenario import load_scenario
    from emulator.trace import check_trace_format
    from hil.results.outputs import OUTPUT_FILES

    check_trace_format(getattr(args, "trace_format", "csv"))  # a format that cannot be written: before the run
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    controller = load_controller_params(args.scenario).with_law(args.controller)
    layout, suffix = None, ""
    if mapping is not None:  # cantools and the layout code load only for a layout
        from dbc.layout import load_layout
        from emulator.node import check_layout_fits

        layout, suffix = load_layout(mapping, "run"), f"-{mapping.stem}"
        assert layout is not None
        check_layout_fits(scenario, layout)
    out_dir = prepare_out_dir(
        args.out or Path("out") / f"{scenario.name}-{mode}-{controller.law}{suffix}", files=OUTPUT_FILES
    )
    return Case(scenario, controller, out_dir, layout)


@dataclass(frozen=True)
class Outcome:
    """One law's run, written: its exit code, the case, and what it measured."""

    code: int
    case: Case
    trace: Trace
    report: dict[str, Any]


#: What a comparison of several laws writes into its folder (beside a folder per law).
COMPARISON_FILES = ("plot.png", "comparison.json")


def run_laws(args: argparse.Namespace, mode: str, body: Callable[[argparse.Namespace], Outcome]) -> int:
    """``body`` once per law of ``--controller``; with several, a folder each, then one figure and table of all.

    The exit code is the worst of the runs' (1 if any law failed its verdict); a signal stops
    the laws not yet run, and what ran is compared all the same.
    """
    laws: list[str] | None = args.controller
    if laws is None or len(laws) == 1:
        single = copy.copy(args)
        single.controller = laws[0] if laws else None
        return body(single).code
    from emulator.scenario import load_scenario
    from etcs_common.errors import ConfigError

    if getattr(args, "log", None) is not None:
        raise ConfigError(["--log: names one file, but several laws run: each writes bus.log in its own folder"])
    scenario = load_scenario(args.scenario, duration_s=args.duration)  # a bad scenario: one line, no folder made
    mapping = getattr(args, "mapping", None)
    suffix = f"-{mapping.stem}" if mapping is not None else ""
    parent = prepare_out_dir(
        args.out or Path("out") / f"{scenario.name}-{mode}-{'-'.join(laws)}{suffix}", files=COMPARISON_FILES
    )
    outcomes = []
    for law in laws:
        one = copy.deepcopy(args)  # each run may fill in bus flags of its own (a private multicast group)
        one.controller, one.out, one.comparison_part = law, parent / law, True
        outcomes.append(body(one))
        if received_signal() is not None:
            break
    return compare(args, parent, outcomes)


def compare(args: argparse.Namespace, parent: Path, outcomes: list[Outcome]) -> int:
    """The figure and ``comparison.json`` of several laws' runs, the side-by-side table, and the worst exit code."""
    from hil.results.tables import comparison_table, write_json

    reports = [outcome.report for outcome in outcomes]
    summary = {
        "scenario": reports[0]["scenario"],
        "mode": reports[0]["mode"],
        "laws": [report["controller"] for report in reports],
        "runs": {
            outcome.report["controller"]: {
                "folder": str(outcome.case.out_dir), "exit_code": outcome.code, "verdict": outcome.report["verdict"],
                "reasons": outcome.report.get("reasons", []), "metrics": outcome.report["metrics"],
            }
            for outcome in outcomes
        },
    }  # fmt: skip
    files = [parent / "comparison.json"]
    write_json(files[0], summary)
    if not args.no_plot:
        from hil.results.figure import PlottedRun, plot_runs, title_of

        runs = [PlottedRun(str(o.report["controller"]).upper(), o.trace, o.report) for o in outcomes]
        plot_runs(runs, parent / "plot.png", title_of(reports))
        files.append(parent / "plot.png")
    if args.quiet:
        print(parent)
    else:
        print(comparison_table(reports))
        print("wrote " + ", ".join(str(f) for f in files) + " and a folder per law: "
              + ", ".join(str(o.case.out_dir) for o in outcomes))  # fmt: skip
    return max(outcome.code for outcome in outcomes)


def finish(
    args: argparse.Namespace, case: Case, trace: Trace, report: dict[str, Any], abort: Abort | None,
    log_path: Path | None, trace_stream: TraceStream | None = None,
) -> Outcome:  # fmt: skip
    """Write the files (whatever happened), print the table, and say why the run ended early, if it did.

    A run that is part of a comparison (:func:`run_laws`) prints nothing: the comparison's table follows.
    ``trace_stream``: the trace as the run wrote it (:func:`hil.results.outputs.write_outputs`).
    """
    from hil.results.outputs import end_of_run, write_outputs
    from hil.results.tables import metrics_table

    files = write_outputs(case.out_dir, trace, report, plot_png=not args.no_plot, bus_log=log_path,
                          trace_format=getattr(args, "trace_format", "csv"), trace_stream=trace_stream)  # fmt: skip
    if not getattr(args, "comparison_part", False):
        print(case.out_dir if args.quiet else f"{metrics_table(report)}\nwrote {', '.join(files.values())}")
    foreign = report.get("bus", {}).get("emulator_receive", {}).get("foreign_own_frames")
    code = end_of_run(
        PROG, trace, case.scenario.duration_s, abort, written=True, foreign_frames=foreign,
        verdict_passed=report["verdict"] == "pass",
    )  # fmt: skip
    return Outcome(code, case, trace, report)
