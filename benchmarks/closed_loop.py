"""Timing benchmark: real-time clock vs. python-can's send_periodic, lock-step and simulation speed.

A script, not a test: the machines are shared and noisy, so figures are compared within
one run. Prints one JSON object per line:

  {"name": "realtime_1khz", "p50_us": ..., "p99_us": ..., "max_us": ..., "overruns": ...}
  {"name": "send_periodic_1ms", ...same keys...}
  {"name": "lockstep_speed", "case": "case1", "bus": "virtual", "realtime_factor": ...}  (and "bus": "etcs_local")
  {"name": "lockstep_50s", "case": "case2", "bus": "etcs_local", "realtime_factor": ...}  (the loop; and virtual)
  {"name": "run_process", "case": "case2", "bus": "etcs_local", "realtime_factor": ...}  (the whole etcs-hil run)
  {"name": "simulate_speed", "case": "case1", "realtime_factor": ...}
  {"name": "lockstep_cost_us", "bus": "virtual", ...per frame and per period...}  (and "bus": "etcs_local")
  {"name": "lockstep_shares", "case": "case2", "pieces_share": ..., "rest_cut_for_goal": ...}  (in one run)
  {"name": "emulator_work_us", "case": "case1", "publish": ..., "advance": ..., "total": ...}

The real-time lines run once more beside a second process that keeps a core busy
("load": "one core busy").

Period error: for our clock, how late each wake-up came after its absolute deadline (what
the clock itself reports); for send_periodic, which sends the moment it wakes, |interval
between consecutive frames - 1 ms| from the timestamps python-can's virtual bus stamps on
each frame. Our ETC_Status frame intervals are reported beside (they add the period's work).
The real-time run is ``etcs-hil run --clock realtime`` (emulator and ECU in this process, on
``run``'s default bus, ``etcs_local``).

``lockstep_50s`` and ``run_process`` time 50 s of case 2 in lock-step (long enough for the
compiled plant kernel): the loop alone (the clock's wall time), and ``etcs-hil run ... --no-plot``
as a whole process (start-up, the loop, the bus log and the outputs), on each bus in one run.

    python benchmarks/closed_loop.py --seconds 10
    python benchmarks/closed_loop.py --skip-realtime      # only lock-step, simulate and the costs
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import cast

import can
import numpy as np
from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller import laws  # noqa: E402
from controller.params import ControllerParams, load_controller_params  # noqa: E402
from dbc.contract import STATUS, Contract, FrameEncoder, FrameReceiver, load_contract  # noqa: E402
from dbc.names import COUNTER_SIGNAL, CRC_SIGNAL  # noqa: E402
from emulator.clocks import RealTimeOptions, raise_priority  # noqa: E402
from emulator.node import EmulatorNode  # noqa: E402
from emulator.scenario import Scenario, load_scenario  # noqa: E402
from hil.offline.simulate import simulate  # noqa: E402
from hil.rig.closed_loop import RunResult, run_virtual  # noqa: E402
from hil.rig.localbus import INTERFACE as LOCAL_INTERFACE  # noqa: E402
from hil.rig.localbus import LocalBus  # noqa: E402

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


@contextlib.contextmanager
def busy_core() -> Iterator[None]:
    """A second process that keeps one core busy (a spinning interpreter) while the block runs."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # let it get going
        yield
    finally:
        hog.kill()
        hog.wait()


def bench_realtime(seconds: float, options: RealTimeOptions, *, loaded: bool = False) -> dict[str, object]:
    """``etcs-hil run --clock realtime`` on its default bus (etcs_local): emulator and ECU in this process.

    ``loaded``: beside a second process that keeps one of the cores busy.
    """
    with busy_core() if loaded else contextlib.nullcontext():
        record = _realtime(seconds, options)
    return record | {"load": "one core busy" if loaded else "none"}


def _realtime(seconds: float, options: RealTimeOptions) -> dict[str, object]:
    contract = load_contract()
    path = ROOT / "scenarios" / "case3.yaml"
    scenario = replace(load_scenario(path), duration_s=seconds)
    params = load_controller_params(path)
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    tap = can.Bus(interface=LOCAL_INTERFACE, channel=channel, ignore_config=True)  # run_virtual's default bus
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
        "periods": clock["periods"],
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


#: The in-process buses lock-step is timed on: python-can's, and the project's (hil/rig/localbus.py).
BUSES = ("virtual", LOCAL_INTERFACE)


def lockstep_run(scenario: Scenario, params: ControllerParams, contract: Contract, bus: str) -> RunResult:
    return run_virtual(scenario, params, contract, "lockstep", interface=bus)


