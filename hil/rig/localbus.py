"""An in-process CAN bus for python-can, without python-can ``virtual``'s deepcopy per receiver.

Registered as the python-can interface ``etcs_local`` (entry point ``can.interface``), so
``can.Bus(interface="etcs_local", channel="x")`` opens it. The semantics are those of
python-can's ``virtual`` bus: every bus object on a channel receives, in send order, the
frames the others send (its own only with ``receive_own_messages``), stamped with
``time.time()`` at send (or their own timestamp with ``preserve_timestamps``), ``channel``
set to the channel and ``is_rx`` set. Filters (``set_filters``) are applied as frames are
read, before :meth:`can.BusABC.recv` would: a frame that does not match never comes out,
and ``recv(0.0)`` returns the next one that does (``virtual`` returns None when a
non-matching frame heads its queue).

What is copied: each receiver gets its own :class:`can.Message` (its fields assigned
slot by slot, its 0-8 data bytes copied), because receivers mutate what they receive (the
emulator restamps a command with plant time, its log listener clears ``channel``) and a
sender may reuse its message: 0.3-0.4 µs per receiver, against 6.4 µs for ``deepcopy``. The
queue is a :class:`collections.deque` per bus object, appended and popped under the GIL
with no lock; a blocking ``recv`` waits on an event that a sender sets only while someone
waits. One thread reads a bus object at a time, as with python-can's other buses.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from random import randint
from typing import Any

import can
from can import CanOperationError, CanProtocol, Message
from can.typechecking import AutoDetectedConfig, Channel

#: The interface name python-can knows this bus by (``pyproject.toml``'s ``can.interface`` entry point).
INTERFACE = "etcs_local"

_new_message = Message.__new__
#: Identifiers whose filter verdict is remembered (a flood of distinct extended IDs must not grow it).
_MAX_REMEMBERED_IDS = 4096
_LOG = logging.getLogger("can.bus")  # where python-can's BusABC.recv logs what it received


class _Channel:
    """The bus objects open on one channel; ``buses`` is replaced, never changed, so a sender iterates safely."""

    __slots__ = ("buses",)

    def __init__(self) -> None:
        self.buses: tuple[LocalBus, ...] = ()


_channels: dict[Channel, _Channel] = {}
_channels_lock = threading.Lock()


def _received_copy(msg: Message, timestamp: float, channel: Channel, is_rx: bool) -> Message:
    """A receiver's own frame: ``msg``'s fields (its data bytes copied), with the bus's stamp, channel and direction.

    Assigned slot by slot rather than through ``Message.__init__`` (half the cost); a test
    checks that every slot of :class:`can.Message` is covered.
    """
    copy = _new_message(Message)
    copy.timestamp = timestamp
    copy.arbitration_id = msg.arbitration_id
    copy.is_extended_id = msg.is_extended_id
    copy.is_remote_frame = msg.is_remote_frame
    copy.is_error_frame = msg.is_error_frame
    copy.channel = channel
    copy.dlc = msg.dlc
    copy.data = bytearray(msg.data)
    copy.is_fd = msg.is_fd
    copy.is_rx = is_rx
    copy.bitrate_switch = msg.bitrate_switch
    copy.error_state_indicator = msg.error_state_indicator
    return copy


class LocalBus(can.BusABC):
    """One bus object on an in-process channel (any hashable value of python-can's ``Channel`` type names it)."""

    def __init__(
        self,
        channel: Channel = "channel-0",
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        preserve_timestamps: bool = False,
        protocol: CanProtocol = CanProtocol.CAN_20,
        **kwargs: Any,
    ) -> None:
        """``rx_queue_size`` > 0 bounds this object's queue: when full, the oldest frame is dropped."""
        self._accepted: dict[tuple[int, bool], bool] = {}  # filter verdict per (identifier, extended)
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        self.channel_id = channel
        self.channel_info = f"etcs local bus channel {channel}"
        self._can_protocol = protocol
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self._queue: deque[Message] = deque(maxlen=rx_queue_size if rx_queue_size > 0 else None)
        self._arrived = threading.Event()
        self._waiting = False  # a reader is (about to be) blocked on _arrived: only then do senders set it
        self._open = True
        with _channels_lock:
            self._channel = _channels.setdefault(channel, _Channel())
            self._channel.buses = (*self._channel.buses, self)

    def _check_if_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Queue a copy of ``msg`` on every other bus object of the channel.

        Never blocks (queues are unbounded, or drop their oldest frame), so ``timeout`` is unused.
        """
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        for bus in self._channel.buses:
            if bus is self and not self.receive_own_messages:
                continue
            bus._queue.append(_received_copy(msg, timestamp, self.channel_id, bus is not self))
            if bus._waiting:
                bus._arrived.set()

    def recv(self, timeout: float | None = None) -> Message | None:
        """As :meth:`can.BusABC.recv`; a frame already queued, or none with ``timeout`` 0, comes out without
        BusABC's timing loop (which cost as much as the rest of a receive)."""
        if self._open and (msg := self._next_matching()) is not None:
            if _LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                _LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
            return msg
        if self._open and timeout is not None and timeout <= 0:
            return None
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        self._check_if_open()
        msg = self._next_matching()
        if msg is not None or (timeout is not None and timeout <= 0):
            return msg, True
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            # Announce the wait before looking again: a frame delivered after the look finds _waiting set.
            self._waiting = True
            self._arrived.clear()
            try:
                if not self._queue:
                    self._arrived.wait(None if deadline is None else max(deadline - time.monotonic(), 0.0))
            finally:
                self._waiting = False
            self._check_if_open()
            msg = self._next_matching()
            if msg is not None or (deadline is not None and time.monotonic() >= deadline):
                return msg, True

    def _next_matching(self) -> Message | None:
        """The oldest queued frame that passes the filters; the ones before it are dropped.

        Filtering here rather than in :meth:`can.BusABC.recv` (as SocketCAN's kernel does) lets
        ``recv(0.0)`` return the next matching frame where ``virtual`` returns None on a
        non-matching one at the head of its queue. python-can's verdict depends only on the
        identifier and its format, so it is remembered per identifier.
        """
        queue = self._queue
        while queue:
            msg = queue.popleft()
            if self._filters is None:
                return msg
            key = (msg.arbitration_id, msg.is_extended_id)
            accepted = self._accepted.get(key)
            if accepted is None:
                accepted = self._matches_filters(msg)
                if len(self._accepted) < _MAX_REMEMBERED_IDS:
                    self._accepted[key] = accepted
            if accepted:
                return msg
        return None

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """New filters (``set_filters``): forget the verdicts of the old ones."""
        self._accepted = {}

    def shutdown(self) -> None:
        """Leave the channel; a reader blocked in ``recv`` wakes and gets :class:`can.CanOperationError`
        (the bus is closed), as it would on its next call."""
        super().shutdown()
        if not self._open:
            return
        self._open = False
        with _channels_lock:
            self._channel.buses = tuple(bus for bus in self._channel.buses if bus is not self)
            if not self._channel.buses and _channels.get(self.channel_id) is self._channel:
                del _channels[self.channel_id]
        self._arrived.set()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """The channels in use in this process, and one unused one (as python-can's ``virtual``)."""
        with _channels_lock:
            in_use = list(_channels)
        extra = f"channel-{randint(0, 9999)}"
        while extra in in_use:
            extra = f"channel-{randint(0, 9999)}"
        return [{"interface": INTERFACE, "channel": channel} for channel in [*in_use, extra]]
