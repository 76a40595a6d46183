"""``etcs-hil sweep MATRIX.yaml``: the command line of :mod:`hil.sweep.runner` (the batches run there).

Its flags, the checks made before any folder or cluster exists (the table's memory, the
scheduler's address, the batch size), the batches run and written as they finish, and the
console summary. Exit code: 0 when every trial passed (or ``--min-pass-rate`` was met), 1
when not, 2 for bad input, 130/143 when stopped by a signal.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import integer, number, prepare_out_dir, stop_on_signals

if TYPE_CHECKING:
    from hil.sweep.matrix import TrialSpec


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.sweep.runner import MEMORY_CAP_BYTES, MEMORY_SHARE, MODES

    help_text = "run a test matrix / Monte-Carlo sweep of scenarios x laws x plant variations, optionally on Dask"
    p: argparse.ArgumentParser = subparsers.add_parser("sweep", help=help_text, description=help_text)
    p.add_argument("matrix", type=Path, help="the matrix YAML, e.g. sweeps/robustness.yaml")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=integer(ge=1, le=1024), default=None, metavar="N",
                       help="start a Dask LocalCluster of N worker processes (at most one per usable core)",
                       )  # fmt: skip
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="use a running Dask cluster, e.g. tcp://10.0.0.5:8786")  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/sweep-<matrix name>)")
    p.add_argument("--trials", type=integer(ge=1, le=10**7), default=None,
                   help="random draws per scenario, law and grid point (default: the matrix's)")  # fmt: skip
    p.add_argument("--seed", type=integer(ge=0, le=2**63 - 1), default=None,
                   help="the sweep's seed (default: the matrix's)")  # fmt: skip
    p.add_argument("--mode", choices=MODES, default="simulate",
                   help="simulate (default: the batched kernel, no bus) or run (each trial over a private bus)",
                   )  # fmt: skip
    p.add_argument("--trial", type=integer(ge=0), default=None, metavar="INDEX",
                   help="run this one trial alone (as summary.json's rerun commands do)")  # fmt: skip
    p.add_argument("--batch-size", type=integer(ge=1, le=100_000), default=None, metavar="N",
                   help="trials per batch (default: 64 in simulate mode, 4 in run mode; fewer when the memory "
                   "budget holds fewer)")  # fmt: skip
    p.add_argument("--max-memory", type=number(gt=0.0, le=1024.0), default=None, metavar="GIB",
                   help=f"memory in GiB the batches running at once may take on this machine (default: "
                   f"{MEMORY_SHARE:g} of the available memory, at most {MEMORY_CAP_BYTES / 2**30:g})")  # fmt: skip
    p.add_argument("--min-pass-rate", type=number(ge=0.0, le=1.0), default=1.0, metavar="X",
                   help="exit 0 when at least this share of the trials passed (default 1: all of them)")  # fmt: skip
    p.add_argument("--no-plot", action="store_true", help="do not write the plots")
    p.add_argument("--quiet", action="store_true", help="print only the output folder")
    return p


def run(args: argparse.Namespace) -> int:
    from etcs_common.errors import ConfigError
    from hil.progress import Progress
    from hil.results.tables import write_json
    from hil.sweep.matrix import iter_trial_specs, load_matrix, trial_count, trial_spec
    from hil.sweep.runner import (
        OUTPUT_FILES,
        DaskExecutor,
        PartialCsv,
        SerialExecutor,
        check_scheduler_address,
        check_table_fits,
        iter_batches,
        local_workers,
        memory_budget,
        sweep_summary,
        trials_per_batch,
        write_plots,
        write_table,
        write_trial,
    )

    matrix = load_matrix(args.matrix, trials=args.trials, seed=args.seed)
    planned = trial_count(matrix)
    specs: Iterable[TrialSpec] = iter_trial_specs(matrix)  # made one batch at a time: 10**7 of them fit nowhere
    if args.trial is not None:
        if args.trial >= planned:
            raise ConfigError([f"--trial: expected a trial index in [0, {planned - 1}], but got {args.trial}"])
        specs, planned = [trial_spec(matrix, args.trial)], 1
    check_table_fits(planned)
    workers = local_workers(args.workers) if args.workers else None
    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)  # before any folder is made
    # Sized before the output folder or a cluster exists: a trial too long for any batch is refused at once.
    size = trials_per_batch(matrix, args.mode, args.batch_size, memory_budget(args.max_memory, workers or 1))
    suffix = f"-trial{args.trial}" if args.trial is not None else ""
    out_dir = prepare_out_dir(args.out or Path("out") / f"sweep-{matrix.name}{suffix}", files=OUTPUT_FILES)
    remote = args.scheduler is not None  # --scheduler "" too: not a reason to run here instead
    if args.mode == "simulate" and not (workers or remote):
        # The batch kernel compiled (or loaded) before the run starts: a cold compile takes 10-50 s, and a
        # signal in it ends the command at once, where from stop_on_signals() on it would wait for the end.
        from hil.offline.batch import prepare
        from hil.sweep.matrix import base_cases

        prepare(base_cases(matrix)[0])
    stop = stop_on_signals()
    executor: SerialExecutor | DaskExecutor = (
        DaskExecutor(workers, args.scheduler) if workers or remote else SerialExecutor(stop)
    )
    remote_budget = executor.batch_budget(args.max_memory) if isinstance(executor, DaskExecutor) else None
    if remote_budget is not None:  # the workers' own memory decides, not this machine's
        try:
            size = trials_per_batch(matrix, args.mode, args.batch_size, remote_budget)
        except BaseException:
            executor.close()
            raise
    rows: list[dict[str, Any]] = []
    started = time.monotonic()
    progress = Progress(planned, unit="trial", desc=matrix.name, enabled=not args.quiet)
    partial = out_dir / "trials.partial.csv"
    try:
        with PartialCsv(partial) as keep:
            batches = iter_batches(matrix, specs, size)
            for batch_rows in executor.results(batches, args.mode, matrix.varied, stop.is_set):
                rows.extend(batch_rows)
                keep.write(batch_rows)
                progress.add(len(batch_rows))
    except MemoryError:  # the budget is an estimate: a machine that has less than it said still gets one line
        raise ConfigError([f"out of memory running batches of {size} trials (the {len(rows)} finished are in "
                           f"{partial.name}): give a smaller --max-memory or --batch-size"]) from None  # fmt: skip
    finally:
        progress.close()
        executor.close()
    rows.sort(key=lambda row: row["trial"])
    elapsed = time.monotonic() - started
    summary = sweep_summary(matrix, args, rows, planned=planned, elapsed_s=elapsed, workers=executor.workers,
                            batch_size=size)  # fmt: skip
    write_table(out_dir, rows)
    partial.unlink(missing_ok=True)
    write_json(out_dir / "summary.json", summary)
    if args.trial is not None and rows:  # one trial alone: its own files too, as simulate or run writes them
        write_trial(out_dir, matrix, trial_spec(matrix, args.trial), args, plot=not args.no_plot)
    elif not args.no_plot and rows:
        write_plots(out_dir, rows, matrix.varied)
    if args.quiet:
        print(out_dir)
    else:
        print(_summary_text(summary, out_dir))
    if not summary["completed"]:
        return 0  # run_cli turns a signal into 130/143; what finished is written
    return 0 if rows and summary["pass_rate"] >= args.min_pass_rate else 1


def _summary_text(summary: dict[str, Any], out_dir: Path) -> str:
    """The console lines: trials run and passed, a line per scenario and law, the files written."""
    from hil.sweep.runner import OUTPUT_FILES

    lines = [f"{summary['name']}: {summary['trials']} of {summary['planned']} trials, {summary['passed']} passed "
             f"({100 * summary['pass_rate']:.1f} %), {len(summary['bound_violations'])} left a bound"]  # fmt: skip
    for group, counts in summary["by_scenario_and_law"].items():
        lines.append(f"  {group:32s} {counts['passed']:6d} / {counts['trials']:<6d} {100 * counts['pass_rate']:6.1f} %")
    written = [name for name in OUTPUT_FILES if (out_dir / name).exists()]
    lines.append(f"wrote {out_dir}/" + ", ".join(written))
    return "\n".join(lines)
