"""A trace written while its run computes it (TraceStream) is byte for byte the trace Trace.write writes."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.params import load_controller_params
from emulator import trace as trace_module
from emulator.scenario import load_scenario
from emulator.trace import COLUMNS, EventMark, Trace, TraceStream
from etcs_common.files import PART_MARK
from hil.cli import main
from hil.offline import simulate as simulate_module

ROOT = Path(__file__).resolve().parent.parent
CASE1 = ROOT / "scenarios" / "case1.yaml"
FORMATS = ("csv", "parquet")
#: Small blocks, so that a short trace streams in many of them (and a last, partial one).
BLOCK_ROWS = 16


@pytest.fixture(autouse=True)
def small_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trace_module, "_CSV_BLOCK_ROWS", BLOCK_ROWS)
    monkeypatch.setattr(trace_module, "_PARQUET_GROUP_ROWS", BLOCK_ROWS)
    monkeypatch.setattr(trace_module, "_PYARROW_FROM_ROWS", 0)  # pyarrow's CSV formatter too, however short


def sample_rows(n: int, seed: int = 0) -> np.ndarray:
    """Rows as a trace has them: smooth values, tiny ones, runs of flags, NaN (ecu_fail_safe), -0.0."""
    rng = np.random.default_rng(seed)
    data = rng.normal(size=(n, len(COLUMNS))) * rng.choice([1e-6, 1e-3, 1.0, 1e3], size=len(COLUMNS))
    data[:, 0] = np.arange(n) * 0.001
    data[:, COLUMNS.index("command_timeout")] = (np.arange(n) // 7) % 2
    data[:, COLUMNS.index("ecu_fail_safe")] = np.nan
    data[::5, COLUMNS.index("z2")] = -0.0
    return data


def whole(tmp_path: Path, trace: Trace, fmt: str) -> bytes:
    folder = tmp_path / "whole"
    folder.mkdir(parents=True, exist_ok=True)
    return trace.write(folder, fmt).read_bytes()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    rows=st.integers(0, 120),
    cuts=st.lists(st.integers(0, 120), max_size=12),
    fmt=st.sampled_from(FORMATS),
    column_major=st.booleans(),
)
def test_whatever_rows_are_offered_when_the_bytes_are_trace_writes(
    rows: int, cuts: list[int], fmt: str, column_major: bool, tmp_path: Path
) -> None:
    # One array filled in order, as the kernel fills it; a view of its first rows offered after each "call".
    array = np.empty((rows + 7, len(COLUMNS)), order="F" if column_major else "C")
    values = sample_rows(rows)
    folder = tmp_path / f"stream-{fmt}"
    folder.mkdir(exist_ok=True)
    stream = TraceStream(folder, fmt, rows)
    for cut in sorted(min(c, rows) for c in cuts):
        array[:cut] = values[:cut]
        stream.offer(array[:cut])
    array[:rows] = values
    trace = Trace(array[:rows])
    stream.end(trace)
    assert stream.place() == folder / f"trace.{fmt}"
    assert (folder / f"trace.{fmt}").read_bytes() == whole(tmp_path, Trace(values), fmt)
    assert not [p for p in folder.iterdir() if PART_MARK in p.name]


@pytest.mark.parametrize("fmt", FORMATS)
def test_an_abandoned_stream_leaves_the_target_as_it_was(fmt: str, tmp_path: Path) -> None:
    target = tmp_path / f"trace.{fmt}"
    target.write_bytes(b"the run before")
    stream = TraceStream(tmp_path, fmt, 100)
    stream.offer(sample_rows(100))  # some blocks written
    time.sleep(0.05)
    stream.abandon()
    stream.abandon()  # twice is harmless
    assert target.read_bytes() == b"the run before"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_trace_with_marks_is_written_whole_with_them(fmt: str, tmp_path: Path) -> None:
    data = sample_rows(50)
    marks = (EventMark(1, "step", 10, 0.01), EventMark(2, "gust", 33, 0.033))
    stream = TraceStream(tmp_path, fmt, 50)
    stream.offer(data[:40])
    stream.end(Trace(data, marks))
    stream.place()
    assert (tmp_path / f"trace.{fmt}").read_bytes() == whole(tmp_path, Trace(data, marks), fmt)
    assert [(m.id, m.tick) for m in Trace.read(tmp_path / f"trace.{fmt}").marks] == [(1, 10), (2, 33)]


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_whole_trace_with_marks_streams_them_from_the_start(fmt: str, tmp_path: Path) -> None:
    """write_outputs' case: the trace is whole when its stream opens, marks and all."""
    data = sample_rows(70)
    trace = Trace(data, (EventMark(1, "step", 0, 0.0), EventMark(2, "gust", 69, 0.069)))
    stream = TraceStream(tmp_path, fmt, len(trace), trace.marks)
    with pytest.raises(RuntimeError):
        stream.offer(data)  # its rows would lack the event column
    stream.end(trace)
    stream.place()
    assert (tmp_path / f"trace.{fmt}").read_bytes() == whole(tmp_path, trace, fmt)


