"""``etcs-hil resim``: a recorded run re-simulated open loop reproduces it, and a fit recovers a plant."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.contract import COMMAND, Contract
from emulator.node import EmulatorNode
from emulator.runner import open_log_writer
from emulator.scenario import Scenario, load_scenario
from emulator.trace import Trace
from hil.cli import main
from hil.logs import resim
from tests.conftest import ROOT, SCENARIOS

LSB = 1e-4  # ThrottleAngle's resolution [rad]
FIT_KEYS = ("spring_stiffness_nm_per_rad", "inertia_kg_m2", "friction_coulomb_nm")
OFF_NOMINAL = {"spring_stiffness_nm_per_rad": 1.20, "inertia_kg_m2": 0.85, "friction_coulomb_nm": 1.25}


def _run(scenario: Path, out: Path) -> Path:
    assert main(["run", str(scenario), "--duration", "0.5", "--out", str(out), "--no-plot", "--quiet"]) == 0
    return out


def _resim(log: Path, scenario: Path, out: Path, *extra: str) -> tuple[int, dict]:
    code = main(["resim", str(log), "--scenario", str(scenario), "--out", str(out), "--no-plot", "--quiet", *extra])
    return code, json.loads((out / "resim.json").read_text()) if (out / "resim.json").exists() else {}


def _columns(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def _fragment(path: Path, base: Path, body: str) -> Path:
    path.write_text(f"base: {base}\n{body}", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def case1_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _run(SCENARIOS / "case1.yaml", tmp_path_factory.mktemp("case1") / "run")


@pytest.mark.parametrize("realistic", [False, True], ids=["paper", "realistic-6V-supply"])
def test_lockstep_run_is_reproduced_to_the_codec_resolution(
    realistic: bool, case1_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Same plant, same commands: the simulated angle is the run's trace, the residual only the angle's rounding."""
    if realistic:  # a 6 V supply under a 12 V controller: the bridge saturates, and the plant must say so
        scenario = _fragment(tmp_path / "sat.yaml", SCENARIOS / "realistic" / "case1.yaml",
                             "name: sat\nplant: {realism: {supply_voltage_v: 6.0}}\n")  # fmt: skip
        run = _run(scenario, tmp_path / "run")
    else:
        scenario, run = SCENARIOS / "case1.yaml", case1_run
    code, result = _resim(run / "bus.log", scenario, tmp_path / "resim")
    assert code == 0
    assert capsys.readouterr().out.splitlines()[-1] == str(tmp_path / "resim")  # --quiet: the folder only
    trace = Trace.read_csv(run / "trace.csv")
    csv = _columns(tmp_path / "resim" / "resim.csv")
    np.testing.assert_allclose(csv["t"], trace["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(csv["angle_simulated_rad"], trace["theta"], rtol=0, atol=1e-9)
    assert result["residual_max_rad"] <= 0.5 * LSB + 1e-9
    assert result["residual_rms_rad"] <= 0.5 * LSB
    assert result["parted_at_s"] is None
    assert result["inputs"]["time_base"] == "log"
    assert result["inputs"]["statuses"] == len(trace) == result["inputs"]["periods"] + 1
    assert result["inputs"]["commands"] == len(trace) - 1
    check = result["applied_voltage_check"]
    assert check["compared"] == len(trace) - 1 and check["mismatches"] == 0
    if realistic:
        assert np.nanmax(np.abs(csv["request_v"])) > 6.0  # the controller asked for more than the supply has
        assert np.nanmax(np.abs(csv["applied_recorded_v"])) == pytest.approx(6.0)


def _drive_node(scenario: Scenario, contract: Contract, commands: dict[int, list[tuple[float, float, bool]]],
                log: Path | None = None) -> tuple[EmulatorNode, list[tuple[int, float, float]]]:  # fmt: skip
    """Run the emulator node on a scripted command list {tick: [(offset, volts, enable)]}; the commands as applied."""
    encoder = contract.encoder(COMMAND)
    message = contract.message(COMMAND)
    writer = open_log_writer(log, "etcs") if log is not None else None
    node = EmulatorNode(scenario, contract, lambda msg: None, plant_timestamps=True,
                        listeners=[writer.on_message_received] if writer is not None else [])  # fmt: skip
    applied = []
    while not node.finished:
        node.publish()
        for offset, volts, enable in commands.get(node.tick, []):
            frame = encoder.encode({"VoltageRequest": volts, "Enable": float(enable)})
            decoded = message.decode(frame.data)
            applied.append((node.tick, offset, decoded["VoltageRequest"] if enable else 0.0))
            assert node.handle(frame, offset)
        node.advance()
    node.finish()
    if writer is not None:
        writer.stop()
    return node, applied


def test_mid_period_commands_timeout_saturation_and_end_stops(tmp_path: Path, contract: Contract) -> None:
    """A log whose commands arrive mid-period (two in one sub-step, one after the last sub-step began),
    then stop for longer than the timeout, on a plant that saturates and hits an end stop."""
    base = load_scenario(SCENARIOS / "realistic" / "case1.yaml")
    scenario = dataclasses.replace(base, duration_s=0.2, plant=dataclasses.replace(
        base.plant, realism=dataclasses.replace(base.plant.realism, supply_voltage_v=6.0)))  # fmt: skip
    script: dict[int, list[tuple[float, float, bool]]] = {}
    for tick in range(0, 40):
        script[tick] = [(0.00035, 12.0, True), (0.00036, 11.0, True)]  # one sub-step: the later one wins
    for tick in range(70, 120):  # after a 30 ms gap (the timeout is 20 ms): full reverse, late in the period
        script[tick] = [(0.00095, -12.0, True)]
    for tick in range(120, 200):
        script[tick] = [(0.0002, 5.0, False)]  # not enabled: 0 V
    node, _ = _drive_node(scenario, contract, script, tmp_path / "bus.log")
    trace = node.recorder.trace()
    assert node.impacts.count >= 1 and trace["command_timeout"].any() and np.nanmax(trace["u_applied"]) == 6.0
    scenario_file = _fragment(tmp_path / "sc.yaml", SCENARIOS / "realistic" / "case1.yaml",
                              "plant: {realism: {supply_voltage_v: 6.0}}\n")  # fmt: skip
    code, result = _resim(tmp_path / "bus.log", scenario_file, tmp_path / "resim")
    assert code == 0
    csv = _columns(tmp_path / "resim" / "resim.csv")
    np.testing.assert_allclose(csv["angle_simulated_rad"], trace["theta"], rtol=0, atol=1e-9)
    assert result["residual_max_rad"] <= 0.5 * LSB + 1e-9
    # The last command of the first burst took over at sub-step 394; 20 ms (200 sub-steps) later, 0 V.
    assert result["inputs"]["first_timeout_at_s"] == pytest.approx(0.0595)
    assert result["applied_voltage_check"]["mismatches"] == 0


_OFFSETS = st.one_of(st.sampled_from([0.0, 1e-4, 2.5e-4, 9e-4, 9.5e-4, 1e-3]), st.floats(0.0, 1e-3))
_COMMAND = st.tuples(_OFFSETS, st.integers(-15000, 15000).map(lambda mv: mv / 1000), st.booleans())


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.integers(0, 29), st.lists(_COMMAND, max_size=3), max_size=30))
def test_schedule_is_the_emulators_rule(contract: Contract, script: dict[int, list[tuple[float, float, bool]]]) -> None:
    """For any commands, request_schedule + open_loop integrate exactly what the emulator node integrates."""
    base = load_scenario(SCENARIOS / "realistic" / "case1.yaml")
    scenario = dataclasses.replace(base, duration_s=0.03, command_timeout_s=0.004)
    node, applied = _drive_node(scenario, contract, script)
    ticks = np.array([a[0] for a in applied], dtype=np.int64)
    offsets = np.array([a[1] for a in applied], dtype=float)
    volts = np.array([a[2] for a in applied], dtype=float)
    request, timeout = resim.request_schedule(
        ticks, offsets, volts, periods=scenario.ticks, substeps=scenario.substeps, step_s=scenario.step_s,
        timeout_s=scenario.command_timeout_s,
    )  # fmt: skip
    sim = resim.open_loop(scenario.plant_model(), request, scenario.initial_state.theta_rad,
                          scenario.initial_state.omega_rad_s, period_s=scenario.control_period_s,
                          substeps=scenario.substeps)  # fmt: skip
    trace = node.recorder.trace()
    assert np.array_equal(sim.theta_rad, trace["theta"])
    assert np.array_equal(sim.omega_rad_s, trace["omega"])
    assert np.array_equal(
        timeout[scenario.substeps - 1 :: scenario.substeps], trace["command_timeout"][:-1].astype(bool)
    )


