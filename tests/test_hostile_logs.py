"""Hostile logs, second round: files that are no files, reads that never end, sizes taken from timestamps.

Every command that reads a log (``report``, ``replay``, ``resim``, ``diff``) is run as a real
process: a link to /dev/zero, a FIFO or a folder is refused in one line; SIGTERM inside the
read of a terabyte without a newline ends it with 143; a status stamped 10⁴ s late, a window
of 10⁶ s, 30 000 frames sharing one timestamp, a gap of 10⁶ s, a speed of 1e-9, timestamps of
±1e308 and ``--loop 10¹²`` over nothing are refused in one line or run in bounded time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from dbc.contract import STATUS, Contract, load_contract
from hil.logs.decode import decode_log
from hil.logs.diff import (
    MAX_PARTNERS,
    StopRequestedError,
    Tolerances,
    closest_partner,
    compare_logs,
    partner_windows,
)
from hil.logs.reader import LogFrames
from hil.logs.replay import Timeline
from hil.logs.resim import MAX_RESIM_SUBSTEPS, request_schedule
from hil.logs.resim import StopRequestedError as ResimStopped
from hil.rig.closed_loop import run_virtual
from tests.conftest import ROOT, case

SCENARIO = ROOT / "scenarios" / "case1.yaml"
#: Longest error line a command may print.
ERROR_CHARS = 300
#: Hang guards: generous, never a claim about speed.
GUARD_S = 120


@pytest.fixture(scope="module")
def bus_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real 0.3 s lock-step closed-loop run's candump log (plant-time stamps from 946684800 s)."""
    scenario, params = case("case1")
    path = tmp_path_factory.mktemp("hostile-logs") / "bus.log"
    run_virtual(replace(scenario, duration_s=0.3), params, load_contract(), "lockstep", log_path=path)
    return path


def etcs_hil(*argv: str | Path, cwd: Path, timeout: float = GUARD_S) -> subprocess.CompletedProcess[str]:
    """``etcs-hil ARGV`` in a process of its own (killed by the hang guard)."""
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, check=False, cwd=cwd)  # fmt: skip


def one_error_line(done: subprocess.CompletedProcess[str], *expected: str) -> str:
    """The command failed with exit 2 and one error line holding every ``expected`` text; returns the line."""
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert "Traceback" not in done.stderr
    *usage, line = done.stderr.strip().splitlines()
    # argparse's refusals come after its usage block, as every flag's do
    assert not usage or (usage[0].startswith("usage: ") and all(u.startswith(" ") for u in usage[1:])), done.stderr
    assert line.startswith("etcs-hil") and ": error: " in line and len(line) <= ERROR_CHARS, line
    for text in expected:
        assert text in line, line
    return line


def command_line(command: str, log: Path, real_log: Path) -> list[str | Path]:
    """The command's arguments for ``log`` (diff compares it with a real log, so B is the one checked)."""
    argv: dict[str, list[str | Path]] = {
        "report": ["report", log, "--no-plot"],
        "replay": ["replay", log, "--ignore-timestamps"],
        "resim": ["resim", log, "--scenario", SCENARIO],
        "diff": ["diff", real_log, log],
    }
    return argv[command]


COMMANDS = ("report", "replay", "resim", "diff")


# --- 9: only regular files are read ----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["/dev/zero", "fifo", "folder"])
@pytest.mark.parametrize("command", COMMANDS)
def test_a_log_linked_to_a_device_fifo_or_folder_is_refused_in_one_line(
    command: str, kind: str, bus_log: Path, tmp_path: Path
) -> None:
    if kind == "fifo":
        target = tmp_path / "pipe"
        os.mkfifo(target)  # nobody writes: opening it to read would block for ever
    elif kind == "folder":
        target = tmp_path / "folder"
        target.mkdir()
    else:
        target = Path(kind)  # reads zeros for ever
    link = tmp_path / "capture.log"
    link.symlink_to(target)
    done = etcs_hil(*command_line(command, link, bus_log), cwd=tmp_path)
    what = {"/dev/zero": "a character device", "fifo": "a FIFO", "folder": "a folder"}[kind]
    one_error_line(done, "capture.log: expected a CAN log", what)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_link_to_a_regular_log_is_read(command: str, bus_log: Path, tmp_path: Path) -> None:
    link = tmp_path / "capture.log"
    link.symlink_to(bus_log)
    done = etcs_hil(*command_line(command, link, bus_log), cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]


