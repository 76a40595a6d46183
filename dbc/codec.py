"""A codec per message, generated at load time from cantools' signal objects.

For each message of the DBC, Python source is written from its signals (start bit, length,
byte order, signedness, float type, scale, offset, minimum, maximum) and compiled into three
functions: ``encode`` (physical values and the alive counter → payload with the contract's
CRC in byte 0), ``decode`` (payload → physical values) and ``decode_raw`` (payload → raw
values). They give what the cantools path gives (the reference, :func:`reference_encode`
and :func:`reference_decode`, kept for the tests) bit for bit, with integer shifts and masks
on the payload read as one integer instead of cantools' per-call dict and bitstruct work.
No layout is written by hand; ``MessageCodec.source`` shows what was generated.

Values are clipped to the signal's DBC range first, as a sensor or DAC saturates at full
scale; a non-finite value raises :class:`FrameError`. Multiplexed and container messages
(none in ``etcs.dbc``) keep the cantools path.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

from cantools.database.can import Message, Signal
from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
)

from dbc.names import COUNTER_SIGNAL, CRC_SIGNAL
from etcs_common.errors import FrameError


def crc8_table(poly: int) -> tuple[int, ...]:
    """The MSB-first lookup table of an 8-bit CRC polynomial: ``table[c ^ byte]`` advances the CRC by one byte."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


#: CRC-8 SAE J1850 (poly 0x1D), the contract's CRC: the one table every module and the log decoder use.
CRC8_TABLE = crc8_table(0x1D)


def crc8_j1850(data: Iterable[int]) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final XOR 0xFF), as AUTOSAR's Crc_CalculateCRC8."""
    crc = 0xFF
    for byte in data:
        crc = CRC8_TABLE[crc ^ byte]
    return crc ^ 0xFF


def crc_seed(arbitration_id: int) -> int:
    """The contract's CRC register after the identifier's two bytes (little endian): where every frame's CRC starts."""
    return CRC8_TABLE[CRC8_TABLE[0xFF ^ (arbitration_id & 0xFF)] ^ ((arbitration_id >> 8) & 0xFF)]


def frame_crc(arbitration_id: int, payload: bytes | bytearray) -> int:
    """The contract's CRC: identifier (2 bytes, little endian), then payload bytes 1.. (byte 0 is the CRC)."""
    table = CRC8_TABLE
    crc = crc_seed(arbitration_id)
    for byte in payload[1:]:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def _limits(signal: Signal) -> tuple[float, float]:
    low = signal.minimum if signal.minimum is not None else -math.inf
    high = signal.maximum if signal.maximum is not None else math.inf
    return low, high


def bits_range(signal: Signal) -> tuple[float, float]:
    """The physical values an integer signal's bits can carry, low to high."""
    raw_low = -(1 << (signal.length - 1)) if signal.is_signed else 0
    raw_high = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
    low, high = sorted((raw_low * signal.scale + signal.offset, raw_high * signal.scale + signal.offset))
    return low, high


def signal_range(signal: Signal) -> tuple[float, float]:
    """A signal's physical range: the DBC's [min|max], else what its bits can carry (a float: unbounded)."""
    if signal.is_float:
        return _limits(signal)
    ends = bits_range(signal)
    low = signal.minimum if signal.minimum is not None else ends[0]
    high = signal.maximum if signal.maximum is not None else ends[1]
    return float(low), float(high)


class BitPlacement(NamedTuple):
    """Where a signal's raw bits sit in a payload read as one integer: its LSB's shift, and the byte order read."""

    shift: int
    big_endian: bool


