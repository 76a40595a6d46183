"""A full transmit queue costs a frame, never the run: retried, dropped and counted; a dead bus ends it in one line."""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest

from controller.node import ControllerNode, serve
from dbc.contract import Contract
from emulator.runner import run_emulator
from etcs_common.errors import EXIT_BAD_INPUT
from etcs_common.sending import DEFAULT_GONE_AFTER_S, BusSendError, PatientSender
from tests.conftest import case

ENOBUFS = "Failed to transmit: [Errno 105] No buffer space available"


class RefusingBus(can.BusABC):
    """A real python-can virtual bus whose ``send`` refuses some frames first, as a full SocketCAN queue does.

    ``refusals(n)``: how many times the n-th frame (from 0) is refused before it goes out (inf: never).
    """

    def __init__(self, channel: str, refusals: Callable[[int], float], **kwargs: Any) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        self._refusals = refusals
        self._current: can.Message | None = None
        self._frame, self._refused = -1, 0
        self.channel_info = f"refusing {channel}"
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg is not self._current:  # a new frame (the sender tries the same object again)
            self._current, self._frame, self._refused = msg, self._frame + 1, 0
        if self._refused < self._refusals(self._frame):
            self._refused += 1
            raise can.CanOperationError(ENOBUFS)
        self._inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._inner.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


def _frame(n: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + n, data=bytes([n]), is_extended_id=False)


@dataclasses.dataclass
class FakeTime:
    now: float = 0.0

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def test_a_refused_frame_is_tried_again_and_goes_out() -> None:
    channel = f"send-{uuid.uuid4().hex[:8]}"
    bus, peer = RefusingBus(channel, lambda n: 3 if n == 1 else 0), can.Bus(interface="virtual", channel=channel)
    fake = FakeTime()  # the machine's own sleeps may be late: the budget is counted on a clock of the test's
    try:
        send = PatientSender(bus, clock=lambda: fake.now, sleep=fake.sleep)
        assert [send(_frame(n)) for n in range(3)] == [True, True, True]
        assert [peer.recv(1.0).arbitration_id for _ in range(3)] == [0x100, 0x101, 0x102]  # type: ignore[union-attr]
        assert send.as_dict() == {"sent": 3, "retried": 3, "dropped": 0, "last_error": ENOBUFS}
    finally:
        bus.shutdown()
        peer.shutdown()


def test_a_frame_refused_past_its_budget_is_dropped_and_a_bus_that_refuses_all_is_one_line() -> None:
    channel = f"send-{uuid.uuid4().hex[:8]}"
    bus = RefusingBus(channel, lambda n: math.inf if n >= 1 else 0)
    fake = FakeTime()
    try:
        send = PatientSender(bus, budget_s=0.001, pause_s=0.0001, gone_after_s=0.5, clock=lambda: fake.now,
                             sleep=fake.sleep)  # fmt: skip
        assert send(_frame(0)) is True
        assert send(_frame(1)) is False  # within its budget of 1 ms: about 10 tries, then dropped
        assert 9 <= send.retried <= 11 and send.dropped == 1
        with pytest.raises(BusSendError) as raised:
            while True:
                send(_frame(1))
                fake.now += 0.01  # a period between frames
        message = str(raised.value)
        assert "\n" not in message and len(message) < 200, message
        assert message.startswith("the bus refused every frame for 0.5 s") and message.endswith(ENOBUFS), message
        assert 0.5 <= fake.now <= 0.52
    finally:
        bus.shutdown()


def _closed_loop(refusals: Callable[[int], float], tmp_path: Path, contract: Contract) -> tuple[Any, dict[str, Any]]:
    """The emulator on a refusing bus against the reference ECU on the same virtual channel, lock-step."""
    scenario, params = case("case1")
    scenario = dataclasses.replace(scenario, duration_s=0.2)
    channel = f"send-{uuid.uuid4().hex[:8]}"
    emulator_bus = RefusingBus(channel, refusals)
    ecu_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    ecu = ControllerNode(params, contract)
    stop = threading.Event()
    ecu_thread = threading.Thread(target=serve, args=(ecu_bus, ecu, stop), daemon=True)
    ecu_thread.start()
    try:
        result = run_emulator(emulator_bus, scenario, contract, "lockstep", log_path=tmp_path / "bus.log",
                              lockstep_wall_timeout_s=0.05)  # fmt: skip
    finally:
        stop.set()
        ecu_thread.join(5.0)
        emulator_bus.shutdown()
        ecu_bus.shutdown()
    return result, ecu.report()


def test_the_emulator_rides_out_a_full_queue_and_logs_only_what_went_out(tmp_path: Path, contract: Contract) -> None:
    # every 50th frame refused for good (dropped), every 7th refused twice (sent on the third try)
    result, ecu = _closed_loop(lambda n: math.inf if n % 50 == 49 else (2 if n % 7 == 3 else 0), tmp_path, contract)
    assert result.completed and result.abort is None
    send = result.summary()["send"]
    assert send["dropped"] > 0 and send["retried"] >= 2 * (result.frames_sent // 7) - 2, send
    assert send["sent"] == result.frames_sent
    logged = (tmp_path / "bus.log").read_text().splitlines()
    assert len([line for line in logged if line.endswith(" T")]) == result.frames_sent  # dropped frames not logged
    assert ecu["receive"]["lost_frames"] > 0, ecu["receive"]  # the ECU saw the gaps in the counters


def test_a_bus_that_refuses_everything_stops_the_run_with_what_it_recorded(tmp_path: Path, contract: Contract) -> None:
    result, _ = _closed_loop(lambda n: math.inf if n >= 40 else 0, tmp_path, contract)
    assert not result.completed and result.abort is not None
    assert result.abort.exit_code == EXIT_BAD_INPUT
    # The time it names is the wall time of the refusals: at least the 2 s after which the bus counts as gone,
    # and on a loaded machine (a late frame after the 2 s) a little more.
    refused_for = re.match(r"the bus refused every frame for (\d+\.\d) s \(", result.abort.reason)
    assert refused_for is not None and float(refused_for.group(1)) >= DEFAULT_GONE_AFTER_S, result.abort.reason
    assert ENOBUFS in result.abort.reason and "\n" not in result.abort.reason
    assert 10 <= len(result.trace) < 200
