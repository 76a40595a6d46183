"""The in-process bus ``etcs_local``: python-can ``virtual``'s semantics, its own copies, and lock-step runs
byte-identical to the same runs over ``virtual``."""

from __future__ import annotations

import importlib.metadata
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.params import load_controller_params
from dbc.contract import Contract
from emulator.scenario import load_scenario
from hil.rig import localbus
from hil.rig.closed_loop import run_virtual
from hil.rig.localbus import INTERFACE, LocalBus
from tests.conftest import SCENARIOS

#: Fields of a received frame that are the sender's (the bus sets timestamp, channel and is_rx).
CONTENT = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "is_fd",
           "bitrate_switch", "error_state_indicator")  # fmt: skip


@pytest.fixture(autouse=True)
def no_leaked_local_buses() -> Iterator[None]:
    """Every test must shut down the local buses it opened."""
    before = set(localbus._channels)
    yield
    leaked = {name: len(ch.buses) for name, ch in localbus._channels.items() if name not in before}
    assert not leaked, f"local buses left open: {leaked}"


def open_buses(interface: str, channel: str, count: int, **kwargs: Any) -> list[Any]:
    return [can.Bus(interface=interface, channel=channel, ignore_config=True, **kwargs) for _ in range(count)]


def shut(buses: list[can.BusABC]) -> None:
    for bus in buses:
        bus.shutdown()


def frame(arbitration_id: int, data: bytes = b"\x01\x02", *, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended)


def drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(0.0)) is not None:
        out.append(msg)
    return out


def drain_all(bus: can.BusABC) -> list[can.Message]:
    """Every queued frame that passes the filters (``virtual``'s ``recv(0.0)`` gives None on a filtered one)."""
    if isinstance(bus, LocalBus):
        return drain(bus)
    out = []
    while not bus.queue.empty():  # type: ignore[attr-defined]
        if (msg := bus.recv(0.0)) is not None:
            out.append(msg)
    return out


def content(msg: can.Message) -> tuple[object, ...]:
    return tuple(getattr(msg, name) for name in CONTENT)


def test_python_can_opens_it_through_its_entry_point() -> None:
    points = {ep.name: ep.value for ep in importlib.metadata.entry_points(group="can.interface")}
    assert points.get(INTERFACE) == "hil.rig.localbus:LocalBus", "reinstall the project: pip install -e ."
    bus = can.Bus(interface=INTERFACE, channel="entry-point", ignore_config=True)
    try:
        assert isinstance(bus, LocalBus)
        assert INTERFACE in can.VALID_INTERFACES
    finally:
        bus.shutdown()


def test_frames_reach_every_other_bus_of_the_channel_in_order_not_the_sender() -> None:
    a, b, c = buses = open_buses(INTERFACE, "order", 3)
    try:
        from_a = [frame(0x100 + i, bytes([i] * (i % 9))) for i in range(20)]
        for msg in from_a:
            a.send(msg)
        c.send(frame(0x7FF))
        assert [content(m) for m in drain(a)] == [content(frame(0x7FF))]
        assert [content(m) for m in drain(b)] == [content(m) for m in [*from_a, frame(0x7FF)]]
        assert [content(m) for m in drain(c)] == [content(m) for m in from_a]
    finally:
        shut(buses)


def test_a_received_frame_is_the_receivers_own() -> None:
    a, b, c = buses = open_buses(INTERFACE, "own", 3)
    try:
        sent = frame(0x110, bytes(range(8)))
        sent.timestamp = 123.0
        a.send(sent)
        sent.data[0] = 0xEE  # a sender reusing its message must not change what is queued
        on_b, on_c = b.recv(0.0), c.recv(0.0)
        assert on_b is not None and on_c is not None
        assert on_b is not sent and on_b is not on_c and on_b.data is not on_c.data
        assert on_b.data == bytes(range(8)) and sent.timestamp == 123.0
        on_b.timestamp, on_b.channel, on_b.data[1] = 0.0, None, 0xFF  # what the emulator and its log do
        assert on_c.channel == "own" and on_c.data == bytes(range(8)) and on_c.timestamp != 0.0
        assert on_c.is_rx and sent.channel is None  # the sender's message is left alone
    finally:
        shut(buses)


def test_the_copy_covers_every_field_of_a_message() -> None:
    """A field python-can adds to ``can.Message`` must be copied too (the copy bypasses ``__init__``)."""
    original = can.Message(
        timestamp=5.0, arbitration_id=0x1ABCDE, is_extended_id=True, is_remote_frame=False, is_error_frame=False,
        channel="x", dlc=12, data=bytes(range(12)), is_fd=True, is_rx=False, bitrate_switch=True,
        error_state_indicator=True,
    )  # fmt: skip
    copy = localbus._received_copy(original, 7.0, "ch", True)
    for name in can.Message.__slots__:
        if name == "__weakref__":
            continue
        value = getattr(copy, name)  # an unset slot raises AttributeError
        expected = {"timestamp": 7.0, "channel": "ch", "is_rx": True}.get(name, getattr(original, name))
        assert value == expected, name
    assert copy.equals(original, timestamp_delta=None, check_channel=False, check_direction=False)


