"""Replay timing benchmark: ``etcs-hil replay``'s core against python-can's ``can.player`` logic, same run, same log.

A script, not a test: the machines are shared and noisy, so figures are compared within
one run. The log is the contract's real load: a lock-step ``etcs-hil run scenarios/case1.yaml
--duration 1`` bus.log (5 205 frames over 1 000 control periods, 5-7 frames per period),
tiled to ``--seconds`` seconds with real-time-like timestamps: period c at c ms, the j-th
frame of the period j x 100 µs after it (so about 5 200 frames/s, never two at the same time).

Both replays run in this process, each reading the candump file lazily and sending every
frame onto a python-can ``virtual`` bus that has one listener (so each send copies the frame,
and the listener takes it from its queue before the next send):

* ours: :func:`hil.logs.replay.replay` with the project's log reader and sender, spinning the last
  0.3 ms before each deadline, and again sleeping only (``--no-spin``);
* python-can: ``can.MessageSync(can.LogReader(log))`` and ``bus.send`` for each frame, which is
  what ``python -m can.player`` does (minus its argument parsing and bus set-up).

For both, lateness is the time of each ``bus.send`` call minus the frame's ideal time (start
of the replay + its time in the log); a negative one (a frame sent early) is counted in the
percentiles as it is, and the share of early frames is printed beside. Prints one JSON object per line, then the ratios:

  {"name": "ours_spin", "frames": ..., "log_s": ..., "wall_s": ..., "wall_over_log": ...,
   "late_p50_us": ..., "late_p99_us": ..., "late_max_us": ...}
  {"name": "ours_sleep", ...}  {"name": "python_can_player", ...}      (one of each per round)
  {"name": "as_fast_as_possible", "ours_frames_per_s": ..., "logreader_frames_per_s": ...}

and the medians over the rounds (each round runs the three in a rotated order).

    python benchmarks/replay_speed.py --seconds 10 --rounds 3
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import can
import numpy as np
from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.logs.replay import Pacing, Selection, bus_sender, replay  # noqa: E402

PERIOD_S = 0.001
FRAME_SPACING_S = 100e-6
T0 = 1_700_000_000.0


def contract_log(folder: Path, seconds: float) -> Path:
    """A candump log of the contract's traffic, tiled from a lock-step run (see the module docstring)."""
    run_dir = folder / "run"
    subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", str(ROOT / "scenarios" / "case1.yaml"), "--duration", "1",
         "--no-plot", "--quiet", "--out", str(run_dir)],
        check=True, cwd=ROOT, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    periods: list[list[can.Message]] = []
    last_ts = None
    for msg in can.LogReader(run_dir / "bus.log"):
        if msg.timestamp != last_ts:  # a lock-step log stamps every frame of a period with its plant time
            periods.append([])
            last_ts = msg.timestamp
        periods[-1].append(msg)
    path = folder / "contract.log"
    with can.Logger(path) as logger:
        for c in range(round(seconds / PERIOD_S)):
            for j, msg in enumerate(periods[c % len(periods)]):
                msg.timestamp = T0 + c * PERIOD_S + j * FRAME_SPACING_S
                logger(msg)
    return path


def percentiles(late_s: np.ndarray) -> dict[str, float]:
    late_us = late_s * 1e6
    return {
        "late_p50_us": round(float(np.percentile(late_us, 50)), 1),
        "late_p99_us": round(float(np.percentile(late_us, 99)), 1),
        "late_max_us": round(float(late_us.max()), 1),
        # can.player sends a frame at once when it is due within 0.1 ms: early, which lowers its percentiles
        "early_share": round(float(np.mean(late_us < 0)), 4),
        "early_max_us": round(float(max(0.0, -late_us.min())), 1),
    }


def with_receiver(body: Callable[[can.BusABC], dict[str, object]]) -> dict[str, object]:
    """Run ``body(bus)`` on a virtual bus with one listener, which takes each frame as it arrives (and counts it)."""
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    sender = can.Bus(interface="virtual", channel=channel)
    receiver = can.Bus(interface="virtual", channel=channel)
    received = 0
    real_send = sender.send

    def send_and_take(msg: can.Message, timeout: float | None = None) -> None:
        nonlocal received
        real_send(msg, timeout)
        # The listener in-band, not a thread (which would hold the GIL up to 5 ms) and not a queue
        # left to grow (whose full garbage collections pause both replays for tens of ms).
        while receiver.recv(timeout=0) is not None:
            received += 1

    sender.send = send_and_take  # type: ignore[method-assign]
    try:
        row = body(sender)
        assert received == row.get("frames", received), (received, row)
        return row
    finally:
        sender.shutdown()
        receiver.shutdown()


