"""Scenario and parameter files: every broken rule is named with file, key and rule."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from controller.params import load_controller_params
from emulator.scenario import load_scenario
from etcs_common.errors import ConfigError
from tests.conftest import CASES, SCENARIOS

BASE = (SCENARIOS / "case1.yaml").read_text()


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize("name", CASES)
def test_shipped_scenarios_load(name: str) -> None:
    scenario = load_scenario(SCENARIOS / f"{name}.yaml")
    params = load_controller_params(SCENARIOS / f"{name}.yaml")
    assert scenario.name == name
    assert (params.k1, params.k2, params.gamma) == (190.0, 150.0, 1.0)
    assert scenario.disturbance.amplitude_rad_s2 == 0.1
    assert scenario.plant.profile == "paper"


def problems_of(path: Path, loader=load_scenario) -> list[str]:
    with pytest.raises(ConfigError) as info:
        loader(path)
    return info.value.problems


def test_unknown_key_is_named_with_its_path(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("substeps: 10", "substeps: 10\nsubstepz: 3"))
    (problem,) = problems_of(path)
    assert problem == f"{path}: key 'substepz': unknown key (did you mean 'substeps'?)"


def test_nested_unknown_key(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("stiction: false", "stiction: false\n    stickiness: 2"))
    (problem,) = problems_of(path)
    assert f"{path}: key 'plant.realism.stickiness': unknown key" in problem


def test_wrong_type(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("duration_s: 1.0", "duration_s: soon"))
    assert problems_of(path) == [
        f"{path}: key 'duration_s': expected a number in (0, 100000] s, but got the string 'soon'"
    ]


def test_boolean_is_not_a_number(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("substeps: 10", "substeps: true"))
    assert problems_of(path) == [f"{path}: key 'substeps': expected an integer in [1, 10000], but got a boolean (True)"]


def test_empty_bound_pair(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("bounds_rad: [0.0, 0.5]", "bounds_rad: [0.5, 0.5]"))
    problems = problems_of(path)
    assert f"{path}: key 'phases[0].bounds_rad': expected low < high, but got [0.5, 0.5]" in problems


def test_initial_state_outside_bounds(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("theta_rad: 0.1,", "theta_rad: 0.6,"))
    problems = problems_of(path)
    assert problems[0] == (
        f"{path}: key 'initial_state.theta_rad': expected inside the bounds (0, 0.5) at t = 0, but got 0.6"
    )


def test_initial_error_outside_barrier(tmp_path: Path) -> None:
    # Case 3: theta(0) = 0.05 is inside the bounds (0, 0.65), but z1(0) = -0.35 is below
    # -k_a1 = -(Y_l - k_c) = -0.3: the ABLF is undefined there.
    text = (SCENARIOS / "case3.yaml").read_text().replace("theta_rad: 0.12,", "theta_rad: 0.05,")
    path = write(tmp_path, text)
    assert problems_of(path) == [
        f"{path}: key 'initial_state.theta_rad': expected a tracking error z1(0) inside (-k_a1, k_b1) = (-0.3, 0.15),"
        " but got -0.35"
    ]


@pytest.mark.parametrize("gain", ["k1: 0", "k2: -150", "gamma: 0"])
def test_non_positive_gain(tmp_path: Path, gain: str) -> None:
    key = gain.split(":", maxsplit=1)[0]
    text = BASE.replace(f"  {key}: {'190' if key == 'k1' else '150' if key == 'k2' else '1'}", f"  {gain}")
    path = write(tmp_path, text)
    problems = problems_of(path, load_controller_params)
    assert problems[0].startswith(f"{path}: key 'controller.{key}': expected a number in (0, 1e+06]")


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    text = BASE.replace("substeps: 10", "substeps: 0").replace("duration_s: 1.0", "duration_s: -1")
    problems = problems_of(write(tmp_path, text))
    assert [p.split("'")[1] for p in problems] == ["duration_s", "substeps"]


def test_envelope_must_contain_target(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("envelope_rad: [0.4, 0.4]", "envelope_rad: [0.3, 0.35]"))
    problems = problems_of(path)
    assert any("contain the target's range [0.4, 0.4] (Assumption 1)" in p for p in problems), problems


def test_invalid_yaml_and_missing_file(tmp_path: Path) -> None:
    path = write(tmp_path, "name: [unclosed\n")
    (problem,) = problems_of(path)
    assert problem.startswith(f"{path}: invalid YAML at line 2")
    missing = tmp_path / "nope.yaml"
    assert problems_of(missing) == [f"{missing}: no such file"]


def test_top_level_must_be_a_mapping(tmp_path: Path) -> None:
    path = write(tmp_path, "- 1\n- 2\n")
    assert problems_of(path) == [f"{path}: expected a mapping at the top level, but got a list"]


def test_yaml_is_loaded_safely(tmp_path: Path) -> None:
    path = write(tmp_path, "name: !!python/object/apply:os.system ['true']\n")
    (problem,) = problems_of(path)
    assert "invalid YAML" in problem


def test_a_controller_only_file_is_checked_as_the_controller_section(tmp_path: Path) -> None:
    path = write(tmp_path, "law: qlf\nk1: 100\nkk2: 3\n")
    (problem,) = problems_of(path, load_controller_params)
    assert problem.startswith(f"{path}: key 'kk2': unknown key (did you mean 'k2'?)")
    good = write(tmp_path, "law: qlf\nk1: 100\n")
    assert load_controller_params(good).k1 == 100.0


# -- physical ranges, infinities, the name rule and the work cap ------------------------


def test_every_physical_parameter_has_a_finite_range_with_margin_around_the_paper() -> None:
    """Table 2's values sit well inside their ranges (a factor 3 from any non-zero bound)."""
    import dataclasses
    import math

    from etcs_common.config import _RULE
    from etcs_common.throttle import PlantParams

    for fld in dataclasses.fields(PlantParams):
        rule, default = fld.metadata[_RULE], fld.default
        assert rule.accepts(default), fld.name
        low = rule.ge if rule.ge is not None else rule.gt
        high = rule.le if rule.le is not None else rule.lt
        assert low is not None and high is not None and math.isfinite(high), f"{fld.name}: open-ended range"
        assert not rule.accepts(math.inf) and not rule.accepts(-math.inf), fld.name
        for bound in (low, high):
            if bound != 0 and default != 0 and (bound > 0) == (default > 0):
                assert max(bound / default, default / bound) >= 3, (fld.name, bound, default)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("inertia_kg_m2: .inf", "inertia_kg_m2"),
        ("inertia_kg_m2: 1.0e-300", "inertia_kg_m2"),
        ("inertia_kg_m2: inf", "inertia_kg_m2"),  # the string spelling of inf is for output_limit_v only
        ("resistance_ohm: 1.0e-320", "resistance_ohm"),
        ("friction_viscous_nm_s_per_rad: 1.0e+400", "friction_viscous_nm_s_per_rad"),
        ("gear_ratio: 0.001", "gear_ratio"),
    ],
)
def test_implausible_plant_parameters_are_refused(tmp_path: Path, override: str, key: str) -> None:
    path = write(tmp_path, BASE.replace("  realism:", f"  params: {{{override}}}\n  realism:"))
    (problem,) = problems_of(path)
    assert problem.startswith(f"{path}: key 'plant.params.{key}': expected a number in [")
    path = write(tmp_path, BASE.replace("model: {profile: paper}", f"model: {{params: {{{override}}}}}"))
    (problem,) = problems_of(path, load_controller_params)
    assert f"key 'controller.model.params.{key}': expected a number in [" in problem


