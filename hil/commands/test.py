"""``etcs-hil test SUITE... --ecu "CMD"``: the firmware under test, started fresh for each scenario and judged.

For each test: a bus of its own (``-i udp_multicast`` without ``-c``: a private group), the
firmware started (:mod:`hil.firmware.ecu_process`) and waited on until it prints READY or
sends a frame, the emulated throttle body run in this process on the scenario, the firmware
stopped (SIGTERM, then SIGKILL), and the run judged: the bounds, the conformance checks and
the scenario's expectations (:mod:`hil.results`). Without ``--ecu`` the reference ECU
(``etcs-controller``) is the firmware. A firmware that exits early, never gets ready or
crashes is a test *error*; the suite goes on.

Outputs, in ``--out``: a folder per test (trace.csv, report.json, plot.png, bus.log, ecu.log
for its stdout, ecu.err.log for its stderr), ``junit.xml`` (a testsuite per scenario, a
testcase per check and expectation), ``summary.json`` and ``report.html``. Exit 0 when every
test passed, 1 when one failed or errored, 2 on bad input, 130/143 on a signal (what ran is
written).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from etcs_common.cli import add_bus_arguments, add_late_share_argument, number, prepare_out_dir, stop_on_signals

#: What a test folder may hold.
TEST_FILES = ("trace.csv", "report.json", "plot.png", "bus.log", "ecu.log", "ecu.err.log")
SUITE_FILES = ("junit.xml", "summary.json", "report.html")
#: Interfaces whose default clock is real time (a real bus, or SocketCAN's vcan on a real kernel).
REALTIME_INTERFACES = ("socketcan", "pcan", "kvaser", "vector", "ixxat", "nican", "neovi", "slcan", "gs_usb",
                       "cantact", "systec", "canalystii", "etas", "seeedstudio", "usb2can", "serial")  # fmt: skip


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from emulator import CLOCKS

    parser = subparsers.add_parser(
        "test", help="run a firmware under test against a suite of scenarios and judge it",
        description="Run the firmware under test (--ecu CMD; default: the reference ECU) as a process against each "
        "scenario of the suite, and judge it: bounds, the contract's conformance checks, the scenarios' "
        "expectations. Writes a folder per test, junit.xml, summary.json and report.html.",
    )  # fmt: skip
    parser.add_argument("suite", nargs="+", type=Path, metavar="SUITE",
                        help="scenario files, folders of them, or suite files (suites/conformance.yaml)")  # fmt: skip
    parser.add_argument(
        "--ecu", default=None, metavar="CMD",
        help="the firmware's command line, split as a shell would; {interface}, {channel}, {scenario} and {out} "
        "and {port} (udp_multicast's) are filled in (also in ETCS_INTERFACE, ETCS_CHANNEL, ETCS_SCENARIO, ETCS_OUT, "
        "ETCS_PORT). Default: the reference ECU",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("out/test"), help="the suite's folder (default out/test)")
    parser.add_argument("--clock", choices=CLOCKS, default=None,
                        help="lockstep or realtime (default: realtime on socketcan and hardware, else lockstep; "
                        "lock-step needs a firmware that answers each status)")  # fmt: skip
    parser.add_argument("--ecu-ready-timeout", type=number(gt=0, le=3600), default=20.0, metavar="S",
                        help="how long the firmware has to print READY or send a frame (default 20 s)")  # fmt: skip
    parser.add_argument("--ecu-grace", type=number(gt=0, le=600), default=3.0, metavar="S",
                        help="how long the firmware may take to exit after SIGTERM (default 3 s)")  # fmt: skip
    parser.add_argument("--lockstep-timeout", type=number(gt=0, le=600), default=2.0, metavar="S",
                        help="lock-step: wall seconds to wait for an answer to a status (default 2)")  # fmt: skip
    parser.add_argument("--max-overrun-share", type=number(ge=0, le=1), default=0.01, metavar="SHARE",
                        help="real time: the rig's own overruns allowed (default 0.01)")  # fmt: skip
    add_late_share_argument(parser)
    parser.add_argument("--no-plot", action="store_true", help="no plot.png per test (matplotlib is slow)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary folder")
    add_bus_arguments(parser)
    parser.set_defaults(interface="udp_multicast")  # the firmware is a process of its own: a bus across processes
    return parser


def run(args: argparse.Namespace) -> int:
    from emulator.scenario import load_scenario
    from etcs_common.cli import refuse_in_process_bus
    from etcs_common.errors import ConfigError
    from hil.firmware.ecu_process import ecu_argv
    from hil.firmware.suite import folder_name, plan

    refuse_in_process_bus(args, "etcs-hil test")  # the firmware is a process of its own
    name, tests = plan(args.suite)
    problems: list[str] = []
    scenarios = {}
    for test in tests:  # every scenario checked before anything runs: bad input is exit 2, not a test error
        try:
            scenarios[test.name] = load_scenario(test.scenario, duration_s=test.duration_s)
        except ConfigError as error:
            problems += error.problems
    if problems:
        raise ConfigError(problems)
    command = args.ecu if args.ecu is not None else _reference_command(args)
    ecu_argv(command, {"interface": "x", "channel": "x", "scenario": "x", "out": "x", "port": "1"})  # a typo: now
    root = prepare_out_dir(args.out, files=SUITE_FILES)
    for test in tests:
        prepare_out_dir(root / folder_name(test.name), files=TEST_FILES)
    stop = stop_on_signals()
    started, wall = time.strftime("%Y-%m-%dT%H:%M:%S%z"), time.monotonic()
    results: list[dict[str, Any]] = []
    for test in tests:
        if stop.is_set():
            break
        result = _run_test(test, scenarios[test.name], args, root, command, stop)
        results.append(result)
        if not args.quiet:
            failing = [c["name"] for c in result.get("checks", []) if c["gating"] and not c["passed"]]
            detail = result.get("error") or ", ".join(failing)
            print(f"{result['verdict'].upper():5}  {test.name}  {result['wall_s']:.1f} s" + (f"  ({detail})" if detail
                  else ""), flush=True)  # fmt: skip
    summary = _summary(name, args, started, time.monotonic() - wall, results, planned=len(tests))
    _write_suite(root, summary)
    counts = summary["counts"]
    print(f"{counts['passed']} passed, {counts['failed']} failed, {counts['errors']} errors of {len(tests)} tests"
          f" in {summary['wall_s']:.1f} s: {root / 'report.html'}")  # fmt: skip
    if stop.is_set():
        return 0  # run_cli makes it 130/143
    return 0 if counts["passed"] == len(tests) else 1


def _reference_command(args: argparse.Namespace) -> str:
    """The reference ECU as the firmware (lock-step: it may wait for the rig as long as a loaded machine makes it)."""
    import shlex

    from hil.rig.closed_loop import LOCKSTEP_SILENCE_TIMEOUT_S

    words = [sys.executable, "-m", "controller", "{scenario}", "-i", "{interface}", "-c", "{channel}", "--ready"]
    if args.interface == "udp_multicast":
        words += ["--bus-kwargs", "port={port}"]
    if args.clock != "realtime":
        words += ["--silence-timeout", str(LOCKSTEP_SILENCE_TIMEOUT_S)]
    return shlex.join(words)


def _clock(args: argparse.Namespace, test_clock: str | None) -> str:
    if test_clock is not None:
        return test_clock
    if args.clock is not None:
        return str(args.clock)
    return "realtime" if args.interface in REALTIME_INTERFACES else "lockstep"


def _run_test(test: Any, scenario: Any, args: argparse.Namespace, root: Path, command: str,
              stop: Any) -> dict[str, Any]:  # fmt: skip
    import os

    from dbc.contract import load_contract
    from emulator.runner import run_emulator
    from etcs_common.cli import channel_of, open_bus
    from hil.firmware.ecu_process import EcuError, EcuProcess, ecu_argv, ecu_environment
    from hil.firmware.suite import folder_name
    from hil.results.conformance import answers_summary, ecu_checks, undriven_rows
    from hil.results.outputs import build_report, write_outputs
    from hil.results.verdict import clock_check

    folder = root / folder_name(test.name)
    began = time.monotonic()
    clock = _clock(args, test.clock)
    bus_args = argparse.Namespace(**vars(args))
    port = str(args.bus_kwargs.get("port", ""))
    if args.interface == "udp_multicast" and args.channel is None:
        from etcs_common.cli import private_multicast_group

        bus_args.channel, private_port = private_multicast_group()
        if "port" not in args.bus_kwargs:
            port = str(private_port)
            bus_args.bus_kwargs = {**args.bus_kwargs, "port": private_port}
    channel = channel_of(bus_args) or ""
    values = {"interface": args.interface, "channel": channel, "scenario": str(test.scenario.resolve()),
              "out": str(folder.resolve()), "port": port}  # fmt: skip
    entry: dict[str, Any] = {"name": test.name, "scenario": str(test.scenario.resolve()), "folder": folder.name,
                             "clock": clock, "channel": channel, "files": {}}  # fmt: skip
    files = {"ecu_stdout": folder / "ecu.log", "ecu_stderr": folder / "ecu.err.log"}
    bus = open_bus(bus_args)
    ecu = EcuProcess(ecu_argv(command, values), env=ecu_environment(values, os.environ), cwd=Path.cwd(),
                     stdout_path=files["ecu_stdout"], stderr_path=files["ecu_stderr"])  # fmt: skip
    try:
        ecu.start()
        try:
            ecu.wait_ready(args.ecu_ready_timeout, first_frame_seen=lambda: bus.recv(0.0) is not None)
        except EcuError as error:
            ended = ecu.stop(args.ecu_grace)
            return _error(entry, folder, files, str(error), began, ended.describe())
        while bus.recv(0.0) is not None:  # what it sent before the run is no answer to the run's statuses
            pass
        result = run_emulator(bus, scenario, load_contract(), clock, log_path=folder / "bus.log", channel_name=channel,
                              stop=stop, lockstep_wall_timeout_s=args.lockstep_timeout)  # fmt: skip
        ended = ecu.stop(args.ecu_grace)
    finally:
        ecu.stop(args.ecu_grace)
        bus.shutdown()
    clock_summary = result.clock.summary()
    checks = ecu_checks(scenario, result.trace, result.answers, result.receive, clock=clock,
                        late_share=args.max_late_share)
    if clock == "realtime":  # gating here: a suite whose rig fell behind did not test the firmware at its period
        held = clock_check(clock_summary, args.max_overrun_share)
        checks.append(replace(held, gating=True))
    report = build_report(
        result.trace, scenario, mode="test", law="external" if args.ecu is not None else "reference",
        completed=result.completed, aborted=result.abort.reason if result.abort else None, faults=result.faults,
        extra={"interface": args.interface, "channel": channel, "clock": clock_summary, "bus": result.summary(),
               "ecu_answers": answers_summary(result.answers),
               "ecu": {"argv": ecu_argv(command, values), "exit": ended.describe(), "early_exit": ended.early,
                       "ready_via": ecu.ready_via}},
        checks=checks, source=test.scenario, undriven=undriven_rows(result.answers, result.trace),
    )  # fmt: skip
    written = write_outputs(folder, result.trace, report, plot_png=not args.no_plot, bus_log=folder / "bus.log")
    entry["files"] = {**_relative(root, {**{k: Path(v) for k, v in written.items()}, **files})}
    entry["checks"] = [{"name": name, "kind": _kind(name), "passed": c["passed"], "gating": c["gating"],
                        "message": c["message"], "time_s": c.get("time_s")}
                       for name, c in report["checks"].items()]  # fmt: skip
    entry["wall_s"] = round(time.monotonic() - began, 3)
    if ended.early and not stop.is_set():  # it crashed or quit during the run: whatever the checks say, an error
        entry.update(verdict="error", error=f"the ECU {ended.describe()} during the run: {ecu.stderr_tail()}")
    else:
        entry.update(verdict=report["verdict"], error=None)
    return entry


def _error(entry: dict[str, Any], folder: Path, files: dict[str, Path], why: str, began: float,
           ended: str) -> dict[str, Any]:  # fmt: skip
    entry.update(verdict="error", error=f"{why} ({ended})", checks=[], wall_s=round(time.monotonic() - began, 3))
    entry["files"] = _relative(folder.parent, {k: v for k, v in files.items() if v.exists()})
    return entry


def _relative(root: Path, files: dict[str, Path]) -> dict[str, str]:
    return {key: str(path.resolve().relative_to(root.resolve())) for key, path in files.items() if path.exists()}


def _kind(name: str) -> str:
    from hil.results.conformance import CONFORMANCE_CHECKS

    if name.startswith("expect."):
        return "expectation"
    return "conformance" if name in CONFORMANCE_CHECKS else "check"


def _summary(name: str, args: argparse.Namespace, started: str, wall_s: float, results: list[dict[str, Any]], *,
             planned: int) -> dict[str, Any]:  # fmt: skip
    counts = {"passed": sum(r["verdict"] == "pass" for r in results),
              "failed": sum(r["verdict"] == "fail" for r in results),
              "errors": sum(r["verdict"] == "error" for r in results),
              "not_run": planned - len(results)}  # fmt: skip
    return {"suite": name, "started_utc": started, "wall_s": round(wall_s, 3), "ecu": args.ecu,
            "clock": args.clock or "per interface", "interface": args.interface, "counts": counts,
            "tests": results}  # fmt: skip


def _write_suite(root: Path, summary: dict[str, Any]) -> None:
    from hil.firmware.html import write_html_report
    from hil.firmware.junit import write_suite_junit
    from hil.results.tables import write_json

    write_json(root / "summary.json", summary)
    write_suite_junit(root / "junit.xml", summary)
    write_html_report(root / "report.html", summary)