def test_a_fifo_put_in_place_after_the_check_is_never_opened_blocking(tmp_path: Path) -> None:
    from etcs_common.errors import ConfigError
    from hil.logs.reader import open_regular

    pipe = tmp_path / "swapped.log"
    os.mkfifo(pipe)
    done = threading.Event()
    outcome: list[BaseException] = []

    def attempt() -> None:
        try:
            open_regular(pipe).close()
        except BaseException as exc:  # the test looks at what it was
            outcome.append(exc)
        done.set()

    thread = threading.Thread(target=attempt, daemon=True)
    thread.start()
    if not done.wait(GUARD_S):
        with pipe.open("wb"):  # a writer lets the blocked open return, so the thread ends
            pass
        pytest.fail("opening the FIFO blocked")
    assert len(outcome) == 1 and isinstance(outcome[0], ConfigError)
    assert "expected a CAN log as a regular file, but got a FIFO" in str(outcome[0])


# --- 9: SIGTERM inside every long loop ------------------------------------------------------------------


def _position_in(pid: int, path: Path) -> int | None:
    """How far process ``pid`` has read ``path`` (the largest offset of its descriptors on it), None if not open."""
    best = None
    fds = Path(f"/proc/{pid}/fd")
    try:
        for fd in fds.iterdir():
            try:
                if str(fd.readlink()) != str(path):
                    continue
                info = (Path(f"/proc/{pid}/fdinfo") / fd.name).read_text()
            except OSError:
                continue
            pos = int(info.split("pos:", 1)[1].split()[0])
            best = pos if best is None else max(best, pos)
    except OSError:
        return None
    return best


def _terabyte_without_a_newline(path: Path) -> Path:
    with path.open("wb") as f:
        f.truncate(1 << 40)  # sparse: no disk used; a read of it takes minutes
    return path


@pytest.mark.skipif(not Path("/proc/self/fdinfo").is_dir(), reason="needs /proc to see how far the read got")
@pytest.mark.parametrize(
    ("command", "suffix"),
    [("report", ".log"), ("diff", ".log"), ("resim", ".log"), ("replay", ".log"), ("report", ".asc"),
     ("diff", ".asc"), ("resim", ".trc")],
)  # fmt: skip
def test_sigterm_ends_the_read_of_a_terabyte_line_with_143(
    command: str, suffix: str, bus_log: Path, tmp_path: Path
) -> None:
    huge = _terabyte_without_a_newline(tmp_path / f"huge{suffix}")
    argv = command_line(command, huge, bus_log)
    child = subprocess.Popen([sys.executable, "-m", "hil.cli", *map(str, argv)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, cwd=tmp_path)  # fmt: skip
    try:
        deadline = time.monotonic() + GUARD_S
        while (_position_in(child.pid, huge) or 0) < (1 << 22):  # 4 MiB read: inside the loop over the line
            assert child.poll() is None, child.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "the command never started reading"
            time.sleep(0.02)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=GUARD_S)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == 143, err[-2000:]
    assert "Traceback" not in err and "stopped by SIGTERM" in err


def _numbered_lines(path: Path, frames: int) -> Path:
    with can.Logger(path) as writer:
        for k in range(frames):
            writer(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x0F0, is_extended_id=False, data=b"\x01"))
    return path


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_a_stop_request_ends_python_cans_readers_within_a_block_of_lines(suffix: str, tmp_path: Path) -> None:
    log = _numbered_lines(tmp_path / f"many{suffix}", 40_000)
    asked = []

    def stop() -> bool:
        asked.append(True)
        return True

    frames = LogFrames(log, stop=stop)
    try:
        read = sum(1 for _ in frames)
    finally:
        frames.close()
    assert asked and frames.stopped_by_request
    assert read < 40_000 and frames.summary() is None  # stopped, not damaged


def test_a_stop_request_is_seen_where_no_frame_comes(bus_log: Path, tmp_path: Path, contract: Contract) -> None:
    log = tmp_path / "blank-then-frames.log"
    log.write_bytes(b"\n" * (3 << 20) + bus_log.read_bytes())  # 3 MiB of blank lines, then a run
    decoded = decode_log(log, contract, stop=lambda: True)
    assert decoded.frames == 0  # stopped in the blank stretch, before the frames
    assert decode_log(log, contract).frames > 0


def test_a_stop_request_ends_the_resim_schedule() -> None:
    stop = threading.Event()
    stop.set()
    with pytest.raises(ResimStopped):
        request_schedule(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), periods=10_000, substeps=10,
                         step_s=1e-4, timeout_s=0.02, stop=stop)  # fmt: skip


def test_a_stop_request_ends_the_diff_alignment() -> None:
    t = np.arange(1000) * 1e-3
    lo, hi = partner_windows(t, t, 0.0005)
    with pytest.raises(StopRequestedError):
        closest_partner(t, t, lo, hi, stop=lambda: True)


# --- 10: sizes from timestamps ----------------------------------------------------------------------------


