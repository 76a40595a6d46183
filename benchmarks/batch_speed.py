"""`simulate_batch` speed: N trajectories of case 1 in one call, beside the scalar `simulate` in a loop.

A script, not a test: the machines are shared and noisy, so the batch, the batch kernel of
``--baseline`` (the one before lanes, git revision 5cf2782: one trajectory per ``prange``
iteration) and the loop run in one process, on the same cases, and each is the best of
``--repeats`` calls (the two kernels' calls alternate, today's first and last; the first call is
also reported as ``cold_plant_seconds_per_s``: it touches fresh memory, whose first page faults
are slow on a VM). ``over_baseline`` is the ratio of the two kernels' bests. Each case is
scenarios/case1.yaml with every plant parameter drawn within +-20 % (seeded). Every batch
trajectory is checked bit for bit against its scalar run, and the baseline's against today's.
The rows of one call take N x (ticks + 1) x 152 bytes; for large N the duration is shortened
so that they stay within ``--rows-gb`` (1 GB: the process stays under ~2 GB), and the line
says so. ``plant_seconds_per_s_per_core`` divides by the threads (at most the usable cores).
Prints one JSON object per N:

  {"name": "batch_speed", "trajectories": N, "plant_seconds_per_s": ..., "plant_seconds_per_s_per_core": ...,
   "ns_per_trajectory_substep": ..., "threads": 2, "lanes": 16, "duration_s": ..., "scalar_plant_seconds_per_s": ...,
   "batch_over_scalar": ..., ..., "baseline": "5cf2782", "baseline_plant_seconds_per_s": ..., "over_baseline": ...}

    python benchmarks/batch_speed.py
    python benchmarks/batch_speed.py --sizes 1000 --repeats 5 --threads 1 --baseline none

docs/benchmarks/batch_speed.json holds the last full run, and docs/performance.md says what bounds
the kernel.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
import types
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from controller import compiled as law_kernels  # noqa: E402
from controller.params import ControllerParams, load_controller_params  # noqa: E402
from emulator.model import compiled as plant_kernels  # noqa: E402
from emulator.scenario import Scenario, load_scenario  # noqa: E402
from etcs_common.jit import usable_cores  # noqa: E402

# _lane_law, _lane_plant: names law_lanes and plant_lanes read, bound to their inlined forms in kernel_namespace()
from hil.offline.batch import (  # noqa: E402
    LANES,
    ROW_BYTES,
    _lane_law,
    _lane_plant,
    kernel_namespace,
    simulate_batch,
    with_globals,
)  # fmt: skip
from hil.offline.simulate import simulate  # noqa: E402

SIZES = (1, 100, 1000, 10000)
#: The batch kernel before lanes (one trajectory per prange iteration): ``--baseline``'s default.
BASELINE = "5cf2782"


def baseline_module(revision: str) -> types.ModuleType:
    """hil/offline/batch.py as it was at ``revision`` (git), imported beside today's: the kernel to compare with.

    Compiled afresh in each run (some 30-60 s), not loaded from numba's disk cache: loaded from there, this
    module's kernel (a file outside the package) ran at half its speed (480 against 1 070 plant-s/s on one
    thread, measured in turn), while today's kernel, cached or not, runs as fast.
    """
    source = subprocess.run(
        ["git", "show", f"{revision}:hil/offline/batch.py"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    today = ("substep_at", "rk4_step_at", "derivatives_at", "disturbance_cosine")
    path = Path(tempfile.gettempdir()) / f"etcs_hil_batch_{revision}.py"
    if not path.exists() or path.read_text() != source:
        path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"etcs_hil_batch_{revision}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    # Its kernel inlines the plant's kernels it calls by name; today ``substep`` and ``rk4_step`` call the
    # ``*_at`` forms the lanes share (the same arithmetic), which it must inline too to run as it did then.
    plant = module.INLINED["emulator.model.compiled"]
    module.INLINED["emulator.model.compiled"] = (*plant, *(name for name in today if name not in plant))
    module._parallel = numba.njit(parallel=True)  # no disk cache: see above
    return module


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


def best_of(batch: Any, cases: list[tuple[Scenario, ControllerParams]], repeats: int) -> tuple[list[float], Any]:
    """The wall times of ``repeats`` calls of ``batch(cases)``, and the last call's results."""
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        results = batch(cases)
        walls.append(time.perf_counter() - start)
        if len(walls) < repeats:
            del results  # the next call allocates its rows anew, as a sweep's next batch would
    return walls, results


