"""The emulator's angle mapped onto real cars' throttle signals, checked with cantools and the cars' own DBC files.

The DBC files are third-party test inputs (``$ETCS_REALDATA``, see its SOURCES.md), read in
place and never copied. For each car a mapping written here puts ``angle_rad`` on the
car's throttle signal as per cent of opening (0 % closed, 100 % at pi/2); every encoded frame
must decode, with cantools and the car's file, to that per cent within half the signal's
resolution, and the multiplexer and the other signals must be what the mapping says.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from dbc.mapping import decode, encode, load_mapping
from tests.conftest import REALDATA, ROOT

pytestmark = pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")

#: (DBC file, message, signal, multiplexer page or None): from SOURCES.md's throttle table.
CARS = {
    "vw_pq_motor3": ("opendbc/vw_pq.dbc", "Motor_3", "MO3_DKW", 0),  # multiplexed by MO3_Sta_FPG; lenient DBC
    "hyundai_ems12": ("opendbc/hyundai_2015_ccan.dbc", "EMS12", "TPS", None),  # offset -15.02 %, in every page
    "gm_ecm_engine_status": ("opendbc/cadillac_ct6_powertrain.dbc", "ECMEngineStatus", "EngineTPS", None),  # Motorola
    "nissan_engine4": ("opendbc/nissan_xterra_2011.dbc", "ENGINE_4", "Throttle_position", None),
}


def _mapping(tmp_path: Path, car: str) -> Path:
    dbc, message, signal, page = CARS[car]
    mux = f", multiplexer: {page}" if page is not None else ""
    path = tmp_path / f"{car}.yaml"
    path.write_text(
        f"dbc: {REALDATA / 'dbc' / dbc}\n"
        f"messages:\n  {message}:\n    signals:\n"
        f"      {signal}: {{quantity: angle_rad{mux}, conversion: {{kind: percent_open, closed_rad: 0.0, "
        f"open_rad: {math.pi / 2!r}}}}}\n"
    )
    return path


@pytest.mark.parametrize("car", sorted(CARS))
def test_the_angle_on_a_real_cars_throttle_signal_decodes_as_its_dbc_says(car: str, tmp_path: Path) -> None:
    dbc, message_name, signal_name, page = CARS[car]
    mapping = load_mapping(_mapping(tmp_path, car), require=("angle_rad",))
    (message,) = mapping.messages
    theirs = cantools.database.load_file(str(REALDATA / "dbc" / dbc), strict=False)  # the car's file, read anew
    their_message = theirs.get_message_by_name(message_name)
    signal = their_message.get_signal_by_name(signal_name)
    assert message.frame_id == their_message.frame_id
    for step in range(41):
        angle = step / 40 * math.pi / 2
        payload = encode(message, {"angle_rad": angle}, counter=0)
        assert len(payload) == their_message.length
        decoded = theirs.decode_message(their_message.frame_id, payload, decode_choices=False)
        assert decoded[signal_name] == pytest.approx(100 * angle / (math.pi / 2), abs=abs(signal.scale) / 2 + 1e-9)
        if page is not None:
            assert decoded[their_message.get_signal_by_name(signal_name).multiplexer_signal] == page
        back = decode(message, payload)["angle_rad"]
        assert back == pytest.approx(angle, abs=abs(signal.scale) / 100 * math.pi / 2 / 2 + 1e-9)
        # every other signal the frame carries is the constant the mapping gave it (the DBC's initial value)
        for name, value in message.constants.items():
            if name in decoded:
                assert decoded[name] == pytest.approx(value, abs=abs(their_message.get_signal_by_name(name).scale))


def _loads_strictly(path: Path) -> bool:
    try:
        cantools.database.load_file(str(path), strict=True)
    except cantools.database.UnsupportedDatabaseFormatError:
        return False
    return True


@pytest.mark.parametrize("car", sorted(CARS))
def test_mapping_check_prints_a_real_cars_layout(car: str, tmp_path: Path) -> None:
    path = _mapping(tmp_path, car)
    result = subprocess.run([sys.executable, "-m", "hil.cli", "mapping", "check", "--partial", str(path)],
                            capture_output=True, text=True, timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert result.returncode == 0, result.stderr
    _, message, signal, _ = CARS[car]
    assert message in result.stdout and signal in result.stdout and "% open 0..1.5708 rad" in result.stdout
    assert ("loads only leniently" in result.stdout) is not _loads_strictly(REALDATA / "dbc" / CARS[car][0])
    # without --partial the same file is refused: a layout to run on needs the voltage request too
    refused = subprocess.run([sys.executable, "-m", "hil.cli", "mapping", "check", str(path)],
                             capture_output=True, text=True, timeout=120, check=False, cwd=ROOT)  # fmt: skip
    assert refused.returncode == 2 and "voltage_request_v" in refused.stderr
