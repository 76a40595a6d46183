#!/usr/bin/env python3
"""Round-trip latency between two python-can endpoints: ping, echo, repeat.

Why: the real-time rate a bench can hold is bounded by how long a frame takes from one
node to another and back, which is the emulator's status and the controller's command.
This measures exactly that hop with python-can (what both nodes use), so the figure
for vcan0 in the VM and for the host's buses can be compared directly:

* ``--interface socketcan --channel vcan0`` (default): two processes, through the kernel;
* ``--interface virtual``: python-can's in-process bus, echo in a thread;
* ``--interface udp_multicast``: python-can's bus between processes on a host without CAN.

The echo side runs in a forked process (or a thread for ``virtual``) and says READY
through a pipe once its bus is open, so the first ping cannot be lost. Prints one JSON
line: count, p50/p99/max in microseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import can
import numpy as np

PING_ID, PONG_ID, STOP_ID = 0x7E0, 0x7E1, 0x7E2
READY_TIMEOUT_S = 120.0


def _bus(interface: str, channel: str) -> can.BusABC:
    return can.Bus(interface=interface, channel=channel, ignore_config=True)


def _echo(bus: can.BusABC) -> None:
    """Answer every ping with a pong carrying the same data, until STOP or 30 s of silence."""
    while (msg := bus.recv(timeout=30.0)) is not None and msg.arbitration_id != STOP_ID:
        if msg.arbitration_id == PING_ID:
            bus.send(can.Message(arbitration_id=PONG_ID, data=msg.data, is_extended_id=False))


def _ping(bus: can.BusABC, count: int, warmup: int) -> list[float]:
    rtts = []
    for i in range(warmup + count):
        payload = i.to_bytes(4, "little")
        start = time.perf_counter_ns()
        bus.send(can.Message(arbitration_id=PING_ID, data=payload, is_extended_id=False))
        while True:
            msg = bus.recv(timeout=5.0)
            if msg is None:
                raise TimeoutError(f"no answer to ping {i} within 5 s")
            if msg.arbitration_id == PONG_ID and bytes(msg.data) == payload:
                break
        if i >= warmup:
            rtts.append((time.perf_counter_ns() - start) / 1e3)
    bus.send(can.Message(arbitration_id=STOP_ID, data=b"", is_extended_id=False))
    return rtts


def _in_thread(interface: str, channel: str) -> Callable[[], None]:
    bus = _bus(interface, channel)
    thread = threading.Thread(target=_echo, args=(bus,), daemon=True)
    thread.start()

    def join() -> None:
        thread.join(timeout=10.0)
        bus.shutdown()

    return join


def _in_process(interface: str, channel: str) -> Callable[[], None]:
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the echo process
        code = 1
        try:
            os.close(read_end)
            bus = _bus(interface, channel)
            os.write(write_end, b"R")
            os.close(write_end)
            _echo(bus)
            bus.shutdown()
            code = 0
        finally:
            os._exit(code)
    os.close(write_end)
    try:
        ready = os.read(read_end, 1)
    finally:
        os.close(read_end)
    if ready != b"R":
        os.waitpid(pid, 0)
        raise RuntimeError("the echo process failed to open its bus")

    def join() -> None:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            done, _ = os.waitpid(pid, os.WNOHANG)
            if done == pid:
                return
            time.sleep(0.01)
        os.kill(pid, 9)
        os.waitpid(pid, 0)

    return join


def measure(
    interface: str = "socketcan", channel: str = "vcan0", *, count: int = 1000, warmup: int = 20,
    threads: bool | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Round trips between two endpoints; ``threads`` defaults to True only for ``virtual``."""
    use_threads = interface == "virtual" if threads is None else threads
    join = (_in_thread if use_threads else _in_process)(interface, channel)
    bus = _bus(interface, channel)
    try:
        rtts = np.asarray(_ping(bus, count, warmup))
    finally:
        bus.shutdown()
        join()
    return {
        "interface": interface,
        "channel": channel,
        "endpoints": "threads" if use_threads else "processes",
        "count": int(rtts.size),
        "p50_us": round(float(np.percentile(rtts, 50)), 1),
        "p99_us": round(float(np.percentile(rtts, 99)), 1),
        "max_us": round(float(rtts.max()), 1),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-i", "--interface", default="socketcan")
    parser.add_argument("-c", "--channel", default=None, help="default: vcan0, or etcs-latency for virtual")
    parser.add_argument("-n", "--count", type=int, default=1000)
    parser.add_argument("--threads", action="store_true", help="echo in a thread instead of a process")
    args = parser.parse_args(argv)
    channel = args.channel or ("etcs-latency" if args.interface == "virtual" else "vcan0")
    if args.interface == "udp_multicast" and args.channel is None:
        channel = "239.74.163.2"
    result = measure(args.interface, channel, count=args.count, threads=args.threads or None)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
