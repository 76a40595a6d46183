"""Wrong verdicts (issue 19, second round): a log that carries no bounds, and a direction signal that cannot work.

A log of valid ETC_Status frames with no ETC_Limits or ETC_Target before them has nothing
of its own to judge the bounds by: ``report --scenario`` judges it by the scenario's, and
without a scenario it fails, as does every check over an unknown (NaN) quantity. The logs
are written with the contract's own encoders (or a layout's sender, for ``--mapping``); the
mapping files are the shipped firmware_a layout with one key changed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml

from dbc.contract import LIMITS, STATUS, FrameEncoder, load_contract
from dbc.layout import LayoutSender
from dbc.mapping import load_mapping
from dbc.messages import Status, status_signals
from emulator.node import PLANT_TIME_EPOCH_S
from emulator.trace import COLUMNS, Trace
from hil.cli import main
from hil.results.metrics import whole_window, window_metrics
from hil.results.verdict import judge
from tests.conftest import ROOT, SCENARIOS

CASE1 = SCENARIOS / "case1.yaml"  # bounds (0, 0.5) rad, target 0.4, envelope [0.4, 0.4]
FIRMWARE_A = ROOT / "mappings" / "firmware_a.yaml"
PERIOD = 0.001
ANGLE = 1.7  # rad: far above case 1's upper bound, inside ThrottleAngle's DBC range
ROWS = 1000


def _status(angle: float) -> Status:
    return Status(angle, 0.0, 0.0, False, False, False, False)


def _write(path: Path, frames: list[can.Message]) -> Path:
    with can.Logger(str(path)) as writer:
        for frame in frames:
            frame.channel = "can0"
            writer.on_message_received(frame)
    return path


def statuses_only(path: Path, angle: float = ANGLE) -> Path:
    """A candump log of ROWS valid ETC_Status frames at ``angle``, 1 ms apart, and nothing else."""
    encoder = FrameEncoder(load_contract().message(STATUS))
    values = status_signals(_status(angle))
    return _write(path, [encoder.encode(values, timestamp=PLANT_TIME_EPOCH_S + i * PERIOD) for i in range(ROWS)])


def firmware_without_limits(folder: Path) -> Path:
    """firmware_a's layout without its RIG_Target and RIG_Limits messages (a firmware's own bus carries neither)."""
    data = yaml.safe_load(FIRMWARE_A.read_text())
    del data["messages"]["RIG_Target"], data["messages"]["RIG_Limits"]
    shutil.copy(FIRMWARE_A.with_name(data["dbc"]), folder / data["dbc"])
    path = folder / "firmware_no_limits.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def mapped_statuses_only(path: Path, mapping: Path, angle: float = ANGLE) -> Path:
    """The same log in a layout: the throttle body's frames of ROWS periods at ``angle``, by the layout's sender."""
    sender = LayoutSender(load_mapping(mapping), "etb", PERIOD)
    values = status_signals(_status(angle))
    frames = []
    for i in range(ROWS):
        for frame in sender.frames(STATUS, values):
            frame.timestamp = PLANT_TIME_EPOCH_S + i * PERIOD
            frames.append(frame)
    return _write(path, frames)


def report(log: Path, out: Path, *extra: str) -> tuple[int, dict[str, Any]]:
    code = main(["report", str(log), "--out", str(out), "--no-plot", "--quiet", *extra])
    return code, json.loads((out / "report.json").read_text())


# --- 5. a log without bounds ---------------------------------------------------------------------


def test_a_log_without_bounds_is_judged_by_the_scenarios(tmp_path: Path) -> None:
    code, ours = report(statuses_only(tmp_path / "bare.log"), tmp_path / "out", "--scenario", str(CASE1))
    assert code == 1 and ours["verdict"] == "fail"
    assert ours["reference_source"]["bounds"] == {"source": "scenario", "log_rows": 0, "scenario_rows": ROWS,
                                                  "unknown_rows": 0}  # fmt: skip
    assert ours["reference_source"]["target"]["source"] == "scenario"
    assert ours["checks"]["angle_bound"]["passed"] is False and ours["checks"]["error_bound"]["passed"] is False
    (episode,) = [v for v in ours["violations"] if v["kind"] == "angle_bound"]
    assert episode["duration_s"] == pytest.approx(ROWS * PERIOD) and episode["depth_rad"] == pytest.approx(1.2)
    assert ours["metrics"]["max_abs_error_rad"] == pytest.approx(ANGLE - 0.4)  # against the scenario's target


def test_a_log_without_bounds_and_without_a_scenario_fails_not_judged(tmp_path: Path) -> None:
    code, ours = report(statuses_only(tmp_path / "bare.log"), tmp_path / "out")
    assert code == 1 and ours["verdict"] == "fail"
    assert ours["reference_source"]["bounds"]["source"] == "none"
    assert ours["reference_source"]["bounds"]["unknown_rows"] == ROWS
    for name in ("angle_bound", "error_bound"):
        check = ours["checks"][name]
        assert not check["passed"] and check["gating"] and f"not judged on {ROWS} of {ROWS} rows" in check["message"]
    metrics = ours["metrics"]
    assert metrics["max_abs_error_rad"] is None and metrics["min_margin_to_bounds_rad"] is None
    assert metrics["settling_time_s"] is None and metrics["overshoot_pct"] is None  # never "settled at once"


def test_a_mapped_log_without_limits_is_judged_by_the_scenarios(tmp_path: Path) -> None:
    mapping = firmware_without_limits(tmp_path)
    log = mapped_statuses_only(tmp_path / "fw.log", mapping)
    code, ours = report(log, tmp_path / "out", "--mapping", str(mapping), "--scenario", str(CASE1))
    assert ours["receive"]["accepted"]["ETB_Position"] == ROWS and ours["receive"]["rejected"] == {}
    assert code == 1 and ours["verdict"] == "fail" and ours["reference_source"]["bounds"]["source"] == "scenario"
    assert ours["checks"]["angle_bound"]["message"].startswith("angle bound (k_c low < theta < k_c high) violated")
    code, ours = report(log, tmp_path / "bare", "--mapping", str(mapping))
    assert code == 1 and ours["reference_source"]["bounds"]["source"] == "none"
    assert "not judged" in ours["checks"]["angle_bound"]["message"]


def test_a_log_within_the_scenarios_bounds_passes_on_them(tmp_path: Path) -> None:
    """The scenario's bounds are used, not just any failure: the plate held at its target passes."""
    code, ours = report(statuses_only(tmp_path / "held.log", 0.4), tmp_path / "out", "--scenario", str(CASE1))
    assert code == 0 and ours["verdict"] == "pass" and ours["reference_source"]["bounds"]["source"] == "scenario"


