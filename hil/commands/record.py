"""``etcs-hil record LOG``: the command line of :mod:`hil.logs.record` (the recording loop is there).

Its flags, the log made at the first frame and closed whatever ends the recording, and the
closing line on stderr: exit 1 when no frame came within ``--start-timeout``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from etcs_common.cli import add_bus_arguments, log_channel, number, open_bus, received_signal, stop_on_signals

if TYPE_CHECKING:
    import can

    from emulator.runner import LogWriter

PROG = "etcs-hil record"


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from etcs_common.heartbeat import add_heartbeat_argument

    help_text = "write every frame on a bus to a log until the bus falls silent (a third node, as candump)"
    p = sub.add_parser("record", help=help_text, description=help_text)
    p.add_argument(
        "log", type=Path,
        help="the log to write; its suffix picks python-can's format: .log (candump -L), .asc, .blf, .trc, .csv, "
        "and .gz of them but .blf",
    )  # fmt: skip
    p.add_argument(
        "--idle-timeout", type=number(ge=0.0), default=2.0, metavar="S",
        help="stop after S seconds without a frame, once frames have come (default 2; 0 = never)",
    )  # fmt: skip
    p.add_argument(
        "--start-timeout", type=number(ge=0.0), default=0.0, metavar="S",
        help="give up and exit 1 when no frame has come within S seconds (default 0 = wait for ever)",
    )  # fmt: skip
    add_heartbeat_argument(p)
    add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    from emulator.runner import channel_free, open_log_writer
    from etcs_common.errors import EXIT_FAILED
    from etcs_common.heartbeat import heartbeat_from
    from etcs_common.text import shorten_path
    from hil.logs.record import record
    from hil.results.outputs import checked_log_path

    checked_log_path(args.log, flag="LOG")
    stop = stop_on_signals()
    heartbeat = heartbeat_from(args.heartbeat)
    bus = open_bus(args)
    # The log is made at the first frame: a recording that gets none leaves what was at LOG alone.
    writer: LogWriter | None = None

    def write(msg: can.Message) -> None:
        nonlocal writer
        if writer is None:
            writer = open_log_writer(args.log, log_channel(args))
        writer.on_message_received(msg)

    try:
        recording = record(
            bus, channel_free(write), stop, idle_timeout_s=args.idle_timeout or None,
            start_timeout_s=args.start_timeout or None, heartbeat=heartbeat,
        )  # fmt: skip
    finally:
        if heartbeat is not None:
            heartbeat.close()
        if writer is not None:
            writer.stop()  # flushed and closed whatever ended the recording
        bus.shutdown()
    how = {"idle": f"the bus was silent for {args.idle_timeout:g} s", "stop": f"stopped by {received_signal()}"}
    if recording.ended_by == "start_timeout":
        print(f"{PROG}: no frame came within {args.start_timeout:g} s; {shorten_path(args.log)} not written",
              file=sys.stderr)  # fmt: skip
        return EXIT_FAILED
    print(
        f"{PROG}: {recording.frames} frames over {recording.seconds:.2f} s to {shorten_path(args.log)} "
        f"({how.get(recording.ended_by, recording.ended_by)})",
        file=sys.stderr,
    )
    return 0  # run_cli makes it 130/143 after a signal
