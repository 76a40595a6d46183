"""The command lines: in-process through main(argv), and as real console-script processes."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.cli import main as controller_main
from emulator.trace import COLUMNS, Trace
from hil import cli as hil_cli
from hil.cli import main as hil_main
from hil.commands.emulator import main as emulator_main
from tests.conftest import ROOT, SCENARIOS, console, lonely_bus

CASE1 = str(SCENARIOS / "case1.yaml")


@pytest.mark.parametrize(
    ("main", "argv"),
    [
        (hil_main, ["--help"]),
        (hil_main, ["run", "--help"]),
        (hil_main, ["simulate", "--help"]),
        (emulator_main, ["--help"]),
        (controller_main, ["--help"]),
    ],
)
def test_help(main, argv, capsys) -> None:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "usage:" in out
    if (argv != ["--help"] or main is not hil_main) and "simulate" not in argv:
        assert "-i INTERFACE, --interface INTERFACE" in out and "-c CHANNEL, --channel CHANNEL" in out
        assert "-b BITRATE, --bitrate BITRATE" in out


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


#: What each subcommand needs to parse, where that is not one scenario file.
ARGUMENTS = {"resim": ["a.log", "--scenario", "x.yaml"], "diff": ["a.log", "b.log"], "mapping": ["check", "m.yaml"],
             "doctor": []}  # fmt: skip


@pytest.mark.parametrize("name", list(hil_cli.COMMANDS))
def test_a_subcommand_parses_alone_as_among_all(name: str) -> None:
    """main builds only the parser of the subcommand named: its help and defaults are those of the whole line."""
    alone, among_all = hil_cli._parser(name), hil_cli._parser()
    assert list(_subparser(alone, name)._actions) and _subparser(alone, name).format_help() == _subparser(
        among_all, name
    ).format_help()
    argv = [name, *ARGUMENTS.get(name, ["x.yaml"])]
    assert vars(alone.parse_known_args(argv)[0]) == vars(among_all.parse_known_args(argv)[0])
    assert hil_cli._command_of(["--debug", name, "--help"]) == name
    assert hil_cli._command_of(["--help"]) is None and hil_cli._command_of(["nosuch"]) is None


def test_an_unknown_subcommand_still_lists_them_all(capsys) -> None:
    assert hil_main(["nosuch"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'nosuch'" in err and all(name in err for name in hil_cli.COMMANDS)


def test_simulate_writes_its_outputs(tmp_path: Path, capsys) -> None:
    assert hil_main(["simulate", CASE1, "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "settling time" in out and "max |z1|" in out and "angle bound violations" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["mode"] == "simulate" and report["controller"] == "ablf"
    assert report["metrics"]["angle_bound_violations"]["samples"] == 0
    trace = Trace.read_csv(tmp_path / "trace.csv")
    assert len(trace) == 1001
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (tmp_path / "trace.csv").read_text().splitlines()[0].split(",")
    assert header == list(COLUMNS)
    for column in ("t", "theta", "theta_ref", "theta_ref_dot", "u_request", "u_applied", "z1", "eta_hat",
                   "bound_low", "bound_high"):  # fmt: skip
        assert column in header


@pytest.mark.parametrize("law", ["ablf", "qlf", "pid"])
def test_run_over_the_virtual_bus_writes_all_four_files(law: str, tmp_path: Path, capsys) -> None:
    assert hil_main(["run", CASE1, "--controller", law, "--duration", "0.3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "lockstep" in out and "real time" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["controller"] == law and report["clock"]["kind"] == "lockstep"
    assert report["controller_node"]["commands"] == 300
    log_lines = (tmp_path / "bus.log").read_text().splitlines()
    # Plant time from 2000-01-01 UTC: never a zero seconds field (can-utils' log2asc takes it for unset).
    assert log_lines[0].startswith("(946684800.000000) etcs ")
    assert log_lines[-1].startswith("(946684800.300000) etcs ")
    assert sum(" 0F0#" in line for line in log_lines) == 300  # one command per period
    assert sum(" 110#" in line for line in log_lines) == 301  # one status per period, and the final state


def test_bad_scenario_is_one_line_and_exit_code_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text((SCENARIOS / "case1.yaml").read_text().replace("k1: 190", "k1: -1"))
    for argv in (["run", str(bad)], ["simulate", str(bad)]):
        assert hil_main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err
        assert (
            err
            == f"etcs-hil: error: {bad}: key 'controller.k1': expected a number in (0, 1e+06], but got the number -1\n"
        )
    assert emulator_main([str(tmp_path / "missing.yaml")]) == 2
    assert capsys.readouterr().err == f"etcs-emulator: error: {tmp_path / 'missing.yaml'}: no such file\n"


def test_unknown_interface_is_one_line(capsys) -> None:
    assert hil_main(["run", CASE1, "-i", "nosuchbus", "--duration", "0.01"]) == 2
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith("etcs-hil run: error: argument -i/--interface: expected a python-can interface, but got "
                           "'nosuchbus'"), last  # fmt: skip
    assert "invalid choice" not in captured.err and captured.out == ""


def test_bad_flag_value_exits_2(capsys) -> None:
    assert hil_main(["run", CASE1, "--clock", "sundial"]) == 2
    assert "invalid choice: 'sundial'" in capsys.readouterr().err


def test_console_scripts_are_installed_and_run() -> None:
    for name in ("etcs-hil", "etcs-emulator", "etcs-controller"):
        done = subprocess.run([console(name), "--help"], capture_output=True, text=True, timeout=60, check=False)
        assert done.returncode == 0 and "usage:" in done.stdout, done.stderr


def test_bad_input_through_a_real_process_has_no_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nduration_s: 1\nphases: []\n")
    done = subprocess.run([console("etcs-hil"), "simulate", str(bad)], capture_output=True, text=True, timeout=60,
                          check=False, cwd=ROOT)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr == f"etcs-hil: error: {bad}: key 'phases': expected at least one phase, but got none\n"


def udp_multicast_available() -> bool:
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not udp_multicast_available(), reason="msgpack missing: pip install -e '.[test]'")
def test_two_processes_over_a_real_os_socket(tmp_path: Path) -> None:
    """On a non-virtual interface the controller is a separate OS process.

    python-can's udp_multicast interface carries frames between processes over loopback
    multicast, so this runs on hosts without SocketCAN; the VM tests do the same on vcan0.
    """
    done = subprocess.run(
        [console("etcs-hil"), "run", CASE1, "-i", "udp_multicast", "--duration", "0.3",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120, check=False, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["interface"] == "udp_multicast"
    # Written by the child on exit; it may also have answered the final state's status before it was stopped.
    assert report["controller_node"]["commands"] in (300, 301)
    assert report["bus"]["emulator_receive"]["accepted"]["ETC_Command"] == 300
    assert report["metrics"]["angle_bound_violations"]["samples"] == 0


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_emulator_cleanly_and_keeps_what_it_recorded(sig: str, tmp_path: Path) -> None:
    import signal

    child = subprocess.Popen(
        [console("etcs-emulator"), str(SCENARIOS / "case2.yaml"), "--clock", "realtime", "--ready", "--quiet",
         "--out", str(tmp_path), *lonely_bus()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "READY"
        # Let it run (and time out on its missing controller) for a moment, well short of its 5 s.
        subprocess.run(["sleep", "0.5"], check=True)
        child.send_signal(getattr(signal, sig))
        _, err = child.communicate(timeout=30)
    finally:
        child.kill()
    assert child.returncode == (130 if sig == "SIGINT" else 143), err
    assert err.startswith(f"etcs-emulator: stopped by {sig} at t = ") and err.count("\n") == 1, err
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["bus"]["completed"] is False and report["completed"] is False and report["stopped_by"] == sig
    assert report["rows"] == len(Trace.read_csv(tmp_path / "trace.csv"))
    rows = len(Trace.read_csv(tmp_path / "trace.csv"))
    assert 100 < rows < 5000
    status_lines = sum(" 110#" in line for line in (tmp_path / "bus.log").read_text().splitlines())
    assert status_lines == rows  # every published status is in the log (flushed), and in the trace


# -- output folders are checked before the run ------------------------------------------


def _one_error_line(err: str, prog: str) -> str:
    assert err.startswith(f"{prog}: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("where", ["a file", "/proc"])
def test_an_unwritable_out_is_one_line_before_the_run(where: str, tmp_path: Path, capsys) -> None:
    out = tmp_path / "taken" if where == "a file" else Path("/proc/etcs-hil-test/out")
    if where == "a file":
        out.write_text("not a folder")
    expected = "expected a folder, but got an existing file" if where == "a file" else "cannot create the folder"
    for argv in (["run", CASE1], ["simulate", CASE1]):
        assert hil_main([*argv, "--out", str(out)]) == 2
        assert expected in _one_error_line(capsys.readouterr().err, "etcs-hil")
    # Before the bus is opened: the output error comes first, not that of a bus that cannot open (no channel).
    assert emulator_main([CASE1, "--out", str(out), "-i", "kvaser"]) == 2
    assert expected in _one_error_line(capsys.readouterr().err, "etcs-emulator")
    assert controller_main([CASE1, "--report", str(out / "r.json"), "-i", "kvaser"]) == 2
    assert "--report r.json: folder" in _one_error_line(capsys.readouterr().err, "etcs-controller")


def test_a_folder_where_an_output_file_goes_is_found_before_the_run(tmp_path: Path, capsys) -> None:
    (tmp_path / "trace.csv").mkdir()
    assert hil_main(["simulate", CASE1, "--out", str(tmp_path)]) == 2
    line = _one_error_line(capsys.readouterr().err, "etcs-hil")
    assert "cannot replace trace.csv: it exists and is not a regular file" in line
    assert controller_main([CASE1, "--report", str(tmp_path)]) == 2
    _one_error_line(capsys.readouterr().err, "etcs-controller")


def test_more_problems_than_fit_are_counted_not_printed(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text((SCENARIOS / "case1.yaml").read_text() + "".join(f"junk{i}: 1\n" for i in range(40)))
    assert hil_main(["simulate", str(bad)]) == 2
    err = _one_error_line(capsys.readouterr().err, "etcs-hil")
    shown = err.count("unknown key")  # at most 5, as many as fit in the line's 300 characters
    assert 1 <= shown <= 5 and err.endswith(f"; and {40 - shown} more problems\n") and len(err) <= 301, err


# -- non-finite states, strict JSON, metrics of a run that ended early -------------------


def strict_json(text: str) -> object:
    def refuse(constant: str) -> object:
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def test_report_json_is_strict_json_whatever_the_values(tmp_path: Path) -> None:
    import math

    import numpy as np

    from hil.results.tables import write_json

    path = tmp_path / "r.json"
    write_json(
        path, {"a": math.nan, "b": [math.inf, (-math.inf, 1.5)], "c": {"d": np.float64("nan"), "e": np.int64(3)}}
    )
    assert strict_json(path.read_text()) == {"a": None, "b": [None, [None, 1.5]], "c": {"d": None, "e": 3}}


def test_a_simulation_that_goes_non_finite_stops_at_the_last_finite_row(tmp_path: Path, capsys, monkeypatch) -> None:
    from dataclasses import replace

    import numpy as np

    import emulator.scenario
    from tests.conftest import case

    scenario, _ = case("case1")
    # Built past the rules on purpose (a YAML file cannot say this any more): the state overflows at once.
    broken = replace(
        scenario, plant=replace(scenario.plant, params=replace(scenario.plant.params, inertia_kg_m2=1e-300))
    )
    monkeypatch.setattr(emulator.scenario, "load_scenario", lambda *args, **kwargs: broken)
    assert hil_main(["simulate", CASE1, "--out", str(tmp_path), "--no-plot"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("etcs-hil: error: the plant state became non-finite between t = 0 s and 0.001 s")
    assert err.count("\n") == 1 and "everything up to there is written" in err
    report = strict_json((tmp_path / "report.json").read_text())
    assert isinstance(report, dict)
    assert report["completed"] is False and report["aborted"].startswith("the plant state became non-finite")
    trace = Trace.read_csv(tmp_path / "trace.csv")
    assert len(trace) == report["rows"] == 1 and np.isfinite(trace["theta"]).all()
    assert report["data_end_s"] == 0.0 and report["metrics"]["windows"][0]["to_s"] == 0.0


def test_metrics_windows_end_where_the_data_ends() -> None:
    from hil.offline.simulate import simulate
    from hil.results.metrics import compute_metrics
    from tests.conftest import case

    scenario, params = case("case2")  # windows 0-0.6 s and 0.6-5 s
    full = simulate(scenario, params).trace
    cut = type(full)(full.data[full["t"] <= 0.3 + 1e-9])
    windows = compute_metrics(cut, scenario)["windows"]
    assert [(w["from_s"], w["to_s"]) for w in windows] == [(0.0, 0.3)]  # the 0.6-5 s window has no data
    assert windows[0]["samples"] == len(cut) == 301


@pytest.mark.parametrize(
    ("main", "argv", "expected"),
    [
        (emulator_main, [CASE1, "--rt-priority", "200"], "--rt-priority: expected an integer >= 0 and <= 99"),
        (emulator_main, [CASE1, "--lockstep-timeout", "0"], "--lockstep-timeout: expected a finite number > 0"),
        (emulator_main, [CASE1, "--lockstep-timeout", "-1"], "--lockstep-timeout: expected a finite number > 0"),
        (emulator_main, [CASE1, "-b", "0"], "-b/--bitrate: expected an integer >= 1, but got '0'"),
        (hil_main, ["run", CASE1, "-b", "-500000"], "-b/--bitrate: expected an integer >= 1"),
        (controller_main, [CASE1, "--idle-timeout", "-1"], "--idle-timeout: expected a finite number >= 0"),
        (controller_main, [CASE1, "--silence-timeout", "0"], "--silence-timeout: expected a finite number > 0"),
        (hil_main, ["record", "x.log", "--start-timeout", "nan"], "--start-timeout: expected a finite number >= 0"),
    ],
)
def test_a_bad_number_is_refused_in_one_line(main, argv: list[str], expected: str, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert expected in err[-1] and err[-1].count("error:") == 1
    assert not any("invalid choice" in line for line in err)  # no list of a hundred values


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_is_taken_before_or_after_the_subcommand(where: str, capsys) -> None:
    argv = ["report", "/nonexistent/bus.log"]
    argv = ["--debug", *argv] if where == "before" else [*argv, "--debug"]
    assert hil_main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("etcs-hil: error:")
    assert hil_main(["report", "/nonexistent/bus.log"]) == 2
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize(("main", "prog"), [(hil_main, "etcs-hil"), (emulator_main, "etcs-emulator"),
                                            (controller_main, "etcs-controller")])  # fmt: skip
def test_every_command_says_its_version(main, prog: str, capsys) -> None:
    from importlib import metadata

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"{prog} {metadata.version('etcs-hil')}"


@pytest.mark.parametrize("main", [emulator_main, controller_main])
@pytest.mark.parametrize("interface", [None, "virtual", "etcs_local"])
def test_a_node_alone_on_an_in_process_bus_is_refused_with_what_to_use(main, interface: str | None, capsys) -> None:
    argv = [CASE1, *(["-i", interface] if interface else [])]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a bus inside one process" in err
    assert "-i socketcan -c vcan0" in err and "-i udp_multicast" in err


def test_an_emulator_that_no_ecu_answered_says_so(tmp_path: Path) -> None:
    result = subprocess.run(
        [console("etcs-emulator"), CASE1, "--clock", "lockstep", "--lockstep-timeout", "0.001", "--duration", "0.05",
         "--quiet", "--no-plot", "--out", str(tmp_path), *lonely_bus()],
        capture_output=True, text=True, timeout=120, check=False, cwd=ROOT,
    )  # fmt: skip
    assert "warning: no ETC_Command arrived in the whole run: no ECU answered on udp_multicast" in result.stderr


# ``python -m emulator`` is gone: the emulator's command line lives above the package (no arrow up).
@pytest.mark.parametrize(("module", "prog"), [("hil", "etcs-hil"), ("hil.commands.emulator", "etcs-emulator"),
                                              ("controller", "etcs-controller")])  # fmt: skip
def test_python_dash_m_runs_each_command(module: str, prog: str) -> None:
    result = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True,
                            timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 0 and result.stdout.startswith(f"{prog} ")


def test_python_cans_warnings_reach_the_user_only_with_debug() -> None:
    """A bus left open warns through python-can's logger ("UdpMulticastBus was not properly shut down")."""
    script = (
        "import argparse, sys, can\n"
        "from etcs_common.cli import run_cli\n"
        "from etcs_common.cli import private_multicast_group\n"
        "group, port = private_multicast_group()\n"
        "buses = []\n"
        "def body(args):\n"
        "    buses.append(can.Bus(interface='udp_multicast', channel=group, port=port, ignore_config=True))\n"
        "    buses.clear()  # dropped without shutdown(): python-can warns\n"
        "    return 0\n"
        "sys.exit(run_cli(body, lambda: argparse.ArgumentParser(prog='p'), sys.argv[1:], prog='p'))\n"
    )
    runs = {flag: subprocess.run([sys.executable, "-c", script, *flag], capture_output=True, text=True,
                                 timeout=120, check=False, cwd=ROOT) for flag in ((), ("--debug",))}  # fmt: skip
    assert all(run.returncode == 0 for run in runs.values())
    assert "not properly shut down" in runs[("--debug",)].stderr
    assert runs[()].stderr == ""


