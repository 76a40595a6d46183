"""The bus contract: DBC rules, codec round trips, counters, CRC and what receivers reject."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.codec import crc8_j1850, narrow_ranges
from dbc.contract import (
    COMMAND,
    LIMITS,
    SENSORS,
    STATUS,
    TARGET,
    Contract,
    Received,
    dbc_path,
    frame_crc,
    load_contract,
)
from dbc.messages import parse_measurement, parse_status
from emulator.model.params import Realism, SensorConfig
from etcs_common.errors import ContractError, FrameError
from etcs_common.signals import Measurement
from etcs_common.throttle import PlantParams
from tests.conftest import REALDATA

E2E = {"CRC", "Counter"}


def test_dbc_rules(contract: Contract) -> None:
    db = contract.database
    ids = {m.name: m.frame_id for m in db.messages}
    assert all(m.frame_id < 0x800 and not m.is_extended_frame and m.length <= 8 for m in db.messages)
    assert ids[COMMAND] < min(v for k, v in ids.items() if k != COMMAND)  # the command wins arbitration
    for message in db.messages:
        assert message.cycle_time, message.name
        assert message.comment, message.name
        for signal in message.signals:
            assert signal.comment, f"{message.name}.{signal.name} has no comment"
            assert signal.minimum is not None and signal.maximum is not None
            if signal.name not in E2E and signal.length > 1 and signal.name != "Law":
                assert signal.unit, f"{message.name}.{signal.name} has no unit"
    status = contract.message(STATUS).get_signal_by_name("ThrottleAngle")
    assert status.scale <= 1e-4 and status.minimum <= 0 and status.maximum >= 1.6
    volts = contract.message(COMMAND).get_signal_by_name("VoltageRequest")
    assert volts.is_signed and volts.scale <= 1e-3


def test_dbc_is_package_data_and_loads_strictly() -> None:
    assert dbc_path().name == "etcs.dbc"
    cantools.database.load_file(dbc_path(), strict=True)


def test_crc_is_sae_j1850() -> None:
    assert crc8_j1850(b"123456789") == 0x4B  # the catalogue check value of CRC-8/SAE-J1850
    assert frame_crc(0x110, b"\x00\xab\xcd") == crc8_j1850(b"\x10\x01\xab\xcd")


def _signal_values(message, draw) -> dict[str, float]:
    values = {}
    for signal in message.signals:
        if signal.name in E2E:
            continue
        raw = draw(st.integers(round((signal.minimum - signal.offset) / signal.scale),
                               round((signal.maximum - signal.offset) / signal.scale)))  # fmt: skip
        values[signal.name] = raw * signal.scale + signal.offset
    return values


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_every_message_round_trips(data) -> None:
    contract = load_contract()
    message = data.draw(st.sampled_from(contract.database.messages))
    values = _signal_values(message, data.draw)
    encoder = contract.encoder(message.name)
    encoder.counter = data.draw(st.integers(0, 15))
    frame = encoder.encode(values)
    # The same payload through cantools' strict encoder (every range checked).
    strict = message.encode({**values, "CRC": frame.data[0], "Counter": (encoder.counter - 1) % 16}, strict=True)
    assert strict == bytes(frame.data)
    received = contract.receiver([message.name]).receive(frame)
    assert received.accepted and received.values is not None
    name, decoded = received.message, received.values
    assert name == message.name
    for key, value in values.items():
        assert decoded[key] == pytest.approx(value, abs=message.get_signal_by_name(key).scale / 2)


@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_the_ecus_measurement_is_the_status_ones(data) -> None:
    """parse_measurement (the ECU's per-period shortcut) gives parse_status's measurement, from decoded frames."""
    contract = load_contract()
    message = contract.message(STATUS)
    frame = contract.encoder(STATUS).encode(_signal_values(message, data.draw))
    values = contract.receiver([STATUS]).receive(frame).values
    assert values is not None
    measurement = parse_measurement(values)
    assert type(measurement) is Measurement and measurement == parse_status(values).measurement


@settings(max_examples=100, deadline=None)
@given(bit=st.integers(0, 63), name=st.sampled_from([STATUS, TARGET, LIMITS]))
def test_any_flipped_bit_is_rejected(bit: int, name: str) -> None:
    contract = load_contract()
    frame = contract.encoder(name).encode({})
    data = bytearray(frame.data)
    data[bit // 8] ^= 1 << (bit % 8)
    receiver = contract.receiver([name])
    assert not receiver.receive(
        can.Message(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False)
    ).accepted
    assert receiver.stats.rejected == {f"{name}:crc": 1}


def test_counter_wraps_and_stale_frames_are_rejected(contract: Contract) -> None:
    encoder = contract.encoder(COMMAND)
    receiver = contract.receiver([COMMAND])
    frames = [encoder.encode({"Enable": 1, "VoltageRequest": 1.0}) for _ in range(40)]
    counters = [f.data[1] & 0x0F for f in frames]
    assert counters[:18] == [*range(16), 0, 1]
    assert all(receiver.receive(f).accepted for f in frames)
    assert not receiver.receive(frames[-1]).accepted  # the same frame again: stale counter
    assert receiver.stats.rejected == {f"{COMMAND}:stale_counter": 1}
    assert receiver.receive(frames[5]).accepted  # an old counter that is not the last one passes (4 bits)
    assert receiver.receive(encoder.encode({"Enable": 1})).accepted
    assert receiver.stats.lost_frames > 0


def test_lost_frames_are_counted(contract: Contract) -> None:
    encoder = contract.encoder(TARGET)
    receiver = contract.receiver([TARGET])
    frames = [encoder.encode({}) for _ in range(5)]
    receiver.receive(frames[0])
    receiver.receive(frames[3])
    assert receiver.stats.lost_frames == 2


def test_length_unknown_ids_and_foreign_frames(contract: Contract) -> None:
    receiver = contract.receiver([COMMAND])
    good = contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 2.0})
    too_long = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data) + b"\0", is_extended_id=False)
    assert receiver.receive(too_long) == Received("rejected", COMMAND, "length")
    unknown = can.Message(arbitration_id=0x7FF, data=b"\1\2", is_extended_id=False)
    assert receiver.receive(unknown) == Received("not_for_me", None, "unknown_id")
    extended = can.Message(arbitration_id=0x1234567, data=b"", is_extended_id=True)
    assert receiver.receive(extended) == Received("not_for_me", None, "extended")
    # Someone else's frame of the contract: ignored, and said so.
    assert receiver.receive(contract.encoder(STATUS).encode({})) == Received("not_for_me", STATUS, "other")
    assert receiver.stats.rejected == {f"{COMMAND}:length": 1}
    assert receiver.stats.unknown_id == 2


def test_encoder_clips_to_the_signal_range_and_refuses_non_finite(contract: Contract) -> None:
    encoder = contract.encoder(COMMAND)
    volts = contract.message(COMMAND).get_signal_by_name("VoltageRequest")
    for asked, clipped in ((1e6, volts.maximum), (-1e6, volts.minimum)):
        frame = encoder.encode({"Enable": 1, "VoltageRequest": asked})
        assert contract.message(COMMAND).decode(bytes(frame.data))["VoltageRequest"] == clipped
        assert contract.receiver([COMMAND]).receive(frame).accepted  # a saturated value is still in range
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(FrameError, match="expected a finite value"):
            encoder.encode({"VoltageRequest": bad})


def test_a_dbc_that_lacks_our_signals_fails_fast(tmp_path: Path) -> None:
    text = dbc_path().read_text().replace(" SG_ TargetAccel :", " SG_ TargetJerk :")
    text = text.replace("CM_ SG_ 288 TargetAccel", "CM_ SG_ 288 TargetJerk")
    path = tmp_path / "other.dbc"
    path.write_text(text)
    with pytest.raises(ContractError, match=r"ETC_Target\.TargetAccel is missing"):
        load_contract(path)


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
def test_real_cars_dbcs_are_refused_with_one_line() -> None:
    with pytest.raises(ContractError, match="message ETC_Command is missing") as info:
        load_contract(REALDATA / "dbc" / "opendbc" / "gm_global_a_powertrain_generated.dbc")
    assert "\n" not in str(info.value)
    with pytest.raises(ContractError, match=r"cannot load as a DBC: DBC: .*overlapping") as info:
        load_contract(REALDATA / "dbc" / "opendbc" / "vw_golf_mk4.dbc")
    assert "\n" not in str(info.value)


# -- ranges that mean something -------------------------------------------------------------
#: The physical signals of the contract whose DBC range is narrower than their bits: the
#: receivers' range check can fire on them. The diagnostics (EtaHat, TrackingError,
#: VirtualError) really range as wide as their bits, or wider, and saturate instead.
PHYSICAL = {
    COMMAND: {"VoltageRequest"},
    STATUS: {"ThrottleAngle", "AngularRate", "AppliedVoltage"},
    SENSORS: {"Tps1Voltage", "Tps2Voltage", "MotorCurrent"},
    TARGET: {"TargetAngle", "TargetRate", "TargetAccel"},
    LIMITS: {"EnvelopeLow", "EnvelopeHigh", "BoundLow", "BoundHigh"},
}


def _raw_limits(signal) -> tuple[int, int]:
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def test_physical_signals_have_ranges_narrower_than_their_bits(contract: Contract) -> None:
    for name, signals in PHYSICAL.items():
        message = contract.message(name)
        assert {s for s, _, _ in narrow_ranges(message)} >= signals, name
        for signal in map(message.get_signal_by_name, signals):
            low, high = _raw_limits(signal)
            assert low * signal.scale < signal.minimum or signal.maximum < high * signal.scale, signal.name


def test_dbc_ranges_cover_what_the_throttle_can_do(contract: Contract) -> None:
    """The ranges hold the realistic throttle at the highest supply the bus allows, with margin."""
    status, command = contract.message(STATUS), contract.message(COMMAND)
    sensors, target = contract.message(SENSORS), contract.message(TARGET)
    angle = status.get_signal_by_name("ThrottleAngle")
    volts = command.get_signal_by_name("VoltageRequest")
    applied = status.get_signal_by_name("AppliedVoltage")
    assert (volts.minimum, volts.maximum) == (applied.minimum, applied.maximum) == (-applied.maximum, applied.maximum)
    assert volts.maximum >= 2 * Realism().supply_voltage_v  # 12 V and 24 V systems
    assert angle.minimum < Realism().end_stop_low_rad and angle.maximum > Realism().end_stop_high_rad
    for message, names in ((target, ("TargetAngle",)), (contract.message(LIMITS), PHYSICAL[LIMITS])):
        for signal in map(message.get_signal_by_name, names):
            assert angle.minimum <= signal.minimum and signal.maximum <= angle.maximum, signal.name
            assert signal.maximum >= Realism().end_stop_high_rad, signal.name
    p = PlantParams()
    # No-load speed at the full bus voltage (spring, friction and airflow only slow it further).
    top_speed = p.torque_per_volt("realistic") * volts.maximum / p.damping_nm_s_per_rad()
    assert status.get_signal_by_name("AngularRate").maximum > top_speed
    # Reversing the full voltage at that speed: the largest current the motor can draw.
    peak_current = (volts.maximum + p.back_emf_v_s_per_rad * p.gear_ratio * top_speed) / p.resistance_ohm
    assert sensors.get_signal_by_name("MotorCurrent").maximum > peak_current
    for track in ("Tps1Voltage", "Tps2Voltage"):
        signal = sensors.get_signal_by_name(track)
        assert (signal.minimum, signal.maximum) == (0, SensorConfig().reference_v)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_out_of_range_frames_with_a_valid_crc_and_counter_are_rejected(data) -> None:
    contract = load_contract()
    name = data.draw(st.sampled_from(sorted(PHYSICAL)))
    message = contract.message(name)
    signal = message.get_signal_by_name(data.draw(st.sampled_from(sorted(PHYSICAL[name]))))
    raw = data.draw(st.integers(*_raw_limits(signal)))
    value = raw * signal.scale + signal.offset
    values = {s.name: 0 for s in message.signals} | {signal.name: value, "Counter": data.draw(st.integers(0, 15))}
    payload = bytearray(message.encode(values, scaling=True, strict=False))
    payload[0] = frame_crc(message.frame_id, payload)
    frame = can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)
    receiver = contract.receiver([name])
    received = receiver.receive(frame)
    if signal.minimum <= value <= signal.maximum:
        assert received.accepted and receiver.stats.rejected == {}
    else:
        assert received.outcome == "rejected" and received.reason == "range"
        assert receiver.stats.rejected == {f"{name}:range": 1}


def test_range_ends_encode_to_frames_the_receivers_accept(contract: Contract) -> None:
    """Saturating at a range end must give a value inside it after quantisation, not one LSB out."""
    for name, signals in PHYSICAL.items():
        for signal in map(contract.message(name).get_signal_by_name, signals):
            for value in (signal.minimum, signal.maximum, signal.minimum - 1e3, signal.maximum + 1e3):
                frame = contract.encoder(name).encode({signal.name: value})
                assert contract.receiver([name]).receive(frame).accepted, signal.name


def test_an_encoded_frame_is_what_can_messages_constructor_makes() -> None:
    """data_frame fills every slot of can.Message as its constructor would (the payload kept, not copied)."""
    import can

    from dbc.contract import data_frame

    payload = bytearray(range(8))
    fast = data_frame(0x110, payload, 946684800.5)
    slow = can.Message(arbitration_id=0x110, is_extended_id=False, data=payload, timestamp=946684800.5)
    for name in can.Message.__slots__:
        if name != "__weakref__":
            assert getattr(fast, name) == getattr(slow, name), name  # an unset slot raises AttributeError
    assert fast.data is payload and slow.data is payload
