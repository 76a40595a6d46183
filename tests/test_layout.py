"""The nodes on a mapped layout (dbc.layout): closed loops on the shipped layouts, checked with cantools.

The built-in contract through the mapped path gives the built-in bus log byte for byte (but
the rig's own messages, which no layout carries); the loop closes on the Motorola,
multiplexed, per-cent, duty-cycle, AUTOSAR E2E layout and on the CAN FD, extended-ID one;
every frame of their logs decodes with cantools against the layout's DBC to the values the
emulator's trace holds; the receivers check what each layout declares; ``report --mapping``
on a mapped log gives the run's metrics; and what a layout cannot carry is refused in one line.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.node import ControllerNode
from dbc.contract import COMMAND, REJECTED, SENSORS, STATUS, load_contract
from dbc.layout import ECU_REQUIRES, LayoutReceiver, LayoutSender, load_layout
from dbc.mapping import QUANTITIES, load_mapping
from dbc.messages import Sensors, Status, sensors_signals, status_signals
from hil.cli import main as hil_main
from hil.results.metrics import compute_metrics
from hil.rig.closed_loop import run_virtual
from tests.conftest import ROOT, case

MAPPINGS = ROOT / "mappings"
SHIPPED = ("firmware_a", "fd_b")
#: The rig's own messages (ETC_FaultStatus, ETC_ControllerDiag): not quantities, carried by no layout.
RIG_OWN_IDS = {0x101, 0x130}


def _layout(name: str):
    return load_mapping(MAPPINGS / f"{name}.yaml", require=ECU_REQUIRES)


def _run(tmp_path: Path, layout_name: str | None, scenario: str = "case1"):
    sc, ctl = case(scenario)
    layout = _layout(layout_name) if layout_name is not None else None
    log = tmp_path / f"{layout_name or 'builtin'}.log"
    result = run_virtual(sc, ctl, load_contract(), "lockstep", log_path=log, layout=layout)
    return sc, result, log


def _frames(log: Path) -> list[can.Message]:
    with can.LogReader(str(log)) as reader:
        return list(reader)


def test_the_builtin_contract_through_the_mapped_path_is_the_builtin_bus(tmp_path: Path) -> None:
    _, direct, direct_log = _run(tmp_path, None)
    _, mapped, mapped_log = _run(tmp_path, "etcs")
    lines = [line for line in direct_log.read_text().splitlines() if int(line.split()[2].split("#")[0], 16)
             not in RIG_OWN_IDS]  # fmt: skip
    assert mapped_log.read_text().splitlines() == lines
    assert len(lines) > 4000
    assert mapped.emulator.trace["theta"].tolist() == direct.emulator.trace["theta"].tolist()


@pytest.mark.parametrize("name", SHIPPED)
def test_the_loop_closes_on_each_shipped_layout(tmp_path: Path, name: str) -> None:
    sc, result, _ = _run(tmp_path, name)
    emulator, ecu = result.emulator, result.controller
    assert emulator.completed and emulator.abort is None
    assert emulator.receive["rejected"] == {} and ecu["receive"]["rejected"] == {}
    assert emulator.receive["lost_frames"] == 0 and ecu["receive"]["lost_frames"] == 0
    assert ecu["statuses"] == ecu["commands"] == sc.ticks and not ecu["fail_safe"]["entries"]
    metrics = compute_metrics(emulator.trace, sc)
    assert metrics["angle_bound_violations"]["samples"] == 0
    assert metrics["settling_time_s"] < 0.2 and metrics["final_abs_error_rad"] < 1e-3


@pytest.mark.parametrize("name", SHIPPED)
def test_every_frame_decodes_with_cantools_to_the_trace(tmp_path: Path, name: str) -> None:
    """The log against the layout's DBC, read by cantools alone: IDs, frame format, and the angle sent."""
    sc, result, log = _run(tmp_path, name)
    db = cantools.database.load_file(str(_layout(name).dbc_path))
    trace = result.emulator.trace
    by_time = dict(zip(np.round(trace["t"], 6), trace["theta"], strict=True))
    angles = 0
    for frame in _frames(log):
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert frame.is_extended_id == message.is_extended_frame and frame.is_fd == message.is_fd
        assert frame.bitrate_switch == message.is_fd and len(frame.data) == message.length
        values = message.decode(bytes(frame.data), decode_choices=False)
        angle = values.get("ThrottlePct", values.get("AngleDeg"))
        if angle is None:
            continue
        theta = angle / 100 * math.pi / 2 if "ThrottlePct" in values else math.radians(angle)
        resolution = message.get_signal_by_name("ThrottlePct" if "ThrottlePct" in values else "AngleDeg").scale
        lsb_rad = resolution / 100 * math.pi / 2 if "ThrottlePct" in values else math.radians(resolution)
        plant_t = round(frame.timestamp - 946_684_800.0, 6)
        assert abs(theta - by_time[plant_t]) <= lsb_rad / 2 + 1e-12
        angles += 1
    assert angles == sc.ticks + 1  # every period's status and the final one


