"""``etcs-hil simulate SCENARIO``: the plant and the law called directly, no bus, the law at every RK4 step."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from etcs_common.cli import stop_on_signals
from hil.commands.run import PROG, Outcome, add_case_outputs, add_case_parser, finish, load_case, run_laws


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    help_text = "plant and control law called directly, no bus, law at every RK4 step (the paper's method)"
    p = add_case_parser(subparsers, "simulate", help_text)
    p.add_argument(
        "--reference", action="store_true",
        help="the pure-Python plant and law (the readable definition) instead of the compiled kernels; "
        "the results are the same bit for bit, about 80x slower",
    )  # fmt: skip
    add_case_outputs(p, clock=False)
    return p


def run(args: argparse.Namespace) -> int:
    return run_laws(args, "simulate", run_one)


def run_one(args: argparse.Namespace) -> Outcome:
    """One law's run (``args.controller`` names one law, or None for the scenario's).

    The trace file is written while the kernel computes it (:class:`emulator.trace.TraceStream`, on
    the other core), and its last block while the report is built.
    """
    from emulator.trace import TraceStream
    from hil.offline.simulate import simulate
    from hil.progress import Progress
    from hil.results.outputs import build_report

    case = load_case(args, "simulate")
    scenario, controller = case.scenario, case.controller
    case.out_dir.mkdir(parents=True, exist_ok=True)
    stream = TraceStream(case.out_dir, args.trace_format, scenario.ticks + 1)
    try:
        with Progress(scenario.ticks, unit="period", desc=scenario.name, enabled=not args.quiet) as bar:
            result = simulate(
                scenario, controller, stop=stop_on_signals(), reference=args.reference, progress=bar.to,
                rows=stream.offer,
            )  # fmt: skip
        stream.end(result.trace)
        if result.engine_note:
            print(f"{PROG}: note: {result.engine_note}", file=sys.stderr)
        report = build_report(
            result.trace, scenario, mode="simulate", law=controller.law, completed=result.completed,
            aborted=result.abort.reason if result.abort else None,
            extra={"barrier_exits": result.barrier_exits, "engine": result.engine, "engine_note": result.engine_note},
            fail_on=args.fail_on, source=args.scenario,
        )  # fmt: skip
        return finish(args, case, result.trace, report, result.abort, None, trace_stream=stream)
    finally:
        stream.abandon()  # after place(), nothing is left to abandon
