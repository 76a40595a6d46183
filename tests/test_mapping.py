"""Bus mappings (dbc/mapping.py): the built-in contract as a mapping, conversions, and hostile mapping files.

The built-in mapping (dbc/etcs.yaml) must give, frame for frame, the bytes the contract's own
encoders give today: that is what lets the nodes move onto the mapping without a second path.
A firmware-shaped DBC written here (Motorola order, a multiplexed message, per cent of
opening, a duty cycle with a direction bit) exercises the rest, and every broken mapping
gives one problem naming the file and the key.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.contract import COMMAND, LIMITS, SENSORS, STATUS, TARGET, load_contract
from dbc.mapping import QUANTITIES, DutyCycle, Linear, PercentOpen, builtin_mapping_path, decode, encode, load_mapping
from etcs_common.errors import ConfigError
from hil.commands.mapping import layout_table
from tests.conftest import ROOT

BUILTIN = builtin_mapping_path()

FIRMWARE_DBC = """VERSION ""

NS_ :

BS_:

BU_: ECU ETB

BO_ 800 EMS_Throttle: 8 ETB
 SG_ ThrPos : 7|16@0+ (0.01,0) [0|100] "%" ECU
 SG_ ThrRate : 23|16@0- (0.001,0) [-32|32] "rad/s" ECU
 SG_ Mode : 39|4@0+ (1,0) [0|15] "" ECU
 SG_ Crc : 63|8@0+ (1,0) [0|255] "" ECU
 SG_ Alive : 51|4@0+ (1,0) [0|15] "" ECU

BO_ 801 EMS_Sensors: 8 ETB
 SG_ Page M : 0|2@1+ (1,0) [0|3] "" ECU
 SG_ Tps1 m0 : 8|16@1+ (0.001,0) [0|5] "V" ECU
 SG_ Tps2 m1 : 8|16@1+ (0.001,0) [0|5] "V" ECU
 SG_ Current m1 : 24|16@1- (0.01,0) [-20|20] "A" ECU

BO_ 802 ECU_Motor: 4 ECU
 SG_ Duty : 0|16@1+ (0.01,0) [0|100] "%" ETB
 SG_ Dir : 16|1@1+ (1,0) [0|1] "" ETB
 SG_ Enable : 17|1@1+ (1,0) [0|1] "" ETB
 SG_ Spare : 24|8@1+ (1,0) [0|255] "" ETB

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 10000;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 800 10;
"""

FIRMWARE_MAPPING = """dbc: firmware.dbc
messages:
  EMS_Throttle:
    protection: {kind: crc8_j1850, crc: Crc, counter: Alive, include_id: false}
    signals:
      ThrPos: {quantity: angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5708}}
      ThrRate: rate_rad_s
      Mode: {constant: 2}
  EMS_Sensors:
    signals:
      Tps1: {quantity: tps1_v, multiplexer: 0}
      Tps2: {quantity: tps2_v, multiplexer: 1}
      Current: {quantity: motor_current_a, multiplexer: 1}
  ECU_Motor:
    cycle_ms: 5
    signals:
      Duty: {quantity: voltage_request_v,
             conversion: {kind: duty_cycle, supply_v: 12, direction_signal: Dir, opening: 1, closing: 0}}
      Enable: enable