def bench(n: int, repeats: int, rows_bytes: float, seed: int, baseline: types.ModuleType | None) -> dict[str, object]:
    full = load_scenario(ROOT / "scenarios" / "case1.yaml")
    ticks_allowed = int(rows_bytes // (n * ROW_BYTES)) - 1
    duration_s = min(full.duration_s, ticks_allowed * full.control_period_s)
    cases = drawn_cases(n, duration_s, seed)
    scenario = cases[0][0]
    substeps_total = n * scenario.ticks * scenario.substeps
    walls, results = best_of(simulate_batch, cases, 1)
    old_walls: list[float] = []
    for _ in range(repeats - 1 if baseline is None else repeats):
        if baseline is not None:  # the old kernel on the same cases, alternating with today's: the ratio of the bests
            del results
            more, old = best_of(baseline.simulate_batch, cases, 1)
            old_walls += more
            del old
        more, results = best_of(simulate_batch, cases, 1)
        walls += more
    if baseline is not None:
        for result, before in zip(baseline.simulate_batch(cases[:64]), results, strict=False):
            if not np.array_equal(result.trace.data.view(np.uint64), before.trace.data.view(np.uint64)):
                raise SystemExit(f"N={n}: the baseline kernel's trajectory differs from today's")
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
    threads = numba.get_num_threads()
    line: dict[str, object] = {
        "name": "batch_speed", "trajectories": n,
        "plant_seconds_per_s": round(n * duration_s / best, 1),
        "plant_seconds_per_s_per_core": round(n * duration_s / best / min(threads, usable_cores()), 1),
        "ns_per_trajectory_substep": round(best / substeps_total * 1e9, 1),
        "threads": threads, "lanes": LANES, "duration_s": round(duration_s, 6),
        "scalar_plant_seconds_per_s": round(n * duration_s / scalar_s, 1),
        "batch_over_scalar": round(scalar_s / best, 2),
        "cold_plant_seconds_per_s": round(n * duration_s / walls[0], 1),
        "rows_mb": round(n * (scenario.ticks + 1) * ROW_BYTES / 1e6, 1),
        "bit_identical": True,
    }  # fmt: skip
    if old_walls:
        line["baseline"] = baseline.__name__.rsplit("_", 1)[-1] if baseline is not None else ""
        line["baseline_plant_seconds_per_s"] = round(n * duration_s / min(old_walls), 1)
        line["over_baseline"] = round(min(old_walls) / best, 2)
    if duration_s < full.duration_s:
        line["note"] = f"duration shortened from {full.duration_s:g} s: the rows stay within {rows_bytes / 1e9:g} GB"
    return line


def law_lanes(
    lc: np.ndarray, thetas: np.ndarray, omegas: np.ndarray, references: np.ndarray, law_state: np.ndarray,
    exits: np.ndarray, voltage: np.ndarray, h: float,
) -> None:  # fmt: skip
    """The law's part of a block's sub-step in ``_advance_block``, once a row: each lane's law_step in turn,
    at the angle, rate and reference of that lane's row (real trajectories: the law's branches go as they go)."""
    for row in range(thetas.shape[0]):
        r = references[row]
        ref = (r[0], r[1], r[2], r[3], r[4], r[5], r[6])
        for k in range(LANES):
            state = (law_state[0, k], law_state[1, k], exits[k], law_state[2, k])
            out, state = law_kernels.law_step(_lane_law(lc, k), thetas[row, k], omegas[row, k], ref, state, h)
            law_state[0, k], law_state[1, k], exits[k], law_state[2, k] = state
            voltage[k] = out[0]


def plant_lanes(
    pc: np.ndarray, cosines: np.ndarray, theta: np.ndarray, omega: np.ndarray, voltage: np.ndarray, h: float,
    rounds: int,
) -> None:  # fmt: skip
    """The plant's part of a block's sub-step in ``_advance_block``, ``rounds`` times: substep_at over the lanes."""
    for _ in range(rounds):
        for k in range(LANES):
            theta_next, omega_next, _, _, _ = plant_kernels.substep_at(
                _lane_plant(pc, k), (cosines[0, k], cosines[1, k], cosines[2, k]), theta[k], omega[k], voltage[k], h
            )  # fmt: skip
            theta[k], omega[k] = theta_next, omega_next


def parts(seed: int, rounds: int = 20_000) -> dict[str, object]:
    """What a trajectory's sub-step costs in the batch kernel's two parts, on one core, per lane.

    The two loops of ``_advance_block`` (hil/offline/batch.py), compiled on the batch kernel's own namespace
    (the same inlined law and plant kernels, numba's Python error model), on a block of LANES drawn plants of
    case 1: the law of each lane in turn, at the states of the block's own trajectories (their trace rows,
    so its branches are taken as in the run), and the plant's RK4 sub-step of every lane (vectorised, no
    branch). Beside them, what 4 000 plant-seconds per second per core leaves for all of a sub-step.
    """
    namespace = kernel_namespace()
    law = numba.njit(error_model="python")(with_globals(law_lanes, namespace))
    plant = numba.njit(error_model="python")(with_globals(plant_lanes, namespace))
    cases = drawn_cases(LANES, 1.0, seed)
    scenario, controller = cases[0]
    h = float(scenario.step_s)
    pc = np.ascontiguousarray(np.stack([plant_kernels.packed_constants(s.plant_model()) for s, _ in cases], axis=1))
    lc = np.ascontiguousarray(np.stack([law_kernels.packed_law_constants(c) for _, c in cases], axis=1))
    traces = [simulate(s, c).trace for s, c in cases]
    rows = min(len(trace) for trace in traces)
    thetas = np.ascontiguousarray(np.stack([trace["theta"][:rows] for trace in traces], axis=1))
    omegas = np.ascontiguousarray(np.stack([trace["omega"][:rows] for trace in traces], axis=1))
    table = plant_kernels.phase_table(scenario)
    references = np.array([plant_kernels.reference(table, float(t)) for t in traces[0]["t"][:rows]])
    rng = np.random.default_rng(seed)
    timings = {}
    for name in ("law", "plant"):
        best = float("inf")
        for _ in range(8):  # the first call compiles
            voltage = rng.uniform(-1.0, 1.0, LANES)
            law_state, exits = np.zeros((3, LANES)), np.zeros(LANES, dtype=np.int64)
            law_state[2] = np.nan  # no observer state yet, as laws.initial_state
            start = time.perf_counter()
            if name == "law":
                passes = max(1, rounds // rows)
                for _ in range(passes):
                    law(lc, thetas, omegas, references, law_state, exits, voltage, h)
                evaluations = passes * rows * LANES
            else:
                theta, omega = thetas[rows // 2].copy(), omegas[rows // 2].copy()
                plant(pc, np.cos(rng.uniform(0.0, 6.0, (3, LANES))), theta, omega, voltage, h, rounds)
                evaluations = rounds * LANES
            best = min(best, (time.perf_counter() - start) / evaluations)
        timings[name] = best * 1e9
    budget = 1e9 / (4000 / h)  # 4 000 plant-s/s per core: 1 / h sub-steps each
    return {
        "name": "batch_parts", "lanes": LANES, "law": controller.law, "step_s": h,
        "law_ns_per_lane": round(timings["law"], 1), "plant_substep_ns_per_lane": round(timings["plant"], 1),
        "budget_ns_per_lane_at_4000_per_core": round(budget, 1),
        "law_share_of_budget": round(timings["law"] / budget, 2),
    }  # fmt: skip


#: Trajectories of the cores record: the size the goal is stated at.
CORES_TRAJECTORIES = 1000


def worker(barrier: Path, index: int, calls: int, seed: int) -> None:
    """One of two single-thread processes timed side by side: warm up, say so, wait for the other, time, print."""
    numba.set_num_threads(1)
    cases = drawn_cases(CORES_TRAJECTORIES, 1.0, seed)
    best_of(simulate_batch, cases[:LANES], 1)  # the kernel loaded, the first pages touched
    (barrier / f"ready-{index}").touch()
    while not all((barrier / f"ready-{other}").exists() for other in (0, 1)):
        time.sleep(0.001)
    walls, _ = best_of(simulate_batch, cases, calls)
    print(json.dumps({"walls": walls}))


def cores(seed: int, calls: int = 5) -> dict[str, object]:
    """The kernel on one core alone, on both (two threads), and as two single-thread processes side by side,
    each the best of ``calls`` calls (the least disturbed, as in :func:`bench`).

    The last says what the machine's cores give when both compute: each process alone on its core, no thread
    of numba's shared, started together (a barrier after warm-up) on the same work. If the two processes slow
    each other as much as two threads do, the cores share the hardware's throughput (a VM's vCPUs on one
    physical core's threads, or memory), and that, not the kernel, sets the figure per core when both run.
    """
    cases = drawn_cases(CORES_TRAJECTORIES, 1.0, seed)
    threads = numba.get_num_threads()
    rates: dict[str, float] = {}
    for name, count in (("one_thread", 1), ("two_threads", 2)):
        numba.set_num_threads(min(count, threads))
        rates[name] = CORES_TRAJECTORIES / min(best_of(simulate_batch, cases, calls)[0])
    numba.set_num_threads(threads)
    with tempfile.TemporaryDirectory(prefix="etcs-bench-") as barrier:
        argv = [sys.executable, __file__, "--worker", barrier, "--repeats", str(calls), "--seed", str(seed)]
        processes = [
            subprocess.Popen([*argv, "--worker-index", str(index)], stdout=subprocess.PIPE, text=True)
            for index in (0, 1)
        ]
        outputs = [process.communicate()[0] for process in processes]
    if any(process.returncode for process in processes):
        raise SystemExit("a side-by-side worker failed")
    side_by_side = [CORES_TRAJECTORIES / min(json.loads(out)["walls"]) for out in outputs]
    return {
        "name": "batch_cores", "trajectories": CORES_TRAJECTORIES, "statistic": f"best of {calls}",
        "one_thread_plant_seconds_per_s": round(rates["one_thread"], 1),
        "two_threads_plant_seconds_per_s": round(rates["two_threads"], 1),
        "two_threads_per_core": round(rates["two_threads"] / 2, 1),
        "side_by_side_per_process": [round(rate, 1) for rate in side_by_side],
        "side_by_side_over_alone": round(float(np.mean(side_by_side)) / rates["one_thread"], 2),
        "two_threads_over_alone": round(rates["two_threads"] / 2 / rates["one_thread"], 2),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default=",".join(map(str, SIZES)), help="trajectory counts, comma-separated")
    parser.add_argument("--repeats", type=int, default=3, help="batch calls per size (best kept)")
    parser.add_argument("--threads", type=int, default=None, help="numba threads (default: every core)")
    parser.add_argument("--rows-gb", type=float, default=1.0, help="at most this much trace memory per call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--baseline", default=BASELINE,
        help=f"also time the batch kernel of this git revision, in the same run (default {BASELINE}, the kernel "
        "before lanes; 'none' skips it)",
    )  # fmt: skip
    parser.add_argument("--no-cores", action="store_true", help="skip the one core / both cores record")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)  # a side-by-side process (cores())
    parser.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    add_results_argument(parser, "batch_speed")
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.worker, args.worker_index, args.repeats, args.seed)
        return
    results = Results("batch_speed", args.results, options_of(args))
    if args.threads is not None:
        numba.set_num_threads(args.threads)
    path = ROOT / "scenarios" / "case1.yaml"
    warm = load_scenario(path, duration_s=0.01), load_controller_params(path)
    baseline = None if args.baseline == "none" else baseline_module(args.baseline)
    simulate_batch([warm]), simulate(*warm)  # compile or load the kernels outside the timing
    if baseline is not None:
        baseline.simulate_batch([warm])
    for n in map(int, args.sizes.split(",")):
        results.emit(bench(n, args.repeats, args.rows_gb * 1e9, args.seed, baseline))
    results.emit(parts(args.seed))
    if not args.no_cores and usable_cores() >= 2:
        results.emit(cores(args.seed))
    results.write()


if __name__ == "__main__":
    main()