def frames_per_period(run: RunResult) -> float:
    """Frames on the bus per period: the emulator's, and the controller's as the emulator received them."""
    received = run.emulator.receive
    from_ecu = sum(received["accepted"].values()) + sum(received["rejected"].values()) + received["unknown_id"]
    return (run.emulator.frames_sent + from_ecu) / run.emulator.clock.periods


def bench_speeds(repeats: int) -> list[dict[str, object]]:
    """Lock-step on each bus (the buses alternate, best of ``repeats``) and ``simulate``, per case."""
    contract = load_contract()
    out: list[dict[str, object]] = []
    for name in CASES:
        path = ROOT / "scenarios" / f"{name}.yaml"
        scenario, params = load_scenario(path), load_controller_params(path)
        best: dict[str, RunResult] = {}
        for _ in range(repeats):
            for bus in BUSES:
                run = lockstep_run(scenario, params, contract, bus)
                if bus not in best or run.emulator.clock.wall_s < best[bus].emulator.clock.wall_s:
                    best[bus] = run
        for bus in BUSES:
            clock = best[bus].emulator.clock
            out.append({"name": "lockstep_speed", "case": name, "bus": bus,
                        "realtime_factor": round(clock.summary()["realtime_factor"], 2)})  # fmt: skip
        simulate(replace(scenario, duration_s=0.01), params)  # the kernels' compile or cache load, not timed
        for engine in ("compiled", "reference"):
            start = time.perf_counter()
            result = simulate(scenario, params, reference=engine == "reference")
            wall = time.perf_counter() - start
            out.append({"name": "simulate_speed", "case": name, "engine": result.engine,
                        "realtime_factor": round(scenario.duration_s / wall, 2),
                        "law_evaluations_per_s": round(scenario.ticks * scenario.substeps / wall)})  # fmt: skip
    return out


#: The long lock-step run: 50 s of case 2, as in ``etcs-hil run scenarios/case2.yaml --duration 50``.
LONG_CASE, LONG_S = "case2", 50.0
LONG_PATH = ROOT / "scenarios" / f"{LONG_CASE}.yaml"


def long_case() -> tuple[Scenario, ControllerParams]:
    return load_scenario(LONG_PATH, duration_s=LONG_S), load_controller_params(LONG_PATH)


def bench_long(repeats: int) -> tuple[list[dict[str, object]], dict[str, dict[str, float]]]:
    """50 s of case 2 in lock-step on each bus: the loop in this process, then ``etcs-hil run`` as a process.

    The buses alternate; the best of ``repeats`` is kept for each. Also returns, per bus, the
    best loop's wall time per period and frames per period, for the cost line.
    """
    contract = load_contract()
    scenario, params = long_case()
    loop: dict[str, float] = {}
    process: dict[str, float] = {}
    periods: dict[str, dict[str, float]] = {}
    for _ in range(repeats):
        for bus in BUSES:
            run = lockstep_run(scenario, params, contract, bus)
            clock = run.emulator.clock
            if clock.wall_s < loop.get(bus, float("inf")):
                loop[bus] = clock.wall_s
                periods[bus] = {"period_us": clock.wall_s / clock.periods * 1e6, "frames": frames_per_period(run)}
    for _ in range(repeats):
        for bus in BUSES:
            wall = run_process(LONG_PATH, bus)
            process[bus] = min(process.get(bus, wall), wall)
    return [
        *({"name": "lockstep_50s", "case": LONG_CASE, "bus": bus, "loop_s": round(loop[bus], 2),
           "realtime_factor": round(LONG_S / loop[bus], 2)} for bus in BUSES),
        *({"name": "run_process", "case": LONG_CASE, "bus": bus, "process_s": round(process[bus], 2),
           "realtime_factor": round(LONG_S / process[bus], 2)} for bus in BUSES),
    ], periods  # fmt: skip


def run_process(path: Path, bus: str) -> float:
    """Wall seconds of ``etcs-hil run PATH --duration 50 --no-plot -i BUS`` as a fresh process (bus log included)."""
    import os
    import tempfile

    script = Path(sys.executable).parent / "etcs-hil"
    env = {key: value for key, value in os.environ.items() if key != "PYTHONDONTWRITEBYTECODE"}  # a user's cache
    with tempfile.TemporaryDirectory(prefix="etcs-bench-") as tmp:
        argv = [sys.executable, str(script), "run", str(path), "--duration", str(LONG_S), "--no-plot", "--quiet",
                "--out", str(Path(tmp) / "out"), "-i", bus]  # fmt: skip
        start = time.perf_counter()
        subprocess.run(argv, cwd=ROOT, env=env, check=True, capture_output=True)
        return time.perf_counter() - start


