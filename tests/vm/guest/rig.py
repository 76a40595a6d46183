"""The test's own eyes and hands on vcan0: a status watcher and hand-made command frames.

Why: some checks have to react to the emulator while it runs (inject a frame, then see
its effect in the next ETC_Status before injecting the next one), which a log read
afterwards cannot do. The watcher is a python-can socket in the test process with a
kernel filter for ETC_Status only, so it costs the emulated CPU little; frames for
``cansend`` are laid out by the DBC (cantools) and protected with the contract's CRC,
then deliberately broken where a test needs it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import can
from canproc import CHANNEL, ProcessFailedError

from dbc.contract import COMMAND, STATUS, Contract, frame_crc


@dataclasses.dataclass(frozen=True)
class Status:
    """One ETC_Status as received: kernel receive time and decoded signals."""

    timestamp: float
    values: dict[str, float]

    def __getitem__(self, name: str) -> float:
        return self.values[name]


class StatusWatcher:
    """ETC_Status frames on vcan0, checked (CRC, counter) and decoded with our contract."""

    def __init__(self, contract: Contract) -> None:
        status_id = contract.message(STATUS).frame_id
        self.bus = can.Bus(
            interface="socketcan", channel=CHANNEL, ignore_config=True,
            can_filters=[{"can_id": status_id, "can_mask": 0x7FF, "extended": False}],
        )  # fmt: skip
        self.receiver = contract.receiver((STATUS,))
        self.seen: list[Status] = []

    def next(self, timeout_s: float = 10.0) -> Status:
        """The next good status; ProcessFailedError after ``timeout_s`` of silence."""
        while True:
            msg = self.bus.recv(timeout=timeout_s)
            if msg is None:
                raise ProcessFailedError(f"no ETC_Status within {timeout_s:g} s (after {len(self.seen)} statuses)")
            received = self.receiver.receive(msg)
            if received.accepted and received.values is not None:
                status = Status(msg.timestamp, received.values)
                self.seen.append(status)
                return status

    def drain(self) -> Status | None:
        """Read what is queued (without waiting): the next status is then a fresh one."""
        latest = None
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            received = self.receiver.receive(msg)
            if received.accepted and received.values is not None:
                latest = Status(msg.timestamp, received.values)
                self.seen.append(latest)
        return latest

    def wait_for(self, condition: Callable[[Status], bool], *, within: int, what: str) -> Status:
        """The first status (of at most ``within``) meeting ``condition``."""
        for _ in range(within):
            status = self.next()
            if condition(status):
                return status
        last = self.seen[-1].values if self.seen else {}
        raise ProcessFailedError(f"{what}: not within {within} statuses; the last one was {last}")

    def wait_for_run(self, condition: Callable[[Status], bool], *, count: int, within: int, what: str) -> Status:
        """The status ending the first ``count`` consecutive ones meeting ``condition``."""
        streak = 0
        for _ in range(within):
            status = self.next()
            streak = streak + 1 if condition(status) else 0
            if streak == count:
                return status
        last = self.seen[-1].values if self.seen else {}
        raise ProcessFailedError(f"{what}: not {count} in a row within {within} statuses; the last one was {last}")

    def close(self) -> None:
        self.bus.shutdown()

    def __enter__(self) -> StatusWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def command_frame(contract: Contract, counter: int, volts: float, *, crc_ok: bool = True, enable: bool = True) -> str:
    """An ETC_Command for ``cansend`` (``0F0#...``), with its own counter and a good or bad CRC."""
    message = contract.message(COMMAND)
    values: dict[str, Any] = {"CRC": 0, "Counter": counter, "Enable": int(enable), "VoltageRequest": volts}
    payload = bytearray(message.encode(values, strict=True))
    payload[0] = frame_crc(message.frame_id, payload) ^ (0 if crc_ok else 0x5A)
    return f"{message.frame_id:03X}#{payload.hex().upper()}"