def test_a_runs_own_log_takes_its_bounds_from_the_log_and_a_late_capture_the_rest(tmp_path: Path) -> None:
    assert main(["run", str(CASE1), "--duration", "0.05", "--out", str(tmp_path / "run"), "--no-plot",
                 "--quiet"]) == 0  # fmt: skip
    log = tmp_path / "run" / "bus.log"
    code, ours = report(log, tmp_path / "out", "--scenario", str(CASE1))
    assert code == 0 and ours["reference_source"]["bounds"] == {"source": "log", "log_rows": ours["rows"],
                                                                "scenario_rows": 0, "unknown_rows": 0}  # fmt: skip
    # A capture that missed the first ETC_Limits: the rows before the next take the scenario's bounds.
    limits_id = f" {load_contract().message(LIMITS).frame_id:03X}#"
    lines = log.read_text().splitlines(keepends=True)
    first = next(i for i, line in enumerate(lines) if limits_id in line)
    late = tmp_path / "late.log"
    late.write_text("".join(lines[:first] + lines[first + 1 :]))
    code, ours = report(late, tmp_path / "late", "--scenario", str(CASE1))
    bounds = ours["reference_source"]["bounds"]
    assert code == 0 and bounds["source"] == "log+scenario" and bounds["unknown_rows"] == 0
    assert 0 < bounds["scenario_rows"] < ours["rows"] and bounds["log_rows"] == ours["rows"] - bounds["scenario_rows"]
    code, ours = report(late, tmp_path / "late-bare")
    assert code == 1 and ours["reference_source"]["bounds"]["unknown_rows"] == bounds["scenario_rows"]
    assert f"not judged on {bounds['scenario_rows']} of {ours['rows']} rows" in ours["checks"]["angle_bound"]["message"]


