"""The codec generated from the DBC gives, bit for bit, what the cantools path gives.

Every comparison runs both paths in this test run: :func:`dbc.codec.message_codec` (the
generated code) against :func:`dbc.codec.reference_codec` (cantools, as the contract used it
before), on hypothesis-drawn values and payloads, on Motorola/signed/odd-length/float layouts
of a DBC written here and of real DBC files, through the receiver on hostile frames, and over
a whole lock-step run (trace and candump log byte for byte).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
from cantools.database.can import Message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import MessageCodec, message_codec, reference_codec
from dbc.contract import Contract, FrameEncoder, FrameReceiver, frame_crc, load_contract
from hil.rig.closed_loop import run_virtual
from tests.conftest import REALDATA, case

EXAMPLES = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CONTRACT = load_contract()
ETCS = {m.name: m for m in CONTRACT.database.messages}

#: Layouts etcs.dbc does not use: Motorola fields (one crossing bytes, one of 1 bit), signed
#: odd lengths, a negative scale, an integer scale with an offset, a float and a double, a
#: signal without a range, and a 64-bit Motorola field.
OTHER_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 512 Motorola: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 11|4@0+ (1,0) [0|15] "" B
 SG_ Wide : 23|13@0- (0.01,-3) [-40|40] "" B
 SG_ Flag : 26|1@0+ (1,0) [0|1] "" B
 SG_ Odd : 25|7@0- (-0.5,0) [-30|30] "" B
 SG_ Step : 47|10@0+ (2,100) [100|2000] "" B
 SG_ Tail : 34|3@0+ (1,0) [0|7] "" B
 SG_ Last : 53|14@0- (0.25,1.5) [-2000|2000] "" B
BO_ 513 Floats: 8 A
 SG_ Single : 0|32@1- (1,0) [-1e30|1e30] "" B
 SG_ Scaled : 32|32@1- (0.5,1) [0|0] "" B
BO_ 514 Double: 8 A
 SG_ Value : 0|64@1- (1,0) [0|0] "" B
BO_ 515 Mixed: 6 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Little : 8|11@1- (0.1,0) [-100|100] "" B
 SG_ Big : 31|9@0+ (3,0) [0|1500] "" B
 SG_ Free : 40|8@1+ (1,0) [0|0] "" B
BO_ 516 Long: 8 A
 SG_ Whole : 7|64@0- (1,0) [0|0] "" B
SIG_VALTYPE_ 513 Single : 1;
SIG_VALTYPE_ 513 Scaled : 1;
SIG_VALTYPE_ 514 Value : 2;
"""
#: Real DBCs (cantools' test files, opendbc) with Motorola, negative-scale and float signals.
REAL_DBCS = (
    "cantools/motohawk.dbc",
    "cantools/signed.dbc",
    "cantools/vehicle.dbc",
    "cantools/issue_636_negative_scaling.dbc",
    "cantools/big_numbers.dbc",
    "cantools/floating_point.dbc",
    "cantools/padding_bit_order.dbc",
    "opendbc/toyota_prius_2010_pt.dbc",
    "opendbc/gm_global_a_powertrain_generated.dbc",
)


