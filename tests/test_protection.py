"""The protection layer against AUTOSAR's published vectors, an independent implementation, and the contract.

:mod:`dbc.protection` computes every CRC itself; ``autosar-e2e`` (import name ``e2e``, a
C implementation of AUTOSAR's E2E library) is the oracle for Profiles 1 and 2, and
:func:`dbc.codec.frame_crc` for the contract's own CRC. The oracle is imported, not
skipped: without it these tests must fail, not pass quietly.
"""

from __future__ import annotations

from typing import Any

import pytest
from e2e import p01, p02
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import crc8_j1850, frame_crc
from dbc.contract import load_contract
from dbc.protection import (
    KINDS,
    AliveCounter,
    AutosarP1,
    AutosarP2,
    Checksum8,
    Crc8J1850,
    NoProtection,
    Protection,
    protection_from,
    validate_fits,
)
from etcs_common.errors import ConfigError

EXAMPLES = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FEW = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ORACLE_MODE = {
    "both": p01.E2E_P01_DATAID_BOTH,
    "alt": p01.E2E_P01_DATAID_ALT,
    "low": p01.E2E_P01_DATAID_LOW,
    "nibble": p01.E2E_P01_DATAID_NIBBLE,
}
MODES = tuple(ORACLE_MODE)

# -- AUTOSAR PRS E2E Protocol R22-11 vectors ------------------------------------------------------

#: Profile 1, DataID 0x123, 8 zero bytes, CRC in byte 0, counter in bits 8..11, nibble in 12..15:
#: (byte 0, byte 1) for counters 0 and 1 (Tables 6.18-6.27).
P01_VECTORS = {
    "both": [(0xCC, 0x00), (0x91, 0x01)],
    "alt": [(0xCE, 0x00), (0x02, 0x01)],
    "low": [(0xCE, 0x00), (0x93, 0x01)],
    "nibble": [(0x2A, 0x10), (0x77, 0x11)],
}
#: Profile 2, DataIDList 0x01..0x10, 8 zero bytes: the CRC (byte 0) for counter c = 0..15 (Tables 6.34-6.36).
P02_LIST = tuple(range(0x01, 0x11))
P02_CRCS = [0x0E, 0x1B, 0x98, 0x31, 0x0D, 0x18, 0x9B, 0x65, 0x08, 0x1D, 0x9E, 0x37, 0x0B, 0x1E, 0x9D, 0xCD]


def oracle_p01(payload: bytes, data_id: int, mode: str, offset: int, counter: int) -> bytearray:
    """autosar-e2e's Profile 1 frame: CRC in byte ``offset``, counter in the low nibble of the next byte."""
    data = bytearray(payload)
    data[offset + 1] = (data[offset + 1] & 0xF0) | counter
    p01.e2e_p01_protect(data, data_id, data_id_mode=ORACLE_MODE[mode], offset=offset, increment_counter=False)
    return data


def oracle_p01_ok(payload: bytes | bytearray, data_id: int, mode: str, offset: int) -> bool:
    return p01.e2e_p01_check(bytearray(payload), data_id, data_id_mode=ORACLE_MODE[mode], offset=offset)


def oracle_p02(payload: bytes, data_id_list: bytes, counter: int) -> bytearray:
    data = bytearray(payload)
    data[1] = (data[1] & 0xF0) | counter
    p02.e2e_p02_protect(data, data_id_list, increment_counter=False)
    return data


def p01_at(data_id: int, mode: str, offset: int) -> AutosarP1:
    """Our Profile 1 laid out as the oracle lays it out for ``offset``."""
    counter = 8 * (offset + 1)
    return AutosarP1(data_id, mode, crc_byte=offset, counter_start_bit=counter, data_id_nibble_start_bit=counter + 4)


