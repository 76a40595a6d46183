"""The batch kernel equals the scalar ``simulate`` trajectory by trajectory, bit for bit.

Bit for bit means the float64 bit patterns of every row and column (NaN compared by its bits),
and the same barrier exits, completion and abort. The scalar compiled path is itself checked
against the pure-Python definition in ``tests/test_compiled.py``.
"""

from __future__ import annotations

import hashlib
import struct
import subprocess
import sys
import typing
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hil.offline.batch
import hil.offline.simulate
from controller import compiled as law_kernels
from controller import laws
from controller.params import LAWS, ControllerParams, PidGains, load_controller_params
from emulator.model import compiled as plant_kernels
from emulator.scenario import Scenario, load_scenario
from emulator.trace import COLUMNS
from etcs_common.throttle import PlantParams
from hil.offline import kernel_row
from hil.offline.batch import simulate_batch
from hil.offline.simulate import SimulationResult, simulate
from tests.conftest import ROOT, SCENARIOS, case, same_trace_bits
from tests.test_compiled import controller_params

ALL_SCENARIOS = sorted(SCENARIOS.rglob("*.yaml"))


def assert_same(batch: SimulationResult, scalar: SimulationResult) -> None:
    assert same_trace_bits(batch.trace.data, scalar.trace.data)
    assert (batch.barrier_exits, batch.completed, batch.abort) == (scalar.barrier_exits, scalar.completed, scalar.abort)
    assert (batch.engine, batch.engine_note) == (scalar.engine, scalar.engine_note)


def assert_batch_equals_scalar(cases: list[tuple[Scenario, ControllerParams]]) -> list[SimulationResult]:
    results = simulate_batch(cases)
    assert len(results) == len(cases)
    for result, (scenario, params) in zip(results, cases, strict=True):
        assert_same(result, simulate(scenario, params))
    return results


def with_plant(scenario: Scenario, **changes: float) -> Scenario:
    return replace(scenario, plant=replace(scenario.plant, params=replace(scenario.plant.params, **changes)))


@pytest.fixture
def small_reference_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """A few ticks per kernel chunk (7 at 10 sub-steps), so that runs cross many chunk edges."""
    monkeypatch.setattr(hil.offline.batch, "REFERENCE_TABLE_SUBSTEPS", 75)


@pytest.fixture
def small_segments(monkeypatch: pytest.MonkeyPatch) -> None:
    """Kernel calls of a few chunks (with 14 trajectories of 7-tick chunks: 7 ticks a call; with 3: 33), so that
    the state crosses many calls, and call edges fall inside chunks as well as on them."""
    monkeypatch.setattr(hil.offline.batch, "SEGMENT_PERIODS", 100)


# ---- shipped scenarios -------------------------------------------------------------------------


@pytest.mark.parametrize("path", ALL_SCENARIOS, ids=lambda p: str(p.relative_to(SCENARIOS)))
@pytest.mark.usefixtures("small_reference_table", "small_segments")
def test_every_shipped_scenario_with_every_law(path: Path) -> None:
    scenario = load_scenario(path, duration_s=0.3)
    params = load_controller_params(path)
    cases = [
        (scenario, variant)
        for law in LAWS
        for variant in (params.with_law(law), replace(params.with_law(law), sign_smoothing_rad_s=0.05))
    ]
    results = assert_batch_equals_scalar(cases)
    assert all(r.engine == "compiled" and r.completed for r in results)


def test_whole_scenarios_in_one_call_with_the_default_table() -> None:
    """case2 (a transition at 0.6-0.7 s) and case3 (a sine) long enough for several chunks of 409 ticks."""
    cases = []
    for name in ("case2", "case3", "realistic/case2", "realistic/case3"):
        path = SCENARIOS / f"{name}.yaml"
        cases.append((load_scenario(path, duration_s=1.5), load_controller_params(path)))
    assert cases[0][0].ticks + 1 > 3 * (hil.offline.batch.REFERENCE_TABLE_SUBSTEPS // cases[0][0].substeps)
    assert_batch_equals_scalar(cases)


# ---- divergence, groups, order, edge cases -----------------------------------------------------


@pytest.mark.usefixtures("small_reference_table", "small_segments")
def test_diverging_trajectories_among_good_ones() -> None:
    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.3)
    cases = [
        (scenario, params),
        (with_plant(scenario, inertia_kg_m2=3e-6), params),  # non-finite in the period at 0.202 s: mid-run
        (with_plant(scenario, inertia_kg_m2=1e-300), params),  # overflows in the first period
        (with_plant(scenario, inertia_kg_m2=1e-7), params),  # the angle reaches inf
        (scenario, replace(params, k2=1e4, law="qlf")),  # good: a stiffer law on the paper's plant
        (with_plant(scenario, inertia_kg_m2=1e-5), replace(params, k2=1e4)),  # huge gain on a light plate
        (scenario, params.with_law("pid")),
    ]
    results = assert_batch_equals_scalar(cases)
    lost = [r.abort is not None for r in results]
    assert lost == [False, True, True, True, False, True, False]
    assert [len(r.trace) for r in results if r.abort] == [203, 1, 6, 16]
    assert all(not r.completed for r in results if r.abort)
    assert results[1].abort is not None and "between t = 0.202 s and 0.203 s" in results[1].abort.reason


