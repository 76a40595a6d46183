"""`etcs-hil sweep` on Dask: the overhead per trial of a LocalCluster, and the speed-up from 1 to 2 workers.

One matrix (case 1 shortened, ABLF and PID, +-20 % on the inertia and the spring) run the
three ways in one process, one after the other: the batches here (no cluster), then on a
LocalCluster of 1 and of 2 worker processes (the cluster's start-up is not timed). Ratios
in one run, as every benchmark here: the machine is shared.

    python benchmarks/sweep_speed.py [--trials 400] [--duration 1] [--batch-size 64]

prints JSON lines:

    {"name": "sweep_dask", "workers": 0, "kernel_threads": 2, "trials": 800, "wall_s": ..., "trials_per_s": ...}
    {"name": "sweep_dask", "workers": 0, "kernel_threads": 1, ...}
    {"name": "sweep_dask", "workers": 1, "kernel_threads": 1, ..., "overhead_per_trial_ms": ...}
    {"name": "sweep_dask", "workers": 2, "kernel_threads": 1, ..., "speedup_over_1": ...}

``workers`` 0 is the run with no cluster, its batched kernel on every core and then on one;
a worker runs the kernel on as many threads as it has (1 here), so the overhead per trial
is (1 worker - no cluster on 1 thread) / trials.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from hil.sweep.matrix import load_matrix, trial_specs  # noqa: E402
from hil.sweep.runner import Batch, DaskExecutor, SerialExecutor, iter_batches  # noqa: E402


def _matrix(folder: Path, trials: int, duration_s: float) -> Path:
    path = folder / "bench.yaml"
    path.write_text(
        f"name: bench\nseed: 3\nscenarios: [{ROOT / 'scenarios' / 'case1.yaml'}]\nlaws: [ablf, pid]\n"
        f"trials: {trials}\nduration_s: {duration_s}\nrandom:\n"
        "  plant.params.inertia_kg_m2: {dist: uniform, spread: 0.2}\n"
        "  plant.params.spring_stiffness_nm_per_rad: {dist: uniform, spread: 0.2}\n"
    )
    return path


def _time(executor: SerialExecutor | DaskExecutor, batches: list[Batch], varied: tuple[str, ...]) -> tuple[float, int]:
    started = time.perf_counter()
    rows = sum(len(rows) for rows in executor.results(iter(batches), "simulate", varied, lambda: False))
    return time.perf_counter() - started, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400, help="draws per law (default 400)")
    parser.add_argument("--duration", type=float, default=1.0, help="plant seconds per trial (default 1)")
    parser.add_argument("--batch-size", type=int, default=64)
    add_results_argument(parser, "sweep_speed")
    args = parser.parse_args()
    results = Results("sweep_speed", args.results, options_of(args))
    with tempfile.TemporaryDirectory() as tmp:
        matrix = load_matrix(_matrix(Path(tmp), args.trials, args.duration))
        batches = list(iter_batches(matrix, trial_specs(matrix), args.batch_size))
        _time(SerialExecutor(), batches[:1], matrix.varied)  # the kernels' compile or cache load, not timed
        cores = numba.get_num_threads()
        for threads in (cores, 1):  # no cluster: the batched kernel on every core, then on one (a worker's share)
            numba.set_num_threads(threads)
            serial_s, n = _time(SerialExecutor(), batches, matrix.varied)
            results.emit({"name": "sweep_dask", "workers": 0, "kernel_threads": threads, "trials": n,
                          "wall_s": round(serial_s, 3), "trials_per_s": round(n / serial_s, 1)})  # fmt: skip
        numba.set_num_threads(cores)
        walls = {}
        for workers in (1, 2):
            executor = DaskExecutor(workers, None)
            try:
                _time(executor, batches[: 2 * workers], matrix.varied)  # each worker's compile or cache load
                wall, n = _time(executor, batches, matrix.varied)
            finally:
                executor.close()
            walls[workers] = wall
            line = {"name": "sweep_dask", "workers": workers, "kernel_threads": 1, "trials": n,
                    "wall_s": round(wall, 3), "trials_per_s": round(n / wall, 1)}  # fmt: skip
            if workers == 1:
                line["overhead_per_trial_ms"] = round(1e3 * (wall - serial_s) / n, 3)
            else:
                line["speedup_over_1"] = round(walls[1] / wall, 2)
            results.emit(line)
    results.write()


if __name__ == "__main__":
    main()
