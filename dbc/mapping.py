"""A bus layout as data: which DBC message and signal carries each quantity of the rig, and how.

Real ECU firmware speaks its own message catalogue, not ``etcs.dbc``. A mapping file (YAML)
names a DBC and, per message of it, the quantities its signals carry, the conversion from
the quantity's SI unit to the signal's physical value, constants for the signals that
carry nothing, and the message's end-to-end protection (:mod:`dbc.protection`)::

    dbc: firmware.dbc                       # relative to this file
    messages:
      EMS_Throttle:
        cycle_ms: 10                        # else the DBC's GenMsgCycleTime
        protection: {kind: autosar_p1, data_id: 0x123, data_id_mode: both, crc: EMS_CRC, counter: EMS_Alive}
        signals:
          ThrottlePos: {quantity: angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5708}}
          ThrottleRate: rate_rad_s          # short form: the identity conversion
          Mode: {constant: 2}
      ECU_Motor:
        signals:
          Duty: {quantity: voltage_request_v,
                 conversion: {kind: duty_cycle, supply_v: 12, direction_signal: Dir, opening: 1, closing: 0}}
          Enable: enable
      EMS_Sensors:
        signals:
          Data: {quantity: tps1_v, multiplexer: 3}   # a multiplexed signal names its multiplexer value

:func:`load_mapping` checks everything it can before anything runs (every message and
signal exists, multiplexer values are the DBC's, conversions are invertible, every signal's
range holds its quantity's, the protection's fields fit the payload) and raises one
:class:`~etcs_common.errors.ConfigError` naming the file and the key of every problem.
:func:`encode` and :func:`decode` turn quantities into a payload and back, through cantools.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, cast

from cantools.database.can import Database, Message, Signal

from dbc.codec import MessageCodec, generated, payload_codec, signal_range
from dbc.contract import load_dbc
from dbc.protection import Protection, protection_from, validate_fits
from etcs_common.config import describe_given, read_yaml, shorten, shorten_path, suggest
from etcs_common.errors import ConfigError, ContractError

#: Who sends a quantity: the emulated throttle body, the ECU, or the rig (the rest of the car).
ETB, ECU, RIG = "etb", "ecu", "rig"


@dataclass(frozen=True)
class Quantity:
    """A value the rig exchanges, in SI units, and the range a signal must hold for it."""

    name: str
    unit: str
    sender: str
    low: float
    high: float
    doc: str


_HALF_PI = math.pi / 2
#: Every quantity a mapping may name. The ranges are what a signal must be able to carry: the
#: plate's travel, the supply, the sensors' span; a flag is 0 or 1.
QUANTITIES: dict[str, Quantity] = {
    q.name: q
    for q in (
        Quantity("angle_rad", "rad", ETB, 0.0, _HALF_PI, "plate angle from fully closed"),
        Quantity("rate_rad_s", "rad/s", ETB, -30.0, 30.0, "plate angular rate"),
        Quantity("applied_voltage_v", "V", ETB, -12.0, 12.0, "armature voltage applied"),
        Quantity("tps1_v", "V", ETB, 0.0, 5.0, "throttle position sensor 1"),
        Quantity("tps2_v", "V", ETB, 0.0, 5.0, "throttle position sensor 2"),
        Quantity("motor_current_a", "A", ETB, -10.0, 10.0, "armature current"),
        Quantity("command_timeout", "flag", ETB, 0.0, 1.0, "no valid command within the timeout"),
        Quantity("supply_saturated", "flag", ETB, 0.0, 1.0, "the request exceeded the supply"),
        Quantity("end_stop_contact", "flag", ETB, 0.0, 1.0, "the plate touches an end stop"),
        Quantity("command_rejected", "flag", ETB, 0.0, 1.0, "a command was rejected since the last status"),
        Quantity("voltage_request_v", "V", ECU, -12.0, 12.0, "the ECU's armature voltage request"),
        Quantity("enable", "flag", ECU, 0.0, 1.0, "1 drives the motor, 0 switches the H-bridge off"),
        Quantity("target_angle_rad", "rad", RIG, 0.0, _HALF_PI, "the angle to track"),
        Quantity("target_rate_rad_s", "rad/s", RIG, -30.0, 30.0, "its first derivative"),
        Quantity("target_accel_rad_s2", "rad/s^2", RIG, -1000.0, 1000.0, "its second derivative"),
        Quantity("envelope_low_rad", "rad", RIG, 0.0, _HALF_PI, "lower edge of the target's envelope"),
        Quantity("envelope_high_rad", "rad", RIG, 0.0, _HALF_PI, "upper edge of the target's envelope"),
        Quantity("bound_low_rad", "rad", RIG, 0.0, _HALF_PI, "lower angle bound"),
        Quantity("bound_high_rad", "rad", RIG, 0.0, _HALF_PI, "upper angle bound"),
    )
}
#: What every layout must carry: the angle out, the voltage request in.
REQUIRED = ("angle_rad", "voltage_request_v")


def builtin_mapping_path() -> Path:
    """The built-in contract's mapping (``etcs.dbc`` described like any other layout), package data."""
    return Path(str(resources.files("dbc").joinpath("etcs.yaml")))


