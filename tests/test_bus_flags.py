"""python-can's bus flags (``can.cli``): ours take every one, mean the same, and fail in one line.

Through the real entry points' ``main(argv)`` in-process, and real python-can buses (virtual,
etcs_local, udp_multicast); no vcan here.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
import can.cli
import pytest

from controller.cli import main as controller_main
from etcs_common.cli import add_bus_arguments, bus_argv, bus_report, open_bus, private_multicast_group, run_cli
from etcs_common.errors import BusSetupError
from hil.cli import main as hil_main
from hil.commands.emulator import main as emulator_main
from tests.conftest import SCENARIOS, lonely_bus

CASE1 = str(SCENARIOS / "case1.yaml")
CLASSIC = ["f_clock=8000000", "brp=1", "tseg1=5", "tseg2=2", "sjw=1", "nof_samples=1"]
FD = ["f_clock=80_000_000", "nom_brp=1", "nom_tseg1=119", "nom_tseg2=40", "nom_sjw=40", "data_brp=1",
      "data_tseg1=29", "data_tseg2=10", "data_sjw=10"]  # fmt: skip


def _bus_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bus-flags")
    add_bus_arguments(parser)
    return parser


def parse_bus_flags(argv: Sequence[str]) -> argparse.Namespace:
    """The namespace a command with our bus flags gets from ``argv``, through run_cli (``--name=value`` extras too)."""
    got: list[argparse.Namespace] = []

    def body(args: argparse.Namespace) -> int:
        got.append(args)
        return 0

    assert run_cli(body, _bus_parser, list(argv), prog="bus-flags") == 0
    return got[0]


def _refused(main: Callable[[list[str]], int], argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """``argv`` exits 2 with argparse's usage and one error line, nothing on stdout: that line."""
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "Traceback" not in captured.err, captured
    last = captured.err.strip().splitlines()[-1]
    assert captured.err.count("error:") == 1 and "error: " in last, captured.err
    return last


def _commands_with_bus_flags() -> dict[str, argparse.ArgumentParser]:
    from controller.cli import _parser as controller_parser
    from hil.cli import _parser as hil_parser
    from hil.commands.emulator import _parser as emulator_parser

    parsers = {"etcs-emulator": emulator_parser(), "etcs-controller": controller_parser()}
    sub = next(a for a in hil_parser()._actions if isinstance(a, argparse._SubParsersAction))
    parsers |= {f"etcs-hil {name}": sub.choices[name] for name in ("run", "replay", "record")}
    return parsers


# -- the same flags as python-can's ------------------------------------------------------------------


@pytest.mark.parametrize(("command", "parser"), list(_commands_with_bus_flags().items()))
def test_every_flag_of_python_cans_add_bus_arguments_is_ours_too(command: str, parser: argparse.ArgumentParser) -> None:
    """Fails when python-can adds a bus flag (--filter is python-can's opt-in, and replay's own means another thing)."""
    theirs = argparse.ArgumentParser()
    can.cli.add_bus_arguments(theirs)
    flags = {option for action in theirs._actions for option in action.option_strings} - {"-h", "--help"}
    assert "--filter" not in flags  # python-can adds it only with filter_arg=True
    ours = {option for action in parser._actions for option in action.option_strings}
    assert flags <= ours, f"{command} lacks {sorted(flags - ours)}"
    dests = {action.dest for action in parser._actions}
    assert {"interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs"} <= dests


@pytest.mark.parametrize(
    "argv",
    [
        ["-i", "virtual", "-c", "x", "-b", "500000"],
        ["-i", "virtual", "-c", "x", "--fd", "--data-bitrate", "2000000", "--timing", *FD],
        ["-i", "etcs_local", "-c", "y", "--timing", *CLASSIC, "--bus-kwargs", "app_name=CANoe", "serial=1234"],
        ["-i", "udp_multicast", "-c", "239.74.9.9", "--bus-kwargs", "port=43321", "hop_limit=2", "--fd"],
    ],
)
def test_the_bus_gets_what_python_cans_tools_would_give_it(argv: list[str], monkeypatch, capsys) -> None:
    """Parsed and opened by python-can's can.cli, or by ours: the same can.Bus call."""
    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(can, "Bus", lambda **config: calls.append(config))
    theirs = argparse.ArgumentParser()
    can.cli.add_bus_arguments(theirs)
    can.cli.create_bus_from_namespace(theirs.parse_args(argv))
    open_bus(parse_bus_flags(argv))
    capsys.readouterr()  # python-can's --timing prints the timing
    assert calls[1] == {**calls[0], "ignore_config": True}