def test_receive_own_messages_and_preserve_timestamps() -> None:
    a, b = buses = [
        can.Bus(interface=INTERFACE, channel="own-msgs", receive_own_messages=True, preserve_timestamps=True),
        can.Bus(interface=INTERFACE, channel="own-msgs"),
    ]
    try:
        msg = frame(0x10)
        msg.timestamp = 42.5
        a.send(msg)
        mine, theirs = a.recv(0.0), b.recv(0.0)
        assert mine is not None and theirs is not None
        assert not mine.is_rx and theirs.is_rx and mine.timestamp == theirs.timestamp == 42.5
    finally:
        shut(buses)


def test_send_stamps_wall_time() -> None:
    a, b = buses = open_buses(INTERFACE, "stamp", 2)
    try:
        before = time.time()
        a.send(frame(0x10))
        after = time.time()
        got = b.recv(0.0)
        assert got is not None and before <= got.timestamp <= after
    finally:
        shut(buses)


def test_filters_select_by_id_mask_and_extended_flag() -> None:
    a, b = buses = open_buses(INTERFACE, "filters", 2)
    try:
        b.set_filters(
            [{"can_id": 0x110, "can_mask": 0x7F0, "extended": False}, {"can_id": 0x1000, "can_mask": 0x1FFFFFFF}]
        )
        for msg in (
            frame(0x110),
            frame(0x11F),
            frame(0x120),
            frame(0x110, extended=True),
            frame(0x1000, extended=True),
        ):
            a.send(msg)
        got = [(m.arbitration_id, m.is_extended_id) for m in drain(b)]
        assert got == [(0x110, False), (0x11F, False), (0x1000, True)]
        b.set_filters(None)
        a.send(frame(0x120))
        assert [m.arbitration_id for m in drain(b)] == [0x120]
        b.set_filters([{"can_id": 0x120, "can_mask": 0x7FF}])  # new filters: no verdict of the old ones kept
        a.send(frame(0x110))
        a.send(frame(0x120))
        assert [m.arbitration_id for m in drain(b)] == [0x120]
    finally:
        shut(buses)


def test_recv_skips_filtered_frames_without_waiting() -> None:
    """A non-matching frame at the head of the queue is dropped, and ``recv(0.0)`` returns the match behind it."""
    a, b = buses = open_buses(INTERFACE, "skip", 2)
    try:
        b.set_filters([{"can_id": 0x0F0, "can_mask": 0x7FF}])
        for arbitration_id in (0x110, 0x111, 0x0F0):
            a.send(frame(arbitration_id))
        got = b.recv(0.0)
        assert got is not None and got.arbitration_id == 0x0F0 and b.recv(0.0) is None
        a.send(frame(0x110))
        assert b.recv(0.01) is None  # only a filtered frame came: the timeout runs out
    finally:
        shut(buses)


def test_python_can_detects_the_channels_in_use() -> None:
    buses = open_buses(INTERFACE, "detect-me", 1)
    try:
        configs = can.detect_available_configs(interfaces=[INTERFACE])
        assert {"interface": INTERFACE, "channel": "detect-me"} in configs and len(configs) >= 2
    finally:
        shut(buses)


def test_channels_are_isolated() -> None:
    a1, b1 = one = open_buses(INTERFACE, "iso-1", 2)
    a2, b2 = two = open_buses(INTERFACE, "iso-2", 2)
    virtual = open_buses("virtual", "iso-1", 1)  # another interface's channel of the same name
    try:
        a1.send(frame(0x1))
        a2.send(frame(0x2))
        assert [m.arbitration_id for m in drain(b1)] == [0x1]
        assert [m.arbitration_id for m in drain(b2)] == [0x2]
        assert drain(virtual[0]) == []
    finally:
        shut(one + two + virtual)


def test_recv_timeout_returns_none_and_a_send_wakes_a_blocked_recv() -> None:
    a, b = buses = open_buses(INTERFACE, "timeout", 2)
    try:
        assert b.recv(0.0) is None
        assert b.recv(0.02) is None
        got: list[can.Message | None] = []
        reader = threading.Thread(target=lambda: got.append(b.recv(30.0)))
        reader.start()
        while not b._waiting:  # the reader is blocked: the frame must wake it, not the 30 s timeout
            time.sleep(0.001)
        a.send(frame(0x55))
        reader.join(30.0)
        assert not reader.is_alive() and got and got[0] is not None and got[0].arbitration_id == 0x55
    finally:
        shut(buses)