# --- conversions --------------------------------------------------------------------------------


class Conversion(Protocol):
    @property
    def kind(self) -> str: ...

    def to_signal(self, value: float) -> float: ...
    def to_quantity(self, value: float) -> float: ...


@dataclass(frozen=True)
class Linear:
    """signal = quantity x scale + offset (the identity by default)."""

    scale: float = 1.0
    offset: float = 0.0
    kind: str = field(default="linear", init=False)

    def to_signal(self, value: float) -> float:
        return value * self.scale + self.offset

    def to_quantity(self, value: float) -> float:
        return (value - self.offset) / self.scale


@dataclass(frozen=True)
class PercentOpen:
    """An angle as per cent of opening: 0 % at ``closed_rad``, 100 % at ``open_rad``."""

    closed_rad: float
    open_rad: float
    kind: str = field(default="percent_open", init=False)

    def to_signal(self, value: float) -> float:
        return 100.0 * (value - self.closed_rad) / (self.open_rad - self.closed_rad)

    def to_quantity(self, value: float) -> float:
        return self.closed_rad + value / 100.0 * (self.open_rad - self.closed_rad)


@dataclass(frozen=True)
class DutyCycle:
    """Volts as a duty cycle of the supply (``full_scale`` = 100 for per cent), signed or with a direction signal.

    Without ``direction_signal`` the duty cycle is signed (negative closes). With it, the
    duty cycle is the magnitude and the direction signal reads ``opening`` or ``closing``.
    """

    supply_v: float
    full_scale: float = 100.0
    direction_signal: str | None = None
    opening: float = 1.0
    closing: float = 0.0
    kind: str = field(default="duty_cycle", init=False)

    def to_signal(self, value: float) -> float:
        duty = value / self.supply_v * self.full_scale
        return abs(duty) if self.direction_signal is not None else duty

    def to_quantity(self, value: float) -> float:
        return value / self.full_scale * self.supply_v

    def direction_of(self, volts: float) -> float:
        return self.closing if volts < 0 else self.opening

    def signed(self, volts_magnitude: float, direction: float) -> float:
        closing = abs(direction - self.closing) < abs(direction - self.opening)
        return -abs(volts_magnitude) if closing else abs(volts_magnitude)


CONVERSIONS: dict[str, type] = {"linear": Linear, "percent_open": PercentOpen, "duty_cycle": DutyCycle}


# --- the model -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Binding:
    """One quantity carried by one signal (and, for a duty cycle with a direction, a second signal)."""

    quantity: str
    signal: str
    conversion: Conversion
    multiplexer: int | None = None


@dataclass(frozen=True)
class MappedMessage:
    name: str
    frame_id: int
    is_extended: bool
    is_fd: bool
    length: int
    cycle_ms: float | None
    sender: str
    protection: Protection
    bindings: tuple[Binding, ...]
    #: Physical values of the signals that carry no quantity (declared, else the DBC's initial value).
    constants: Mapping[str, float]
    #: The signals the protection writes (counter, CRC): neither quantities nor constants.
    protected_signals: tuple[str, ...]
    message: Message = field(repr=False, compare=False)


@dataclass(frozen=True)
class BusMapping:
    path: Path
    dbc_path: Path
    database: Database = field(repr=False, compare=False)
    messages: tuple[MappedMessage, ...]
    #: Why the DBC loaded only leniently (cantools' strict check failed elsewhere in it), else None.
    dbc_note: str | None = None

    @property
    def quantities(self) -> tuple[str, ...]:
        return tuple(b.quantity for m in self.messages for b in m.bindings)