def test_a_runs_report_says_what_it_was_made_from(tmp_path: Path, capsys) -> None:
    import hashlib

    for argv in (["run", CASE1, "--duration", "0.05"], ["simulate", CASE1, "--duration", "0.05"]):
        out = tmp_path / argv[0]
        assert hil_main([*argv, "--out", str(out), "--no-plot", "--quiet"]) == 0
        provenance = json.loads((out / "report.json").read_text())["provenance"]
        assert provenance["input"] == str(Path(CASE1).resolve())
        assert provenance["input_sha256"] == hashlib.sha256(Path(CASE1).read_bytes()).hexdigest()
        assert {"etcs_hil", "python_can", "cantools", "numpy", "report_time_utc"} <= set(provenance)
    capsys.readouterr()


_TIMINGS = (
    ["f_clock=8000000", "brp=1", "tseg1=5", "tseg2=2", "sjw=1", "nof_samples=1"],
    ["f_clock=80_000_000", "nom_brp=1", "nom_tseg1=119", "nom_tseg2=40", "nom_sjw=40", "data_brp=1", "data_tseg1=29",
     "data_tseg2=10", "data_sjw=10"],
)  # fmt: skip
_KWARG_VALUES = st.one_of(
    st.integers(-(10**6), 10**6), st.booleans(), st.sampled_from(["CANoe", "a.b", "", "0x10", "1.5", "-2"])
)