@pytest.mark.parametrize("mode", MODES)
def test_p01_prs_vectors(mode: str) -> None:
    protection = AutosarP1(0x123, mode)
    for counter, expected in enumerate(P01_VECTORS[mode]):
        ours = bytearray(8)
        protection.protect(ours, 0x7FF, counter)
        assert (ours[0], ours[1]) == expected
        assert ours[2:] == bytes(6)
        assert protection.check(ours, 0x7FF) is None
        assert protection.counter_of(ours) == counter
        theirs = oracle_p01(bytes(8), 0x123, mode, 0, counter)
        assert (theirs[0], theirs[1]) == expected, "the oracle disagrees with the PRS"


def test_p02_prs_vectors() -> None:
    protection = AutosarP2(P02_LIST)
    for counter, crc in enumerate(P02_CRCS):
        ours = bytearray(8)
        protection.protect(ours, 0, counter)
        assert (ours[0], ours[1]) == (crc, counter), f"counter {counter}"
        assert protection.check(ours, 0) is None
        assert oracle_p02(bytes(8), bytes(P02_LIST), counter) == ours, "the oracle disagrees with the PRS"


# -- Profile 1 and 2 against the oracle -----------------------------------------------------------


@st.composite
def p01_cases(draw: st.DrawFn) -> tuple[str, int, int, bytes, int]:
    mode = draw(st.sampled_from(MODES))
    data_id = draw(st.integers(0, 0x0FFF if mode == "nibble" else 0xFFFF))
    payload = draw(st.binary(min_size=2, max_size=8))
    offset = draw(st.integers(0, len(payload) - 2))
    return mode, data_id, offset, payload, draw(st.integers(0, 14))


@EXAMPLES
@given(p01_cases())
def test_p01_equals_oracle(case: tuple[str, int, int, bytes, int]) -> None:
    mode, data_id, offset, payload, counter = case
    protection = p01_at(data_id, mode, offset)
    ours = bytearray(payload)
    protection.protect(ours, 0, counter)
    theirs = oracle_p01(payload, data_id, mode, offset, counter)
    assert ours == theirs
    assert protection.check(theirs, 0) is None
    assert oracle_p01_ok(ours, data_id, mode, offset)
    assert protection.counter_of(ours) == counter


@EXAMPLES
@given(st.binary(min_size=16, max_size=16), st.binary(min_size=2, max_size=8), st.integers(0, 15))
def test_p02_equals_oracle(data_id_list: bytes, payload: bytes, counter: int) -> None:
    protection = AutosarP2(tuple(data_id_list))
    ours = bytearray(payload)
    protection.protect(ours, 0, counter)
    theirs = oracle_p02(payload, data_id_list, counter)
    assert ours == theirs
    assert protection.check(theirs, 0) is None
    assert p02.e2e_p02_check(bytearray(ours), data_id_list)
    assert protection.counter_of(ours) == counter
    assert ours[1] >> 4 == payload[1] >> 4, "the high nibble of byte 1 is the sender's data"


def test_p01_counter_15_is_never_written_and_never_accepted() -> None:
    """PRS: the counter runs 0..14 and wraps 14 -> 0; protect takes ``counter % 15``, so 15 writes 0."""
    protection = AutosarP1(0x123, "both")
    fifteen, zero = bytearray(8), bytearray(8)
    protection.protect(fifteen, 0, 15)
    protection.protect(zero, 0, 0)
    assert fifteen == zero
    assert protection.counter_modulo == 15
    assert [protection.counter_of(_protected(protection, c)) for c in range(14, 32)] == [14, *range(15), 0, 1]
    # A frame carrying 15 with a CRC that matches it: refused by us and by the oracle.
    frame = bytearray(8)
    frame[1] = 0x0F
    frame[0] = protection.check_value(frame)
    assert protection.check(frame, 0) == "counter"
    assert not oracle_p01_ok(frame, 0x123, "both", 0)