# --- encode and decode -----------------------------------------------------------------------------


def encode(
    message: MappedMessage, values: Mapping[str, float], counter: int, *, multiplexer: int | None = None
) -> bytes:
    """The payload carrying ``values`` (quantities by name), protected with ``counter``.

    Values are clipped to their signal's range, as a sensor saturates at full scale. In a
    multiplexed message only the bindings of page ``multiplexer`` are encoded.
    """
    signals = dict(message.constants)
    for signal_name in message.protected_signals:
        signals[signal_name] = 0
    mux_signal = _multiplexer_signal(message.message)
    page = None
    if mux_signal is not None:
        page = multiplexer if multiplexer is not None else _first_page(message)
        signals[mux_signal.name] = page
    for binding in message.bindings:
        if binding.multiplexer is not None and binding.multiplexer != page:
            continue  # another page's signal
        value = values[binding.quantity]
        signals[binding.signal] = _clip(message.message, binding.signal, binding.conversion.to_signal(value))
        conversion = binding.conversion
        if isinstance(conversion, DutyCycle) and conversion.direction_signal is not None:
            signals[conversion.direction_signal] = conversion.direction_of(value)
    codec = payload_codec_of(message.message)
    if codec is not None:
        payload = codec.encode(signals, 0)
    else:  # a multiplexed message: cantools
        payload = bytearray(message.message.encode(signals, scaling=True, padding=False, strict=False))
    message.protection.protect(payload, message.frame_id, counter)
    return bytes(payload)


def decode(message: MappedMessage, payload: bytes) -> dict[str, float]:
    """The quantities a payload carries (of the multiplexer page it holds), in SI units."""
    return quantities_of(message, decode_signals(message.message, payload))


def decode_signals(message: Message, payload: bytes) -> dict[str, float]:
    """A payload's physical signal values (no value tables): the generated decoder, else cantools'."""
    codec = payload_codec_of(message)
    if codec is not None:
        return codec.decode(payload)
    return cast(dict[str, float], message.decode(payload, decode_choices=False, scaling=True))


@cache
def payload_codec_of(message: Message) -> MessageCodec | None:
    """The generated codec of a layout's message (built once), None where cantools encodes it (multiplexed)."""
    return payload_codec(message) if generated(message) else None


def quantities_of(message: MappedMessage, decoded: Any) -> dict[str, float]:
    """The quantities in a message's decoded signals (cantools' dict, of the page it holds), in SI units."""
    signals = cast(Mapping[str, float], decoded)
    out: dict[str, float] = {}
    for binding in message.bindings:
        if binding.signal not in signals:
            continue  # another multiplexer page
        value = binding.conversion.to_quantity(float(signals[binding.signal]))
        conversion = binding.conversion
        if isinstance(conversion, DutyCycle) and conversion.direction_signal is not None:
            value = conversion.signed(value, float(signals[conversion.direction_signal]))
        out[binding.quantity] = value
    return out


def _clip(message: Message, signal_name: str, value: float) -> float:
    low, high = _signal_ranges(message)[signal_name]
    return min(max(value, low), high)


@cache
def _signal_ranges(message: Message) -> dict[str, tuple[float, float]]:
    """Each signal's physical range (:func:`dbc.codec.signal_range`), worked out once per message."""
    return {signal.name: signal_range(signal) for signal in message.signals}


def _multiplexer_signal(message: Message) -> Signal | None:
    return next((s for s in message.signals if s.is_multiplexer), None)


def _first_page(message: MappedMessage) -> int:
    pages = sorted({b.multiplexer for b in message.bindings if b.multiplexer is not None})
    return pages[0] if pages else 0


# --- loading and checking ------------------------------------------------------------------------------

_TOP_KEYS = ("dbc", "messages")
_MESSAGE_KEYS = ("signals", "protection", "cycle_ms", "constants")
_BINDING_KEYS = ("quantity", "conversion", "multiplexer", "constant")


class _Problems:
    def __init__(self, source: str) -> None:
        self.source = source
        self.items: list[str] = []

    def add(self, key: str, message: str) -> None:
        self.items.append(f"{self.source}: key '{key}': {message}")


