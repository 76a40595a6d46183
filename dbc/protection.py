"""End-to-end protection of one CAN payload: where its alive counter and check value sit, and how they are made.

The contract protects every frame with a 4-bit alive counter and the CRC-8 of
:func:`dbc.codec.frame_crc`. A user's own DBC protects its messages in other ways (AUTOSAR
E2E Profile 1 or 2, a plain checksum, a counter alone, nothing), so a message's protection
is a value here: a frozen dataclass per kind, built from a plain mapping by
:func:`protection_from` (as it comes from YAML), all with the same :class:`Protection`
methods, so an encoder and a receiver treat every kind alike.

This layer is pure: it reads and writes bytes of a payload it is given, with no I/O, clock
or state. It writes and reads the counter and the check value; whether a counter follows the
last one (stale, lost frames) stays with the receiver, which alone remembers frames.

Bit positions follow DBC Intel (little-endian) signals: bit ``b`` of a payload is bit
``b % 8`` of byte ``b // 8``, and a field of ``n`` bits at start bit ``s`` is bits
``s .. s + n - 1`` of the payload read as one little-endian integer.
"""

from __future__ import annotations

import difflib
import functools
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from typing import ClassVar, NamedTuple, Protocol, cast

from dbc.codec import CRC8_TABLE, crc8_table  # CRC8_TABLE: the contract CRC; Crc8J1850 and AutosarP1 share it
from etcs_common.config import describe_given, shorten
from etcs_common.errors import ConfigError

#: The longest payload a protection may address: a CAN FD frame (64 bytes, 512 bits).
MAX_PAYLOAD_BYTES = 64
_MAX_BITS = 8 * MAX_PAYLOAD_BYTES
#: Widest alive counter accepted (DBC counters in the field are 2 to 8 bits; 16 leaves room).
MAX_COUNTER_BITS = 16

#: Reasons :meth:`Protection.check` gives (a receiver counts rejections by them).
CRC = "crc"
CHECKSUM = "checksum"
LENGTH = "length"
#: AUTOSAR Profile 1 never sends counter 15: a frame carrying it is invalid whatever its CRC.
COUNTER = "counter"

P01_COUNTER_MODULO = 15
P02_COUNTER_MODULO = 16
P01_DATA_ID_MODES = ("both", "alt", "low", "nibble")
P02_DATA_ID_COUNT = 16


#: CRC-8H2F (poly 0x2F), AUTOSAR's Crc_CalculateCRC8H2F, used by E2E Profile 2.
_H2F_TABLE = crc8_table(0x2F)


def _crc8(table: tuple[int, ...], crc: int, data: Iterable[int]) -> int:
    """Advance the register ``crc`` over ``data`` (no final XOR: callers apply their own)."""
    for byte in data:
        crc = table[crc ^ byte]
    return crc


class BitField(NamedTuple):
    """One field a protection writes: the spec key that places it, what it is, and its bits.

    ``key`` is empty where the kind fixes the position (AUTOSAR Profile 2's byte 0 and 1).
    """

    key: str
    what: str
    start_bit: int
    bits: int

    @property
    def end_bit(self) -> int:
        """One past the field's last bit."""
        return self.start_bit + self.bits

    def describe(self) -> str:
        if self.bits == 8 and self.start_bit % 8 == 0:
            return f"the {self.what} (byte {self.start_bit // 8})"
        return f"the {self.what} (bits {self.start_bit}..{self.end_bit - 1})"


