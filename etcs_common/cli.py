"""What every console entry point shares: python-can's bus flags, signals, error handling."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from etcs_common.errors import BusSetupError, EtcsError

DEFAULT_INTERFACE = "virtual"
DEFAULT_VIRTUAL_CHANNEL = "etcs"
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's own flags, with the same meaning as in ``python -m can.logger``."""
    group = parser.add_argument_group("bus", "which CAN bus to use (python-can's flags)")
    group.add_argument(
        "-i", "--interface", default=DEFAULT_INTERFACE,
        help=f"python-can interface, e.g. virtual, socketcan, pcan, kvaser (default: {DEFAULT_INTERFACE})",
    )  # fmt: skip
    group.add_argument(
        "-c", "--channel", default=None,
        help=f"channel, e.g. vcan0 (default: {DEFAULT_SOCKETCAN_CHANNEL} for socketcan, "
        f"{DEFAULT_VIRTUAL_CHANNEL} for virtual)",
    )  # fmt: skip
    group.add_argument("-b", "--bitrate", type=int, default=None, help="bitrate in bit/s, where the interface needs it")
    group.add_argument(
        "--python-can-config", action="store_true",
        help="also read python-can's configuration files and CAN_* environment variables",
    )  # fmt: skip


def add_realtime_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("real-time clock", "how hard --clock realtime may lean on the machine")
    group.add_argument(
        "--rt-priority", type=int, default=0, metavar="N", choices=range(100),
        help="run the clock's thread at SCHED_FIFO priority N (1-99; needs root or CAP_SYS_NICE); "
        "keeps the period when other processes load the machine. Default 0: normal priority",
    )  # fmt: skip
    group.add_argument(
        "--busy-wait", action="store_true",
        help="spin through the whole period instead of sleeping until 0.3 ms before it: steadier on "
        "virtual machines, costs one core",
    )  # fmt: skip


def channel_of(args: argparse.Namespace) -> str:
    if args.channel:
        return str(args.channel)
    return DEFAULT_VIRTUAL_CHANNEL if args.interface == "virtual" else DEFAULT_SOCKETCAN_CHANNEL


def open_bus(args: argparse.Namespace, **extra: Any) -> Any:
    """Open the bus the flags describe; any failure becomes one BusSetupError line."""
    import can

    kwargs: dict[str, Any] = {"interface": args.interface, "channel": channel_of(args), **extra}
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    try:
        return can.Bus(ignore_config=not args.python_can_config, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusSetupError(f"cannot open {args.interface} bus on {kwargs['channel']!r}: {exc}") from exc


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so loops end cleanly and flush what they hold."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        del signum, frame
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


def run_cli(
    body: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser, argv: Sequence[str] | None
) -> int:
    """Parse, run, and turn every expected failure into one line and exit code 2."""
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        return body(args)
    except EtcsError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        sys.stderr.close()
        return 0
