"""Metrics on hand-made traces (known answers), and traces rebuilt from foreign CAN logs."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from emulator.trace import COLUMNS, Trace
from hil.logs.trace import trace_from_log
from hil.results.metrics import compute_metrics, windows_of
from tests.conftest import REALDATA, case


def synthetic(theta: np.ndarray, ref: np.ndarray, dt: float = 1e-3, low: float = 0.0, high: float = 0.5) -> Trace:
    n = len(theta)
    data = np.zeros((n, len(COLUMNS)))
    col = {c: i for i, c in enumerate(COLUMNS)}
    data[:, col["t"]] = np.arange(n) * dt
    data[:, col["theta"]] = theta
    data[:, col["theta_ref"]] = ref
    data[:, col["z1"]] = theta - ref
    data[:, col["bound_low"]] = low
    data[:, col["bound_high"]] = high
    data[:, col["envelope_low"]] = ref.min()
    data[:, col["envelope_high"]] = ref.max()
    data[:, col["u_applied"]] = 1.0
    return Trace(data)


def test_step_metrics_have_known_answers() -> None:
    scenario, _ = case("case1")
    t = np.arange(1001) * 1e-3
    # 0.1 -> 0.4 rad, 10 % overshoot (peak 0.43) at 50 ms, inside the 0.008 rad band from 200 ms on.
    theta = np.where(t < 0.05, 0.1 + 0.33 * t / 0.05, 0.4 + 0.03 * np.exp(-(t - 0.05) / 0.03))
    theta[t >= 0.2] = 0.4 + 0.001
    metrics = compute_metrics(synthetic(theta, np.full_like(t, 0.4)), scenario)
    assert metrics["overshoot_pct"] == pytest.approx(10.0, abs=0.01)
    band_exit = t[np.nonzero(np.abs(theta - 0.4) > 0.008)[0][-1]] + 1e-3
    assert metrics["settling_time_s"] == pytest.approx(band_exit)
    assert metrics["max_abs_error_rad"] == pytest.approx(0.3)
    assert metrics["angle_bound_violations"]["samples"] == 0
    assert metrics["voltage"] == {"peak_abs_v": 1.0, "rms_v": 1.0}


def test_violations_and_unsettled_runs_are_reported() -> None:
    scenario, _ = case("case1")
    t = np.arange(1001) * 1e-3
    theta = np.full_like(t, 0.2)
    theta[100:150] = 0.55  # 50 samples above k_c high = 0.5 (and above theta* + k_b1)
    metrics = compute_metrics(synthetic(theta, np.full_like(t, 0.4)), scenario)
    assert metrics["angle_bound_violations"] == {"samples": 50, "time_s": pytest.approx(0.05)}
    assert metrics["error_bound_violations"]["samples"] == 50
    assert metrics["settling_time_s"] is None
    assert metrics["min_margin_to_bounds_rad"] == pytest.approx(-0.05)


def test_a_shift_is_measured_from_the_start_of_its_transition() -> None:
    scenario, _ = case("case2")
    windows = windows_of(scenario)
    assert [(w.measure_from_s, w.phase_start_s, w.end_s) for w in windows] == [(0.0, 0.0, 0.6), (0.6, 0.7, 5.0)]
    short = replace(scenario, duration_s=5.0)
    assert len(windows_of(short)) == 2


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
@pytest.mark.parametrize(
    "log",
    [
        "logs/icsim/sample-can.log",
        "logs/python-can/logfile.asc",
        "logs/python-can/test_CanMessage.blf",
        "logs/eldominio/yaris09_revstockecu_pcan_v1.1.trc",
        "logs/eldominio/civic19typer_candump-2023-01-19_131821_empty.log",
    ],
)
def test_foreign_logs_decode_to_no_rows_and_count_what_they_hold(log: str, contract) -> None:
    result = trace_from_log(REALDATA / log, contract)
    assert len(result.trace) == 0 and result.unreadable is None
    assert result.receive.unknown_id + sum(result.receive.rejected.values()) <= result.frames


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
@pytest.mark.parametrize(
    "log", ["logs/eldominio/civic8th_vsslogfiltered_busmaster.log", "logs/eldominio/civic8th_test_not_a_log.log"]
)
def test_malformed_logs_are_reported_not_raised(log: str, contract) -> None:
    result = trace_from_log(REALDATA / log, contract)
    assert result.unreadable is not None and result.unreadable.startswith("stopped after")


def test_a_log_of_our_own_run_with_a_corrupted_line(contract, tmp_path: Path) -> None:
    from hil.rig.closed_loop import run_virtual

    scenario, params = case("case1")
    scenario = replace(scenario, duration_s=0.2)
    log = tmp_path / "bus.log"
    run_virtual(scenario, params, contract, "lockstep", log_path=log)
    lines = log.read_text().splitlines()
    status = next(i for i, line in enumerate(lines) if " 110#" in line and i > 50)
    ident, data = lines[status].rsplit("#", 1)
    lines[status] = f"{ident}#{'00' if data[:2] != '00' else '11'}{data[2:]}"  # CRC byte broken
    log.write_text("\n".join(lines) + "\n")
    result = trace_from_log(log, contract)
    assert result.receive.rejected == {"ETC_Status:crc": 1}
    assert len(result.trace) == scenario.ticks  # ticks + 1 statuses (the final state too), one of them broken
