"""A node on a mapped bus layout: the firmware's messages on the bus, the contract's in the node's logic.

The nodes' logic speaks the built-in contract's messages (ETC_Status, ETC_Command, ...)
as domain values (:mod:`dbc.messages`). On the built-in layout those frames go on the bus
as they are, through the generated codecs of :mod:`dbc.contract`. On any other layout (a
mapping, :mod:`dbc.mapping`) the two classes here stand between the logic and the bus, as a
CAN gateway would, with no second encoding on the way:

* :class:`LayoutSender` takes the contract messages a node builds in a period and keeps
  their quantities; when the node's last message of the period comes (ETC_Status for the
  throttle body, ETC_Command for the ECU) it sends every mapped message of the node that is
  due, the one carrying the period's trigger quantity (the angle, the voltage request) last,
  as the contract's ETC_Status and ETC_Command go last. A message goes out every
  ``cycle_ms / period`` periods (the trigger's every period, as it paces the loop); the
  rig's messages also when a value changed, as ETC_Limits does; a multiplexed message sends
  its pages in turn, one per cycle.
* :class:`LayoutReceiver` checks every frame as the mapping declares it (frame format and
  length, the protection, the alive counter, the signals' DBC ranges), counts what fails
  per message and reason as :class:`~dbc.contract.FrameReceiver` does, keeps the
  quantities, and hands the node the contract message a frame completes, reassembled from
  whichever frames carried its quantities (:data:`HANDED_ON`).

Which contract signal carries which quantity is the built-in contract's own mapping
(``dbc/etcs.yaml``): the built-in layout is one mapping among the others.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import KeysView, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import can
from can.typechecking import CanFilter

from dbc.codec import narrow_ranges
from dbc.contract import (
    ACCEPTED,
    COMMAND,
    LIMITS,
    NOT_FOR_ME,
    REJECTED,
    SENSORS,
    STATUS,
    TARGET,
    Received,
    ReceiveStats,
    SecondSenderWatch,
)
from dbc.mapping import (
    ECU,
    ETB,
    REQUIRED,
    RIG,
    BusMapping,
    MappedMessage,
    builtin_mapping_path,
    decode_signals,
    encode,
    load_mapping,
    quantities_of,
)
from etcs_common.errors import FrameError

#: Frames per own message remembered to recognise their echo (as dbc.contract's).
_ECHO_WINDOW = 1024

#: The node roles: who each sends as, and whose messages it consumes ("monitor": a log reader, everyone's).
SENDS = {"etb": (ETB, RIG), "ecu": (ECU,), "monitor": ()}
CONSUMES = {"etb": (ECU,), "ecu": (ETB, RIG), "monitor": (ETB, RIG, ECU)}
#: A role's last contract message of a period, and the quantity whose message goes out last.
TRIGGER = {"etb": (STATUS, "angle_rad"), "ecu": (COMMAND, "voltage_request_v")}

_LIMITS_QUANTITIES = ("envelope_low_rad", "envelope_high_rad", "bound_low_rad", "bound_high_rad")
#: Per contract message, in the order they are handed on from one frame: the quantities that
#: must be known before it is (the others default to 0, ``enable`` to 1), and those whose
#: arrival hands it on. ETC_Sensors goes with ETC_Status, when a sensor value came since the last.
HANDED_ON: dict[str, tuple[tuple[str, ...], frozenset[str]]] = {
    LIMITS: (_LIMITS_QUANTITIES, frozenset(_LIMITS_QUANTITIES)),
    TARGET: (("target_angle_rad",), frozenset(("target_angle_rad",))),
    SENSORS: (("tps1_v", "tps2_v"), frozenset()),
    STATUS: (("angle_rad",), frozenset(("angle_rad",))),
    COMMAND: (("voltage_request_v",), frozenset(("voltage_request_v",))),
}
_SENSOR_QUANTITIES = frozenset(("tps1_v", "tps2_v", "motor_current_a"))
_DEFAULTS = {"enable": 1.0}


def _value_of(latest: Mapping[str, float], quantity: str) -> float:
    """A quantity's latest value, else its default (0, ``enable`` 1): a layout may not carry it."""
    return latest.get(quantity, _DEFAULTS.get(quantity, 0.0))