def test_a_zero_divisor_raises_as_in_the_scalar_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """numba turns a prange iteration's ZeroDivisionError into a SystemError: that group goes to simulate."""
    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.3)
    light = with_plant(scenario, inertia_kg_m2=3e-6)
    nominal = replace(params.model.params, torque_constant_nm_per_a=0.0)
    # g = 0 gets past no loader (built here); a margin of 1e-300 gets past the loader itself and holds z1
    # on the barrier's edge once it leaves the set, where the barrier's gap is 0 (mid-run, data-dependent).
    bad_cases = [
        (scenario, replace(params, model=replace(params.model, params=nominal))),
        (light, replace(params, barrier_margin=1e-300)),
    ]
    other = replace(scenario, duration_s=0.1)  # another group, which the kernel computes all the same
    fallen: list[tuple[Scenario, ControllerParams]] = []

    def recorded(s: Scenario, p: ControllerParams) -> SimulationResult:
        fallen.append((s, p))
        return simulate(s, p)

    monkeypatch.setattr(hil.offline.batch, "simulate", recorded)
    for bad in bad_cases:
        with pytest.raises(ZeroDivisionError):
            simulate(*bad)
        fallen.clear()
        with pytest.raises(ZeroDivisionError, match="division by zero"):
            simulate_batch([(other, params), (scenario, params), bad, (scenario, params.with_law("qlf"))])
        assert fallen == [(scenario, params), bad]  # its group, in input order, up to the case that raises
    results = simulate_batch([(other, params), (light, params)])  # and the kernel runs on after it
    assert results[1].abort is not None and len(results[1].trace) == 203 and len(fallen) == 2


# ---- lanes: blocks of LANES trajectories side by side ----------------------------------------------


@pytest.mark.usefixtures("small_reference_table", "small_segments")
def test_blocks_of_mixed_lanes_equal_the_scalar_runs() -> None:
    """Two blocks and a part of a third in one group: the four laws, the paper's and the realistic plant (stiction,
    end stops, supply) and drawn plants side by side in a block, lanes that diverge at different ticks (one in
    the last, partial block), disturbances that share their cosines (equal up to the sign of a zero) and ones
    that do not."""
    lanes = hil.offline.batch.LANES
    paper, paper_params = case("case1")
    realistic, realistic_params = case("realistic/case1")
    paper, realistic = replace(paper, duration_s=0.25), replace(realistic, duration_s=0.25)
    assert hil.offline.batch.group_key(paper, plant_kernels.phase_table(paper)) == hil.offline.batch.group_key(
        realistic, plant_kernels.phase_table(realistic)
    )  # one group: their lanes share blocks
    zero_phase = replace(paper.disturbance, angular_frequency_rad_s=0.0, phase_rad=0.0)
    signed_zero = replace(paper.disturbance, angular_frequency_rad_s=-0.0, phase_rad=-0.0)  # cos(-0) = cos(0)
    fast = replace(paper.disturbance, amplitude_rad_s2=30.0, angular_frequency_rad_s=250.0, phase_rad=1.0)
    cases = []
    for i in range(2 * lanes + 5):
        scenario, params = (paper, paper_params) if i % 3 else (realistic, realistic_params)
        scenario = with_plant(scenario, inertia_kg_m2=scenario.plant.params.inertia_kg_m2 * (0.8 + 0.02 * i))
        scenario = replace(scenario, disturbance=(zero_phase, signed_zero, fast, scenario.disturbance)[i % 4])
        cases.append((scenario, params.with_law(LAWS[i % len(LAWS)])))
    cases[3] = (with_plant(paper, inertia_kg_m2=3e-6), paper_params)  # non-finite in the period at 0.202 s
    cases[lanes + 1] = (with_plant(paper, inertia_kg_m2=1e-7), paper_params)  # at 0.015 s
    cases[-1] = (with_plant(realistic, inertia_kg_m2=1e-300), realistic_params)  # in the first period, last block
    results = assert_batch_equals_scalar(cases)
    assert [i for i, r in enumerate(results) if r.abort] == [3, lanes + 1, len(cases) - 1]
    assert {r.engine for r in results} == {"compiled"}