def bit_placement(signal: Signal, payload_bytes: int) -> BitPlacement:
    """The placement of ``signal`` in a payload of ``payload_bytes`` bytes, read little endian for an Intel signal and
    big endian for a Motorola one, so that either is one shift and mask (negative: it runs past the payload's end)."""
    if signal.byte_order == "big_endian":
        # cantools' start bit of a Motorola signal is its MSB (sawtooth numbering): count it from the top.
        msb = 8 * (signal.start // 8) + (7 - signal.start % 8)
        return BitPlacement(8 * payload_bytes - msb - signal.length, True)
    return BitPlacement(signal.start, False)


def narrow_ranges(message: Message) -> list[tuple[str, float, float]]:
    """The signals a receiver range-checks: those whose DBC range is narrower than their bits carry, with it."""
    out = []
    for sig in message.signals:
        if sig.is_float:
            out.append((sig.name, *_limits(sig)))
            continue
        ends = bits_range(sig)
        low, high = signal_range(sig)
        tolerance = abs(sig.scale) * 1e-6
        if low > ends[0] + tolerance or high < ends[1] - tolerance:
            out.append((sig.name, low, high))
    return out


# -- the reference: cantools, as FrameEncoder and FrameReceiver used it ------------------------


class _Clipper:
    """FrameEncoder's check of the given values: 0 where not given, clipped to the range, never non-finite."""

    def __init__(self, message: Message) -> None:
        self._name = message.name
        self._limits = {s.name: _limits(s) for s in message.signals}
        self._zero = {s.name: 0 for s in message.signals}

    def __call__(self, values: Mapping[str, float]) -> dict[str, float]:
        data: dict[str, float] = dict(self._zero)
        for name, value in values.items():
            low, high = self._limits[name]
            if low <= value <= high:
                data[name] = value
            elif math.isfinite(value):
                data[name] = low if value < low else high
            else:
                raise FrameError(f"{self._name}.{name}: expected a finite value, but got {value!r}")
        return data


def _reference_encoder(message: Message) -> Callable[[Mapping[str, float], int], bytearray]:
    clip = _Clipper(message)

    def encode(values: Mapping[str, float], counter: int) -> bytearray:
        data = clip(values)
        data[COUNTER_SIGNAL] = counter
        # Values are clipped to their ranges above, so cantools' strict re-check is redundant.
        payload = bytearray(message.encode(data, scaling=True, padding=False, strict=False))
        payload[0] = frame_crc(message.frame_id, payload)
        return payload

    return encode


def reference_encode(message: Message, values: Mapping[str, float], counter: int) -> bytearray:
    """The payload through cantools: clip, encode with scaling, then the counter and the CRC."""
    return _reference_encoder(message)(values, counter)


def reference_decode(message: Message, payload: bytes | bytearray, *, scaling: bool = True) -> dict[str, float]:
    """The signals through cantools (no value tables)."""
    return cast(dict[str, float], message.decode(bytes(payload), decode_choices=False, scaling=scaling))


# -- the generated codec ------------------------------------------------------------------------


@dataclass(frozen=True)
class MessageCodec:
    """Encoder and decoders of one message (``generated`` False: the cantools reference path)."""

    name: str
    frame_id: int
    length: int
    #: (physical values by signal name, alive counter) → payload, CRC in byte 0. Signals not
    #: given are 0; an unknown name raises KeyError; a given Counter is checked, then replaced.
    encode: Callable[[Mapping[str, float], int], bytearray]
    #: payload of ``length`` bytes → physical values in the DBC's signal order.
    decode: Callable[[bytes | bytearray], dict[str, float]]
    decode_raw: Callable[[bytes | bytearray], dict[str, float]]
    #: payload of ``length`` bytes → its decoded values, or why a receiver rejects it: "crc"
    #: (byte 0), "decode" (cantools could not), "range" (a signal outside its DBC range).
    check: Callable[[bytes | bytearray], dict[str, float] | str]
    generated: bool
    source: str = ""


class _RefusedError(Exception):
    """A value the fast path does not take: the reference loop names the problem."""


def _effective_conversion(signal: Signal) -> BaseConversion:
    """The conversion cantools applies to numbers (a value table's inner linear conversion)."""
    conversion = signal.conversion
    if conversion.choices is None:
        return conversion
    return BaseConversion.factory(scale=conversion.scale, offset=conversion.offset, is_float=conversion.is_float)


@dataclass(frozen=True)
class _Field:
    """Where a signal's raw bits sit: in the payload read as one integer, little or big endian."""

    shift: int
    big_endian: bool
    length: int
    signed: bool
    is_float: bool

    @classmethod
    def of(cls, signal: Signal, message_length: int) -> _Field:
        shift, big = bit_placement(signal, message_length)
        return cls(shift, big, signal.length, signal.is_signed, signal.is_float)

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1


def _float_bits(fmt: str, bits_format: str) -> Callable[[float], int]:
    def bits(value: float) -> int:
        try:
            packed = struct.pack(fmt, value)
        except OverflowError:  # bitstruct, as cantools packs, casts a too large double to ±inf
            packed = struct.pack(fmt, math.copysign(math.inf, value))
        return cast(int, struct.unpack(bits_format, packed)[0])

    return bits


def _bits_float(fmt: str, bits_format: str) -> Callable[[int], float]:
    def value(bits: int) -> float:
        return cast(float, struct.unpack(fmt, struct.pack(bits_format, bits))[0])

    return value


def _overflow(layouts: tuple[tuple[bool, int], ...], raws: tuple[int, ...]) -> None:
    """Raise the error bitstruct raises (through cantools) for the first raw value its field cannot carry."""
    for (signed, length), raw in zip(layouts, raws, strict=True):
        if signed and not -(1 << (length - 1)) <= raw < 1 << (length - 1):
            raise OverflowError(f"Signed integer value {raw} out of range.")
        if not signed and raw < 0:
            raise OverflowError("can't convert negative int to unsigned")
        if not signed and raw >> length:
            raise OverflowError(f"Unsigned integer value {raw} out of range.")


class _Source:
    """Lines of generated code, and the constants they name that have no exact literal."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.namespace: dict[str, Any] = {}

    def const(self, value: object) -> str:
        if type(value) is int or (type(value) is float and math.isfinite(value)):
            return repr(value)  # repr of an int or a finite float reads back as the same object value
        name = f"_k{len(self.namespace)}"
        self.namespace[name] = value
        return name

    def add(self, line: str) -> None:
        self.lines.append(line)


def _raw_expression(src: _Source, conversion: BaseConversion, value: str) -> str:
    """cantools' ``numeric_scaled_to_raw`` of ``value``, inlined for its two common conversions."""
    if type(conversion) is IdentityConversion:
        return value if conversion.is_float else f"round({value})"
    if type(conversion) is LinearConversion:
        # v - 0 is v (also -0.0), so a zero offset is left out.
        shifted = f"({value} - {src.const(conversion.offset)})" if conversion.offset != 0 else value
        scaled = f"{shifted} / {src.const(conversion.scale)}"
        return f"{scaled}" if conversion.is_float else f"round({scaled})"
    return f"{src.const(conversion.numeric_scaled_to_raw)}({value})"  # LinearIntegerConversion: its divmod path


def _scaled_expression(src: _Source, conversion: BaseConversion, raw: str) -> str:
    """cantools' ``raw_to_scaled`` of ``raw`` (no value tables), inlined."""
    if type(conversion) is IdentityConversion:
        return raw
    if type(conversion) in (LinearConversion, LinearIntegerConversion):
        return f"{raw} * {src.const(conversion.scale)} + {src.const(conversion.offset)}"
    return f"{src.const(conversion.raw_to_scaled)}({raw}, False)"


def _raw_read(src: _Source, field: _Field) -> str:
    word = "big" if field.big_endian else "word"
    bits = f"(({word} >> {field.shift}) & {field.mask})" if field.shift else f"({word} & {field.mask})"
    if field.is_float:
        fmt = ("<f", "<I") if field.length == 32 else ("<d", "<Q")
        return f"{src.const(_bits_float(*fmt))}{bits}"
    if field.signed:
        sign = 1 << (field.length - 1)
        return f"(({bits} ^ {sign}) - {sign})"
    return bits


def _generate(message: Message, *, contract_crc: bool = True) -> tuple[str, dict[str, Any]]:
    """The source of ``encode``, ``decode`` and ``decode_raw`` for ``message``, and their constants.

    ``contract_crc`` False: a message of another layout, whose protection is not this
    contract's: ``encode`` writes no CRC and no counter, ``check`` checks the ranges only.
    """
    signals = list(message.signals)
    fields = [_Field.of(s, message.length) for s in signals]
    conversions = [_effective_conversion(s) for s in signals]
    src = _Source()
    src.namespace.update(_MISSING=_MISSING, _RefusedError=_RefusedError, _isfinite=math.isfinite, _overflow=_overflow)
    clip = _Clipper(message)
    src.namespace["_refuse"] = lambda values, exc: _refuse(message.name, clip, values, exc)
    src.namespace["_from_bytes"] = int.from_bytes
    src.namespace["_crc"] = CRC8_TABLE
    add = src.add

    add("def encode(values, counter):")
    # Phase 1, fast: the values a node gives, every signal but the CRC and the counter, each in its
    # range. Anything else (a signal missing or extra, a value to clip or refuse) takes the full check.
    given = [(k, s) for k, s in enumerate(signals) if not (contract_crc and s.name in (CRC_SIGNAL, COUNTER_SIGNAL))]
    add("    try:")
    add(f"        if len(values) != {len(given)}:")
    add("            raise _RefusedError")
    for k, signal in enumerate(signals):
        if signal.name == CRC_SIGNAL and contract_crc:
            add(f"        v{k} = 0")
        elif signal.name == COUNTER_SIGNAL and contract_crc:
            add(f"        v{k} = counter")
        else:
            add(f"        v{k} = values[{signal.name!r}]")
    ranges = " and ".join(f"{src.const(_limits(s)[0])} <= v{k} <= {src.const(_limits(s)[1])}" for k, s in given)
    add(f"        if not ({ranges or 'True'}):")
    add("            raise _RefusedError")
    add("    except Exception:")
    # Phase 1 in full, as FrameEncoder did for every given value: range check and clipping.
    add("        get = values.get")
    add("        try:")
    add("            found = 0")
    for k, signal in enumerate(signals):
        low_text, high_text = (src.const(x) for x in _limits(signal))
        add(f"            v{k} = get({signal.name!r}, _MISSING)")
        add(f"            if v{k} is _MISSING:")
        add(f"                v{k} = 0")
        add("            else:")
        add("                found += 1")
        add(f"                if not ({low_text} <= v{k} <= {high_text}):")
        add(f"                    if _isfinite(v{k}):")
        add(f"                        v{k} = {low_text} if v{k} < {low_text} else {high_text}")
        add("                    else:")
        add("                        raise _RefusedError")
        if signal.name == COUNTER_SIGNAL and contract_crc:
            add(f"            v{k} = counter")
    add("            if found != len(values):")
    add("                raise _RefusedError")
    add("        except Exception as exc:")
    add("            _refuse(values, exc)")
    # Phase 2, as cantools in signal order: physical → raw.
    for k, conversion in enumerate(conversions):
        add(f"    r{k} = {_raw_expression(src, conversion, f'v{k}')}")
    # Phase 3: the bit ranges, one test for all fields (a raw value fits its L bits when, offset
    # by half the range if signed, nothing is left after shifting it right by L).
    bits = []
    for k, field in enumerate(fields):
        if field.is_float:
            fmt = ("<f", "<I") if field.length == 32 else ("<d", "<Q")
            add(f"    r{k} = {src.const(_float_bits(*fmt))}(r{k})")
        elif field.signed:
            bits.append(f"((r{k} + {1 << (field.length - 1)}) >> {field.length})")
        else:
            bits.append(f"(r{k} >> {field.length})")
    if bits:
        # On overflow, bitstruct's error for the first field it packs: Motorola fields in
        # network order, then Intel ones last first.
        order = sorted((k for k, f in enumerate(fields) if f.big_endian), key=lambda k: -fields[k].shift)
        order += [k for k, f in reversed(list(enumerate(fields))) if not f.big_endian]
        order = [k for k in order if not fields[k].is_float]
        layouts = src.const(tuple((fields[k].signed, fields[k].length) for k in order))
        add(f"    if {' | '.join(bits)}:")
        add(f"        _overflow({layouts}, ({''.join(f'r{k}, ' for k in order)}))")
    # Phase 4: the bits into the payload, then the CRC over the identifier and bytes 1...
    for word, big in (("word", False), ("big", True)):
        if big and not any(f.big_endian for f in fields):
            continue
        parts = [
            (f"(r{k} & {f.mask})" if f.signed and not f.is_float else f"r{k}") + (f" << {f.shift}" if f.shift else "")
            for k, f in enumerate(fields)
            if f.big_endian == big
        ]
        add(f"    {word} = {' | '.join(parts) if parts else '0'}")
    length = message.length
    if any(f.big_endian for f in fields):
        add(f"    word |= _from_bytes(big.to_bytes({length}, 'big'), 'little')")
    add(f"    payload = bytearray(word.to_bytes({length}, 'little'))")
    frame_id = message.frame_id
    seed = crc_seed(frame_id)

    def add_crc() -> None:
        """``crc`` := the contract's CRC over the identifier (``seed``) and bytes 1.. of ``payload``, unrolled."""
        add(f"    crc = {seed}")
        for index in range(1, length):
            add(f"    crc = _crc[crc ^ payload[{index}]]")

    if contract_crc:
        add_crc()
        add("    payload[0] = crc ^ 255")
    add("    return payload")

    for function, scaled in (("decode", True), ("decode_raw", False)):
        add("")
        add(f"def {function}(payload):")
        add("    word = _from_bytes(payload, 'little')")
        if any(f.big_endian for f in fields):
            add("    big = _from_bytes(payload, 'big')")
        add("    return {")
        for signal, field, conversion in zip(signals, fields, conversions, strict=True):
            raw = _raw_read(src, field)
            add(f"        {signal.name!r}: {_scaled_expression(src, conversion, raw) if scaled else raw},")
        add("    }")

    # check: what a receiver checks after the length, in its order: CRC, then the narrow ranges.
    add("")
    add("def check(payload):")
    if contract_crc:
        add_crc()
        add("    if payload[0] != crc ^ 255:")
        add("        return 'crc'")
    add("    word = _from_bytes(payload, 'little')")
    if any(f.big_endian for f in fields):
        add("    big = _from_bytes(payload, 'big')")
    narrow = {name: (low, high) for name, low, high in narrow_ranges(message)}
    for k, (signal, field, conversion) in enumerate(zip(signals, fields, conversions, strict=True)):
        add(f"    s{k} = {_scaled_expression(src, conversion, _raw_read(src, field))}")
        if signal.name in narrow:
            low, high = narrow[signal.name]
            # As the receiver compared them: as floats, finite (implied by two finite ends).
            compared = f"s{k}" if type(conversion) is LinearConversion else f"float(s{k})"
            finite = "" if math.isfinite(low) and math.isfinite(high) else f"_isfinite({compared}) and "
            add(f"    if not ({finite}{src.const(low)} <= {compared} <= {src.const(high)}):")
            add("        return 'range'")
    add("    return {" + ", ".join(f"{s.name!r}: s{k}" for k, s in enumerate(signals)) + "}")
    return "\n".join(src.lines) + "\n", src.namespace


_MISSING = object()


def _refuse(name: str, clip: _Clipper, values: Mapping[str, float], exc: Exception) -> None:
    """Raise what the reference's loop over the given values raises (in their order), else ``exc``."""
    clip(values)
    if not isinstance(exc, _RefusedError):
        raise exc
    raise AssertionError(f"{name}: the generated check refused values the reference takes")


def _reference_check(message: Message) -> Callable[[bytes | bytearray], dict[str, float] | str]:
    ranges = narrow_ranges(message)

    def check(payload: bytes | bytearray) -> dict[str, float] | str:
        if payload[0] != frame_crc(message.frame_id, payload):
            return "crc"
        try:
            values = reference_decode(message, payload)
        except Exception:  # cantools raises several types on malformed payloads
            return "decode"
        for signal, low, high in ranges:
            value = float(values[signal])
            if not (math.isfinite(value) and low <= value <= high):
                return "range"
        return values

    return check


def reference_codec(message: Message) -> MessageCodec:
    """The cantools path behind the codec's interface."""
    return MessageCodec(
        message.name,
        message.frame_id,
        message.length,
        encode=_reference_encoder(message),
        decode=lambda payload: reference_decode(message, payload),
        decode_raw=lambda payload: reference_decode(message, payload, scaling=False),
        check=_reference_check(message),
        generated=False,
    )


def generated(message: Message) -> bool:
    """Whether the generator takes ``message`` (not a multiplexed or container one, no odd float widths)."""
    odd_float = any(s.is_float and s.length not in (32, 64) for s in message.signals)
    return not (message.is_multiplexed() or message.is_container or message.length == 0 or odd_float)


def payload_codec(message: Message) -> MessageCodec:
    """The generated codec of a message of another layout (no contract CRC or counter), for :mod:`dbc.mapping`.

    Only for a message :func:`generated` takes; its ``check`` checks the narrow ranges only.
    """
    return _compiled_codec(message, contract_crc=False)


def message_codec(message: Message) -> MessageCodec:
    """The generated codec of ``message`` (the cantools path for a multiplexed or container message)."""
    if not generated(message):
        return reference_codec(message)
    return _compiled_codec(message, contract_crc=True)


def _compiled_codec(message: Message, *, contract_crc: bool) -> MessageCodec:
    source, namespace = _generate(message, contract_crc=contract_crc)
    exec(compile(source, f"<codec {message.name}>", "exec"), namespace)  # source built above from the signals only
    return MessageCodec(
        message.name,
        message.frame_id,
        message.length,
        encode=namespace["encode"],
        decode=namespace["decode"],
        decode_raw=namespace["decode_raw"],
        check=namespace["check"],
        generated=True,
        source=source,
    )