def best_us(fn: Callable[[], object], n: int = 2000) -> float:
    """Microseconds per call, the best of 5 rounds of ``n`` (the least disturbed by the machine)."""
    times = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - start) / n * 1e6)
    return round(min(times), 2)


def send_and_recv_us(interface: str, frame: can.Message, filters: list[dict[str, int]]) -> float:
    """One frame sent by one bus object and read by another (with the emulator's kind of filters)."""
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    a = can.Bus(interface=interface, channel=channel, ignore_config=True)
    b = can.Bus(interface=interface, channel=channel, ignore_config=True, can_filters=filters)
    try:
        return best_us(lambda: (a.send(frame), b.recv(0.0)))
    finally:
        a.shutdown()
        b.shutdown()


def empty_recv_us(interface: str) -> float:
    """A poll of an empty queue (``recv(0.0)``), which the one-process loop does about once per frame."""
    bus = can.Bus(interface=interface, channel=f"bench-{uuid.uuid4().hex[:6]}", ignore_config=True)
    try:
        return best_us(lambda: bus.recv(0.0))
    finally:
        bus.shutdown()


#: The pieces of a lock-step period that :func:`bench_shares` times inside one run, as
#: (owner, attribute); none calls another.
SHARE_PIECES: dict[str, tuple[object, str]] = {
    "encode": (FrameEncoder, "encode"),
    "receive_and_check": (FrameReceiver, "receive"),
    "bus_send": (LocalBus, "send"),
    "bus_recv": (LocalBus, "recv"),
    "advance": (EmulatorNode, "advance"),
    "law": (laws, "step"),
}

#: The loop's real-time factor the lock-step goal asks for.
LOOP_GOAL = 15.0


@contextlib.contextmanager
def timing(targets: dict[str, tuple[object, str]], spent: dict[str, float], calls: dict[str, int]) -> Iterator[None]:
    """Each ``owner.attribute`` wrapped so its calls add their wall seconds to ``spent[key]`` (restored after)."""
    clock = time.perf_counter
    originals = [(owner, attribute, getattr(owner, attribute)) for owner, attribute in targets.values()]
    for key, (owner, attribute, original) in zip(targets, originals, strict=True):

        def timed(
            *args: object, _original: Callable[..., object] = original, _key: str = key, **kwargs: object
        ) -> object:
            start = clock()
            try:
                return _original(*args, **kwargs)
            finally:
                spent[_key] += clock() - start
                calls[_key] += 1

        setattr(owner, attribute, timed)
    try:
        yield
    finally:
        for owner, attribute, original in originals:
            setattr(owner, attribute, original)


class _Noop:
    def run(self) -> None:
        return None


def timing_overhead_s(n: int = 200_000) -> tuple[float, float]:
    """What timing adds to a call: inside its own measurement, and in all (best of 5 rounds each)."""
    noop = _Noop()
    plain = inside = whole = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(n):
            noop.run()
        plain = min(plain, (time.perf_counter() - start) / n)
        spent, calls = {"noop": 0.0}, {"noop": 0}
        with timing({"noop": (_Noop, "run")}, spent, calls):
            start = time.perf_counter()
            for _ in range(n):
                noop.run()
            whole = min(whole, (time.perf_counter() - start) / n)
        inside = min(inside, spent["noop"] / n)
    return inside - plain, whole - plain


def bench_shares(periods: dict[str, dict[str, float]]) -> dict[str, object]:
    """The share of a 50 s lock-step loop (etcs_local) each piece takes, timed inside one run.

    Unlike :func:`bench_costs`, the pieces and the loop are timed on the same minute. The
    timing's own cost is taken out (``timing_overhead_s``). ``rest_cut_for_goal`` is how much
    the rest (the nodes' own Python) would have to shrink for the loop to reach ``LOOP_GOAL``
    from the fastest loop of :func:`bench_long`, the pieces staying as they are.
    """
    contract = load_contract()
    scenario, params = long_case()
    inside_s, whole_s = timing_overhead_s()
    spent, calls = dict.fromkeys(SHARE_PIECES, 0.0), dict.fromkeys(SHARE_PIECES, 0)
    with timing(SHARE_PIECES, spent, calls):
        clock = lockstep_run(scenario, params, contract, LOCAL_INTERFACE).emulator.clock
    loop_s = clock.wall_s - sum(calls.values()) * whole_s
    pieces = {key: (spent[key] - calls[key] * inside_s) / loop_s for key in SHARE_PIECES}
    share = sum(pieces.values())
    period_us = periods[LOCAL_INTERFACE]["period_us"]
    budget_us = scenario.control_period_s * 1e6 / LOOP_GOAL
    rest_us = (1 - share) * period_us
    rest_budget_us = max(budget_us - share * period_us, 0.0)  # what the goal's period leaves beside the pieces
    return {
        "name": "lockstep_shares", "case": LONG_CASE, "seconds": LONG_S, "bus": LOCAL_INTERFACE,
        **{f"{key}_share": round(value, 3) for key, value in pieces.items()},
        "pieces_share": round(share, 3), "rest_share": round(1 - share, 3),
        "timed_calls_per_period": round(sum(calls.values()) / clock.periods, 1),
        "fastest_period_us": round(period_us, 1), "goal_period_us": round(budget_us, 1),
        "rest_us": round(rest_us, 1), "rest_budget_us": round(rest_budget_us, 1),
        "rest_cut_for_goal": round(1 - rest_budget_us / rest_us, 2),
    }  # fmt: skip