def test_multiplexed_pages_go_in_turn_and_slow_messages_on_their_cycle(tmp_path: Path) -> None:
    _, _, log = _run(tmp_path, "firmware_a")
    db = cantools.database.load_file(str(MAPPINGS / "firmware_a.dbc"))
    frames = _frames(log)
    pages = [db.decode_message(f.arbitration_id, bytes(f.data))["SensPage"] for f in frames
             if f.arbitration_id == 0x1A1]  # fmt: skip
    assert pages[:6] == [0, 1, 0, 1, 0, 1] and len(pages) == 1001
    limits = [f for f in frames if f.arbitration_id == 0x301]
    assert len(limits) == 101  # RIG_Limits: GenMsgCycleTime 10 ms, over 1001 periods, and no change in case 1
    order = [f.arbitration_id for f in frames[:4]]
    assert order == [0x1A1, 0x300, 0x301, 0x1A0]  # in the mapping's order, the angle's message last


def test_the_builtin_layout_sends_in_its_mapping_order() -> None:
    layout = load_mapping(MAPPINGS / "etcs.yaml")
    sender = LayoutSender(layout, "etb", 1e-3)
    status = status_signals(Status(0.4, 0.0, 1.0, False, False, False, False))
    assert sender.frames(SENSORS, sensors_signals(Sensors(1.0, 4.0, 0.1))) == []
    assert [f.arbitration_id for f in sender.frames(STATUS, status)] == [0x121, 0x120, 0x111, 0x110]


def _status_frames(layout_name: str, angle: float) -> tuple[LayoutReceiver, list[can.Message]]:
    layout = _layout(layout_name)
    sender = LayoutSender(layout, "etb", 1e-3)
    sender.frames(SENSORS, sensors_signals(Sensors(1.0, 4.0, 0.1)))
    frames = sender.frames(STATUS, status_signals(Status(angle, 1.0, 2.0, False, True, False, False)))
    return LayoutReceiver(layout, "ecu"), frames


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(SHIPPED), angle=st.floats(0.0, math.pi / 2), rate=st.floats(-30, 30),
       volts=st.floats(-12, 12), tps1=st.floats(0, 5))  # fmt: skip
def test_what_a_sender_sends_a_receiver_hands_on(name: str, angle: float, rate: float, volts: float,
                                                 tps1: float) -> None:  # fmt: skip
    """Sender → frames → receiver: the contract message comes back within the layout's resolution."""
    layout = _layout(name)
    sender, receiver = LayoutSender(layout, "etb", 1e-3), LayoutReceiver(layout, "ecu")
    handed = []
    for _ in range(2):  # two periods: a multiplexed message has sent each page once
        sender.frames(SENSORS, sensors_signals(Sensors(tps1, 4.0, 0.1)))
        for frame in sender.frames(STATUS, status_signals(Status(angle, rate, volts, True, False, True, False))):
            handed += receiver.receive_all(frame)
    status = [r.values for r in handed if r.message == STATUS][-1]
    sensors = [r.values for r in handed if r.message == SENSORS][-1]
    assert status is not None and sensors is not None
    assert abs(status["ThrottleAngle"] - angle) < 1e-4 and abs(status["AngularRate"] - rate) < 2e-3
    assert abs(status["AppliedVoltage"] - volts) < 6e-3 and abs(sensors["Tps1Voltage"] - tps1) < 6e-4
    assert (status["CommandTimeout"], status["SupplySaturated"], status["EndStopContact"]) == (1.0, 0.0, 1.0)
    assert receiver.stats.rejected == {} and receiver.stats.lost_frames == 0