def test_timing_parses_to_python_cans_classes_and_prints_nothing(capsys) -> None:
    classic = parse_bus_flags(["--timing", *CLASSIC]).timing
    assert classic == can.BitTiming(f_clock=8_000_000, brp=1, tseg1=5, tseg2=2, sjw=1, nof_samples=1)
    flexible = parse_bus_flags(["--fd", "--timing", *FD]).timing
    assert isinstance(flexible, can.BitTimingFd) and flexible.nom_bitrate == 500_000
    assert flexible.data_bitrate == 2_000_000
    assert capsys.readouterr().out == ""  # python-can's own action prints the timing on stdout


@pytest.mark.parametrize(
    ("timing", "expected"),
    [
        (CLASSIC[:-1], "classical CAN timing lacks nof_samples (it takes f_clock brp tseg1 tseg2 sjw nof_samples)"),
        (
            FD[:4],
            "CAN FD timing lacks nom_sjw data_brp data_tseg1 data_tseg2 data_sjw (it takes f_clock nom_brp "
            "nom_tseg1 nom_tseg2 nom_sjw data_brp data_tseg1 data_tseg2 data_sjw)",
        ),
        (["f_clock=8000000", "tseg=5"], "unknown key 'tseg' (did you mean tseg2?)"),
        ([*CLASSIC[:1], "f_clock"], "expected KEY=VALUE, but got 'f_clock'"),
        (["f_clock=8MHz"], "f_clock: expected an integer >= 1, but got '8MHz'"),
        (["brp=-1"], "brp: expected an integer >= 1, but got '-1'"),
        ([*CLASSIC[:2], "tseg1=500", *CLASSIC[3:]], "classical CAN timing: tseg1 (=500) must be in [1...16]."),
        ([*FD, "brp=2"], "brp is classical CAN's, but the other keys are CAN FD's"),
    ],
)
def test_a_bad_timing_is_one_line_naming_what_is_wrong(timing: list[str], expected: str, capsys) -> None:
    last = _refused(emulator_main, [CASE1, *lonely_bus(), "--timing", *timing], capsys)
    assert last == f"etcs-emulator: error: argument --timing: {expected}", last


@pytest.mark.parametrize(
    ("main", "argv", "expected"),
    [
        (emulator_main, [CASE1, "-b", "0"], "argument -b/--bitrate: expected an integer >= 1, but got '0'"),
        (hil_main, ["run", CASE1, "--data-bitrate", "-1"],
         "argument --data-bitrate: expected an integer >= 1, but got '-1'"),
        (controller_main, [CASE1, "--data-bitrate=2M"],
         "argument --data-bitrate: expected an integer >= 1, but got '2M'"),
        (hil_main, ["record", "x.log", "-i", "vectr"],
         "argument -i/--interface: expected a python-can interface, but got 'vectr' (did you mean vector?)"),
        (emulator_main, [CASE1, "-i", "SocketCAN"], "but got 'SocketCAN' (did you mean socketcan?)"),
        (controller_main, [CASE1, "-i", "nosuchbus"], "but got 'nosuchbus' (e.g. socketcan, virtual, udp_multicast"),
    ],
)  # fmt: skip
def test_a_bad_bus_flag_is_one_short_line(main, argv: list[str], expected: str, capsys) -> None:
    last = _refused(main, argv, capsys)
    assert expected in last and "invalid choice" not in last and len(last) < 200, last


def test_every_interface_python_can_knows_is_taken_entry_points_too() -> None:
    from importlib.metadata import entry_points

    assert "etcs_local" in {ep.name for ep in entry_points(group="can.interface")}
    for name in sorted(can.VALID_INTERFACES | {"etcs_local"}):
        assert parse_bus_flags(["-i", name]).interface == name


# -- --name=value extras: bus keyword arguments, as python-can's tools take them ------------------------


def test_name_value_extras_become_bus_kwargs_and_reach_the_child() -> None:
    args = parse_bus_flags(["-i", "vector", "-c", "0", "--app-name=CANoe", "-b", "500000", "--bus-kwargs", "serial=1"])
    assert args.bus_kwargs == {"serial": 1, "app_name": "CANoe"}
    assert bus_argv(args) == ["-i", "vector", "-c", "0", "-b", "500000", "--bus-kwargs", "serial=1", "app_name=CANoe"]
    # an extra wins over --bus-kwargs of the same name, and takes the same types
    args = parse_bus_flags(["--bus-kwargs", "poll_interval=1", "--poll-interval=0.5", "--receive-own-messages=true"])
    assert args.bus_kwargs == {"poll_interval": 0.5, "receive_own_messages": True}


