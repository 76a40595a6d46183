"""``etcs-hil sweep`` against sizes taken on trust (issue 19, items 7 and 10).

Trials are made one batch at a time, batches are sized to a memory budget, ``--workers`` is
capped at the usable cores, every scheduler address that cannot be used is one line, and
numba's environment variables are checked before numba reads them. No test allocates
gigabytes: the plans are checked (the batch size chosen, tracemalloc's peak of a small sweep,
a sweep of 10**7 trials that must start at once).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

import hil.sweep.runner
from etcs_common.jit import usable_cores
from hil.cli import main as hil_main
from hil.sweep.matrix import load_matrix, trial_spec

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "scenarios" / "case1.yaml"
REALISTIC1 = ROOT / "scenarios" / "realistic" / "case1.yaml"
MiB = 2**20
#: The longest a command here may take before it counts as hung (the slow path took 149 s, or forever).
HANG_GUARD_S = 90


def _matrix(tmp_path: Path, *, trials: int, duration_s: float, name: str = "hostile", two: bool = False) -> Path:
    path = tmp_path / f"{name}.yaml"
    scenarios = f"[{CASE1}, {REALISTIC1}]" if two else f"[{CASE1}]"
    laws = "[ablf, pid]" if two else "[ablf]"
    path.write_text(
        f"name: {name}\nseed: 5\nscenarios: {scenarios}\nlaws: {laws}\ntrials: {trials}\nduration_s: {duration_s}\n"
        "random:\n  plant.params.inertia_kg_m2: {dist: uniform, spread: 0.2}\n"
    )
    return path


def _cli(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil", *argv], check=False, capture_output=True, text=True,
                          timeout=HANG_GUARD_S, cwd=ROOT, env={**os.environ, **(env or {})})  # fmt: skip


def _one_error_line(stderr: str, prog: str = "etcs-hil") -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and len(lines[0]) <= 300, lines
    return lines[0]


# -- trials made lazily ------------------------------------------------------------------------


def test_one_trial_of_ten_million_is_run_alone_at_once(tmp_path: Path) -> None:
    """``--trial`` built the list of every trial first: 10**7 of them ended in MemoryError after 149 s."""
    matrix = _matrix(tmp_path, trials=2_500_000, duration_s=0.2, two=True)  # 2 x 2 x 2 500 000 = 10**7
    out = tmp_path / "alone"
    started = time.monotonic()
    done = _cli("sweep", str(matrix), "--trial", "9999999", "--out", str(out), "--no-plot", "--quiet")
    assert done.returncode in (0, 1), done.stderr
    assert time.monotonic() - started < 60
    table = (out / "trials.csv").read_text().splitlines()
    assert len(table) == 2 and table[1].startswith("9999999,case1-realistic,pid,")
    spec = trial_spec(load_matrix(matrix), 9_999_999)
    assert f",{spec.seed},{spec.values['plant.params.inertia_kg_m2']!r}," in table[1]


def test_a_sweep_of_ten_million_is_refused_at_once_for_its_table(tmp_path: Path) -> None:
    """Its rows alone would take some 23 GiB by its end: refused before anything runs, in one line."""
    matrix = _matrix(tmp_path, trials=2_500_000, duration_s=0.05, two=True)
    out = tmp_path / "big"
    done = _cli("sweep", str(matrix), "--out", str(out), "--no-plot", "--quiet")
    assert done.returncode == 2, done.stderr
    assert "10000000 trials keep about 23.3 GiB of results" in _one_error_line(done.stderr)
    assert not out.exists()


def test_a_sweep_of_a_million_streams_its_trials_and_stops_on_sigterm(tmp_path: Path) -> None:
    """The whole sweep makes its trials a batch at a time: the first rows come at once, memory stays small."""
    matrix = _matrix(tmp_path, trials=250_000, duration_s=0.05, two=True)
    out = tmp_path / "big"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "sweep", str(matrix), "--out", str(out), "--no-plot",
                             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        partial = out / "trials.partial.csv"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (not partial.exists() or len(partial.read_text().splitlines()) < 65):
            time.sleep(0.2)
        assert partial.exists() and len(partial.read_text().splitlines()) >= 65, "no batch finished in 60 s"
        peak_kib = next(int(line.split()[1]) for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                        if line.startswith("VmHWM:"))  # fmt: skip
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    assert peak_kib < 1024 * 1024, f"{peak_kib} KiB resident"  # the list of 10**6 trials alone was some 500 MiB
    summary = json.loads((out / "summary.json").read_text())
    assert summary["planned"] == 10**6 and 64 <= summary["trials"] < 10**6 and not summary["completed"]


# -- batches sized to the memory budget ------------------------------------------------------


def _rows_bytes(duration_s: float) -> tuple[int, int]:
    """(kept, working) bytes of one simulate-mode trial of case 1 (1 ms period) lasting ``duration_s``."""
    rows = round(duration_s / 1e-3) + 1
    runner = hil.sweep.runner
    return rows * runner.KEPT_BYTES_PER_ROW["simulate"], rows * runner.WORKING_BYTES_PER_ROW["simulate"]


@pytest.fixture
def available_200_mib(monkeypatch: pytest.MonkeyPatch) -> int:
    """A machine with 200 MiB available: the default budget is half of it."""
    monkeypatch.setattr(hil.sweep.runner, "available_memory_bytes", lambda: 200 * MiB)
    return 100 * MiB


@pytest.mark.parametrize("batch_size", [None, 100_000])
def test_batches_are_sized_to_the_memory_budget(
    tmp_path: Path, available_200_mib: int, batch_size: int | None, capsys: pytest.CaptureFixture[str]
) -> None:
    """60 trials of 20 s are 182 MB of rows in one batch: at a budget of 100 MiB they run 31 at a time.

    A --batch-size over the budget is lowered with one warning line; the default is lowered silently.
    """
    matrix = _matrix(tmp_path, trials=60, duration_s=20.0)
    kept, working = _rows_bytes(20.0)
    fits = (available_200_mib - working) // kept
    argv = ["sweep", str(matrix), "--out", str(tmp_path / "out"), "--no-plot", "--quiet"]
    argv += ["--batch-size", str(batch_size)] if batch_size else []
    # Warmed up first: numba's kernel loaded, pyarrow imported (some 30 MB of objects that stay, whatever the batch).
    assert hil_main([*argv[:2], "--trials", "1", "--out", str(tmp_path / "warm"), "--quiet", "--no-plot"]) == 0
    tracemalloc.start()  # numpy's arrays are traced too
    try:
        assert hil_main(argv) == 0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["batch_size"] == fits and summary["trials"] == 60
    assert fits * kept + working <= available_200_mib < 60 * kept
    assert peak < available_200_mib + 8 * MiB, peak / MiB  # the rows a batch keeps, and the report's work
    warnings = capsys.readouterr().err.strip().splitlines()
    if batch_size is None:
        assert warnings == []
    else:
        [line] = warnings
        assert line.startswith("etcs-hil: warning: --batch-size 100000: ") and f"batches of {fits} instead" in line
        assert "100 MiB" in line and len(line) <= 300


def test_a_trial_that_does_not_fit_the_budget_alone_is_refused_in_one_line(
    tmp_path: Path, available_200_mib: int, capsys: pytest.CaptureFixture[str]
) -> None:
    """200 s of case 1 keep 30 MB of rows and take 26 MB more for the report: over a budget of 50 MiB."""
    del available_200_mib
    matrix = _matrix(tmp_path, trials=1, duration_s=200.0)
    out = tmp_path / "out"
    assert hil_main(["sweep", str(matrix), "--out", str(out), "--max-memory", str(50 / 1024), "--quiet"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "case1.yaml (200 s, 200001 rows) needs 53.4 MiB" in line and "budget of 50 MiB" in line
    assert "duration_s" in line and not out.exists()


def test_the_default_budget_refuses_a_trial_over_its_cap_on_any_machine(tmp_path: Path) -> None:
    """20 000 s at 1 ms: 20 000 001 rows, 3 GB kept and 2.6 GB of report work, over the 4 GiB cap."""
    matrix = _matrix(tmp_path, trials=1, duration_s=20_000.0)
    done = _cli("sweep", str(matrix), "--out", str(tmp_path / "out"))
    line = _one_error_line(done.stderr)
    assert done.returncode == 2 and "needs 5.22 GiB" in line and "at most 4 GiB" in line, line
    assert not (tmp_path / "out").exists()


def test_max_memory_over_the_available_memory_is_lowered_with_a_warning(
    tmp_path: Path, available_200_mib: int, capsys: pytest.CaptureFixture[str]
) -> None:
    del available_200_mib
    matrix = _matrix(tmp_path, trials=1, duration_s=0.05)
    assert hil_main(["sweep", str(matrix), "--out", str(tmp_path / "out"), "--max-memory", "1000", "--quiet",
                     "--no-plot"]) == 0  # fmt: skip
    [line] = capsys.readouterr().err.strip().splitlines()
    assert line == "etcs-hil: warning: --max-memory 1000: only 200 MiB is available: 200 MiB instead"


# -- workers and schedulers ------------------------------------------------------------------


def test_more_workers_than_cores_are_capped_at_the_cores(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cores = usable_cores()
    matrix = _matrix(tmp_path, trials=2, duration_s=0.05)
    out = tmp_path / "out"
    assert hil_main(["sweep", str(matrix), "--out", str(out), "--workers", str(cores + 3), "--no-plot",
                     "--quiet"]) == 0  # fmt: skip
    assert json.loads((out / "summary.json").read_text())["workers"] == cores
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("etcs-hil: warning:")]
    assert warnings == [f"etcs-hil: warning: --workers {cores + 3}: this machine has {cores} usable cores: "
                        f"{cores} workers instead"]  # fmt: skip


def test_a_remote_clusters_batches_are_sized_to_its_workers_memory(tmp_path: Path) -> None:
    """Over --scheduler, the workers' own memory limit decides (here 1 GiB: 512 MiB a batch), not this machine's."""
    from dask.distributed import LocalCluster

    matrix = _matrix(tmp_path, trials=20, duration_s=200.0)
    kept, working = _rows_bytes(200.0)
    out = tmp_path / "out"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=1024 * MiB,
                      dashboard_address=None) as cluster:  # fmt: skip
        # --batch-size 64 asked for: the memory budget lowers it (a default batch would be capped by its periods)
        assert hil_main(["sweep", str(matrix), "--out", str(out), "--scheduler", cluster.scheduler_address,
                         "--no-plot", "--quiet", "--batch-size", "64"]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    assert summary["batch_size"] == (512 * MiB - working) // kept == 16 and summary["trials"] == 20


def test_workers_that_die_running_a_batch_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A worker limited to 100 MiB is killed by its nanny once numba is loaded: Dask's KilledWorker, one line."""
    from dask.distributed import LocalCluster

    matrix = _matrix(tmp_path, trials=1, duration_s=0.05)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit=100 * MiB,
                      dashboard_address=None) as cluster:  # fmt: skip
        code = hil_main(["sweep", str(matrix), "--out", str(tmp_path / "out"), "--scheduler",
                         cluster.scheduler_address, "--no-plot", "--quiet"])  # fmt: skip
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "the Dask workers died running a batch (is their memory limit too small" in line


