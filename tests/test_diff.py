"""`etcs-hil diff`: two recorded runs compared signal by signal, aligned in plant time."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.contract import STATUS, Contract
from etcs_common.errors import ConfigError
from hil import cli
from hil.commands.diff import _decoder_options
from hil.logs.decode import DecodedLog, MessageArrays, decode_log
from hil.logs.diff import (
    DiffResult,
    Tolerance,
    Tolerances,
    closest_partner,
    compare_logs,
    parse_tolerances,
    partner_windows,
)
from tests.conftest import ROOT

#: The ETC_Status frame the perturbation tests rewrite, and by how much.
PERTURBED_T = 0.150
PERTURBATION_RAD = 0.05


@dataclass(frozen=True)
class Runs:
    a: Path
    b: Path  # the same scenario and law again: bit-identical in lock-step
    short: Path  # the same, 0.2 s instead of 0.3 s
    qlf: Path  # another control law


def _run(out: Path, channel: str, *extra: str, duration: str = "0.3") -> Path:
    argv = ["run", str(ROOT / "scenarios/case1.yaml"), "--duration", duration, "--out", str(out)]
    assert cli.main([*argv, "-c", channel, "--no-plot", "--quiet", *extra]) == 0
    return out / "bus.log"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Runs:
    root = tmp_path_factory.mktemp("diff-runs")
    return Runs(
        a=_run(root / "a", "test-diff-a"),
        b=_run(root / "b", "test-diff-b"),
        short=_run(root / "short", "test-diff-short", duration="0.2"),
        qlf=_run(root / "qlf", "test-diff-qlf", "--controller", "qlf"),
    )


def diff(*argv: str | Path) -> int:
    return cli.main(["diff", *map(str, argv)])


def _report(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _stamp(candump_line: str) -> float:
    return float(candump_line[1:].split(")", maxsplit=1)[0])


def perturb_status(source: Path, target: Path, contract: Contract, t: float, delta_rad: float) -> tuple[float, float]:
    """Copy a candump log, with the ETC_Status at ``t`` carrying another ThrottleAngle (CRC and counter still valid).

    Returns the original and the new angle.
    """
    message = contract.message(STATUS)
    lines = source.read_text(encoding="utf-8").splitlines()
    first_status = next(_stamp(line) for line in lines if f" {message.frame_id:03X}#" in line)
    for index, line in enumerate(lines):
        stamp, channel, frame, *rest = line.split()
        frame_id, _, payload = frame.partition("#")
        if int(frame_id, 16) != message.frame_id or abs(float(stamp[1:-1]) - first_status - t) > 1e-6:
            continue
        values = cast(dict[str, float], message.decode(bytes.fromhex(payload), decode_choices=False))
        original = float(values["ThrottleAngle"])
        encoder = contract.encoder(STATUS)
        encoder.counter = int(values["Counter"])
        physical = {k: float(v) for k, v in values.items() if k not in ("CRC", "Counter")}
        frame_out = encoder.encode({**physical, "ThrottleAngle": original + delta_rad})
        lines[index] = " ".join((stamp, channel, f"{frame_id}#{bytes(frame_out.data).hex().upper()}", *rest))
        target.write_text("\n".join(lines) + "\n", encoding="utf-8")
        changed = cast(dict[str, float], message.decode(bytes(frame_out.data), decode_choices=False))
        return original, float(changed["ThrottleAngle"])
    raise AssertionError(f"no ETC_Status at t = {t} in {source}")


# --- whole runs ---------------------------------------------------------------------------------


def test_lockstep_run_against_itself_and_a_repeat_is_equal_exactly(runs: Runs, tmp_path: Path) -> None:
    assert diff(runs.a, runs.a) == 0
    report_file = tmp_path / "diff.json"
    assert diff(runs.a, runs.b, "--report", report_file, "--quiet") == 0
    report = _report(report_file)
    assert report["verdict"] == "pass" and report["reasons"] == []
    assert report["first_difference"] is None and report["largest_difference"] is None
    assert {s["max_abs_diff"] for s in report["signals"]} == {0.0}  # bit-identical, not merely within tolerance
    names = {(s["message"], s["signal"]) for s in report["signals"]}
    assert ("ETC_Status", "ThrottleAngle") in names and ("ETC_Command", "VoltageRequest") in names
    assert not any(signal in ("CRC", "Counter") for _, signal in names)
    status = report["messages"]["ETC_Status"]
    assert status["frames_a"] == status["matched_a"] == status["frames_b"] == status["matched_b"] == 301


def test_perturbed_copy_fails_at_that_frame_and_signal(runs: Runs, contract: Contract, tmp_path: Path) -> None:
    perturbed = tmp_path / "perturbed.log"
    original, changed = perturb_status(runs.a, perturbed, contract, PERTURBED_T, PERTURBATION_RAD)
    decoded = decode_log(perturbed, contract)
    assert decoded.receive["rejected"] == {}  # the rewritten frame is a valid one
    assert decoded.receive["accepted"]["ETC_Status"] == 301

    report_file = tmp_path / "diff.json"
    assert diff(runs.a, perturbed, "--report", report_file) == 1
    report = _report(report_file)
    assert report["verdict"] == "fail"
    for key in ("first_difference", "largest_difference"):
        found = report[key]
        assert (found["message"], found["signal"]) == ("ETC_Status", "ThrottleAngle")
        assert found["t_s"] == pytest.approx(PERTURBED_T, abs=1e-6)
        assert found["a"] == pytest.approx(original) and found["b"] == pytest.approx(changed)
    failing = [f"{s['message']}.{s['signal']}" for s in report["signals"] if s["verdict"] == "fail"]
    assert failing == ["ETC_Status.ThrottleAngle"]
    assert next(s for s in report["signals"] if s["signal"] == "ThrottleAngle")["beyond"] == 2  # A's frame and B's
    assert any(line.startswith("ETC_Status.ThrottleAngle: 2 frames beyond") for line in report["reasons"])

    # Symmetric: B against A finds the same frame, with the values swapped.
    assert diff(perturbed, runs.a, "--report", report_file, "--quiet") == 1
    first = _report(report_file)["first_difference"]
    assert (first["a"], first["b"]) == (pytest.approx(changed), pytest.approx(original))

    above, below = PERTURBATION_RAD * 1.2, PERTURBATION_RAD * 0.8
    assert diff(runs.a, perturbed, "--tol", f"ETC_Status.ThrottleAngle={above}", "--quiet") == 0
    assert diff(runs.a, perturbed, "--tol", f"ThrottleAngle={below}", "--quiet") == 1
    assert diff(runs.a, perturbed, "--tol", f"ThrottleAngle={round(above / 1e-4)}lsb", "--quiet") == 0
    assert diff(runs.a, perturbed, "--tol", f"*={above}", "--quiet") == 0
    # A named tolerance wins over the '*' default.
    assert diff(runs.a, perturbed, "--tol", f"*={above}", "--tol", "ThrottleAngle=0", "--quiet") == 1
    assert diff(runs.a, perturbed, "--messages", "ETC_Command,ETC_Sensors", "--quiet") == 0


def test_another_law_differs(runs: Runs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report_file = tmp_path / "diff.json"
    assert diff(runs.a, runs.qlf, "--report", report_file) == 1
    out = capsys.readouterr().out
    assert "first difference beyond tolerance: t = " in out and "largest difference beyond tolerance" in out
    assert out.splitlines()[-1].startswith("diff: fail: ")
    report = _report(report_file)
    failing = {f"{s['message']}.{s['signal']}" for s in report["signals"] if s["verdict"] == "fail"}
    assert {"ETC_ControllerDiag.Law", "ETC_Command.VoltageRequest", "ETC_Status.ThrottleAngle"} <= failing
    # The scenario's own messages do not depend on the law.
    assert not failing & {"ETC_Target.TargetAngle", "ETC_Limits.BoundLow", "ETC_Limits.BoundHigh"}
    assert diff(runs.a, runs.qlf, "--messages", "ETC_Target,ETC_Limits", "--quiet") == 0


def test_shorter_run_is_reported_as_missing_frames(
    runs: Runs, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report_file = tmp_path / "diff.json"
    assert diff(runs.a, runs.short, "--report", report_file) == 1
    out = capsys.readouterr().out
    assert "B has no ETC_Status after t = 0.200000 s (100 of A's frames, to t = 0.300000 s)" in out
    assert "A has 100 ETC_Status frames more (301 vs 201)" in out
    report = _report(report_file)
    assert all(s["verdict"] == "pass" for s in report["signals"])  # what both have is equal
    status = report["messages"]["ETC_Status"]
    assert (status["frames_a"], status["matched_a"], status["frames_b"], status["matched_b"]) == (301, 201, 201, 201)
    (episode,) = status["missing_from_b"]
    assert episode["frames"] == 100 and episode["start_s"] == pytest.approx(0.201)
    assert episode["end_s"] == pytest.approx(0.300)
    assert status["missing_from_a"] == []

    assert diff(runs.short, runs.a, "--quiet") == 1
    assert "A has no ETC_Status after t = 0.200000 s" not in capsys.readouterr().out  # --quiet: the verdict only
    assert diff(runs.short, runs.a) == 1
    assert "A has no ETC_Status after t = 0.200000 s" in capsys.readouterr().out


def test_missing_period_in_the_middle(runs: Runs, contract: Contract, tmp_path: Path) -> None:
    """Frames dropped from the middle of a log: one episode per gap, with its times."""
    lines = runs.a.read_text(encoding="utf-8").splitlines()
    status_id = f" {contract.message(STATUS).frame_id:03X}#"
    first_status = next(_stamp(line) for line in lines if status_id in line)
    kept = [line for line in lines if not (status_id in line and 0.1005 < _stamp(line) - first_status < 0.1105)]
    gapped = tmp_path / "gapped.log"
    gapped.write_text("\n".join(kept) + "\n", encoding="utf-8")
    report_file = tmp_path / "diff.json"
    assert diff(runs.a, gapped, "--report", report_file, "--quiet") == 1
    status = _report(report_file)["messages"]["ETC_Status"]
    (episode,) = status["missing_from_b"]
    assert (episode["start_s"], episode["end_s"], episode["frames"]) == (pytest.approx(0.101), pytest.approx(0.110), 10)
    assert any("B has no ETC_Status frame near 10 of A's" in r for r in _report(report_file)["reasons"])


# --- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--tol", "NoSuchSignal=1"], "--tol 'NoSuchSignal=1': expected a compared signal of the contract"),
        (["--tol", "ETC_Status.Nope=1"], "--tol 'ETC_Status.Nope=1': expected a compared signal"),
        (["--tol", "Counter=1"], "CRC and Counter are not compared"),
        (["--tol", "ThrottleAngle=abc"], "--tol 'ThrottleAngle=abc': expected a finite number >= 0"),
        (["--tol", "ThrottleAngle=-1"], "--tol 'ThrottleAngle=-1': expected a finite number >= 0"),
        (["--tol", "ThrottleAngle=nan"], "expected a finite number >= 0"),
        (["--tol", "ThrottleAngle"], "expected SIGNAL=VALUE"),
        (
            ["--tol", "ThrottleAngle=1", "--tol", "ETC_Status.ThrottleAngle=2"],
            "ETC_Status.ThrottleAngle is given twice",
        ),
        (["--messages", "ETC_Status,Nope"], "--messages 'ETC_Status,Nope': expected message names"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(
    runs: Runs, capsys: pytest.CaptureFixture[str], extra: list[str], expected: str
) -> None:
    assert diff(runs.a, runs.b, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert expected in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_bad_time_window_is_argparse_usage_error(runs: Runs, capsys: pytest.CaptureFixture[str]) -> None:
    assert diff(runs.a, runs.b, "--time-window", "-1") == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == "etcs-hil diff: error: argument --time-window: expected a finite number >= 0 and <= 1, but got '-1'"


def test_bad_files_are_one_line_and_exit_2(runs: Runs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.log"
    assert diff(runs.a, missing) == 2
    assert str(missing) in capsys.readouterr().err
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n", encoding="utf-8")
    assert diff(text, runs.a) == 2
    assert str(text) in capsys.readouterr().err
    folder = tmp_path / "folder.json"
    folder.mkdir()
    assert diff(runs.a, runs.b, "--report", folder) == 2
    assert "--report" in capsys.readouterr().err
    empty = tmp_path / "empty.log"
    empty.write_text("", encoding="utf-8")
    assert diff(empty, empty) == 2
    assert "nothing to compare" in capsys.readouterr().err


def test_entry_point_exit_codes_in_a_real_process(runs: Runs, tmp_path: Path) -> None:
    def etcs_hil(*argv: str | Path) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-m", "hil.cli", "diff", *map(str, argv)]
        return subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=120, check=False)

    same = etcs_hil(runs.a, runs.b, "--quiet")
    assert (same.returncode, same.stderr) == (0, "")
    assert same.stdout.startswith("diff: pass: 28 signals of 7 messages")
    different = etcs_hil(runs.a, runs.qlf, "--quiet")
    assert different.returncode == 1 and different.stdout.startswith("diff: fail: ")
    bad = etcs_hil(runs.a, runs.b, "--tol", "Nope=1")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and bad.stdout == ""


def test_decoder_options_pass_through_only_when_supported() -> None:
    args = cli._parser().parse_args(["diff", "a.log", "b.log", "--channel", "can1", "--time-base", "cycle"])
    assert _decoder_options(args, lambda key: True) == {"channel": "can1", "time_base": "cycle"}
    with pytest.raises(ConfigError, match="--channel: this version's log decoder does not support it"):
        _decoder_options(args, lambda key: key != "channel")
    plain = cli._parser().parse_args(["diff", "a.log", "b.log"])
    assert _decoder_options(plain, lambda key: False) == {}  # nothing asked, nothing passed
    skip = cli._parser().parse_args(["diff", "a.log", "b.log", "--skip-bad"])
    assert _decoder_options(skip, lambda key: True) == {"skip_bad": True}


def test_tolerance_parsing(contract: Contract) -> None:
    tolerances = parse_tolerances(["ThrottleAngle=0.01", "ETC_Command.VoltageRequest=3lsb", "*=2lsb"], contract)
    assert tolerances.get("ETC_Status", "ThrottleAngle", discrete=False) == Tolerance(0.01)
    assert tolerances.get("ETC_Command", "VoltageRequest", discrete=False).absolute(0.001) == pytest.approx(0.003)
    assert tolerances.get("ETC_Status", "AngularRate", discrete=False) == Tolerance(2.0, in_lsb=True)
    assert tolerances.get("ETC_Status", "CommandTimeout", discrete=True) == Tolerance(0.0)  # '*' leaves flags alone
    flags = parse_tolerances(["CommandTimeout=1"], contract)
    assert flags.get("ETC_Status", "CommandTimeout", discrete=True) == Tolerance(1.0)
    built_in = parse_tolerances([], contract)
    assert built_in.get("ETC_Status", "ThrottleAngle", discrete=False) == Tolerance(1.0, in_lsb=True)
    assert built_in.get("ETC_Status", "CommandTimeout", discrete=True) == Tolerance(0.0)


# --- the alignment, on synthetic logs ---------------------------------------------------------------

CYCLE = 0.001
STATUS_SIGNALS = ("CommandTimeout", "SupplySaturated", "EndStopContact", "CommandRejected", "ThrottleAngle",
                  "AngularRate", "AppliedVoltage")  # fmt: skip


def status_log(t: np.ndarray, angle: np.ndarray, name: str = "synthetic.log") -> DecodedLog:
    signals = {s: np.zeros(len(t)) for s in STATUS_SIGNALS} | {"ThrottleAngle": np.asarray(angle, dtype=float)}
    arrays = MessageArrays(STATUS, np.asarray(t, dtype=float), np.asarray(t, dtype=float), signals)
    receive = {"accepted": {STATUS: len(t)}, "rejected": {}, "lost_frames": 0}
    return DecodedLog(Path(name), {STATUS: arrays}, len(t), receive)


def compare(a: DecodedLog, b: DecodedLog, contract: Contract, tolerances: Tolerances | None = None) -> DiffResult:
    return compare_logs(a, b, contract, tolerances or Tolerances({}))


angles_lsb = st.lists(st.integers(-2000, 18000), min_size=1, max_size=60)


@settings(max_examples=60, deadline=None)
@given(raw=angles_lsb, gaps=st.lists(st.integers(1, 2500), min_size=60, max_size=60))
def test_a_log_against_itself_always_passes_exactly(contract: Contract, raw: list[int], gaps: list[int]) -> None:
    t = np.cumsum(np.array(gaps[: len(raw)]) * 1e-6)  # any spacing, also frames closer than the window
    log = status_log(t, np.array(raw) * 1e-4)
    result = compare(log, log, contract)
    assert result.passed and result.first is None
    assert {s.max_diff.abs_diff for s in result.signals if s.max_diff} == {0.0}


@settings(max_examples=60, deadline=None)
@given(
    raw_a=angles_lsb,
    raw_b=angles_lsb,
    times_a=st.lists(st.integers(0, 400), min_size=60, max_size=60, unique=True),
    times_b=st.lists(st.integers(0, 400), min_size=60, max_size=60, unique=True),
    tol_lsb=st.integers(0, 5000),
)
def test_diff_is_symmetric(
    contract: Contract,
    raw_a: list[int],
    raw_b: list[int],
    times_a: list[int],
    times_b: list[int],
    tol_lsb: int,
) -> None:
    a = status_log(np.array(times_a[: len(raw_a)]) * 2.5e-4, np.array(raw_a) * 1e-4)
    b = status_log(np.array(times_b[: len(raw_b)]) * 2.5e-4, np.array(raw_b) * 1e-4)
    tolerances = Tolerances({(STATUS, "ThrottleAngle"): Tolerance(tol_lsb, in_lsb=True)})
    ab, ba = compare(a, b, contract, tolerances), compare(b, a, contract, tolerances)
    assert ab.passed == ba.passed
    (m_ab,), (m_ba,) = ab.messages, ba.messages
    assert m_ab.frames == m_ba.frames[::-1] and m_ab.matched == m_ba.matched[::-1]
    for s_ab, s_ba in zip(m_ab.signals, m_ba.signals, strict=True):
        assert (s_ab.beyond, s_ab.compared) == (s_ba.beyond, s_ba.compared)
        assert (s_ab.max_diff is None) == (s_ba.max_diff is None)
        if s_ab.max_diff and s_ba.max_diff:
            # Equal maxima may sit in a frame of each log: the time and size agree, the pair may not.
            assert (s_ab.max_diff.abs_diff, s_ab.max_diff.t_s) == (s_ba.max_diff.abs_diff, s_ba.max_diff.t_s)
    assert (ab.first is None) == (ba.first is None)
    if ab.first and ba.first:
        assert ab.first.t_s == ba.first.t_s


@settings(max_examples=60, deadline=None)
@given(
    raw=st.lists(st.integers(0, 15000), min_size=2, max_size=80),
    jitter=st.lists(st.floats(-0.49, 0.49), min_size=80, max_size=80),
    noise=st.lists(st.integers(-3, 3), min_size=80, max_size=80),
    perturbed=st.integers(0, 79),
)
def test_jitter_within_half_a_cycle_and_noise_within_tolerance_pass_and_one_more_fails(
    contract: Contract, raw: list[int], jitter: list[float], noise: list[int], perturbed: int
) -> None:
    """The alignment's promise: each frame finds its partner however the two runs jitter (< half a cycle)."""
    n = len(raw)
    t = np.arange(n) * CYCLE
    a = status_log(t, np.array(raw) * 1e-4)
    b_raw = np.array(raw) + np.array(noise[:n])
    b = status_log(t + np.array(jitter[:n]) * CYCLE, b_raw * 1e-4)
    tolerances = Tolerances({(STATUS, "ThrottleAngle"): Tolerance(3, in_lsb=True)})
    result = compare(a, b, contract, tolerances)
    assert result.passed, result.reasons()

    k = perturbed % n
    b_raw[k] += 100
    result = compare(a, status_log(t + np.array(jitter[:n]) * CYCLE, b_raw * 1e-4), contract, tolerances)
    assert not result.passed and result.first is not None
    assert (result.first.message, result.first.signal) == (STATUS, "ThrottleAngle")
    assert result.first.t_s in (pytest.approx(t[k]), pytest.approx(t[k] + jitter[k] * CYCLE))