def load_mapping(path: str | Path, *, require: tuple[str, ...] = REQUIRED) -> BusMapping:
    """Read and check a mapping file; every problem found is in one ConfigError.

    ``require``: the quantities the layout must carry (a layout to run on needs the angle
    out and the voltage request in; one that only publishes the angle onto a car's bus, less).
    """
    path = Path(path)
    source = shorten_path(path)
    data = read_yaml(path, kind="mapping", known=_TOP_KEYS)
    problems = _Problems(source)
    for key in data:
        if key not in _TOP_KEYS:
            problems.add(str(key), f"unknown key; allowed here: {', '.join(_TOP_KEYS)}")
    dbc_name = data.get("dbc")
    if not isinstance(dbc_name, str) or not dbc_name or "\0" in dbc_name:
        problems.add(
            "dbc", f"expected the DBC's file name (relative to the mapping), but got {describe_given(dbc_name)}"
        )
        raise ConfigError(problems.items)
    try:
        dbc_path = (path.parent / dbc_name).resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a symlink loop (RuntimeError before Python 3.13)
        reason = "a loop of symbolic links" if isinstance(exc, RuntimeError) else getattr(exc, "strerror", None)
        problems.add("dbc", f"cannot resolve {describe_given(dbc_name)} ({reason or type(exc).__name__})")
        raise ConfigError(problems.items) from exc
    database, dbc_note = _load_dbc(dbc_path, source)
    messages_data = data.get("messages")
    if not isinstance(messages_data, dict) or not messages_data:
        problems.add("messages", f"expected a mapping of DBC message names, but got {describe_given(messages_data)}")
        raise ConfigError(problems.items)
    messages = []
    for name, spec in messages_data.items():
        mapped = _message(database, str(name), spec, problems)
        if mapped is not None:
            messages.append(mapped)
    seen: dict[str, str] = {}
    for message in messages:
        for binding in message.bindings:
            if binding.quantity in seen:
                problems.add(f"messages.{message.name}.signals.{binding.signal}",
                             f"{binding.quantity} is already carried by {seen[binding.quantity]}")  # fmt: skip
            seen[binding.quantity] = f"{message.name}.{binding.signal}"
    missing = [quantity for quantity in require if quantity not in seen]
    if missing and not problems.items:  # one problem for all: each would repeat the path
        problems.add("messages", f"expected a signal carrying {' and '.join(missing)}: every layout needs "
                     f"{'them' if len(missing) > 1 else 'it'}")  # fmt: skip
    if problems.items:
        raise ConfigError(problems.items)
    return BusMapping(path=path, dbc_path=dbc_path, database=database, messages=tuple(messages), dbc_note=dbc_note)


def _load_dbc(path: Path, source: str) -> tuple[Database, str | None]:
    """The DBC, strictly checked if it can be; real catalogues often overlap signals somewhere.

    cantools' strict load refuses a whole file for two overlapping signals in any message
    (VW's PQ catalogue has some). Such a file is loaded leniently, the reason kept, and the
    messages the mapping uses are checked for overlaps among the signals it writes. The file
    is read as every DBC is (:func:`dbc.contract.load_dbc`: bounded, its text never quoted).
    """
    try:
        return load_dbc(path, overlaps_allowed=True)
    except ContractError as exc:
        raise ConfigError([f"{source}: key 'dbc': {exc}"]) from exc


