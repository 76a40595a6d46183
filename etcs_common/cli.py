"""What every console entry point shares: python-can's bus flags, signals, output checks, error handling.

Light on purpose (standard library only at import): a console entry point imports this,
installs its signal handlers through :func:`run_cli`, and only then imports numpy,
cantools, python-can and the rest, so a SIGTERM in the first second is handled too.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from etcs_common.errors import EXIT_BAD_INPUT, BusSetupError, ConfigError, EtcsError, Interrupted, OutputError

DEFAULT_INTERFACE = "virtual"
#: ``etcs-hil run``'s bus: both nodes in one process on this project's zero-copy in-process bus
#: (:mod:`hil.rig.localbus`, a python-can interface by entry point); the same frames as ``virtual``.
DEFAULT_RUN_INTERFACE = "etcs_local"
DEFAULT_VIRTUAL_CHANNEL = "etcs"
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"
#: python-can's own default group for udp_multicast (UdpMulticastBus.DEFAULT_GROUP_IPv4).
DEFAULT_MULTICAST_GROUP = "239.74.163.2"


class _BusKwargs(argparse.Action):
    """``--bus-kwargs key=value ...`` as in python-can's tools: extra keyword arguments for can.Bus."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        kwargs: dict[str, Any] = {}
        for item in values:
            key, sep, text = item.partition("=")
            if not sep or not key.isidentifier():
                parser.error(f"{option_string}: expected key=value, but got {item[:40]!r}")
            kwargs[key] = _bus_value(text)
        setattr(namespace, self.dest, kwargs)


def _bus_value(text: str) -> Any:
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def add_bus_arguments(parser: argparse.ArgumentParser, *, default_interface: str = DEFAULT_INTERFACE) -> None:
    """python-can's own flags (``can.cli.add_bus_arguments``), with the same meaning as in ``python -m can.logger``.

    Ours rather than python-can's: -i has a default and a channel default per interface, a bad
    value is one short line (python-can lists 24 interfaces, and prints --timing on stdout), and
    --python-can-config opts in to python-can's configuration files. ``default_interface`` is -i's default
    (``etcs-hil run``'s is :data:`DEFAULT_RUN_INTERFACE`). Unknown ``--name=value``
    arguments become bus keyword arguments too, as python-can's tools took them before 4.6 (4.6
    hands them to the log writer instead; ``--bus-kwargs`` works in both; see :func:`run_cli`).
    """
    group = parser.add_argument_group("bus", "which CAN bus to use (python-can's flags)")
    group.add_argument(
        "-i", "--interface", type=interface_name, default=default_interface,
        help=f"python-can interface, e.g. virtual, etcs_local, socketcan, pcan, kvaser, vector (default: "
        f"{default_interface})",
    )  # fmt: skip
    group.add_argument(
        "-c", "--channel", default=None,
        help=f"channel, e.g. vcan0 (default: {DEFAULT_SOCKETCAN_CHANNEL} for socketcan, {DEFAULT_VIRTUAL_CHANNEL} "
        f"for virtual and etcs_local, {DEFAULT_MULTICAST_GROUP} for udp_multicast; other interfaces: python-can's own "
        "default, where the backend has one)",
    )  # fmt: skip
    group.add_argument(
        "-b", "--bitrate", type=integer(ge=1), default=None, help="bitrate in bit/s, where the interface needs it"
    )
    group.add_argument("--fd", action="store_true", help="open the bus for CAN FD")
    group.add_argument(
        "--data-bitrate", type=integer(ge=1), default=None, metavar="DATA_BITRATE",
        help="CAN FD: bitrate of the data phase in bit/s",
    )  # fmt: skip
    group.add_argument(
        "--timing", nargs="+", default=None, action=_Timing, metavar="KEY=VALUE",
        help="bit timing instead of -b, where the interface takes it: classical CAN f_clock=8000000 brp=1 tseg1=5 "
        "tseg2=2 sjw=1 nof_samples=1, or CAN FD f_clock nom_brp nom_tseg1 nom_tseg2 nom_sjw data_brp data_tseg1 "
        "data_tseg2 data_sjw (python-can's can.BitTiming, can.BitTimingFd)",
    )  # fmt: skip
    group.add_argument(
        "--bus-kwargs", nargs="+", default={}, action=_BusKwargs, metavar="KEY=VALUE",
        help="more keyword arguments for python-can's Bus, e.g. port=43200 for udp_multicast; --name=value does "
        "the same (--app-name=CANoe is app_name='CANoe'), as python-can's tools took it before 4.6",
    )  # fmt: skip
    group.add_argument(
        "--python-can-config", action="store_true",
        help="also read python-can's configuration files and CAN_* environment variables",
    )  # fmt: skip