#: What the reference ECU needs from a layout it runs on (etcs-controller, etcs-hil run).
ECU_REQUIRES = ("angle_rad", "rate_rad_s", "voltage_request_v", "target_angle_rad", *_LIMITS_QUANTITIES)


#: What each role needs a layout to carry: the throttle body the angle out and the request in,
#: the reference ECU (and a closed loop of both) what its law reads too, a log reader the angle.
ROLE_REQUIRES = {"etb": REQUIRED, "ecu": ECU_REQUIRES, "run": ECU_REQUIRES, "monitor": REQUIRED}


def load_layout(path: Path | None, role: str) -> BusMapping | None:
    """The mapping at ``path`` checked for what ``role`` needs (:data:`ROLE_REQUIRES`); None: the built-in layout."""
    return load_mapping(path, require=ROLE_REQUIRES[role]) if path is not None else None


def bus_options(layout: BusMapping | None) -> dict[str, Any]:
    """What a bus must be opened with to carry the layout: ``fd=True`` when it has CAN FD messages."""
    return {"fd": True} if layout is not None and any(m.is_fd for m in layout.messages) else {}


def layout_summary(layout: BusMapping | None) -> dict[str, Any]:
    """What report.json says of the layout a run spoke: the mapping and its DBC, or the built-in contract."""
    if layout is None:
        return {"mapping": None, "dbc": "etcs.dbc (built-in)"}
    return {"mapping": str(layout.path), "dbc": str(layout.dbc_path), "messages": [m.name for m in layout.messages]}


def message_carrying(layout: BusMapping | None, quantity: str, builtin: str) -> str:
    """The name of the layout's message carrying ``quantity`` (``builtin`` on the built-in layout)."""
    if layout is None:
        return builtin
    return next((m.name for m in layout.messages if quantity in {b.quantity for b in m.bindings}), builtin)


@cache
def contract_signals() -> dict[str, tuple[tuple[str, str], ...]]:
    """Per contract message, its (quantity, signal) pairs: the built-in mapping read the other way."""
    builtin = load_mapping(builtin_mapping_path())
    return {m.name: tuple((b.quantity, b.signal) for b in m.bindings) for m in builtin.messages}


def _key(frame_id: int, extended: bool) -> tuple[int, bool]:
    return frame_id, extended


@dataclass(frozen=True)
class _Inbound:
    """A consumed message, with what its frames check and hand on."""

    mapped: MappedMessage
    ranges: tuple[tuple[str, float, float], ...]
    quantities: frozenset[str]
    hands_on: tuple[str, ...]  # contract messages its arrival may complete, in order
    rejects: tuple[str, ...]  # contract messages a rejected frame of it stands for (their trigger's)

    @classmethod
    def of(cls, mapped: MappedMessage) -> _Inbound:
        quantities = frozenset(b.quantity for b in mapped.bindings)
        hands_on = tuple(
            name for name, (_, triggers) in HANDED_ON.items()
            if quantities & triggers or (name == SENSORS and quantities & _SENSOR_QUANTITIES)
        )  # fmt: skip
        # A rejected frame stands for the contract messages whose first quantity it carries (not ETC_Sensors,
        # which is handed on with a status only).
        rejects = tuple(name for name, (needs, triggers) in HANDED_ON.items() if triggers and needs[0] in quantities)
        return cls(mapped, tuple(narrow_ranges(mapped.message)), quantities, hands_on, rejects)


