"""The bus contract: DBC rules, codec round trips, counters, CRC and what receivers reject."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.contract import (
    COMMAND,
    LIMITS,
    STATUS,
    TARGET,
    Contract,
    crc8_j1850,
    dbc_path,
    frame_crc,
    load_contract,
)
from etcs_common.errors import ContractError, FrameError
from tests.conftest import ROOT

REALDATA = ROOT.parent / "shared" / "realdata"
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
    checked = contract.receiver([message.name]).check(frame)
    assert checked is not None
    name, decoded = checked
    assert name == message.name
    for key, value in values.items():
        assert decoded[key] == pytest.approx(value, abs=message.get_signal_by_name(key).scale / 2)


@settings(max_examples=100, deadline=None)
@given(bit=st.integers(0, 63), name=st.sampled_from([STATUS, TARGET, LIMITS]))
def test_any_flipped_bit_is_rejected(bit: int, name: str) -> None:
    contract = load_contract()
    frame = contract.encoder(name).encode({})
    data = bytearray(frame.data)
    data[bit // 8] ^= 1 << (bit % 8)
    receiver = contract.receiver([name])
    assert receiver.check(can.Message(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False)) is None
    assert receiver.stats.rejected == {f"{name}:crc": 1}


def test_counter_wraps_and_stale_frames_are_rejected(contract: Contract) -> None:
    encoder = contract.encoder(COMMAND)
    receiver = contract.receiver([COMMAND])
    frames = [encoder.encode({"Enable": 1, "VoltageRequest": 1.0}) for _ in range(40)]
    counters = [f.data[1] & 0x0F for f in frames]
    assert counters[:18] == [*range(16), 0, 1]
    assert all(receiver.check(f) is not None for f in frames)
    assert receiver.check(frames[-1]) is None  # the same frame again: stale counter
    assert receiver.stats.rejected == {f"{COMMAND}:stale_counter": 1}
    assert receiver.check(frames[5]) is not None  # an old counter that is not the last one passes (4 bits)
    assert receiver.check(encoder.encode({"Enable": 1})) is not None
    assert receiver.stats.lost_frames > 0


def test_lost_frames_are_counted(contract: Contract) -> None:
    encoder = contract.encoder(TARGET)
    receiver = contract.receiver([TARGET])
    frames = [encoder.encode({}) for _ in range(5)]
    receiver.check(frames[0])
    receiver.check(frames[3])
    assert receiver.stats.lost_frames == 2


def test_length_unknown_ids_and_foreign_frames(contract: Contract) -> None:
    receiver = contract.receiver([COMMAND])
    good = contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 2.0})
    assert receiver.check(can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data) + b"\0",
                                      is_extended_id=False)) is None  # fmt: skip
    assert receiver.check(can.Message(arbitration_id=0x7FF, data=b"\1\2", is_extended_id=False)) is None
    assert receiver.check(can.Message(arbitration_id=0x1234567, data=b"", is_extended_id=True)) is None
    assert receiver.check(contract.encoder(STATUS).encode({})) is None  # someone else's frame: ignored
    assert receiver.stats.rejected == {f"{COMMAND}:length": 1}
    assert receiver.stats.unknown_id == 2


def test_encoder_clips_to_the_signal_range_and_refuses_non_finite(contract: Contract) -> None:
    encoder = contract.encoder(COMMAND)
    frame = encoder.encode({"Enable": 1, "VoltageRequest": 1e6})
    decoded = contract.message(COMMAND).decode(bytes(frame.data))
    assert decoded["VoltageRequest"] == pytest.approx(32.767)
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


@pytest.mark.skipif(not REALDATA.exists(), reason="shared/realdata is not beside this checkout")
def test_real_cars_dbcs_are_refused_with_one_line() -> None:
    with pytest.raises(ContractError, match="message ETC_Command is missing") as info:
        load_contract(REALDATA / "dbc" / "opendbc" / "gm_global_a_powertrain_generated.dbc")
    assert "\n" not in str(info.value)
    with pytest.raises(ContractError, match=r"cannot load as a DBC: DBC: .*overlapping") as info:
        load_contract(REALDATA / "dbc" / "opendbc" / "vw_golf_mk4.dbc")
    assert "\n" not in str(info.value)
