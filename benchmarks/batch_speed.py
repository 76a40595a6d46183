"""`simulate_batch` speed: N trajectories of case 1 in one call, beside the scalar `simulate` in a loop.

A script, not a test: the machines are shared and noisy, so the batch and the loop run in one
process, on the same cases, and the batch is the best of ``--repeats`` calls (the first call
is also reported as ``cold_plant_seconds_per_s``: it touches fresh memory, whose first page
faults are slow on a VM). Each case is scenarios/case1.yaml with every plant parameter drawn
within +-20 % (seeded). Every batch trajectory is checked bit for bit against its scalar run.
The rows of one call take N x (ticks + 1) x 152 bytes; for large N the duration is shortened
so that they stay within ``--rows-gb`` (1 GB: the process stays under ~2 GB), and the line
says so. Prints one JSON object per N:

  {"name": "batch_speed", "trajectories": N, "plant_seconds_per_s": ..., "ns_per_trajectory_substep": ...,
   "threads": 2, "duration_s": ..., "scalar_plant_seconds_per_s": ..., "batch_over_scalar": ..., ...}

    python benchmarks/batch_speed.py
    python benchmarks/batch_speed.py --sizes 1000 --repeats 5 --threads 1

Sample output (2-core AMD EPYC VM at ~3.0 GHz, numba 0.68, OpenMP threading layer, machine quiet),
the N = 1000 line in full, then every line's figures (the last with --threads 1):

  {"name": "batch_speed", "trajectories": 1000, "plant_seconds_per_s": 2401.4, "ns_per_trajectory_substep": 41.6,
   "threads": 2, "duration_s": 1.0, "scalar_plant_seconds_per_s": 697.3, "batch_over_scalar": 3.44,
   "cold_plant_seconds_per_s": 1997.0, "rows_mb": 152.2, "bit_identical": true}

  N       threads  duration_s  plant-s/s  ns/traj-substep  scalar plant-s/s  batch/scalar  cold plant-s/s
  1       2        1.0         1015.4     98.5             673.5             1.51          712.3
  100     2        1.0         2426.1     41.2             686.2             3.54          1644.6
  1000    2        1.0         2401.4     41.6             697.3             3.44          1997.0
  10000   2        0.656       2365.5     42.3             676.2             3.5           1977.3
  1000    1        1.0         1232.7     81.1             703.2             1.75          1232.7

N = 10000 runs 0.656 s (its line's note: the rows stay within 1 GB, 999 MB).

What bounds it. A sub-step of case 1 (paper plant, ABLF, a hold phase) is about 154
floating-point operations, counted from emulator/model/compiled.py and controller/compiled.py: RK4 101
(4 derivative evaluations of 18 each, plus 29 for the stages and the sum), the law 49, the time
and the period integrator 4; 4 of them divisions (h / 6, z1 / gap, f / J, u / g), plus 4 libm cos
calls (3 distinct arguments: LLVM merges the two at t + h/2) and about 30 comparisons; the
realistic plant (stiction, preload band, end stops, supply) is about 185. That is ~2 GFLOP/s per
core: the kernel is bound by latency, not by throughput. Each sub-step is one dependency chain,
state -> law (two dependent 13-cycle divisions) -> four RK4 stages, each waiting for the one
before -> state, about 200 cycles (~70 ns at 3 GHz); one thread measures 76-83 ns a sub-step.
Evidence: replacing cos by a multiply does not change the time (the cos calls run in the
chain's shadow); interleaving two trajectories call by call gains 8 % (the core's reorder window
holds less than one sub-step); two threads give 1.9x. With one trajectory per prange iteration
and the kernels' own operation order, 2 cores give ~40 ns per trajectory-sub-step, ~2 400
plant-seconds per second; the issue's 24 ns (4 000) would need two or more trajectories
interleaved instruction by instruction, i.e. the law and RK4 rewritten lane-wise over a block of
trajectories (the same IEEE operations per lane, so still bit-identical; not done here). On a
loaded machine (another process on one core) the batch drops to about one core's speed.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from controller.params import ControllerParams, load_controller_params  # noqa: E402
from emulator.scenario import Scenario, load_scenario  # noqa: E402
from hil.offline.batch import ROW_BYTES, simulate_batch  # noqa: E402
from hil.offline.simulate import simulate  # noqa: E402

SIZES = (1, 100, 1000, 10000)


def drawn_cases(n: int, duration_s: float, seed: int) -> list[tuple[Scenario, ControllerParams]]:
    """case1 with every plant parameter times a factor drawn uniformly in [0.8, 1.2]."""
    path = ROOT / "scenarios" / "case1.yaml"
    scenario, params = load_scenario(path, duration_s=duration_s), load_controller_params(path)
    rng = np.random.default_rng(seed)
    names = [f.name for f in fields(scenario.plant.params)]
    cases = []
    for factors in rng.uniform(0.8, 1.2, (n, len(names))):
        drawn = {name: getattr(scenario.plant.params, name) * float(f) for name, f in zip(names, factors, strict=True)}
        plant = replace(scenario.plant.params, **drawn)
        cases.append((replace(scenario, plant=replace(scenario.plant, params=plant)), params))
    return cases


def bench(n: int, repeats: int, rows_bytes: float, seed: int) -> dict[str, object]:
    full = load_scenario(ROOT / "scenarios" / "case1.yaml")
    ticks_allowed = int(rows_bytes // (n * ROW_BYTES)) - 1
    duration_s = min(full.duration_s, ticks_allowed * full.control_period_s)
    cases = drawn_cases(n, duration_s, seed)
    scenario = cases[0][0]
    substeps_total = n * scenario.ticks * scenario.substeps
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        results = simulate_batch(cases)
        walls.append(time.perf_counter() - start)
        if repeats > 1 and len(walls) < repeats:
            del results  # the next call allocates its rows anew, as a sweep's next batch would
    scalar_s = 0.0
    for result, (s, p) in zip(results, cases, strict=True):
        start = time.perf_counter()
        scalar = simulate(s, p)
        scalar_s += time.perf_counter() - start
        same = np.array_equal(result.trace.data.view(np.uint64), scalar.trace.data.view(np.uint64))
        if not same or (result.barrier_exits, result.abort) != (scalar.barrier_exits, scalar.abort):
            raise SystemExit(f"N={n}: a batch trajectory differs from its scalar run")
    if results[0].engine != "compiled":
        raise SystemExit(f"the compiled path did not run: {results[0].engine_note}")
    best = min(walls)
    line: dict[str, object] = {
        "name": "batch_speed", "trajectories": n,
        "plant_seconds_per_s": round(n * duration_s / best, 1),
        "ns_per_trajectory_substep": round(best / substeps_total * 1e9, 1),
        "threads": numba.get_num_threads(), "duration_s": round(duration_s, 6),
        "scalar_plant_seconds_per_s": round(n * duration_s / scalar_s, 1),
        "batch_over_scalar": round(scalar_s / best, 2),
        "cold_plant_seconds_per_s": round(n * duration_s / walls[0], 1),
        "rows_mb": round(n * (scenario.ticks + 1) * ROW_BYTES / 1e6, 1),
        "bit_identical": True,
    }  # fmt: skip
    if duration_s < full.duration_s:
        line["note"] = f"duration shortened from {full.duration_s:g} s: the rows stay within {rows_bytes / 1e9:g} GB"
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="trajectory counts, comma-separated")
    parser.add_argument("--repeats", type=int, default=3, help="batch calls per size (best kept)")
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: every core)")
    parser.add_argument("--rows-gb", type=float, default=1.0, help="at most this much trace memory per call")
    parser.add_argument("--seed", type=int, default=0)
    add_results_argument(parser, "batch_speed")
    args = parser.parse_args()
    results = Results("batch_speed", args.results, options_of(args))
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    path = ROOT / "scenarios" / "case1.yaml"
    warm = load_scenario(path, duration_s=0.01), load_controller_params(path)
    simulate_batch([warm]), simulate(*warm)  # compile or load both kernels outside the timing
    for n in map(int, args.sizes.split(",")):
        results.emit(bench(n, args.repeats, args.rows_gb * 1e9, args.seed))
    results.write()


if __name__ == "__main__":
    main()
