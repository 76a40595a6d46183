"""A log recorded on a mapped layout, read as the built-in contract's: what ``report --mapping`` judges.

Every frame of the log goes through the layout's receiver as a log reader sees the bus
(:class:`dbc.layout.LayoutReceiver`, role ``monitor``: the throttle body's, the rig's and
the ECU's messages, each checked as declared). The contract messages they complete are
written, with the frame's timestamp, channel and direction, as the contract's frames to a
candump log, which the built-in decoder then reads as it reads any other
(:func:`hil.logs.decode.decode_log`), so the trace, the metrics and the verdict are computed
the one way. The alive counters keep the layout's gaps (a lost frame of the firmware's is a
lost frame here too); a frame the layout's checks reject becomes a contract frame with a
wrong CRC, so it is rejected and counted there as well (the layout's own counts, with its
message names and reasons, are what ``report`` shows). Values go through the contract's
scaling once more (the angle to 1e-4 rad), finer than every shipped layout's own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageWriter

from dbc.contract import (
    ACCEPTED,
    COMMAND,
    COUNTER_MODULO,
    LIMITS,
    REJECTED,
    SENSORS,
    STATUS,
    TARGET,
    Contract,
    FrameEncoder,
)
from dbc.layout import LayoutReceiver
from dbc.mapping import BusMapping
from hil.logs.reader import LogFrames

_CARRIED = (STATUS, SENSORS, TARGET, LIMITS, COMMAND)


@dataclass(frozen=True)
class TranslatedLog:
    """What reading a mapped log gave: the contract's log, and the layout's own counts."""

    path: Path  # the candump log of contract frames
    frames: int  # frames read from the source log
    receive: dict[str, Any]  # the layout receiver's counts (its message names)
    unknown_frames: int  # frames of IDs outside the layout
    malformed_lines: int
    unreadable: str | None


def translate_log(
    source: Path, layout: BusMapping, contract: Contract, target: Path, *, skip_bad: bool = False,
    stop: Callable[[], bool] | None = None,
) -> TranslatedLog:
    """Write ``source``'s frames of ``layout`` as contract frames to ``target`` (a candump ``.log``).

    ``stop``: asked while reading (see :class:`hil.logs.reader.LogFrames`); True ends the read there.
    """
    from etcs_common.errors import ConfigError

    translator = LayoutTranslator(layout, contract)
    log = LogFrames(source, stop=stop)
    writer: MessageWriter = can.Logger(str(target))
    try:
        for msg in log:
            for frame in translator.translate(msg):
                writer.on_message_received(frame)
    finally:
        writer.stop()
        log.close()
    problem = log.summary()
    if problem is not None and not skip_bad and not log.stopped_by_request:
        raise ConfigError([f"{source}: {problem} (--skip-bad keeps what could be read)"])
    return TranslatedLog(target, log.frames, translator.receive(), translator.unknown_frames, log.malformed, problem)


class LayoutTranslator:
    """A mapped layout's frames as the contract's, one frame at a time: :func:`translate_log` and the live monitor."""

    def __init__(self, layout: BusMapping, contract: Contract) -> None:
        self.receiver = LayoutReceiver(layout, "monitor")
        self.encoders = {name: FrameEncoder(contract.message(name)) for name in _CARRIED}

    def translate(self, msg: can.Message) -> list[can.Message]:
        """The contract frames ``msg`` completes (none, one or several), stamped with its time and channel."""
        out: list[can.Message] = []
        _translate(msg, self.receiver, self.encoders, out.append)
        return out

    def receive(self) -> dict[str, Any]:
        """The layout receiver's counts, by its message names."""
        stats = self.receiver.stats
        return {"accepted": dict(sorted(stats.accepted.items())), "rejected": dict(sorted(stats.rejected.items())),
                "lost_frames": stats.lost_frames}  # fmt: skip

    @property
    def unknown_frames(self) -> int:
        return self.receiver.stats.unknown_id


def _translate(
    msg: can.Message, receiver: LayoutReceiver, encoders: dict[str, FrameEncoder], write: Callable[[can.Message], None]
) -> None:
    lost_before = receiver.stats.lost_frames
    results = receiver.receive_all(msg)
    lost = receiver.stats.lost_frames - lost_before
    for received in results:
        name = received.message
        if name not in encoders or received.outcome not in (ACCEPTED, REJECTED):
            continue
        encoder = encoders[name]
        if lost:  # the layout's counter jumped: the contract's jumps as far
            encoder.counter = (encoder.counter + lost) % COUNTER_MODULO
            lost = 0
        frame = encoder.encode(received.values or {}, timestamp=msg.timestamp)
        if not received.accepted:
            frame.data[0] ^= 0xFF  # rejected by the layout's checks: rejected by the contract's CRC too
        frame.channel = msg.channel
        frame.is_rx = msg.is_rx
        write(frame)
