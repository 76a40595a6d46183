"""`simulate` speed: the compiled kernel beside the pure-Python reference path, in one run.

A script, not a test: the machines are shared and noisy, so the figures are compared within
one run (the two paths alternate, best of ``--repeats`` each). Prints one JSON object per line:

  {"name": "simulate_speed", "case": "case1", "engine": "compiled", "realtime_factor": ..., ...}
  {"name": "simulate_speed", "case": "case1", "engine": "reference", "realtime_factor": ..., ...}
  {"name": "simulate_speedup", "case": "case1", "compiled_over_reference": ...}
  {"name": "simulate_compile_s", "first_call_s": ..., "cached_call_s": ..., "import_s": ...}

Every timed compiled run is checked bit for bit against the reference run's trace. The
compile figures come from fresh processes on an empty ``NUMBA_CACHE_DIR``: the first
compiles and writes the cache, the second loads it.

    python benchmarks/simulate_speed.py
    python benchmarks/simulate_speed.py --repeats 5 --cases case1,realistic/case3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller.params import load_controller_params  # noqa: E402
from emulator.scenario import load_scenario  # noqa: E402
from hil.offline.simulate import SimulationResult, simulate  # noqa: E402

CASES = ("case1", "case2", "case3")

#: Run in a fresh process: import time, then the first simulate call (compile or cache load).
_FIRST_CALL = """
import json, time
start = time.perf_counter()
from tests.conftest import case
from hil.offline.simulate import simulate
imported = time.perf_counter()
scenario, params = case("case1")
result = simulate(scenario, params)
print(json.dumps({"engine": result.engine, "import_s": imported - start, "call_s": time.perf_counter() - imported}))
"""


def timed(scenario: object, params: object, *, reference: bool) -> tuple[float, SimulationResult]:
    start = time.perf_counter()
    result = simulate(scenario, params, reference=reference)  # type: ignore[arg-type]
    return time.perf_counter() - start, result


def bench_case(name: str, repeats: int) -> list[dict[str, object]]:
    path = ROOT / "scenarios" / f"{name}.yaml"
    scenario, params = load_scenario(path), load_controller_params(path)
    simulate(scenario, params)  # compile or load the kernel outside the timing
    best = {"compiled": float("inf"), "reference": float("inf")}
    for _ in range(repeats):
        slow_s, slow = timed(scenario, params, reference=True)
        fast_s, fast = timed(scenario, params, reference=False)
        if fast.engine != "compiled":
            raise SystemExit(f"the compiled path did not run: {fast.engine_note}")
        if not np.array_equal(fast.trace.data.view(np.uint64), slow.trace.data.view(np.uint64)):
            raise SystemExit(f"{name}: the compiled trace differs from the reference")
        best["compiled"], best["reference"] = min(best["compiled"], fast_s), min(best["reference"], slow_s)
    steps = scenario.ticks * scenario.substeps
    lines: list[dict[str, object]] = [
        {"name": "simulate_speed", "case": name, "engine": engine, "realtime_factor": round(scenario.duration_s / s, 1),
         "law_evaluations_per_s": round(steps / s), "us_per_substep": round(s / steps * 1e6, 3)}
        for engine, s in best.items()
    ]  # fmt: skip
    speedup = round(best["reference"] / best["compiled"])
    lines.append({"name": "simulate_speedup", "case": name, "compiled_over_reference": speedup})
    return lines


def bench_compile() -> dict[str, object]:
    """The first call in a fresh process with an empty cache (compiles), then again (loads the cache)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        runs = []
        for _ in range(2):
            done = subprocess.run(
                [sys.executable, "-c", _FIRST_CALL], cwd=ROOT, env=env, capture_output=True, text=True, check=True
            )
            runs.append(json.loads(done.stdout))
    first, cached = runs
    return {"name": "simulate_compile_s", "first_call_s": round(first["call_s"], 2),
            "cached_call_s": round(cached["call_s"], 2), "import_s": round(cached["import_s"], 2),
            "engine": cached["engine"]}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each path per case (best kept)")
    parser.add_argument("--cases", default=",".join(CASES), help="scenario names under scenarios/, comma-separated")
    parser.add_argument("--skip-compile", action="store_true", help="skip the fresh-process compile/cache figures")
    add_results_argument(parser, "simulate_speed")
    args = parser.parse_args()
    results = Results("simulate_speed", args.results, options_of(args))
    for name in args.cases.split(","):
        for line in bench_case(name, args.repeats):
            results.emit(line)
    if not args.skip_compile:
        results.emit(bench_compile())
    results.write()


if __name__ == "__main__":
    main()
