"""The C example firmware (``examples/firmware-c``: raw SocketCAN, cantools-generated C) drives the emulator.

Why: the issue's promise is testing *ECU firmware* against the emulated throttle, and
firmware shares none of our Python. This client only shares the bus contract: its frame
code comes from ``cantools generate_c_source dbc/etcs.dbc``, built here with its own
Makefile (``-Werror``), and it computes counters, CRCs, its fail-safe and its law itself
(``etb_logic.c``). If the emulator accepts every one of its commands and the throttle goes
where the C law sends it, the contract is all a firmware needs. (``tests/vm/test_vm_conformance.py``
runs it through the whole conformance suite in real time.)
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
from canproc import BUS_ARGS, CHANNEL, IN_VM_ONLY, ExecProc, cantools_cli, run_tool, start_node
from loops import ROOT

from dbc.contract import dbc_path
from emulator.scenario import load_scenario
from emulator.trace import Trace

pytestmark = IN_VM_ONLY

FIRMWARE_C = ROOT / "examples" / "firmware-c"
SCENARIO = ROOT / "scenarios" / "case1.yaml"
DURATION_S = 0.4


def build_client(work: Path, timings: dict[str, float]) -> Path:
    """Generate the DBC's C code with the cantools CLI, then ``make`` the firmware into ``work``.

    The generation runs first, forked without matplotlib (``cantools_cli``): the Makefile's own
    rule would run the ``cantools`` command, 30 s of matplotlib import in the VM. Files newer
    than the DBC are kept by make. ``-O0``: gcc runs under software emulation here.
    """
    generated = work / "generated"
    generated.mkdir(parents=True)
    started = time.monotonic()
    cantools_cli(["generate_c_source", str(dbc_path()), "--output-directory", str(generated)], work / "cantools.out")
    timings["generate_s"] = time.monotonic() - started
    assert (generated / "etcs.h").is_file() and (generated / "etcs.c").is_file()
    started = time.monotonic()
    run_tool(["make", "-C", str(FIRMWARE_C), f"BUILD={work}", "CFLAGS=-O0 -Wall -Wextra -Werror"], timeout_s=300)
    timings["make_s"] = time.monotonic() - started
    binary = work / "etb_client"
    assert binary.is_file()
    return binary


def test_a_c_client_closes_the_loop_with_the_emulator(work: Path, figures: dict[str, Any]) -> None:
    out = work / "c-client"
    timings: dict[str, float] = {}
    binary = build_client(out, timings)
    scenario = load_scenario(SCENARIO, duration_s=DURATION_S)
    argv = [str(binary), "--idle-ms", "1000", "--period", str(scenario.control_period_s), CHANNEL]
    ecu = ExecProc("etb_client", argv, out / "etb_client.out")
    try:
        ecu.wait_for_line(r"^READY$")
        emulator = start_node(
            "emulator",
            [str(SCENARIO), *BUS_ARGS, "--clock", "lockstep", "--duration", str(DURATION_S),
             "--out", str(out / "emulator"), "--quiet", "--lockstep-timeout", "10"],
            out / "emulator.out",
        )  # fmt: skip
        assert emulator.wait(timeout_s=300) == 0, emulator.details()
        assert ecu.wait(timeout_s=60) == 0, ecu.details()  # leaves after 1 s without frames
    finally:
        ecu.kill()

    ticks = scenario.ticks
    report = json.loads((out / "emulator" / "report.json").read_text())
    received = report["bus"]["emulator_receive"]
    assert received["accepted"] == {"ETC_Command": ticks}, received
    assert received["rejected"] == {}, received
    assert received["lost_frames"] == 0, received
    assert report["clock"]["command_waits_timed_out"] == 0, report["clock"]

    stats = re.search(r"^etb_client: (.*)$", ecu.output(), re.MULTILINE)
    assert stats is not None, ecu.details()
    counts = {k: float(v) for k, v in (item.split("=") for item in stats.group(1).split())}
    # It answers the final state's status too (the emulator no longer waits for that one).
    assert counts["statuses"] == ticks + 1 and counts["commands"] == ticks + 1, counts
    assert counts["crc_errors"] == counts["counter_errors"] == counts["length_errors"] == 0, counts

    trace = Trace.read_csv(out / "emulator" / "trace.csv")
    error = np.abs(trace["z1"])
    band = scenario.metrics.settling_band_fraction * scenario.reference(0.0).angle_rad
    assert error[-1] < band, f"the throttle did not reach the target: |z1| {error[0]:.4f} -> {error[-1]:.4f} rad"
    assert report["metrics"]["angle_bound_violations"]["samples"] == 0, report["metrics"]
    figures["c_client"] = {
        "settling_time_s": report["metrics"]["settling_time_s"],
        "final_abs_error_rad": float(error[-1]),
        "lockstep_periods_per_s": report["clock"]["periods"] / report["clock"]["wall_s"],
        **timings,
    }
