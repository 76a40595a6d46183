"""``etcs-hil monitor``: the live view of any bus in a browser, judged as ``report`` judges a log.

A passive third node on the bus python-can's flags open (a rig of ours, a real ECU behind
an adapter, another tool's restbus): every frame goes to a log (``--log``, default
``bus.log`` in ``--out``; python-can's writer by suffix, the file written fresh) and to a
:class:`hil.live.monitor.LiveMonitor`, which decodes the contract (or ``--mapping``'s layout)
and judges the run so far with ``report``'s code. The page (``hil/live/static``) is served on
``--host``/``--port`` (127.0.0.1:8050; port 0: any free one; the address is printed on
stderr) by :mod:`hil.live.server`; ``--control URL`` adds the control buttons, forwarded to
that emulator's control API (``--control-token``: its bearer token; also the page's own,
needed when ``--host`` is beyond the loopback).

The end: ``--duration`` seconds, SIGINT or SIGTERM. Every frame received is then decoded
and judged once more, and ``report.json``, ``trace.csv`` and ``plot.png`` written to ``--out``
(the final checks: ``report`` on the recorded log gives the same). Exit code: 0 when every
gating check held, 1 when not (after ``--duration``), 130/143 after a signal, 2 for bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.cli import (
    add_bus_arguments,
    add_control_token_argument,
    add_late_share_argument,
    add_log_argument,
    add_mapping_argument,
    add_verdict_arguments,
    bus_report,
    channel_of,
    integer,
    log_channel,
    number,
    open_bus,
    prepare_out_dir,
    received_signal,
    refuse_in_process_bus,
    stop_on_signals,
)

if TYPE_CHECKING:
    import can

PROG = "etcs-hil monitor"
DEFAULT_PORT = 8050
DEFAULT_HOST = "127.0.0.1"
#: The checks --fail-on may name: report's (a watched bus has no real-time clock of ours to judge).
MONITOR_CHECKS = ("command_timeouts", "rejected_frames", "cycle_times", "coverage")
OUTPUT_FILES = ("trace.csv", "report.json", "plot.png")
#: Longest single wait for a frame: a signal and the duration's end are noticed this soon.
POLL_S = 0.05


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    help_text = "watch any bus live in a browser: the contract decoded and judged as report judges a log"
    p: argparse.ArgumentParser = subparsers.add_parser("monitor", help=help_text, description=help_text)
    p.add_argument("--dbc", type=Path, default=None, help="another copy of the contract (default: the packaged one)")
    add_mapping_argument(p)
    p.add_argument(
        "--scenario", type=Path, default=None,
        help="the scenario the bus runs: its windows, settling band, period and expectations (default: one window)",
    )  # fmt: skip
    p.add_argument("--host", default=DEFAULT_HOST, help=f"address the page is served on (default {DEFAULT_HOST})")
    p.add_argument(
        "--port", type=integer(ge=0, le=65535), default=DEFAULT_PORT,
        help=f"port of the page (default {DEFAULT_PORT}; 0: any free port); the address is printed on stderr",
    )  # fmt: skip
    p.add_argument(
        "--duration", type=number(gt=0.0), default=None, metavar="S",
        help="stop after S seconds and exit by the verdict (default: until Ctrl-C or SIGTERM)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="output folder (default: out/monitor)")
    add_log_argument(p)
    p.add_argument(
        "--control", default=None, metavar="URL",
        help="a running emulator's control API (etcs-emulator --control): the page gets its buttons, "
        "e.g. http://127.0.0.1:8765",
    )  # fmt: skip
    add_control_token_argument(p)
    p.add_argument("--refresh", type=number(gt=0.0, le=10.0), default=0.1, metavar="S",
                   help="how often the frames received are decoded (default 0.1 s)")  # fmt: skip
    p.add_argument("--open", action="store_true", help="open the page in the default web browser")
    p.add_argument("--no-plot", action="store_true", help="do not write plot.png")
    add_verdict_arguments(p, MONITOR_CHECKS, clock=False)
    add_late_share_argument(p)
    add_bus_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from dbc.contract import load_contract
    from dbc.layout import bus_options, load_layout
    from emulator.runner import open_log_writer
    from emulator.scenario import load_scenario
    from etcs_common.cli import check_control_bind, control_token, is_loopback, log_stem
    from etcs_common.errors import ConfigError
    from etcs_common.text import shorten_path
    from hil.live.monitor import LiveMonitor
    from hil.live.server import serve
    from hil.results.outputs import log_path_of, provenance, write_outputs

    contract = load_contract(args.dbc)
    layout = load_layout(args.mapping, "monitor")
    refuse_in_process_bus(args, "etcs-hil monitor")
    if "coverage" in args.fail_on and args.scenario is None:
        raise ConfigError(["--fail-on coverage: expected --scenario FILE too (the bus is judged against its duration)"])
    scenario = load_scenario(args.scenario) if args.scenario is not None else None
    token = control_token(args)
    check_control_bind(args.host, token, flag="--host")
    out_dir = prepare_out_dir(args.out or Path("out") / "monitor", files=OUTPUT_FILES)
    log_path = log_path_of(args, out_dir)
    assert log_path is not None  # an output folder always gives one
    name = log_stem(log_path)
    monitor = LiveMonitor(contract, layout=layout, scenario=scenario, late_share=args.max_late_share,
                          refresh_s=args.refresh, fail_on=args.fail_on, name=name)  # fmt: skip
    extra = bus_options(layout)
    info = {
        "mode": "monitor", "clock": None, "scenario": scenario.name if scenario is not None else None,
        "period_s": scenario.control_period_s if scenario is not None else contract.cycle_time_s("ETC_Status"),
        "interface": args.interface, "channel": channel_of(args),
        "layout": str(layout.path) if layout is not None else None,
    }  # fmt: skip
    stop = stop_on_signals()
    bus = open_bus(args, **extra)
    writer = None
    server = None
    started = time.monotonic()
    try:
        writer = open_log_writer(log_path, log_channel(args))
        server = serve(monitor, None, host=args.host, port=args.port, flag="--host/--port",
                       token=None if is_loopback(args.host) else token,
                       proxy_control=args.control, proxy_token=token, info=info)  # fmt: skip
        print(f"{PROG}: the live page on {server.url}/", file=sys.stderr, flush=True)
        if args.open:
            import webbrowser

            webbrowser.open(f"{server.url}/")
        monitor.start()
        on_frame = _recorded(writer.on_message_received, monitor.on_message_received, channel=log_channel(args),
                             microseconds=_candump(log_path))  # fmt: skip
        frames = _watch(bus, on_frame, stop, duration_s=args.duration)
    finally:
        bus.shutdown()
        if writer is not None:
            writer.stop()  # flushed and closed whatever ended the watch
        monitor.stop()  # every frame received decoded and judged once more
        if server is not None:
            server.close()
    judged = monitor.final_judgement()
    report: dict[str, Any] = {**judged.report, "mode": "monitor"}
    report["monitor"] = {
        "interface": args.interface, "channel": channel_of(args), **bus_report(args, **extra),
        "seconds": round(time.monotonic() - started, 3), "ended_by": _ended_by(args.duration),
        "url": server.url if server is not None else None, "control": args.control,
    }  # fmt: skip
    report["provenance"] = provenance(log_path)
    plot = not args.no_plot and report["rows"] > 0  # nothing to draw before the first status
    files = write_outputs(out_dir, judged.trace, report, plot_png=plot, bus_log=log_path)
    verdict = report["verdict"]
    print(f"{PROG}: {frames} frames, {report['rows']} statuses, verdict {verdict} ({_ended_by(args.duration)}); "
          f"wrote {', '.join(shorten_path(Path(f)) for f in files.values())}", file=sys.stderr)  # fmt: skip
    if received_signal() is not None:
        return 0  # run_cli makes it 130/143
    return 0 if judged.verdict.passed else 1


def _recorded(write: Any, watch: Any, *, channel: str, microseconds: bool) -> Any:
    """Each frame to the log's writer, then to the monitor as the log keeps it.

    The monitor judges the frames the log holds: on the channel the log names (-c, as
    ``record`` writes it) and, in a candump log, stamped to the microsecond the log keeps. So
    ``report`` on the log gives the monitor's final report, figure for figure.
    """

    def each(msg: can.Message) -> None:
        if microseconds:
            msg.timestamp = round(msg.timestamp, 6)  # what "%f" writes and the log reader reads back
        msg.channel = None  # the writer names it its own way (-c), stable across runs
        write(msg)
        msg.channel = channel
        watch(msg)

    return each


def _candump(path: Path) -> bool:
    suffixes = [s.lower() for s in path.suffixes]
    return bool(suffixes) and (suffixes[-1] == ".log" or suffixes[-2:] == [".log", ".gz"])


def _watch(bus: can.BusABC, on_frame: Any, stop: Any, *, duration_s: float | None) -> int:
    """Hand every frame to ``on_frame`` until ``stop`` or ``duration_s``; the frames handed on."""
    deadline = time.monotonic() + duration_s if duration_s is not None else None
    frames = 0
    while not stop.is_set():
        msg = bus.recv(timeout=POLL_S)
        if msg is not None:
            on_frame(msg)
            frames += 1
        if deadline is not None and time.monotonic() >= deadline:
            break
    return frames


def _ended_by(duration_s: float | None) -> str:
    signal_name = received_signal()
    if signal_name is not None:
        return f"stopped by {signal_name}"
    return f"after {duration_s:g} s" if duration_s is not None else "stopped"