def bench_emulator_work(repeats: int = 3) -> list[dict[str, object]]:
    """The emulator's own work per period, what a real-time period must fit: publish, take one command, advance.

    The node alone (frames handed to a no-op ``send``), a whole scenario, the best of
    ``repeats`` runs; per period, in microseconds.
    """
    from dbc.contract import COMMAND

    contract = load_contract()
    out: list[dict[str, object]] = []
    for name in CASES:
        scenario = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
        command = contract.encoder(COMMAND)
        frames = [command.encode({"Enable": 1, "VoltageRequest": 0.5}) for _ in range(scenario.ticks)]
        best: dict[str, float] = {}
        for _ in range(repeats):
            node = EmulatorNode(scenario, contract, lambda msg: None)
            spent = dict.fromkeys(("publish", "handle_command", "advance"), 0.0)
            for frame in frames:
                t0 = time.perf_counter()
                node.publish()
                t1 = time.perf_counter()
                node.handle(frame)
                t2 = time.perf_counter()
                node.advance()
                t3 = time.perf_counter()
                spent["publish"] += t1 - t0
                spent["handle_command"] += t2 - t1
                spent["advance"] += t3 - t2
            per_period = {key: value / scenario.ticks * 1e6 for key, value in spent.items()}
            if not best or sum(per_period.values()) < sum(best.values()):
                best = per_period
        out.append({"name": "emulator_work_us", "case": name, "engine": node.integrator.engine,
                    **{key: round(value, 1) for key, value in best.items()},
                    "total": round(sum(best.values()), 1)})  # fmt: skip
    return out


#: Seconds of the long case whose frames time the codec's share of a period.
CODEC_SAMPLE_S = 2.0


def codec_per_period_us(contract: Contract, scenario: Scenario, params: ControllerParams) -> float:
    """The codec's µs per period on the frames a lock-step run of ``scenario`` put on the bus.

    Each frame is encoded again from its own values (by its message's encoder) and checked
    and decoded (by a receiver of every message), in bus order: the period's real mix of
    messages and values (``encode_frame`` is the largest message's alone). Best of 5
    rounds, each with new encoders and a new receiver.
    """
    frames: list[can.Message] = []
    run = run_virtual(
        scenario, params, contract, "lockstep", interface=LOCAL_INTERFACE, extra_listeners=[frames.append]
    )
    names = {message.frame_id: message.name for message in contract.database.messages}
    sample = [(names[frame.arbitration_id], frame) for frame in frames if frame.arbitration_id in names]
    values = [
        {key: value for key, value in contract.codec(contract.message(name)).decode(frame.data).items()
         if key not in (CRC_SIGNAL, COUNTER_SIGNAL)}
        for name, frame in sample
    ]  # fmt: skip
    kinds = sorted({name for name, _ in sample})
    best = float("inf")
    for _ in range(5):
        encoders = {name: contract.encoder(name) for name in kinds}
        receiver = contract.receiver(kinds)
        start = time.perf_counter()
        for (name, _), frame_values in zip(sample, values, strict=True):
            encoders[name].encode(frame_values)
        for _, frame in sample:
            receiver.receive(frame)
        best = min(best, time.perf_counter() - start)
    return best / run.emulator.clock.periods * 1e6