def other_messages() -> list[Message]:
    db = cantools.database.load_string(OTHER_DBC, database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    return list(db.messages)


def real_messages() -> list[Message]:
    messages = []
    for name in REAL_DBCS:
        path = REALDATA / "dbc" / name
        if path.exists():
            db = cantools.database.load_file(path, strict=False)
            assert isinstance(db, cantools.database.can.Database)
            messages += [m for m in db.messages if not m.is_multiplexed() and m.length > 0]
    return messages


def exact(values: dict[str, Any]) -> dict[str, tuple[str, Any]]:
    """Values compared by type and bits (a float's hex tells -0.0 from 0.0; NaN payloads aside)."""

    def bits(v: Any) -> Any:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else v.hex()
        return v

    return {name: (type(v).__name__, bits(v)) for name, v in values.items()}


def outcome(function: Any, *args: Any) -> tuple[str, Any]:
    """What a call gave: its result, or the type (and FrameError message) of what it raised."""
    try:
        result = function(*args)
    except Exception as exc:  # both paths must raise the same
        return "raised", (type(exc).__name__, str(exc) if type(exc).__name__ == "FrameError" else "")
    return "returned", bytes(result) if isinstance(result, bytearray) else result


def physical(signal: Any) -> st.SearchStrategy[Any]:
    """Inside, at and beyond the signal's range, rounding ties, ints and bools, and non-finite values."""
    low = signal.minimum if signal.minimum is not None else -1e6
    high = signal.maximum if signal.maximum is not None else 1e6
    span = max(high - low, 1.0)
    ties = st.integers(-(2**16), 2**16).map(lambda n: (n + 0.5) * signal.scale + signal.offset)
    return st.one_of(
        st.floats(low - span, high + span),
        st.sampled_from([low, high, math.nextafter(low, -math.inf), math.nextafter(high, math.inf), 0.0, -0.0]),
        ties,
        st.integers(-(2**20), 2**20),
        st.booleans(),
        st.floats(allow_nan=True, allow_infinity=True),
    )


@st.composite
def value_sets(draw: st.DrawFn, message: Message) -> dict[str, Any]:
    if draw(st.booleans()):  # what a node gives: every signal but the CRC and the counter (the fast path)
        names = draw(st.permutations([s.name for s in message.signals if s.name not in ("CRC", "Counter")]))
    else:
        names = draw(st.lists(st.sampled_from([s.name for s in message.signals]), unique=True))
    by_name = {s.name: s for s in message.signals}
    values = {name: draw(physical(by_name[name])) for name in names}
    if draw(st.integers(0, 20)) == 0:
        values["NoSuchSignal"] = 1.0
    return values


def assert_same_encoding(message: Message, values: dict[str, Any], counter: int) -> None:
    generated, reference = message_codec(message), reference_codec(message)
    assert generated.generated and not reference.generated
    assert outcome(generated.encode, values, counter) == outcome(reference.encode, values, counter), generated.source


def assert_same_decoding(generated: MessageCodec, reference: MessageCodec, payload: bytes) -> None:
    assert exact(generated.decode(payload)) == exact(reference.decode(payload))
    assert exact(generated.decode_raw(payload)) == exact(reference.decode_raw(payload))
    checked, expected = generated.check(payload), reference.check(payload)
    assert (exact(checked) if isinstance(checked, dict) else checked) == (
        exact(expected) if isinstance(expected, dict) else expected
    )


@pytest.mark.parametrize("name", sorted(ETCS))
@EXAMPLES
@given(data=st.data(), counter=st.integers(0, 15))
def test_etcs_frames_are_cantools_frames(name: str, data: st.DataObject, counter: int) -> None:
    message = ETCS[name]
    assert_same_encoding(message, data.draw(value_sets(message)), counter)


@pytest.mark.parametrize("name", sorted(ETCS))
@EXAMPLES
@given(data=st.data())
def test_etcs_payloads_decode_as_cantools_decodes(name: str, data: st.DataObject) -> None:
    message = ETCS[name]
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    if data.draw(st.booleans()):  # half with a right CRC, so the range checks run
        payload = bytes(message_codec(message).encode(reference_codec(message).decode_raw(payload), 0))
    assert_same_decoding(message_codec(message), reference_codec(message), payload)


@pytest.mark.parametrize("message", other_messages(), ids=lambda m: m.name)
@EXAMPLES
@given(data=st.data(), counter=st.integers(0, 40))
def test_motorola_signed_float_layouts(message: Message, data: st.DataObject, counter: int) -> None:
    values = data.draw(value_sets(message))
    if any(s.is_float for s in message.signals):  # struct and bitstruct agree on finite floats only
        values = {k: v for k, v in values.items() if not isinstance(v, float) or math.isfinite(v)}
    assert_same_encoding(message, values, counter)
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    assert_same_decoding(message_codec(message), reference_codec(message), payload)


def test_real_dbcs_decode_and_encode_alike() -> None:
    messages = real_messages()
    if not messages:
        pytest.skip(f"no real DBC files under {REALDATA / 'dbc'}")
    rng = np.random.default_rng(7)
    for message in messages:
        generated, reference = message_codec(message), reference_codec(message)
        for _ in range(40):
            payload = rng.integers(0, 256, message.length, dtype=np.uint8).tobytes()
            assert_same_decoding(generated, reference, payload)
            values = reference.decode(payload)
            values = {k: v for k, v in values.items() if not isinstance(v, float) or math.isfinite(v)}
            assert outcome(generated.encode, values, 3) == outcome(reference.encode, values, 3), message.name


def test_float_beyond_single_precision_saturates_as_bitstruct_does() -> None:
    message = next(m for m in other_messages() if m.name == "Floats")
    payload = message_codec(message).encode({"Scaled": 1e300}, 0)
    assert struct.unpack("<f", payload[4:8])[0] == math.inf
    assert payload == reference_codec(message).encode({"Scaled": 1e300}, 0)


# -- the contract's nodes: encoders and receivers with either codec --------------------------


def test_frame_encoders_send_the_same_frames() -> None:
    rng = np.random.default_rng(3)
    for message in ETCS.values():
        fast, slow = FrameEncoder(message), FrameEncoder(message, reference_codec)
        for _ in range(40):
            values = {s.name: float(rng.uniform(-2, 2) * (s.maximum or 1)) for s in message.signals}
            a, b = fast.encode(values, timestamp=1.5), slow.encode(values, timestamp=1.5)
            assert (a.arbitration_id, bytes(a.data), a.timestamp, a.is_extended_id) == (
                b.arbitration_id,
                bytes(b.data),
                b.timestamp,
                b.is_extended_id,
            )


@st.composite
def hostile_frames(draw: st.DrawFn) -> can.Message:
    message = draw(st.sampled_from(list(ETCS.values())))
    kind = draw(st.integers(0, 9))
    if kind < 5:  # a good frame of any message, sometimes with a value past its range or a repeated counter
        values = draw(value_sets(message))
        values = {k: v for k, v in values.items() if k != "NoSuchSignal" and math.isfinite(v)}
        data = message_codec(message).encode(values, draw(st.integers(0, 15)))
        if kind == 4:  # a raw value at the end of its bits, past a narrow range, with a right CRC
            signal = draw(st.sampled_from(message.signals))
            raw = reference_codec(message).decode_raw(data)
            raw[signal.name] = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
            data = bytearray(message.encode(raw, scaling=False, strict=False))
            data[0] = frame_crc(message.frame_id, data)
    else:
        data = bytearray(draw(st.binary(min_size=0, max_size=8)))
    return can.Message(
        arbitration_id=draw(st.sampled_from([message.frame_id, message.frame_id, 0x7FF, 0x101])),
        data=data,
        is_extended_id=kind == 6,
        is_remote_frame=kind == 7 and draw(st.booleans()),
        is_error_frame=kind == 8 and draw(st.booleans()),
        is_fd=kind == 9 and draw(st.booleans()),
        check=False,
    )


def received(receiver: FrameReceiver, frames: list[can.Message]) -> list[tuple[Any, ...]]:
    out = []
    for msg in frames:
        r = receiver.receive(msg)
        out.append((r.outcome, r.message, r.reason, exact(r.values) if r.values is not None else None))
    return out


@pytest.mark.parametrize(
    ("accept", "own"),
    [
        (("ETC_Command", "ETC_ControllerDiag", "ETC_RigFaultCommand"), ("ETC_Status", "ETC_Sensors", "ETC_Target")),
        (("ETC_Status", "ETC_Sensors", "ETC_Target", "ETC_Limits"), ("ETC_Command", "ETC_ControllerDiag")),
    ],
)
@EXAMPLES
@given(frames=st.lists(hostile_frames(), max_size=40))
def test_receivers_judge_hostile_frames_alike(accept: tuple[str, ...], own: tuple[str, ...], frames: list[Any]) -> None:
    fast = FrameReceiver(CONTRACT, accept, own)
    slow = FrameReceiver(CONTRACT, accept, own, reference_codec)
    assert received(fast, frames) == received(slow, frames)
    assert fast.stats == slow.stats


# -- a whole lock-step run, generated codec against cantools ---------------------------------


def _run(contract: Contract, log: Path, name: str) -> tuple[bytes, dict[str, bytes]]:
    scenario, params = case(name)
    run = run_virtual(scenario, params, contract, "lockstep", log_path=log)
    trace = run.emulator.trace
    return log.read_bytes(), {"trace": trace.data.tobytes()}


@pytest.mark.parametrize("name", ["faults/tps_disagreement", "realistic/case1"])
def test_lockstep_run_is_byte_identical_with_either_codec(name: str, tmp_path: Path) -> None:
    fast = _run(load_contract(), tmp_path / "generated.log", name)
    slow = _run(load_contract(codec=reference_codec), tmp_path / "cantools.log", name)
    assert fast[0] == slow[0] and len(fast[0]) > 0
    assert fast[1] == slow[1]
