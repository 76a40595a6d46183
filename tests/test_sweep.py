"""``etcs-hil sweep``: a matrix run serially and on a Dask LocalCluster gives the same table; a trial rerun
alone reproduces its row; the outputs agree with each other; bad input is one line; an interrupted sweep
keeps the trials it finished.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from hil.cli import main as hil_main

ROOT = Path(__file__).resolve().parents[1]


def _matrix(tmp_path: Path, *, trials: int = 3, duration_s: float = 0.3, extra: str = "") -> Path:
    path = tmp_path / "matrix.yaml"
    path.write_text(
        f"name: small\nseed: 7\nscenarios: [{ROOT / 'scenarios' / 'case1.yaml'}, "
        f"{ROOT / 'scenarios' / 'realistic' / 'case1.yaml'}]\nlaws: [ablf, pid]\ntrials: {trials}\n"
        f"duration_s: {duration_s}\n"
        "grid:\n  plant.params.airflow_torque_nm: [0.015, 0.025]\n"
        "random:\n  plant.params.inertia_kg_m2: {dist: uniform, spread: 0.2}\n"
        "  model.params.spring_stiffness_nm_per_rad: {dist: normal, spread: 0.1}\n" + extra
    )
    return path


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _sweep(*argv: str) -> int:
    return hil_main(["sweep", *argv, "--quiet"])


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("sweep")
    matrix = _matrix(tmp)
    out = tmp / "serial"
    assert _sweep(str(matrix), "--out", str(out), "--batch-size", "5") == 0
    return matrix, out


def test_the_table_has_a_row_per_trial_with_the_values_used_and_the_metrics(serial: tuple[Path, Path]) -> None:
    _, out = serial
    rows = _rows(out / "trials.csv")
    assert len(rows) == 2 * 2 * 2 * 3  # scenarios x laws x grid points x draws
    assert [int(r["trial"]) for r in rows] == list(range(len(rows)))
    first = rows[0]
    for column in (
        "trial",
        "scenario",
        "law",
        "seed",
        "plant.params.airflow_torque_nm",
        "plant.params.inertia_kg_m2",
        "model.params.spring_stiffness_nm_per_rad",
        "settling_time_s",
        "overshoot_pct",
        "max_abs_error_rad",
        "min_margin_to_bounds_rad",
        "angle_bound_violations.samples",
        "verdict",
    ):
        assert column in first, column
    inertias = {float(r["plant.params.inertia_kg_m2"]) for r in rows}
    assert len(inertias) == len(rows) and all(1.15e-3 * 0.8 <= x <= 1.15e-3 * 1.2 for x in inertias)
    assert {r["law"] for r in rows} == {"ablf", "pid"} and {r["verdict"] for r in rows} <= {"pass", "fail"}
    table = pq.read_table(out / "trials.parquet").to_pylist()
    assert [row["trial"] for row in table] == [int(r["trial"]) for r in rows]
    assert [row["settling_time_s"] for row in table] == [float(r["settling_time_s"]) for r in rows]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials"] == summary["planned"] == len(rows) and summary["completed"]
    assert summary["passed"] + summary["failed"] == len(rows)
    assert summary["passed"] == sum(r["verdict"] == "pass" for r in rows)
    worst = summary["worst"]["max_abs_error_rad"]
    assert worst["value"] == max(float(r["max_abs_error_rad"]) for r in rows)
    assert (out / "histograms.png").stat().st_size > 10_000 and (out / "parameters.png").stat().st_size > 10_000


def test_a_local_cluster_of_two_workers_gives_the_serial_table(serial: tuple[Path, Path], tmp_path: Path) -> None:
    matrix, out = serial
    dask_out = tmp_path / "dask"
    assert _sweep(str(matrix), "--out", str(dask_out), "--workers", "2", "--batch-size", "3", "--no-plot") == 0
    assert (dask_out / "trials.csv").read_bytes() == (out / "trials.csv").read_bytes()
    assert json.loads((dask_out / "summary.json").read_text())["workers"] == 2


def test_a_trial_rerun_alone_reproduces_its_row(serial: tuple[Path, Path], tmp_path: Path) -> None:
    matrix, out = serial
    rows = _rows(out / "trials.csv")
    index = 17
    alone = tmp_path / "alone"
    assert _sweep(str(matrix), "--trial", str(index), "--out", str(alone), "--no-plot") in (0, 1)
    [row] = _rows(alone / "trials.csv")
    assert row == rows[index]


def test_the_seed_decides_the_draws(serial: tuple[Path, Path], tmp_path: Path) -> None:
    matrix, out = serial
    other = tmp_path / "other"
    _sweep(str(matrix), "--seed", "8", "--out", str(other), "--no-plot")
    a, b = _rows(out / "trials.csv"), _rows(other / "trials.csv")
    assert [r["plant.params.inertia_kg_m2"] for r in a] != [r["plant.params.inertia_kg_m2"] for r in b]
    assert [r["plant.params.airflow_torque_nm"] for r in a] == [r["plant.params.airflow_torque_nm"] for r in b]


def test_bound_violations_are_listed_with_the_command_that_reruns_one(tmp_path: Path) -> None:
    """A sweep with trials that leave their bounds exits 1 and names them, each with its rerun command."""
    matrix = tmp_path / "weak.yaml"
    matrix.write_text(
        f"name: weak\nseed: 1\nscenarios: [{ROOT / 'scenarios' / 'case1.yaml'}]\nlaws: [pid]\n"
        "grid:\n  plant.params.inertia_kg_m2: [0.00115, 0.01]\n"
        "  plant.params.torque_constant_nm_per_a: [0.016, 0.004]\n"
    )
    out = tmp_path / "out"
    code = _sweep(str(matrix), "--out", str(out), "--no-plot")
    summary = json.loads((out / "summary.json").read_text())
    # A plate 9 times heavier with a motor 4 times weaker than PID's tuning: it overshoots through the bound.
    assert summary["failed"] == 1 and [v["trial"] for v in summary["bound_violations"]] == [3]
    assert code == 1
    assert _sweep(str(matrix), "--out", str(tmp_path / "gated"), "--no-plot", "--min-pass-rate", "0") == 0
    for entry in summary["bound_violations"]:
        assert entry["rerun"].startswith("etcs-hil sweep ") and f"--trial {entry['trial']}" in entry["rerun"]


def test_run_mode_closes_each_trial_over_its_own_bus(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, trials=1, duration_s=0.2)
    out = tmp_path / "run"
    assert _sweep(str(matrix), "--mode", "run", "--out", str(out), "--no-plot") in (0, 1)
    rows = _rows(out / "trials.csv")
    assert len(rows) == 8 and all(r["verdict"] in ("pass", "fail") for r in rows)
    simulated = tmp_path / "sim"
    _sweep(str(matrix), "--out", str(simulated), "--no-plot")
    for over_bus, direct in zip(rows, _rows(simulated / "trials.csv"), strict=True):
        assert over_bus["plant.params.inertia_kg_m2"] == direct["plant.params.inertia_kg_m2"]
        assert abs(float(over_bus["settling_time_s"] or 0) - float(direct["settling_time_s"] or 0)) < 0.02


def _cli(*argv: str, **kwargs: object) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "hil", "sweep", *argv]
    return subprocess.run(command, check=False, capture_output=True, text=True, timeout=300, cwd=ROOT, **kwargs)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("scenarios: []\n", "scenarios"),
        ("scenarios: [nowhere.yaml]\n", "nowhere.yaml"),
        ("scenarios: [../scenarios/case1.yaml]\nlaws: [lqr]\n", "laws"),
        ("scenarios: [../scenarios/case1.yaml]\ntrials: 0\n", "trials"),
        (
            "scenarios: [../scenarios/case1.yaml]\nrandom: {plant.params.inertia: {dist: uniform, spread: 0.1}}\n",
            "inertia",
        ),
        ("- a list\n", "matrix"),
    ],
)
def test_a_bad_matrix_is_one_line_and_exit_2(tmp_path: Path, text: str, expected: str) -> None:
    folder = tmp_path / "sweeps"
    folder.mkdir()
    (folder / "bad.yaml").write_text(text.replace("../scenarios", str(ROOT / "scenarios")))
    done = _cli(str(folder / "bad.yaml"), "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("etcs-hil: error:") and len(lines[0]) < 400, lines
    assert expected in lines[0] or "key" in lines[0]
    assert not (tmp_path / "out").exists()


def test_bad_flags_are_one_line(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path)
    for argv in (["--workers", "0"], ["--trials", "-1"], ["--trial", "999"], ["--workers", "2", "--scheduler", "x"]):
        done = _cli(str(matrix), "--out", str(tmp_path / "o"), *argv)
        assert done.returncode == 2, (argv, done.stderr)
        last = done.stderr.strip().splitlines()[-1]  # argparse's usage, then its one error line
        assert last.startswith("etcs-hil sweep: error:") or last.startswith("etcs-hil: error:"), done.stderr
        assert "Traceback" not in done.stderr


def test_an_interrupted_sweep_keeps_the_trials_it_finished(tmp_path: Path) -> None:
    matrix = _matrix(tmp_path, trials=400, duration_s=0.5)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "sweep", str(matrix), "--out", str(out), "--no-plot",
                             "--batch-size", "8", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    partial = out / "trials.partial.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not partial.exists() or len(partial.read_text().splitlines()) < 10):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    rows = _rows(out / "trials.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert 8 <= len(rows) < 3200 and summary["trials"] == len(rows) and not summary["completed"]
    assert [int(r["trial"]) for r in rows] == sorted(int(r["trial"]) for r in rows)
    assert not partial.exists()


def test_the_printed_summary_names_the_pass_rates_and_the_files(
    serial: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    matrix, _ = serial
    out = tmp_path / "loud"
    assert hil_main(["sweep", str(matrix), "--out", str(out), "--no-plot"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("small: 24 of 24 trials, 24 passed (100.0 %)")
    assert any(line.split()[0] == "case1/ablf" and line.split()[-2:] == ["100.0", "%"] for line in printed[1:])
    assert printed[-1] == f"wrote {out}/trials.csv, trials.parquet, summary.json"
