"""The fast log decoder equals the frame-by-frame reference, frame for frame and count for count.

Logs are made of random frame sequences: good frames of every contract message, a broken
CRC, a wrong length, a repeated or jumping alive counter, out-of-range values with a valid
CRC, foreign IDs, extended, remote, error and FD frames, several channels, odd but valid
lines (upper/lower case, `` R``/`` T``, blank lines) and malformed ones.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import cast

import can
import cantools
import numpy as np
import pytest
from cantools.database.can import Database
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hil.logs.decode as logdecode
from dbc.contract import COMMAND, COUNTER_SIGNAL, STATUS, TARGET, Contract, frame_crc, load_contract
from etcs_common.errors import ConfigError
from hil.logs.decode import (
    LOG_MESSAGES,
    DecodedLog,
    DecodedSignals,
    _Signal,
    _signal_layout,
    decode_log,
    decode_log_reference,
    decode_signals,
    plant_times,
)
from tests.conftest import REALDATA

CONTRACT = load_contract()
KINDS = (
    "good", "good", "good", "good", "bad_crc", "short", "repeat", "jump", "out_of_range", "foreign_id",
    "extended", "remote", "remote_foreign", "error", "fd", "fd_foreign", "other_channel", "copy", "blank",
    "malformed", "lower_case", "direction",
)  # fmt: skip


def encoded(contract: Contract, name: str, counter: int, rng: np.random.Generator) -> bytearray:
    """A valid frame of ``name`` with random in-range values and the given counter."""
    message = contract.message(name)
    values = {}
    for sig in message.signals:
        low = sig.minimum if sig.minimum is not None else 0
        high = sig.maximum if sig.maximum is not None else 1
        values[sig.name] = round(float(rng.uniform(low, high)) / sig.scale) * sig.scale
        values[sig.name] = min(max(values[sig.name], low), high)
    values[COUNTER_SIGNAL] = counter
    data = bytearray(message.encode(values, scaling=True, padding=False, strict=False))
    data[0] = frame_crc(message.frame_id, data)
    return data


def line(ts: float, channel: str, ident: str, data: str, suffix: str = "") -> str:
    return f"({ts:.6f}) {channel} {ident}#{data}{suffix}\n"


def random_log(kinds: list[str], seed: int) -> str:
    """A candump -L log of the contract's frames on can0, damaged and mixed as ``kinds`` says."""
    rng = np.random.default_rng(seed)
    counters = dict.fromkeys(LOG_MESSAGES, 0)
    out = []
    ts = 946684800.0
    last: dict[str, bytearray] = {}
    for kind in kinds:
        ts += float(rng.choice([0.0, 0.0001, 0.001, 0.0013]))
        name = LOG_MESSAGES[int(rng.integers(len(LOG_MESSAGES)))]
        message = CONTRACT.message(name)
        ident = f"{message.frame_id:03X}"
        if kind == "repeat" and name in last:
            out.append(line(ts, "can0", ident, last[name].hex().upper()))
            continue
        if kind == "jump":
            counters[name] = (counters[name] + int(rng.integers(1, 15))) % 16
        data = encoded(CONTRACT, name, counters[name], rng)
        counters[name] = (counters[name] + 1) % 16
        if kind == "bad_crc":
            data[0] ^= 1 << int(rng.integers(8))
        elif kind == "short":
            data = data[: len(data) - 1]
        elif kind == "out_of_range" and name in (STATUS, COMMAND):
            data[2:4] = (30000).to_bytes(2, "little", signed=True)  # 3 rad, 30 V: outside the DBC range
            data[0] = frame_crc(message.frame_id, data)
        if kind not in ("bad_crc", "short", "out_of_range", "repeat") or name not in last:
            last[name] = data
        payload = data.hex().upper()
        if kind == "foreign_id":
            out.append(line(ts, "can0", f"{int(rng.integers(0x200, 0x7FF)):03X}", payload))
        elif kind == "extended":
            out.append(line(ts, "can0", f"{message.frame_id:08X}", payload))
        elif kind == "remote":
            out.append(line(ts, "can0", ident, "R"))
        elif kind == "remote_foreign":
            out.append(line(ts, "can0", "7A1", "R8"))
        elif kind == "error":
            out.append(line(ts, "can0", "20000080", "0000000000000000"))
        elif kind == "fd":
            out.append(line(ts, "can0", ident, "#1" + payload))
        elif kind == "fd_foreign":
            out.append(line(ts, "can0", "7B2", "#3" + payload))
        elif kind == "other_channel":
            out.append(line(ts, "vcan1", ident, payload))
        elif kind == "copy":  # the same frame on another channel too
            out += [line(ts, "can0", ident, payload), line(ts, "can1", ident, payload)]
        elif kind == "blank":
            out.append("\n" if rng.integers(2) else "   \n")
        elif kind == "malformed":
            out.append(["(1.5) can0 110#XYZ\n", "garbage\n", "(abc) can0 110#00\n"][int(rng.integers(3))])
        elif kind == "lower_case":
            out.append(line(ts, "can0", ident.lower(), payload.lower()))
        elif kind == "direction":
            out.append(line(ts, "can0", ident, payload, " R" if rng.integers(2) else " T"))
        else:
            out.append(line(ts, "can0", ident, payload))
    return "".join(out)