class LayoutReceiver:
    """Checks frames of a mapped layout and hands the node the contract messages they complete.

    The interface of :class:`~dbc.contract.FrameReceiver` (``receive_all``, ``stats``,
    ``note_sent``, ``can_filters``), with the layout's message names in ``stats``.
    """

    def __init__(self, mapping: BusMapping, role: str) -> None:
        consumes, sends = CONSUMES[role], SENDS[role]
        self.mapping = mapping
        self._consumed = {_key(m.frame_id, m.is_extended): _Inbound.of(m) for m in mapping.messages
                          if m.sender in consumes}  # fmt: skip
        self._own = {_key(m.frame_id, m.is_extended): m for m in mapping.messages if m.sender in sends}
        self._names = {_key(m.frame_id, m.is_extended): m.name for m in mapping.messages}
        self._sent: dict[tuple[int, bool], deque[bytes]] = {key: deque(maxlen=_ECHO_WINDOW) for key in self._own}
        self._last_counter: dict[tuple[int, bool], int] = {}
        self._signals = contract_signals()
        self._sensors_fresh = False
        #: The latest value of every quantity received, in SI units.
        self.latest: dict[str, float] = {}
        self.stats = ReceiveStats()
        self._watch = SecondSenderWatch(self.stats)

    def can_filters(self) -> list[CanFilter]:
        keys = sorted({*self._consumed, *self._own})
        return [CanFilter(can_id=frame_id, can_mask=0x1FFFFFFF if extended else 0x7FF, extended=extended)
                for frame_id, extended in keys]  # fmt: skip

    def note_sent(self, msg: can.Message) -> None:
        sent = self._sent.get(_key(msg.arbitration_id, msg.is_extended_id))
        if sent is not None:
            sent.append(bytes(msg.data))

    def receive_all(self, msg: can.Message) -> list[Received]:
        """Check one frame; the contract messages it completes (accepted), or why it is not for the node."""
        key = _key(msg.arbitration_id, msg.is_extended_id)
        if msg.is_error_frame:
            if key not in self._names:
                self.stats.unknown_id += 1
            return [Received(NOT_FOR_ME, reason="error")]
        inbound = self._consumed.get(key)
        if inbound is None:
            return [self._not_mine(msg, key)]
        mapped = inbound.mapped
        if msg.is_remote_frame:
            return self._reject(inbound, "remote")
        data = bytes(msg.data)
        if len(data) != mapped.length or bool(msg.is_fd) != mapped.is_fd:
            return self._reject(inbound, "length")
        failed = mapped.protection.check(data, mapped.frame_id)
        if failed is not None:
            return self._reject(inbound, failed)
        try:
            signals = decode_signals(mapped.message, data)
        except Exception:  # cantools raises several types on malformed payloads
            return self._reject(inbound, "decode")
        for name, low, high in inbound.ranges:
            value = signals.get(name)
            if value is not None and not (math.isfinite(float(value)) and low <= float(value) <= high):
                return self._reject(inbound, "range")
        counter = mapped.protection.counter_of(data)
        if counter is not None:
            last = self._last_counter.get(key)
            modulo = mapped.protection.counter_modulo or 1
            if last is not None:
                delta = (counter - last) % modulo
                if delta == 0:
                    return self._reject(inbound, "stale_counter")
                self.stats.lost_frames += delta - 1
                self._watch.consumed(key, mapped.name, counter, last, delta, modulo)
            self._last_counter[key] = counter
        self.stats.accepted[mapped.name] = self.stats.accepted.get(mapped.name, 0) + 1
        quantities = quantities_of(mapped, signals)
        self.latest.update(quantities)
        return self._hand_on(inbound, quantities.keys())

    def _hand_on(self, inbound: _Inbound, carried: KeysView[str]) -> list[Received]:
        out = []
        for name in inbound.hands_on:
            if name == SENSORS:
                self._sensors_fresh = self._sensors_fresh or bool(carried & _SENSOR_QUANTITIES)
                continue
            if not carried & HANDED_ON[name][1]:
                continue  # another multiplexer page
            if name == STATUS and self._sensors_fresh and self._complete(SENSORS):
                out.append(Received(ACCEPTED, SENSORS, values=self._values(SENSORS)))
                self._sensors_fresh = False
            if self._complete(name):
                out.append(Received(ACCEPTED, name, values=self._values(name)))
        return out or [Received(ACCEPTED, None, values={})]

    def _complete(self, name: str) -> bool:
        return all(q in self.latest for q in HANDED_ON[name][0])

    def _values(self, name: str) -> dict[str, float]:
        return {signal: _value_of(self.latest, q) for q, signal in self._signals[name]}

    def _reject(self, inbound: _Inbound, reason: str) -> list[Received]:
        self.stats.reject(f"{inbound.mapped.name}:{reason}")
        return [Received(REJECTED, name, reason) for name in inbound.rejects] or [Received(REJECTED, None, reason)]

    def _not_mine(self, msg: can.Message, key: tuple[int, bool]) -> Received:
        known = self._names.get(key)
        if known is None:
            self.stats.unknown_id += 1
            return Received(NOT_FOR_ME, reason="extended" if msg.is_extended_id else "unknown_id")
        mine = self._own.get(key)
        if mine is None or msg.is_remote_frame or not _intact(msg, mine):
            return Received(NOT_FOR_ME, known, "remote" if msg.is_remote_frame else "other")
        sent = self._sent[key]
        payload = bytes(msg.data)
        if payload in sent:
            sent.remove(payload)
            return Received(NOT_FOR_ME, known, "own_echo")
        self.stats.foreign_own_frames[known] = self.stats.foreign_own_frames.get(known, 0) + 1
        counter = mine.protection.counter_of(payload)
        if counter is not None:
            self._watch.foreign(key, counter, mine.protection.counter_modulo or 1)
        return Received(NOT_FOR_ME, known, "own_foreign")