def test_p01_wrong_data_id_nibble_is_a_crc_error() -> None:
    """A frame of data ID 0x223 (CRC right for what it carries) is not one of 0x123, in nibble mode too."""
    ours, other = AutosarP1(0x123, "nibble"), AutosarP1(0x223, "nibble")
    frame = _protected(other, 3)
    assert other.check(frame, 0) is None
    assert ours.check(frame, 0) == "crc"
    assert not oracle_p01_ok(frame, 0x123, "nibble", 0)


def _protected(protection: Protection, counter: int, payload: bytes = bytes(8), frame_id: int = 0x123) -> bytearray:
    data = bytearray(payload)
    protection.protect(data, frame_id, counter)
    return data


# -- the contract's CRC ---------------------------------------------------------------------------


@EXAMPLES
@given(st.integers(0, 0x7FF), st.binary(min_size=1, max_size=8), st.integers(0, 15))
def test_crc8_j1850_at_byte_0_is_the_contracts_crc(frame_id: int, payload: bytes, counter: int) -> None:
    protection = Crc8J1850()
    assert protection.check_value(payload, frame_id) == frame_crc(frame_id, payload)
    if len(payload) < 2:
        return  # the counter (bits 8..11) needs byte 1
    ours = _protected(protection, counter, payload, frame_id)
    expected = bytearray(payload)
    expected[1] = (expected[1] & 0xF0) | counter
    expected[0] = frame_crc(frame_id, expected)
    assert ours == expected
    assert protection.check(ours, frame_id) is None
    assert protection.counter_of(ours) == counter
    assert Crc8J1850(include_id=False).check_value(payload, frame_id) == crc8_j1850(payload[1:])


def test_crc8_j1850_accepts_the_contracts_frames() -> None:
    """Every message of etcs.dbc, as FrameEncoder sends it over a counter wrap, passes the default Crc8J1850."""
    contract = load_contract()
    protection = Crc8J1850()
    for message in contract.database.messages:
        encoder = contract.encoder(message.name)
        for sent in range(18):
            frame = encoder.encode({})
            assert protection.check(frame.data, frame.arbitration_id) is None
            assert protection.counter_of(frame.data) == sent % 16
            assert protection.check(frame.data, frame.arbitration_id ^ 1) == "crc", "another ID's frame"


