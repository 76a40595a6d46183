"""Damaged CAN logs: truncated, garbage, mixed formats, CRLF, huge lines, broken gzip and BLF.

Every log is written by python-can's own writers from a real run's bus.log, then damaged.
Reading one never raises anything but ConfigError (the file cannot be opened at all);
otherwise the frames before the damage are kept, and ``unreadable`` says in one short
line where the read stopped or which lines were skipped.
"""

from __future__ import annotations

import gzip
import logging
import random
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.contract import Contract, load_contract
from etcs_common.errors import ConfigError
from hil.logs.trace import LogTrace, trace_from_log
from hil.rig.closed_loop import run_virtual
from tests.conftest import REALDATA, case

TEXT = (".log", ".asc", ".trc", ".csv")
ALL = (*TEXT, ".blf", ".log.gz", ".asc.gz", ".trc.gz", ".blf.gz")
ONE_LINE = 200


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A real 0.3 s closed-loop run's bus.log, and the same frames in every format python-can writes."""
    contract = load_contract()
    scenario, params = case("case1")
    folder = tmp_path_factory.mktemp("logs")
    run_virtual(replace(scenario, duration_s=0.3), params, contract, "lockstep", log_path=folder / "bus.log")
    frames = list(can.LogReader(str(folder / "bus.log")))
    paths = {}
    for suffix in ALL:
        path = folder / f"run{suffix}"
        if suffix == ".blf.gz":  # python-can writes no compressed BLF; gzip is gzip
            path.write_bytes(gzip.compress((folder / "run.blf").read_bytes()))
        else:
            with can.Logger(path) as writer:
                for frame in frames:
                    writer.on_message_received(frame)
        paths[suffix] = path
    return paths


def outcome(path: Path, contract: Contract) -> LogTrace | None:
    """The read, checked for one short line whatever happened; None for a ConfigError."""
    try:
        result = trace_from_log(path, contract)
    except ConfigError as exc:
        text = str(exc)
        assert str(path) in text and "\n" not in text and len(text.replace(str(path), "")) <= ONE_LINE, text
        return None
    if result.unreadable is not None:
        assert "\n" not in result.unreadable and len(result.unreadable) <= ONE_LINE, result.unreadable
    assert len(result.trace) <= result.frames
    return result


def same_rows(partial: LogTrace, full: LogTrace) -> None:
    """The rows read before the damage are the undamaged log's first rows."""
    n = max(len(partial.trace) - 1, 0)  # the last row may lack the command that answered it
    for column in ("theta", "omega", "u_applied", "theta_ref"):
        np.testing.assert_array_equal(partial.trace[column][:n], full.trace[column][:n])


def damage(path: Path, data: bytes, suffix: str) -> Path:
    out = path.with_name(f"damaged{suffix}")
    out.write_bytes(data)
    return out


@pytest.mark.parametrize("suffix", ALL)
def test_every_format_reads_like_the_candump_log(suffix: str, logs: dict[str, Path], contract: Contract) -> None:
    full = trace_from_log(logs[".log"], contract)
    result = trace_from_log(logs[suffix], contract)
    assert result.unreadable is None and result.malformed_lines == 0 and result.receive.rejected_total == 0
    assert len(result.trace) == len(full.trace) > 250
    same_rows(result, full)


@pytest.mark.parametrize("suffix", ALL)
@pytest.mark.parametrize("fraction", [0.0005, 0.01, 0.37, 0.5, 0.999])
def test_a_truncated_log_keeps_the_frames_before_the_cut(
    suffix: str, fraction: float, logs: dict[str, Path], contract: Contract
) -> None:
    data = logs[suffix].read_bytes()
    cut = max(1, int(len(data) * fraction))
    full = trace_from_log(logs[suffix], contract)
    result = outcome(damage(logs[suffix], data[:cut], suffix), contract)
    if result is None:  # only a cut inside the header leaves nothing to open
        assert cut < 200
        return
    assert result.frames <= full.frames  # a gzip cut in its trailer still holds every frame
    same_rows(result, full)
    if suffix.endswith((".gz", ".blf")):  # a compressed or binary log knows it was cut
        assert result.unreadable is not None and result.unreadable.startswith("stopped after"), result.unreadable
    if suffix == ".log":  # at most the half line at the end is malformed
        assert result.malformed_lines <= 1


