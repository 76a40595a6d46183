"""An FMU as the plant: the test FMU (tests/fmu, the paper's plant in C) gives the native plant's numbers.

Every shipped scenario is run twice, once on the native plant and once on the FMU with the same
parameters, and the angle and rate compared to 1e-12 rad (they come out equal bit for bit: the C
mirrors the Python formula's arithmetic order, and model exchange is integrated by the rig's own
RK4). In ``simulate`` (the native run takes the compiled kernel, the FMU the reference path, equal
bit for bit to it) and in a lock-step ``etcs-hil run`` (trace.csv). Co-simulation too, where the
FMU's doStep is the rig's sub-step (RK4 and end stops) in C.

Excluded by rule: a scenario with a fault that changes the native plant's parameters (an FMU has its
own; none ships), and in co-simulation a ``plate_stuck`` fault (it sets the plate's state, which a
co-simulation FMU does not let the rig set). Both are refused at load, tested in test_fmu_bad.py.
"""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from controller.params import load_controller_params
from emulator.scenario import PARAMETER_FAULTS, Scenario, load_scenario
from hil.offline.simulate import simulate
from tests.conftest import SCENARIOS, console
from tests.fmu.build import BuildError, build_fmu

TOLERANCE_RAD = 1e-12
#: Every scenario that ships, the throttle folders' included (each a folder of scenarios/).
SHIPPED = sorted(p for p in SCENARIOS.rglob("*.yaml"))


def _name(path: Path) -> str:
    return str(path.relative_to(SCENARIOS))


@pytest.fixture(scope="session")
def fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test FMU, compiled with cc against fmpy's headers (no compiler: the tests fail, saying so)."""
    try:
        return build_fmu(tmp_path_factory.mktemp("fmu"))
    except BuildError as error:
        pytest.fail(f"cannot build the test FMU: {error}")