def bench_costs(periods: dict[str, dict[str, float]]) -> list[dict[str, object]]:
    """Where a period of the long lock-step run goes, per bus: each piece timed alone (best of 5), in µs.

    ``periods`` is :func:`bench_long`'s. Per period: the codec (encode + check and decode,
    once per frame, on a sample of the run's own frames: :func:`codec_per_period_us`), the
    bus (send + recv once per frame: the floor no faster codec or physics can go below), the
    emulator's advance (the plant's period on the integrator that run used, its sensors and
    trace row), the law once, and the rest of the measured period (the nodes' own Python, the
    clock): bookkeeping. The pieces are timed on their own minute, not the run's, and faster
    alone than inside the loop (:func:`bench_shares` times them there).
    """
    from emulator.model.period import integrator_for
    from etcs_common.signals import Measurement

    contract = load_contract()
    scenario, params = long_case()
    status = contract.encoder(STATUS)
    values = {"ThrottleAngle": 0.3, "AngularRate": 0.1, "AppliedVoltage": 1.0}
    frames = [status.encode(values) for _ in range(20000)]
    receiver = contract.receiver([STATUS])
    integrator = integrator_for("lockstep", scenario.ticks)  # the engine the long run chose
    integrator.warm_up(scenario.plant_model())
    node = EmulatorNode(scenario, contract, lambda msg: None, integrator=integrator)
    ref = scenario.reference(0.1)
    state = laws.initial_state(params)
    frame_iter = iter(frames)
    filters = cast(list[dict[str, int]], node.receiver.can_filters())
    pieces = {
        "encode_frame": best_us(lambda: status.encode(values)),
        "check_and_decode_frame": best_us(lambda: receiver.receive(next(frame_iter)), 1500),
        **{f"{bus}_send_and_recv": send_and_recv_us(bus, frames[0], filters) for bus in BUSES},
        **{f"{bus}_empty_recv": empty_recv_us(bus) for bus in BUSES},
        "plant_period_10_substeps": best_us(node.advance, 500),
        "control_law": best_us(lambda: laws.step(Measurement(0.3, 0.1), ref, params, state, 1e-3)),
    }
    codec_us = codec_per_period_us(contract, replace(scenario, duration_s=CODEC_SAMPLE_S), params)
    out: list[dict[str, object]] = []
    for bus in BUSES:
        n = periods[bus]["frames"]
        per_period = {
            "codec": codec_us,
            "bus": n * pieces[f"{bus}_send_and_recv"],
            "plant": pieces["plant_period_10_substeps"],
            "law": pieces["control_law"],
        }
        measured = periods[bus]["period_us"]
        per_period["bookkeeping"] = measured - sum(per_period.values())
        out.append({
            "name": "lockstep_cost_us", "bus": bus, "case": LONG_CASE, "seconds": LONG_S,
            "engine": integrator.engine, **pieces,
            "frames_per_period": round(n, 2),
            "codec_and_bus_per_period": round(per_period["codec"] + per_period["bus"], 1),
            "period_measured": round(measured, 1),
            **{f"{piece}_per_period": round(us, 1) for piece, us in per_period.items()},
            # Bus send + recv for every frame of a period: lock-step cannot run faster on this bus.
            "bus_floor_per_period": round(per_period["bus"], 1),
            "bus_floor_realtime_factor": round(scenario.control_period_s * 1e6 / per_period["bus"], 1),
        })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each timing run (default 10)")
    parser.add_argument(
        "--rt-priority", type=int, default=20,
        help="also time both contenders at this SCHED_FIFO priority (0 = only at normal priority; default 20)",
    )  # fmt: skip
    parser.add_argument(
        "--repeats", type=int, default=3, help="lock-step runs per case and bus, the best kept (default 3)"
    )
    parser.add_argument(
        "--skip-realtime", action="store_true", help="only the lock-step, simulate and cost lines (no real-time runs)"
    )
    add_results_argument(parser, "closed_loop")
    args = parser.parse_args(argv)
    results = Results("closed_loop", args.results, options_of(args))
    if not args.skip_realtime:
        priorities = [0] if args.rt_priority <= 0 else [0, args.rt_priority]
        for priority in priorities:
            for record in (
                bench_realtime(args.seconds, RealTimeOptions(rt_priority=priority)),
                bench_send_periodic(args.seconds, priority),
            ):
                results.emit(record)
        results.emit(bench_realtime(args.seconds, RealTimeOptions(busy_wait=True)))
        for options in (RealTimeOptions(), RealTimeOptions(busy_wait=True)):
            results.emit(bench_realtime(args.seconds, options, loaded=True))
    long_records, periods = bench_long(max(args.repeats - 1, 1))
    records = (*bench_speeds(max(args.repeats, 1)), *long_records, *bench_costs(periods), bench_shares(periods))
    for record in (*records, *bench_emulator_work()):
        results.emit(record)
    results.write()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