@pytest.mark.parametrize("suffix", ALL)
def test_binary_garbage_gives_one_line(suffix: str, logs: dict[str, Path], contract: Contract) -> None:
    rng = random.Random(suffix)
    for size in (1, 100, 70_000):
        garbage = bytes(rng.getrandbits(8) for _ in range(size))
        result = outcome(damage(logs[suffix], garbage, suffix), contract)
        assert result is None or len(result.trace) == 0


def test_asc_lines_inside_a_candump_log_are_counted_and_skipped(logs: dict[str, Path], contract: Contract) -> None:
    full = trace_from_log(logs[".log"], contract)
    lines = logs[".log"].read_text().splitlines(keepends=True)
    asc = [line for line in logs[".asc"].read_text().splitlines(keepends=True) if " Rx " in line][:5]
    mixed = lines[:40] + asc + lines[40:200] + ["\x00\x01\x02 binary\n", "(1.5) etcs 110#XYZ\n"] + lines[200:]
    result = outcome(damage(logs[".log"], "".join(mixed).encode(), ".log"), contract)
    assert result is not None and result.malformed_lines == len(asc) + 2
    assert result.unreadable is not None and result.unreadable.startswith("skipped 7 malformed lines (first: line 41:")
    assert len(result.trace) == len(full.trace)
    same_rows(result, full)


def test_a_log_of_another_format_is_not_read_as_candump(logs: dict[str, Path], contract: Contract) -> None:
    result = outcome(damage(logs[".log"], logs[".asc"].read_bytes(), ".log"), contract)
    assert result is not None and result.frames == 0
    assert result.unreadable is not None and result.unreadable.startswith("stopped after 0 frames (line 1): not a")


@pytest.mark.parametrize("suffix", [".log", ".asc", ".trc", ".csv", ".log.gz", ".asc.gz"])
def test_crlf_line_endings_read_the_same_as_lf(suffix: str, logs: dict[str, Path], contract: Contract) -> None:
    data = logs[suffix].read_bytes()
    lf = (gzip.decompress(data) if suffix.endswith(".gz") else data).replace(b"\r\n", b"\n")  # TRC is written CRLF
    results = []
    for text in (lf, lf.replace(b"\n", b"\r\n")):
        written = gzip.compress(text) if suffix.endswith(".gz") else text
        result = outcome(damage(logs[suffix], written, suffix), contract)
        assert result is not None and result.unreadable is None and len(result.trace) > 250
        results.append(result)
    assert results[0].frames == results[1].frames
    np.testing.assert_array_equal(results[0].trace.data, results[1].trace.data)