def test_lockstep_capture_on_the_wall_clock_counts_plant_time_by_the_counter(case1_run: Path, tmp_path: Path) -> None:
    """A lock-step run captured with wall-clock stamps (27x slower, commands a few ms after their status)."""
    lines = (case1_run / "bus.log").read_text().splitlines()
    stretched = []
    for i, line in enumerate(lines):
        stamp, rest = line[1:].split(") ", 1)
        late = 0.0031 if rest.endswith(" R") else 0.0
        stretched.append(f"({1_700_000_000 + float(stamp) * 27 + late + i * 1e-6:.6f}) {rest}")
    (tmp_path / "wall.log").write_text("\n".join(stretched) + "\n")
    code, result = _resim(tmp_path / "wall.log", SCENARIOS / "case1.yaml", tmp_path / "resim")
    assert code == 0
    assert result["inputs"]["time_base"] == "cycle"
    assert result["inputs"]["duration_s"] == pytest.approx(0.5)
    assert result["residual_max_rad"] <= 0.5 * LSB + 1e-9
    csv = _columns(tmp_path / "resim" / "resim.csv")
    np.testing.assert_allclose(csv["angle_simulated_rad"], Trace.read_csv(case1_run / "trace.csv")["theta"], atol=1e-9)
    code, result = _resim(tmp_path / "wall.log", SCENARIOS / "case1.yaml", tmp_path / "asked", "--time-base", "log")
    assert result["inputs"]["time_base"] == "log" and result["inputs"]["duration_s"] == pytest.approx(13.5, rel=0.01)