"""


def _firmware(tmp_path: Path, mapping: str = FIRMWARE_MAPPING, dbc: str = FIRMWARE_DBC) -> Path:
    (tmp_path / "firmware.dbc").write_text(dbc)
    path = tmp_path / "firmware.yaml"
    path.write_text(mapping)
    return path


# --- the built-in contract ------------------------------------------------------------------------------


def test_the_builtin_mapping_carries_every_quantity_once() -> None:
    mapping = load_mapping(BUILTIN)
    assert sorted(mapping.quantities) == sorted(QUANTITIES)
    status = next(m for m in mapping.messages if m.name == STATUS)
    assert status.protection.kind == "crc8_j1850" and status.protected_signals == ("CRC", "Counter")
    assert status.cycle_ms == 1.0 and not status.is_extended and not status.is_fd


_BUILTIN = load_mapping(BUILTIN)
_CONTRACT = load_contract()


@pytest.mark.parametrize("name", [STATUS, SENSORS, COMMAND, TARGET, LIMITS])
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_the_builtin_mapping_encodes_what_the_contracts_encoder_does(name: str, data: st.DataObject) -> None:
    message = next(m for m in _BUILTIN.messages if m.name == name)
    counter = data.draw(st.integers(0, 15))
    values = {}
    for binding in message.bindings:
        quantity = QUANTITIES[binding.quantity]
        # beyond the quantity's range too: both clip to the signal's range alike
        values[binding.quantity] = data.draw(st.floats(quantity.low * 1.5 - 1, quantity.high * 1.5 + 1))
    encoder = _CONTRACT.encoder(name)
    encoder.counter = counter
    theirs = encoder.encode({b.signal: values[b.quantity] for b in message.bindings}).data
    ours = encode(message, values, counter)
    assert ours == bytes(theirs)
    back = decode(message, ours)
    for binding in message.bindings:
        signal = message.message.get_signal_by_name(binding.signal)
        low, high = (signal.minimum, signal.maximum)
        expected = min(max(values[binding.quantity], low), high)
        assert back[binding.quantity] == pytest.approx(expected, abs=abs(signal.scale) * 0.5 + 1e-12)


def test_mapping_check_prints_the_builtin_layout() -> None:
    result = subprocess.run([sys.executable, "-m", "hil.cli", "mapping", "check"], capture_output=True, text=True,
                            timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "ETC_Status" in result.stdout and "0x110" in result.stdout and "angle_rad" in result.stdout
    assert "crc8_j1850 (CRC, Counter)" in result.stdout


# --- a firmware-shaped layout ------------------------------------------------------------------------------


def test_a_motorola_multiplexed_percent_and_duty_cycle_layout_round_trips(tmp_path: Path) -> None:
    mapping = load_mapping(_firmware(tmp_path))
    throttle = next(m for m in mapping.messages if m.name == "EMS_Throttle")
    assert throttle.cycle_ms == 10 and throttle.constants["Mode"] == 2
    assert isinstance(throttle.bindings[0].conversion, PercentOpen)
    payload = encode(throttle, {"angle_rad": 0.7854, "rate_rad_s": -3.25}, counter=5)
    assert throttle.protection.check(payload, throttle.frame_id) is None
    assert throttle.protection.counter_of(payload) == 5
    signals = throttle.message.decode(payload)
    assert signals["ThrPos"] == pytest.approx(50.0, abs=0.01) and signals["Mode"] == 2
    back = decode(throttle, payload)
    assert back["angle_rad"] == pytest.approx(0.7854, abs=1.6e-4)
    assert back["rate_rad_s"] == pytest.approx(-3.25, abs=1e-3)

    sensors = next(m for m in mapping.messages if m.name == "EMS_Sensors")
    page0 = encode(sensors, {"tps1_v": 1.2, "tps2_v": 3.8, "motor_current_a": -2.5}, 0, multiplexer=0)
    page1 = encode(sensors, {"tps1_v": 1.2, "tps2_v": 3.8, "motor_current_a": -2.5}, 0, multiplexer=1)
    assert decode(sensors, page0) == {"tps1_v": pytest.approx(1.2)}
    assert decode(sensors, page1) == {"tps2_v": pytest.approx(3.8), "motor_current_a": pytest.approx(-2.5)}

    motor = next(m for m in mapping.messages if m.name == "ECU_Motor")
    assert motor.cycle_ms == 5 and motor.sender == "ecu"
    conversion = motor.bindings[0].conversion
    assert isinstance(conversion, DutyCycle)
    for volts in (6.0, -3.0, 0.0, 12.0):
        payload = encode(motor, {"voltage_request_v": volts, "enable": 1}, 0)
        signals = motor.message.decode(payload)
        assert signals["Duty"] == pytest.approx(abs(volts) / 12 * 100, abs=0.01)
        assert signals["Dir"] == (0 if volts < 0 else 1)
        assert decode(motor, payload)["voltage_request_v"] == pytest.approx(volts, abs=0.0012)
    assert "Spare" in motor.constants
    table = layout_table(mapping)
    assert "[mux 1]" in table and "% open" in table and "direction Dir" in table


@given(st.floats(-10, 10), st.floats(0.01, 5), st.floats(-2, 2), st.floats(0.1, 3))
def test_conversions_are_inverse_of_each_other(value: float, scale: float, closed: float, span: float) -> None:
    for conversion in (Linear(scale, 0.3), PercentOpen(closed, closed + span), DutyCycle(12.0)):
        assert conversion.to_quantity(conversion.to_signal(value)) == pytest.approx(value, rel=1e-9, abs=1e-9)


# --- hostile mappings: one problem per mistake, naming the file and the key ---------------------------------

_BAD = {
    "unknown message": ("  EMS_Throttle:", "  EMS_Throtle:", "key 'messages.EMS_Throtle': no such message"),
    "unknown signal": ("      ThrRate: rate_rad_s", "      ThrRat: rate_rad_s", "messages.EMS_Throttle.signals.ThrRat"),
    "unknown quantity": ("      ThrRate: rate_rad_s", "      ThrRate: rate_rads", "did you mean 'rate_rad_s'?"),
    "duplicate quantity": (
        "{quantity: motor_current_a, multiplexer: 1}",
        "{quantity: tps2_v, multiplexer: 1}",
        "tps2_v is already carried by EMS_Sensors.Tps2",
    ),
    "not invertible": ("closed_rad: 0.0, open_rad: 1.5708", "closed_rad: 1.0, open_rad: 1.0", "not invertible"),
    "range too narrow": (
        "closed_rad: 0.0, open_rad: 1.5708",
        "closed_rad: 0.0, open_rad: 0.7854",
        "ThrPos holds [0, 100], but angle_rad",
    ),
    "multiplexer missing": (
        "      Tps1: {quantity: tps1_v, multiplexer: 0}",
        "      Tps1: tps1_v",
        "Tps1 is multiplexed: expected one of its multiplexer values [0]",
    ),
    "multiplexer wrong": (
        "{quantity: tps2_v, multiplexer: 1}",
        "{quantity: tps2_v, multiplexer: 3}",
        "values [1], but got the number 3",
    ),
    "constant out of range": (
        "      Mode: {constant: 2}",
        "      Mode: {constant: 99}",
        "expected a value Mode can hold ([0, 15]), but got 99",
    ),
    "crc on a nibble": ("crc: Crc, counter: Alive", "crc: Alive, counter: Crc", "expected an 8-bit byte-aligned"),
    "conversion kind": ("{kind: percent_open,", "{kind: per_cent,", "expected one of linear, percent_open, duty_cycle"),
    "senders mixed": (
        "      Enable: enable",
        "      Enable: enable\n      Spare: target_angle_rad",
        "expected quantities of one sender",
    ),
    "protection of a quantity": (
        "      ThrRate: rate_rad_s",
        "      ThrRate: rate_rad_s\n      Crc: tps1_v",
        "this signal is the protection's",
    ),
    "unknown top key": ("dbc: firmware.dbc", "dbc: firmware.dbc\nnetwork: x", "key 'network': unknown key"),
}


@pytest.mark.parametrize("case", sorted(_BAD))
def test_a_broken_mapping_names_the_file_and_the_key(case: str, tmp_path: Path) -> None:
    old, new, expected = _BAD[case]
    assert old in FIRMWARE_MAPPING, case
    path = _firmware(tmp_path, FIRMWARE_MAPPING.replace(old, new, 1))
    with pytest.raises(ConfigError) as err:
        load_mapping(path)
    problems = err.value.problems
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{path}: key '") or problems[0].startswith(str(path)), problems[0]
    assert expected in problems[0], problems[0]


def test_a_layout_without_the_angle_is_refused(tmp_path: Path) -> None:
    path = _firmware(tmp_path, FIRMWARE_MAPPING.replace("quantity: angle_rad", "quantity: target_angle_rad"))
    with pytest.raises(ConfigError, match="expected quantities of one sender"):
        load_mapping(path)
    text = FIRMWARE_MAPPING.replace(
        "      ThrPos: {quantity: angle_rad, conversion: {kind: percent_open, closed_rad: 0.0, open_rad: 1.5708}}\n", ""
    )
    with pytest.raises(ConfigError, match="expected a signal carrying angle_rad"):
        load_mapping(_firmware(tmp_path, text))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("dbc: missing.dbc\nmessages: {}\n", "no such file"),
        ("messages: {}\n", "key 'dbc'"),
        ("dbc: firmware.dbc\n", "key 'messages'"),
        ("- a list\n", "expected a mapping"),
    ],
)
def test_mapping_check_refuses_a_bad_file_in_one_line(text: str, expected: str, tmp_path: Path) -> None:
    path = _firmware(tmp_path, text)
    result = subprocess.run([sys.executable, "-m", "hil.cli", "mapping", "check", str(path)], capture_output=True,
                            text=True, timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and expected in result.stderr and "Traceback" not in result.stderr


def test_an_unloadable_dbc_is_one_problem(tmp_path: Path) -> None:
    path = _firmware(tmp_path, dbc="BO_ this is not a dbc\n")
    with pytest.raises(ConfigError, match="cannot load"):
        load_mapping(path)
    assert math.isfinite(QUANTITIES["angle_rad"].high)


# --- the shipped layouts (mappings/) ---------------------------------------------------------------------

SHIPPED = sorted((ROOT / "mappings").glob("*.yaml"))


def test_the_shipped_layouts_are_there() -> None:
    assert {p.name for p in SHIPPED} >= {"firmware_a.yaml", "fd_b.yaml"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_a_shipped_layout_encodes_what_its_dbc_decodes(path: Path, data: st.DataObject) -> None:
    import cantools

    mapping = _SHIPPED_MAPPINGS[path]
    theirs = cantools.database.load_file(str(mapping.dbc_path))  # the DBC read anew, strictly
    for message in mapping.messages:
        their = theirs.get_message_by_frame_id(message.frame_id)
        assert (their.is_extended_frame, their.is_fd, their.length) == (
            message.is_extended, message.is_fd, message.length)  # fmt: skip
        values = {b.quantity: data.draw(st.floats(QUANTITIES[b.quantity].low, QUANTITIES[b.quantity].high))
                  for b in message.bindings}  # fmt: skip
        pages = sorted({b.multiplexer for b in message.bindings if b.multiplexer is not None}) or [None]
        for page in pages:
            counter = data.draw(st.integers(0, 255))
            payload = encode(message, values, counter, multiplexer=page)
            assert len(payload) == message.length
            assert message.protection.check(payload, message.frame_id) is None
            if message.protection.counter_modulo is not None:
                assert message.protection.counter_of(payload) == counter % message.protection.counter_modulo
            decoded = theirs.decode_message(message.frame_id, payload, decode_choices=False)
            for binding in message.bindings:
                if binding.multiplexer not in (None, page):
                    continue
                signal = their.get_signal_by_name(binding.signal)
                expected = binding.conversion.to_signal(values[binding.quantity])
                if isinstance(binding.conversion, DutyCycle) and binding.conversion.direction_signal:
                    expected = abs(expected)
                    want = binding.conversion.direction_of(values[binding.quantity])
                    assert decoded[binding.conversion.direction_signal] == want
                assert decoded[binding.signal] == pytest.approx(expected, abs=abs(signal.scale) / 2 + 1e-9)


_SHIPPED_MAPPINGS = {path: load_mapping(path) for path in SHIPPED}


def test_the_firmware_command_carries_autosar_profile_2_as_the_reference_checks_it() -> None:
    from e2e import p02

    mapping = _SHIPPED_MAPPINGS[ROOT / "mappings" / "firmware_a.yaml"]
    command = next(m for m in mapping.messages if m.name == "ECU_ThrottleCmd")
    data_ids = bytes(command.protection.data_id_list)  # type: ignore[attr-defined]
    for counter in range(16):
        payload = bytearray(encode(command, {"voltage_request_v": -4.5, "enable": 1}, counter))
        assert p02.e2e_p02_check(payload, data_ids)
        payload[3] ^= 0x01
        assert not p02.e2e_p02_check(payload, data_ids)


def test_the_fd_layout_has_extended_fd_frames_of_its_dbcs_lengths() -> None:
    mapping = _SHIPPED_MAPPINGS[ROOT / "mappings" / "fd_b.yaml"]
    assert {(m.name, m.is_extended, m.is_fd, m.length) for m in mapping.messages} == {
        ("ThrottleStateFD", True, True, 16),
        ("MotorCommandFD", True, True, 12),
        ("RigReferenceFD", True, True, 32),
    }


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_mapping_check_accepts_every_shipped_layout(path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "hil.cli", "mapping", "check", str(path)], capture_output=True,
                            text=True, timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"{len(QUANTITIES)} quantities" in result.stdout