def test_shutdown_leaves_the_channel_and_wakes_a_blocked_reader() -> None:
    a, b, c = open_buses(INTERFACE, "shutdown", 3)
    errors: list[BaseException] = []

    def read() -> None:
        try:
            c.recv(None)
        except can.CanOperationError as exc:
            errors.append(exc)

    reader = threading.Thread(target=read)
    reader.start()
    while not c._waiting:
        time.sleep(0.001)
    c.shutdown()
    reader.join(30.0)
    assert not reader.is_alive() and errors
    b.shutdown()
    b.shutdown()  # twice is harmless
    with pytest.raises(can.CanOperationError):
        b.send(frame(0x1))
    with pytest.raises(can.CanOperationError):
        b.recv(0.0)
    a.send(frame(0x1))  # nobody left to receive: not an error
    assert "shutdown" in localbus._channels
    a.shutdown()
    assert "shutdown" not in localbus._channels


def test_a_bounded_queue_drops_its_oldest_frame() -> None:
    a, b = buses = [
        can.Bus(interface=INTERFACE, channel="bounded"),
        can.Bus(interface=INTERFACE, channel="bounded", rx_queue_size=3),
    ]
    try:
        for i in range(5):
            a.send(frame(i))
        assert [m.arbitration_id for m in drain(b)] == [2, 3, 4]
    finally:
        shut(buses)


#: A drawn bus session: (sender index, arbitration id, extended, payload) in send order.
SESSION = st.lists(
    st.tuples(st.integers(0, 2), st.integers(0, 0x7FF), st.booleans(), st.binary(max_size=8)), max_size=30
)


@settings(max_examples=60, deadline=None)
@given(
    session=SESSION,
    receive_own=st.booleans(),
    mask=st.sampled_from([None, 0x7F0, 0x700, 0x7FF]),
    reads_between=st.integers(0, 5),
)
def test_what_each_bus_receives_is_what_virtual_delivers(
    session: list[tuple[int, int, bool, bytes]], receive_own: bool, mask: int | None, reads_between: int
) -> None:
    """The same drawn sends, filters and reads on ``virtual`` and on ``etcs_local``: the same frames reach the same
    bus objects in the same order, with the same direction and channel."""
    received: dict[str, list[list[tuple[object, ...]]]] = {}
    for interface in ("virtual", INTERFACE):
        buses = open_buses(interface, f"prop-{uuid.uuid4().hex[:6]}", 3, receive_own_messages=receive_own)
        try:
            if mask is not None:
                buses[2].set_filters([{"can_id": 0x110, "can_mask": mask}])
            per_bus: list[list[tuple[object, ...]]] = [[], [], []]
            for step, (sender, arbitration_id, extended, data) in enumerate(session):
                buses[sender].send(frame(arbitration_id, data, extended=extended))
                if reads_between and step % reads_between == 0:  # interleave reads with sends
                    for i, bus in enumerate(buses):
                        per_bus[i] += [(*content(m), m.is_rx, m.channel == bus.channel_id) for m in drain_all(bus)]
            for i, bus in enumerate(buses):
                per_bus[i] += [(*content(m), m.is_rx, m.channel == bus.channel_id) for m in drain_all(bus)]
            received[interface] = per_bus
        finally:
            shut(buses)
    assert received[INTERFACE] == received["virtual"]


@pytest.mark.parametrize(
    ("scenario_file", "seconds"),
    [("case1.yaml", 0.4), ("case2.yaml", 0.3), ("faults/status_counter_freeze.yaml", 0.5),
     ("faults/tps_disagreement.yaml", 0.55), ("realistic/case3.yaml", 0.3)],
)  # fmt: skip
def test_a_lockstep_run_is_byte_identical_to_the_same_run_over_virtual(
    scenario_file: str, seconds: float, contract: Contract, tmp_path: Path
) -> None:
    path = SCENARIOS / scenario_file
    scenario = replace(load_scenario(path), duration_s=seconds)
    params = load_controller_params(path)
    outputs = {}
    for interface in ("virtual", INTERFACE):
        log = tmp_path / f"{interface}.log"
        run = run_virtual(scenario, params, contract, "lockstep", log_path=log, interface=interface)
        run.emulator.trace.write_csv(tmp_path / f"{interface}.csv")
        outputs[interface] = ((tmp_path / f"{interface}.csv").read_bytes(), log.read_bytes(), run.controller)
        assert run.emulator.completed and run.emulator.frames_sent > 0
    assert outputs[INTERFACE][0] == outputs["virtual"][0]  # the trace, byte for byte
    assert outputs[INTERFACE][1] == outputs["virtual"][1]  # the candump bus log, byte for byte
    assert outputs[INTERFACE][2] == outputs["virtual"][2]  # what the controller counted


def test_run_virtual_refuses_an_interface_that_leaves_the_process(contract: Contract) -> None:
    path = SCENARIOS / "case1.yaml"
    with pytest.raises(ValueError, match="in-process"):
        run_virtual(load_scenario(path), load_controller_params(path), contract, "lockstep", interface="socketcan")


def test_the_local_bus_is_one_of_the_buses_that_stay_inside_a_process() -> None:
    """The CLI refuses a lone node on these and runs `run` in one process on them: the list must name it."""
    from etcs_common.cli import IN_PROCESS_INTERFACES
    from hil.rig.localbus import INTERFACE

    assert INTERFACE in IN_PROCESS_INTERFACES