def test_a_group_smaller_than_a_block_and_one_trajectory() -> None:
    scenario, params = case("realistic/case3")
    scenario = replace(scenario, duration_s=0.1)
    assert_batch_equals_scalar([(scenario, params)])
    assert_batch_equals_scalar([(scenario, params.with_law(law)) for law in LAWS])


@settings(max_examples=50, deadline=None)
@given(
    values=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=24, max_size=24),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans()),
    law=st.sampled_from(LAWS),
)
def test_a_lane_unpacks_the_constants_as_the_kernels_do(
    values: list[float], flags: tuple[bool, bool, bool], law: str
) -> None:
    """_lane_plant and _lane_law (column k of a block's constants) equal unpack_constants and unpack_law_constants."""
    for at, flag in zip((15, 18, 20), flags, strict=True):
        values[at] = float(flag)
    packed = np.array(values)
    block = np.zeros((24, 3))
    block[:, 1] = packed
    lane = hil.offline.batch._lane_plant(block, 1)
    unpacked = plant_kernels.unpack_constants(packed)
    assert same_bits(tuple(lane), tuple(unpacked))
    assert [isinstance(v, bool | np.bool_) for v in lane] == [isinstance(v, bool) for v in unpacked]
    law_packed = law_kernels.packed_law_constants(case("case1")[1].with_law(law))
    law_block = np.zeros((len(law_packed), 2))
    law_block[:, 0] = law_packed
    law_lane = hil.offline.batch._lane_law(law_block, 0)
    assert tuple(law_lane) == tuple(law_kernels.unpack_law_constants(law_packed)) and isinstance(law_lane[0], int)


def same_bits(a: tuple[typing.Any, ...], b: tuple[typing.Any, ...]) -> bool:
    return [struct.pack("<d", float(x)) for x in a] == [struct.pack("<d", float(y)) for y in b]


def test_mixed_groups_come_back_in_input_order() -> None:
    """Two timings and three drive cycles interleaved: one kernel call per group, results where they were asked."""
    one, one_params = case("case1")
    two, two_params = case("realistic/case2")
    three, three_params = case("case3")
    one, two = replace(one, duration_s=0.2), replace(two, duration_s=0.75)
    coarse = replace(one, substeps=3, control_period_s=0.002)  # the same drive cycle, another timing
    cases = [
        (one, one_params), (two, two_params), (coarse, one_params), (replace(three, duration_s=0.1), three_params),
        (with_plant(one, inertia_kg_m2=2e-3), one_params.with_law("qlf")), (two, two_params.with_law("pid")),
        (coarse, one_params.with_law("pid")), (one, one_params),
    ]  # fmt: skip
    groups = {hil.offline.batch.group_key(s, plant_kernels.phase_table(s)) for s, _ in cases}
    assert len(groups) == 4
    results = assert_batch_equals_scalar(cases)
    assert [len(r.trace) for r in results] == [201, 751, 101, 101, 201, 751, 101, 201]
    assert same_trace_bits(results[0].trace.data, results[-1].trace.data)


@pytest.mark.usefixtures("small_reference_table")  # chunks of 7 ticks
def test_stop_is_asked_between_kernel_calls_and_a_stopped_batch_is_no_result(monkeypatch: pytest.MonkeyPatch) -> None:
    scenario, params = case("case1")
    cases = [(replace(scenario, duration_s=0.5), params), (replace(scenario, duration_s=0.5), params.with_law("pid"))]
    monkeypatch.setattr(hil.offline.batch, "SEGMENT_PERIODS", 100)  # 50 ticks a call: 11 calls for 501 ticks
    kernel = hil.offline.batch._batch_kernel()[0]
    calls: list[int] = []
    monkeypatch.setattr(hil.offline.batch, "_batch_kernel", lambda: (lambda *a: calls.append(a[10]) or kernel(*a), ""))
    asked = []

    def stop() -> bool:
        asked.append(len(calls))
        return len(calls) == 4

    with pytest.raises(hil.offline.batch.BatchStopped):
        simulate_batch(cases, stop=stop)
    assert calls == [0, 50, 100, 150] and asked == [0, 1, 2, 3, 4]
    calls.clear()
    assert_batch_equals_scalar(cases)  # not stopped: 11 calls, and the same bits
    assert calls == list(range(0, 501, 50))
    with pytest.raises(hil.offline.batch.BatchStopped):  # the reference path asks between trajectories
        simulate_batch(cases, reference=True, stop=lambda: True)