def test_closest_partner_takes_the_nearest_value_in_the_window() -> None:
    t = np.array([0.0, 1.0, 2.0])
    t_other = np.array([-0.4, 0.3, 0.9, 1.2, 5.0])
    lo, hi = partner_windows(t, t_other, 0.5)
    assert (lo.tolist(), hi.tolist()) == ([0, 2, 4], [2, 4, 4])
    best, partner = closest_partner(np.array([1.0, 7.0, 0.0]), np.array([3.0, 1.5, 10.0, 6.0, 0.0]), lo, hi)
    assert best.tolist() == [0.5, 1.0, np.inf]
    assert partner[:2].tolist() == [1.5, 6.0] and np.isnan(partner[2])


def test_channel_and_skip_bad_go_to_the_decoder(
    runs: Runs, contract: Contract, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines = runs.a.read_text(encoding="utf-8").splitlines()
    perturbed = tmp_path / "perturbed.log"
    perturb_status(runs.a, perturbed, contract, PERTURBED_T, PERTURBATION_RAD)
    other = [line.replace(" test-diff-a ", " rig2 ") for line in perturbed.read_text(encoding="utf-8").splitlines()]
    two_channels = tmp_path / "two.log"
    two_channels.write_text("\n".join(x for pair in zip(lines, other, strict=True) for x in pair) + "\n")
    assert diff(runs.a, two_channels, "--channel", "test-diff-a", "--quiet") == 0
    assert diff(two_channels, two_channels, "--channel", "rig2", "--quiet") == 0
    assert diff(runs.a, two_channels, "--channel", "nope", "--quiet") == 2
    assert "--channel nope" in capsys.readouterr().err

    damaged = tmp_path / "damaged.log"
    damaged.write_text("\n".join([*lines[:700], "this is not a candump line", *lines[700:]]) + "\n")
    assert diff(runs.a, damaged, "--quiet") == 2
    err = capsys.readouterr().err.strip()
    assert "damaged.log" in err and len(err.splitlines()) == 1
    assert diff(runs.a, damaged, "--skip-bad", "--quiet") == 0
