"""``cansend`` injects a bad-CRC and a stale-counter command into a running real-time emulator.

Why: an ETB must not act on a corrupted or repeated command, must say so, and must not
let the intruder disturb its timing. Each frame goes in only after the previous one's
effect showed in an ETC_Status (a handshake on the bus, not a sleep): a good command
first (so the stale one has a counter to repeat), then the same counter again with
another voltage and a good CRC (stale), then a fresh counter with a broken CRC.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from canproc import IN_VM_ONLY, cansend, start_long_realtime_emulator
from loops import VM_SCENARIOS, assert_clock_guarantees
from rig import StatusWatcher, command_frame

from dbc.contract import Contract
from emulator.trace import Trace

pytestmark = IN_VM_ONLY

SCENARIO = VM_SCENARIOS / "case1_rt25.yaml"
PERIOD_S = 0.04
GOOD_V, STALE_V, BAD_CRC_V = 0.5, -1.234, 2.345
#: Statuses to wait for an injected frame's effect: 4 s at 25 Hz.
WITHIN = 100


def inject(frame: str) -> float:
    """``cansend`` the frame; the bus time (socketcan stamps with the wall clock) before it went out."""
    sent_at = time.time()
    cansend(frame)
    return sent_at


def test_bad_crc_and_stale_counter_are_rejected_counted_and_the_period_kept(
    work: Path, contract: Contract, figures: dict[str, Any]
) -> None:
    out = work / "inject"
    out.mkdir()
    with StatusWatcher(contract) as watcher:
        # No controller: only our frames reach the emulator. Stopped by SIGTERM below.
        emulator = start_long_realtime_emulator(SCENARIO, out)
        try:
            watcher.wait_for(lambda s: True, within=100, what="a first ETC_Status")
            # Each effect is looked for in the statuses stamped after its frame went out, with
            # a budget in statuses far above the one period it takes: starting cansend alone
            # can take several periods on a loaded VM, and the statuses of that time count too.
            sent_at = inject(command_frame(contract, 5, GOOD_V))
            watcher.wait_for(lambda s: s.timestamp >= sent_at and s["AppliedVoltage"] == GOOD_V, within=WITHIN,
                             what="the good command applied")  # fmt: skip
            sent_at = inject(command_frame(contract, 5, STALE_V))
            stale_seen = watcher.wait_for(lambda s: s.timestamp >= sent_at and s["CommandRejected"] == 1,
                                          within=WITHIN, what="the stale one flagged")  # fmt: skip
            sent_at = inject(command_frame(contract, 6, BAD_CRC_V, crc_ok=False))
            crc_seen = watcher.wait_for(lambda s: s.timestamp >= sent_at and s["CommandRejected"] == 1,
                                        within=WITHIN, what="the bad CRC flagged")  # fmt: skip
            for _ in range(25):  # the period after the intrusions
                watcher.next()
            assert emulator.stop() == 143, emulator.details()  # SIGTERM: files written, exit 143
        finally:
            emulator.kill()

    report = json.loads((out / "emulator" / "report.json").read_text())
    received = report["bus"]["emulator_receive"]
    assert received["rejected"] == {"ETC_Command:crc": 1, "ETC_Command:stale_counter": 1}, received
    assert received["accepted"] == {"ETC_Command": 1}, received
    assert stale_seen["AppliedVoltage"] != STALE_V and crc_seen["AppliedVoltage"] != BAD_CRC_V
    applied = {s["AppliedVoltage"] for s in watcher.seen}
    assert applied <= {0.0, GOOD_V}, f"a rejected command was applied: {applied}"
    trace = Trace.read_csv(out / "emulator" / "trace.csv")
    assert set(np.unique(trace["u_request"])) <= {0.0, GOOD_V}

    clock = report["clock"]
    assert_clock_guarantees(clock, clock["periods"] * clock["period_s"])
    # Seen from outside: statuses kept coming, never faster than one per period (the
    # deadlines are absolute; a loaded VM may make them slower, which is not asserted).
    gaps = np.diff([s.timestamp for s in watcher.seen])
    assert len(gaps) >= 25 and float(np.mean(gaps)) >= PERIOD_S * 0.95, gaps
    figures["inject"] = {
        "clock": report["clock"],
        "status_gap_ms": {"p50": float(np.median(gaps) * 1e3), "max": float(gaps.max() * 1e3)},
    }
