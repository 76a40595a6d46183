"""Many offline simulations at once: one parallel numba kernel per group of trajectories.

A parameter sweep or a Monte-Carlo study runs one drive cycle on thousands of plants and
controllers. :func:`simulate_batch` gives, for each case, exactly what
:func:`hil.offline.simulate.simulate` gives (the same trace bit for bit, barrier exits, completion and
abort), with the trajectories in blocks of :data:`LANES` side by side over the cores (``numba.prange``,
one block per iteration).

Bit for bit, because each lane of a block makes the scalar kernel's calls (``run_periods`` in
:func:`hil.offline.simulate._build_kernel`) in the same order, on the same kernels of
:mod:`emulator.model.compiled` and :mod:`controller.compiled`: no fast-math, no reduction across
trajectories. What differs is not the arithmetic:

* the kernels are the same Python functions compiled again with numba's ``inline="always"``
  (:func:`inlined`): called as separate functions, passing their constants cost as much as
  the sums themselves;
* the lanes go through a sub-step together (:func:`_advance_block`): the law of each lane, then
  the plant's ``substep_at`` of every lane in one loop with no branch in its body, which LLVM
  vectorises (AVX2: 4 float64 a vector, AVX-512: 8); a lane whose trajectory is over is computed along and
  its result dropped by a select;
* the disturbance's cosines, a function of (frequency, phase, t) alone, are evaluated once per
  sub-step for lanes that share them (``disturbance_cosine``, which ``substep`` calls itself);
  trajectories are sorted by law and disturbance within a group so that alike ones share a block
  (each result goes back where it was asked);
* the reference is a function of the phase table and t alone, so a group evaluates it once
  per sub-step time (for ``chunk`` ticks at a time) and every trajectory reads that value, the
  one its own call would return;
* the block's loop is a function of its own (:func:`_advance_block`) with numba's Python error
  model stated: a zero divisor raises, as in the scalar kernel, where a ``prange`` body would
  give inf. numba turns the exception into a SystemError; that group then runs through
  ``simulate``, which raises it as the scalar loop would.

Speed: ``benchmarks/batch_speed.py`` measures it against the kernel before lanes (one trajectory
per ``prange`` iteration) in the same run, and docs/performance.md says what bounds it.

The scalar kernel's chunking only passes the state through Python floats between calls,
which changes no bit, so one call per group does the same arithmetic.

Groups: trajectories share a kernel call when their timing and drive cycle agree (ticks,
sub-steps, step, period, phase table); plant, realism, disturbance, initial state, law and
gains may differ within one. Memory: a group holds one row array of (trajectories, ticks + 1,
19) float64, :data:`ROW_BYTES` = 152 bytes a row: 1 000 trajectories of 1 s at 1 ms are
152 MB, 10 000 are 1.52 GB. Besides it, a few numbers per trajectory and one reference
table of :data:`REFERENCE_TABLE_SUBSTEPS` x 7 float64 (229 kB); nothing else grows with the
run. Each result's trace is a view into its group's array (no copy), which lives as long as
any of them.

``stop``: a group runs in kernel calls of about :data:`SEGMENT_PERIODS` trajectory-periods, and
``stop`` is asked between them; once it says so, :class:`BatchStopped` is raised (a batch cut
short is not a result). The state passes between calls in the kernel's own arrays, so the
segments change no bit. :func:`prepare` compiles (or loads) the kernel without running it.
"""

from __future__ import annotations

import functools
import math
import struct
import types
from collections.abc import Callable, Sequence
from typing import Any, TypeVar, cast

import numpy as np

import hil.offline.simulate
from controller import laws
from controller.params import ControllerParams
from emulator.scenario import Scenario
from emulator.trace import COLUMNS, Trace
from etcs_common.errors import Abort
from hil.offline.simulate import SimulationResult, simulate, simulate_reference

try:
    from numba import get_num_threads, prange, set_num_threads

    from controller import compiled as law_kernels
    from emulator.model import compiled as plant_kernels
    from hil.offline import kernel_row

    #: Where the disturbance's angular frequency and phase stand in a plant's packed constants.
    _FREQUENCY, _PHASE = (
        plant_kernels.PlantConstants._fields.index(name)
        for name in ("disturbance_angular_frequency", "disturbance_phase")
    )
except ImportError:  # no numba: hil.offline.simulate.NUMBA_MISSING says so, and the batch loops over the reference path
    pass