def interface_name(text: str) -> str:
    """An argparse ``type``: a python-can interface (built in or an entry point), or one line with close matches."""
    import can

    known = sorted(can.VALID_INTERFACES)  # python-can's own and the entry points' it read at import
    if text in known:
        return text
    lower = text.lower()
    import difflib  # imported where used, as logging and traceback: not on every command's start

    close = [lower] if lower in known else difflib.get_close_matches(lower, known, n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(close)}?" if close else "e.g. socketcan, virtual, udp_multicast, pcan, vector"
    raise argparse.ArgumentTypeError(f"expected a python-can interface, but got {text[:40]!r} ({hint})")


class _Timing(argparse.Action):
    """``--timing KEY=VALUE ...``: a ``can.BitTiming`` or ``can.BitTimingFd``, or one line naming what is wrong.

    Not python-can's own action: it prints the timing on stdout, and says only "Incomplete parameters".
    """

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        try:
            setattr(namespace, self.dest, parse_timing(values))
        except (ValueError, argparse.ArgumentTypeError) as exc:
            raise argparse.ArgumentError(self, str(exc)) from None


def parse_timing(items: Sequence[str]) -> Any:
    """``KEY=VALUE`` tokens as a ``can.BitTimingFd`` when they hold CAN FD keys, else a ``can.BitTiming``.

    The keys each needs are those of ``can.typechecking.BitTimingDict``/``BitTimingFdDict``, as
    python-can's tools read them; ``strict=False`` as there (the range checks of the classes).
    """
    import can
    from can.typechecking import BitTimingDict, BitTimingFdDict

    classic, flexible = list(BitTimingDict.__annotations__), list(BitTimingFdDict.__annotations__)
    positive = integer(ge=1)  # 8_000_000 too, as python-can's int()
    values: dict[str, int] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"expected KEY=VALUE, but got {item[:40]!r}")
        if key not in classic and key not in flexible:
            import difflib

            close = difflib.get_close_matches(key, classic + flexible, n=1, cutoff=0.6)
            takes = f"classical CAN takes {' '.join(classic)}; CAN FD nom_*, data_*"
            hint = f"did you mean {close[0]}?" if close else takes
            raise ValueError(f"unknown key {key[:40]!r} ({hint})")
        try:
            values[key] = positive(text)
        except argparse.ArgumentTypeError as exc:
            raise ValueError(f"{key}: {exc}") from None
    is_fd = any(key not in classic for key in values)
    wanted, kind = (flexible, "CAN FD") if is_fd else (classic, "classical CAN")
    stray = [key for key in values if key not in wanted]
    if stray:
        raise ValueError(f"{' '.join(stray)} is classical CAN's, but the other keys are CAN FD's")
    missing = [key for key in wanted if key not in values]
    if missing:
        raise ValueError(f"{kind} timing lacks {' '.join(missing)} (it takes {' '.join(wanted)})")
    try:
        if is_fd:
            return can.BitTimingFd(**values, strict=False)
        return can.BitTiming(**values, strict=False)
    except ValueError as exc:
        raise ValueError(f"{kind} timing: {' '.join(str(exc).split())}") from None


def add_log_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--log", type=Path, default=None, metavar="FILE",
        help="bus log to write; its suffix picks python-can's format: .log (candump -L), .asc, .blf, .trc, .csv, "
        "and .gz of them but .blf (default: bus.log in the output folder)",
    )  # fmt: skip


def add_mapping_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mapping", type=Path, default=None, metavar="FILE",
        help="speak the bus layout this mapping YAML declares onto your firmware's DBC (check it with "
        "etcs-hil mapping check FILE; default: the built-in etcs.dbc)",
    )  # fmt: skip


def add_verdict_arguments(parser: argparse.ArgumentParser, checks: Sequence[str], *, clock: bool = True) -> None:
    """``--fail-on`` (optional checks that gate the exit code too) and, for real-time runs, ``--max-overrun-share``."""

    def check_list(text: str) -> list[str]:
        names = [name.strip() for name in text.split(",") if name.strip()]
        unknown = [name for name in names if name not in checks]
        if unknown or not names:
            raise argparse.ArgumentTypeError(
                f"expected some of {', '.join(checks)} (comma-separated), but got {text!r}"
            )
        return names

    parser.add_argument(
        "--fail-on", type=check_list, action="extend", default=[], metavar="CHECK,...",
        help=f"also exit 1 when one of these checks fails ({', '.join(checks)}); the angle and error bounds always "
        "gate",
    )  # fmt: skip
    if clock:
        parser.add_argument(
            "--max-overrun-share", type=_share, default=0.01, metavar="SHARE",
            help="real-time clock: overrun periods beyond this share of all (default 0.01) fail the 'clock' check, "
            "which gates only with --fail-on clock",
        )  # fmt: skip
        add_late_share_argument(parser)