def test_infinity_means_no_limit_only_where_a_limit_is_optional(tmp_path: Path) -> None:
    import math

    for spelling in (".inf", "inf"):
        path = write(tmp_path, BASE.replace("gamma: 1", f"gamma: 1\n  output_limit_v: {spelling}"))
        assert load_controller_params(path).output_limit_v == math.inf
    path = write(tmp_path, BASE.replace("gamma: 1", "gamma: .inf"))
    assert problems_of(path, load_controller_params) == [
        f"{path}: key 'controller.gamma': expected a number in (0, 1e+06], but got the number inf"
    ]
    path = write(tmp_path, BASE.replace("gamma: 1", "gamma: 1\n  period_s: 1.0e-320"))
    (problem,) = problems_of(path, load_controller_params)
    assert problem.startswith(f"{path}: key 'controller.period_s': expected a number in [1e-05, 1] s, but got")


@pytest.mark.parametrize("name", ["../../x", "/tmp/x", "a/b", ".hidden", "", "x" * 65, "tab\there"])
def test_a_scenario_name_is_a_plain_file_name(tmp_path: Path, name: str) -> None:
    path = write(tmp_path, BASE.replace("name: case1", f"name: {name!r}"))
    (problem,) = problems_of(path)
    assert problem.startswith(
        f"{path}: key 'name': expected a string matching [A-Za-z0-9][A-Za-z0-9._-]{{0,63}} (it names the output "
        "folder), but got the string '"
    )