def _trace(rows: int, *, bounds: bool = True, target: bool = True) -> Trace:
    data = np.full((rows, len(COLUMNS)), np.nan)
    col = {name: i for i, name in enumerate(COLUMNS)}
    data[:, col["t"]] = np.arange(rows) * PERIOD
    data[:, col["theta"]] = 0.4
    data[:, col["command_timeout"]] = 0.0
    data[:, col["impact_speed"]] = 0.0
    if bounds:
        data[:, col["bound_low"]], data[:, col["bound_high"]] = 0.0, 0.5
        data[:, col["envelope_low"]] = data[:, col["envelope_high"]] = 0.4
    if target:
        data[:, col["theta_ref"]] = 0.4
    data[:, col["z1"]] = data[:, col["theta"]] - data[:, col["theta_ref"]]
    return Trace(data)


@pytest.mark.parametrize(("bounds", "target", "failed"), [
    (True, True, set()),
    (False, True, {"angle_bound", "error_bound"}),
    (True, False, {"error_bound"}),
])  # fmt: skip
def test_a_check_over_an_unknown_quantity_fails(bounds: bool, target: bool, failed: set[str]) -> None:
    verdict = judge(_trace(50, bounds=bounds, target=target), PERIOD)
    assert {c.name for c in verdict.checks if not c.passed} == failed
    assert verdict.passed == (not failed)


def test_an_empty_trace_is_not_a_pass() -> None:
    verdict = judge(_trace(0), PERIOD)
    assert not verdict.passed and all("not judged" in r for r in verdict.reasons[:2])


def test_a_window_with_an_unknown_target_has_no_settling_or_overshoot() -> None:
    trace = _trace(50, target=False)
    (window,) = whole_window(trace)
    measured = window_metrics(trace, window, 0.02)
    assert measured["settling_time_s"] is None and measured["overshoot_pct"] is None
    assert measured["max_abs_error_rad"] is None
    known = window_metrics(_trace(50), window, 0.02)
    assert known["settling_time_s"] == 0.0 and known["overshoot_pct"] == 0.0


# --- 6. a direction signal that cannot work --------------------------------------------------------