def add_late_share_argument(parser: argparse.ArgumentParser) -> None:
    """``--max-late-share``: the real-time answer breaches taken as scheduling noise (hil.results.conformance)."""
    parser.add_argument(
        "--max-late-share", type=_share, default=0.01, metavar="SHARE",
        help="real-time clock: statuses the ECU answered late (or twice, or unasked) up to this share of all "
        "(default 0.01) are scheduling noise of a machine that is not real-time, not failures; 0 allows none",
    )  # fmt: skip


def number(*, gt: float | None = None, ge: float | None = None, le: float | None = None) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in the range given (``gt``/``ge`` below, ``le`` above), or one line."""
    low = f"> {gt:g}" if gt is not None else (f">= {ge:g}" if ge is not None else "")
    rule = " and ".join(part for part in (low, f"<= {le:g}" if le is not None else "") if part)
    wanted = f"a finite number {rule}".rstrip()

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        inside = (
            math.isfinite(value)
            and (gt is None or value > gt)
            and (ge is None or value >= ge)
            and (le is None or value <= le)
        )
        if not inside:
            raise argparse.ArgumentTypeError(f"expected {wanted}, but got {text[:40]!r}")
        return value

    return parse


_share = number(ge=0.0, le=1.0)


def integer(*, ge: int | None = None, le: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer in [ge, le], or one line saying what was expected (never a list of choices)."""
    rule = " and ".join(part for part in (f">= {ge}" if ge is not None else "", f"<= {le}" if le is not None else "")
                        if part)  # fmt: skip
    wanted = f"an integer {rule}".rstrip()

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            value = None
        if value is None or (ge is not None and value < ge) or (le is not None and value > le):
            raise argparse.ArgumentTypeError(f"expected {wanted}, but got {text[:40]!r}")
        return value

    return parse


def add_log_input_arguments(parser: argparse.ArgumentParser, *, channel_help: str) -> None:
    """The flags of every command that reads a log: which of its channels, and what to do with bad lines."""
    parser.add_argument("--channel", "--log-channel", dest="channel", default=None, metavar="CH", help=channel_help)
    parser.add_argument(
        "--skip-bad", action="store_true",
        help="count and skip lines that cannot be parsed, and keep what a damaged file holds (default: exit 2)",
    )  # fmt: skip


def add_realtime_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("real-time clock", "how hard --clock realtime may lean on the machine")
    group.add_argument(
        "--rt-priority", type=integer(ge=0, le=99), default=0, metavar="N",
        help="run the clock's thread at SCHED_FIFO priority N (1-99; needs root or CAP_SYS_NICE); "
        "keeps the period when other processes load the machine. Default 0: normal priority",
    )  # fmt: skip
    group.add_argument(
        "--busy-wait", action="store_true",
        help="spin through the whole period instead of sleeping until 0.3 ms before it: steadier on "
        "virtual machines, costs one core",
    )  # fmt: skip


#: The control API (``--control``): where it listens unless told, and the token's environment variable.
DEFAULT_CONTROL_HOST = "127.0.0.1"
CONTROL_TOKEN_ENV = "ETCS_CONTROL_TOKEN"
#: Shortest token accepted: a bearer token is the only lock on a non-loopback bind.
MIN_CONTROL_TOKEN_CHARS = 16


@dataclass(frozen=True)
class ControlAddress:
    """Where the control API listens (``--control [HOST:]PORT``; port 0: any free port)."""

    host: str
    port: int

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def control_address(text: str) -> ControlAddress:
    """An argparse ``type``: ``PORT``, ``HOST:PORT`` or ``[IPV6]:PORT`` (one line naming what is wrong)."""
    host, port_text = DEFAULT_CONTROL_HOST, text
    if text.startswith("["):
        inside, bracket, rest = text[1:].partition("]")
        if not bracket or not rest.startswith(":"):
            raise argparse.ArgumentTypeError(f"expected [HOST:]PORT, e.g. 8765 or [::1]:8765, but got {text[:60]!r}")
        host, port_text = inside, rest[1:]
    elif ":" in text:
        host, _, port_text = text.rpartition(":")
    if not port_text.isascii() or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT with a port in 0..65535 (0: any free one), but got "
                                         f"{text[:60]!r}")  # fmt: skip
    if not host or not re.fullmatch(r"[A-Za-z0-9.:%_-]{1,253}", host):
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT with a host name or address, but got {text[:60]!r}")
    return ControlAddress(host, int(port_text))


def add_control_arguments(parser: argparse.ArgumentParser) -> None:
    """``--control [HOST:]PORT`` and ``--control-token TOKEN``: the live control API of an emulator run."""
    group = parser.add_argument_group("control API", "watch and steer the run over HTTP (docs/live.md)")
    group.add_argument(
        "--control", type=control_address, default=None, metavar="[HOST:]PORT",
        help=f"serve the live page and the control API here (host default {DEFAULT_CONTROL_HOST}; port 0: any free "
        "port, printed on stderr); another host than the loopback needs --control-token",
    )  # fmt: skip
    add_control_token_argument(group)
    group.add_argument(
        "--control-paused", action="store_true",
        help="lock-step: start paused before the first period, until a client resumes or steps the run (so a "
        "script attaches before anything happens)",
    )  # fmt: skip


