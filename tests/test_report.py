"""`etcs-hil report LOG`: a run's own bus.log judged again, and logs that were tampered with.

One short lock-step run of case 1 (0.4 s) is made once; its bus.log is reported as is,
with a bound violation written into it, with foreign traffic on its channel and another,
and restamped as a capture of a lock-step loop on wall time.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import cast
from xml.etree import ElementTree

import numpy as np
import pytest

from dbc.contract import STATUS, frame_crc, load_contract
from hil.cli import main
from tests.conftest import ROOT, SCENARIOS

CASE1 = SCENARIOS / "case1.yaml"
DURATION = "0.4"
CONTRACT = load_contract()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    code = main(["run", str(CASE1), "--duration", DURATION, "--out", str(out), "--no-plot", "--quiet"])
    assert code == 0
    return out


def report(log: Path, out: Path, *extra: str) -> tuple[int, dict]:
    code = main(["report", str(log), "--out", str(out), "--no-plot", "--quiet", *extra])
    path = out / "report.json"
    return code, json.loads(path.read_text()) if path.exists() else {}


def same_metrics(ours: dict, theirs: dict) -> None:
    """Equal but for the codec's resolution: angles 1e-4 rad, voltages 1 mV."""
    for key in ("settling_time_s", "overshoot_pct", "angle_bound_violations", "error_bound_violations",
                "end_stop_impacts", "command_timeout_time_s", "duration_s"):  # fmt: skip
        assert ours[key] == pytest.approx(theirs[key], abs=1e-9), key
    for key in ("max_abs_error_rad", "final_abs_error_rad", "min_margin_to_bounds_rad"):
        assert ours[key] == pytest.approx(theirs[key], abs=1.01e-4), key
    for key in ("peak_abs_v", "rms_v"):
        assert ours["voltage"][key] == pytest.approx(theirs["voltage"][key], abs=1.01e-3), key
    assert [w["samples"] for w in ours["windows"]] == [w["samples"] for w in theirs["windows"]]


def test_a_runs_bus_log_gives_the_runs_metrics_and_verdict(run_dir: Path, tmp_path: Path) -> None:
    junit = tmp_path / "junit.xml"
    code, ours = report(run_dir / "bus.log", tmp_path / "out", "--scenario", str(CASE1), "--junit", str(junit))
    theirs = json.loads((run_dir / "report.json").read_text())
    assert code == 0 and ours["verdict"] == theirs["verdict"] == "pass"
    for key in ("violations", "timeouts", "episode_counts", "rows", "data_end_s"):
        assert ours[key] == theirs[key], key
    same_metrics(ours["metrics"], theirs["metrics"])
    assert ours["time_base"] == "cycle" and ours["channel"] == "etcs"
    assert ours["receive"]["rejected"] == {} and ours["receive"]["lost_frames"] == 0
    assert set(ours["foreign"]) >= {"unknown_id", "extended", "remote", "error", "fd", "other_channel"}
    assert sum(ours["foreign"].values()) == 0
    assert all(entry["kept"] for entry in ours["cycle_times"].values() if entry["meaningful"])
    provenance = ours["provenance"]
    assert provenance["input_sha256"] == __import__("hashlib").sha256((run_dir / "bus.log").read_bytes()).hexdigest()
    assert {"etcs_hil", "python_can", "cantools", "report_time_utc"} <= set(provenance)
    suite = ElementTree.parse(junit).getroot()
    cases = {case.get("name"): case for case in suite.iter("testcase")}
    assert set(cases) == set(ours["checks"]) >= {"angle_bound", "error_bound", "command_timeouts", "rejected_frames",
                                                  "cycle_times"}  # fmt: skip
    assert suite.get("failures") == "0" and not any(case.find("failure") is not None for case in cases.values())


def test_without_a_scenario_one_window_spans_the_log(run_dir: Path, tmp_path: Path) -> None:
    code, ours = report(run_dir / "bus.log", tmp_path / "out")
    assert code == 0 and ours["plant_profile"] == "recorded" and ours["controller"] == "ablf"
    (window,) = ours["metrics"]["windows"]
    assert window["from_s"] == 0.0 and window["to_s"] == pytest.approx(float(DURATION))
    assert window["samples"] == ours["rows"]