@pytest.mark.parametrize("name", SHIPPED)
def test_the_receiver_checks_what_the_layout_declares(name: str) -> None:
    receiver, frames = _status_frames(name, 0.5)
    angle_frame = frames[-1]
    corrupted = can.Message(arbitration_id=angle_frame.arbitration_id, is_extended_id=angle_frame.is_extended_id,
                            is_fd=angle_frame.is_fd, bitrate_switch=angle_frame.bitrate_switch,
                            data=bytes([angle_frame.data[0] ^ 0x01, *angle_frame.data[1:]]))  # fmt: skip
    [result] = receiver.receive_all(corrupted)
    assert (result.outcome, result.message) == (REJECTED, STATUS)
    short = can.Message(arbitration_id=angle_frame.arbitration_id, is_extended_id=angle_frame.is_extended_id,
                        is_fd=angle_frame.is_fd, data=bytes(angle_frame.data[:4]))  # fmt: skip
    assert receiver.receive_all(short)[0].reason == "length"
    for frame in frames:
        receiver.receive_all(frame)
    assert [r.reason for r in receiver.receive_all(angle_frame)] == ["stale_counter"]
    message = _layout(name).messages[0].name if name == "fd_b" else "ETB_Position"
    assert receiver.stats.rejected[f"{message}:stale_counter"] == 1
    assert len(receiver.stats.rejected) == 3


def test_the_receiver_counts_lost_frames_and_knows_its_own_echo() -> None:
    layout = _layout("fd_b")
    sender = LayoutSender(layout, "etb", 1e-3)
    periods = [sender.frames(STATUS, status_signals(Status(0.3, 0.0, 0.0, False, False, False, False)))
               for _ in range(5)]  # fmt: skip
    ecu = LayoutReceiver(layout, "ecu")
    for frames in (periods[0], periods[3]):  # two periods lost in between
        for frame in frames:
            ecu.receive_all(frame)
    assert ecu.stats.lost_frames == 4  # two of the state message, two of the reference message
    etb = LayoutReceiver(layout, "etb")
    own = periods[4][-1]
    etb.note_sent(own)
    assert etb.receive_all(own)[0].reason == "own_echo"
    assert etb.receive_all(own)[0].reason == "own_foreign" and etb.stats.foreign_own_frames == {"ThrottleStateFD": 1}


def test_the_ecu_answers_on_the_layout_with_its_command_only() -> None:
    _, ctl = case("case1")
    layout = _layout("firmware_a")
    node = ControllerNode(ctl, load_contract(), layout=layout)
    _, frames = _status_frames("firmware_a", 0.4)
    replies = node.on_batch(frames)
    assert [hex(f.arbitration_id) for f in replies] == ["0xa0"]  # ECU_ThrottleCmd only: no diagnostics of ours
    etb = LayoutReceiver(layout, "etb")
    [good] = etb.receive_all(replies[0])
    assert good.accepted and good.message == COMMAND and good.values["Enable"] == 0.0  # no target yet: safe