def add_control_token_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    parser.add_argument(
        "--control-token", default=None, metavar="TOKEN",
        help=f"bearer token every API request must carry (default: ${CONTROL_TOKEN_ENV}; at least "
        f"{MIN_CONTROL_TOKEN_CHARS} characters, e.g. from python -c 'import secrets; print(secrets.token_urlsafe())')",
    )  # fmt: skip


def control_token(args: argparse.Namespace) -> str | None:
    """The token of ``--control-token``, else of the environment variable; None: no token."""
    return getattr(args, "control_token", None) or os.environ.get(CONTROL_TOKEN_ENV) or None


def is_loopback(host: str) -> bool:
    """Whether ``host`` is the loopback (localhost, 127.0.0.0/8, ::1); any other name may resolve anywhere."""
    import ipaddress

    bare = host.strip("[]")
    if bare.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(bare).is_loopback
    except ValueError:
        return False


def check_control_arguments(args: argparse.Namespace) -> None:
    """:func:`add_control_arguments`' flags together: a bind that needs a token, a pause nothing could resume."""
    if args.control is None:
        if args.control_paused:
            raise ConfigError(["--control-paused: expected --control too (only an API client can resume the run)"])
        return
    if args.control_paused and args.clock != "lockstep":
        raise ConfigError([f"--control-paused: only a lock-step run waits (this clock is {args.clock})"])
    check_control_bind(args.control.host, control_token(args))


def check_control_bind(host: str, token: str | None, *, flag: str = "--control") -> None:
    """A non-loopback bind needs a token, and a token must be long and header-safe (one-line ConfigError)."""
    if token is not None:
        if len(token) < MIN_CONTROL_TOKEN_CHARS or not token.isascii() or not token.isprintable() or " " in token:
            raise ConfigError([f"--control-token: expected at least {MIN_CONTROL_TOKEN_CHARS} printable ASCII "
                               "characters without spaces (e.g. python -c 'import secrets; "
                               f"print(secrets.token_urlsafe())'), but got {len(token)} characters"])  # fmt: skip
    elif not is_loopback(host):
        raise ConfigError([f"{flag} {host}: binding beyond the loopback needs a bearer token (--control-token, or "
                           f"${CONTROL_TOKEN_ENV})"])  # fmt: skip


#: The channel each interface takes when -c is not given; any other interface gets python-can's
#: own default, or, where its backend has none (kvaser, slcan, serial, ...), must be given -c.
DEFAULT_CHANNELS = {
    "socketcan": DEFAULT_SOCKETCAN_CHANNEL,
    "virtual": DEFAULT_VIRTUAL_CHANNEL,
    "etcs_local": DEFAULT_VIRTUAL_CHANNEL,
    "udp_multicast": DEFAULT_MULTICAST_GROUP,
}


def channel_of(args: argparse.Namespace) -> str | None:
    """The channel to open: ``-c``, else this interface's default here, else None (python-can's own default)."""
    if args.channel:
        return str(args.channel)
    return DEFAULT_CHANNELS.get(args.interface)


def log_channel(args: argparse.Namespace) -> str:
    """The channel's name in a candump log: the channel, else the interface's name."""
    return channel_of(args) or str(args.interface)


def bus_argv(args: argparse.Namespace) -> list[str]:
    """The bus flags again, every one of them, for a child process that must open the same bus."""
    channel = channel_of(args)
    argv = ["-i", args.interface, *(["-c", channel] if channel is not None else [])]
    if args.bitrate is not None:
        argv += ["-b", str(args.bitrate)]
    if args.fd:
        argv.append("--fd")
    if args.data_bitrate is not None:
        argv += ["--data-bitrate", str(args.data_bitrate)]
    if args.timing is not None:
        argv += ["--timing", *(f"{key}={value}" for key, value in args.timing.items())]
    if args.bus_kwargs:  # --name=value extras among them: the child gets them all through --bus-kwargs
        argv += ["--bus-kwargs", *(f"{key}={value}" for key, value in args.bus_kwargs.items())]
    if args.python_can_config:
        argv.append("--python-can-config")
    return argv


def bus_report(args: argparse.Namespace, **extra: Any) -> dict[str, Any]:
    """For report.json, beside interface, channel and bus_kwargs: fd, data_bitrate and timing, where set.

    ``extra`` as for :func:`open_bus` (a layout with CAN FD messages opens the bus with fd=True).
    """
    report: dict[str, Any] = {}
    if args.fd or extra.get("fd"):
        report["fd"] = True
    if args.data_bitrate is not None:
        report["data_bitrate"] = args.data_bitrate
    if args.timing is not None:
        report["timing"] = dict(args.timing)  # BitTimingFd's keys (nom_*, data_*) tell it from BitTiming's
    return report