def ours(log: Path, spin_s: float, name: str) -> dict[str, object]:
    from hil.logs.replay import LogPasses

    def body(bus: can.BusABC) -> dict[str, object]:
        late: list[float] = []

        def observe(msg: can.Message, deadline: float, sent_at: float) -> None:
            del msg
            late.append(sent_at - deadline)

        source = LogPasses(log, skip_bad=False)
        result = replay(source, bus_sender(bus), Selection(), Pacing(1.0, spin_s), observe=observe)
        own = result.lateness.summary() or {}
        return {
            "name": name, "frames": result.sent, "log_s": round(result.log_s, 4), "wall_s": round(result.wall_s, 4),
            "wall_over_log": round(result.wall_s / result.log_s, 4), **percentiles(np.asarray(late)),
            "own_histogram_p99_us": own.get("p99_us"),
        }  # fmt: skip

    return with_receiver(body)


def python_can_player(log: Path) -> dict[str, object]:
    def body(bus: can.BusABC) -> dict[str, object]:
        late: list[float] = []
        start = ts0 = last_ts = math.nan
        frames = 0
        with can.LogReader(log) as reader:
            for msg in can.MessageSync(reader):
                now = time.perf_counter()
                if frames == 0:
                    start, ts0 = now, msg.timestamp
                late.append(now - (start + (msg.timestamp - ts0)))
                bus.send(msg)
                frames += 1
                last_ts = msg.timestamp
        wall_s = time.perf_counter() - start
        log_s = last_ts - ts0
        return {
            "name": "python_can_player", "frames": frames, "log_s": round(log_s, 4), "wall_s": round(wall_s, 4),
            "wall_over_log": round(wall_s / log_s, 4), **percentiles(np.asarray(late)),
        }  # fmt: skip

    return with_receiver(body)


def as_fast_as_possible(log: Path) -> dict[str, object]:
    from hil.logs.replay import LogPasses

    def count(frames: Iterable[can.Message]) -> int:
        return sum(1 for _ in frames)

    started = time.perf_counter()
    n_reader = count(can.LogReader(log))
    reader_s = time.perf_counter() - started

    def body(bus: can.BusABC) -> dict[str, object]:
        result = replay(LogPasses(log, skip_bad=False), bus_sender(bus), Selection(), Pacing(None))
        return {
            "name": "as_fast_as_possible", "ours_frames_per_s": round(result.sent / result.wall_s),
            "logreader_frames_per_s": round(n_reader / reader_s),
        }  # fmt: skip

    return with_receiver(body)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the generated log (default 10)")
    parser.add_argument(
        "--rounds", type=int, default=3,
        help="replays of each kind, interleaved (the machine's load changes; the medians are compared)",
    )  # fmt: skip
    add_results_argument(parser, "replay_speed")
    args = parser.parse_args()
    results = Results("replay_speed", args.results, options_of(args))
    kinds: dict[str, Callable[[Path], dict[str, object]]] = {
        "ours_spin": lambda log: ours(log, 0.0003, "ours_spin"),
        "ours_sleep": lambda log: ours(log, 0.0, "ours_sleep"),
        "python_can_player": python_can_player,
    }
    rows: dict[str, list[dict[str, object]]] = {name: [] for name in kinds}
    with tempfile.TemporaryDirectory() as folder:
        log = contract_log(Path(folder), args.seconds)
        for r in range(args.rounds):
            names = list(kinds)
            for name in names[r % len(names) :] + names[: r % len(names)]:  # each kind goes first once
                row = {**kinds[name](log), "round": r}
                rows[name].append(row)
                results.emit(row)
        results.emit(as_fast_as_possible(log))

    def median(name: str, key: str) -> float:
        return float(np.median([float(row[key]) for row in rows[name]]))  # type: ignore[arg-type]

    print(f"medians over {args.rounds} rounds of a {args.seconds:g} s log:")
    for name in kinds:
        print(
            f"  {name:18s} wall/log {median(name, 'wall_over_log'):.4f}  lateness"
            f" p50 {median(name, 'late_p50_us'):7.1f}"
            f" µs  p99 {median(name, 'late_p99_us'):7.1f} µs  max {median(name, 'late_max_us'):8.1f} µs"
        )
        keys = ("wall_over_log", "late_p50_us", "late_p99_us", "late_max_us", "early_share")
        medians = {key: round(median(name, key), 4) for key in keys if all(key in row for row in rows[name])}
        results.emit({"name": "median", "kind": name, "rounds": args.rounds, **medians}, show=False)
    results.write()


if __name__ == "__main__":
    main()