def test_an_extra_reaches_a_real_virtual_bus_which_ignores_it(monkeypatch) -> None:
    real_bus = can.Bus
    opened: list[dict[str, Any]] = []

    def spy(**config: Any) -> can.BusABC:
        opened.append(config)
        return real_bus(**config)

    monkeypatch.setattr(can, "Bus", spy)
    bus = open_bus(parse_bus_flags(["-i", "virtual", "-c", "extras", "--app-name=CANoe"]))
    try:
        assert isinstance(bus, can.interfaces.virtual.VirtualBus)
        assert opened[0]["app_name"] == "CANoe" and opened[0]["single_handle"] is True
    finally:
        bus.shutdown()


@pytest.fixture
def bus_opens(monkeypatch) -> list[tuple[argparse.Namespace, dict[str, Any]]]:
    """Every command's bus open recorded, and failing at once: what the flags became, without a bus."""
    calls: list[tuple[argparse.Namespace, dict[str, Any]]] = []

    def refuse(namespace: argparse.Namespace, **kwargs: Any) -> can.BusABC:
        calls.append((namespace, kwargs))
        raise argparse.ArgumentError(None, f"Unable to instantiate bus from arguments {vars(namespace)}.") from (
            ValueError("no bus in this test")
        )

    monkeypatch.setattr(can.cli, "create_bus_from_namespace", refuse)
    return calls


def test_every_command_that_opens_a_bus_takes_the_extras(bus_opens, tmp_path: Path, capsys) -> None:
    log = tmp_path / "in.log"
    log.write_text("(0.000000) can0 123#00\n")
    flags = ["-i", "udp_multicast", "-c", "239.74.9.8", "--app-name=CANoe", "--fd", "--timing", *FD]
    runs = {
        "etcs-emulator": (emulator_main, [CASE1, "--no-plot", "--quiet", "--out", str(tmp_path / "e"), *flags]),
        "etcs-controller": (controller_main, [CASE1, *flags]),
        "etcs-hil": (
            hil_main,
            ["run", CASE1, "--duration", "0.01", "--no-plot", "--quiet", "--out", str(tmp_path / "r"), *flags],
        ),
    }
    for main, argv in runs.values():
        assert main(argv) == 2
    assert hil_main(["replay", str(log), *flags]) == 2
    assert hil_main(["record", str(tmp_path / "rec.log"), *flags]) == 2
    errors = capsys.readouterr().err.splitlines()
    assert len(errors) == len(bus_opens) == 5, errors
    for line in errors:
        assert line.endswith(": error: cannot open udp_multicast bus on '239.74.9.8': no bus in this test"), line
    for namespace, kwargs in bus_opens:
        assert namespace.bus_kwargs == {"app_name": "CANoe"} and namespace.fd is True
        assert namespace.timing == parse_bus_flags(["--timing", *FD]).timing
        assert kwargs == {"ignore_config": True}


@pytest.mark.parametrize(
    ("main", "argv", "expected"),
    [
        (emulator_main, [CASE1, "--duraton=5"], "--duraton=5: did you mean --duration?"),
        (hil_main, ["run", CASE1, "--duraton=5"], "--duraton=5: did you mean --duration?"),
        (hil_main, ["record", "x.log", "--idle-timout=3"], "--idle-timout=3: did you mean --idle-timeout?"),
        (controller_main, [CASE1, "--idle-timeot=0"], "--idle-timeot=0: did you mean --idle-timeout?"),
    ],
)
def test_a_misspelt_flag_is_not_taken_for_a_bus_kwarg(main, argv: list[str], expected: str, capsys) -> None:
    last = _refused(main, argv, capsys)
    assert f"error: unrecognized argument {expected}" in last, last
    assert "(for a bus keyword argument, give --bus-kwargs" in last
    # the subcommand's own name, as argparse gives it for its other errors
    assert last.split(": error:")[0] in ("etcs-emulator", "etcs-hil run", "etcs-hil record", "etcs-controller"), last


def test_a_name_the_bus_class_takes_is_no_misspelling(bus_opens, capsys) -> None:
    """udp_multicast's ``port`` is close to etcs-controller's ``--report``, but UdpMulticastBus takes it by name."""
    assert controller_main([CASE1, "-i", "udp_multicast", "--port=43999"]) == 2
    assert "no bus in this test" in capsys.readouterr().err
    assert bus_opens[0][0].bus_kwargs == {"port": 43999}
    last = _refused(controller_main, [CASE1, "-i", "pcan", "--port=43999"], capsys)  # pcan takes no port
    assert "did you mean --report?" in last


