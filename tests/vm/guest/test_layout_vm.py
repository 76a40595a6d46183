"""The firmware's own bus on a real vcan0: both nodes on a mapped layout, candump as the outside witness.

Why: a user points firmware that speaks its own catalogue at ``etcs-emulator --mapping``
on SocketCAN. The shipped layouts are the two shapes that stress the kernel side: the
Motorola, multiplexed, AUTOSAR E2E one in classical frames, and the CAN FD one (12-, 16-
and 32-byte frames with bit-rate switch, 29-bit IDs), which needs the node's socket opened
for FD and the kernel filters set for extended IDs. candump must see every frame the
emulator logged, cantools must decode each against the layout's DBC, and ``report
--mapping`` on candump's capture must give the run's verdict.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import pytest
from canproc import IN_VM_ONLY
from loops import ROOT, LoopSpec, run_loop

from hil.cli import main as hil_main

pytestmark = IN_VM_ONLY

SCENARIO = ROOT / "scenarios" / "case1.yaml"
DURATION_S = 0.3


@pytest.mark.parametrize("layout", ["firmware_a", "fd_b"])
def test_both_nodes_close_the_loop_on_a_mapped_layout(layout: str, work: Path) -> None:
    mapping = ROOT / "mappings" / f"{layout}.yaml"
    spec = LoopSpec(f"layout-{layout}", SCENARIO, "lockstep", DURATION_S, node_args=("--mapping", str(mapping)))
    run = run_loop(spec, work / spec.key)
    assert run.controller_rc == 0, run.logs
    report, ecu = run.report, run.controller_report
    assert report["verdict"] == "pass" and report["layout"]["mapping"] == str(mapping)
    assert report["bus"]["emulator_receive"]["rejected"] == {} and ecu["receive"]["rejected"] == {}
    assert ecu["statuses"] == ecu["commands"] >= run.scenario.ticks and not ecu["fail_safe"]["entries"]

    db = cantools.database.load_file(str(ROOT / "mappings" / f"{layout}.dbc"))
    dumped = list(_reader(run.candump_log))
    dumped_keys, logged_keys = Counter(map(_key, dumped)), Counter(map(_key, _reader(run.bus_log)))
    assert logged_keys - dumped_keys == Counter(), "frames in the emulator's log that never crossed vcan0"
    extra = [db.get_message_by_frame_id(key[0]).name for key in (dumped_keys - logged_keys).elements()]
    # candump may hold the ECU's answer to the last status on top, sent after the emulator stopped listening.
    assert len(extra) <= 1 and set(extra) <= {"ECU_ThrottleCmd", "MotorCommandFD"}, extra
    for frame in dumped:  # FD and BRS flags as candump wrote them, every signal within its DBC range
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert (frame.is_extended_id, frame.is_fd) == (message.is_extended_frame, message.is_fd)
        assert frame.bitrate_switch == message.is_fd and len(frame.data) == message.length
        message.decode(bytes(frame.data))
    assert len(dumped) > 2 * run.scenario.ticks

    rep = work / spec.key / "report"
    argv = ["report", str(run.candump_log), "--mapping", str(mapping), "--scenario", str(SCENARIO), "--out",
            str(rep), "--no-plot", "--quiet"]  # fmt: skip
    assert hil_main(argv) == 0
    judged = json.loads((rep / "report.json").read_text())
    assert judged["receive"]["rejected"] == {} and judged["time_base"] == "cycle"
    assert judged["metrics"]["angle_bound_violations"]["samples"] == 0
    assert abs(judged["metrics"]["settling_time_s"] - report["metrics"]["settling_time_s"]) <= 2e-3


def _reader(path: Path) -> Iterator[can.Message]:
    with can.LogReader(str(path)) as reader:
        yield from reader


def _key(frame: can.Message) -> tuple[int, bool, bool, bool, bytes]:
    return frame.arbitration_id, frame.is_extended_id, frame.is_fd, frame.bitrate_switch, bytes(frame.data)