@st.composite
def placed_fields(draw: st.DrawFn, *, max_counter_bits: int = 8) -> tuple[int, int, int, int]:
    """(length, check byte, counter start bit, counter bits): a counter that fits and misses the check byte."""
    length = draw(st.integers(1, 8))
    check_byte = draw(st.integers(0, length - 1))
    free = [b for b in range(8 * length) if b // 8 != check_byte]
    bits = draw(st.integers(1, max_counter_bits))
    starts = [s for s in free if s + bits <= 8 * length and all(b // 8 != check_byte for b in range(s, s + bits))]
    if not starts:
        bits = 1
        starts = free
    if not starts:  # a 1-byte payload whose only byte is the check value: no room for a counter
        return 2, 0, 8, 1
    return length, check_byte, draw(st.sampled_from(starts)), bits


@EXAMPLES
@given(placed_fields(), st.data())
def test_crc8_j1850_anywhere_protect_then_check(fields: tuple[int, int, int, int], data: st.DataObject) -> None:
    length, crc_byte, start, bits = fields
    protection = Crc8J1850(crc_byte, start, bits, include_id=data.draw(st.booleans()))
    payload = data.draw(st.binary(min_size=length, max_size=length))
    frame_id, counter = data.draw(st.integers(0, 0x7FF)), data.draw(st.integers(0, 1000))
    frame = _protected(protection, counter, payload, frame_id)
    assert validate_fits(protection, length, where="w") == []
    assert protection.check(frame, frame_id) is None
    assert protection.counter_of(frame) == counter % (1 << bits)
    untouched = [b for b in range(8 * length) if b // 8 != crc_byte and not start <= b < start + bits]
    assert all(_bit(frame, b) == _bit(payload, b) for b in untouched), "protect wrote outside its fields"


def _bit(payload: bytes | bytearray, bit: int) -> int:
    return (payload[bit // 8] >> (bit % 8)) & 1


# -- single flipped bits --------------------------------------------------------------------------

#: Every kind with a check value, in a few layouts. For these, any single flipped bit of a
#: protected frame (payload, counter, check value) is detected: CRC-8 polynomials with more
#: than one term catch every 1-bit error; a sum changes by ±2^k (k < 8), never 0 mod 256; a XOR
#: changes in bit k. The data IDs of the two AUTOSAR profiles here are the PRS's.
CHECKED: list[Protection] = [
    Crc8J1850(),
    Crc8J1850(crc_byte=7, counter_start_bit=0, counter_bits=8, include_id=False),
    Crc8J1850(crc_byte=3, counter_start_bit=14, counter_bits=4),
    *(AutosarP1(0x123, mode) for mode in MODES),
    AutosarP1(0x123, "nibble", crc_byte=7, counter_start_bit=0, data_id_nibble_start_bit=52),
    AutosarP2(P02_LIST),
    Checksum8("sum"),
    Checksum8("xor"),
    Checksum8("sum", crc_byte=5, counter_start_bit=60, counter_bits=4, include_id=True),
    Checksum8("xor", crc_byte=2, counter_start_bit=28, counter_bits=8, include_id=True),
]


def _flipped(frame: bytes | bytearray, bit: int) -> bytearray:
    out = bytearray(frame)
    out[bit // 8] ^= 1 << (bit % 8)
    return out


@FEW
@given(st.sampled_from(CHECKED), st.binary(min_size=8, max_size=8), st.integers(0, 0x7FF), st.integers(0, 1000))
def test_any_single_flipped_bit_is_detected(
    protection: Protection, payload: bytes, frame_id: int, counter: int
) -> None:
    frame = _protected(protection, counter, payload, frame_id)
    assert protection.check(frame, frame_id) is None
    for bit in range(64):
        assert protection.check(_flipped(frame, bit), frame_id) is not None, f"{protection}: bit {bit}"


def test_any_single_flipped_bit_is_detected_for_every_counter() -> None:
    """The flips of counter bits, exhaustively for every counter value, on zero payloads."""
    for protection in CHECKED:
        modulo = protection.counter_modulo
        assert modulo is not None
        for counter in range(modulo):
            frame = _protected(protection, counter)
            for bit in range(64):
                assert protection.check(_flipped(frame, bit), 0x123) is not None, f"{protection}: {counter}, bit {bit}"


@EXAMPLES
@given(st.binary(min_size=16, max_size=16), st.binary(min_size=2, max_size=8), st.integers(0, 15))
def test_p02_flipped_bits_what_holds_for_any_data_id_list(data_id_list: bytes, payload: bytes, counter: int) -> None:
    """Any data ID list: a flip outside the counter is always caught; a counter flip is caught as the oracle catches it.

    A flipped counter bit changes byte 1 and which data ID enters the CRC at once; for one
    value of the new counter's data ID in 256 the two cancel (see the next test), so an
    arbitrary list does not catch every counter flip. The PRS list does (above).
    """
    protection = AutosarP2(tuple(data_id_list))
    frame = _protected(protection, counter, payload)
    for bit in range(8 * len(frame)):
        bad = _flipped(frame, bit)
        if 8 <= bit < 12:
            assert (protection.check(bad, 0) is None) == p02.e2e_p02_check(bytearray(bad), data_id_list)
        else:
            assert protection.check(bad, 0) == "crc", f"bit {bit}"


def test_p02_counter_flip_escapes_with_an_unlucky_data_id_list() -> None:
    """The limit stated above, shown: the data ID of counter 1 chosen so that a flip 0 -> 1 keeps the CRC right."""
    base = list(P02_LIST)
    frame = _protected(AutosarP2(tuple(base)), 0)
    escapes = []
    for data_id in range(256):
        protection = AutosarP2(tuple([base[0], data_id, *base[2:]]))
        if protection.check(_flipped(frame, 8), 0) is None:
            escapes.append(data_id)
    assert len(escapes) == 1, "exactly one data ID in 256 lets the flip through"
    assert p02.e2e_p02_check(_flipped(frame, 8), bytes([base[0], escapes[0], *base[2:]]))


@EXAMPLES
@given(st.integers(0, 0xFFFF), st.binary(min_size=2, max_size=8), st.integers(0, 14))
def test_p01_alt_flipped_bits_what_holds_for_any_data_id(data_id: int, payload: bytes, counter: int) -> None:
    """Alternating mode, like Profile 2: only a flip of the counter's lowest bit (it swaps the ID byte) can escape."""
    protection = AutosarP1(data_id, "alt")
    frame = _protected(protection, counter, payload)
    for bit in range(8 * len(frame)):
        bad = _flipped(frame, bit)
        if bit == 8:
            assert (protection.check(bad, 0) is None) == oracle_p01_ok(bad, data_id, "alt", 0)
        else:
            assert protection.check(bad, 0) is not None, f"bit {bit}"


# -- counters -------------------------------------------------------------------------------------

COUNTED: list[Protection] = [
    AliveCounter(0),
    AliveCounter(counter_start_bit=13, counter_bits=7),
    AliveCounter(counter_start_bit=40, counter_bits=16),
    *CHECKED,
]


@pytest.mark.parametrize("protection", COUNTED, ids=repr)
def test_the_layouts_used_here_fit_8_bytes(protection: Protection) -> None:
    assert validate_fits(protection, 8, where="w") == []


@FEW
@given(st.sampled_from(COUNTED), st.binary(min_size=8, max_size=8), st.integers(-1000, 1000))
def test_counter_of_returns_what_protect_wrote(protection: Protection, payload: bytes, counter: int) -> None:
    modulo = protection.counter_modulo
    assert modulo is not None
    frame = _protected(protection, counter, payload)
    assert protection.counter_of(frame) == counter % modulo
    assert protection.check(frame, 0x123) is None


def test_no_protection_does_nothing() -> None:
    protection = NoProtection()
    frame = bytearray(b"\x01\x02\x03")
    protection.protect(frame, 0x123, 5)
    assert frame == b"\x01\x02\x03"
    assert protection.check(frame, 0x123) is None
    assert protection.check(b"", 0x123) is None
    assert protection.counter_of(frame) is None
    assert protection.counter_modulo is None
    assert protection.layout() == ()


def test_checksum_values() -> None:
    """Worked by hand: counter 3 in byte 1, then bytes 0x10, 0xF0, 0x05; the ID 0x123 adds 0x23 and 0x01."""
    payload = bytes([0, 0, 0x10, 0xF0, 0x05])
    assert _protected(Checksum8("sum"), 3, payload)[:2] == bytes([0x08, 0x03])  # 0x108 mod 256
    assert _protected(Checksum8("xor"), 3, payload)[:2] == bytes([0xE6, 0x03])
    assert _protected(Checksum8("sum", include_id=True), 3, payload)[0] == (0x08 + 0x23 + 0x01) & 0xFF
    assert _protected(Checksum8("xor", include_id=True), 3, payload)[0] == 0xE6 ^ 0x23 ^ 0x01
    assert Checksum8("sum").kind == "sum8"
    assert Checksum8("xor").kind == "xor8"
    bad = _protected(Checksum8("sum"), 3, payload)
    bad[4] ^= 0x40
    assert Checksum8("sum").check(bad, 0) == "checksum"


@pytest.mark.parametrize("protection", COUNTED, ids=repr)
def test_short_payloads(protection: Protection) -> None:
    """A frame too short for the layout is a length error at check; protect refuses it and never grows it."""
    needed = max(-(-f.end_bit // 8) for f in protection.layout())
    short = bytearray(needed - 1)
    assert protection.check(bytes(short), 0) == "length"
    with pytest.raises(ValueError, match="needs a payload of at least"):
        protection.protect(short, 0, 1)
    assert len(short) == needed - 1
    with pytest.raises(ValueError, match="needs a payload of at least"):
        protection.counter_of(bytes(short))


# -- from a spec ----------------------------------------------------------------------------------

WHERE = "scenario.yaml: messages.EngineData.protection"

BUILT: list[tuple[dict[str, Any], Protection]] = [
    ({"kind": "none"}, NoProtection()),
    ({"kind": "counter", "counter_start_bit": 0}, AliveCounter(0, 4)),
    ({"kind": "counter", "counter_start_bit": 56, "counter_bits": 8}, AliveCounter(56, 8)),
    ({"kind": "crc8_j1850"}, Crc8J1850()),
    (
        {"kind": "crc8_j1850", "crc_byte": 7, "counter_start_bit": 0, "counter_bits": 2, "include_id": False},
        Crc8J1850(7, 0, 2, include_id=False),
    ),
    ({"kind": "autosar_p1", "data_id": 0x123}, AutosarP1(0x123)),
    (
        {
            "kind": "autosar_p1",
            "data_id": 0x123,
            "data_id_mode": "nibble",
            "crc_byte": 2,
            "counter_start_bit": 24,
            "data_id_nibble_start_bit": 28,
        },
        AutosarP1(0x123, "nibble", 2, 24, 28),
    ),
    ({"kind": "autosar_p1", "data_id": 0xFFFF, "data_id_mode": "alt"}, AutosarP1(0xFFFF, "alt")),
    ({"kind": "autosar_p2", "data_id_list": list(P02_LIST)}, AutosarP2(P02_LIST)),
    ({"kind": "sum8"}, Checksum8("sum")),
    ({"kind": "xor8", "include_id": True, "crc_byte": 7, "counter_start_bit": 0}, Checksum8("xor", 7, 0, 4, True)),
]


@pytest.mark.parametrize(("spec", "expected"), BUILT, ids=lambda v: repr(v)[:60])
def test_protection_from_builds_the_dataclass(spec: dict[str, Any], expected: Protection) -> None:
    built = protection_from(spec, where=WHERE)
    assert built == expected
    assert type(built) is type(expected)
    assert built.kind == spec["kind"]
    assert hash(built) == hash(expected)


def test_every_kind_is_covered() -> None:
    assert set(KINDS) == {spec["kind"] for spec, _ in BUILT}


P1 = {"kind": "autosar_p1", "data_id": 0x123}
J1850 = {"kind": "crc8_j1850"}
P2 = {"kind": "autosar_p2", "data_id_list": list(P02_LIST)}

#: (spec, the one key its problem names, a fragment of that problem).
BAD: list[tuple[Any, str, str]] = [
    ([1, 2], "", "a mapping with a 'kind', but got a list"),
    ({}, "kind", "'none', 'counter', 'crc8_j1850', 'autosar_p1', 'autosar_p2', 'sum8', 'xor8', but got nothing"),
    ({"kind": "crc"}, "kind", "but got the string 'crc'"),
    ({"kind": 5}, "kind", "but got the number 5"),
    ({"kind": "autosar_p1"}, "data_id", "expected a value"),
    ({"kind": "autosar_p2"}, "data_id_list", "expected a value"),
    ({"kind": "counter"}, "counter_start_bit", "expected a value"),
    ({**P1, "data_id": "0x123"}, "data_id", "an integer in 0..0xFFFF, but got the string '0x123'"),
    ({**P1, "data_id": True}, "data_id", "but got a boolean (True)"),
    ({**P1, "data_id": 0x10000}, "data_id", "but got the number 65536"),
    ({**P1, "data_id": -1}, "data_id", "but got the number -1"),
    ({**P1, "data_id": None}, "data_id", "but got nothing"),
    ({**P1, "data_id_mode": "high"}, "data_id_mode", "one of 'both', 'alt', 'low', 'nibble'"),
    ({**P1, "data_id": 0x1123, "data_id_mode": "nibble"}, "data_id", "0..0xFFF"),
    ({**P1, "counter_start_bit": 10}, "counter_start_bit", "a multiple of 4, but got the number 10"),
    ({**P1, "data_id_mode": "nibble", "data_id_nibble_start_bit": 6}, "data_id_nibble_start_bit", "multiple of 4"),
    (
        {**P1, "counter_start_bit": 4},
        "counter_start_bit",
        "apart from the CRC (byte 0), but got bits 4..7, sharing bits 4..7",
    ),
    ({**P1, "data_id_mode": "nibble", "data_id_nibble_start_bit": 8}, "data_id_nibble_start_bit", "apart from"),
    ({**P1, "crc_byte": 1}, "crc_byte", "the CRC apart from the counter (bits 8..11), but got byte 1"),
    ({**J1850, "crc_byte": 64}, "crc_byte", "an integer in 0..63, but got the number 64"),
    ({**J1850, "crc_byte": 1.0}, "crc_byte", "but got the number 1.0"),
    ({**J1850, "counter_bits": 0}, "counter_bits", "an integer in 1..16"),
    ({**J1850, "counter_bits": 17}, "counter_bits", "an integer in 1..16"),
    ({**J1850, "counter_start_bit": -1}, "counter_start_bit", "an integer in 0..511"),
    ({**J1850, "counter_start_bit": 510}, "counter_start_bit", "inside the 64-byte payload"),
    ({**J1850, "include_id": "yes"}, "include_id", "true or false, but got the string 'yes'"),
    ({**J1850, "crc_byte": 1}, "crc_byte", "apart from the counter"),
    ({**J1850, "crc_byte": 1, "counter_start_bit": 12}, "counter_start_bit", "apart from the CRC (byte 1)"),
    ({**J1850, "crc_bytes": 1}, "crc_bytes", "unknown key (did you mean 'crc_byte'?)"),
    ({"kind": "sum8", "operation": "xor"}, "operation", "unknown key"),
    ({"kind": "none", "counter_start_bit": 8}, "counter_start_bit", "kind 'none' takes none"),
    ({**P2, "data_id_list": list(range(15))}, "data_id_list", "16 integers in 0..255, but got a list of 15 values"),
    ({**P2, "data_id_list": [*range(15), 256]}, "data_id_list", "but got the number 256 at index 15"),
    ({**P2, "data_id_list": [True] * 16}, "data_id_list", "but got a boolean (True) at index 0"),
    ({**P2, "data_id_list": "0123456789abcdef"}, "data_id_list", "but got the string '0123456789abcdef'"),
    ({**P2, "crc_byte": 1}, "crc_byte", "a key of kind 'autosar_p2' (data_id_list)"),
]


@pytest.mark.parametrize(("spec", "key", "fragment"), BAD, ids=lambda v: repr(v)[:50])
def test_protection_from_names_the_bad_key(spec: Any, key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as caught:
        protection_from(spec, where=WHERE)
    (problem,) = caught.value.problems
    assert problem.startswith(f"{WHERE}.{key}: expected " if key else f"{WHERE}: expected "), problem
    assert ", but got " in problem
    assert fragment in problem, problem


def test_protection_from_lists_every_bad_key_at_once() -> None:
    spec = {"kind": "autosar_p1", "data_id_mode": "high", "crc_byte": -1, "extra": 1}
    with pytest.raises(ConfigError) as caught:
        protection_from(spec, where=WHERE)
    keys = sorted(p.removeprefix(f"{WHERE}.").split(":")[0] for p in caught.value.problems)
    assert keys == ["crc_byte", "data_id", "data_id_mode", "extra"]


def test_protection_from_keeps_long_values_short() -> None:
    with pytest.raises(ConfigError) as caught:
        protection_from({"kind": "x" * 10_000}, where=WHERE)
    assert len(caught.value.problems[0]) < 300


# -- fit ------------------------------------------------------------------------------------------


def test_validate_fits() -> None:
    assert validate_fits(Crc8J1850(), 8, where="w") == []
    assert validate_fits(Crc8J1850(), 2, where="w") == []
    assert validate_fits(NoProtection(), 0, where="w") == []
    assert validate_fits(AutosarP2(P02_LIST), 2, where="w") == []
    assert validate_fits(AutosarP1(0x123, "nibble", crc_byte=7, counter_start_bit=0, data_id_nibble_start_bit=4), 8,
                         where="w") == []  # fmt: skip

    (crc,) = validate_fits(Crc8J1850(crc_byte=8, counter_start_bit=0), 8, where="w")
    assert crc == "w.crc_byte: expected the CRC inside the 8-byte payload (bytes 0..7), but got byte 8"
    (counter,) = validate_fits(AliveCounter(60, 8), 8, where="w")
    assert counter.startswith("w.counter_start_bit: expected the counter inside the 8-byte payload")
    assert "bits 60..67" in counter
    (short,) = validate_fits(Crc8J1850(), 1, where="w")
    assert short.startswith("w.counter_start_bit: ")
    (p2,) = validate_fits(AutosarP2(P02_LIST), 1, where="w")
    assert p2.startswith("w: expected the counter inside the 1-byte payload (byte 0)")
    (negative,) = validate_fits(AliveCounter(-2), 8, where="w")
    assert negative.endswith("but got start bit -2")

    (overlap,) = validate_fits(Crc8J1850(crc_byte=1), 8, where="w")
    assert overlap == (
        "w.counter_start_bit: expected the counter apart from the CRC (byte 1), but got bits 8..11, sharing bits 8..11"
    )
    assert validate_fits(Crc8J1850(crc_byte=1, counter_start_bit=4), 2, where="w") == [], "adjacent, not overlapping"
    assert validate_fits(AliveCounter(60, 4), 8, where="w") == [], "ends on the last bit"
    (one_bit,) = validate_fits(Crc8J1850(crc_byte=1, counter_start_bit=5), 2, where="w")
    assert one_bit.endswith("but got bits 5..8, sharing bits 8..8")
    (one_bit,) = validate_fits(Crc8J1850(crc_byte=0, counter_start_bit=7), 2, where="w")
    assert one_bit.endswith("but got bits 7..10, sharing bits 7..7")
    (nibble,) = validate_fits(AutosarP1(0x123, "nibble", data_id_nibble_start_bit=8), 8, where="w")
    assert nibble.startswith("w.data_id_nibble_start_bit: expected the data ID nibble apart from the counter")
    assert validate_fits(AutosarP1(0x123, "both", data_id_nibble_start_bit=8), 8, where="w") == [], "no nibble sent"
    assert len(validate_fits(Checksum8("sum", crc_byte=9, counter_start_bit=80), 8, where="w")) == 2
    assert len(validate_fits(Checksum8("sum", crc_byte=9, counter_start_bit=72), 8, where="w")) == 3, "and overlap"


def test_an_extended_identifier_is_covered_whole_by_the_crc() -> None:
    """A 29-bit ID goes into the CRC as 4 bytes: IDs that differ only above bit 15 give different CRCs."""
    protection = Crc8J1850()
    payloads = []
    for frame_id in (0x18FF1000, 0x18FE1000, 0x00FF1000):
        payload = bytearray(8)
        protection.protect(payload, frame_id, 3)
        payloads.append(bytes(payload))
        assert protection.check(payload, frame_id) is None
    assert len(set(payloads)) == 3
    assert protection.check(bytearray(payloads[0]), 0x18FE1000) == "crc"