@pytest.mark.parametrize("suffix", TEXT)
def test_a_ten_megabyte_line_is_neither_held_nor_echoed(
    suffix: str, logs: dict[str, Path], contract: Contract, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    lines = logs[suffix].read_bytes().splitlines(keepends=True)
    huge = b"1.0 " + b"7" * 10_000_000 + b"\n"
    result = outcome(damage(logs[suffix], b"".join([*lines[:300], huge, *lines[300:]]), suffix), contract)
    assert result is not None and result.unreadable is not None
    assert "line 301" in result.unreadable and "OverlongLineError" in result.unreadable
    full = trace_from_log(logs[suffix], contract)
    if suffix == ".log":  # skipped, and the read goes on
        assert result.malformed_lines == 1 and len(result.trace) == len(full.trace)
    same_rows(result, full)
    assert all(len(record.getMessage()) <= ONE_LINE for record in caplog.records)


def test_python_cans_readers_do_not_echo_a_bad_line(
    logs: dict[str, Path], contract: Contract, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    """The TRC reader logs every line it cannot parse, whole: a damaged log must not reach stderr."""
    caplog.set_level(logging.DEBUG)
    lines = logs[".trc"].read_bytes().splitlines(keepends=True)
    data_lines = [i for i, line in enumerate(lines) if not line.startswith(b";")]
    bad = b"      7) " + b"Q" * 5000 + b"\n"  # too few columns: python-can's TRC reader skips it with a warning
    result = outcome(damage(logs[".trc"], b"".join([*lines[: data_lines[10]], bad, *lines[data_lines[10] :]]), ".trc"),
                     contract)  # fmt: skip
    assert result is not None
    assert all("QQQQ" not in record.getMessage() for record in caplog.records)
    assert "QQQQ" not in capfd.readouterr().err


def test_a_damaged_gzip_gives_one_line_or_the_frames_before_the_damage(
    logs: dict[str, Path], contract: Contract
) -> None:
    data = logs[".log.gz"].read_bytes()
    full = trace_from_log(logs[".log.gz"], contract)
    assert outcome(damage(logs[".log.gz"], b"PK" + data[2:], ".log.gz"), contract) is None  # not gzip: one line
    for cut in (20, len(data) // 3, len(data) - 4):
        result = outcome(damage(logs[".log.gz"], data[:cut], ".log.gz"), contract)
        assert result is None or (result.unreadable or "").startswith("stopped after")
        if result is not None:
            same_rows(result, full)
    rng = random.Random(7)
    stopped = 0
    for _ in range(40):
        flipped = bytearray(data)
        position = rng.randrange(len(data))
        flipped[position] ^= 1 << rng.randrange(8)
        result = outcome(damage(logs[".log.gz"], bytes(flipped), ".log.gz"), contract)
        if result is not None and result.unreadable is not None:
            stopped += result.unreadable.startswith("stopped after")
    assert stopped > 20  # the deflate stream or gzip's CRC-32 finds almost every flipped bit


def test_a_damaged_blf_gives_one_line_or_the_frames_before_the_damage(
    logs: dict[str, Path], contract: Contract
) -> None:
    data = logs[".blf"].read_bytes()
    full = trace_from_log(logs[".blf"], contract)
    assert outcome(damage(logs[".blf"], b"GOLL" + data[4:], ".blf"), contract) is None  # wrong magic
    assert outcome(damage(logs[".blf"], data[:50], ".blf"), contract) is None  # not even a header
    for cut in (144, 160, len(data) // 2, len(data) - 1):
        result = outcome(damage(logs[".blf"], data[:cut], ".blf"), contract)
        assert result is not None and result.unreadable is not None and "byte" in result.unreadable
        same_rows(result, full)
    rng = random.Random(11)
    for _ in range(30):
        flipped = bytearray(data)
        for _ in range(rng.randrange(1, 4)):
            flipped[rng.randrange(144, len(data))] ^= 0xFF  # inside the containers
        result = outcome(damage(logs[".blf"], bytes(flipped), ".blf"), contract)
        assert result is None or result.unreadable is not None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(
    suffix=st.sampled_from([".log", ".asc", ".blf", ".trc", ".asc.gz", ".log.gz"]),
    edits=st.lists(
        st.tuples(st.sampled_from(["flip", "insert", "delete", "truncate"]), st.floats(0, 1), st.binary(max_size=12)),
        min_size=1,
        max_size=6,
    ),
)
def test_any_mutated_log_gives_one_line_or_a_trace(suffix: str, edits: list, small_logs: dict[str, bytes]) -> None:
    data = bytearray(small_logs[suffix])
    for op, where, payload in edits:
        at = int(where * len(data))
        if op == "flip" and data:
            data[min(at, len(data) - 1)] ^= payload[0] if payload else 0x55
        elif op == "insert":
            data[at:at] = payload
        elif op == "delete":
            del data[at : at + len(payload) + 1]
        else:
            del data[at:]
    path = small_logs["folder"] / f"mutated{suffix}"  # type: ignore[operator]
    path.write_bytes(bytes(data))
    outcome(path, load_contract())


@pytest.fixture(scope="module")
def small_logs(logs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The first 150 frames in each format: quick to mutate and read, still a real run's bytes."""
    folder = tmp_path_factory.mktemp("small")
    frames = list(can.LogReader(str(logs[".log"])))[:150]
    out: dict[str, object] = {"folder": folder}
    for suffix in (".log", ".asc", ".blf", ".trc", ".asc.gz", ".log.gz"):
        path = folder / f"small{suffix}"
        with can.Logger(path) as writer:
            for frame in frames:
                writer.on_message_received(frame)
        out[suffix] = path.read_bytes()
    return out


@pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")
def test_every_real_log_gives_one_line_or_a_trace(contract: Contract) -> None:
    logs = sorted(p for p in (REALDATA / "logs").rglob("*") if p.is_file())
    assert len(logs) > 20
    results = [outcome(path, contract) for path in logs]
    assert sum(r is not None for r in results) > 20