def assert_same(fast: DecodedLog, reference: DecodedLog) -> None:
    assert fast.frames == reference.frames
    assert fast.receive == reference.receive
    assert fast.foreign == reference.foreign
    assert (fast.channel, fast.time_base, fast.cycle_s) == (reference.channel, reference.time_base, reference.cycle_s)
    assert (fast.unreadable, fast.malformed_lines) == (reference.unreadable, reference.malformed_lines)
    assert fast.channels == reference.channels
    assert set(fast.messages) == set(reference.messages) == set(LOG_MESSAGES)
    for name, ours in fast.messages.items():
        theirs = reference.messages[name]
        np.testing.assert_array_equal(ours.index, theirs.index, err_msg=name)
        np.testing.assert_array_equal(ours.timestamp, theirs.timestamp, err_msg=name)
        np.testing.assert_array_equal(ours.t, theirs.t, err_msg=name)
        assert set(ours.signals) == set(theirs.signals)
        for signal, values in ours.signals.items():
            np.testing.assert_array_equal(values, theirs.signals[signal], err_msg=f"{name}.{signal}")


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kinds=st.lists(st.sampled_from(KINDS), min_size=0, max_size=120), seed=st.integers(0, 2**32 - 1))
def test_the_fast_decoder_equals_the_reference(kinds: list[str], seed: int, tmp_path: Path) -> None:
    path = tmp_path / "random.log"
    path.write_text(random_log(kinds, seed))
    for channel in (None, "can1"):
        try:
            reference = decode_log_reference(path, CONTRACT, skip_bad=True, channel=channel)
        except ConfigError:
            with pytest.raises(ConfigError):
                decode_log(path, CONTRACT, skip_bad=True, channel=channel)
            continue
        assert_same(decode_log(path, CONTRACT, skip_bad=True, channel=channel), reference)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kinds=st.lists(st.sampled_from(KINDS), min_size=1, max_size=200), seed=st.integers(0, 2**32 - 1))