def _intact(msg: can.Message, mapped: MappedMessage) -> bool:
    data = bytes(msg.data)
    return (len(data) == mapped.length and bool(msg.is_fd) == mapped.is_fd
            and mapped.protection.check(data, mapped.frame_id) is None)  # fmt: skip


def bitrate_switch(mapped: MappedMessage) -> bool:
    """Whether a CAN FD message's data phase switches bit rate: the DBC's ``CANFD_BRS``, else yes."""
    if not mapped.is_fd:
        return False
    attributes = mapped.message.dbc.attributes if mapped.message.dbc is not None else {}
    brs = attributes.get("CANFD_BRS")
    return True if brs is None else bool(int(brs.value))


class LayoutSender:
    """Turns the contract messages a node builds into the frames of its layout (see the module's text)."""

    def __init__(self, mapping: BusMapping, role: str, period_s: float) -> None:
        self.trigger, trigger_quantity = TRIGGER[role]
        own = [m for m in mapping.messages if m.sender in SENDS[role]]
        last = [m for m in own if any(b.quantity == trigger_quantity for b in m.bindings)]
        self._order = [m for m in own if m not in last] + last
        self._every = {
            m.name: 1 if m in last or m.cycle_ms is None else max(1, round(m.cycle_ms / 1000.0 / period_s)) for m in own
        }
        self._pages = {m.name: sorted({b.multiplexer for b in m.bindings if b.multiplexer is not None}) for m in own}
        self._brs = {m.name: bitrate_switch(m) for m in own}
        self._sent_count = dict.fromkeys(self._every, 0)
        self._last_values: dict[str, tuple[float, ...]] = {}
        self._signals = contract_signals()
        self._tick = 0
        #: The latest value of every quantity the node gave, in SI units.
        self.latest: dict[str, float] = {}

    def frames(self, name: str, values: Mapping[str, float]) -> list[can.Message]:
        """Take one contract message's values; at the period's trigger, the frames due now.

        A contract message the layout does not carry (the rig's diagnostics) is dropped. A
        non-finite value raises :class:`FrameError` and nothing is kept of the message.
        """
        pairs = self._signals.get(name, ())
        given = {q: values[signal] for q, signal in pairs if signal in values}
        for quantity, value in given.items():
            if not math.isfinite(value):
                raise FrameError(f"{name}: {quantity}: expected a finite value, but got {value!r}")
        self.latest.update(given)
        if name != self.trigger:
            return []
        out = [self._frame(m) for m in self._order if self._due(m)]
        self._tick += 1
        return out

    def _due(self, mapped: MappedMessage) -> bool:
        if self._tick % self._every[mapped.name] == 0:
            return True
        if mapped.sender != RIG:
            return False
        return tuple(self.latest.get(b.quantity, math.nan) for b in mapped.bindings) != self._last_values.get(
            mapped.name
        )

    def _frame(self, mapped: MappedMessage) -> can.Message:
        count = self._sent_count[mapped.name]
        self._sent_count[mapped.name] = count + 1
        pages = self._pages[mapped.name]
        page = pages[count % len(pages)] if pages else None
        values = {b.quantity: _value_of(self.latest, b.quantity) for b in mapped.bindings}
        self._last_values[mapped.name] = tuple(self.latest.get(b.quantity, math.nan) for b in mapped.bindings)
        modulo = mapped.protection.counter_modulo or 1
        payload = encode(mapped, values, count % modulo, multiplexer=page)
        return can.Message(
            arbitration_id=mapped.frame_id, is_extended_id=mapped.is_extended, is_fd=mapped.is_fd,
            bitrate_switch=self._brs[mapped.name], data=payload,
        )  # fmt: skip