#: python-can interfaces whose bus lives inside one process: a node alone on one has no one to talk to.
IN_PROCESS_INTERFACES: tuple[str, ...] = ("virtual", "etcs_local")


def refuse_in_process_bus(args: argparse.Namespace, prog: str) -> None:
    """One node of two in its own process: an in-process bus would leave it alone, waiting or running open loop."""
    if args.interface in IN_PROCESS_INTERFACES:
        raise BusSetupError(
            f"-i {args.interface} is a bus inside one process, and {prog} runs alone in its own: use "
            "-i socketcan -c vcan0 (SocketCAN), -i udp_multicast [-c GROUP] (between processes on any host), "
            "or etcs-hil run (with --control for its live page) for both nodes in one process"
        )


def open_bus(args: argparse.Namespace, **extra: Any) -> Any:
    """Open the bus the flags describe, as python-can's tools do; any failure becomes one BusSetupError line.

    Through ``can.cli.create_bus_from_namespace``, on a namespace of only the flags given (and
    the channel default of this interface): what it passes to can.Bus is what ``python -m
    can.logger`` would. ``fd`` is on when --fd is given or ``extra`` asks for it (a layout's CAN FD).
    """
    import can.cli

    channel = channel_of(args)
    bus_kwargs = dict(args.bus_kwargs)
    fd = bool(args.fd or extra.pop("fd", False) or bus_kwargs.pop("fd", False))
    namespace = argparse.Namespace(interface=args.interface, bus_kwargs=bus_kwargs)
    given = {"channel": channel, "bitrate": args.bitrate, "fd": fd or None, "data_bitrate": args.data_bitrate,
             "timing": args.timing}  # fmt: skip
    for key, value in given.items():
        if value is not None:
            setattr(namespace, key, value)
    import configparser

    from etcs_common.text import shorten

    where = f"on '{shorten(channel)}'" if channel is not None else "on its default channel"
    if args.python_can_config:
        _check_python_can_config_files()
    try:
        return can.cli.create_bus_from_namespace(namespace, ignore_config=not args.python_can_config, **extra)
    except (argparse.ArgumentError, configparser.Error) as exc:  # the ArgumentError's message holds the namespace
        cause = exc.__cause__ if isinstance(exc, argparse.ArgumentError) and exc.__cause__ is not None else exc
        if isinstance(cause, configparser.Error):
            raise BusSetupError(_config_file_problem(cause)) from cause
        if isinstance(cause, TypeError) and channel is None and "channel" in str(cause):  # no default channel
            raise BusSetupError(f"-i {args.interface} needs a channel: give it with -c CHANNEL") from cause
        reason = shorten(" ".join(str(cause).split()), 120) or type(cause).__name__
        raise BusSetupError(f"cannot open {args.interface} bus {where}: {reason}") from cause


def _check_python_can_config_files() -> None:
    """python-can reads each of its configuration files whole, whatever it is: each that exists must be a small file.

    A ``~/.canrc`` that is /dev/zero fills the memory, a FIFO blocks for good (checked as every input file is).
    """
    import can.util

    from etcs_common.config import read_bounded

    for name in can.util.CONFIG_FILES:
        path = Path(name).expanduser()
        if not path.exists():  # python-can skips a missing file (and a dangling link) too
            continue
        try:
            read_bounded(path)
        except ConfigError as exc:
            raise BusSetupError(f"--python-can-config: python-can's configuration {exc}") from None


def _config_file_problem(exc: Exception) -> str:
    """configparser's error on python-can's configuration file, as its file and line: its own words quote the line."""
    import configparser

    from etcs_common.text import shorten_path

    kinds = ((configparser.MissingSectionHeaderError, "no [section] header before it"),
             (configparser.DuplicateSectionError, "a section given twice"),
             (configparser.DuplicateOptionError, "an option given twice in a section"),
             (configparser.ParsingError, "expected KEY = VALUE"),
             (configparser.InterpolationError, "a bad %-interpolation"))  # fmt: skip
    what = next((text for kind, text in kinds if isinstance(exc, kind)), type(exc).__name__)
    source = getattr(exc, "source", None)
    line = getattr(exc, "lineno", None)
    errors = getattr(exc, "errors", None)
    if line is None and errors:
        line = errors[0][0]
    place = f"{shorten_path(source)}" if isinstance(source, str) else "a file"
    at = f" at line {line}" if isinstance(line, int) else ""
    return f"--python-can-config: cannot read python-can's configuration {place}{at}: {what}"


#: Problems shown on the error line (each names its file and key); the rest are counted.
MAX_PROBLEMS_SHOWN = 5
#: The longest error line, ``prog: error: `` included: one a user reads whole, whatever the input.
MAX_ERROR_LINE_CHARS = 300