def test_duplicate_keys_are_named_with_their_lines(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("  k2: 150", "  k2: 150\n  k1: 10"))
    assert problems_of(path, load_controller_params) == [
        f"{path}: invalid YAML at line 22, column 3: expected each key once in a mapping, but got 'k1' again "
        "(first at line 20)"
    ]


def test_the_work_a_scenario_asks_for_is_capped(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("control_period_s: 0.001", "control_period_s: 1.0e-9"))
    assert problems_of(path) == [
        f"{path}: key 'control_period_s': expected at most 2e+08 RK4 sub-steps per run (duration_s / control_period_s"
        " x substeps), but got 1 s / 1e-09 s x 10 = 1e+10"
    ]
    path = write(tmp_path, BASE.replace("substeps: 10", "substeps: 10000"))
    assert load_scenario(path).substeps == 10000  # 1e7 sub-steps: allowed
    with pytest.raises(ConfigError) as info:
        load_scenario(path, duration_s=100.0)
    assert info.value.problems == [
        "--duration: expected at most 2e+08 RK4 sub-steps per run (--duration / control_period_s x substeps), "
        "but got 100 s / 0.001 s x 10000 = 1e+09"
    ]


def test_all_shipped_scenarios_still_load() -> None:
    from tests.conftest import ROOT

    files = [*SCENARIOS.glob("**/*.yaml"), *(ROOT / "tests" / "vm" / "scenarios").glob("*.yaml")]
    assert len(files) >= 8
    for path in files:
        load_scenario(path)
        load_controller_params(path)


@pytest.mark.parametrize("key", ["torque_constant_nm_per_a", "gear_ratio: 1, torque_constant_nm_per_a"])
def test_a_nominal_model_the_motor_cannot_move_is_refused(tmp_path: Path, key: str) -> None:
    """Every law divides by g = torque per volt / J: g = 0 was a ZeroDivisionError, now one line."""
    path = tmp_path / "s.yaml"
    path.write_text(f"base: {SCENARIOS / 'case1.yaml'}\ncontroller:\n  model: {{params: {{{key}: 0}}}}\n")
    with pytest.raises(ConfigError) as exc:
        load_controller_params(path)
    assert exc.value.problems == [
        f"{path}: key 'controller.model.params.torque_constant_nm_per_a': expected a nominal model that the motor "
        "can move (g = torque per volt / J > 0), but got g = 0"
    ]


# -- the control period, stated once ---------------------------------------------------------