def _message(database: Database, name: str, spec: Any, problems: _Problems) -> MappedMessage | None:
    key = f"messages.{shorten(name)}"
    try:
        message = database.get_message_by_name(name)
    except KeyError:
        problems.add(key, f"no such message in the DBC ({suggest(name, [m.name for m in database.messages])})")
        return None
    if not isinstance(spec, dict):
        problems.add(key, f"expected a mapping with {', '.join(_MESSAGE_KEYS)}, but got {describe_given(spec)}")
        return None
    for extra in spec:
        if extra not in _MESSAGE_KEYS:
            problems.add(f"{key}.{shorten(str(extra))}", f"unknown key; allowed here: {', '.join(_MESSAGE_KEYS)}")
    before = len(problems.items)
    protection, protected = _protection(message, spec.get("protection"), f"{key}.protection", problems)
    bindings, constants = _signals(message, spec.get("signals"), f"{key}.signals", protected, problems)
    for signal_name, value in _dict(spec.get("constants"), f"{key}.constants", problems).items():
        if (signal := _signal(message, signal_name, f"{key}.constants", problems)) is not None:
            constants[signal.name] = _constant(signal, value, f"{key}.constants.{signal.name}", problems)
    cycle_ms = spec.get("cycle_ms", message.cycle_time)
    if cycle_ms is not None and not (_is_number(cycle_ms) and 0 < cycle_ms <= 60_000):
        problems.add(f"{key}.cycle_ms", f"expected a cycle time in (0, 60000] ms, but got {describe_given(cycle_ms)}")
    senders = {QUANTITIES[b.quantity].sender for b in bindings}
    if len(senders) > 1:
        problems.add(key, f"expected quantities of one sender, but got those of {' and '.join(sorted(senders))}")
    if len(problems.items) > before:
        return None
    _check_direction_signals(message, bindings, constants, protected, key, problems)
    _check_overlaps(message, bindings, constants, protected, protection, key, problems)
    if len(problems.items) > before:
        return None
    carried = {b.signal for b in bindings} | {_direction_signal(b) for b in bindings}
    for signal in message.signals:  # the rest: the DBC's initial value (within range)
        if signal.name not in {*constants, *protected, *carried} and not signal.is_multiplexer:
            constants[signal.name] = _initial(signal)
    return MappedMessage(
        name=message.name, frame_id=message.frame_id, is_extended=message.is_extended_frame, is_fd=message.is_fd,
        length=message.length, cycle_ms=float(cycle_ms) if cycle_ms is not None else None,
        sender=senders.pop() if senders else ETB, protection=protection, bindings=tuple(bindings),
        constants=constants, protected_signals=protected, message=message,
    )  # fmt: skip


def _protection(message: Message, spec: Any, key: str, problems: _Problems) -> tuple[Protection, tuple[str, ...]]:
    """The declared protection, with ``crc:``/``counter:`` signal names resolved to byte and bit positions."""
    if spec is None:
        spec = {"kind": "none"}
    if not isinstance(spec, dict):
        problems.add(key, f"expected a mapping with 'kind', but got {describe_given(spec)}")
        return protection_from({"kind": "none"}, where=key), ()
    resolved = dict(spec)
    named: dict[str, Signal] = {}
    for role in ("crc", "counter"):
        signal_name = resolved.pop(role, None)
        if signal_name is not None and (signal := _signal(message, signal_name, f"{key}.{role}", problems)):
            named[role] = signal
    fixed = resolved.get("kind") == "autosar_p2"  # Profile 2 places its CRC and counter itself
    if not fixed:
        if "crc" in named:
            signal, lsb = named["crc"], _lsb_position(named["crc"])
            if signal.length != 8 or lsb % 8:
                problems.add(f"{key}.crc", f"expected an 8-bit byte-aligned signal, but {signal.name} is "
                             f"{signal.length} bits at bit {lsb}")  # fmt: skip
            resolved["crc_byte"] = lsb // 8
        if "counter" in named:
            resolved["counter_start_bit"] = _lsb_position(named["counter"])
            if resolved.get("kind") != "autosar_p1":  # Profile 1's counter is a nibble
                resolved["counter_bits"] = named["counter"].length
    try:
        protection = protection_from(resolved, where=key)
    except ConfigError as exc:
        problems.items.extend(_keyed(problems.source, p) for p in exc.problems)
        return protection_from({"kind": "none"}, where=key), tuple(s.name for s in named.values())
    problems.items.extend(_keyed(problems.source, p) for p in validate_fits(protection, message.length, where=key))
    fields = {field.what: set(range(field.start_bit, field.end_bit)) for field in protection.layout()}
    for role, signal in named.items():
        bits = fields.get("CRC" if role == "crc" else "counter", set())
        if fixed and bits and not set(_bit_walk(signal)) <= bits:
            problems.add(f"{key}.{role}", f"{signal.name} is not where {protection.kind} puts its {role}")
    # The DBC's own names for the protection's fields (Profile 2's, or unnamed ones) are protected too.
    taken = set().union(*fields.values()) if fields else set()
    protected = dict.fromkeys(s.name for s in named.values())
    for signal in message.signals:
        if not signal.is_multiplexer and set(_bit_walk(signal)) <= taken:
            protected.setdefault(signal.name)
    return protection, tuple(protected)


