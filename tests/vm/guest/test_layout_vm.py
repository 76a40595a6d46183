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
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import pytest
from canproc import BUS_ARGS, IN_VM_ONLY, Candump, start_node
from loops import CONTROLLER_IDLE_TIMEOUT_S, LOCKSTEP_TIMEOUT_S, ROOT

from hil.cli import main as hil_main

pytestmark = IN_VM_ONLY

SCENARIO = ROOT / "scenarios" / "case1.yaml"
DURATION_S = 0.3


@pytest.mark.parametrize("layout", ["firmware_a", "fd_b"])
def test_both_nodes_close_the_loop_on_a_mapped_layout(layout: str, work: Path) -> None:
    mapping = ROOT / "mappings" / f"{layout}.yaml"
    out = work / f"layout-{layout}"
    out.mkdir(parents=True, exist_ok=True)
    candump = Candump(out / "candump.log")
    procs = []
    try:
        controller = start_node(
            "controller", [str(SCENARIO), *BUS_ARGS, "--mapping", str(mapping), "--report",
                           str(out / "controller.json"), "--idle-timeout", str(CONTROLLER_IDLE_TIMEOUT_S)],
            out / "controller.out",
        )  # fmt: skip
        procs.append(controller)
        emulator = start_node(
            "emulator", [str(SCENARIO), *BUS_ARGS, "--mapping", str(mapping), "--clock", "lockstep", "--duration",
                         str(DURATION_S), "--out", str(out / "emulator"), "--quiet", "--lockstep-timeout",
                         str(LOCKSTEP_TIMEOUT_S)],
            out / "emulator.out",
        )  # fmt: skip
        procs.append(emulator)
        emulator_rc = emulator.wait(timeout_s=180.0)
        controller_rc = controller.wait(timeout_s=60.0)
    finally:
        for proc in procs:
            proc.kill()
        candump.stop()
    details = "\n".join(p.details() for p in procs)
    assert emulator_rc == 0 and controller_rc == 0, details
    report = json.loads((out / "emulator" / "report.json").read_text())
    ecu = json.loads((out / "controller.json").read_text())
    periods = round(DURATION_S / 1e-3)
    assert report["verdict"] == "pass" and report["layout"]["mapping"] == str(mapping)
    assert report["bus"]["emulator_receive"]["rejected"] == {} and ecu["receive"]["rejected"] == {}
    assert ecu["statuses"] == ecu["commands"] >= periods and not ecu["fail_safe"]["entries"]

    db = cantools.database.load_file(str(ROOT / "mappings" / f"{layout}.dbc"))
    with_flags = list(_reader(out / "candump.log"))
    logged = list(_reader(out / "emulator" / "bus.log"))
    assert [_key(f) for f in with_flags] == [_key(f) for f in logged]  # every frame, in order, FD flags too
    for frame in with_flags:
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert (frame.is_extended_id, frame.is_fd) == (message.is_extended_frame, message.is_fd)
        assert frame.bitrate_switch == message.is_fd and len(frame.data) == message.length
        message.decode(bytes(frame.data))  # strict: every signal within its DBC range
    assert len(with_flags) > 3 * periods

    rep = out / "report"
    argv = ["report", str(out / "candump.log"), "--mapping", str(mapping), "--scenario", str(SCENARIO), "--out",
            str(rep), "--no-plot", "--quiet"]  # fmt: skip
    hil_main(argv)
    judged = json.loads((rep / "report.json").read_text())
    assert judged["receive"]["rejected"] == {} and judged["time_base"] == "cycle"
    assert judged["metrics"]["angle_bound_violations"]["samples"] == 0
    assert abs(judged["metrics"]["settling_time_s"] - report["metrics"]["settling_time_s"]) <= 2e-3


def _reader(path: Path) -> Iterator[can.Message]:
    with can.LogReader(str(path)) as reader:
        yield from reader


def _key(frame: can.Message) -> tuple[int, bool, bool, bool, bytes]:
    return frame.arbitration_id, frame.is_extended_id, frame.is_fd, frame.bitrate_switch, bytes(frame.data)
