"""What ``etcs-hil run`` and ``etcs-hil simulate`` share: a scenario's flags, its loading, and the end of the run.

Imports at the top stay light (see :mod:`hil.cli`): the parser imports every command's module.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import add_verdict_arguments, prepare_out_dir

if TYPE_CHECKING:
    from controller.params import ControllerParams
    from dbc.mapping import BusMapping
    from emulator.node import Abort
    from emulator.scenario import Scenario
    from emulator.trace import Trace

PROG = "etcs-hil"


def add_case_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """The subcommand ``name`` with the flags of a scenario run; the caller adds its own."""
    from controller.params import LAWS

    p: argparse.ArgumentParser = subparsers.add_parser(name, help=help_text, description=help_text)
    p.add_argument("scenario", type=Path, help="scenario YAML, e.g. scenarios/case1.yaml")
    p.add_argument("--controller", choices=LAWS, default=None, help="control law (default: the scenario's)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/<scenario>-<mode>-<law>)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    return p


def add_case_outputs(p: argparse.ArgumentParser, *, clock: bool) -> None:
    from hil.verdict import OPTIONAL_CHECKS

    add_verdict_arguments(p, OPTIONAL_CHECKS, clock=clock)
    p.add_argument("--quiet", action="store_true", help="print only the output folder")
    p.add_argument("--no-plot", action="store_true", help="do not write plot.png (matplotlib is slow to start)")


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
    from hil.outputs import OUTPUT_FILES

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


def finish(
    args: argparse.Namespace, case: Case, trace: Trace, report: dict[str, Any], abort: Abort | None,
    log_path: Path | None,
) -> int:  # fmt: skip
    """Write the files (whatever happened), print the table, and say why the run ended early, if it did."""
    from hil.outputs import end_of_run, write_outputs
    from hil.report import metrics_table

    files = write_outputs(case.out_dir, trace, report, plot_png=not args.no_plot, bus_log=log_path)
    if args.quiet:
        print(case.out_dir)
    else:
        print(metrics_table(report))
        print("wrote " + ", ".join(files.values()))
    foreign = report.get("bus", {}).get("emulator_receive", {}).get("foreign_own_frames")
    return end_of_run(
        PROG, trace, case.scenario.duration_s, abort, written=True, foreign_frames=foreign,
        verdict_passed=report["verdict"] == "pass",
    )  # fmt: skip
