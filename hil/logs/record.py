"""Write every frame seen on a bus to a log, as a third node beside the rig (``etcs-hil record``).

The recorder of a containerised rig (the emulator and the ECU in containers of their own, on
``udp_multicast`` or ``vcan0``): it sees the bus as ``candump`` does, from outside both nodes,
and its log is what ``etcs-hil report`` judges. It stops when the bus has been silent for
``--idle-timeout`` once frames have come (the run is over), or on SIGINT/SIGTERM; the log is
flushed and closed in every case, so a ``docker stop`` loses nothing already received.
python-can's writer is chosen by the log's suffix, as for ``--log``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can

    from etcs_common.heartbeat import Heartbeat

#: Longest single wait for a frame: a signal, the idle and the start timeout are noticed this soon.
POLL_S = 0.05


@dataclass(frozen=True)
class Recording:
    frames: int
    seconds: float  # from the first frame to the last
    ended_by: str  # "idle", "start_timeout", "stop"


def record(
    bus: can.BusABC,
    on_frame: Callable[[can.Message], None],
    stop: threading.Event,
    *,
    idle_timeout_s: float | None,
    start_timeout_s: float | None,
    heartbeat: Heartbeat | None = None,
) -> Recording:
    """Hand every frame received on ``bus`` to ``on_frame`` until silence, the start timeout or ``stop``."""
    monotonic = time.monotonic
    started = monotonic()
    first = last = None
    frames = 0
    ended_by = "stop"
    while not stop.is_set():
        if heartbeat is not None:
            heartbeat.beat()
        msg = bus.recv(timeout=POLL_S)
        now = monotonic()
        if msg is None:
            if last is None:
                if start_timeout_s is not None and now - started > start_timeout_s:
                    ended_by = "start_timeout"
                    break
            elif idle_timeout_s is not None and now - last > idle_timeout_s:
                ended_by = "idle"
                break
            continue
        on_frame(msg)
        frames += 1
        if first is None:
            first = now
        last = now
    return Recording(frames, (last - first) if first is not None and last is not None else 0.0, ended_by)