@dataclass
class _Signals:
    """SIGINT/SIGTERM during one command: before the run they unwind (Interrupted), during it they stop it."""

    stop: threading.Event = field(default_factory=threading.Event)
    signum: int | None = None
    running: bool = False  # set by stop_on_signals(): from then on a signal only sets ``stop``

    def handler(self, signum: int, frame: object) -> None:
        del frame
        if self.signum is None:
            self.signum = signum
        self.stop.set()
        if not self.running:
            raise Interrupted(signum)


#: The signal state of the command running now (run_cli pushes and pops it: tests call main() in-process).
_ACTIVE: list[_Signals] = []


def _current() -> _Signals | None:
    return _ACTIVE[-1] if _ACTIVE else None


def stop_on_signals() -> threading.Event:
    """The run starts: SIGINT/SIGTERM now set this event, so loops end cleanly and flush what they hold."""
    state = _current()
    if state is not None:
        state.running = True
        return state.stop
    stop = threading.Event()  # called outside run_cli (a library user): handlers of its own

    def handler(signum: int, frame: object) -> None:
        del signum, frame
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


def received_signal() -> str | None:
    """The name of the first SIGINT/SIGTERM this command got (``None`` if none)."""
    state = _current()
    if state is None or state.signum is None:
        return None
    return signal.Signals(state.signum).name


def exit_code_of_signal(signum: int) -> int:
    return 128 + signum  # the shell's convention: 130 for SIGINT, 143 for SIGTERM


def prepare_out_dir(path: Path, *, flag: str = "--out", files: Iterable[str] = ()) -> Path:
    """Create an output folder and prove it is writable, before the run rather than as a traceback after it.

    ``files`` are the names the run will write there: each must be absent, a link (replaced,
    never followed) or a regular file this user may write, not a folder, a device or a
    read-only file. Outputs are written new and renamed into place (:mod:`etcs_common.files`).
    """
    from etcs_common.text import shorten_path

    where = f"{flag} {shorten_path(path)}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"{where}: expected a folder, but got an existing file") from None
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "NUL byte in the name"
        raise OutputError(f"{where}: cannot create the folder ({reason})") from exc
    from etcs_common.files import probe_folder, replaceable_problem

    for name in files:
        problem = replaceable_problem(path / name)
        if problem is not None:
            raise OutputError(f"{where}: cannot replace {shorten_path(name)}: {problem}")
    try:
        probe_folder(path)
    except OSError as exc:
        raise OutputError(f"{where}: cannot write in the folder ({exc.strerror})") from exc
    return path


def log_out_dir(log: Path, kind: str) -> Path:
    """The default output folder of a command over ``log``: ``out/<log's folder>-<log name>-<kind>``.

    Every run's log is ``bus.log``: the folder it is in tells two apart, and nothing is ever
    written next to the input (it may be read-only, or someone else's data).
    """
    parent = log.resolve().parent.name
    return Path("out") / "-".join(part for part in (parent, log_stem(log), kind) if part)


def log_stem(log: Path) -> str:
    """A log's name without its suffixes (``bus.log.gz`` -> ``bus``), or ``log``."""
    name = log.name
    for suffix in reversed(log.suffixes):
        name = name.removesuffix(suffix)
    return name or "log"


def prepare_out_file(path: Path, *, flag: str) -> Path:
    """An output file's folder created and writable, and the file not a folder (see :func:`prepare_out_dir`)."""
    prepare_out_dir(path.parent, flag=f"{flag} {path.name}: folder", files=(path.name,))
    return path


def _error_line(exc: EtcsError, prefix: str = "") -> str:
    """One line whatever the error, ``prefix`` and all within MAX_ERROR_LINE_CHARS.

    A ConfigError shows as many of its first MAX_PROBLEMS_SHOWN problems as fit and counts the rest.
    """
    problems = exc.problems if isinstance(exc, ConfigError) and exc.problems else [str(exc)]
    return fit_error_line([" ".join(problem.splitlines()) for problem in problems], MAX_ERROR_LINE_CHARS - len(prefix))


def fit_error_line(problems: Sequence[str], budget: int) -> str:
    """``problems`` joined by '; ', as many whole ones as fit in ``budget`` characters, then "and N more problems"."""
    budget = max(budget, 60)  # a prog name of hundreds of characters still leaves the problem some room

    def more(count: int) -> str:
        return f"; and {count} more problem{'s' * (count > 1)}" if count else ""

    shown = 1
    for count in range(min(len(problems), MAX_PROBLEMS_SHOWN), 1, -1):
        if len("; ".join(problems[:count])) + len(more(len(problems) - count)) <= budget:
            shown = count
            break
    tail = more(len(problems) - shown)
    text = "; ".join(problems[:shown])
    if len(text) + len(tail) > budget:
        text = text[: budget - len(tail) - 1] + "…"
    return text + tail


