"""Sending on a bus whose transmit queue can be full: retry briefly, then drop and count, never crash the run.

A burst on a loaded bus fills the transmit queue: SocketCAN refuses a frame with ENOBUFS
("No buffer space available"), an adapter's driver with an error of its own; python-can
raises :class:`can.CanOperationError` for either. A node that let that end its process
would turn one busy millisecond into a dead rig (and a traceback). Instead the frame is
tried again for a small part of a period and then dropped, as a real bus loses a frame:
the receiver sees the counter gap and its watchdog does the rest. Only a bus that refuses
every frame for long is an error: :class:`BusSendError`, one line.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from etcs_common.errors import EtcsError

#: How long one frame is retried [s]: a 1 kHz period; a vcan queue drains in microseconds, an
#: adapter at 500 kbit/s sends a frame in a quarter of a millisecond.
DEFAULT_BUDGET_S = 0.001
#: Pause between tries [s].
DEFAULT_PAUSE_S = 0.0001
#: How long every frame must be refused before the bus counts as gone [s].
DEFAULT_GONE_AFTER_S = 2.0


class BusSendError(EtcsError):
    """The bus refused every frame for long: it is down, unplugged, or its queue never drains."""


@dataclass
class PatientSender:
    """``bus.send`` that rides out a full transmit queue: ``True`` when the frame went out, ``False`` when dropped.

    Each frame is tried for up to ``budget_s``; a frame still refused then is dropped and
    counted. Once every frame has been refused for ``gone_after_s``, :class:`BusSendError`
    names the bus's last error.
    ``clock`` and ``sleep`` are injectable for tests.
    """

    bus: Any
    budget_s: float = DEFAULT_BUDGET_S
    pause_s: float = DEFAULT_PAUSE_S
    gone_after_s: float = DEFAULT_GONE_AFTER_S
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    sent: int = 0
    retried: int = 0
    dropped: int = 0
    dropped_in_a_row: int = 0
    last_error: str | None = None
    _refused_since: float | None = field(default=None, repr=False)
    _refusals: tuple[type[BaseException], ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        import can

        self._refusals = (can.CanOperationError, OSError)

    def __call__(self, msg: Any) -> bool:
        deadline: float | None = None
        while True:
            try:
                self.bus.send(msg)
            except self._refusals as exc:
                self.last_error = " ".join(str(exc).split())[:200] or type(exc).__name__
                now = self.clock()
                deadline = now + self.budget_s if deadline is None else deadline
                if now < deadline:
                    self.retried += 1
                    self.sleep(self.pause_s)
                    continue
                return self._drop(now)
            self.sent += 1
            if self.dropped_in_a_row:  # _refused_since is set only with a drop
                self.dropped_in_a_row = 0
                self._refused_since = None
            return True

    def _drop(self, now: float) -> bool:
        self.dropped += 1
        self.dropped_in_a_row += 1
        if self._refused_since is None:
            self._refused_since = now - self.budget_s
        if now - self._refused_since >= self.gone_after_s:
            raise BusSendError(
                f"the bus refused every frame for {now - self._refused_since:.1f} s ({self.dropped_in_a_row} in a row, "
                f"{self.dropped} in all): {self.last_error}"
            )
        return False

    def as_dict(self) -> dict[str, Any]:
        return {"sent": self.sent, "retried": self.retried, "dropped": self.dropped, "last_error": self.last_error}