def test_a_write_that_fails_in_the_thread_raises_in_place_and_places_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full_disk(block: np.ndarray, arrow: bool) -> bytes:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(trace_module, "_csv_block", full_disk)
    stream = TraceStream(tmp_path, "csv", 40)
    stream.offer(sample_rows(40))
    stream.end(Trace(sample_rows(40)))
    with pytest.raises(OSError, match="No space left"):
        stream.place()
    assert list(tmp_path.iterdir()) == []
    stream.abandon()  # after a failed place: nothing left to remove


def test_place_before_end_is_a_programming_error(tmp_path: Path) -> None:
    stream = TraceStream(tmp_path, "csv", 10)
    with pytest.raises(RuntimeError):
        stream.place()
    stream.abandon()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("engine", [[], ["--reference"]])
@pytest.mark.parametrize("fmt", FORMATS)
def test_simulate_writes_while_it_computes_the_trace_that_simulate_gives(
    fmt: str, engine: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    offered: list[int] = []
    offer = TraceStream.offer

    def counting(self: TraceStream, rows: np.ndarray) -> None:
        offered.append(len(rows))
        offer(self, rows)

    monkeypatch.setattr(TraceStream, "offer", counting)
    monkeypatch.setattr(simulate_module, "CHUNK_TICKS", 100)  # case 1 (1 000 periods) in ten kernel calls
    out = tmp_path / "out"
    argv = ["simulate", str(CASE1), "--out", str(out), "--no-plot", "--quiet", "--trace-format", fmt, *engine]
    assert main(argv) == 0
    scenario, controller = load_scenario(CASE1), load_controller_params(CASE1)
    expected = simulate_module.simulate(scenario, controller, reference=bool(engine))
    assert (out / f"trace.{fmt}").read_bytes() == whole(tmp_path, expected.trace, fmt)
    # The compiled path hands its rows over as it goes; the reference path has them at its end only.
    assert offered == ([] if engine else list(range(100, 1000, 100)))
    assert not [p for p in out.iterdir() if PART_MARK in p.name]


def test_the_compiled_kernel_lets_other_threads_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """The trace's thread formats rows while the kernel computes: the kernel must let go of the interpreter lock.

    A thread notes the time about every millisecond (it sleeps between, then needs the lock back). While a
    kernel that held the lock ran, it could note none; here it notes some in the middle of a long call.
    """
    scenario = load_scenario(CASE1, duration_s=100.0)  # 100 000 periods in one call: some 0.15 s of kernel
    controller = load_controller_params(CASE1)
    simulate_module.simulate(scenario, controller)  # compiled, or loaded from the cache, before the measure
    monkeypatch.setattr(simulate_module, "CHUNK_TICKS", scenario.ticks)
    kernel = simulate_module._compiled_kernel()[0]
    assert kernel is not None
    calls: list[tuple[float, float]] = []

    def timed_kernel(*arguments: object) -> object:
        start = time.perf_counter()
        result = kernel(*arguments)
        calls.append((start, time.perf_counter()))
        return result

    stamps: list[float] = []
    done = threading.Event()

    def note() -> None:
        while not done.is_set():
            stamps.append(time.perf_counter())
            time.sleep(0.001)

    noter = threading.Thread(target=note, daemon=True)
    noter.start()
    try:
        simulate_module._simulate_compiled(timed_kernel, scenario, controller, None)
    finally:
        done.set()
        noter.join()
    start, end = max(calls, key=lambda call: call[1] - call[0])  # the 100 000 periods (the last call: one row)
    assert end - start > 0.05
    inside = [s for s in stamps if start + 0.2 * (end - start) < s < end - 0.2 * (end - start)]
    assert inside, f"no note in the middle of a {end - start:.3f} s kernel call"


def test_write_outputs_keeps_the_trace_when_the_figure_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.results import figure
    from hil.results.outputs import write_outputs

    def broken(*arguments: object) -> None:
        raise RuntimeError("the figure broke")

    monkeypatch.setattr(figure, "plot_runs", broken)
    trace = Trace(sample_rows(90))
    with pytest.raises(RuntimeError, match="figure broke"):
        write_outputs(tmp_path, trace, {"controller": "ablf"}, plot_png=True)
    assert (tmp_path / "trace.csv").read_bytes() == whole(tmp_path / "w", trace, "csv")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json", "trace.csv", "w"]