def _redeliver_interrupts(previous: Callable[[Any], object]) -> Callable[[Any], object]:
    """An unraisable hook that sends a swallowed Interrupted's signal again instead of printing a traceback.

    A signal can land while Python runs a callback whose exceptions it cannot propagate (a
    weakref callback of importlib's module locks, during the heavy imports): the handler's
    Interrupted would only be printed as "Exception ignored in ...", seven lines on stderr.
    Sent again from another thread (not from here: a signal raised inside the hook is handled
    inside it, and swallowed again), it is handled at an ordinary bytecode, where it unwinds.
    """

    def hook(unraisable: Any) -> object:
        if isinstance(unraisable.exc_value, Interrupted):
            pid, signum = os.getpid(), unraisable.exc_value.signum
            resend = threading.Timer(0.02, os.kill, args=(pid, signum))  # after the hook has returned
            resend.daemon = True
            resend.start()
            return None
        return previous(unraisable)

    return hook


#: The distribution's metadata folders, as installers name them (``etcs_hil-0.1.0.dist-info``, ``etcs_hil.egg-info``).
_METADATA_FOLDER = re.compile(r"etcs_hil([-.].*)?\.(dist-info|egg-info)", re.IGNORECASE)


def project_version() -> str:
    """The installed distribution's version (pyproject's), or ``unknown`` when run from a bare checkout.

    The ``Version:`` line of the first metadata folder on ``sys.path``, the one
    :func:`importlib.metadata.version` finds, read without importing importlib.metadata: with
    the email parser it pulls in, that import took 50-100 ms of every command's start.
    """
    for entry in sys.path:
        try:
            folders = sorted(Path(entry or ".").iterdir())
        except OSError:  # a zip file, a folder gone
            continue
        for folder in folders:
            if not _METADATA_FOLDER.fullmatch(folder.name):
                continue
            for file in ("METADATA", "PKG-INFO"):
                version = _version_line(folder / file)
                if version is not None:
                    return version
    return "unknown"


def _version_line(path: Path) -> str | None:
    """The ``Version:`` header of a core metadata file (headers end at the first blank line), or None."""
    try:
        with path.open(encoding="utf-8", errors="replace") as file:
            for line in file:
                if not line.strip():
                    return None
                key, sep, value = line.partition(":")
                if sep and key.strip().lower() == "version":
                    return value.strip() or None
    except OSError:
        return None
    return None


def run_cli(
    body: Callable[[argparse.Namespace], int],
    make_parser: Callable[[], argparse.ArgumentParser],
    argv: Sequence[str] | None,
    *,
    prog: str,
) -> int:
    """Handle signals, parse, run, and turn every expected failure into one line and exit code 2.

    The signal handlers go in first, before the parser (and the heavy imports it and the
    body do): a signal before the run unwinds at once with 130/143 and one line; a signal
    during the run (after :func:`stop_on_signals`) stops it, the body writes what it has,
    and the exit code is 130/143 all the same.

    ``argv`` None is the process's own command line (a console script), whose end is the
    process's end: the objects still alive then are frozen (``gc.freeze``), so that the
    interpreter's last full collection at exit does not walk them all. numba's and pyarrow's
    registries are some hundred thousand objects: that walk took 0.06-0.1 s of every compiled
    command's exit. Nothing is left unwritten by it: every file is closed and placed by then,
    and no finalizer of ours waits for that collection. A caller that passes ``argv`` (the
    tests) keeps its collector as it was.
    """
    state = _Signals()
    _ACTIVE.append(state)
    saved: dict[signal.Signals, Any] = {}
    saved_hook = sys.unraisablehook
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            saved[sig] = signal.signal(sig, state.handler)
        sys.unraisablehook = _redeliver_interrupts(saved_hook)
    try:
        parser = make_parser()
        parser.add_argument("--version", action="version", version=f"%(prog)s {project_version()}")
        code = _parse_and_run(body, parser, argv)
        if argv is None:
            gc.freeze()
        if code == 0 and state.signum is not None:
            return exit_code_of_signal(state.signum)
        return code
    except Interrupted as exc:
        print(f"{prog}: stopped by {signal.Signals(exc.signum).name} before the run started", file=sys.stderr)
        return exit_code_of_signal(exc.signum)
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)
        sys.unraisablehook = saved_hook
        _ACTIVE.remove(state)


def _add_debug(parser: argparse.ArgumentParser, *, top: bool = True) -> None:
    """``--debug`` before or after the subcommand (``etcs-hil --debug run …`` and ``etcs-hil run … --debug``).

    A subcommand's flag defaults to SUPPRESS, so that it does not reset what the top level parsed.
    """
    parser.add_argument(
        "--debug", action="store_true", default=False if top else argparse.SUPPRESS,
        help="show the full traceback on errors",
    )  # fmt: skip
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                _add_debug(sub, top=False)


#: An unknown argument python-can's tools take as a bus keyword argument (can.cli._parse_additional_config's).
_EXTRA_BUS_KWARG = re.compile(r"--(?P<name>[a-zA-Z][a-zA-Z0-9\-]*)=(?P<value>\S*)")
#: How alike an unknown --name must be to one of the command's own options to be taken for its misspelling.
_MISSPELT_CUTOFF = 0.75