@pytest.fixture(scope="session")
def fmu3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The FMI 3.0 test FMU (etb_plant3.c, the same physics)."""
    try:
        return build_fmu(tmp_path_factory.mktemp("fmu3"), fmi_version="3.0")
    except BuildError as error:
        pytest.fail(f"cannot build the test FMU: {error}")


#: PlantParams field -> the test FMU's parameter (tests/fmu/modelDescription.xml).
PARAMETER_NAMES = {
    "friction_viscous_nm_s_per_rad": "k_f", "friction_coulomb_nm": "k_tf", "spring_stiffness_nm_per_rad": "k_sp",
    "limp_home_angle_rad": "theta_0", "airflow_torque_nm": "T_d", "gear_ratio": "n", "back_emf_v_s_per_rad": "k_b",
    "resistance_ohm": "R_a", "torque_constant_nm_per_a": "k_t", "inertia_kg_m2": "J",
    "motor_damping_nm_s_per_rad": "k_m", "spring_preload_nm": "k_pre", "preload_band_rad": "preload_band",
}  # fmt: skip


def fmu_parameters(scenario: Scenario, interface: str) -> dict[str, Any]:
    """The test FMU's parameters that make it the scenario's native plant (co-simulation: its end stops too)."""
    plant, realism, d = scenario.plant.params, scenario.plant.realism, scenario.disturbance
    values: dict[str, Any] = {fmu_name: getattr(plant, field) for field, fmu_name in PARAMETER_NAMES.items()}
    values |= {
        "profile": 0 if scenario.plant.profile == "paper" else 1, "stiction": realism.stiction,
        "stiction_speed": realism.stiction_speed_rad_s, "stiction_tau": realism.stiction_time_constant_s,
        "d_amp": d.amplitude_rad_s2, "d_omega": d.angular_frequency_rad_s, "d_phase": d.phase_rad,
        "d_offset": d.offset_rad_s2,
    }  # fmt: skip
    if interface == "co_simulation":
        values |= {"end_stops": realism.end_stops, "end_stop_low": realism.end_stop_low_rad,
                   "end_stop_high": realism.end_stop_high_rad, "restitution": realism.end_stop_restitution}  # fmt: skip
    return values


NO_DISTURBANCE = {"amplitude_rad_s2": 0.0, "angular_frequency_rad_s": 1.0, "phase_rad": 0.0, "offset_rad_s2": 0.0}


def fmu_scenario_file(native: Path, fmu: Path, out: Path, interface: str = "model_exchange") -> Path:
    """A scenario file that is ``native`` (its ``base:``) with the test FMU as the plant, parameters to match."""
    scenario = load_scenario(native)
    data = {
        "base": str(native),
        "plant": {"fmu": str(fmu), "interface": interface, "parameters": fmu_parameters(scenario, interface)},
        # the FMU has the disturbance: the native one back to its default (no d(t))
        "disturbance": NO_DISTURBANCE,
    }
    path = out / f"{native.stem}-{interface}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def fmu_able(path: Path, interface: str) -> bool:
    kinds = {fault.kind for fault in load_scenario(path).faults}
    return not (kinds & set(PARAMETER_FAULTS) or (interface == "co_simulation" and "plate_stuck" in kinds))


def test_every_shipped_scenario_is_compared() -> None:
    """The cases, the realistic ones, faults, conformance: all FMU-able in model exchange (none excluded)."""
    folders = {p.parent.name for p in SHIPPED}
    assert {"scenarios", "realistic", "faults", "conformance"} <= folders
    assert all(fmu_able(p, "model_exchange") for p in SHIPPED)
    assert [_name(p) for p in SHIPPED if not fmu_able(p, "co_simulation")] == ["faults/plate_stuck.yaml"]


def _max_difference(a: Any, b: Any) -> float:
    return max(float(np.max(np.abs(a[col] - b[col]))) for col in ("theta", "omega"))


#: (scenario, interface) for every shipped scenario an FMU plant takes (the exclusions: the module docstring).
COMPARED = [(p, i) for i in ("model_exchange", "co_simulation") for p in SHIPPED if fmu_able(p, i)]


@pytest.mark.slow
@pytest.mark.parametrize("version", ["2.0", "3.0"])
@pytest.mark.parametrize(("path", "interface"), COMPARED, ids=[f"{i}-{_name(p)}" for p, i in COMPARED])
def test_simulate_on_the_fmu_matches_the_native_plant(
    path: Path, interface: str, version: str, fmu: Path, fmu3: Path, tmp_path: Path
) -> None:
    """FMI 2.0 and 3.0, model exchange and co-simulation: the native plant's angle and rate."""
    controller = load_controller_params(path)
    native = simulate(load_scenario(path), controller)
    on_fmu = simulate(load_scenario(fmu_scenario_file(path, fmu3 if version == "3.0" else fmu, tmp_path, interface)),
                      controller)  # fmt: skip
    assert native.engine == "compiled" and on_fmu.engine == "reference" and "FMU" in on_fmu.engine_note
    assert on_fmu.completed == native.completed and len(on_fmu.trace) == len(native.trace)
    assert _max_difference(on_fmu.trace, native.trace) <= TOLERANCE_RAD


def _trace_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    data = np.array([[float(x) for x in row] for row in rows[1:]])
    return {name: data[:, i] for i, name in enumerate(rows[0]) if name in ("t", "theta", "omega")}