@settings(max_examples=150, deadline=None)
@given(
    interface=st.sampled_from(["udp_multicast", "socketcan", "virtual", "etcs_local", "pcan", "vector"]),
    channel=st.one_of(st.none(), st.sampled_from(["239.74.1.2", "vcan1", "0", "PCAN_USBBUS1"])),
    bitrate=st.one_of(st.none(), st.integers(1, 8_000_000)),
    fd=st.booleans(),
    data_bitrate=st.one_of(st.none(), st.integers(1, 8_000_000)),
    timing=st.one_of(st.none(), st.sampled_from(_TIMINGS)),
    bus_kwargs=st.dictionaries(st.from_regex(r"[a-z][a-z0-9_]{0,8}", fullmatch=True), _KWARG_VALUES, max_size=3),
    extras=st.dictionaries(
        st.sampled_from(["app-name", "serial", "receive-own-messages", "hop-limit", "poll-interval"]),
        _KWARG_VALUES,
        max_size=2,
    ),
    python_can_config=st.booleans(),
)
def test_the_child_controllers_bus_flags_keep_every_flag_given(
    interface: str, channel: str | None, bitrate: int | None, fd: bool, data_bitrate: int | None,
    timing: list[str] | None, bus_kwargs: dict[str, object], extras: dict[str, object], python_can_config: bool,
) -> None:  # fmt: skip
    """What ``etcs-hil run`` gives its ``etcs-controller`` child parses to the same flags, --name=value ones too."""
    from etcs_common.cli import _bus_value, bus_argv
    from tests.test_bus_flags import parse_bus_flags

    argv = ["-i", interface, *(["-c", channel] if channel else []), *(["-b", str(bitrate)] if bitrate else []),
            *(["--fd"] if fd else []), *(["--data-bitrate", str(data_bitrate)] if data_bitrate else []),
            *(["--timing", *timing] if timing else []),
            *(["--bus-kwargs", *(f"{key}={value}" for key, value in bus_kwargs.items())] if bus_kwargs else []),
            *(f"--{key}={value}" for key, value in extras.items()),
            *(["--python-can-config"] if python_can_config else [])]  # fmt: skip
    args = parse_bus_flags(argv)
    given = {**bus_kwargs, **{key.replace("-", "_"): value for key, value in extras.items()}}
    assert args.bus_kwargs == {key: _bus_value(str(value)) for key, value in given.items()}
    again = parse_bus_flags(bus_argv(args))
    if channel is None:  # the child is told the channel default this interface took
        args.channel = again.channel
    assert vars(again) == vars(args)
    assert bus_argv(again) == bus_argv(args)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["-i", "kvaser"], "etcs-hil: error: -i kvaser needs a channel: give it with -c CHANNEL\n"),
        (["-i", "slcan"], "etcs-hil: error: -i slcan needs a channel: give it with -c CHANNEL\n"),
        (["-i", "pcan"], "etcs-hil: error: cannot open pcan bus on its default channel: "),
        (["-i", "pcan", "-c", "PCAN_USBBUS2"], "etcs-hil: error: cannot open pcan bus on 'PCAN_USBBUS2': "),
    ],
)
def test_a_channel_default_fits_its_interface(argv: list[str], expected: str, capsys) -> None:
    """socketcan, virtual and udp_multicast have defaults here; others python-can's own, or none: then -c is asked."""
    assert hil_main(["run", CASE1, "--duration", "0.01", "--no-plot", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(expected) and err.count("\n") == 1, err
    assert "vcan0" not in err


def test_only_the_process_own_command_line_freezes_the_collector_at_its_end(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """main() of a console script (argv None) freezes what is alive for the exit; main(argv) of a caller does not."""
    from etcs_common import cli as common_cli

    frozen: list[bool] = []
    monkeypatch.setattr(common_cli.gc, "freeze", lambda: frozen.append(True))
    argv = ["run", str(tmp_path / "missing.yaml")]  # one line and exit 2: the run ends at once
    assert hil_main(argv) == 2
    assert frozen == []
    monkeypatch.setattr(sys, "argv", ["etcs-hil", *argv])
    assert hil_main() == 2
    assert frozen == [True]
    assert len(capsys.readouterr().err.strip().splitlines()) == 2
