"""SIGINT and SIGTERM at any moment: exit 130/143, one line, and every file written is complete.

Real processes, signalled at several moments: as soon as their handlers are in (during
the heavy imports, before the run), 0.2 s after the start, and well into the run. Nothing
here asserts how fast the machine is: whichever phase a signal lands in, the exit code,
the one stderr line and the consistency of whatever was written must hold.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulator.trace import Trace
from tests.conftest import ROOT, SCENARIOS, console, lonely_bus

CASE2 = str(SCENARIOS / "case2.yaml")
CODES = {"SIGINT": 130, "SIGTERM": 143}
#: candump -L lines as python-can's CanutilsLogWriter writes them.
LOG_LINE = re.compile(r"^\(\d+\.\d{6}\) \S+ [0-9A-F]{3}#[0-9A-F]{0,16}( [RT])?$")


def handlers_installed(pid: int) -> bool:
    """Whether the process catches SIGTERM yet (Python catches SIGINT from the start, SIGTERM only if told to)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(re.search(r"^SigCgt:\s*([0-9a-f]+)$", status, re.MULTILINE).group(1), 16)  # type: ignore[union-attr]
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def signal_at(cmd: list[str], sig: str, moment: float | None) -> tuple[int, str]:
    """Start ``cmd``, wait for its handlers (and ``moment`` s after the start), send ``sig``; (exit code, stderr)."""
    start = time.monotonic()
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = start + 60
        while not handlers_installed(child.pid) and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        if moment is not None:
            time.sleep(max(0.0, start + moment - time.monotonic()))
        assert child.poll() is None, "finished before the signal: give it a longer scenario"
        child.send_signal(getattr(signal, sig))
        _, err = child.communicate(timeout=120)
    finally:
        child.kill()
        child.wait()
    return child.returncode, err


def check_outputs(out: Path, err: str, prog: str, sig: str) -> str:
    """The files are either absent (stopped before the run) or complete and consistent; the phase it hit."""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    if err == f"{prog}: stopped by {sig} before the run started\n":
        assert not (out / "report.json").exists() and not (out / "trace.csv").exists()
        return "before the run"
    assert re.fullmatch(rf"{prog}: stopped by {sig} at t = [\d.]+ s of [\d.]+ s; everything up to there is written\n",
                        err), err  # fmt: skip
    text = (out / "report.json").read_text()
    report = json.loads(text, parse_constant=lambda c: pytest.fail(f"report.json is not strict JSON: {c}"))
    trace = Trace.read_csv(out / "trace.csv")
    assert report["completed"] is False and report["stopped_by"] == sig
    assert report["rows"] == len(trace) > 0 and report["data_end_s"] == trace["t"][-1]
    for window in report["metrics"]["windows"]:
        assert window["to_s"] <= report["data_end_s"] + 1e-9
    if (out / "bus.log").exists():
        lines = (out / "bus.log").read_text().splitlines()
        bad = [line for line in lines if not LOG_LINE.match(line)]
        assert not bad, bad[:3]
        assert sum(" 110#" in line for line in lines) == len(trace)  # every status logged is a trace row
    return "during the run"


MOMENTS = [None, 0.2, 1.5, 3.0]


@pytest.mark.slow
@pytest.mark.parametrize("moment", MOMENTS, ids=["handlers-in", "0.2s", "1.5s", "3s"])
def test_etcs_hil_run_stopped_by_a_signal(moment: float | None, tmp_path: Path) -> None:
    sig = "SIGTERM" if MOMENTS.index(moment) % 2 else "SIGINT"
    out = tmp_path / "out"
    # 600 s of lock-step: minutes of work, so the signal always lands before the end.
    code, err = signal_at([console("etcs-hil"), "run", CASE2, "--duration", "600", "--out", str(out)], sig, moment)
    assert code == CODES[sig], err
    phase = check_outputs(out, err, "etcs-hil", sig)
    if moment is not None and moment >= 3.0:
        assert phase == "during the run"  # by then the imports are long done, even on a loaded machine


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "moment", "engine"), [("SIGINT", 0.2, []), ("SIGTERM", 2.0, ["--reference"])])
def test_etcs_hil_simulate_stopped_by_a_signal(sig: str, moment: float, engine: list[str], tmp_path: Path) -> None:
    out = tmp_path / "out"
    # 600 s: a minute of work on the reference path (the compiled default ends it in about a second).
    argv = [console("etcs-hil"), "simulate", CASE2, "--duration", "600", *engine, "--out", str(out)]
    code, err = signal_at(argv, sig, moment)
    assert code == CODES[sig], err
    check_outputs(out, err, "etcs-hil", sig)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_etcs_controller_stopped_by_a_signal_writes_its_report(sig: str, tmp_path: Path) -> None:
    report = tmp_path / "controller.json"
    child = subprocess.Popen(
        [console("etcs-controller"), CASE2, "--ready", "--report", str(report), *lonely_bus()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "READY"
        child.send_signal(getattr(signal, sig))
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == CODES[sig], err
    assert err.count("\n") == 1 and err.endswith(f"stopped by {sig}\n"), err
    data = json.loads(report.read_text())
    assert data["stopped_by"] == sig and data["statuses"] == 0


def test_etcs_controller_signalled_before_its_run(tmp_path: Path) -> None:
    report = tmp_path / "controller.json"
    code, err = signal_at([console("etcs-controller"), CASE2, "--report", str(report), *lonely_bus()],
                          "SIGTERM", None)  # fmt: skip
    assert code == 143, err
    assert err in ("etcs-controller: stopped by SIGTERM before the run started\n",) or err.endswith(
        "stopped by SIGTERM\n"
    ), err


def test_a_signal_inside_a_callback_that_swallows_exceptions_still_stops_the_command_in_one_line() -> None:
    """A SIGTERM handled inside a weakref callback (importlib's module locks use them) cannot raise there.

    Python would print its Interrupted as "Exception ignored in ..." (seven lines); the signal
    is sent again and handled outside the callback: one line, 143.
    """
    script = (
        "import argparse, os, signal, sys, time, weakref\n"
        "from etcs_common.cli import run_cli\n"
        "class Thing: pass\n"
        "def body(args):\n"
        "    thing = Thing()\n"
        "    ref = weakref.ref(thing, lambda _: (os.kill(os.getpid(), signal.SIGTERM), sum(range(10))))\n"
        "    del thing  # the callback runs now, and the signal is handled inside it\n"
        "    time.sleep(30)\n"
        "    return 0\n"
        "sys.exit(run_cli(body, lambda: argparse.ArgumentParser(prog='p'), sys.argv[1:], prog='p'))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                            check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 143
    assert result.stderr == "p: stopped by SIGTERM before the run started\n"