def test_the_controller_runs_at_the_scenarios_period(tmp_path: Path) -> None:
    at_2ms = BASE.replace("control_period_s: 0.001", "control_period_s: 0.002")
    assert load_controller_params(write(tmp_path, at_2ms)).period_s == 0.002
    repeated = at_2ms.replace("gamma: 1", "gamma: 1\n  period_s: 0.002")
    assert load_controller_params(write(tmp_path, repeated)).period_s == 0.002  # repeating it is allowed
    path = write(tmp_path, at_2ms.replace("gamma: 1", "gamma: 1\n  period_s: 0.001"))
    assert problems_of(path, load_controller_params) == [
        f"{path}: key 'controller.period_s': expected the scenario's control_period_s (0.002 s), or no key "
        "(the ECU runs at the scenario's period), but got 0.001"
    ]
    # A scenario without control_period_s runs at the default; the section cannot say otherwise.
    unstated = BASE.replace("control_period_s: 0.001\n", "")
    path = write(tmp_path, unstated.replace("gamma: 1", "gamma: 1\n  period_s: 0.04"))
    (problem,) = problems_of(path, load_controller_params)
    assert problem.startswith(f"{path}: key 'controller.period_s': expected the scenario's control_period_s (0.001 s)")


def test_a_controller_file_states_its_own_period(tmp_path: Path) -> None:
    path = tmp_path / "ecu.yaml"
    path.write_text("k1: 60\nk2: 30\nperiod_s: 0.04\n")
    assert load_controller_params(path).period_s == 0.04


def test_a_control_period_the_ecu_cannot_run_at_is_named_by_the_scenarios_key(tmp_path: Path) -> None:
    path = write(tmp_path, BASE.replace("control_period_s: 0.001", "control_period_s: 2.0e-6"))
    assert load_scenario(path).control_period_s == 2e-6  # a scenario may ask for it ...
    (problem,) = problems_of(path, load_controller_params)  # ... an ECU task cannot run that fast
    assert problem == f"{path}: key 'control_period_s': expected a number in [1e-05, 1] s, but got the number 2e-06"


def test_a_disagreeing_controller_period_is_one_line_and_exit_2(tmp_path: Path) -> None:
    import subprocess
    import sys

    path = write(tmp_path, BASE.replace("gamma: 1", "gamma: 1\n  period_s: 0.04"))
    done = subprocess.run([sys.executable, "-m", "controller", str(path)], capture_output=True, text=True,
                          timeout=120, check=False)  # fmt: skip
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and "key 'controller.period_s'" in done.stderr, done.stderr


def test_the_default_period_is_the_scenarios_and_the_contracts_nominal() -> None:
    """Three statements of one default, held equal: the controller may not import the emulator to share it."""
    from controller.params import DEFAULT_PERIOD_S
    from dbc.contract import STATUS, load_contract
    from emulator.scenario import Scenario

    scenario_default = Scenario.__dataclass_fields__["control_period_s"].default
    assert scenario_default == DEFAULT_PERIOD_S == load_contract().cycle_time_s(STATUS)


def test_a_scenario_off_the_dbcs_nominal_period_is_one_note_said_once(capsys: pytest.CaptureFixture[str]) -> None:
    from dataclasses import replace

    import emulator.runner
    from dbc.contract import load_contract
    from emulator.node import status_cycle_note

    contract = load_contract()
    scenario = load_scenario(SCENARIOS / "case1.yaml")
    assert status_cycle_note(scenario, contract) == ""
    note = status_cycle_note(replace(scenario, control_period_s=0.04), contract)
    assert note == ("scenario 'case1' runs at a control period of 40 ms, the DBC's nominal ETC_Status cycle is 1 ms "
                    "(GenMsgCycleTime): ETC_Status goes out every 40 ms")  # fmt: skip
    emulator.runner._NOTES_SAID.discard(note)
    for _ in range(3):  # a sweep's runs at one period
        emulator.runner._note_once(note)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith(f": note: {note}\n"), err
