"""``etcs-controller``: the reference ECU alone on a bus, answering ETC_Status frames.

Top-level imports stay light: the signal handlers go in (:func:`etcs_common.cli.run_cli`)
before numpy, cantools and python-can are imported.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from etcs_common.cli import (
    add_bus_arguments,
    add_mapping_argument,
    number,
    open_bus,
    prepare_out_file,
    received_signal,
    refuse_in_process_bus,
    run_cli,
    stop_on_signals,
)
from etcs_common.files import write_text
from etcs_common.heartbeat import add_heartbeat_argument, heartbeat_from

PROG = "etcs-controller"


def _parser() -> argparse.ArgumentParser:
    from controller.params import LAWS

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Reference throttle ECU (ABLF, QLF or PID) on a CAN bus. Answers every ETC_Status with an "
        "ETC_Command until SIGINT/SIGTERM, or until the emulator has been silent for --idle-timeout seconds "
        "(the scenario ended).",
    )
    parser.add_argument("config", type=Path, help="scenario YAML (its 'controller' section) or a controller YAML")
    parser.add_argument("--law", choices=LAWS, default=None, help="control law (default: the file's)")
    parser.add_argument("--report", type=Path, default=None, help="write the node's counters as JSON here on exit")
    parser.add_argument(
        "--idle-timeout", type=number(ge=0.0), default=2.0,
        help="exit after this many seconds without a frame, once frames have come (default 2; 0 = never)",
    )  # fmt: skip
    parser.add_argument(
        "--silence-timeout", type=number(gt=0.0, le=60.0), default=None, metavar="S",
        help="enter the safe state after S seconds of wall time without a frame (default: the file's "
        "fail_safe.silence_timeout_s, 0.5). A lock-step emulator is silent while it computes, for as long "
        "as a loaded machine makes it: give it room there",
    )  # fmt: skip
    parser.add_argument("--ready", action="store_true", help="print READY on stdout once the bus is open")
    add_heartbeat_argument(parser)
    add_mapping_argument(parser)
    add_bus_arguments(parser)
    return parser


def _body(args: argparse.Namespace) -> int:
    from controller.node import ControllerNode, serve
    from controller.params import load_controller_params
    from dbc.contract import load_contract
    from dbc.layout import bus_options, load_layout
    from etcs_common.sending import PatientSender

    params = load_controller_params(args.config).with_law(args.law).with_silence_timeout(args.silence_timeout)
    layout = load_layout(args.mapping, "ecu")
    refuse_in_process_bus(args, PROG)
    if args.report is not None:
        prepare_out_file(args.report, flag="--report")
    contract = load_contract()
    stop = stop_on_signals()
    node = ControllerNode(params, contract, layout=layout)
    bus = open_bus(args, **bus_options(layout))
    sender = PatientSender(bus)
    try:
        if args.ready:
            _warm_up(params, contract, layout)
            print("READY", flush=True)
        serve(bus, node, stop, idle_timeout_s=args.idle_timeout or None, heartbeat=heartbeat_from(args.heartbeat),
              sender=sender)  # fmt: skip
    finally:
        bus.shutdown()
        report = node.report()
        report["send"] = sender.as_dict()
        report["stopped_by"] = received_signal()
        if args.report is not None:
            write_text(args.report, json.dumps(report, indent=2) + "\n")
    stopped = f", stopped by {report['stopped_by']}" if report["stopped_by"] else ""
    print(
        f"{PROG}: {report['law']}: {report['statuses']} statuses, {report['commands']} commands, "
        f"safe commands {report['safe_commands'] or 0}, rejected {report['receive']['rejected'] or 0}{stopped}",
        file=sys.stderr,
    )
    return 0  # run_cli makes it 130/143 after a signal


def _warm_up(params: Any, contract: Any, layout: Any) -> None:
    """One status through a throwaway node before READY: the first answer then costs what the others cost.

    The first pass through the receiver, the checks and the law imports and builds what they
    use (1.9 ms against 0.3 ms measured in lock-step): at a 1 ms period in real time that first
    answer came after the next status. A node of its own, so the real one starts untouched.
    """
    from controller.node import ControllerNode
    from dbc.contract import SENSORS, STATUS
    from dbc.messages import Sensors, Status, sensors_signals, status_signals

    if layout is not None:  # a mapped layout's frames are the firmware's own: nothing to make here
        return
    node = ControllerNode(params, contract)
    status = Status(0.1, 0.0, 0.0, command_timeout=False, supply_saturated=False, end_stop_contact=False,
                    command_rejected=False)  # fmt: skip
    node.on_batch([contract.encoder(SENSORS).encode(sensors_signals(Sensors(1.0, 4.0, 0.0))),
                   contract.encoder(STATUS).encode(status_signals(status))])  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_body, _parser, argv, prog=PROG)


if __name__ == "__main__":
    raise SystemExit(main())