def test_fit_recovers_an_off_nominal_plant(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nominal = load_scenario(SCENARIOS / "case1.yaml").plant.params
    values = ", ".join(f"{k}: {getattr(nominal, k) * ratio!r}" for k, ratio in OFF_NOMINAL.items())
    off = _fragment(
        tmp_path / "off.yaml", SCENARIOS / "case1.yaml", f"name: offnominal\nplant: {{params: {{{values}}}}}\n"
    )
    run = _run(off, tmp_path / "run")
    # The nominal plant does not match: --max-residual fails it (exit 1, the outputs still written).
    code, result = _resim(run / "bus.log", SCENARIOS / "case1.yaml", tmp_path / "nominal", "--max-residual", "0.001")
    assert code == 1 and result["verdict"] == "fail"
    assert result["residual_max_rad"] > 30 * LSB and result["parted_at_s"] is not None
    out = tmp_path / "fit"
    code, result = _resim(run / "bus.log", SCENARIOS / "case1.yaml", out, "--fit", ",".join(FIT_KEYS),
                          "--max-residual", "0.001")  # fmt: skip
    assert code == 0 and result["verdict"] == "pass"
    fitted = result["fitted"]
    for key, ratio in OFF_NOMINAL.items():
        p = fitted["params"][key]
        assert p["ratio"] == pytest.approx(ratio, rel=0.02), key
        assert p["nominal"] == getattr(nominal, key)
        assert p["ci95_low"] < p["value"] < p["ci95_high"]
    assert fitted["identifiable"] is True
    assert fitted["residual_rms_after_rad"] < 0.5 * LSB < fitted["residual_rms_before_rad"] / 100
    assert fitted["residual_max_after_rad"] <= 1.5 * LSB
    assert fitted["after_parted_at_s"] is None
    # The fragment is a scenario of its own, through base: (relative to the out folder).
    again = load_scenario(out / "fitted.yaml")
    for key in FIT_KEYS:
        assert getattr(again.plant.params, key) == fitted["params"][key]["value"]
    assert again.plant.params.gear_ratio == nominal.gear_ratio and again.phases == load_scenario(off).phases
    assert (out / "fitted.yaml").read_text().startswith("# written by etcs-hil resim --fit")
    capsys.readouterr()


def test_fit_says_when_parameters_cannot_be_told_apart(case1_run: Path, tmp_path: Path) -> None:
    """The paper's plant sees k_t and R_a only as k_t / R_a: the log cannot tell them apart."""
    code, result = _resim(case1_run / "bus.log", SCENARIOS / "case1.yaml", tmp_path / "tied",
                          "--fit", "resistance_ohm,torque_constant_nm_per_a")  # fmt: skip
    assert code == 0
    fitted = result["fitted"]
    assert fitted["identifiable"] is False
    assert "resistance_ohm ~ torque_constant_nm_per_a" in fitted["note"]
    ratio = fitted["params"]["torque_constant_nm_per_a"]["ratio"] / fitted["params"]["resistance_ohm"]["ratio"]
    assert ratio == pytest.approx(1.0, rel=1e-3)  # the combination that acts is recovered
    assert fitted["residual_rms_after_rad"] <= 0.5 * LSB


def _error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_exit_2(case1_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log, scenario = str(case1_run / "bus.log"), str(SCENARIOS / "case1.yaml")
    out = ["--out", str(tmp_path / "out")]
    err = _error(["resim", log, "--scenario", scenario, "--fit", "spring_stiffnes", *out], capsys)
    assert "'spring_stiffnes'" in err and "spring_stiffness_nm_per_rad" in err and "inertia_kg_m2" in err
    err = _error(["resim", log, "--scenario", scenario, "--fit", "preload_band_rad", *out], capsys)
    assert "plant.params.preload_band_rad" in err and "is 0" in err
    assert "no such file" in _error(["resim", str(tmp_path / "none.log"), "--scenario", scenario, *out], capsys)
    assert "none.yaml" in _error(["resim", log, "--scenario", str(tmp_path / "none.yaml"), *out], capsys)
    lines = (case1_run / "bus.log").read_text().splitlines()
    (tmp_path / "no_status.log").write_text("\n".join(x for x in lines if " 110#" not in x) + "\n")
    (tmp_path / "no_command.log").write_text("\n".join(x for x in lines if " 0F0#" not in x) + "\n")
    (tmp_path / "foreign.log").write_text("(1.000000) can0 7FF#0102 R\n")
    err = _error(["resim", str(tmp_path / "no_status.log"), "--scenario", scenario, *out], capsys)
    assert "no_status.log" in err and "ETC_Status" in err
    err = _error(["resim", str(tmp_path / "no_command.log"), "--scenario", scenario, *out], capsys)
    assert "no_command.log" in err and "ETC_Command" in err
    assert "ETC_Status" in _error(["resim", str(tmp_path / "foreign.log"), "--scenario", scenario, *out], capsys)
    assert "--max-residual" in _error(["resim", log, "--scenario", scenario, "--max-residual", "nan", *out], capsys)


def test_entry_point_unknown_fit_name(case1_run: Path, tmp_path: Path) -> None:
    """The real process: one line on stderr, exit 2, the valid names listed."""
    done = subprocess.run(
        [sys.executable, "-m", "hil.cli", "resim", str(case1_run / "bus.log"), "--scenario",
         str(SCENARIOS / "case1.yaml"), "--out", str(tmp_path / "out"), "--fit", "inertia,gear_ratio"],
        check=False, capture_output=True, text=True, cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and "'inertia'" in done.stderr and "inertia_kg_m2" in done.stderr


def test_time_base_choice_and_counter_ticks() -> None:
    counters = np.array([14, 15, 0, 2, 3])  # one status lost between 0 and 2
    stamps = np.array([0.0, 0.001, 0.002, 0.004, 0.005]) + 5.0
    base, ticks, _ = resim.choose_time_base(stamps, counters, 0.001, "auto")
    assert base == "log" and ticks.tolist() == [0, 1, 2, 4, 5]
    base, ticks, why = resim.choose_time_base(stamps * 30, counters, 0.001, "auto")
    assert base == "cycle" and ticks.tolist() == [0, 1, 2, 4, 5] and "counter" in why
    assert math.isclose(resim.factor_bounds("inertia_kg_m2", 1e-3)[0], 1e-3)