@pytest.mark.parametrize(
    ("main", "argv", "expected"),
    [
        (emulator_main, [CASE1, "--app-name", "CANoe"], "etcs-emulator: error: unrecognized arguments: --app-name"),
        (emulator_main, [CASE1, "--app_name=CANoe"], "unrecognized arguments: --app_name=CANoe"),
        (hil_main, ["run", CASE1, "--app-name=My CANoe"], "unrecognized arguments: --app-name=My CANoe"),
        (controller_main, [CASE1, "-x=1"], "unrecognized arguments: -x=1"),
        # commands that open no bus refuse every unknown argument, as before
        (hil_main, ["simulate", CASE1, "--app-name=CANoe"], "error: unrecognized arguments: --app-name=CANoe"),
        (hil_main, ["report", "x.log", "--bitrate=5"], "etcs-hil report: error: unrecognized arguments: --bitrate=5"),
    ],
)  # fmt: skip
def test_anything_else_unknown_is_refused_as_argparse_refuses_it(main, argv: list[str], expected: str,
                                                                 capsys) -> None:  # fmt: skip
    assert expected in _refused(main, argv, capsys)


# -- real buses, --fd, and what report.json says -----------------------------------------------------


@pytest.mark.parametrize("interface", ["virtual", "etcs_local", "udp_multicast"])
def test_real_buses_open_with_everything_python_cans_tools_pass(interface: str) -> None:
    """create_bus_from_namespace adds single_handle=True; --fd, --data-bitrate, --timing go to the bus as well."""
    group, port = private_multicast_group()
    where = ["-c", group, "--bus-kwargs", f"port={port}"] if interface == "udp_multicast" else ["-c", "real"]
    args = parse_bus_flags(["-i", interface, *where, "--fd", "--data-bitrate", "2000000", "--timing", *FD,
                            "--app-name=CANoe"])  # fmt: skip
    buses = [open_bus(args), open_bus(args, fd=True)]  # --fd and a layout's fd=True together: no clash
    try:
        buses[0].send(can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True))
        received = buses[1].recv(timeout=2.0)
        assert received is not None and received.is_fd and bytes(received.data) == bytes(range(12))
        if interface == "udp_multicast":
            assert buses[0].protocol == can.CanProtocol.CAN_FD
    finally:
        for bus in buses:
            bus.shutdown()


def test_fd_comes_from_the_flag_or_from_the_layout(monkeypatch) -> None:
    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(can, "Bus", lambda **config: calls.append(config))
    open_bus(parse_bus_flags(["--fd"]), fd=True)
    open_bus(parse_bus_flags([]), fd=True)
    open_bus(parse_bus_flags(["--bus-kwargs", "fd=true"]))
    open_bus(parse_bus_flags([]))
    assert [call.get("fd") for call in calls] == [True, True, True, None]
    assert bus_report(parse_bus_flags([]), fd=True) == {"fd": True} and bus_report(parse_bus_flags([])) == {}


def test_a_failed_open_is_one_line_without_the_namespace() -> None:
    args = parse_bus_flags(["-i", "udp_multicast", "--bus-kwargs", "port=99999", "--app-name=CANoe"])
    with pytest.raises(BusSetupError) as caught:
        open_bus(args)
    message = str(caught.value)
    assert message.startswith(f"cannot open udp_multicast bus on '{args.channel or '239.74.163.2'}': ")
    assert "\n" not in message and "Namespace" not in message and "CANoe" not in message and "{" not in message
    with pytest.raises(BusSetupError, match=r"^-i kvaser needs a channel: give it with -c CHANNEL$"):
        open_bus(parse_bus_flags(["-i", "kvaser"]))


def test_a_run_with_fd_and_extras_says_so_in_its_report(tmp_path: Path, capsys) -> None:
    argv = ["run", CASE1, "--duration", "0.05", "--no-plot", "--quiet", "--out", str(tmp_path), "-i", "virtual",
            "--fd", "--data-bitrate", "2000000", "--timing", *FD, "--app-name=CANoe"]  # fmt: skip
    assert hil_main(argv) == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["fd"] is True and report["data_bitrate"] == 2_000_000
    assert report["timing"] == {"f_clock": 80_000_000, "nom_brp": 1, "nom_tseg1": 119,
                                "nom_tseg2": 40, "nom_sjw": 40, "data_brp": 1, "data_tseg1": 29, "data_tseg2": 10,
                                "data_sjw": 10}  # fmt: skip
    assert report["bus_kwargs"] == {"app_name": "CANoe"} and report["interface"] == "virtual"


def test_the_plain_fd_run_of_the_brief(tmp_path: Path, capsys) -> None:
    assert hil_main(["run", CASE1, "--duration", "0.05", "--no-plot", "--out", str(tmp_path), "-i", "virtual",
                     "--fd"]) == 0  # fmt: skip
    capsys.readouterr()
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["fd"] is True and "timing" not in report and "data_bitrate" not in report


def test_a_run_without_bus_flags_reports_none_of_them(tmp_path: Path, capsys) -> None:
    assert hil_main(["run", CASE1, "--duration", "0.02", "--no-plot", "--quiet", "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    report = json.loads((tmp_path / "report.json").read_text())
    assert not {"fd", "data_bitrate", "timing"} & set(report) and report["bus_kwargs"] == {}