@pytest.mark.parametrize(
    ("address", "expected"),
    [
        ("tls://127.0.0.1:1", "TLS certificates"),  # a TypeError in Dask without a TLS configuration
        ("ucx://127.0.0.1:1", "UCX"),  # a TypeError in Dask without UCX
        ("", "a host and a port"),  # was taken for no scheduler at all: the whole sweep ran here
        ("inproc://127.0.0.1/1/1", "inside one process"),
        ("foo://a:1", "the scheme is one of"),
        ("tcp://127.0.0.1:99999", "a port in 1-65535"),
        ("tcp://" + "x" * 5000 + ":8786", "a host and a port"),
        ("x" * 5000, "a host and a port"),
    ],
)
def test_a_scheduler_address_that_cannot_be_used_is_one_short_line(
    tmp_path: Path, address: str, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    matrix = _matrix(tmp_path, trials=1, duration_s=0.05)
    out = tmp_path / "out"
    assert hil_main(["sweep", str(matrix), "--out", str(out), "--scheduler", address, "--quiet"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert expected in line and "x" * 41 not in line, line
    if not address.startswith(("tls:", "ucx:")):  # those two are refused by Dask, once the folder is made
        assert not out.exists()


# -- numba's environment -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("variable", "value"),
    [("NUMBA_NUM_THREADS", "0"), ("NUMBA_NUM_THREADS", "-1"), ("NUMBA_NUM_THREADS", "abc"),
     ("NUMBA_THREADING_LAYER", "bogus")],
)  # fmt: skip
def test_a_numba_variable_numba_would_crash_on_is_one_line_and_exit_2(tmp_path: Path, variable: str,
                                                                      value: str) -> None:  # fmt: skip
    matrix = _matrix(tmp_path, trials=1, duration_s=0.05)
    done = _cli("sweep", str(matrix), "--out", str(tmp_path / "out"), env={variable: value})
    line = _one_error_line(done.stderr)
    assert done.returncode == 2 and f"environment variable {variable}: expected " in line and f"'{value}'" in line


def test_a_numba_variable_is_checked_for_every_command(tmp_path: Path) -> None:
    done = _cli("simulate", str(CASE1), "--out", str(tmp_path / "out"), env={"NUMBA_NUM_THREADS": "0"})
    assert done.returncode == 2 and "NUMBA_NUM_THREADS" in _one_error_line(done.stderr)


def test_more_numba_threads_than_cores_are_lowered_and_unparsable_values_warned_in_one_line(tmp_path: Path) -> None:
    """NUMBA_NUM_THREADS=100000 was a segmentation fault at the first parallel kernel; NUMBA_OPT=abc 12 lines."""
    cores = usable_cores()
    matrix = _matrix(tmp_path, trials=3, duration_s=0.05)
    out = tmp_path / "out"
    done = _cli("sweep", str(matrix), "--out", str(out), "--no-plot", "--quiet",
                env={"NUMBA_NUM_THREADS": "100000", "NUMBA_OPT": "abc"})  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip().splitlines() == [
        f"etcs-hil: warning: NUMBA_NUM_THREADS=100000 is more than the {cores} usable cores: {cores} threads instead",
        "etcs-hil: warning: NUMBA_OPT='abc' in the environment is not a value numba can parse: ignored (numba's "
        "default)",
    ]
    assert json.loads((out / "summary.json").read_text())["trials"] == 3


def test_the_budget_counts_an_address_space_limit(tmp_path: Path) -> None:
    """Under ``ulimit -v 4 GiB`` a batch sized to MemAvailable alone (3.7 GiB) was a MemoryError traceback."""
    code = (
        "import resource\n"
        "resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, resource.RLIM_INFINITY))\n"
        "from hil.sweep.runner import available_memory_bytes\n"
        "print(available_memory_bytes())\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_GUARD_S,
                          cwd=ROOT, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    headroom = int(done.stdout)
    assert 0 < headroom < 3 * 2**30  # the limit less what the interpreter and its imports already map


@pytest.mark.parametrize("mode", ["simulate", "run"])
def test_sigterm_stops_a_sweep_of_long_trials_within_seconds(mode: str, tmp_path: Path) -> None:
    """2 000 s trials: a run-mode trial ignored the signal to its end (minutes), a simulate batch of 64 too.

    The run-mode trial now takes the stop event; a default simulate batch holds at most
    MAX_BATCH_PERIODS periods (one trial here). What finished is written, and no cut trial is a row.
    """
    from hil.sweep.runner import MAX_BATCH_PERIODS

    matrix = _matrix(tmp_path, trials=4, duration_s=2000)
    out = tmp_path / "long"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "sweep", str(matrix), "--out", str(out), "--no-plot",
                             "--quiet", "--mode", mode], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    try:
        partial = out / "trials.partial.csv"
        deadline = time.monotonic() + HANG_GUARD_S
        while not partial.exists():  # created when the batches start
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.1)
        time.sleep(2.0)  # inside the first trial
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=HANG_GUARD_S)  # minutes before
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, err
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["completed"] and summary["trials"] < 4
    with (out / "trials.csv").open(newline="") as table:
        rows = list(csv.DictReader(table))
    assert all(row["verdict"] == "pass" for row in rows)  # a trial cut short is not a (failed) row
    if mode == "simulate":
        assert summary["batch_size"] == max(1, MAX_BATCH_PERIODS // 2_000_001)