def _run(scenario: Path, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([console("etcs-hil"), "run", str(scenario), "--out", str(out), "--quiet", "--no-plot"],
                          capture_output=True, text=True, timeout=600, check=False)  # fmt: skip


def _run_in_process(scenario: Path) -> Any:
    """What ``etcs-hil run`` runs (both nodes, lock-step, over the default in-process bus), without its process."""
    from dbc.contract import load_contract
    from hil.rig.closed_loop import run_virtual

    return run_virtual(load_scenario(scenario), load_controller_params(scenario), load_contract(), "lockstep").emulator


@pytest.mark.slow
@pytest.mark.parametrize("path", SHIPPED, ids=_name)
def test_a_lockstep_run_on_the_fmu_matches_the_native_plant(path: Path, fmu: Path, tmp_path: Path) -> None:
    """A lock-step run (both nodes over the bus), model exchange: the angle and rate of every row.

    In this process (two fresh processes per scenario cost a minute and a half of the suite);
    the command itself is compared on both interfaces and versions below.
    """
    native = _run_in_process(path)
    on_fmu = _run_in_process(fmu_scenario_file(path, fmu, tmp_path))
    assert on_fmu.plant_engine == "reference" and (on_fmu.completed, on_fmu.abort) == (native.completed, native.abort)
    assert len(on_fmu.trace) == len(native.trace) > 1
    assert _max_difference(on_fmu.trace, native.trace) <= TOLERANCE_RAD


@pytest.mark.parametrize("version", ["2.0", "3.0"])
@pytest.mark.parametrize("interface", ["model_exchange", "co_simulation"])
@pytest.mark.parametrize("name", ["case1.yaml", "realistic/case1.yaml"])
def test_a_lockstep_run_on_either_interface_and_version_matches_too(
    name: str, interface: str, version: str, fmu: Path, fmu3: Path, tmp_path: Path
) -> None:
    """Co-simulation in the rig: one doStep per sub-step, with end stops in the FMU (realistic); FMI 3.0 as 2.0."""
    path = SCENARIOS / name
    native = _run(path, tmp_path / "native")
    on_fmu = _run(fmu_scenario_file(path, fmu3 if version == "3.0" else fmu, tmp_path, interface), tmp_path / "fmu")
    assert on_fmu.returncode == native.returncode == 0, on_fmu.stderr
    a, b = _trace_csv(tmp_path / "fmu" / "trace.csv"), _trace_csv(tmp_path / "native" / "trace.csv")
    assert _max_difference(a, b) <= TOLERANCE_RAD


def test_the_bus_carries_the_fmu_current(fmu: Path, tmp_path: Path) -> None:
    """The FMU's current output (i_a) feeds ETC_Sensors: the bus log is the native run's byte for byte."""
    path = SCENARIOS / "realistic" / "case1.yaml"
    assert _run(path, tmp_path / "native").returncode == 0
    assert _run(fmu_scenario_file(path, fmu, tmp_path), tmp_path / "fmu").returncode == 0
    assert (tmp_path / "fmu" / "bus.log").read_bytes() == (tmp_path / "native" / "bus.log").read_bytes()


def test_fmu_parameters_change_the_plant(fmu: Path, tmp_path: Path) -> None:
    """A parameter set from YAML reaches the FMU: a heavier plate is the native plant with that inertia."""
    from dataclasses import replace

    path = SCENARIOS / "case1.yaml"
    file = fmu_scenario_file(path, fmu, tmp_path)
    data = yaml.safe_load(file.read_text())
    data["plant"]["parameters"]["J"] = 0.003
    file.write_text(yaml.safe_dump(data))
    controller = load_controller_params(path)
    native = load_scenario(path)
    heavier = replace(native, plant=replace(native.plant, params=replace(native.plant.params, inertia_kg_m2=0.003)))
    on_fmu = simulate(load_scenario(file), controller).trace
    assert _max_difference(on_fmu, simulate(heavier, controller).trace) <= TOLERANCE_RAD
    assert _max_difference(on_fmu, simulate(native, controller).trace) > 1e-3


def test_an_fmu_that_needs_the_completed_step_call_gets_it(tmp_path_factory: pytest.TempPathFactory,
                                                          tmp_path: Path) -> None:  # fmt: skip
    """Without completedIntegratorStepNotNeeded fmi2CompletedIntegratorStep comes each sub-step, same numbers."""
    try:
        needing = build_fmu(tmp_path_factory.mktemp("needing"), "needing",
                            edit=lambda t: t.replace(' completedIntegratorStepNotNeeded="true"', ""))  # fmt: skip
    except BuildError as error:
        pytest.fail(f"cannot build the test FMU: {error}")
    path = SCENARIOS / "realistic" / "case1.yaml"
    scenario = load_scenario(fmu_scenario_file(path, needing, tmp_path))
    model = scenario.plant_model()
    assert model.fmu.description.needs_completed_step  # type: ignore[attr-defined]
    controller = load_controller_params(path)
    on_fmu = simulate(scenario, controller)
    assert _max_difference(on_fmu.trace, simulate(load_scenario(path), controller).trace) <= TOLERANCE_RAD
