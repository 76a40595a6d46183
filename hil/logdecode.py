"""A CAN log decoded through the contract: per message, the accepted frames as arrays.

This is the interface every command over a log uses (``report``, ``resim``, ``diff``):
:func:`decode_log` reads the log once, checks every frame of the contract as a receiver
would (length, CRC, counter, range), and returns, per message, the accepted frames'
times and physical signal values as numpy arrays.

Times: ``timestamp`` is the log's own; ``t`` is plant time in seconds relative to the
first accepted ETC_Status (see ``DecodedLog.time_base``).

The implementation here is the reference one (python-can's readers and the contract's
:class:`~dbc.contract.FrameReceiver`, frame by frame); the fast path must give the same
result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbc.contract import COMMAND, CONTROLLER_DIAG, FAULT_STATUS, LIMITS, SENSORS, STATUS, TARGET, Contract

#: Every message of the contract a log may carry, decoded.
LOG_MESSAGES = (STATUS, SENSORS, TARGET, LIMITS, COMMAND, CONTROLLER_DIAG, FAULT_STATUS)


@dataclass(frozen=True)
class MessageArrays:
    """The accepted frames of one message: times and physical values, one entry per frame."""

    name: str
    timestamp: np.ndarray  # the log's timestamps [s]
    t: np.ndarray  # plant time relative to the first accepted ETC_Status [s]
    signals: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.timestamp)


@dataclass(frozen=True)
class DecodedLog:
    path: Path
    messages: dict[str, MessageArrays]
    frames: int  # frames read from the file (of every channel and kind)
    receive: dict[str, Any]  # {"accepted": {message: n}, "rejected": {"MESSAGE:reason": n}, "lost_frames": n}
    foreign: dict[str, int] = field(default_factory=dict)  # frames outside the contract, by kind
    channel: str | None = None  # the channel decoded (None: the log names none)
    time_base: str = "log"  # "log": t from the timestamps; "cycle": t = status index x cycle time
    unreadable: str | None = None  # where reading stopped early or what was skipped; None if all read
    malformed_lines: int = 0


def decode_log(path: str | Path, contract: Contract) -> DecodedLog:
    """Decode ``path`` (any format python-can reads, by suffix) frame by frame (reference implementation)."""
    from hil.logtrace import _LogFrames

    path = Path(path)
    receiver = contract.receiver(LOG_MESSAGES)
    columns: dict[str, list[tuple[float, dict[str, float]]]] = {name: [] for name in LOG_MESSAGES}
    log = _LogFrames(path)
    try:
        for msg in log:
            checked = receiver.check(msg)
            if checked is not None:
                name, values = checked
                columns[name].append((msg.timestamp, values))
    finally:
        log.close()
    first_status = columns[STATUS][0][0] if columns[STATUS] else 0.0
    messages = {}
    for name, rows in columns.items():
        signal_names = [s.name for s in contract.message(name).signals]
        stamps = np.array([ts for ts, _ in rows], dtype=float)
        signals = {s: np.array([v[s] for _, v in rows], dtype=float) for s in signal_names}
        messages[name] = MessageArrays(name, stamps, stamps - first_status, signals)
    stats = receiver.stats
    receive = {"accepted": dict(stats.accepted), "rejected": dict(stats.rejected), "lost_frames": stats.lost_frames}
    return DecodedLog(
        path, messages, log.frames, receive, foreign={"unknown_id": stats.unknown_id},
        unreadable=log.summary(), malformed_lines=log.malformed,
    )  # fmt: skip