def _keyed(source: str, problem: str) -> str:
    """``KEY: message`` (as dbc.protection words it) in this module's form, ``FILE: key 'KEY': message``."""
    key, sep, message = problem.partition(": ")
    return f"{source}: key '{key}': {message}" if sep else f"{source}: {problem}"


def _bit_walk(signal: Signal) -> list[int]:
    """The frame bits of a signal from its start bit on: up from the LSB (Intel), down DBC's sawtooth (Motorola)."""
    if signal.byte_order == "little_endian":
        return list(range(int(signal.start), int(signal.start) + signal.length))
    bits, position = [], int(signal.start)
    for _ in range(signal.length):
        bits.append(position)
        position = position - 1 if position % 8 else position + 15
    return bits


def _check_overlaps(message: Message, bindings: list[Binding], constants: dict[str, float],
                    protected: tuple[str, ...], protection: Protection, key: str,
                    problems: _Problems) -> None:  # fmt: skip
    """No two signals the mapping writes share a bit (signals of different multiplexer pages may), and none
    lies on the protection's CRC or counter."""
    for field_ in protection.layout():
        bits = set(range(field_.start_bit, field_.end_bit))
        for name in dict.fromkeys([*(b.signal for b in bindings), *constants]):
            if name not in protected and set(_bit_walk(message.get_signal_by_name(name))) & bits:
                problems.add(key, f"{name} lies on {field_.describe()} of {protection.kind}: it cannot carry a value")
    written = [*(b.signal for b in bindings), *(d for b in bindings if (d := _direction_signal(b))), *constants,
               *protected]  # fmt: skip
    signals = [message.get_signal_by_name(name) for name in dict.fromkeys(written)]
    for i, first in enumerate(signals):
        for second in signals[i + 1 :]:
            pages_a, pages_b = set(first.multiplexer_ids or ()), set(second.multiplexer_ids or ())
            if pages_a and pages_b and not pages_a & pages_b:
                continue
            if set(_bit_walk(first)) & set(_bit_walk(second)):
                problems.add(key, f"{first.name} and {second.name} overlap in {message.name}: the mapping writes both")


def _check_direction_signals(message: Message, bindings: list[Binding], constants: dict[str, float],
                             protected: tuple[str, ...], key: str, problems: _Problems) -> None:  # fmt: skip
    """A duty cycle's direction signal must be a signal of its own that can read both ``opening`` and ``closing``.

    The encoder writes the direction after the duty cycle, so a direction on the duty's own
    signal, on another quantity's, on a constant or on the protection's CRC or counter
    (written last) overwrites or is overwritten: the command collapses to one value and one sign.
    """
    carriers = {b.signal: b.quantity for b in bindings}
    users: dict[str, str] = {}
    for binding in bindings:
        name = _direction_signal(binding)
        if name is None:
            continue
        where = f"{key}.signals.{binding.signal}.conversion.direction_signal"
        signal = message.get_signal_by_name(name)  # _binding found it
        conversion = cast(DutyCycle, binding.conversion)
        problem = None
        if name == binding.signal:
            problem = f"{name} is the duty cycle's own signal: expected a signal of its own for the direction"
        elif name in carriers:
            problem = f"{name} already carries {carriers[name]}: expected a signal of its own for the direction"
        elif name in users:
            problem = f"{name} is already the direction of {users[name]}: expected a signal of its own"
        elif name in protected:
            problem = f"{name} is the protection's (its CRC or counter): it cannot carry the direction"
        elif name in constants:
            problem = f"{name} is declared a constant: it cannot carry the direction"
        elif signal.is_multiplexer:
            problem = f"{name} is {message.name}'s multiplexer: it cannot carry the direction"
        elif signal.multiplexer_ids and binding.multiplexer not in signal.multiplexer_ids:
            problem = f"{name} is not on the duty cycle's multiplexer page: the direction would be missing"
        elif not _tells_apart(signal, conversion):
            problem = (f"{name}'s resolution ({signal.scale:g}) reads opening {conversion.opening:g} and closing "
                       f"{conversion.closing:g} as one value: the direction would be constant")  # fmt: skip
        if problem is not None:
            problems.add(where, problem)
        users[name] = binding.signal


