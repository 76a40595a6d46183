"""Hostile inputs, second round (issue 19, items 4, 7 and 8): files that are not what they are named as.

A file that is not recognisably a scenario, a sweep, a mapping or a DBC is refused in one line
that names it and quotes nothing of it; a third-party parser's error is reduced to the file,
line and column; a DBC goes through the bounded reader of every input file and within its
limits (size, DLC, messages, signals); and every error line stays within 300 characters.
Everything here runs the real command lines in-process on real files in a temporary folder,
with a secret in each file that must never appear in what the commands print.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.cli import main as controller_main
from controller.params import SCENARIO_KEYS
from dbc.contract import MAX_DBC_BYTES, MAX_DBC_MESSAGES, MAX_DBC_SIGNALS, MAX_DLC, load_dbc
from emulator.scenario import scenario_keys
from etcs_common.cli import MAX_ERROR_LINE_CHARS
from hil.cli import main as hil_main
from tests.conftest import ROOT, SCENARIOS
from tests.test_hostile_config import time_limit as hang_guard

SECRET = "SECRET-1234"
#: A secrets file as a YAML parser sees it: keys and values, one of the keys the secret itself.
SECRETS_YAML = f"api_key: {SECRET}\n{SECRET}: token\npassword: {SECRET}\n"
CASE1 = SCENARIOS / "case1.yaml"
FIRMWARE_MAPPING = ROOT / "mappings" / "firmware_a.yaml"
FIRMWARE_DBC = ROOT / "mappings" / "firmware_a.dbc"
REALDATA = Path(os.environ.get("ETCS_REALDATA", "/work/shared/realdata"))
#: A hang guard, not a speed test: each refusal below takes well under a second.
TIME_LIMIT_S = 20.0


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT_S) -> Iterator[None]:
    """test_hostile_config's hang guard, with this file's default."""
    with hang_guard(seconds):
        yield


@pytest.fixture
def folder() -> Iterator[Path]:
    """A temporary folder with a short path (pytest's are long, and paths are part of each line)."""
    path = Path(tempfile.mkdtemp(prefix="etcs-"))
    try:
        yield path
    finally:
        for child in path.rglob("*"):  # a FIFO or a link loop among them: rmtree copes, this just makes sure
            with contextlib.suppress(OSError):
                if child.is_symlink() or child.is_fifo():
                    child.unlink()
        subprocess.run(["rm", "-rf", str(path)], check=False)


def refused(capsys: pytest.CaptureFixture[str], main: object, argv: list[str]) -> str:
    """Run a command line in-process: exit 2, one error line on stderr, the secret nowhere; the line."""
    with time_limit():
        code = main(argv)  # type: ignore[operator]
    out, err = capsys.readouterr()
    assert SECRET not in out and SECRET not in err, err[:600]
    lines = err.splitlines()
    assert all(len(line) <= MAX_ERROR_LINE_CHARS for line in lines), [len(line) for line in lines]
    assert "Traceback" not in err, err[-2000:]
    assert code == 2, (code, err[-600:])
    errors = [line for line in lines if ": error: " in line]
    assert len(errors) == 1, lines
    return errors[0]


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# -- files that are not of the kind they are given as ---------------------------------------------


@pytest.mark.parametrize("name", ["shadow", "secrets.yaml"])
def test_a_scenario_base_that_is_a_secrets_file_is_named_not_quoted(
    name: str, folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write(folder / name, SECRETS_YAML)
    variant = write(folder / "variant.yaml", f"base: {CASE1}\nname: variant\n")
    write(folder / "case.yaml", f"base: {name}\nname: variant\n")
    line = refused(capsys, hil_main, ["simulate", str(folder / "case.yaml"), "--out", str(folder / "o")])
    expected = "expected a YAML file" if name == "shadow" else "expected a scenario file, but none of its top-level"
    assert f"{folder / name}: {expected}" in line, line
    assert "api_key" not in line and "password" not in line, line
    hil_main(["simulate", str(variant), "--duration", "0.01", "--out", str(folder / "ok"), "--no-plot", "--quiet"])
    capsys.readouterr()  # a real variant of a real scenario still runs: the rule is about unknown files


@pytest.mark.parametrize("name", ["shadow", "secrets.yaml"])
def test_a_secrets_file_as_the_scenario_of_each_command(
    name: str, folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    secrets = write(folder / name, SECRETS_YAML)
    commands = [
        (hil_main, ["simulate", str(secrets), "--out", str(folder / "o")]),
        (hil_main, ["report", str(folder / "none.log"), "--scenario", str(secrets), "--out", str(folder / "o")]),
        (controller_main, [str(secrets), "-i", "udp_multicast"]),
    ]
    for main, argv in commands:
        line = refused(capsys, main, argv)
        assert str(secrets) in line and "api_key" not in line, line


@pytest.mark.parametrize("name", ["shadow", "secrets.yaml"])
def test_a_sweep_scenario_that_is_a_secrets_file(name: str, folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write(folder / name, SECRETS_YAML)
    matrix = write(folder / "matrix.yaml", f"name: m\nseed: 1\nscenarios: [{name}]\n")
    line = refused(capsys, hil_main, ["sweep", str(matrix), "--out", str(folder / "o")])
    assert "scenarios[0]" in line and "api_key" not in line, line
    secrets_matrix = write(folder / "sweep.yaml", SECRETS_YAML)  # the sweep file itself
    line = refused(capsys, hil_main, ["sweep", str(secrets_matrix), "--out", str(folder / "o")])
    assert "expected a sweep file, but none of its top-level keys is one" in line, line


@pytest.mark.parametrize("name", ["shadow", "secrets.yaml"])
def test_a_mapping_base_or_a_mapping_that_is_a_secrets_file(
    name: str, folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write(folder / name, SECRETS_YAML)
    mapping = write(folder / "m.yaml", f"base: {name}\ndbc: {FIRMWARE_DBC}\nmessages: {{}}\n")
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert str(folder / name) in line and "api_key" not in line, line
    line = refused(capsys, hil_main, ["mapping", "check", str(write(folder / "secret-map.yaml", SECRETS_YAML))])
    assert "expected a mapping file, but none of its top-level keys is one" in line, line


def test_the_controller_knows_a_scenario_file_by_the_scenarios_own_keys() -> None:
    """The controller may not import the emulator: its copy of a scenario's keys must stay the scenario's."""
    assert sorted(SCENARIO_KEYS) == sorted(scenario_keys())


# -- DBC files ------------------------------------------------------------------------------------


def test_a_dbc_syntax_error_is_its_line_and_column_only(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dbc = write(folder / "bad.dbc", f'VERSION ""\n\nBU_: A\napi_key={SECRET}\n')
    line = refused(capsys, hil_main, ["report", str(folder / "none.log"), "--dbc", str(dbc)])
    assert line.endswith(f"{dbc}: cannot load as a DBC: invalid syntax at line 4, column 8"), line
    mapping = write(folder / "m.yaml", "dbc: bad.dbc\nmessages: {}\n")
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert line.endswith(f"key 'dbc': {dbc}: cannot load as a DBC: invalid syntax at line 4, column 8"), line


@pytest.mark.parametrize("target", ["/dev/null", "notes.txt", "link", "/dev/zero", "fifo", "loop", "sparse.dbc"])
def test_report_dbc_that_is_no_dbc_is_one_line(target: str, folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write(folder / "notes.txt", f"meeting notes\napi_key={SECRET}\n")
    write(folder / "shadow", f"root:{SECRET}:20228:0:99999:7:::\n")
    (folder / "link").symlink_to(folder / "shadow")
    (folder / "loop").symlink_to(folder / "loop")
    os.mkfifo(folder / "fifo")  # nobody writes to it: reading it blocks for ever
    with (folder / "sparse.dbc").open("wb") as sparse:
        sparse.truncate(3 << 30)  # 3 GB of nothing, on disk as nothing
    path = target if target.startswith("/") else str(folder / target)
    expected = {
        "/dev/null": "expected a regular file, but got a character device",
        "notes.txt": "expected a DBC file (a name ending in .dbc)",
        "link": "expected a DBC file (a name ending in .dbc)",
        "/dev/zero": "expected a regular file, but got a character device",
        "fifo": "expected a regular file, but got a FIFO",
        "loop": "cannot read (Too many levels of symbolic links)",
        "sparse.dbc": f"expected a file of at most {MAX_DBC_BYTES} bytes, but got {3 << 30} bytes",
    }[target]
    line = refused(capsys, hil_main, ["report", str(folder / "none.log"), "--dbc", path])
    assert expected in line, line
    mapping = write(folder / "m.yaml", f"dbc: {path}\nmessages: {{}}\n")
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert "key 'dbc'" in line, line


def test_a_mapping_whose_dbc_is_a_symlink_loop(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (folder / "a.dbc").symlink_to(folder / "b.dbc")
    (folder / "b.dbc").symlink_to(folder / "a.dbc")
    line = refused(capsys, hil_main, ["mapping", "check", str(write(folder / "m.yaml", "dbc: a.dbc\nmessages: {}\n"))])
    assert "key 'dbc'" in line and ("loop of symbolic links" in line or "Too many levels" in line), line


def _firmware_with(folder: Path, extra_message: str = "", replace: tuple[str, str] = ("", "")) -> Path:
    """mappings/firmware_a.yaml beside a copy of its DBC with a message added or a line changed."""
    text = FIRMWARE_DBC.read_text(encoding="cp1252")
    assert replace[0] in text
    text = text.replace(*replace) if replace[0] else text
    head, sep, tail = text.partition("\nCM_ ")
    write(folder / "firmware_a.dbc", head + extra_message + sep + tail)
    return write(folder / "firmware_a.yaml", FIRMWARE_MAPPING.read_text())


def test_a_dlc_of_a_million_is_refused_before_cantools_walks_it(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mapping = _firmware_with(folder, '\nBO_ 2147484000 Huge: 1000000 ETB\n SG_ H : 0|8@1+ (1,0) [0|1] "" ECU\n')
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert f"expected a message length (DLC) of at most {MAX_DLC} bytes, but got more at line" in line, line
    line = refused(capsys, hil_main, ["report", str(folder / "none.log"), "--dbc", str(folder / "firmware_a.dbc")])
    assert "expected a message length (DLC)" in line, line


def test_more_signals_or_messages_than_any_real_dbc_are_refused(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    signals = "".join(f' SG_ S{i} : {i % 64}|1@1+ (1,0) [0|1] "" ECU\n' for i in range(MAX_DBC_SIGNALS + 1))
    mapping = _firmware_with(folder, f"\nBO_ 2147484000 Many: 8 ETB\n{signals}")
    assert (folder / "firmware_a.dbc").stat().st_size < MAX_DBC_BYTES
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert f"expected at most {MAX_DBC_SIGNALS} signals, but got more" in line, line
    messages = "".join(f"\nBO_ {2147484000 + i} M{i}: 8 ETB\n" for i in range(MAX_DBC_MESSAGES + 1))
    mapping = _firmware_with(folder, messages)
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert f"expected at most {MAX_DBC_MESSAGES} messages, but got more" in line, line


def test_a_scale_whose_range_overflows_is_refused_by_mapping_check(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    original = " SG_ ThrottleRate : 23|16@0- (0.1,0) [-3000|3000]"
    mapping = _firmware_with(folder, replace=(original, original.replace("(0.1,0)", "(1e308,0)")))
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert "signal ETB_Position.ThrottleRate: expected a scale, offset and range whose physical values are finite" \
        in line, line
    line = refused(capsys, hil_main, ["report", str(folder / "none.log"), "--mapping", str(mapping)])
    assert "ETB_Position.ThrottleRate" in line, line


def test_a_mapped_signal_of_scale_0_is_refused(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """It was accepted, with an LSB of "0 rad": every raw value reads the offset."""
    original = " SG_ ThrottleRate : 23|16@0- (0.1,0) [-3000|3000]"
    mapping = _firmware_with(folder, replace=(original, original.replace("(0.1,0)", "(0,0)")))
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert "ThrottleRate has a DBC scale (factor) of 0: it carries no value" in line, line


def test_a_message_id_beyond_32_bits_is_refused(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """cantools keeps the low 31 bits: BO_ 4294967297 was silently message 0x001."""
    mapping = _firmware_with(folder, '\nBO_ 4294967297 Wide: 8 ETB\n SG_ W : 0|8@1+ (1,0) [0|1] "" ECU\n')
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert "expected a message ID of at most 32 bits" in line and "at line" in line, line


def test_a_conversion_kind_that_is_a_list_is_one_line(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``kind: [linear]`` was a TypeError (unhashable type: 'list')."""
    text = FIRMWARE_MAPPING.read_text()
    assert "kind: percent_open" in text
    write(folder / "firmware_a.dbc", FIRMWARE_DBC.read_text(encoding="cp1252"))
    mapping = write(folder / "firmware_a.yaml", text.replace("kind: percent_open", "kind: [percent_open]", 1))
    line = refused(capsys, hil_main, ["mapping", "check", str(mapping)])
    assert "conversion.kind': expected one of linear, percent_open, duty_cycle, but got a list" in line, line


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
def test_the_limits_leave_every_real_dbc_that_cantools_loads_alone() -> None:
    """Read-only use of the real catalogues: the guarded loader refuses none that cantools itself takes."""
    import cantools

    checked = 0
    for path in sorted((REALDATA / "dbc").rglob("*.dbc")):
        try:
            cantools.database.load_file(str(path), strict=True)
        except Exception:  # refused by cantools itself, or only lenient: the loader's refusal is cantools'
            continue
        database, _ = load_dbc(path, overlaps_allowed=True)
        assert len(database.messages) <= MAX_DBC_MESSAGES
        checked += 1
    assert checked >= 40, checked


# -- python-can's configuration file --------------------------------------------------------------


def test_a_malformed_canrc_is_its_file_and_line(
    folder: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    home = folder / "home"
    home.mkdir()
    write(home / ".canrc", f"api_key={SECRET}\n")
    monkeypatch.setenv("HOME", str(home))
    argv = ["run", str(CASE1), "--duration", "0.01", "--out", str(folder / "o"), "--python-can-config",
            "-i", "socketcan"]  # fmt: skip
    line = refused(capsys, hil_main, argv)
    assert line.endswith(f"cannot read python-can's configuration {home / '.canrc'} at line 1: no [section] header "
                         "before it"), line  # fmt: skip
    write(home / ".canrc", f"[default]\ninterface = virtual\n[default]\napi_key = {SECRET}\n")
    line = refused(capsys, hil_main, argv)
    assert line.endswith(f"{home / '.canrc'} at line 3: a section given twice"), line


@pytest.mark.parametrize("kind", ["fifo", "/dev/zero"])
def test_a_canrc_that_is_a_fifo_or_a_device_is_refused_unread(kind: str, folder: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    home = folder / "home"
    home.mkdir()
    if kind == "fifo":
        os.mkfifo(home / ".canrc")  # nobody writes to it: python-can's read blocks for ever
    else:
        (home / ".canrc").symlink_to(kind)  # python-can's read fills the memory
    monkeypatch.setenv("HOME", str(home))
    argv = ["run", str(CASE1), "--duration", "0.01", "--out", str(folder / "o"), "--python-can-config",
            "-i", "socketcan"]  # fmt: skip
    line = refused(capsys, hil_main, argv)
    expected = "a FIFO" if kind == "fifo" else "a character device"
    assert line.endswith(f"python-can's configuration {home / '.canrc'}: expected a regular file, but got {expected}")


# -- every error line within 300 characters -------------------------------------------------------


def test_nine_bad_tolerances_are_one_short_line(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tols = [arg for i in range(9) for arg in ("--tol", f"NoSuchSignal{i}=x{'9' * 60}")]
    line = refused(capsys, hil_main, ["diff", str(folder / "a.log"), str(folder / "b.log"), *tols])
    assert line.startswith("etcs-hil: error: --tol 'NoSuchSignal0=") and "; and 8 more problems" in line, line


def test_the_controller_names_its_missing_quantities_once(capsys: pytest.CaptureFixture[str], folder: Path) -> None:
    deep = folder / ("d" * 80) / ("e" * 80)
    deep.mkdir(parents=True)
    mapping = write(deep / "m.yaml", f"dbc: {FIRMWARE_DBC}\nmessages:\n  ETB_Position:\n    signals:\n"
                    "      ThrottlePct: {quantity: angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, "
                    "open_rad: 1.5707963267948966}}\n")  # fmt: skip
    line = refused(capsys, controller_main, [str(CASE1), "--mapping", str(mapping), "-i", "udp_multicast"])
    assert "expected a signal carrying rate_rad_s and voltage_request_v and target_angle_rad" in line, line
    assert line.count("m.yaml") == 1, line


def test_many_unknown_keys_of_a_real_scenario_are_one_short_line(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    typos = "".join(f"{'k' * 30}{i}: 1\n" for i in range(9))
    scenario = write(folder / ("s" * 90 + ".yaml"), CASE1.read_text() + typos)
    line = refused(capsys, hil_main, ["simulate", str(scenario)])
    assert "unknown key" in line and "more problems" in line, line


def test_a_long_channel_is_quoted_short(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    channel = "c" * 2000
    argv = ["run", str(CASE1), "--duration", "0.01", "--out", str(folder / "o"), "-i", "socketcan", "-c", channel]
    line = refused(capsys, hil_main, argv)
    assert "cannot open socketcan bus on 'ccc" in line and "c" * 41 not in line, line


def test_argparse_quotes_a_bad_choice_within_the_line(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = refused(capsys, hil_main, ["run", str(CASE1), "--clock", "x" * 2000])
    assert line.startswith("etcs-hil run: error: argument --clock: invalid choice: 'xxx"), line


def test_the_console_script_prints_the_same_one_line(folder: Path) -> None:
    """Through a real process too: exit 2, one line on stderr, nothing of the file."""
    write(folder / "shadow", SECRETS_YAML)
    scenario = write(folder / "case.yaml", "base: shadow\nname: x\n")
    done = subprocess.run([sys.executable, "-m", "hil", "simulate", str(scenario)], capture_output=True, text=True,
                          timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert done.returncode == 2 and SECRET not in done.stderr + done.stdout, done.stderr
    assert done.stderr == f"etcs-hil: error: {folder / 'shadow'}: expected a YAML file (a name ending in .yaml or " \
        ".yml), but got another name\n"