def test_state_carries_across_chunks(
    kinds: list[str], seed: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Counters, channels and line numbers go on from one block to the next (blocks of ~300 bytes)."""
    path = tmp_path / "chunks.log"
    path.write_text(random_log(kinds, seed))
    whole = decode_log(path, CONTRACT, skip_bad=True)
    with monkeypatch.context() as patch:
        patch.setattr(logdecode, "CHUNK_BYTES", 300)
        patch.setattr(logdecode, "CHUNK_FRAMES", 7)
        assert_same(decode_log(path, CONTRACT, skip_bad=True), whole)


def test_other_formats_go_through_python_cans_readers(tmp_path: Path) -> None:
    text = random_log(["good"] * 60 + ["bad_crc", "repeat", "jump", "error", "extended", "remote", "copy"] * 5, 3)
    source = tmp_path / "mixed.log"
    source.write_text(text)
    frames = list(can.LogReader(str(source)))
    for suffix in (".asc", ".blf", ".log.gz", ".trc"):
        path = tmp_path / f"mixed{suffix}"
        with can.Logger(path) as writer:
            for frame in frames:
                writer.on_message_received(frame)
        assert_same(decode_log(path, CONTRACT, skip_bad=True), decode_log_reference(path, CONTRACT, skip_bad=True))


def test_a_malformed_line_names_its_line_unless_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bad.log"
    path.write_text(random_log(["good"] * 30, 1) + "(1.5) can0 110#XYZ\n" + random_log(["good"] * 5, 2))
    with pytest.raises(ConfigError, match=r"bad.log: line 31: .*--skip-bad") as raised:
        decode_log(path, CONTRACT)
    assert "\n" not in str(raised.value)
    skipped = decode_log(path, CONTRACT, skip_bad=True)
    assert skipped.malformed_lines == 1 and skipped.unreadable is not None and "line 31" in skipped.unreadable


def test_a_foreign_first_line_means_not_a_candump_log(tmp_path: Path) -> None:
    path = tmp_path / "other.log"
    path.write_text("**BUSMASTER log\n" + random_log(["good"] * 5, 1))
    with pytest.raises(ConfigError, match="line 1"):
        decode_log(path, CONTRACT)
    lenient = decode_log(path, CONTRACT, skip_bad=True)
    assert lenient.frames == 0 and (lenient.unreadable or "").startswith("stopped after 0 frames (line 1): not a")


def test_crlf_and_an_unterminated_last_line_read_like_lf(tmp_path: Path) -> None:
    text = random_log(["good"] * 80, 5)
    lf, crlf = tmp_path / "lf.log", tmp_path / "crlf.log"
    lf.write_text(text)
    crlf.write_bytes(text.rstrip("\n").replace("\n", "\r\n").encode())
    assert_same(decode_log(crlf, CONTRACT), decode_log(lf, CONTRACT))


SIGNALS_DBC = """VERSION ""
BS_:
BU_: A
BO_ 100 Mixed: 8 A
 SG_ Little : 3|11@1- (0.5,-3) [-600|600] "" A
 SG_ Big : 12|13@0+ (0.25,1) [0|3000] "" A
 SG_ BigSigned : 39|16@0- (1,0) [-32768|32767] "" A
 SG_ Tail : 56|8@1+ (2,0) [0|510] "" A
BO_ 101 Floats: 8 A
 SG_ Single : 0|32@1- (1,0) [0|0] "" A
 SG_ Half : 39|32@0- (2,1) [0|0] "" A
BO_ 102 Double: 8 A
 SG_ Wide : 0|64@1- (1,0) [0|0] "" A
SIG_VALTYPE_ 101 Single : 1;
SIG_VALTYPE_ 101 Half : 1;
SIG_VALTYPE_ 102 Wide : 2;
"""


@settings(max_examples=60, deadline=None)
@given(payloads=st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=20))
def test_signals_decode_as_cantools_decodes_them(payloads: list[bytes]) -> None:
    """Little and big endian, signed, scaled and IEEE float signals, against cantools on random payloads."""
    db = cast(Database, cantools.database.load_string(SIGNALS_DBC, database_format="dbc", strict=False))  # overlaps
    for message in [*db.messages, *CONTRACT.database.messages]:
        layout = tuple(_signal_layout(s) for s in message.signals)
        array = np.frombuffer(b"".join(p[: message.length].ljust(8, b"\0") for p in payloads), np.uint8)
        ours = decode_signals(layout, array.reshape(-1, 8))
        for row, payload in enumerate(payloads):
            theirs = cast(dict[str, float], message.decode(payload[: message.length], decode_choices=False))
            for column, sig in enumerate(layout):
                assert_equal_value(ours[row, column], float(theirs[sig.name]), sig)


def assert_equal_value(ours: float, theirs: float, sig: _Signal) -> None:
    if math.isnan(theirs):
        assert math.isnan(ours), sig
    else:
        assert ours == theirs, (sig, ours, theirs)


def lockstep_log(periods: int, *, seconds_per_period: float, jitter: float, start: float, seed: int = 0) -> str:
    """A closed loop's frames, one status per period, stamped on a clock that runs ``seconds_per_period`` a period."""
    rng = np.random.default_rng(seed)
    counters = dict.fromkeys(LOG_MESSAGES, 0)
    out = []
    for k in range(periods):
        base = start + k * seconds_per_period + float(rng.uniform(0, jitter))
        for offset, name in ((0.0, TARGET), (0.00001, STATUS), (0.3, COMMAND)):
            data = encoded(CONTRACT, name, counters[name], rng)
            counters[name] = (counters[name] + 1) % 16
            ts = base + offset * seconds_per_period
            out.append(line(ts, "vcan0", f"{CONTRACT.message(name).frame_id:03X}", data.hex().upper()))
    return "".join(out)


def test_a_lockstep_capture_on_wall_time_is_counted_in_periods(tmp_path: Path) -> None:
    path = tmp_path / "capture.log"
    path.write_text(lockstep_log(400, seconds_per_period=0.027, jitter=0.01, start=1.7e9))
    decoded = decode_log(path, CONTRACT)
    assert decoded.time_base == "cycle"
    np.testing.assert_allclose(decoded.messages[STATUS].t, np.arange(400) * 1e-3, rtol=0, atol=0)
    command_t = decoded.messages[COMMAND].t
    assert np.all((command_t > decoded.messages[STATUS].t) & (command_t < decoded.messages[STATUS].t + 1e-3))
    assert decode_log(path, CONTRACT, time_base="log").time_base == "log"


def test_a_real_time_capture_keeps_its_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "realtime.log"
    path.write_text(lockstep_log(400, seconds_per_period=0.001, jitter=0.0002, start=1.7e9))
    decoded = decode_log(path, CONTRACT)
    status = decoded.messages[STATUS]
    assert decoded.time_base == "log"
    np.testing.assert_array_equal(status.t, status.timestamp - status.timestamp[0])
    assert decode_log(path, CONTRACT, time_base="cycle").time_base == "cycle"


def test_a_plant_time_log_with_a_lost_status_is_on_the_cycle(tmp_path: Path) -> None:
    lines = lockstep_log(300, seconds_per_period=0.001, jitter=0.0, start=946684800.0).splitlines(keepends=True)
    del lines[3 * 100 + 1]  # status 100 never made it
    path = tmp_path / "plant.log"
    path.write_text("".join(lines))
    decoded = decode_log(path, CONTRACT)
    assert decoded.time_base == "cycle"
    expected = np.delete(np.arange(300), 100) * 1e-3
    np.testing.assert_array_equal(decoded.messages[STATUS].t, expected)
    assert decoded.receive["lost_frames"] == 1


@st.composite
def odd_shaped_lines(draw: st.DrawFn) -> list[str]:
    """Lines of many shapes that share widths: timestamps of any precision, channel names of any length."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    counters = dict.fromkeys(LOG_MESSAGES, 0)
    out = []
    for _ in range(draw(st.integers(1, 150))):
        # Up to 21 digits: int64 and exact below 2**53 (epoch microseconds), python-can's float(text) beyond.
        seconds = "".join(draw(st.sampled_from("0123456789")) for _ in range(draw(st.integers(1, 12))))
        fraction = "".join(draw(st.sampled_from("0123456789")) for _ in range(draw(st.integers(1, 9))))
        channel = draw(st.sampled_from(["can0", "can1", "vcan10", "x", "7", "etcs", "c(0", "c#1"]))
        name = LOG_MESSAGES[draw(st.integers(0, len(LOG_MESSAGES) - 1))]
        message = CONTRACT.message(name)
        data = encoded(CONTRACT, name, counters[name], rng)
        counters[name] = (counters[name] + draw(st.sampled_from([0, 1, 1, 1, 2]))) % 16
        ident = f"{message.frame_id:03X}" if draw(st.integers(0, 5)) else f"{message.frame_id:08x}"
        payload = data.hex() if draw(st.booleans()) else data[: draw(st.integers(0, len(data)))].hex().upper()
        suffix = draw(st.sampled_from(["", "", " R", " T", " x", "  R", " "]))
        out.append(f"({seconds}.{fraction}) {channel} {ident}#{payload}{suffix}\n")
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=odd_shaped_lines())
def test_lines_of_many_shapes_read_as_python_can_reads_them(lines: list[str], tmp_path: Path) -> None:
    """Per width, the first few shapes are read as arrays; the rest, and lines of no shape, search for delimiters."""
    path = tmp_path / "shapes.log"
    path.write_text("".join(lines))
    try:
        reference = decode_log_reference(path, CONTRACT, skip_bad=True)
    except ConfigError:
        with pytest.raises(ConfigError):
            decode_log(path, CONTRACT, skip_bad=True)
        return
    assert_same(decode_log(path, CONTRACT, skip_bad=True), reference)


def test_more_shapes_of_one_width_than_are_tried_still_read(tmp_path: Path) -> None:
    """Six shapes of one width (seconds digits against channel name length): the last two by the general parser."""
    rng = np.random.default_rng(7)
    lines = []
    for k in range(60):
        digits = 1 + k % 6
        data = encoded(CONTRACT, STATUS, k % 16, rng).hex().upper()
        ident = f"{CONTRACT.message(STATUS).frame_id:03X}"
        lines.append(f"({'1' * digits}.000000) {'c' * (8 - digits)} {ident}#{data}\n")
    assert len({len(text) for text in lines}) == 1 and logdecode._SHAPES_PER_WIDTH < 6
    path = tmp_path / "widths.log"
    path.write_text("".join(lines))
    decoded = decode_log(path, CONTRACT, channel="cc")
    assert_same(decoded, decode_log_reference(path, CONTRACT, channel="cc"))
    assert len(decoded.channels) == 6 and decoded.messages[STATUS].timestamp.tolist() == [111111.0] * 10


def test_signals_are_decoded_when_first_read_and_kept(tmp_path: Path) -> None:
    path = tmp_path / "lazy.log"
    path.write_text(random_log(["good"] * 200, 11))
    signals = decode_log(path, CONTRACT).messages[STATUS].signals
    assert isinstance(signals, DecodedSignals)
    assert list(signals) == [s.name for s in CONTRACT.message(STATUS).signals] and len(signals) == len(list(signals))
    assert signals[COUNTER_SIGNAL] is signals[COUNTER_SIGNAL]  # decoded once
    assert "NoSuchSignal" not in signals and signals.get("NoSuchSignal") is None
    with pytest.raises(KeyError):
        signals["NoSuchSignal"]
    reference = decode_log_reference(path, CONTRACT).messages[STATUS].signals
    assert {k: v.tolist() for k, v in signals.items()} == {k: v.tolist() for k, v in reference.items()}


def test_epoch_microseconds_are_read_exactly_as_arrays(tmp_path: Path) -> None:
    """A real capture's timestamps (10 + 6 digits) take the array path and equal python-can's float(text)."""
    path = tmp_path / "epoch.log"
    path.write_text(lockstep_log(200, seconds_per_period=0.001, jitter=0.0003, start=1742339270.0))
    lines = path.read_text().splitlines()
    parsed, n = logdecode._parse_block(path.read_bytes(), logdecode._Channels())
    assert n == len(lines) and parsed.is_frame.all() and not len(parsed.slow)
    expected = [float(text[1 : text.index(")")]) for text in lines]
    assert parsed.frames.timestamp.tolist() == expected
    assert_same(decode_log(path, CONTRACT), decode_log_reference(path, CONTRACT))


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
def test_every_real_log_decodes_as_the_reference() -> None:
    """Third-party captures (epoch timestamps, foreign IDs, other formats) equal the frame-by-frame reading."""
    compared = 0
    for path in sorted(p for p in (REALDATA / "logs").rglob("*") if p.is_file()):
        try:
            reference = decode_log_reference(path, CONTRACT, skip_bad=True)
        except ConfigError:
            with pytest.raises(ConfigError):
                decode_log(path, CONTRACT, skip_bad=True)
            continue
        assert_same(decode_log(path, CONTRACT, skip_bad=True), reference)
        compared += 1
    assert compared >= 10


def plant_time_of_one(
    position: int, ts: float, status_index: list[int], status_ts: list[float], status_t: list[float]
) -> float:
    """plant_times for one frame, case by case as the module's docstring says."""
    span = status_ts[-1] - status_ts[0]
    scale = (status_t[-1] - status_t[0]) / span if span > 0 else 1.0
    scale = scale if math.isfinite(scale) else 1.0  # a span of a few denormal ulps measures no time
    k = sum(1 for i in status_index if i <= position) - 1
    if k < 0:
        return status_t[0] + (ts - status_ts[0]) * scale
    if k == len(status_index) - 1:
        return status_t[-1] + max(ts - status_ts[-1], 0.0) * scale
    gap = status_ts[k + 1] - status_ts[k]
    share = (ts - status_ts[k]) / gap if gap > 0 else 0.0
    return status_t[k] + min(max(share, 0.0), 1.0) * (status_t[k + 1] - status_t[k])


@given(
    statuses=st.lists(st.tuples(st.integers(0, 3), st.floats(0, 0.01), st.integers(1, 3)), min_size=1, max_size=12),
    frames=st.lists(st.tuples(st.integers(0, 40), st.floats(-0.01, 0.2)), max_size=40),
)
def test_plant_times_place_each_frame_in_its_period(
    statuses: list[tuple[int, float, int]], frames: list[tuple[int, float]]
) -> None:
    """Statuses at increasing file positions, times and periods; frames anywhere between, before and after them."""
    status_index, status_ts, status_t = [], [], []
    position, ts, t = 0, 0.0, 0.0
    for step, interval, periods in statuses:
        position, ts, t = position + 2 * step + 1, ts + interval, t + periods * 1e-3
        status_index.append(position)
        status_ts.append(ts)
        status_t.append(t)
    taken = set(status_index)
    frames = sorted({p: x for p, x in frames if p not in taken}.items())
    index = np.array([p for p, _ in frames], dtype=np.int64)
    stamps = np.array([x for _, x in frames], dtype=float)
    ours = plant_times(index, stamps, np.array(status_index), np.array(status_ts), np.array(status_t))
    expected = [plant_time_of_one(p, x, status_index, status_ts, status_t) for p, x in frames]
    assert ours.tolist() == expected
    assert np.isfinite(ours).all()


def test_a_log_whose_statuses_span_no_measurable_time_keeps_finite_plant_times() -> None:
    """Found by hypothesis in CI: statuses 5e-324 s apart made the scale inf, and a frame's plant time NaN."""
    ours = plant_times(np.array([0]), np.array([0.0]), np.array([1, 3]), np.array([0.0, 5e-324]),
                       np.array([1e-3, 2e-3]))  # fmt: skip
    assert ours.tolist() == [1e-3]