F = TypeVar("F", bound=Callable[..., Any])

#: Bytes of one trace row (19 float64 columns): a group needs trajectories x (ticks + 1) x this.
ROW_BYTES = len(COLUMNS) * 8
#: Sub-steps whose references the kernel holds at once (7 float64 each: 229 kB, inside a core's L2).
REFERENCE_TABLE_SUBSTEPS = 4096
#: Trajectory-periods per kernel call: between calls ``stop`` is asked, so a signal waits for one
#: call at most (some 0.1-0.5 s on this 2-core machine); next to that much work a call costs nothing.
SEGMENT_PERIODS = 250_000


class BatchStopped(Exception):  # noqa: N818 (it is no error: what was asked for)
    """``stop`` said so before every trajectory of the batch reached its end."""


def simulate_batch(
    cases: Sequence[tuple[Scenario, ControllerParams]], *, reference: bool = False,
    stop: Callable[[], bool] | None = None,
) -> list[SimulationResult]:  # fmt: skip
    """``[simulate(scenario, controller) for scenario, controller in cases]``, computed in parallel.

    ``reference=True`` (or no numba) loops over :func:`hil.offline.simulate.simulate_reference` instead.
    ``stop`` is asked between kernel calls (and between trajectories on the reference path): when it
    says so, :class:`BatchStopped` is raised.
    """
    if reference:
        return _reference_batch(cases, stop)
    kernel, note = (None, hil.offline.simulate.NUMBA_MISSING) if hil.offline.simulate.NUMBA_MISSING else _batch_kernel()
    if any(scenario.stimulus for scenario, _ in cases):
        kernel, note = None, hil.offline.simulate.STIMULUS_NOTE
    if kernel is not None:
        try:
            return _simulate_compiled(kernel, cases, stop)
        except Exception as error:  # numba's own errors (a compiler that cannot build the kernel here)
            if not hil.offline.simulate._is_numba_error(error):
                raise
            note = f"the compiled kernel could not be built: {type(error).__name__}: {str(error)[:200]}"
    return [
        SimulationResult(r.trace, r.barrier_exits, r.completed, r.abort, engine="reference", engine_note=note)
        for r in _reference_batch(cases, stop)
    ]


def _reference_batch(
    cases: Sequence[tuple[Scenario, ControllerParams]], stop: Callable[[], bool] | None
) -> list[SimulationResult]:
    results = []
    for scenario, controller in cases:
        if stop is not None and stop():
            raise BatchStopped
        results.append(simulate_reference(scenario, controller))
    return results


def prepare(case: tuple[Scenario, ControllerParams]) -> None:
    """Compile the batch kernel for the argument types of ``case`` (or load it from numba's cache), running nothing.

    A cold compile takes 10-50 s: a caller that must stay responsive to signals while it runs
    (a sweep) does it before its run starts, where a signal ends the command at once.
    """
    kernel, _ = (None, "") if hil.offline.simulate.NUMBA_MISSING else _batch_kernel()
    if kernel is None:
        return
    import numba

    arguments, _ = _pack_group([case], [0])
    try:
        kernel.compile(tuple(numba.typeof(argument) for argument in arguments))
    except Exception as error:  # a compiler that cannot build it here: simulate_batch says so when it runs
        if not hil.offline.simulate._is_numba_error(error):
            raise


def group_key(scenario: Scenario, phases: Any) -> tuple[bytes, ...]:
    """What trajectories of one kernel call must share: timing and drive cycle, by their exact bits."""
    timing = struct.pack(
        "<dqdq", scenario.control_period_s, scenario.substeps, scenario.step_s, scenario.ticks
    )  # the kernel's own numbers, as _simulate_compiled passes them
    return timing, phases.starts.tobytes(), phases.kinds.tobytes(), phases.values.tobytes()