def _take_bus_kwargs(parser: argparse.ArgumentParser, args: argparse.Namespace, unknown: list[str]) -> None:
    """Unknown ``--name=value`` arguments as bus keyword arguments, as ``python -m can.logger`` took them before 4.6.

    Only for a command that opens a bus; anything else is refused as argparse refuses it. A name
    close to one of the command's own options (``--duraton=5``) is refused too, with the option
    it resembles: a misspelt flag must not quietly become a keyword argument the bus ignores.
    Names the interface's bus class takes by name (``--port`` beside ``--report``) are not misspelt.
    """
    refused = [token for token in unknown if "bus_kwargs" not in args or not _EXTRA_BUS_KWARG.fullmatch(token)]
    chain = _parser_chain(parser, args)
    command = chain[-1]  # its usage and name on the error line: "etcs-hil run: error: ..."
    if refused:
        command.error(f"unrecognized arguments: {' '.join(token[:60] for token in refused)[:200]}")
    own = [option for each in chain for action in each._actions for option in action.option_strings
           if option.startswith("--")]  # fmt: skip
    extra: dict[str, Any] = {}
    for token in unknown:
        match = _EXTRA_BUS_KWARG.fullmatch(token)
        assert match is not None
        name = match["name"].replace("-", "_")
        import difflib

        close = difflib.get_close_matches(f"--{match['name']}", own, n=1, cutoff=_MISSPELT_CUTOFF)
        if close and name not in _bus_parameters(args.interface):
            command.error(
                f"unrecognized argument {token[:60]}: did you mean {close[0]}? (for a bus keyword argument, give "
                f"--bus-kwargs {name}={match['value'][:40]})"
            )
        extra[name] = _bus_value(match["value"])
    args.bus_kwargs = {**args.bus_kwargs, **extra}


def _parser_chain(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[argparse.ArgumentParser]:
    """``parser``, then each subcommand's parser ``args`` chose, down to the command that runs."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = action.choices.get(getattr(args, action.dest, None) or "")
            if chosen is not None:
                return [parser, *_parser_chain(chosen, args)]
    return [parser]


def _bus_parameters(interface: str) -> set[str]:
    """The keyword arguments the interface's bus class names in its signature (none when it cannot be loaded)."""
    import importlib
    import inspect

    import can
    import can.interfaces

    try:
        module, name = can.interfaces.BACKENDS[interface]
        cls = getattr(importlib.import_module(module), name)
        names = set(inspect.signature(cls.__init__).parameters) | set(inspect.signature(can.BusABC.__init__).parameters)
    except Exception:  # a backend that does not even import: no name is known to be its
        return set()
    return names - {"self", "args", "kwargs"}


def _cap_usage_errors(parser: argparse.ArgumentParser) -> None:
    """argparse's own error lines within MAX_ERROR_LINE_CHARS too: it quotes a bad choice or number whole."""
    print_error = parser.error
    prefix = f"{parser.prog}: error: "

    def error(message: str) -> NoReturn:
        print_error(fit_error_line([" ".join(message.splitlines())], MAX_ERROR_LINE_CHARS - len(prefix)))
        raise AssertionError("unreachable: argparse's error() exits")

    parser.error = error  # type: ignore[method-assign]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                _cap_usage_errors(sub)


def _parse_and_run(
    body: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser, argv: Sequence[str] | None
) -> int:
    _add_debug(parser)
    _cap_usage_errors(parser)
    try:
        args, unknown = parser.parse_known_args(argv)
        if not args.debug:
            # python-can's warnings about interfaces and libraries not in use ("uptime library not
            # available", "Kvaser canlib is unavailable", "... was not properly shut down") are not
            # the user's business unless they are debugging; errors still show.
            import logging

            logging.getLogger("can").setLevel(logging.ERROR)
        if unknown:
            _take_bus_kwargs(parser, args, unknown)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code) if isinstance(exc.code, int) else 2
    try:
        return body(args)
    except EtcsError as exc:
        if args.debug:
            import traceback

            traceback.print_exc()
        prefix = f"{parser.prog}: error: "
        print(f"{prefix}{_error_line(exc, prefix)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        sys.stderr.close()
        return 0


def private_multicast_group() -> tuple[str, int]:
    """A multicast group and UDP port for one run's two processes, so concurrent runs never meet.

    Both are needed: on Linux a socket bound to a port receives the datagrams of every group
    joined on that port (IP_MULTICAST_ALL), so two groups on python-can's one default port
    cross-talk (measured: a frame sent to 239.74.1.1 arrived at a bus on 239.74.1.2).
    """
    import secrets

    group = f"239.74.{secrets.randbelow(254) + 1}.{secrets.randbelow(254) + 1}"
    return group, 43200 + secrets.randbelow(20000)