def test_prepare_compiles_the_kernel_for_a_case_without_running_it() -> None:
    kernel = hil.offline.batch._batch_kernel()[0]
    hil.offline.batch.prepare(case("case1"))
    assert len(kernel.signatures) >= 1
    before = list(kernel.signatures)
    simulate_batch([case("realistic/case2")])  # another case, the same argument types: no second compile
    assert list(kernel.signatures) == before


def test_an_empty_batch() -> None:
    assert simulate_batch([]) == []
    assert simulate_batch([], reference=True) == []


def test_reference_loops_over_the_pure_python_path() -> None:
    scenario, params = case("realistic/case1")
    cases = [(replace(scenario, duration_s=0.02), params), (replace(scenario, duration_s=0.03), params.with_law("pid"))]
    results = simulate_batch(cases, reference=True)
    for result, (s, p) in zip(results, cases, strict=True):
        assert_same(result, simulate(s, p, reference=True))
        assert result.engine == "reference" and result.engine_note == ""


def test_without_numba_the_reference_path_runs_and_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    scenario, params = case("case1")
    cases = [(replace(scenario, duration_s=0.02), params), (replace(scenario, duration_s=0.03), params)]
    compiled = simulate_batch(cases)
    try:
        with monkeypatch.context() as patch:
            patch.setattr(hil.offline.simulate, "NUMBA_MISSING", "numba is not available (No module named 'numba')")
            hil.offline.simulate._compiled_kernel.cache_clear()
            results = simulate_batch(cases)
            for result, (s, p) in zip(results, cases, strict=True):
                assert_same(result, simulate(s, p))  # the scalar path's own fallback, its note included
    finally:
        hil.offline.simulate._compiled_kernel.cache_clear()  # not to leave the patched answer cached
    assert all(r.engine == "reference" and r.engine_note.startswith("numba is not available") for r in results)
    for result, fast in zip(results, compiled, strict=True):
        assert fast.engine == "compiled" and same_trace_bits(result.trace.data, fast.trace.data)


def test_the_traces_are_views_of_one_array_per_group() -> None:
    """Memory: one (trajectories, ticks + 1, 19) array per group, and no copy of it."""
    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.05)
    results = simulate_batch([(scenario, params), (scenario, params.with_law("qlf"))])
    base = results[0].trace.data.base
    assert base is not None and base.shape == (2, scenario.ticks + 1, 19) and base.nbytes == 2 * 51 * 152
    assert results[1].trace.data.base is base and results[0].trace.data.flags.c_contiguous


# ---- drawn variations, mixed in one batch -------------------------------------------------------

BASES = ("case1", "case2", "case3", "realistic/case1", "realistic/case3")
factors = st.floats(0.5, 1.5)


@st.composite
def varied_params(draw: st.DrawFn, params: PlantParams) -> PlantParams:
    """Every plant parameter within +-50 % of the scenario's."""
    return replace(params, **{f.name: getattr(params, f.name) * draw(factors) for f in fields(params)})