@pytest.mark.parametrize("name", SHIPPED)
def test_report_on_a_mapped_log_gives_the_runs_metrics(tmp_path: Path, name: str) -> None:
    """The same scenario, on the built-in contract and on the layout: the two logs' reports agree.

    The loops differ by the layouts' resolution only (firmware_a's angle step is 7.9e-5 rad,
    fd_b's 1.7e-4 rad, the contract's 1e-4 rad), and firmware_a sends the applied voltage on
    one page of two, so its log sees that voltage a period late half of the time.
    """
    scenario = str(ROOT / "scenarios" / "case1.yaml")
    outs = {}
    for layout in (None, name):
        out = tmp_path / f"run-{layout}"
        argv = ["run", scenario, "--out", str(out), "--quiet", "--no-plot"]
        assert hil_main([*argv, *(["--mapping", str(MAPPINGS / f"{layout}.yaml")] if layout else [])]) == 0
        rep = tmp_path / f"report-{layout}"
        argv = ["report", str(out / "bus.log"), "--scenario", scenario, "--out", str(rep), "--quiet", "--no-plot"]
        assert hil_main([*argv, *(["--mapping", str(MAPPINGS / f"{layout}.yaml")] if layout else [])]) == 0
        outs[layout] = json.loads((rep / "report.json").read_text())
    builtin, mapped = outs[None], outs[name]
    assert mapped["verdict"] == builtin["verdict"] == "pass"
    assert mapped["rows"] == builtin["rows"] == 1001
    a, b = builtin["metrics"], mapped["metrics"]
    assert abs(a["settling_time_s"] - b["settling_time_s"]) <= 2e-3
    for key in ("max_abs_error_rad", "final_abs_error_rad", "min_margin_to_bounds_rad"):
        assert abs(a[key] - b[key]) <= 1e-3, key
    assert abs(a["overshoot_pct"] - b["overshoot_pct"]) <= 0.5
    assert b["voltage"]["rms_v"] == pytest.approx(a["voltage"]["rms_v"], rel=0.05)
    assert mapped["receive"]["rejected"] == {} and sum(mapped["receive"]["accepted"].values()) == mapped["frames"]
    assert mapped["layout"]["mapping"].endswith(f"{name}.yaml")


def test_report_counts_what_the_layouts_checks_reject(tmp_path: Path) -> None:
    scenario = str(ROOT / "scenarios" / "case1.yaml")
    mapping = str(MAPPINGS / "firmware_a.yaml")
    out = tmp_path / "run"
    assert hil_main(["run", scenario, "--mapping", mapping, "--out", str(out), "--quiet", "--no-plot"]) == 0
    lines = (out / "bus.log").read_text().splitlines()
    index = next(i for i, line in enumerate(lines) if " 1A0#" in line and i > 100)
    head, payload = lines[index].rsplit("#", 1)
    lines[index] = f"{head}#{'%02X' % (int(payload[:2], 16) ^ 0x10)}{payload[2:]}"  # a flipped bit
    (tmp_path / "bad.log").write_text("\n".join(lines) + "\n")
    rep = tmp_path / "rep"
    argv = ["report", str(tmp_path / "bad.log"), "--mapping", mapping, "--out", str(rep), "--quiet", "--no-plot"]
    assert hil_main(argv) == 0  # the throttle's frame, not the ECU's: said, not held against the ECU
    report = json.loads((rep / "report.json").read_text())
    assert report["receive"]["rejected"] == {"ETB_Position:crc": 1} and report["rows"] == 1000  # that status lost
    assert "not the ECU's: 1 (1 ETB_Position:crc)" in report["checks"]["rejected_frames"]["message"]
    # The answers of the lost status's period fall in the one before it: the gap in the counter excuses it.
    assert report["checks"]["extra_commands"]["passed"] and report["ecu_answers"]["rig_spoiled_periods"] >= 1


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", *argv]
    return subprocess.run(command, check=False, capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_a_bus_fault_on_a_mapped_layout_is_refused_in_one_line(tmp_path: Path) -> None:
    scenario = tmp_path / "faulty.yaml"
    scenario.write_text((ROOT / "scenarios" / "case1.yaml").read_text() + "\nfaults:\n  - {kind: stop_publishing, "
                        "target: ETC_Status, start_s: 0.2, duration_s: 0.1}\n")  # fmt: skip
    done = _cli("hil", "run", str(scenario), "--mapping", str(MAPPINGS / "firmware_a.yaml"), "--out",
                str(tmp_path / "o"))  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "faults[0]" in done.stderr and "firmware_a" in done.stderr
    assert not (tmp_path / "o").exists()


def test_the_reference_ecu_refuses_a_layout_without_what_its_law_reads(tmp_path: Path) -> None:
    mapping = tmp_path / "angle_only.yaml"
    mapping.write_text(f"dbc: {MAPPINGS / 'fd_b.dbc'}\nmessages:\n  ThrottleStateFD:\n    signals:\n"
                       "      AngleDeg: {quantity: angle_rad, conversion: {kind: linear, scale: 57.29577951308232}}\n"
                       "  MotorCommandFD:\n    signals:\n      VoltageCmd: voltage_request_v\n")  # fmt: skip
    assert load_layout(mapping, "etb") is not None  # enough for the throttle body
    done = _cli("controller", str(ROOT / "scenarios" / "case1.yaml"), "--mapping", str(mapping), "-i",
                "udp_multicast")  # fmt: skip
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "rate_rad_s" in done.stderr


@pytest.mark.parametrize("name", SHIPPED)
def test_two_processes_close_the_loop_on_a_layout_over_udp_multicast(tmp_path: Path, name: str) -> None:
    """etcs-hil run on a bus between processes: the child etcs-controller gets the layout too."""
    out = tmp_path / "out"
    done = _cli("hil", "run", str(ROOT / "scenarios" / "case1.yaml"), "-i", "udp_multicast", "--mapping",
                str(MAPPINGS / f"{name}.yaml"), "--out", str(out), "--quiet", "--no-plot")  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "report.json").read_text())
    ecu = report["controller_node"]
    assert ecu["statuses"] == ecu["commands"] >= 1000 and ecu["receive"]["rejected"] == {}  # and the final status
    assert report["bus"]["emulator_receive"]["rejected"] == {}
    assert report["layout"]["mapping"].endswith(f"{name}.yaml")
    ids = {frame.arbitration_id for frame in _frames(out / "bus.log")}
    assert ids == {m.frame_id for m in _layout(name).messages}