def _pack_group(
    cases: Sequence[tuple[Scenario, ControllerParams]], members: Sequence[int]
) -> tuple[tuple[Any, ...], int]:
    """The kernel's arguments for the cases ``members`` (one group), as one call from tick 0 to the end; ticks."""
    first = cases[members[0]][0]
    period, substeps, h = float(first.control_period_s), int(first.substeps), float(first.step_s)
    ticks = first.ticks
    n = len(members)
    plants = np.empty((n, len(plant_kernels.PlantConstants._fields)))
    law_constants = np.empty((n, len(law_kernels.LawConstants._fields)))
    law_states = np.empty((n, 4))  # controller.compiled.packed_law_state
    initial = np.empty((n, 2))
    plant_rows: dict[tuple[int, int], np.ndarray] = {}  # cases often share a plant or a controller:
    law_rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # each is packed once (the objects outlive this)
    for row, index in enumerate(members):
        scenario, controller = cases[index]
        plant_key = (id(scenario.plant), id(scenario.disturbance))  # all that plant_model() reads
        if plant_key not in plant_rows:
            plant_rows[plant_key] = plant_kernels.packed_constants(scenario.plant_model())
        if id(controller) not in law_rows:
            law_rows[id(controller)] = (
                law_kernels.packed_law_constants(controller),
                law_kernels.packed_law_state(laws.initial_state(controller)),
            )
        plants[row] = plant_rows[plant_key]
        law_constants[row], law_states[row] = law_rows[id(controller)]
        initial[row] = scenario.initial_state.theta_rad, scenario.initial_state.omega_rad_s
    chunk = max(1, min(ticks + 1, REFERENCE_TABLE_SUBSTEPS // substeps))
    rows = np.empty((n, ticks + 1, len(COLUMNS)))  # pages are touched only as rows are written
    state = np.empty((n, 5))
    exits = np.empty(n, dtype=np.int64)
    written = np.empty(n, dtype=np.int64)
    diverged = np.empty(n, dtype=np.bool_)
    phases = plant_kernels.phase_table(first)
    return (
        plants, law_constants, law_states, initial, phases, period, substeps, h, ticks, chunk, 0, ticks + 1, rows,
        state, exits, written, diverged,
    ), ticks  # fmt: skip


#: Where the segment's first and end tick stand in the kernel's arguments (see :func:`_pack_group`).
_FIRST_TICK, _END_TICK = 10, 11


def _simulate_compiled(
    kernel: Any, cases: Sequence[tuple[Scenario, ControllerParams]], stop: Callable[[], bool] | None = None
) -> list[SimulationResult]:
    """Group the cases, run each group in kernel calls of SEGMENT_PERIODS, and put the results back in input order."""
    tables: dict[int, Any] = {}  # phase_table reads only scenario.phases: one table per distinct phases tuple
    groups: dict[tuple[bytes, ...], list[int]] = {}
    for index, (scenario, _) in enumerate(cases):
        table = tables.get(id(scenario.phases))
        if table is None:
            table = tables[id(scenario.phases)] = plant_kernels.phase_table(scenario)
        groups.setdefault(group_key(scenario, table), []).append(index)
    results: list[SimulationResult | None] = [None] * len(cases)
    for in_order in groups.values():
        # Lanes side by side: a block of one law takes its branches alike, and one disturbance (frequency and
        # phase) shares its cosines (_advance_block). Which row a case takes changes no bit of it.
        members = sorted(in_order, key=lambda index: _lane_order(*cases[index]))
        arguments, ticks = _pack_group(cases, members)
        period, chunk = arguments[5], arguments[9]
        rows, state, exits, written, diverged = arguments[12:]
        n = len(members)
        ticks_per_call = max(chunk, SEGMENT_PERIODS // n)
        threads = get_num_threads()
        # No more threads than trajectories: a thread with nothing to do still joins every chunk, and on a
        # loaded machine waits for its core (one trajectory on 2 threads took 23 ms a call here, on 1: 1 ms).
        set_num_threads(min(n, threads))
        stopped = False
        try:
            segment = list(arguments)
            for first_tick in range(0, ticks + 1, ticks_per_call):
                if stop is not None and stop():
                    stopped = True
                    break
                segment[_FIRST_TICK], segment[_END_TICK] = first_tick, min(first_tick + ticks_per_call, ticks + 1)
                kernel(*segment)
        except Exception as error:
            if hil.offline.simulate._is_numba_error(error):
                raise
            # Something raised in the kernel: a zero divisor (g = 0 built past the loader, or a barrier margin
            # so small that 1 - margin is 1, with z1 held on the barrier's edge). numba reports it from a
            # prange loop as a SystemError, the group's rows incomplete: the scalar path runs the group and
            # raises where it raises.
            for index in in_order:
                results[index] = simulate(*cases[index])
            continue
        finally:
            set_num_threads(threads)
        if stopped:
            raise BatchStopped
        for row, index in enumerate(members):
            count, lost = int(written[row]), bool(diverged[row])
            abort = None
            if lost:
                theta, omega = float(state[row, 0]), float(state[row, 1])
                abort = Abort.plant_diverged((count - 1) * period, period, theta, omega)
            completed = not lost and count == ticks + 1
            results[index] = SimulationResult(
                Trace(rows[row, :count]), int(exits[row]), completed, abort, engine="compiled"
            )
    return cast(list[SimulationResult], results)


def _lane_order(scenario: Scenario, controller: ControllerParams) -> tuple[str, str]:
    """Sorted by this, trajectories that branch alike and share their disturbance's cosines come side by side."""
    disturbance = scenario.disturbance
    return controller.law, struct.pack("<dd", disturbance.angular_frequency_rad_s, disturbance.phase_rad).hex()


def _parallel(function: F) -> F:
    """``numba.njit(cache=True, parallel=True)``, as :func:`etcs_common.jit.compiled` does the serial kernels."""
    import numba

    try:
        return cast(F, numba.njit(cache=True, parallel=True)(function))
    except RuntimeError:  # numba found no writable place for its cache (read-only install and home)
        return cast(F, numba.njit(parallel=True)(function))


@functools.cache
def _batch_kernel() -> tuple[Any, str]:
    """(the kernel, "") or (None, why the compiled path cannot run here)."""
    unwritten = kernel_row.unwritten_columns()
    if unwritten:
        return None, f"the compiled kernel writes no value for the trace's column(s) {', '.join(unwritten)}"
    # numba keys the cached batch kernel on this file only: what it calls enters the key through this
    # digest (as for the scalar kernel of hil.offline.simulate).
    return _build_kernel(kernel_row.callees_digest((plant_kernels, law_kernels))), ""


#: The kernels :func:`inlined` copies (the hot path of a sub-step); the small ones they call stay
#: calls, which LLVM inlines itself. Inlining every kernel was no faster and took 2.4 times as long
#: to compile; as it is, the first call in a fresh checkout compiles for 10-16 s, later ones load it.
INLINED: dict[str, tuple[str, ...]] = {
    "emulator.model.compiled": (
        "reference", "substep_at", "rk4_step_at", "derivatives_at", "disturbance_cosine", "applied_voltage",
        "apply_end_stops", "on_end_stop", "clip", "sign",
    ),
    "controller.compiled": ("law_step", "_backstepping", "_pid", "unpack_law_constants", "unpack_law_state"),
}  # fmt: skip


def inlined(module: types.ModuleType, names: Sequence[str]) -> types.ModuleType:
    """The module's kernels ``names`` compiled again from the very same functions, with ``inline="always"``.

    numba otherwise calls each kernel as a function of its own, passing the 24 plant constants
    and the law's 19 on every call: that marshalling, not the arithmetic, was half of a
    sub-step's time (137 ns against 70 ns, measured). Inlined at numba's IR level, the same
    operations run in the same order, in one function. The copies call one another (their
    globals are a copy of the module's, with the copies in it); the other kernels stay the
    module's own. Nothing of them is cached on its own: they exist only inside the batch kernel.
    """
    import numba

    namespace = dict(vars(module))
    copy = types.ModuleType(f"{module.__name__}.inlined", module.__doc__)
    for name, kernel in vars(module).items():
        if name in names:
            kernel = namespace[name] = numba.njit(inline="always")(with_globals(kernel.py_func, namespace))  # noqa: PLW2901
        setattr(copy, name, kernel)
    missing = set(names) - set(vars(copy))
    if missing:
        raise AttributeError(f"{module.__name__} has no kernel {sorted(missing)}")
    return copy


#: Trajectories advanced together through each sub-step (a block): the plant's sub-step over a block is one
#: loop over its lanes that LLVM turns into AVX2 vectors of 4 float64. 16, not 8: LLVM vectorises no loop of
#: fewer than 16 iterations that needs a run-time check that its arrays do not overlap.
LANES = 16
#: float64 lanes of an AVX2 vector.
_VECTOR = 4


def _lane_plant(v: np.ndarray, k: int) -> Any:
    """Lane k of a block's plant constants ``v`` (:func:`emulator.model.compiled.packed_constants`, one column a lane).

    :func:`emulator.model.compiled.unpack_constants` field for field (fields 15, 18 and 20 the flags;
    tests/test_batch.py checks the two agree), written on a 2-D array and a lane index: a view per lane
    would count references inside the lane loop, which LLVM then cannot vectorise.
    """
    return plant_kernels.PlantConstants(
        v[0, k], v[1, k], v[2, k], v[3, k], v[4, k], v[5, k], v[6, k], v[7, k], v[8, k], v[9, k], v[10, k], v[11, k],
        v[12, k], v[13, k], v[14, k], v[15, k] != 0.0, v[16, k], v[17, k], v[18, k] != 0.0, v[19, k],
        v[20, k] != 0.0, v[21, k], v[22, k], v[23, k],
    )  # fmt: skip


def _lane_law(v: np.ndarray, k: int) -> Any:
    """Lane k of a block's law constants ``v``: :func:`controller.compiled.unpack_law_constants` on column k."""
    return law_kernels.LawConstants(
        int(v[0, k]), v[1, k], v[2, k], v[3, k], v[4, k], v[5, k], v[6, k], v[7, k], v[8, k], v[9, k], v[10, k],
        v[11, k], v[12, k], v[13, k], v[14, k], v[15, k], v[16, k], v[17, k], v[18, k], v[19, k],
    )  # fmt: skip


def _advance_block(
    block: int, start: int, stop: int, plants: np.ndarray, law_constants: np.ndarray, refs: np.ndarray,
    period: float, substeps: int, h: float, ticks: int, rows: np.ndarray, state: np.ndarray,
    law_state_exits: np.ndarray, written: np.ndarray, diverged: np.ndarray,
) -> None:  # fmt: skip
    """Trajectories ``block * LANES`` on (LANES of them, fewer in the last block) from tick ``start`` to ``stop``.

    ``run_periods`` of hil.offline.simulate for each lane, statement for statement, the lanes side by side:
    at each sub-step the law of every lane (one lane after another: its branches and libm calls do not
    vectorise, but the lanes' independent chains overlap in the core), then the plant's
    :func:`emulator.model.compiled.substep_at` of every lane in one loop with no branch in its body,
    which LLVM vectorises: each lane's operations are its own IEEE operations, in its own order,
    whatever its neighbours do (no fast-math, no reduction across lanes). A lane whose trajectory is
    over (diverged, or a padding lane past the last trajectory) is computed along and its result
    thrown away (a select), so the loop keeps no branch.

    ``integrate_period`` with one request and no stuck plate is ``substep`` at ``t0 + 0 * h``, which is
    ``t0``, and ``substep`` is ``substep_at`` given ``disturbance_cosine`` at t, t + h/2 and t + h: the
    same arithmetic, with the three libm calls (which would keep the loop scalar: a call a lane) made
    before the loop, once for all the lanes whose disturbance's frequency and phase are equal.

    Compiled with numba's Python error model (see :func:`_build_kernel`): the law's zero divisor raises.
    ``state`` row i is (theta, omega, eta_hat, PID integral, ABLF-DOB's observer p) and
    ``law_state_exits`` the barrier exits: the state between chunks, exactly.
    """
    n = plants.shape[0]
    base = block * LANES
    width = min(LANES, n - base)
    # The plant's loop runs whole vectors (its padding lanes are dropped), or, under one vector's width, the
    # lanes there are (LLVM's scalar loop then runs them): a lone trajectory computes one lane, not LANES.
    vectors = width if width < _VECTOR else min(LANES, (width + _VECTOR - 1) // _VECTOR * _VECTOR)
    pc = np.empty((plants.shape[1], LANES))
    lc = np.empty((law_constants.shape[1], LANES))
    theta, omega, voltage, impact = np.empty(LANES), np.empty(LANES), np.empty(LANES), np.empty(LANES)
    theta0, omega0 = np.empty(LANES), np.empty(LANES)
    eta_hat, integral, observer_p = np.empty(LANES), np.empty(LANES), np.empty(LANES)
    exits = np.empty(LANES, dtype=np.int64)
    out0 = np.empty((4, LANES))
    cosines = np.empty((3, LANES))
    active = np.empty(LANES, dtype=np.bool_)
    shared = np.empty(LANES, dtype=np.int64)  # the first lane of the block whose disturbance cosines are this one's
    live = 0
    for k in range(LANES):
        i = base + k if k < width else base  # a padding lane computes lane 0's numbers, never kept
        for j in range(plants.shape[1]):
            pc[j, k] = plants[i, j]
        for j in range(law_constants.shape[1]):
            lc[j, k] = law_constants[i, j]
        theta[k], omega[k], eta_hat[k], integral[k], observer_p[k] = (
            state[i, 0], state[i, 1], state[i, 2], state[i, 3], state[i, 4]
        )  # fmt: skip
        exits[k] = law_state_exits[i]
        active[k] = k < width and not diverged[i]
        live += int(active[k])
        shared[k] = k
        for other in range(k):  # cos(w t + phase) with w and phase equal (==: +-0 give cos(+-0) = 1 alike) is equal
            if pc[_FREQUENCY, other] == pc[_FREQUENCY, k] and pc[_PHASE, other] == pc[_PHASE, k]:
                shared[k] = other
                break
    tick = start
    while tick < stop and live > 0:  # run_periods with end = ticks and final = True, statement for statement
        last = tick == ticks
        t_tick = tick * period
        r = refs[tick - start, 0]
        ref = (r[0], r[1], r[2], r[3], r[4], r[5], r[6])  # plant_kernels.reference(phases, t_tick)
        for k in range(width):
            if active[k]:
                theta0[k], omega0[k] = theta[k], omega[k]
                law_state = (eta_hat[k], integral[k], exits[k], observer_p[k])
                out, law_state = law_kernels.law_step(_lane_law(lc, k), theta[k], omega[k], ref, law_state, h)
                eta_hat[k], integral[k], exits[k], observer_p[k] = law_state
                out0[0, k], out0[1, k], out0[2, k], out0[3, k] = out
                voltage[k], impact[k] = out[0], 0.0
        if not last:
            for sub in range(substeps):
                t = t_tick + sub * h
                if sub > 0:
                    r = refs[tick - start, sub]
                    sub_ref = (r[0], r[1], r[2], r[3], r[4], r[5], r[6])  # plant_kernels.reference(phases, t)
                    for k in range(width):
                        if active[k]:
                            law_state = (eta_hat[k], integral[k], exits[k], observer_p[k])
                            sub_out, law_state = law_kernels.law_step(
                                _lane_law(lc, k), theta[k], omega[k], sub_ref, law_state, h
                            )
                            eta_hat[k], integral[k], exits[k], observer_p[k] = law_state
                            voltage[k] = sub_out[0]
                # substep's three libm calls, cos at t, t + h/2 and t + h, once per distinct disturbance in the block
                half = 0.5 * h
                for k in range(vectors):
                    if shared[k] == k:
                        plant = _lane_plant(pc, k)
                        cosines[0, k] = plant_kernels.disturbance_cosine(plant, t)
                        cosines[1, k] = plant_kernels.disturbance_cosine(plant, t + half)
                        cosines[2, k] = plant_kernels.disturbance_cosine(plant, t + h)
                    else:
                        cosines[0, k], cosines[1, k], cosines[2, k] = (
                            cosines[0, shared[k]], cosines[1, shared[k]], cosines[2, shared[k]]
                        )  # fmt: skip
                for k in range(vectors):  # the vectorised loop: every lane, selects instead of branches
                    theta_next, omega_next, _, hit, _ = plant_kernels.substep_at(
                        _lane_plant(pc, k), (cosines[0, k], cosines[1, k], cosines[2, k]), theta[k], omega[k],
                        voltage[k], h,
                    )  # fmt: skip
                    keep = active[k]
                    theta[k] = theta_next if keep else theta[k]
                    omega[k] = omega_next if keep else omega[k]
                    # run_periods: if hits, max(period_impact, hit); a hit is > 0, period_impact >= 0
                    impact[k] = hit if keep and hit > impact[k] else impact[k]
        for k in range(width):
            if active[k]:
                plant = _lane_plant(pc, k)
                out = (out0[0, k], out0[1, k], out0[2, k], out0[3, k])
                kernel_row.write_row(
                    rows[base + k, tick], t_tick, theta0[k], omega0[k], ref, out,
                    plant_kernels.applied_voltage(plant, out[0]), plant_kernels.on_end_stop(plant, theta0[k]),
                    impact[k],
                )  # fmt: skip
                written[base + k] = tick + 1
                if not last and not (math.isfinite(theta[k]) and math.isfinite(omega[k])):  # a non-finite row ends it
                    active[k] = False
                    diverged[base + k] = True
                    live -= 1
        tick += 1
        if last:
            break
    for k in range(width):
        i = base + k
        state[i, 0], state[i, 1], state[i, 2], state[i, 3], state[i, 4] = (
            theta[k], omega[k], eta_hat[k], integral[k], observer_p[k]
        )  # fmt: skip
        law_state_exits[i] = exits[k]


def _build_kernel(sources_digest: str) -> Any:
    """The scalar kernel's loop, a block of LANES trajectories per ``prange`` iteration; its closure: the digest.

    Its globals are this module's, but ``plant_kernels``, ``law_kernels`` and ``_advance_block`` there are
    the :func:`inlined` copies and :func:`_advance_block` compiled with them (a closure holding them would not
    do: numba keys its cache on the pickled closure, and a pickled kernel carries a per-process id).
    """

    def run_batch(
        plants: np.ndarray, law_constants: np.ndarray, law_states: np.ndarray, initial: np.ndarray, phases: Any,
        period: float, substeps: int, h: float, ticks: int, chunk: int, first_tick: int, end_tick: int,
        rows: np.ndarray, state: np.ndarray, exits: np.ndarray, written: np.ndarray, diverged: np.ndarray,
    ) -> None:  # fmt: skip
        """Every trajectory from ``first_tick`` up to ``end_tick`` (the row of ``ticks`` is the last one, or the
        last finite row), into row i of the outputs; the state from tick 0 comes from ``initial``, from any
        other tick from ``state``, ``exits``, ``written`` and ``diverged`` as the call before left them.

        ``chunk`` ticks at a time: their references once for all trajectories, then the blocks in parallel.
        """
        _ = sources_digest  # in the closure, hence in numba's cache key
        n = plants.shape[0]
        if first_tick == 0:
            for i in range(n):
                state[i, 0], state[i, 1] = initial[i, 0], initial[i, 1]
                state[i, 2], state[i, 3], exits[i], state[i, 4] = law_kernels.unpack_law_state(law_states[i])
                written[i], diverged[i] = 0, False
        refs = np.empty((chunk, substeps, 7))
        blocks = (n + LANES - 1) // LANES
        for start in range(first_tick, end_tick, chunk):
            stop = min(start + chunk, end_tick)
            # The reference is a function of (phase table, t) alone, the same for every trajectory of the
            # group: evaluated once per sub-step time here, it is the very value each one would compute.
            for k in range(stop - start):
                t_tick = (start + k) * period
                for sub in range(substeps):
                    value = plant_kernels.reference(phases, t_tick if sub == 0 else t_tick + sub * h)
                    for j in range(7):
                        refs[k, sub, j] = value[j]
            for block in prange(blocks):
                _advance_block(
                    block, start, stop, plants, law_constants, refs, period, substeps, h, ticks, rows, state,
                    exits, written, diverged,
                )  # fmt: skip

    import numba

    kernel_globals = kernel_namespace()
    # Stated, not left to the default: a kernel first compiled from a prange body takes numpy's error model.
    kernel_globals["_advance_block"] = numba.njit(error_model="python")(with_globals(_advance_block, kernel_globals))
    return _parallel(with_globals(run_batch, kernel_globals))


def kernel_namespace() -> dict[str, Any]:
    """The globals the batch kernel is compiled with: this module's, with the :func:`inlined` copies of the
    plant's and the law's kernels and the lane accessors compiled to inline (``benchmarks/batch_speed.py``
    times the law's and the plant's parts of a block's sub-step on it, :func:`with_globals` of its own loops)."""
    import numba

    namespace = {
        **globals(),
        "plant_kernels": inlined(plant_kernels, INLINED[plant_kernels.__name__]),
        "law_kernels": inlined(law_kernels, INLINED[law_kernels.__name__]),
    }
    for name in ("_lane_plant", "_lane_law"):
        namespace[name] = numba.njit(inline="always")(with_globals(globals()[name], namespace))
    return namespace


def with_globals(function: Callable[..., Any], namespace: dict[str, Any]) -> Any:
    """``function`` with ``namespace`` as its globals (same code, closure, name and qualified name)."""
    clone = types.FunctionType(
        function.__code__, namespace, function.__name__, function.__defaults__, function.__closure__
    )
    clone.__qualname__ = function.__qualname__
    return clone
