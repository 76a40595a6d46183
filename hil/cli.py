"""``etcs-hil``: run a scenario over the bus, or simulate it without one."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from controller.params import LAWS, load_controller_params
from dbc.contract import load_contract
from emulator.clocks import RealTimeOptions
from emulator.runner import CLOCKS
from emulator.scenario import Scenario, load_scenario
from etcs_common.cli import add_bus_arguments, add_realtime_arguments, channel_of, open_bus, run_cli, stop_on_signals
from hil import doctor
from hil.outputs import build_report, write_outputs
from hil.report import metrics_table
from hil.run import RunResult, run_two_processes, run_virtual
from hil.simulate import simulate


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="etcs-hil",
        description="Electronic throttle HIL: close the loop between the emulated throttle body and a controller.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{run,simulate,doctor}")
    for name, help_text in (
        ("run", "emulator and controller nodes against each other over a python-can bus"),
        ("simulate", "plant and control law called directly, no bus, law at every RK4 step (the paper's method)"),
    ):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("scenario", type=Path, help="scenario YAML, e.g. scenarios/case1.yaml")
        p.add_argument("--controller", choices=LAWS, default=None, help="control law (default: the scenario's)")
        p.add_argument("--out", type=Path, default=None, help="output folder (default: out/<scenario>-<mode>-<law>)")
        p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
        if name == "run":
            p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (default) or realtime")
            add_realtime_arguments(p)
            add_bus_arguments(p)
        p.add_argument("--quiet", action="store_true", help="print only the output folder")
    doctor.add_parser(sub)
    return parser


def _load(args: argparse.Namespace) -> tuple[Scenario, object]:
    scenario = load_scenario(args.scenario, duration_s=args.duration)
    controller = load_controller_params(args.scenario).with_law(args.controller)
    return scenario, controller


def _body(args: argparse.Namespace) -> int:
    if args.command == "doctor":
        return doctor.run(args)
    scenario, controller = _load(args)
    law = controller.law  # type: ignore[attr-defined]
    out_dir = args.out or Path("out") / f"{scenario.name}-{args.command}-{law}"
    if args.command == "simulate":
        result = simulate(scenario, controller)  # type: ignore[arg-type]
        report = build_report(
            result.trace, scenario, mode="simulate", law=law, extra={"barrier_exits": result.barrier_exits}
        )
        trace = result.trace
    else:
        out_dir.mkdir(parents=True, exist_ok=True)
        contract = load_contract()
        stop = stop_on_signals()
        log_path = out_dir / "bus.log"
        realtime = RealTimeOptions(args.rt_priority, args.busy_wait)
        if args.interface == "virtual":
            run: RunResult = run_virtual(
                scenario, controller, contract, args.clock, log_path=log_path,  # type: ignore[arg-type]
                channel=args.channel, stop=stop, realtime=realtime,
            )  # fmt: skip
        else:
            bus = open_bus(args)
            bus_argv = ["-i", args.interface, "-c", channel_of(args)]
            if args.bitrate is not None:
                bus_argv += ["-b", str(args.bitrate)]
            try:
                run = run_two_processes(
                    args.scenario, scenario, contract, args.clock, bus, bus_argv, law=law,
                    log_path=log_path, channel_name=channel_of(args), stop=stop, realtime=realtime,
                )  # fmt: skip
            finally:
                bus.shutdown()
        trace = run.emulator.trace
        report = build_report(
            trace, scenario, mode="run", law=law,
            extra={
                "interface": args.interface,
                "clock": run.emulator.clock.summary(),
                "bus": run.emulator.summary(),
                "controller_node": run.controller,
            },
        )  # fmt: skip
    files = write_outputs(out_dir, trace, report)
    abort = run.emulator.abort if args.command == "run" else None
    if args.command == "run" and not report["bus"]["completed"] and abort is None:
        print(f"etcs-hil: stopped by a signal at t = {trace['t'][-1]:.3f} s; everything up to there is written",
              file=sys.stderr)  # fmt: skip
    if args.quiet:
        print(out_dir)
    else:
        print(metrics_table(report))
        print("wrote " + ", ".join(files.values()))
    if abort is not None:
        print(f"etcs-hil: error: {abort.reason} (stopped at t = {trace['t'][-1]:.3f} s; everything up to there "
              "is written)", file=sys.stderr)  # fmt: skip
        return abort.exit_code
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_body, _parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