def rewrite(log: Path, out: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    """``log`` with each line passed through ``edit(line) -> list of lines``."""
    lines = log.read_text().splitlines(keepends=True)
    out.write_text("".join(new for line in lines for new in edit(line)))
    return out


def test_an_injected_bound_violation_exits_1_with_its_episode(run_dir: Path, tmp_path: Path) -> None:
    message = CONTRACT.message(STATUS)
    status_row = iter(range(10**9))
    high = 0.5  # case 1's k_c high

    def lift(line: str) -> list[str]:
        head, _, data = line.partition("110#")
        if not data:
            return [line]
        row = next(status_row)
        if not 200 <= row < 230:
            return [line]
        payload, _, direction = data.partition(" ")
        values = dict(cast(dict, message.decode(bytes.fromhex(payload.strip()), decode_choices=False)))
        values["ThrottleAngle"] = high + 0.01 * (1 + (row - 200) % 5)  # 10..50 mrad past the bound
        new = bytearray(message.encode(values, strict=False))
        new[0] = frame_crc(message.frame_id, new)
        return [f"{head}110#{new.hex().upper()}" + (f" {direction}" if direction else "\n")]

    log = rewrite(run_dir / "bus.log", tmp_path / "violated.log", lift)
    junit = tmp_path / "junit.xml"
    code, ours = report(log, tmp_path / "out", "--scenario", str(CASE1), "--junit", str(junit))
    assert code == 1 and ours["verdict"] == "fail" and ours["reasons"]
    (episode,) = [v for v in ours["violations"] if v["kind"] == "angle_bound"]
    assert episode["start_s"] == pytest.approx(0.200, abs=1e-9)
    assert episode["duration_s"] == pytest.approx(0.030, abs=1e-9)
    assert episode["depth_rad"] == pytest.approx(0.05, abs=1.01e-4)
    assert (tmp_path / "out" / "trace.csv").exists()
    failures = [
        c.get("name") for c in ElementTree.parse(junit).getroot().iter("testcase") if c.find("failure") is not None
    ]
    assert "angle_bound" in failures


def test_foreign_traffic_on_the_channel_and_beside_it_changes_no_metric(run_dir: Path, tmp_path: Path) -> None:
    def add_traffic(line: str) -> list[str]:
        stamp, channel, frame = line.split()[:3]
        return [
            line,
            f"{stamp} {channel} 7DF#0201050000000000\n",  # an OBD request: unknown ID
            f"{stamp} {channel} 18DAF110#0102\n",  # extended
            f"{stamp} {channel} 20000080#0000000000000000\n",  # error frame
            f"{stamp} can9 {frame}\n",  # the same frame on another channel: no stale counter
        ]

    log = rewrite(run_dir / "bus.log", tmp_path / "busy.log", add_traffic)
    _, plain = report(run_dir / "bus.log", tmp_path / "plain", "--scenario", str(CASE1))
    code, busy = report(log, tmp_path / "busy", "--scenario", str(CASE1))
    assert code == 0 and busy["channel"] == "etcs"
    assert busy["metrics"] == plain["metrics"] and busy["receive"] == plain["receive"]
    frames = plain["frames"]
    assert busy["foreign"] == {"unknown_id": frames, "extended": frames, "remote": 0, "error": frames, "fd": 0,
                               "other_channel": frames}  # fmt: skip
    code, other = report(log, tmp_path / "other", "--scenario", str(CASE1), "--channel", "can9")
    assert code == 0 and other["metrics"] == plain["metrics"] and other["foreign"]["other_channel"] == 3 * frames


def test_a_lockstep_capture_on_wall_time_is_measured_in_plant_time(run_dir: Path, tmp_path: Path) -> None:
    """As candump records a lock-step run between two processes: 27 s of wall time for each 1 s of plant time."""
    rng = np.random.default_rng(1)
    epoch = 946684800.0
    wall = {}

    def restamp(line: str) -> list[str]:
        stamp, rest = line.split(" ", 1)
        plant = float(stamp[1:-1]) - epoch
        tick = round(plant / 1e-3)
        if tick not in wall:
            wall[tick] = 1.7e9 + tick * 0.027 + float(rng.uniform(0, 0.005))
        wall[tick] += float(rng.uniform(1e-6, 2e-4))  # each frame a little after the one before
        return [f"({wall[tick]:.6f}) {rest}"]

    log = rewrite(run_dir / "bus.log", tmp_path / "capture.log", restamp)
    _, plain = report(run_dir / "bus.log", tmp_path / "plain", "--scenario", str(CASE1))
    code, captured = report(log, tmp_path / "capture", "--scenario", str(CASE1))
    assert code == 0 and captured["time_base"] == "cycle"
    assert captured["metrics"] == plain["metrics"]
    assert not any(entry["meaningful"] for entry in captured["cycle_times"].values())
    _, logged = report(log, tmp_path / "log", "--scenario", str(CASE1), "--time-base", "log")
    assert logged["time_base"] == "log" and logged["metrics"]["duration_s"] > 10


def one_line_error(capsys: pytest.CaptureFixture[str], *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and err.startswith("etcs-hil: error: "), err
    for word in words:
        assert word in err, err
    return err


def test_bad_input_is_one_line_and_exit_2(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "out")
    assert main(["report", str(tmp_path / "missing.log"), "--out", out]) == 2
    one_line_error(capsys, "missing.log", "no such file")
    text = tmp_path / "capture.txt"
    text.write_text("(1.0) can0 110#00\n")
    assert main(["report", str(text), "--out", out]) == 2
    one_line_error(capsys, "capture.txt", "expected a CAN log")
    lines = (run_dir / "bus.log").read_text().splitlines(keepends=True)
    broken = tmp_path / "broken.log"
    broken.write_text("".join([*lines[:99], "(946684800.019000) etcs 110#ZZ\n", *lines[99:]]))
    assert main(["report", str(broken), "--out", out, "--no-plot"]) == 2
    one_line_error(capsys, "broken.log", "line 100", "--skip-bad")
    code, skipped = report(broken, tmp_path / "skipped", "--skip-bad")
    assert code == 0 and skipped["malformed_lines"] == 1 and "line 100" in skipped["unreadable"]
    other_dbc = tmp_path / "other.dbc"
    other_dbc.write_text('VERSION ""\nBS_:\nBU_: A\nBO_ 1 M: 1 A\n SG_ S : 0|8@1+ (1,0) [0|255] "" A\n')
    assert main(["report", str(run_dir / "bus.log"), "--out", out, "--dbc", str(other_dbc)]) == 2
    one_line_error(capsys, "does not fit the code")
    assert main(["report", str(run_dir / "bus.log"), "--out", out, "--channel", "can7"]) == 2
    one_line_error(capsys, "--channel can7", "etcs")


def test_the_command_runs_as_a_process(run_dir: Path, tmp_path: Path) -> None:
    """The entry point as CI calls it: exit 2 and one line for a missing file, 0 and the folder for a good log."""
    missing = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(tmp_path / "none.log")],
                             cwd=ROOT, capture_output=True, text=True, check=False)  # fmt: skip
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1
    good = subprocess.run(
        [sys.executable, "-m", "hil.cli", "report", str(run_dir / "bus.log"), "--dbc", str(ROOT / "dbc" / "etcs.dbc"),
         "--out", str(tmp_path / "out"), "--no-plot", "--quiet", "--fail-on", "rejected_frames,cycle_times"],
        cwd=ROOT, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert good.returncode == 0, good.stderr
    assert good.stdout.strip() == str(tmp_path / "out")


def test_the_default_folder_names_the_runs_folder(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every run's log is bus.log: the default output folder tells them apart, and is never beside the input."""
    monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in run_dir.iterdir())
    assert main(["report", str(run_dir / "bus.log"), "--no-plot", "--quiet"]) == 0
    assert (tmp_path / "out" / f"{run_dir.name}-bus-report" / "report.json").is_file()
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_a_log_shorter_than_its_scenario_is_named_and_fails_with_fail_on_coverage(
    run_dir: Path, tmp_path: Path
) -> None:
    # run_dir's run lasted DURATION s of case 1's 1 s (a late recorder or a cut capture looks the same).
    code, plain = report(run_dir / "bus.log", tmp_path / "plain", "--scenario", str(CASE1))
    assert code == 0 and plain["verdict"] == "pass"
    coverage = plain["checks"]["coverage"]
    assert not coverage["passed"] and not coverage["gating"]
    assert f"spans {float(DURATION) + 0.001:.3f} s of the scenario's 1 s" in coverage["message"]
    assert any("partial capture" in reason for reason in plain["reasons"])
    code, gated = report(run_dir / "bus.log", tmp_path / "gated", "--scenario", str(CASE1), "--fail-on", "coverage")
    assert code == 1 and gated["verdict"] == "fail"
    # Against a scenario as long as the run, the same log covers it.
    short = tmp_path / "short.yaml"
    short.write_text(f"base: {CASE1}\nduration_s: {DURATION}\n")
    code, whole = report(run_dir / "bus.log", tmp_path / "whole", "--scenario", str(short), "--fail-on", "coverage")
    assert code == 0 and whole["checks"]["coverage"]["passed"]


def test_fail_on_coverage_without_a_scenario_is_refused_in_one_line(run_dir: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "hil.cli", "report", str(run_dir / "bus.log"), "--out", str(tmp_path / "o"),
         "--fail-on", "coverage", "--no-plot"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "--scenario" in result.stderr


def test_a_logs_trace_gets_the_scenarios_reference_in_place_and_any_other_trace_a_copy() -> None:
    """A long log's trace is held once: with_scenario_reference fills a column-major trace's rows where it is."""
    from emulator.scenario import load_scenario
    from emulator.trace import COLUMNS, Trace
    from hil.logs.judge import with_scenario_reference

    scenario = load_scenario(SCENARIOS / "case1.yaml")
    rows = np.full((50, len(COLUMNS)), np.nan, order="F")
    rows[:, COLUMNS.index("t")] = np.arange(50) * 1e-3
    rows[:, COLUMNS.index("theta")] = 0.1
    filled, source = with_scenario_reference(Trace(rows), scenario)
    assert np.shares_memory(filled.data, rows) and source["target"]["scenario_rows"] == 50
    assert np.isfinite(rows[:, COLUMNS.index("theta_ref")]).all()  # filled where it was
    row_major = np.ascontiguousarray(np.where(np.isnan(rows), np.nan, rows))
    row_major[:, COLUMNS.index("theta_ref")] = np.nan
    copied, _ = with_scenario_reference(Trace(row_major), scenario)
    assert not np.shares_memory(copied.data, row_major)
    assert np.isnan(row_major[:, COLUMNS.index("theta_ref")]).all()  # the caller's trace as it was
    assert np.array_equal(copied.data, filled.data, equal_nan=True)