def firmware_with(folder: Path, **conversion: Any) -> Path:
    """firmware_a's layout with its duty cycle's conversion keys replaced by ``conversion``."""
    data = yaml.safe_load(FIRMWARE_A.read_text())
    data["messages"]["ECU_ThrottleCmd"]["signals"]["DutyCycle"]["conversion"].update(conversion)
    shutil.copy(FIRMWARE_A.with_name(data["dbc"]), folder / data["dbc"])
    path = folder / "firmware.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.parametrize(("direction", "expected"), [
    ("DutyCycle", "DutyCycle is the duty cycle's own signal"),
    ("Enable", "Enable already carries enable"),
    ("CmdCrc", "CmdCrc is the protection's (its CRC or counter)"),
    ("CmdAlive", "CmdAlive is the protection's (its CRC or counter)"),
    ("ReservedBits", "ReservedBits is declared a constant"),
])  # fmt: skip
def test_mapping_check_refuses_a_direction_signal_that_cannot_work(
    direction: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mapping = firmware_with(tmp_path, direction_signal=direction)
    assert main(["mapping", "check", str(mapping)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    key = "key 'messages.ECU_ThrottleCmd.signals.DutyCycle.conversion.direction_signal'"
    assert line.startswith("etcs-hil: error: ") and key in line and expected in line and len(line) <= 300
    # run --mapping refuses it too, before anything runs
    assert main(["run", str(CASE1), "--mapping", str(mapping), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert not (tmp_path / "run" / "report.json").exists()


def test_mapping_check_refuses_a_direction_its_resolution_cannot_tell_apart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Direction is a 0/1 bit: opening 0.2 and closing 0.4 both go on the bus as 0."""
    assert main(["mapping", "check", str(firmware_with(tmp_path, opening=0.2, closing=0.4))]) == 2
    assert "reads opening 0.2 and closing 0.4 as one value" in capsys.readouterr().err
    assert main(["mapping", "check", str(firmware_with(tmp_path, opening=0, closing=1))]) == 0  # reversed works


@pytest.mark.parametrize(("direction", "expected"), [
    ("SensPage", "SensPage is ETB_Sensors's multiplexer"),
    ("MotorCurrent", "MotorCurrent is not on the duty cycle's multiplexer page"),
])  # fmt: skip
def test_mapping_check_refuses_a_direction_off_the_duty_cycles_page(
    direction: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A duty cycle on page 0 of the multiplexed sensor message: its direction must be on page 0 too."""
    data = yaml.safe_load(FIRMWARE_A.read_text())
    signals = data["messages"]["ETB_Sensors"]["signals"]
    del signals["MotorCurrent"]
    signals["AppliedVolt"]["conversion"] = {"kind": "duty_cycle", "supply_v": 24, "full_scale": 24,
                                            "direction_signal": direction}  # fmt: skip
    shutil.copy(FIRMWARE_A.with_name(data["dbc"]), tmp_path / data["dbc"])
    path = tmp_path / "firmware.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["mapping", "check", str(path)]) == 2
    assert expected in capsys.readouterr().err
    signals["AppliedVolt"]["conversion"]["direction_signal"] = "SensAlive"  # the sum checksum's counter
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["mapping", "check", str(path)]) == 2


# -- a log with a hole in its stamps, and a window it never reaches -----------------------------


def _hole_log(tmp_path: Path) -> Path:
    """A real run's bus.log of case 2 whose second half is stamped 10⁶ s later (a recorder's clock jumped)."""
    out = tmp_path / "run"
    case2 = str(SCENARIOS / "case2.yaml")
    assert main(["run", case2, "--duration", "0.3", "--out", str(out), "--no-plot", "--quiet"]) == 0
    lines = (out / "bus.log").read_text().splitlines(keepends=True)
    half = len(lines) // 2
    shifted = []
    for line in lines[half:]:
        stamp, rest = line[1:].split(")", 1)
        shifted.append(f"({float(stamp) + 1e6:.6f}){rest}")
    path = tmp_path / "hole.log"
    path.write_text("".join(lines[:half] + shifted))
    return path


def test_coverage_fails_a_log_with_a_hole_of_a_million_seconds(tmp_path: Path, capsys) -> None:
    """Its span covered any scenario, so --fail-on coverage passed; and a window with no samples was a KeyError."""
    log = _hole_log(tmp_path)
    argv = ["report", str(log), "--scenario", str(SCENARIOS / "case2.yaml"), "--time-base", "log",
            "--fail-on", "coverage", "--no-plot", "--out", str(tmp_path / "r")]  # fmt: skip
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "no samples" in out  # the table row of a window the log never reaches
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    coverage = report["checks"]["coverage"]
    assert not coverage["passed"] and "no status for 1e+06 s" in coverage["message"]


def test_coverage_passes_a_whole_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["run", str(CASE1), "--out", str(out), "--no-plot", "--quiet"]) == 0
    argv = ["report", str(out / "bus.log"), "--scenario", str(CASE1), "--fail-on", "coverage", "--no-plot",
            "--quiet", "--out", str(tmp_path / "r")]  # fmt: skip
    assert main(argv) == 0


def test_a_malformed_line_is_named_by_its_number_never_quoted(tmp_path: Path, capsys) -> None:
    """python-can's parse errors quote the text ("could not convert string to float: 'SECRET'")."""
    out = tmp_path / "run"
    assert main(["run", str(CASE1), "--duration", "0.2", "--out", str(out), "--no-plot", "--quiet"]) == 0
    lines = (out / "bus.log").read_text().splitlines(keepends=True)
    for k, bad in enumerate(("(SECRET-4242) can0 110#0102\n", "(1.0) can0 SECRET#00\n", "(1.0) can0 110#SECRET\n")):
        log = tmp_path / f"m{k}.log"
        log.write_text("".join([*lines[:50], bad, *lines[50:]]))
        for argv in (["report", str(log), "--no-plot", "--out", str(tmp_path / f"r{k}")],
                     ["report", str(log), "--no-plot", "--skip-bad", "--out", str(tmp_path / f"s{k}")],
                     ["diff", str(log), str(out / "bus.log")], ["diff", str(log), str(out / "bus.log"), "--skip-bad"],
                     ["replay", str(log), "--speed", "1000"]):  # fmt: skip
            code = main(argv)
            captured = capsys.readouterr()
            assert "SECRET" not in captured.out + captured.err, argv
            if "--skip-bad" not in argv:  # refused, naming the line
                assert code == 2 and "line 51" in captured.err, (argv, captured)
        for folder in (tmp_path / f"r{k}", tmp_path / f"s{k}"):
            for path in folder.glob("*") if folder.exists() else ():
                assert b"SECRET" not in path.read_bytes(), path