def _tells_apart(signal: Signal, conversion: DutyCycle) -> bool:
    """Whether ``opening`` and ``closing``, once encoded in ``signal``'s raw steps, still decode as themselves."""
    def on_the_bus(value: float) -> float:
        if signal.is_float:
            return value
        return round((value - signal.offset) / signal.scale) * signal.scale + signal.offset

    return (conversion.signed(1.0, on_the_bus(conversion.opening)) > 0
            and conversion.signed(1.0, on_the_bus(conversion.closing)) < 0)  # fmt: skip


def _lsb_position(signal: Signal) -> int:
    """The frame bit of a signal's least significant bit (bit b is bit b % 8 of byte b // 8)."""
    return _bit_walk(signal)[0 if signal.byte_order == "little_endian" else -1]


def _signals(message: Message, spec: Any, key: str, protected: tuple[str, ...],
             problems: _Problems) -> tuple[list[Binding], dict[str, float]]:  # fmt: skip
    bindings: list[Binding] = []
    constants: dict[str, float] = {}
    for signal_name, entry in _dict(spec, key, problems).items():
        where = f"{key}.{shorten(str(signal_name))}"
        signal = _signal(message, signal_name, key, problems)
        if signal is None:
            continue
        if signal.name in protected:
            problems.add(where, "this signal is the protection's (its CRC or counter): it carries no quantity")
            continue
        entry = {"quantity": entry} if isinstance(entry, str) else entry  # noqa: PLW2901 - the short form
        if not isinstance(entry, dict):
            problems.add(where, f"expected a quantity name or a mapping with {', '.join(_BINDING_KEYS)}, "
                         f"but got {describe_given(entry)}")  # fmt: skip
            continue
        for extra in entry:
            if extra not in _BINDING_KEYS:
                problems.add(f"{where}.{shorten(str(extra))}", f"unknown key; allowed here: {', '.join(_BINDING_KEYS)}")
        if "constant" in entry:
            if "quantity" in entry:
                problems.add(where, "expected either 'quantity' or 'constant', not both")
            constants[signal.name] = _constant(signal, entry["constant"], f"{where}.constant", problems)
            continue
        binding = _binding(message, signal, entry, where, problems)
        if binding is not None:
            bindings.append(binding)
    return bindings, constants


def _binding(message: Message, signal: Signal, entry: dict[str, Any], where: str,
             problems: _Problems) -> Binding | None:  # fmt: skip
    quantity = entry.get("quantity")
    if not isinstance(quantity, str) or quantity not in QUANTITIES:
        problems.add(f"{where}.quantity", f"expected one of the rig's quantities ({suggest(quantity, QUANTITIES)}), "
                     f"but got {describe_given(quantity)}")  # fmt: skip
        return None
    conversion = _conversion(entry.get("conversion"), f"{where}.conversion", problems)
    if conversion is None:
        return None
    multiplexer = entry.get("multiplexer")
    pages = signal.multiplexer_ids
    if pages:
        if multiplexer is None or multiplexer not in pages:
            problems.add(f"{where}.multiplexer", f"{signal.name} is multiplexed: expected one of its multiplexer "
                         f"values {sorted(pages)}, but got {describe_given(multiplexer)}")  # fmt: skip
            return None
    elif multiplexer is not None:
        problems.add(f"{where}.multiplexer", f"{signal.name} is not multiplexed: expected no multiplexer value")
        return None
    if isinstance(conversion, DutyCycle) and conversion.direction_signal is not None:
        direction = _signal(message, conversion.direction_signal, f"{where}.conversion.direction_signal", problems)
        if direction is None:
            return None
        low, high = signal_range(direction)
        for name in ("opening", "closing"):
            value = getattr(conversion, name)
            if not low <= value <= high:
                problems.add(f"{where}.conversion.{name}", f"expected a value {direction.name} can hold "
                             f"([{low:g}, {high:g}]), but got {value:g}")  # fmt: skip
    _check_range(signal, QUANTITIES[quantity], conversion, where, problems)
    return Binding(quantity, signal.name, conversion, multiplexer)


