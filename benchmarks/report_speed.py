"""How fast `etcs-hil report` decodes a big candump log, against `cantools decode`, and its peak memory.

    python benchmarks/report_speed.py [--frames 1000000] [--cantools-frames N] [--memory-frames 2000000]

A lock-step run's bus.log (case 1, 1 s) is tiled into a log of ``--frames`` frames: each
tile's timestamps shifted on, every frame's alive counter continued and its CRC made
again, so the whole log is one valid run of the contract. Then, in one run:

* ``python -m cantools decode etcs.dbc < log`` (cantools' own command line), frames/s;
* the report's work in-process (decode_log, the trace, the metrics), frames/s, start-up
  excluded; and the whole ``etcs-hil report --no-plot`` command, less the same command
  on a one-frame log (start-up);
* the ratio of the two;
* the peak memory (max RSS of a child process) of the report's work on ``--memory-frames``.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def make_log(path: Path, frames: int, tile: Path) -> None:
    """``frames`` frames of the contract: ``tile``'s frames again and again, counters and CRCs continued."""
    import can

    from dbc.contract import frame_crc

    source = list(can.LogReader(str(tile)))
    span = source[-1].timestamp - source[0].timestamp + 0.001
    start = source[0].timestamp
    counters: dict[int, int] = {}
    with path.open("w") as f:
        written = 0
        repeat = 0
        while written < frames:
            shift = repeat * span
            lines = []
            for msg in source[: frames - written]:
                data = bytearray(msg.data)
                counter = counters.get(msg.arbitration_id, 0)
                data[1] = (data[1] & 0xF0) | counter
                counters[msg.arbitration_id] = (counter + 1) % 16
                data[0] = frame_crc(msg.arbitration_id, data)
                ts = start + shift + (msg.timestamp - start)
                lines.append(f"({ts:.6f}) etcs {msg.arbitration_id:03X}#{data.hex().upper()}\n")
            f.write("".join(lines))
            written += len(lines)
            repeat += 1


def report_work(path: Path) -> int:
    """What `etcs-hil report` computes, without the files: decode, trace, metrics. Returns the rows."""
    from dbc.contract import load_contract
    from hil.logdecode import decode_log
    from hil.logtrace import log_trace
    from hil.metrics import metrics_of, whole_window

    decoded = decode_log(path, load_contract())
    trace = log_trace(decoded).trace
    metrics_of(trace, period_s=decoded.cycle_s, windows=whole_window(trace), settling_band_fraction=0.02)
    return len(trace)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--cantools-frames", type=int, default=None, help="time cantools on this prefix only")
    parser.add_argument("--memory-frames", type=int, default=2_000_000)
    parser.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:  # the memory measurement's child: its own peak
        report_work(args.child)
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        return

    from controller.params import load_controller_params
    from dbc.contract import dbc_path, load_contract
    from emulator.scenario import load_scenario
    from hil.run import run_virtual

    folder = Path(tempfile.mkdtemp(prefix="report-speed-"))
    scenario_path = ROOT / "scenarios" / "case1.yaml"
    scenario = replace(load_scenario(scenario_path), duration_s=1.0)
    tile = folder / "tile.log"
    run_virtual(scenario, load_controller_params(scenario_path), load_contract(), "lockstep", log_path=tile)
    log = folder / "big.log"
    make_log(log, args.frames, tile)
    print(f"log: {args.frames} frames, {log.stat().st_size / 1e6:.1f} MB ({folder})")

    cantools_frames = args.cantools_frames or args.frames
    cantools_input = log
    if cantools_frames < args.frames:
        cantools_input = folder / "prefix.log"
        with log.open() as src, cantools_input.open("w") as dst:
            for _, line in zip(range(cantools_frames), src, strict=False):
                dst.write(line)
    start = time.perf_counter()
    with cantools_input.open("rb") as stdin:
        subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc_path())], stdin=stdin,
                       stdout=subprocess.DEVNULL, check=True)  # fmt: skip
    cantools_s = time.perf_counter() - start
    cantools_rate = cantools_frames / cantools_s
    print(f"cantools decode:         {cantools_rate:12,.0f} frames/s ({cantools_frames} frames in {cantools_s:.1f} s)")

    start = time.perf_counter()
    rows = report_work(log)
    ours_s = time.perf_counter() - start
    ours_rate = args.frames / ours_s
    print(f"report (in-process):     {ours_rate:12,.0f} frames/s ({args.frames} frames in {ours_s:.2f} s, {rows} rows)")

    one = folder / "one.log"
    one.write_text(log.open().readline())
    command = [sys.executable, "-m", "hil.cli", "report", "--no-plot", "--quiet"]
    times = []
    for path in (one, log):
        start = time.perf_counter()
        subprocess.run([*command, str(path), "--out", str(folder / path.stem)], cwd=ROOT, check=False,
                       stdout=subprocess.DEVNULL)  # fmt: skip
        times.append(time.perf_counter() - start)
    command_rate = args.frames / (times[1] - times[0])
    print(f"etcs-hil report command: {command_rate:12,.0f} frames/s ({times[1]:.2f} s, start-up {times[0]:.2f} s)")
    print(f"ratio report / cantools: {ours_rate / cantools_rate:.1f}x in-process, "
          f"{command_rate / cantools_rate:.1f}x as a command (goal >= 20x)")  # fmt: skip

    big = folder / "memory.log"
    make_log(big, args.memory_frames, tile)
    child = subprocess.run([sys.executable, __file__, "--child", str(big)], check=True, capture_output=True, text=True)
    peak_kib = int(child.stdout.split()[-1])
    print(f"peak memory on {args.memory_frames} frames: {peak_kib / 1024:.0f} MB max RSS, interpreter and imports "
          f"included (log {big.stat().st_size / 1e6:.0f} MB; goal < 300 MB)")  # fmt: skip


if __name__ == "__main__":
    main()