@st.composite
def drawn_cases(draw: st.DrawFn) -> tuple[Scenario, ControllerParams]:
    scenario, params = case(draw(st.sampled_from(BASES)))
    scenario = replace(scenario, duration_s=draw(st.sampled_from([0.02, 0.05, 0.08])))
    if draw(st.booleans()):  # another timing: another group
        scenario = replace(scenario, substeps=draw(st.sampled_from([1, 4])))
    realism = scenario.plant.realism
    realism = replace(
        realism, supply_saturation=draw(st.booleans()), end_stops=draw(st.booleans()), stiction=draw(st.booleans()),
        supply_voltage_v=draw(st.floats(6, 24)), end_stop_restitution=draw(st.floats(0, 1)),
    )  # fmt: skip
    disturbance = replace(
        scenario.disturbance, amplitude_rad_s2=draw(st.floats(-50, 50)),
        angular_frequency_rad_s=draw(st.floats(0, 300)), phase_rad=draw(st.floats(-3, 3)),
        offset_rad_s2=draw(st.floats(-5, 5)),
    )  # fmt: skip
    plant = replace(scenario.plant, params=draw(varied_params(scenario.plant.params)), realism=realism)
    ref = scenario.reference(0.0)
    k_a1, k_b1 = ref.error_limits()
    low, high = max(ref.bound_low_rad, ref.angle_rad - k_a1), min(ref.bound_high_rad, ref.angle_rad + k_b1)
    theta = low + (high - low) * draw(st.floats(0.01, 0.99))  # inside the bounds and the barrier set
    initial = replace(scenario.initial_state, theta_rad=theta, omega_rad_s=draw(st.floats(-5, 5)))
    scenario = replace(scenario, plant=plant, disturbance=disturbance, initial_state=initial)
    nominal = replace(params.model, params=draw(varied_params(params.model.params)))
    params = replace(
        params, law=draw(st.sampled_from(LAWS)), k1=params.k1 * draw(factors), k2=params.k2 * draw(factors),
        gamma=draw(st.floats(0.01, 10)), eta_hat_initial=draw(st.floats(0, 5)),
        sign_smoothing_rad_s=draw(st.sampled_from([0.0, 0.05]) | st.floats(0, 1)),
        output_limit_v=draw(st.sampled_from([float("inf"), 12.0]) | st.floats(1, 100)),
        barrier_margin=draw(st.floats(1e-4, 0.1)), model=nominal,
        pid=PidGains(60.0 * draw(factors), 600.0 * draw(factors), 0.6 * draw(factors)),
    )  # fmt: skip
    return scenario, params


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cases=st.lists(drawn_cases(), min_size=1, max_size=12), table=st.integers(1, 5000))
def test_drawn_variations_mixed_in_one_batch(cases: list[tuple[Scenario, ControllerParams]], table: int) -> None:
    hil.offline.batch.REFERENCE_TABLE_SUBSTEPS, saved = table, hil.offline.batch.REFERENCE_TABLE_SUBSTEPS
    try:
        assert_batch_equals_scalar(cases)
    finally:
        hil.offline.batch.REFERENCE_TABLE_SUBSTEPS = saved


@settings(max_examples=100, deadline=None)
@given(
    params=controller_params(),
    state=st.builds(laws.LawState, st.floats(0, 100), st.floats(-10, 10), st.integers(0, 2**40), st.floats(-1e6, 1e6)),
)
def test_the_packed_law_constants_and_state_unpack_to_the_same_values(
    params: ControllerParams, state: laws.LawState
) -> None:
    constants = law_kernels.law_constants(params)
    unpacked = law_kernels.unpack_law_constants(law_kernels.packed_law_constants(params))
    assert unpacked == constants and [type(v) for v in unpacked] == [type(v) for v in constants]
    assert law_kernels.unpack_law_state(law_kernels.packed_law_state(state)) == law_kernels.state_tuple(state)
    assert type(law_kernels.unpack_law_state(law_kernels.packed_law_state(state))[2]) is int


# ---- the kernel's cache --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("build", "flags"), [(hil.offline.batch._batch_kernel, ""), (hil.offline.simulate._compiled_kernel, ";nogil")]
)
def test_the_cache_key_holds_the_digest_of_the_kernels_it_calls(build: typing.Any, flags: str) -> None:
    """numba keys a cached kernel on its own file and its closure: the digest of the column order and of its callees'
    module names and files (the plant's, the law's and the row writer's), and the njit flags the cache does not key
    on (simulate's kernel lets go of the interpreter lock: one cached before it did must not be loaded)."""
    kernel, note = build()
    assert note == "" and kernel is not None
    parts = [",".join(COLUMNS).encode()]
    for module in (plant_kernels, law_kernels, kernel_row):
        parts += [module.__name__.encode(), Path(module.__file__).read_bytes()]
    digest = hashlib.sha256(b"\0".join(parts)).hexdigest()
    assert [cell.cell_contents for cell in kernel.py_func.__closure__] == [digest + flags]
    assert kernel.py_func.__code__.co_filename == build.__wrapped__.__code__.co_filename


def test_a_fresh_process_loads_the_batch_kernel_from_the_disk_cache() -> None:
    """Compiled (or loaded) here, the kernel is on disk: another process loads it, compiling nothing."""
    scenario, params = case("case1")
    simulate_batch([(replace(scenario, duration_s=0.01), params)])
    code = (
        "from dataclasses import replace\nfrom tests.conftest import case\nimport hil.offline.batch\n"
        "s, p = case('case1'); r = hil.offline.batch.simulate_batch([(replace(s, duration_s=0.01), p)])\n"
        "stats = hil.offline.batch._batch_kernel()[0].stats\n"
        "print(r[0].engine, sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300, check=False
    )
    assert run.returncode == 0 and run.stderr == "", run.stderr
    assert run.stdout == "compiled 1 0\n"