class Protection(Protocol):
    """What every kind of protection does to a payload (``kind`` names it in a spec)."""

    @property
    def kind(self) -> str: ...

    def __hash__(self) -> int:
        """Every kind is a frozen dataclass: hashable, so what is derived from its layout is worked out once."""
        ...

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        """Write ``counter`` (taken modulo :attr:`counter_modulo`) and the check value into ``payload``, in place."""
        ...

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        """None when the check value is right, else why not: ``"crc"``, ``"checksum"``, ``"length"`` (``"counter"``)."""
        ...

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        """The alive counter a payload carries, None if the kind has none."""
        ...

    @property
    def counter_modulo(self) -> int | None:
        """How the counter wraps (it runs 0 .. modulo - 1), None if the kind has no counter."""
        ...

    def layout(self) -> tuple[BitField, ...]:
        """The fields this protection owns in a payload (for fit and overlap checks against a DBC)."""
        ...


def _needed_bytes(fields: Iterable[BitField]) -> int:
    return max((-(-f.end_bit // 8) for f in fields), default=0)


@cache
def _needed_by(protection: Protection) -> int:
    """The bytes a protection's fields need (its layout, worked out once per protection: every frame asks)."""
    return _needed_bytes(protection.layout())


def _require(payload: bytes | bytearray, protection: Protection) -> None:
    """Refuse to write past a payload's end: bytearray slice assignment would silently grow it."""
    needed = _needed_by(protection)
    if len(payload) < needed:
        raise ValueError(f"{protection.kind} protection needs a payload of at least {needed} bytes, got {len(payload)}")


def _read_bits(payload: bytes | bytearray, start_bit: int, bits: int) -> int:
    first, last = start_bit // 8, (start_bit + bits - 1) // 8
    word = int.from_bytes(payload[first : last + 1], "little")
    return (word >> (start_bit % 8)) & ((1 << bits) - 1)


def _write_bits(payload: bytearray, start_bit: int, bits: int, value: int) -> None:
    first, last = start_bit // 8, (start_bit + bits - 1) // 8
    shift = start_bit % 8
    mask = ((1 << bits) - 1) << shift
    word = int.from_bytes(payload[first : last + 1], "little")
    word = (word & ~mask) | ((value << shift) & mask)
    payload[first : last + 1] = word.to_bytes(last - first + 1, "little")


def _except_byte(payload: bytes | bytearray, index: int) -> Iterable[int]:
    """Every payload byte but the check value's, in order (the check value cannot cover itself)."""
    yield from payload[:index]
    yield from payload[index + 1 :]


def _id_bytes(frame_id: int) -> tuple[int, ...]:
    """The identifier as the contract feeds it to its CRC: 2 bytes, low byte first (an 11-bit ID in full).

    A 29-bit extended identifier does not fit in 2 bytes: it goes in as 4, low byte first, so
    that every bit of it is covered (an 11-bit ID is unchanged, and with it the contract's CRC).
    """
    if frame_id > 0xFFFF:
        return tuple((frame_id >> shift) & 0xFF for shift in (0, 8, 16, 24))
    return frame_id & 0xFF, (frame_id >> 8) & 0xFF


# -- the kinds ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class NoProtection:
    """No counter and no check value: a message whose sender protects nothing (every frame is taken as it is)."""

    kind: ClassVar[str] = "none"

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        """Nothing to write: the payload is left as it is."""

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        return None

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        return None

    @property
    def counter_modulo(self) -> int | None:
        return None

    def layout(self) -> tuple[BitField, ...]:
        return ()


@dataclass(frozen=True)
class AliveCounter:
    """An alive counter alone (no check value): a receiver can still see stale and lost frames."""

    counter_start_bit: int
    counter_bits: int = 4

    kind: ClassVar[str] = "counter"

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        _require(payload, self)
        _write_bits(payload, self.counter_start_bit, self.counter_bits, counter % (1 << self.counter_bits))

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        """Only the length can be wrong: there is no check value."""
        return None if len(payload) >= _needed_by(self) else LENGTH

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        _require(payload, self)
        return _read_bits(payload, self.counter_start_bit, self.counter_bits)

    @property
    def counter_modulo(self) -> int | None:
        return 1 << self.counter_bits

    def layout(self) -> tuple[BitField, ...]:
        return (BitField("counter_start_bit", "counter", self.counter_start_bit, self.counter_bits),)


class _CheckByteAndCounter:
    """What a check value in one byte and a little-endian counter field share (Crc8J1850, Checksum8).

    A subclass has the fields ``crc_byte``, ``counter_start_bit`` and ``counter_bits``, a
    ``check_value(payload, frame_id)``, and says what its byte is (``_what``) and the reason a
    wrong one is rejected with (``_reason``).
    """

    crc_byte: int
    counter_start_bit: int
    counter_bits: int
    _what: ClassVar[str]
    _reason: ClassVar[str]

    def check_value(self, payload: bytes | bytearray, frame_id: int) -> int:
        raise NotImplementedError

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        _require(payload, cast(Protection, self))
        _write_bits(payload, self.counter_start_bit, self.counter_bits, counter % (1 << self.counter_bits))
        payload[self.crc_byte] = self.check_value(payload, frame_id)

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        if len(payload) < _needed_by(self):
            return LENGTH
        return None if payload[self.crc_byte] == self.check_value(payload, frame_id) else self._reason

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        _require(payload, cast(Protection, self))
        return _read_bits(payload, self.counter_start_bit, self.counter_bits)

    @property
    def counter_modulo(self) -> int | None:
        return 1 << self.counter_bits

    def layout(self) -> tuple[BitField, ...]:
        return (
            BitField("crc_byte", self._what, 8 * self.crc_byte, 8),
            BitField("counter_start_bit", "counter", self.counter_start_bit, self.counter_bits),
        )


@dataclass(frozen=True)
class Crc8J1850(_CheckByteAndCounter):
    """The contract's own protection, placeable: counter field + CRC-8 SAE J1850 in one byte.

    The CRC (poly 0x1D, init 0xFF, final XOR 0xFF) runs over the identifier (2 bytes, low
    byte first; ``include_id`` False leaves it out), then every payload byte but the CRC's,
    in order. With the defaults it is :func:`dbc.codec.frame_crc` and ``etcs.dbc``'s layout
    (CRC ``0|8``, Counter ``8|4``).
    """

    crc_byte: int = 0
    counter_start_bit: int = 8
    counter_bits: int = 4
    include_id: bool = True

    kind: ClassVar[str] = "crc8_j1850"
    _what: ClassVar[str] = "CRC"
    _reason: ClassVar[str] = CRC

    def check_value(self, payload: bytes | bytearray, frame_id: int) -> int:
        """The CRC the payload should carry, from its other bytes as they are."""
        crc = 0xFF
        if self.include_id:
            crc = _crc8(CRC8_TABLE, crc, _id_bytes(frame_id))
        return _crc8(CRC8_TABLE, crc, _except_byte(payload, self.crc_byte)) ^ 0xFF


@dataclass(frozen=True)
class AutosarP1:
    """AUTOSAR E2E Profile 1 (PRS_E2EProtocol): 4-bit counter 0..14, CRC-8 over the data ID and the payload.

    The CRC is SAE J1850's polynomial with start value 0x00 and no final XOR (Profile 1
    chains Crc_CalculateCRC8 so that its 0xFF start and final XOR cancel), over the 16-bit
    data ID as ``data_id_mode`` says, then every payload byte but the CRC's, in order:

    - ``both``: low byte, then high byte;
    - ``alt``: the low byte when the counter is even, the high byte when it is odd;
    - ``low``: the low byte only (the high byte is never used);
    - ``nibble``: the low byte, then a 0x00 byte; the high byte's low nibble is sent in the
      payload instead, at ``data_id_nibble_start_bit`` (so the data ID has 12 bits).

    The data ID never travels on the bus (except the nibble): a frame of another message, or
    of this one with another layout, fails the CRC. Counter 15 is never sent (the counter
    wraps 14 -> 0) and a frame carrying it fails :meth:`check` with ``"counter"``.
    """

    data_id: int
    data_id_mode: str = "both"
    crc_byte: int = 0
    counter_start_bit: int = 8
    data_id_nibble_start_bit: int = 12

    kind: ClassVar[str] = "autosar_p1"
    counter_bits: ClassVar[int] = 4

    def check_value(self, payload: bytes | bytearray, frame_id: int = 0) -> int:
        """The CRC the payload should carry, from its bytes as they are (``alt`` reads the counter it carries)."""
        low, high = self.data_id & 0xFF, (self.data_id >> 8) & 0xFF
        mode = self.data_id_mode
        if mode == "both":
            id_bytes: tuple[int, ...] = (low, high)
        elif mode == "alt":
            id_bytes = (high,) if _read_bits(payload, self.counter_start_bit, 4) % 2 else (low,)
        elif mode == "low":
            id_bytes = (low,)
        else:  # nibble: the high byte goes in the payload, a zero byte in its place here
            id_bytes = (low, 0x00)
        return _crc8(CRC8_TABLE, _crc8(CRC8_TABLE, 0x00, id_bytes), _except_byte(payload, self.crc_byte))

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        """Counter (``counter % 15``: 15 is never written), the data ID nibble in ``nibble`` mode, then the CRC."""
        _require(payload, self)
        _write_bits(payload, self.counter_start_bit, 4, counter % P01_COUNTER_MODULO)
        if self.data_id_mode == "nibble":
            _write_bits(payload, self.data_id_nibble_start_bit, 4, (self.data_id >> 8) & 0x0F)
        payload[self.crc_byte] = self.check_value(payload)

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        """``"length"``, ``"counter"`` (15), or ``"crc"`` (also a wrong data ID nibble, as PRS counts it)."""
        if len(payload) < _needed_by(self):
            return LENGTH
        if _read_bits(payload, self.counter_start_bit, 4) >= P01_COUNTER_MODULO:
            return COUNTER
        if self.data_id_mode == "nibble" and _read_bits(payload, self.data_id_nibble_start_bit, 4) != (
            (self.data_id >> 8) & 0x0F
        ):
            return CRC
        return None if payload[self.crc_byte] == self.check_value(payload) else CRC

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        _require(payload, self)
        return _read_bits(payload, self.counter_start_bit, 4)

    @property
    def counter_modulo(self) -> int | None:
        return P01_COUNTER_MODULO

    def layout(self) -> tuple[BitField, ...]:
        fields: tuple[BitField, ...] = (
            BitField("crc_byte", "CRC", 8 * self.crc_byte, 8),
            BitField("counter_start_bit", "counter", self.counter_start_bit, 4),
        )
        if self.data_id_mode == "nibble":
            fields += (BitField("data_id_nibble_start_bit", "data ID nibble", self.data_id_nibble_start_bit, 4),)
        return fields


@dataclass(frozen=True)
class AutosarP2:
    """AUTOSAR E2E Profile 2: CRC in byte 0, counter 0..15 in the low nibble of byte 1 (fixed positions).

    CRC-8H2F (poly 0x2F, init 0xFF, final XOR 0xFF) over payload bytes 1..n-1, then the
    entry of ``data_id_list`` the counter selects: a data ID per counter value, so a frame
    replayed with another counter, or from another message, fails the CRC. The high nibble
    of byte 1 is the sender's data (covered by the CRC, left as it is).
    """

    data_id_list: tuple[int, ...]

    kind: ClassVar[str] = "autosar_p2"
    crc_byte: ClassVar[int] = 0
    counter_start_bit: ClassVar[int] = 8
    counter_bits: ClassVar[int] = 4

    def __post_init__(self) -> None:
        # A list (from YAML) or bytes become a tuple of ints: the value stays hashable and immutable.
        object.__setattr__(self, "data_id_list", tuple(self.data_id_list))

    def check_value(self, payload: bytes | bytearray, frame_id: int = 0) -> int:
        """The CRC the payload should carry, from bytes 1.. and the data ID of the counter it carries."""
        crc = _crc8(_H2F_TABLE, 0xFF, payload[1:])
        return _H2F_TABLE[crc ^ self.data_id_list[payload[1] & 0x0F]] ^ 0xFF

    def protect(self, payload: bytearray, frame_id: int, counter: int) -> None:
        _require(payload, self)
        payload[1] = (payload[1] & 0xF0) | (counter % P02_COUNTER_MODULO)
        payload[0] = self.check_value(payload)

    def check(self, payload: bytes | bytearray, frame_id: int) -> str | None:
        if len(payload) < 2:
            return LENGTH
        return None if payload[0] == self.check_value(payload) else CRC

    def counter_of(self, payload: bytes | bytearray) -> int | None:
        _require(payload, self)
        return payload[1] & 0x0F

    @property
    def counter_modulo(self) -> int | None:
        return P02_COUNTER_MODULO

    def layout(self) -> tuple[BitField, ...]:
        return (BitField("", "CRC", 0, 8), BitField("", "counter", 8, 4))


@dataclass(frozen=True)
class Checksum8(_CheckByteAndCounter):
    """An 8-bit checksum (``operation`` "sum": sum modulo 256, "xor": XOR) and a counter field.

    Over every payload byte but the checksum's (``include_id``: the identifier's 2 bytes,
    low byte first, before them). Weaker than a CRC (a sum misses two errors that cancel, a
    XOR two flips of the same bit in two bytes), but any single flipped bit changes either.
    Kind ``sum8`` or ``xor8``, from ``operation``.
    """

    operation: str
    crc_byte: int = 0
    counter_start_bit: int = 8
    counter_bits: int = 4
    include_id: bool = False

    _what: ClassVar[str] = "checksum"
    _reason: ClassVar[str] = CHECKSUM

    @property
    def kind(self) -> str:
        return f"{self.operation}8"

    def check_value(self, payload: bytes | bytearray, frame_id: int) -> int:
        """The checksum the payload should carry, from its other bytes as they are."""
        data: Iterable[int] = _except_byte(payload, self.crc_byte)
        if self.include_id:
            data = (*_id_bytes(frame_id), *data)
        if self.operation == "sum":
            return sum(data) & 0xFF
        return functools.reduce(int.__xor__, data, 0)


# -- fit and overlap ----------------------------------------------------------------------------


def _overlaps(fields: tuple[BitField, ...]) -> list[tuple[BitField, BitField]]:
    """Pairs (earlier, later) of fields that share bits: writing one would overwrite the other."""
    return [
        (a, b)
        for i, a in enumerate(fields)
        for b in fields[i + 1 :]
        if a.start_bit < b.end_bit and b.start_bit < a.end_bit
    ]


def _overlap_text(blamed: BitField, other: BitField) -> str:
    shared = f"{max(blamed.start_bit, other.start_bit)}..{min(blamed.end_bit, other.end_bit) - 1}"
    return f"expected the {blamed.what} apart from {other.describe()}, but got {_place(blamed)}, sharing bits {shared}"


def _payload_text(length: int) -> str:
    if length <= 0:
        return "an empty payload"
    return (
        f"the {length}-byte payload (byte 0)" if length == 1 else f"the {length}-byte payload (bytes 0..{length - 1})"
    )


def _place(f: BitField) -> str:
    """Where a field is, for "but got ...": its byte, or its bits."""
    if f.bits == 8 and f.start_bit % 8 == 0:
        return f"byte {f.start_bit // 8}"
    if f.start_bit < 0:
        return f"start bit {f.start_bit}"
    return f"bits {f.start_bit}..{f.end_bit - 1}"


def _at(where: str, key: str) -> str:
    return f"{where}.{key}" if key else where


def validate_fits(protection: Protection, length: int, *, where: str) -> list[str]:
    """What stops ``protection`` from working in a payload of ``length`` bytes: fields past its end, or overlapping.

    Empty when it fits. A message's DLC comes from the user's DBC, not from the protection
    spec, so a checker calls this once both are known.
    """
    problems = []
    fields = protection.layout()
    bits = 8 * length
    for f in fields:
        if f.start_bit < 0 or f.end_bit > bits:
            problems.append(
                f"{_at(where, f.key)}: expected the {f.what} inside {_payload_text(length)}, but got {_place(f)}"
            )
    problems += [f"{_at(where, b.key)}: {_overlap_text(b, a)}" for a, b in _overlaps(fields)]
    return problems


# -- from a spec --------------------------------------------------------------------------------


class _Missing:
    """The default of a key a spec must give."""


_REQUIRED = _Missing()
#: A key's check: the value → None when it is acceptable, else "expected ..., but got ...".
_Rule = Callable[[object], str | None]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _got(value: object) -> str:
    """What the user wrote, for "but got ...", shortened so a message stays one line (a list: how long)."""
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} values"
    return describe_given(value)


def _integer(low: int, high: int, *, step: int = 1, shown: Callable[[int], str] = str) -> _Rule:
    expected = f"an integer in {shown(low)}..{shown(high)}" + (f", a multiple of {step}" if step > 1 else "")

    def rule(value: object) -> str | None:
        if isinstance(value, int) and not isinstance(value, bool) and low <= value <= high and value % step == 0:
            return None
        return f"expected {expected}, but got {_got(value)}"

    return rule


def _boolean(value: object) -> str | None:
    return None if isinstance(value, bool) else f"expected true or false, but got {_got(value)}"


def _choice(options: tuple[str, ...]) -> _Rule:
    def rule(value: object) -> str | None:
        if isinstance(value, str) and value in options:
            return None
        return f"expected one of {', '.join(map(repr, options))}, but got {_got(value)}"

    return rule


def _data_id_list(value: object) -> str | None:
    expected = f"expected a list of {P02_DATA_ID_COUNT} integers in 0..255"
    if not isinstance(value, (list, tuple)) or len(value) != P02_DATA_ID_COUNT:
        return f"{expected}, but got {_got(value)}"
    bad = next((i for i, v in enumerate(value) if not (_is_int(v) and 0 <= v <= 0xFF)), None)
    return None if bad is None else f"{expected}, but got {_got(value[bad])} at index {bad}"


def _hex(value: int) -> str:
    return f"0x{value:X}" if value else "0"


_COUNTER_KEYS: dict[str, tuple[object, _Rule]] = {
    "counter_start_bit": (8, _integer(0, _MAX_BITS - 1)),
    "counter_bits": (4, _integer(1, MAX_COUNTER_BITS)),
}
_CHECK_BYTE: dict[str, tuple[object, _Rule]] = {"crc_byte": (0, _integer(0, MAX_PAYLOAD_BYTES - 1))}

#: Per kind: how to build it, and its keys (default or _REQUIRED, rule).
_KINDS: dict[str, tuple[Callable[..., Protection], dict[str, tuple[object, _Rule]]]] = {
    NoProtection.kind: (NoProtection, {}),
    AliveCounter.kind: (
        AliveCounter,
        {
            "counter_start_bit": (_REQUIRED, _COUNTER_KEYS["counter_start_bit"][1]),
            "counter_bits": _COUNTER_KEYS["counter_bits"],
        },
    ),
    Crc8J1850.kind: (Crc8J1850, {**_CHECK_BYTE, **_COUNTER_KEYS, "include_id": (True, _boolean)}),
    AutosarP1.kind: (
        AutosarP1,
        {
            "data_id": (_REQUIRED, _integer(0, 0xFFFF, shown=_hex)),
            "data_id_mode": ("both", _choice(P01_DATA_ID_MODES)),
            **_CHECK_BYTE,
            "counter_start_bit": (8, _integer(0, _MAX_BITS - 4, step=4)),
            "data_id_nibble_start_bit": (12, _integer(0, _MAX_BITS - 4, step=4)),
        },
    ),
    AutosarP2.kind: (AutosarP2, {"data_id_list": (_REQUIRED, _data_id_list)}),
    "sum8": (functools.partial(Checksum8, "sum"), {**_CHECK_BYTE, **_COUNTER_KEYS, "include_id": (False, _boolean)}),
    "xor8": (functools.partial(Checksum8, "xor"), {**_CHECK_BYTE, **_COUNTER_KEYS, "include_id": (False, _boolean)}),
}
KINDS = tuple(_KINDS)


def _cross_problems(protection: Protection, given: Mapping[str, object], where: str) -> list[str]:
    """Rules between keys, once each key is right alone: fields that overlap or end past a CAN FD frame."""
    problems = []
    for f in protection.layout():
        if f.end_bit > _MAX_BITS:
            problems.append(
                f"{_at(where, f.key)}: expected the {f.what} inside {_payload_text(MAX_PAYLOAD_BYTES)}, "
                f"but got {_place(f)}"
            )
    for a, b in _overlaps(protection.layout()):
        # Name the key the user wrote when only one of the two was written (the other is a default).
        blamed, other = (a, b) if a.key in given and b.key not in given else (b, a)
        problems.append(f"{_at(where, blamed.key)}: {_overlap_text(blamed, other)}")
    if isinstance(protection, AutosarP1) and protection.data_id_mode == "nibble" and protection.data_id > 0x0FFF:
        problems.append(
            f"{where}.data_id: expected an integer in 0..0xFFF (in 'nibble' mode only the high byte's low nibble "
            f"is sent), but got the number {protection.data_id} ({_hex(protection.data_id)})"
        )
    return problems


def protection_from(spec: Mapping[str, object], *, where: str) -> Protection:
    """Build a protection from a plain mapping (``{"kind": "autosar_p1", "data_id": 0x123, ...}``, as YAML gives it).

    Raises :class:`ConfigError` with one problem per bad key, each ``f"{where}.{key}:
    expected ..., but got ..."``: an unknown kind (listing the known ones), a missing,
    unknown, mistyped or out-of-range key, and fields that overlap. Whether the fields fit
    the message's length is :func:`validate_fits`'s, once the DBC is known.
    """
    if not isinstance(spec, Mapping):
        raise ConfigError([f"{where}: expected a mapping with a 'kind', but got {_got(spec)}"])
    kind = spec.get("kind")
    if not isinstance(kind, str) or kind not in _KINDS:
        raise ConfigError([f"{where}.kind: expected one of {', '.join(map(repr, KINDS))}, but got {_got(kind)}"])
    build, keys = _KINDS[kind]
    problems = []
    values: dict[str, object] = {}
    for key, (default, rule) in keys.items():
        if key not in spec:
            if default is _REQUIRED:
                problems.append(f"{where}.{key}: expected a value (kind '{kind}' needs it), but got nothing")
            else:
                values[key] = default
            continue
        problem = rule(spec[key])
        if problem is None:
            values[key] = spec[key]
        else:
            problems.append(f"{where}.{key}: {problem}")
    allowed = f"a key of kind '{kind}' ({', '.join(keys)})" if keys else f"no other key (kind '{kind}' takes none)"
    for key in spec:
        if key != "kind" and key not in keys:
            close = difflib.get_close_matches(key, list(keys), n=1) if isinstance(key, str) else []
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            problems.append(f"{where}.{shorten(str(key))}: expected {allowed}, but got an unknown key{hint}")
    if problems:
        raise ConfigError(problems)
    protection = build(**values)
    problems = _cross_problems(protection, spec, where)
    if problems:
        raise ConfigError(problems)
    return protection