def _shift_after(source: Path, target: Path, after_line: int, shift_s: float) -> Path:
    """``source`` with every line after ``after_line`` stamped ``shift_s`` later (a gap in the capture)."""
    lines = source.read_text().splitlines(keepends=True)
    out = lines[:after_line]
    for line in lines[after_line:]:
        stamp, rest = line[1:].split(")", 1)
        out.append(f"({float(stamp) + shift_s:.6f}){rest}")
    target.write_text("".join(out))
    return target


def test_resim_refuses_a_gap_beyond_its_cap_naming_it(bus_log: Path, tmp_path: Path) -> None:
    gapped = _shift_after(bus_log, tmp_path / "gapped.log", len(bus_log.read_text().splitlines()) // 2, 1e4)
    done = etcs_hil("resim", gapped, "--scenario", SCENARIO, "--time-base", "log", cwd=tmp_path)
    line = one_error_line(done, "gapped.log: expected statuses spanning at most 4e+07 plant sub-steps",
                          "the largest gap: 10000 s (10000001 periods) after the status at 0.149 s")  # fmt: skip
    assert str(MAX_RESIM_SUBSTEPS // 10) in line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("resim.json"))


def test_diff_refuses_a_window_wider_than_a_second(bus_log: Path, tmp_path: Path) -> None:
    done = etcs_hil("diff", bus_log, bus_log, "--time-window", "1e6", cwd=tmp_path)
    one_error_line(done, "--time-window: expected a finite number >= 0 and <= 1, but got '1e6'")


def test_diff_of_thirty_thousand_statuses_sharing_one_timestamp_ends(
    bus_log: Path, tmp_path: Path, contract: Contract
) -> None:
    status_id = f"{contract.message(STATUS).frame_id:03X}#"
    statuses = [line.split(")", 1)[1] for line in bus_log.read_text().splitlines() if status_id in line]
    copies = -(-30_000 // len(statuses))
    same = tmp_path / "one-stamp.log"
    same.write_text("".join(f"(946684800.000000){rest}\n" for rest in statuses * copies))
    report = tmp_path / "diff.json"
    done = etcs_hil("diff", same, same, "--time-base", "log", "--report", report, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(report.read_text())
    assert summary["messages"][STATUS]["matched_a"] == len(statuses) * copies >= 30_000


def test_partner_windows_hold_every_frame_of_a_narrow_window_and_at_most_the_cap_of_a_wide_one() -> None:
    t = np.sort(np.random.default_rng(7).uniform(0, 1, 5000))
    narrow_lo, narrow_hi = partner_windows(t, t, 1e-4)
    assert np.array_equal(narrow_lo, np.searchsorted(t, t - 1e-4, side="left"))
    assert np.array_equal(narrow_hi, np.searchsorted(t, t + 1e-4, side="right"))
    lo, hi = partner_windows(t, t, 1.0)
    assert np.all(hi - lo == MAX_PARTNERS)
    assert np.all((lo <= np.arange(len(t))) & (np.arange(len(t)) < hi))  # each frame's own place is among them
    same = np.zeros(1000)
    lo, hi = partner_windows(same, same, 0.0)
    assert np.all((lo <= np.arange(1000)) & (np.arange(1000) < hi))  # the k-th of equal times faces the k-th


def test_a_log_against_itself_is_equal_exactly_whatever_the_window(bus_log: Path, contract: Contract) -> None:
    decoded = decode_log(bus_log, contract)
    result = compare_logs(decoded, decoded, contract, Tolerances({}), window_s=1.0)
    assert result.passed
    assert {s.max_diff.abs_diff for s in result.signals if s.max_diff is not None} == {0.0}


# --- 11: replay says what it plans, shortens long gaps, refuses what never ends ----------------------------


def _candump(path: Path, stamps: list[str]) -> Path:
    path.write_text("".join(f"({stamp}) can0 0F0#{k % 256:02X}\n" for k, stamp in enumerate(stamps)))
    return path


def test_replay_shortens_a_gap_of_a_million_seconds_and_says_so(tmp_path: Path) -> None:
    log = _candump(tmp_path / "gap.log", ["1000.000000", "1000.100000", "1001000.000000", "1001000.100000"])
    report = tmp_path / "replay.json"
    done = etcs_hil("replay", log, "--report", report, "--max-gap", "1", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    first = done.stderr.splitlines()[0]
    assert "4 frames a pass, 1.200 s of log, planned 1.200 s" in first
    assert "1 gap over 1 s shortened (999999 s of log left out)" in first
    assert "shortened 1 gap of more than 1 s to it" in done.stdout
    summary = json.loads(report.read_text())
    assert summary["sent"] == 4 and summary["gaps_shortened"] == 1 and summary["completed"]
    assert summary["planned_s"] == pytest.approx(1.2) and summary["log_s"] == pytest.approx(1.2)
    assert summary["gap_time_removed_s"] == pytest.approx(999998.9)
    assert summary["max_gap_s"] == 1.0


def test_replay_shortens_gaps_by_default_to_ten_seconds(tmp_path: Path) -> None:
    """Without --max-gap a gap of 1e6 s still ends in seconds; a gap of 9 s would be kept (it is below the cap)."""
    log = _candump(tmp_path / "gap.log", ["0.000000", "1000000.000000"])
    report = tmp_path / "replay.json"
    done = etcs_hil("replay", log, "--report", report, "--speed", "100", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "1 gap over 10 s shortened" in done.stderr.splitlines()[0]
    summary = json.loads(report.read_text())
    assert summary["max_gap_s"] == 10.0 and summary["planned_s"] == pytest.approx(0.1)


def test_replay_refuses_a_plan_beyond_seven_days_in_one_line(tmp_path: Path) -> None:
    log = _candump(tmp_path / "short.log", ["5.000000", "5.500000", "6.000000"])
    done = etcs_hil("replay", log, "--speed", "1e-9", cwd=tmp_path)
    one_error_line(done, "short.log: expected a replay planned for at most 604800 s (7 days)",
                   "at --speed 1e-09 make 1e+09 s")  # fmt: skip
    done = etcs_hil("replay", log, "--loop", str(10**12), cwd=tmp_path)
    one_error_line(done, "short.log: expected a replay planned for at most 604800 s")


def test_replay_of_stamps_at_the_ends_of_the_floats(tmp_path: Path) -> None:
    log = tmp_path / "ends.log"
    log.write_text("(-1e308) can0 0F0#00\n(1e308) can0 0F0#01\n")
    done = etcs_hil("replay", log, "--max-gap", "none", cwd=tmp_path)
    one_error_line(done, "ends.log: expected timestamps a replay can be timed by, but they go from -1e+308 to 1e+308")
    done = etcs_hil("replay", log, "--max-gap", "0.2", cwd=tmp_path)  # the gap shortened: a finite plan
    assert done.returncode == 0, done.stderr[-2000:]
    assert "planned 0.200 s" in done.stderr


def test_replay_refuses_a_loop_over_no_frame(tmp_path: Path) -> None:
    log = _candump(tmp_path / "few.log", ["5.000000", "5.500000"])
    done = etcs_hil("replay", log, "--loop", str(10**12), "--filter", "7FF", cwd=tmp_path)
    one_error_line(done, f"--loop {10**12}: expected a selection to repeat, but no frame of", "few.log is selected")


def test_replay_refuses_a_bad_max_gap(tmp_path: Path) -> None:
    log = _candump(tmp_path / "few.log", ["5.000000", "5.500000"])
    for bad in ("0", "-1", "inf", "nan", "soon"):
        done = etcs_hil("replay", log, "--max-gap", bad, cwd=tmp_path)
        one_error_line(done, f"argument --max-gap: expected a finite number > 0 or 'none', but got '{bad}'")


def test_timeline_is_the_recorded_offset_until_a_long_gap() -> None:
    stamps = [100.0, 100.25, 100.5, 100.125, 104.5, 104.75, 50.0, 104.8]
    timeline = Timeline(stamps[0], 1.0)
    offsets = [timeline.offset(ts) for ts in stamps]
    # Up to the gap: exactly ts - first. The gap of 4 s after 100.5 is 1 s; a stamp going back opens none.
    assert offsets[:4] == [0.0, 0.25, 0.5, 0.125]
    assert offsets[4:] == [1.5, 1.75, 1.5 + (50.0 - 104.5), 1.5 + (104.8 - 104.5)]
    assert timeline.shortened == 1 and timeline.removed_s == pytest.approx(3.0)
    assert timeline.span_s == pytest.approx(1.8)
    unlimited = Timeline(stamps[0], float("inf"))
    assert [unlimited.offset(ts) for ts in stamps] == [ts - stamps[0] for ts in stamps]


def test_long_names_on_the_status_lines_are_shortened(tmp_path: Path) -> None:
    """replay's start line echoed a 5000-character -c whole; record's last line a 250-character log name."""
    from tests.conftest import lonely_bus

    log = _candump(tmp_path / "short.log", ["5.000000", "5.001000"])
    done = etcs_hil("replay", log, "-c", "x" * 5000, "--speed", "100", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert max(map(len, (done.stdout + done.stderr).splitlines())) <= 300
    done = etcs_hil("record", tmp_path / ("y" * 240 + ".log"), *lonely_bus(), "--start-timeout", "0.1", cwd=tmp_path)
    assert done.returncode == 1 and "not written" in done.stderr, done.stderr[-2000:]
    assert max(map(len, done.stderr.splitlines())) <= 300
