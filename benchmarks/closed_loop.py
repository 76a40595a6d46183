"""Timing benchmark: real-time clock vs. python-can's send_periodic, lock-step and simulation speed.

A script, not a test: the machines are shared and noisy, so figures are compared within
one run. Prints one JSON object per line:

  {"name": "realtime_1khz", "p50_us": ..., "p99_us": ..., "max_us": ..., "overruns": ...}
  {"name": "send_periodic_1ms", ...same keys...}
  {"name": "lockstep_speed", "case": "case1", "realtime_factor": ...}
  {"name": "simulate_speed", "case": "case1", "realtime_factor": ...}

Period error: for our clock, how late each wake-up came after its absolute deadline (what
the clock itself reports); for send_periodic, which sends the moment it wakes, |interval
between consecutive frames - 1 ms| from the timestamps python-can's virtual bus stamps on
each frame. Our ETC_Status frame intervals are reported beside (they add the period's work).
The real-time run is ``etcs-hil run --clock realtime`` (emulator and ECU in this process).

    python benchmarks/closed_loop.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller.params import load_controller_params  # noqa: E402
from dbc.contract import STATUS, load_contract  # noqa: E402
from emulator.clocks import RealTimeOptions, raise_priority  # noqa: E402
from emulator.scenario import load_scenario  # noqa: E402
from hil.run import run_virtual  # noqa: E402
from hil.simulate import simulate  # noqa: E402

CASES = ("case1", "case2", "case3")
PERIOD_S = 0.001


def interval_errors_us(timestamps: list[float]) -> np.ndarray:
    stamps = np.asarray(timestamps, dtype=float)
    return np.abs(np.diff(stamps) - PERIOD_S) * 1e6


def summary(name: str, errors_us: np.ndarray, overruns: int, **extra: object) -> dict[str, object]:
    return {
        "name": name,
        "p50_us": round(float(np.percentile(errors_us, 50)), 1),
        "p99_us": round(float(np.percentile(errors_us, 99)), 1),
        "max_us": round(float(errors_us.max()), 1),
        "overruns": overruns,
        "frames": int(len(errors_us) + 1),
        **extra,
    }


def drain_stamps(tap: can.BusABC, arbitration_id: int) -> list[float]:
    """Send times of one frame ID, read after the run from a bus nobody served meanwhile.

    A listener thread would take the GIL three times a period and disturb what it measures.
    """
    stamps = []
    while (msg := tap.recv(0.0)) is not None:
        if msg.arbitration_id == arbitration_id:
            stamps.append(msg.timestamp)
    return stamps


def bench_realtime(seconds: float, options: RealTimeOptions) -> dict[str, object]:
    """``etcs-hil run --clock realtime`` on the virtual bus: emulator and ECU in this process."""
    contract = load_contract()
    path = ROOT / "scenarios" / "case3.yaml"
    scenario = replace(load_scenario(path), duration_s=seconds)
    params = load_controller_params(path)
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    tap = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        run = run_virtual(scenario, params, contract, "realtime", channel=channel, realtime=options)
        stamps = drain_stamps(tap, contract.message(STATUS).frame_id)
    finally:
        tap.shutdown()
    clock = run.emulator.clock.summary()
    intervals = interval_errors_us(stamps)
    return {
        "name": "realtime_1khz",
        # The clock's own period error: how late each wake-up came after its deadline.
        "p50_us": clock["period_error_p50_us"],
        "p99_us": clock["period_error_p99_us"],
        "max_us": clock["period_error_max_us"],
        "overruns": clock["overruns"],
        # What a bus observer sees: ETC_Status intervals, which add the period's work
        # (integration, encoding the frames sent before the status) to the clock's error.
        "frame_interval_error_p50_us": round(float(np.percentile(intervals, 50)), 1),
        "frame_interval_error_p99_us": round(float(np.percentile(intervals, 99)), 1),
        "frame_interval_error_max_us": round(float(intervals.max()), 1),
        "frames": len(stamps),
        "commands": run.controller["commands"],
        "rt_priority": clock["rt_priority"],
        "busy_wait": clock["busy_wait"],
    }


def bench_send_periodic(seconds: float, rt_priority: int) -> dict[str, object]:
    """python-can's own periodic sender; its thread inherits this thread's scheduling policy."""
    granted, restore = raise_priority(rt_priority)
    try:
        return _send_periodic(seconds) | {"rt_priority": granted}
    finally:
        restore()


def _send_periodic(seconds: float) -> dict[str, object]:
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    sender = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    tap = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        task = sender.send_periodic(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False), PERIOD_S)
        time.sleep(seconds)
        task.stop()
        stamps = drain_stamps(tap, 0x110)
    finally:
        sender.shutdown()
        tap.shutdown()
    errors = interval_errors_us(stamps)
    # send_periodic keeps no count of its own; an interval longer than two periods is an overrun.
    overruns = int(np.sum(errors > PERIOD_S * 1e6))
    return summary("send_periodic_1ms", errors, overruns)


def bench_speeds() -> list[dict[str, object]]:
    contract = load_contract()
    out = []
    for name in CASES:
        path = ROOT / "scenarios" / f"{name}.yaml"
        scenario, params = load_scenario(path), load_controller_params(path)
        run = run_virtual(scenario, params, contract, "lockstep")
        out.append({"name": "lockstep_speed", "case": name,
                    "realtime_factor": round(run.emulator.clock.summary()["realtime_factor"], 2)})  # fmt: skip
        start = time.perf_counter()
        simulate(scenario, params)
        wall = time.perf_counter() - start
        out.append({"name": "simulate_speed", "case": name, "realtime_factor": round(scenario.duration_s / wall, 2),
                    "law_evaluations_per_s": round(scenario.ticks * scenario.substeps / wall)})  # fmt: skip
    return out


def bench_costs() -> dict[str, object]:
    """Where a lock-step period goes: each piece timed alone (best of 5), in microseconds."""
    from controller import laws
    from emulator.node import EmulatorNode
    from etcs_common.signals import Measurement

    contract = load_contract()
    path = ROOT / "scenarios" / "case3.yaml"
    scenario, params = load_scenario(path), load_controller_params(path)
    status = contract.encoder(STATUS)
    values = {"ThrottleAngle": 0.3, "AngularRate": 0.1, "AppliedVoltage": 1.0}
    frames = [status.encode(values) for _ in range(20000)]
    receiver = contract.receiver([STATUS])
    node = EmulatorNode(scenario, contract, lambda msg: None)
    ref = scenario.reference(0.1)
    state = laws.initial_state(params)
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    a = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    b = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    frame_iter = iter(frames)

    def best(fn, n: int = 2000) -> float:
        times = []
        for _ in range(5):
            start = time.perf_counter()
            for _ in range(n):
                fn()
            times.append((time.perf_counter() - start) / n * 1e6)
        return round(min(times), 2)

    try:
        costs = {
            "encode_frame": best(lambda: status.encode(values)),
            "check_and_decode_frame": best(lambda: receiver.receive(next(frame_iter)), 1500),
            "virtual_send_and_recv": best(lambda: (a.send(frames[0]), b.recv(0.0))),
            "plant_period_10_substeps": best(node.advance, 500),
            "control_law": best(lambda: laws.step(Measurement(0.3, 0.1), ref, params, state, 1e-3)),
        }
    finally:
        a.shutdown()
        b.shutdown()
    per_frame = costs["encode_frame"] + costs["check_and_decode_frame"] + costs["virtual_send_and_recv"]
    return {"name": "lockstep_cost_us", **costs, "frames_per_period": 5.1,
            "codec_and_bus_per_period": round(5.1 * per_frame, 1)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each timing run (default 10)")
    parser.add_argument(
        "--rt-priority", type=int, default=20,
        help="also time both contenders at this SCHED_FIFO priority (0 = only at normal priority; default 20)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    priorities = [0] if args.rt_priority <= 0 else [0, args.rt_priority]
    for priority in priorities:
        for record in (
            bench_realtime(args.seconds, RealTimeOptions(rt_priority=priority)),
            bench_send_periodic(args.seconds, priority),
        ):
            print(json.dumps(record), flush=True)
    print(json.dumps(bench_realtime(args.seconds, RealTimeOptions(busy_wait=True))), flush=True)
    for record in (*bench_speeds(), bench_costs()):
        print(json.dumps(record), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