def _conversion(spec: Any, where: str, problems: _Problems) -> Conversion | None:
    if spec is None:
        return Linear()
    if not isinstance(spec, dict) or not isinstance(spec.get("kind"), str) or spec["kind"] not in CONVERSIONS:
        kind = spec.get("kind") if isinstance(spec, dict) else spec
        problems.add(f"{where}.kind", f"expected one of {', '.join(CONVERSIONS)}, but got {describe_given(kind)}")
        return None
    cls = CONVERSIONS[spec["kind"]]
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    args = {k: v for k, v in spec.items() if k != "kind"}
    before = len(problems.items)
    bad = [k for k in args if k not in fields]
    for k in bad:
        problems.add(f"{where}.{shorten(str(k))}", f"unknown key; allowed here: kind, {', '.join(sorted(fields))}")
    for k, v in args.items():
        if k == "direction_signal":
            if v is not None and not isinstance(v, str):
                problems.add(f"{where}.{k}", f"expected a signal name, but got {describe_given(v)}")
        elif k in fields and not (_is_number(v) and math.isfinite(v)):
            problems.add(f"{where}.{k}", f"expected a finite number, but got {describe_given(v)}")
    if len(problems.items) > before:
        return None
    try:
        conversion = cls(**args)
    except TypeError as exc:
        problems.add(where, f"expected {', '.join(sorted(fields))}: {shorten(str(exc), 80)}")
        return None
    checks: dict[type, Callable[[Any], bool]] = {
        Linear: lambda c: c.scale != 0,
        PercentOpen: lambda c: c.open_rad != c.closed_rad,
        DutyCycle: lambda c: c.supply_v > 0 and c.full_scale > 0 and c.opening != c.closing,
    }
    invertible = checks[cls](conversion)
    if not invertible:
        rules: dict[type, str] = {Linear: "a scale other than 0", PercentOpen: "open_rad other than closed_rad",
                DutyCycle: "supply_v > 0, full_scale > 0 and opening other than closing"}  # fmt: skip
        rule = rules[cls]
        problems.add(where, f"not invertible: expected {rule}")
        return None
    return conversion


def _check_range(signal: Signal, quantity: Quantity, conversion: Conversion, where: str, problems: _Problems) -> None:
    """The signal's range must hold the quantity's, once converted; and a value must map back to one raw step."""
    if signal.scale == 0:  # every raw value reads the offset: nothing can be sent or read through it
        problems.add(where, f"{signal.name} has a DBC scale (factor) of 0: it carries no value")
        return
    ends = sorted((conversion.to_signal(quantity.low), conversion.to_signal(quantity.high)))
    if isinstance(conversion, DutyCycle) and conversion.direction_signal is not None:
        ends = [0.0, max(abs(e) for e in ends)]
    low, high = signal_range(signal)
    slack = 1e-9 * max(1.0, abs(low), abs(high))
    if ends[0] < low - slack or ends[1] > high + slack:
        needs = f"[{quantity.low:g}, {quantity.high:g}] {quantity.unit} needs [{ends[0]:g}, {ends[1]:g}]"
        problems.add(where, f"{signal.name} holds [{low:g}, {high:g}], but {quantity.name} in {needs}")


def _constant(signal: Signal, value: Any, where: str, problems: _Problems) -> float:
    if not _is_number(value):
        problems.add(where, f"expected a number, but got {describe_given(value)}")
        return 0.0
    low, high = signal_range(signal)
    if not low <= value <= high:
        problems.add(where, f"expected a value {signal.name} can hold ([{low:g}, {high:g}]), but got {value:g}")
    return float(value)


def _initial(signal: Signal) -> float:
    """The DBC's initial value (GenSigStartValue, raw), else 0, else the nearest end of the range."""
    raw = signal.raw_initial
    value = raw * signal.scale + signal.offset if raw is not None else 0.0
    low, high = signal_range(signal)
    return float(min(max(value, low), high))


def _signal(message: Message, name: Any, key: str, problems: _Problems) -> Signal | None:
    if not isinstance(name, str):
        problems.add(key, f"expected a signal name of {message.name}, but got {describe_given(name)}")
        return None
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        problems.add(f"{key}.{shorten(name)}", f"no such signal in {message.name} "
                     f"({suggest(name, [s.name for s in message.signals])})")  # fmt: skip
        return None


def _direction_signal(binding: Binding) -> str | None:
    conversion = binding.conversion
    return conversion.direction_signal if isinstance(conversion, DutyCycle) else None


def _dict(value: Any, key: str, problems: _Problems) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        problems.add(key, f"expected a mapping, but got {describe_given(value)}")
        return {}
    return {str(k): v for k, v in value.items()}


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
