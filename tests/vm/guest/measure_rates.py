#!/usr/bin/env python3
"""Which real-time rate do two Python nodes hold on vcan0 here? A measurement, not a test.

Why: the rate of the in-VM real-time tests must be one the emulated CPU holds with
room to spare, and "room" depends on the machine, so it is measured, not guessed.
For each rate, ``etcs-emulator --clock realtime`` and ``etcs-controller`` close the
loop on case 1 (the 25 Hz variant's gains, hold and timeout, at the asked period) for
a few seconds; the emulator's clock statistics and its bus log (status out, command
in) say whether the rate was held. Run it inside the VM::

    python tests/vm/vmrun.py -- python tests/vm/guest/measure_rates.py 25 50 67 100

Prints one JSON line per rate: overruns, resyncs, wake-up lateness (p50/p99/max),
the controller's answer delay (ETC_Status sent to ETC_Command received, p50/p99/max)
and whether the throttle stayed within its bounds.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from canproc import BUS_ARGS, start_node
from loops import FRAME_LINE, VM_SCENARIOS

import controller.cli  # noqa: F401  (imported before forking: see canproc.ForkedNode)
import hil.commands.emulator
import hil.results.outputs  # noqa: F401
from dbc.contract import COMMAND, STATUS, load_contract

BASE = VM_SCENARIOS / "case1_rt25.yaml"


def answer_delays_ms(bus_log: Path) -> list[float]:
    """Per period: the first ETC_Command received after an ETC_Status was sent, in ms."""
    contract = load_contract()
    status_id, command_id = contract.message(STATUS).frame_id, contract.message(COMMAND).frame_id
    delays, sent = [], None
    for line in bus_log.read_text().splitlines():
        match = FRAME_LINE.match(line)
        if match is None:
            continue
        can_id, stamp = int(match["id"], 16), float(match["ts"])
        if can_id == status_id:
            sent = stamp
        elif can_id == command_id and sent is not None:
            delays.append((stamp - sent) * 1e3)
            sent = None
    return delays


def measure(rate_hz: float, duration_s: float, work: Path) -> dict[str, Any]:
    period = 1.0 / rate_hz
    scenario = work / f"rate-{rate_hz:g}.yaml"
    scenario.write_text(
        f"base: {BASE}\ncontrol_period_s: {period!r}\ncommand_timeout_s: {3 * period!r}\n"
    )  # the controller runs at the scenario's period
    out = work / f"rate-{rate_hz:g}"
    ctl = start_node("controller", [str(scenario), *BUS_ARGS], work / f"controller-{rate_hz:g}.out")
    try:
        emu = start_node(
            "emulator",
            [str(scenario), *BUS_ARGS, "--clock", "realtime", "--duration", str(duration_s), "--out", str(out),
             "--quiet"],
            work / f"emulator-{rate_hz:g}.out",
        )  # fmt: skip
        emu.wait(timeout_s=120 + 3 * duration_s)
    finally:
        ctl.stop()
    report = json.loads((out / "report.json").read_text())
    clock = report["clock"]
    delays = np.asarray(answer_delays_ms(out / "bus.log"))
    return {
        "rate_hz": rate_hz,
        "periods": clock["periods"],
        "overruns": clock["overruns"],
        "resyncs": clock["resyncs"],
        "lateness_ms": [round(clock[f"period_error_{k}_us"] / 1e3, 2) for k in ("p50", "p99", "max")],
        "answer_delay_ms": [round(float(np.percentile(delays, q)), 2) for q in (50, 99, 100)] if delays.size else None,
        "within_bounds": report["metrics"]["angle_bound_violations"]["samples"] == 0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rates", nargs="+", type=float, help="rates to try [Hz]")
    parser.add_argument("--duration", type=float, default=4.0, help="seconds per rate (default 4)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="etcs-rates-") as tmp:
        for rate in args.rates:
            print(json.dumps(measure(rate, args.duration, Path(tmp))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
