"""``etcs-hil record LOG``: write every frame seen on a bus to a log, as a third node beside the rig.

The recorder of a containerised rig (the emulator and the ECU in containers of their own, on
``udp_multicast`` or ``vcan0``): it sees the bus as ``candump`` does, from outside both nodes,
and its log is what ``etcs-hil report`` judges. It stops when the bus has been silent for
``--idle-timeout`` once frames have come (the run is over), or on SIGINT/SIGTERM; the log is
flushed and closed in every case, so a ``docker stop`` loses nothing already received.
python-can's writer is chosen by the log's suffix, as for ``--log``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from etcs_common.cli import add_bus_arguments, log_channel, number, open_bus, received_signal, stop_on_signals
from etcs_common.errors import EXIT_FAILED
from etcs_common.heartbeat import Heartbeat, add_heartbeat_argument, heartbeat_from
from etcs_common.text import shorten_path

if TYPE_CHECKING:
    import can

    from emulator.runner import LogWriter

PROG = "etcs-hil record"
#: Longest single wait for a frame: a signal, the idle and the start timeout are noticed this soon.
POLL_S = 0.05


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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


@dataclass(frozen=True)
class Recording:
    frames: int
    seconds: float  # from the first frame to the last
    ended_by: str  # "idle", "start_timeout", "stop"


def record(
    bus: can.BusABC,
    on_frame: Callable[[can.Message], None],
    stop: threading.Event,
    *,
    idle_timeout_s: float | None,
    start_timeout_s: float | None,
    heartbeat: Heartbeat | None = None,
) -> Recording:
    """Hand every frame received on ``bus`` to ``on_frame`` until silence, the start timeout or ``stop``."""
    monotonic = time.monotonic
    started = monotonic()
    first = last = None
    frames = 0
    ended_by = "stop"
    while not stop.is_set():
        if heartbeat is not None:
            heartbeat.beat()
        msg = bus.recv(timeout=POLL_S)
        now = monotonic()
        if msg is None:
            if last is None:
                if start_timeout_s is not None and now - started > start_timeout_s:
                    ended_by = "start_timeout"
                    break
            elif idle_timeout_s is not None and now - last > idle_timeout_s:
                ended_by = "idle"
                break
            continue
        on_frame(msg)
        frames += 1
        if first is None:
            first = now
        last = now
    return Recording(frames, (last - first) if first is not None and last is not None else 0.0, ended_by)


def run(args: argparse.Namespace) -> int:
    from emulator.runner import channel_free, open_log_writer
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