def test_every_quantity_of_a_contract_message_has_a_signal_in_the_builtin_mapping() -> None:
    """The built-in mapping names every quantity the layouts hand on, so nothing is handed on unnamed."""
    builtin = load_mapping(MAPPINGS / "etcs.yaml")
    carried = {b.quantity for m in builtin.messages for b in m.bindings}
    assert carried == set(QUANTITIES)


@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_the_generated_payload_codec_is_cantools_on_every_shipped_message(data: st.DataObject) -> None:
    """Layout messages go through generated code (not multiplexed ones): bit for bit what cantools encodes."""
    from dbc.codec import signal_range
    from dbc.mapping import payload_codec_of

    for name in ("firmware_a", "fd_b", "etcs"):
        for mapped in load_mapping(MAPPINGS / f"{name}.yaml").messages:
            codec = payload_codec_of(mapped.message)
            if codec is None:
                assert mapped.message.is_multiplexed()
                continue
            signals = {}
            for signal in mapped.message.signals:
                low, high = signal_range(signal)
                raw = data.draw(st.integers(0, (1 << signal.length) - 1) if not signal.is_signed else
                                st.integers(-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1))  # fmt: skip
                value = raw * signal.scale + signal.offset
                signals[signal.name] = min(max(value, low), high)
            expected = mapped.message.encode(signals, scaling=True, padding=False, strict=False)
            payload = codec.encode(signals, 0)
            assert bytes(payload) == expected, mapped.name
            assert codec.decode(payload) == mapped.message.decode(expected, decode_choices=False)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_second_rig_or_ecu_on_a_mapped_bus_is_told_by_its_counters(name: str) -> None:
    """As on the built-in bus: a run of another node's frames with following counters is a second sender."""
    layout = _layout(name)
    status = status_signals(Status(0.3, 0.0, 0.0, False, False, False, False))
    other_rig = LayoutSender(layout, "etb", 1e-3)
    ours = LayoutReceiver(layout, "etb")  # our emulator's receiver, seeing the other rig's frames
    for _ in range(4):
        for frame in other_rig.frames(STATUS, status):
            ours.receive_all(frame)
    assert ours.stats.second_sender and "another node sends" in ours.stats.second_sender_line("emulator")
    rig_a, rig_b = LayoutSender(layout, "etb", 1e-3), LayoutSender(layout, "etb", 1e-3)
    for _ in range(3):  # b starts 3 frames later: its counters interleave with a's
        rig_b.frames(STATUS, status)
    ecu = LayoutReceiver(layout, "ecu")
    for _ in range(6):
        for frame in (*rig_a.frames(STATUS, status), *rig_b.frames(STATUS, status)):
            ecu.receive_all(frame)
    assert ecu.stats.second_sender and "two nodes send" in ecu.stats.second_sender_line("controller")
    single = LayoutReceiver(layout, "ecu")
    for _ in range(40):
        for frame in rig_a.frames(STATUS, status):
            single.receive_all(frame)
    assert not single.stats.second_sender
