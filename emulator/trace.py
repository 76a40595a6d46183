"""The run's trace: one row per control period, named columns, CSV in and out.

The same :class:`Trace` comes from the offline simulation, from the emulator node on the
bus, and (later) from a decoded CAN log, so metrics are computed one way for all three.
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import itertools
import json
import math
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np

from etcs_common.errors import ConfigError
from etcs_common.files import open_replacing
from etcs_common.signals import Reference


class TraceRow(NamedTuple):
    """One row of the trace: its fields are trace.csv's columns, in order.

    Units: s, rad, rad/s, V; flags are 0/1. ``faults_active`` is the bit mask of the
    emulator's injected faults in force (0 = none); ``ecu_fail_safe`` the fail-safe reason
    code the ECU reports in ETC_ControllerDiag (0 = normal, NaN = not sent).
    """

    t: float
    theta: float
    omega: float
    theta_ref: float
    theta_ref_dot: float
    u_request: float
    u_applied: float
    z1: float
    z2: float
    eta_hat: float
    bound_low: float
    bound_high: float
    envelope_low: float
    envelope_high: float
    command_timeout: float
    end_stop_contact: float
    impact_speed: float
    faults_active: float = 0.0
    ecu_fail_safe: float = math.nan

    @classmethod
    def at(
        cls, t: float, theta: float, omega: float, ref: Reference, *, u_request: float, u_applied: float, z1: float,
        z2: float, eta_hat: float, command_timeout: bool, end_stop_contact: bool, impact_speed: float,
        faults_active: int = 0, ecu_fail_safe: float = math.nan,
    ) -> TraceRow:  # fmt: skip
        """The row of the state (t, theta, omega) under the reference ``ref``."""
        return cls(
            t, theta, omega, ref.angle_rad, ref.rate_rad_s, u_request, u_applied, z1, z2, eta_hat,
            ref.bound_low_rad, ref.bound_high_rad, ref.envelope_low_rad, ref.envelope_high_rad,
            float(command_timeout), float(end_stop_contact), impact_speed, float(faults_active), ecu_fail_safe,
        )  # fmt: skip


#: Column order of trace.csv (the row's fields).
COLUMNS: tuple[str, ...] = TraceRow._fields
_INDEX = {name: i for i, name in enumerate(COLUMNS)}
#: trace.csv's last column when the run marked events (a scenario's ``events:``, the control API's marks):
#: 0 = none, n = the n-th event of the run, in the row of the period it was marked at. Only then: a
#: run without events writes the columns it always wrote.
EVENT_COLUMN = "event"


@dataclass(frozen=True)
class EventMark:
    """One event of a run: its number (from 1), its label, the tick whose period start it marks, its plant time."""

    id: int
    label: str
    tick: int
    t_s: float
    source: str = "scenario"  # "scenario" (its events: key) or "api" (a mark through the control API)

    def as_dict(self) -> dict[str, Any]:
        """As report.json's ``events`` lists it."""
        return {"id": self.id, "label": self.label, "tick": self.tick, "t_s": round(self.t_s, 9), "source": self.source}


@dataclass(frozen=True)
class Trace:
    """Columns of equal length as float64 arrays (NaN where a value is unknown), and the run's event marks."""

    data: np.ndarray  # shape (rows, len(COLUMNS))
    marks: tuple[EventMark, ...] = ()  # row = tick; trace.csv's ``event`` column when there are any

    def __getitem__(self, column: str) -> np.ndarray:
        if column == EVENT_COLUMN:
            return self.event_column()
        return self.data[:, _INDEX[column]]

    def event_column(self) -> np.ndarray:
        """0 in every row but those of a mark (the last mark of a row, if one period has several)."""
        column = np.zeros(len(self))
        for mark in self.marks:
            if 0 <= mark.tick < len(column):
                column[mark.tick] = mark.id
        return column

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def write_csv(self, path: str | Path) -> None:
        """CSV as ``csv.writer`` writes it (``\\r\\n`` line ends), every value ``repr(float(v))``, NaN as ``nan``.

        A block of rows at a time, column by column (:func:`csv_blocks`): for a long trace with
        pyarrow installed, its C++ shortest-digits formatter, set into repr's layout; else
        ``repr`` once per distinct value of a block's column. The bytes are the same either way.
        """
        data, columns = self._columns()
        with open_replacing(Path(path), "wb") as f:
            f.write((",".join(columns) + _LINE_END).encode("ascii"))
            for text in csv_blocks(data):
                f.write(text)

    def _columns(self) -> tuple[np.ndarray, tuple[str, ...]]:
        """The table written (the ``event`` column last when the run marked events) and its column names."""
        if self.marks:
            return np.column_stack((self.data, self.event_column())), (*COLUMNS, EVENT_COLUMN)
        return self.data, COLUMNS

    def write(self, out_dir: Path, trace_format: str = "csv") -> Path:
        """``trace.csv`` or ``trace.parquet`` (:data:`TRACE_FORMATS`) in ``out_dir``; returns its path."""
        path = out_dir / f"trace.{trace_format}"
        if trace_format == "parquet":
            self.write_parquet(path)
        else:
            self.write_csv(path)
        return path

    def write_parquet(self, path: str | Path) -> None:
        """Parquet (zstd) of float64 columns: the values bit for bit; the event marks, labels too, in its metadata.

        Row groups of :data:`_PARQUET_GROUP_ROWS`, as :class:`TraceStream` writes them: the same bytes.
        """
        data, columns = self._columns()
        with open_replacing(Path(path), "wb") as f:
            writer = _ParquetBlocks(f, columns, self.marks)
            for start in range(0, len(data), _PARQUET_GROUP_ROWS):
                writer.write(data[start : start + _PARQUET_GROUP_ROWS])
            writer.close()

    @classmethod
    def read(cls, path: str | Path) -> Trace:
        """A trace.csv or trace.parquet (by suffix) read back; ConfigError (one line) if it is not a trace."""
        path = Path(path)
        return cls.read_parquet(path) if path.suffix.lower() == ".parquet" else cls.read_csv(path)

    @classmethod
    def read_parquet(cls, path: str | Path) -> Trace:
        pa, pq = _pyarrow_parquet(str(path))
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise ConfigError([f"{path}: expected a trace in Parquet, but got {type(exc).__name__}"]) from None
        missing = [c for c in COLUMNS if c not in table.column_names]
        if missing:
            raise ConfigError([f"{path}: expected the trace's columns, but {', '.join(missing[:3])} missing"])
        data = np.column_stack([table.column(c).to_numpy().astype(np.float64, copy=False) for c in COLUMNS])
        metadata = table.schema.metadata or {}
        marks: tuple[EventMark, ...] = ()
        if _MARKS_KEY in metadata:
            marks = tuple(EventMark(m["id"], m["label"], m["tick"], m["t_s"], m["source"])
                          for m in json.loads(metadata[_MARKS_KEY]))  # fmt: skip
        elif EVENT_COLUMN in table.column_names:
            marks = _marks_of(data, table.column(EVENT_COLUMN).to_numpy())
        return cls(data.reshape(-1, len(COLUMNS)), marks)

    @classmethod
    def read_csv(cls, path: str | Path) -> Trace:
        """A trace.csv read back exactly (pyarrow's parser where installed, else the csv module and float())."""
        with Path(path).open(newline="", encoding="utf-8") as f:
            header = next(csv.reader(f), [])
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise ConfigError([f"{path}: expected a trace's columns, but {', '.join(missing[:3])} missing"])
        names = [*COLUMNS, *([EVENT_COLUMN] if EVENT_COLUMN in header else [])]
        big = Path(path).stat().st_size >= _PYARROW_FROM_ROWS * 100  # a trace.csv row is some 200 bytes
        table = _read_csv_arrow(Path(path), names) if _worth_pyarrow(_PYARROW_FROM_ROWS if big else 0) else None
        if table is None:
            with Path(path).open(newline="", encoding="utf-8") as f:
                reader = csv.reader(f)
                header = next(reader)
                order = [header.index(c) for c in names]
                try:
                    rows = [[float(r[i]) for i in order] for r in reader]
                except (ValueError, IndexError):
                    raise ConfigError([f"{path}: expected a number in every field of the trace"]) from None
            table = np.array(rows, dtype=float).reshape(-1, len(order))
        if len(names) == len(COLUMNS):
            return cls(table)
        data = table[:, : len(COLUMNS)]
        # The labels are report.json's: the CSV keeps the numbers only.
        return cls(np.ascontiguousarray(data), _marks_of(data, table[:, -1]))


#: The formats a run writes its trace in (``--trace-format``): CSV (the default) and Parquet (needs pyarrow).
TRACE_FORMATS = ("csv", "parquet")
_MARKS_KEY = b"etcs_hil.marks"


def is_trace_file(path: Path) -> bool:
    """Whether ``path`` names a run's trace (a .parquet, or a .csv whose header is the trace's), not a CAN log.

    python-can's CSV logs share the suffix: the header tells them apart.
    """
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        return True
    if suffix != ".csv" or not path.is_file():
        return False
    try:
        with path.open(encoding="utf-8", errors="replace") as f:
            head = f.readline(4096)
    except OSError:
        return False
    return head.startswith(",".join(COLUMNS[:3]) + ",")


def check_trace_format(trace_format: str) -> None:
    """ConfigError (one line) for a format this installation cannot write: before a run, not after it."""
    if trace_format not in TRACE_FORMATS:
        raise ConfigError([f"--trace-format: expected one of {', '.join(TRACE_FORMATS)}, but got {trace_format!r}"])
    if trace_format == "parquet" and not _importable("pyarrow", "pyarrow.parquet"):
        _pyarrow_parquet("--trace-format parquet")  # its one-line error


def _importable(*names: str) -> bool:
    """Whether the modules can be imported, found without importing them (pyarrow takes 0.1 s: a run imports it
    in its trace's thread). A module set to None in sys.modules cannot; a submodule not imported yet is taken
    to be where its package is."""
    for name in names:
        if name in sys.modules:
            if sys.modules[name] is None:
                return False
        elif "." not in name:
            try:
                if importlib.util.find_spec(name) is None:
                    return False
            except (ImportError, ValueError):
                return False
    return True


def _pyarrow_parquet(what: str) -> tuple[Any, Any]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ConfigError([f"{what}: expected pyarrow for Parquet, but it is not installed "
                           "(pip install 'etcs-hil[sweep]')"]) from None  # fmt: skip
    return pa, pq


def _read_csv_arrow(path: Path, names: list[str]) -> np.ndarray:
    """The columns ``names`` of a trace.csv as float64 (pyarrow's parser rounds each number correctly, as float())."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    options = pcsv.ConvertOptions(
        column_types=dict.fromkeys(names, pa.float64()), include_columns=names, null_values=["nan"],
        strings_can_be_null=False,
    )  # fmt: skip
    try:
        table = pcsv.read_csv(path, convert_options=options)
    except (pa.ArrowInvalid, OSError):
        raise ConfigError([f"{path}: expected a number in every field of the trace"]) from None
    # "nan" is read as a null (pyarrow's parser takes no NaN): a null of a float column is NaN in numpy.
    columns = [table.column(name).to_numpy(zero_copy_only=False).astype(np.float64, copy=False) for name in names]
    return np.column_stack(columns).reshape(-1, len(names)) if columns else np.zeros((0, 0))


def _marks_of(data: np.ndarray, event: np.ndarray) -> tuple[EventMark, ...]:
    """The marks an ``event`` column gives (ids and rows; the labels are report.json's)."""
    return tuple(
        EventMark(int(event[row]), "", int(row), float(data[row, _INDEX["t"]])) for row in np.flatnonzero(event)
    )


_LINE_END = "\r\n"  # csv.writer's
#: Rows formatted at once: the text of one block is held, never the whole file's.
_CSV_BLOCK_ROWS = 1 << 15


def _block_text(block: np.ndarray) -> str:
    """Rows of the CSV, each ending in a line end; neighbouring columns constant over the block are joined once."""
    parts: list[list[str]] = []
    constant: list[str] = []  # the texts of the constant columns since the last varying one
    for j in range(block.shape[1]):
        column = block[:, j]
        bits = np.ascontiguousarray(column, dtype=np.float64).view(np.uint64)
        if len(bits) and bool(np.all(bits == bits[0])):
            constant.append(repr(float(column[0])))
            continue
        if constant:
            parts.append([",".join(constant)] * len(block))
            constant = []
        parts.append(column_text(column))
    if constant:
        parts.append([",".join(constant)] * len(block))
    return _LINE_END.join(map(",".join, zip(*parts, strict=True))) + _LINE_END


def column_text(column: np.ndarray) -> list[str]:
    """Each value as ``repr(float(v))`` (NaN: ``nan``), formatted once per distinct value (by bit pattern).

    repr round-trips a float64 exactly: lock-step traces compare byte for byte. Distinct by
    bits, so -0.0 stays ``-0.0``; every NaN is ``nan``, as repr writes it.
    """
    values = np.ascontiguousarray(column, dtype=np.float64)
    if len(values) < 2:
        return [repr(v) for v in values.tolist()]
    bits = values.view(np.uint64)
    starts = np.flatnonzero(np.concatenate(([True], bits[1:] != bits[:-1])))  # runs of one value
    if len(starts) > len(values) // 2:  # few repeats (time): sorting would cost more than it saves
        return [repr(v) for v in values.tolist()]
    distinct, which = np.unique(bits[starts], return_inverse=True)
    texts = np.array([repr(v) for v in distinct.view(np.float64).tolist()], dtype=object)
    runs = np.diff(np.append(starts, len(values)))
    return cast(list[str], np.repeat(texts[which], runs).tolist())


def csv_blocks(data: np.ndarray) -> Iterator[bytes | memoryview]:
    """The CSV rows of ``data``, a block of rows at a time, each row ending in a line end: repr of every value.

    With pyarrow, two blocks are formatted at once on two threads (its kernels let go of
    the interpreter lock), each while the one before is written.
    """
    starts = range(0, len(data), _CSV_BLOCK_ROWS)
    if not _worth_pyarrow(len(data)):
        for start in starts:
            yield _block_text(data[start : start + _CSV_BLOCK_ROWS]).encode("ascii")
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=_CSV_THREADS) as pool:
        pending = [pool.submit(_arrow_block, data[start : start + _CSV_BLOCK_ROWS]) for start in starts[:_CSV_THREADS]]
        for start in starts[_CSV_THREADS:]:
            done = pending.pop(0).result()
            pending.append(pool.submit(_arrow_block, data[start : start + _CSV_BLOCK_ROWS]))  # held: a block or two
            yield done
        for future in pending:
            yield future.result()


#: Blocks formatted at once (two cores here; more would hold more text and gain nothing).
_CSV_THREADS = 2


#: Rows from which pyarrow is worth its import (about 0.2 s, the time repr takes for some 200 000 values).
_PYARROW_FROM_ROWS = 20_000


def _worth_pyarrow(rows: int) -> bool:
    """Whether to format (or parse) ``rows`` rows with pyarrow: installed, and already imported or a long trace."""
    return (rows >= _PYARROW_FROM_ROWS or "pyarrow.compute" in sys.modules) and _have_pyarrow()


def _have_pyarrow() -> bool:
    try:
        import pyarrow.compute  # noqa: F401
    except ImportError:
        return False
    return True


def _arrow_block(block: np.ndarray) -> memoryview:
    """:func:`_block_text`'s bytes, made by pyarrow's kernels (a block's text, held once)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    parts: list[Any] = []
    constant: list[str] = []  # neighbouring columns constant over the block: joined once, as text
    formatted: dict[bytes, Any] = {}  # a column equal to one before it (u_applied = u_request, unsaturated)
    for j in range(block.shape[1]):
        column = np.ascontiguousarray(block[:, j], dtype=np.float64)
        bits = column.view(np.uint64)
        if bool(np.all(bits == bits[0])):
            constant.append(repr(float(column[0])))
            continue
        if constant:
            parts.append(",".join(constant))
            constant = []
        key = bits.tobytes()
        if key not in formatted:
            formatted[key] = arrow_column_text(column)
        parts.append(formatted[key])
    if constant:
        parts.append(",".join(constant))
    if not any(isinstance(part, pa.Array) for part in parts):  # every column constant
        return memoryview((",".join(parts) + _LINE_END).encode("ascii") * len(block))
    if isinstance(parts[-1], str):  # the line end rides on the last constant columns' text
        parts[-1] += _LINE_END
        rows = pc.binary_join_element_wise(*parts, ",")
    else:
        rows = pc.binary_join_element_wise(pc.binary_join_element_wise(*parts, ","), _LINE_END, "")
    offsets = np.frombuffer(rows.buffers()[1], dtype=np.int32)[rows.offset : rows.offset + len(rows) + 1]
    return memoryview(rows.buffers()[2])[int(offsets[0]) : int(offsets[-1])]


#: Where repr and pyarrow lay the same shortest digits out alike: fixed notation in [1e-4, 1e10)
#: (pyarrow then leaves an integer's ".0" off), scientific from 1e16 on. Below 1e-4 (pyarrow:
#: fixed down to 1e-6, "e-7" after: see _TINY_LAYOUT) and in [1e10, 1e16) (pyarrow: scientific) they differ.
#: The boundaries are the float64 powers of ten, and repr keeps the order of the floats.
_FIXED_BELOW, _FIXED_FROM, _SCIENTIFIC_FROM = 1e10, 1e-4, 1e16


#: pyarrow's layouts of 0 < |v| < 1e-4 turned into repr's (the digits are the same): pyarrow writes
#: fixed notation down to 1e-6 (``0.0000123``: repr ``1.23e-05``), then an exponent without
#: repr's leading 0 (``1e-7``: repr ``1e-07``).
_TINY_LAYOUT = (
    (r"^(-?)0\.00000([1-9])$", r"\1\2e-06"),
    (r"^(-?)0\.00000([1-9])(\d+)$", r"\1\2.\3e-06"),
    (r"^(-?)0\.0000([1-9])$", r"\1\2e-05"),
    (r"^(-?)0\.0000([1-9])(\d+)$", r"\1\2.\3e-05"),
    (r"e-(\d)$", r"e-0\1"),
)


def arrow_column_text(column: np.ndarray) -> Any:
    """A pyarrow string array of ``repr(float(v))`` for each value (NaN: ``nan``), formatted once per run of a value.

    pyarrow's cast writes the shortest digits that round-trip, the closest to the value
    (double-conversion), which repr writes too; where the two lay them out differently
    (see ``_FIXED_FROM``), the text below 1e-4 is moved into repr's layout by regular
    expressions, repr formats the rare value in [1e10, 1e16), and an integer gets repr's ``.0``.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    values = np.ascontiguousarray(column, dtype=np.float64)
    n = len(values)
    bits = values.view(np.uint64)
    starts = np.flatnonzero(np.concatenate(([True], bits[1:] != bits[:-1]))) if n else np.zeros(0, dtype=np.int64)
    repeated = len(starts) <= n // 4  # long runs (quantised signals, flags): each run's value formatted once
    if repeated:
        values = values[starts]
    text = pc.cast(pa.array(values), pa.string())
    magnitude = np.abs(values)
    with np.errstate(invalid="ignore"):
        tiny = (magnitude < _FIXED_FROM) & (magnitude > 0)
        laid_out_otherwise = (magnitude >= _FIXED_BELOW) & (magnitude < _SCIENTIFIC_FROM)
        integral = (magnitude < _FIXED_BELOW) & (np.floor(values) == values)
    if tiny.any():  # common (a rate at rest): pyarrow's digits moved into repr's layout, no repr
        mask = pa.array(tiny)
        texts = pc.filter(text, mask)
        for pattern, replacement in _TINY_LAYOUT:
            texts = pc.replace_substring_regex(texts, pattern, replacement)
        text = pc.replace_with_mask(text, mask, texts)
    if laid_out_otherwise.any():  # rare: repr itself
        texts = pa.array([repr(v) for v in values[laid_out_otherwise].tolist()], pa.string())
        text = pc.replace_with_mask(text, pa.array(laid_out_otherwise), texts)
    if integral.any():
        mask = pa.array(integral)
        text = pc.replace_with_mask(text, mask, pc.binary_join_element_wise(pc.filter(text, mask), ".0", ""))
    if repeated:
        text = text.take(pa.array(np.repeat(np.arange(len(starts)), np.diff(np.append(starts, n)))))
    return text


#: Rows of one Parquet row group (a trace of 500 s at 1 ms has four).
_PARQUET_GROUP_ROWS = 1 << 17


class _ParquetBlocks:
    """A Parquet file of the trace's float64 columns, written a row group at a time into ``f``."""

    def __init__(self, f: Any, columns: Sequence[str], marks: Sequence[EventMark]) -> None:
        pa, pq = _pyarrow_parquet("trace.parquet")
        metadata = {_MARKS_KEY: json.dumps([mark.as_dict() | {"t_s": mark.t_s} for mark in marks])} if marks else None
        self._pa, self._columns = pa, tuple(columns)
        self._schema = pa.schema([(name, pa.float64()) for name in columns], metadata=metadata)
        # No dictionary pages: float columns rarely repeat enough, and trying costs more than zstd saves.
        self._writer = pq.ParquetWriter(f, self._schema, compression="zstd", use_dictionary=False)

    def write(self, block: np.ndarray) -> None:
        """One row group of ``block``'s rows (at most _PARQUET_GROUP_ROWS)."""
        arrays = [self._pa.array(np.ascontiguousarray(block[:, j])) for j in range(len(self._columns))]
        self._writer.write_table(self._pa.Table.from_arrays(arrays, schema=self._schema))

    def close(self) -> None:
        self._writer.close()


def _csv_block(block: np.ndarray, arrow: bool) -> bytes | memoryview:
    """The CSV text of ``block``'s rows: pyarrow's formatter or repr's (the same bytes)."""
    return _arrow_block(block) if arrow else _block_text(block).encode("ascii")


class TraceStream:
    """A trace file written while its rows are still being computed, a block at a time, in a thread of its own.

    For a run that fills one row array in order (the offline kernel): :meth:`offer` hands over the
    rows final so far (a view of the array's first rows), and a thread formats and writes each whole
    block as soon as it is complete, while the run goes on: the compiled kernel lets go of the
    interpreter lock, so on two cores the trace costs almost no time of its own. :meth:`end` gives the
    trace itself (its rows, then no more: the thread writes the rest), and :meth:`place` waits for the
    thread and renames the new file into place. The bytes are those :meth:`Trace.write` writes: the
    blocks start where its blocks start (CSV: :data:`_CSV_BLOCK_ROWS`; Parquet: its row groups).
    :meth:`abandon` removes the new file (the target stays as it was).

    Event marks go into the CSV's header and the Parquet's schema, so they must be known when the
    file opens: ``marks``, for a trace that is whole when the stream starts (:meth:`end` at once,
    nothing offered). A trace that ends with other marks than those is written by :meth:`Trace.write`
    at :meth:`place`.
    """

    def __init__(self, out_dir: Path, trace_format: str, rows: int, marks: Sequence[EventMark] = ()) -> None:
        """``rows``: the most rows the run can have (a long CSV is formatted by pyarrow, as Trace.write does)."""
        check_trace_format(trace_format)
        self._marks = tuple(marks)
        self.path = out_dir / f"trace.{trace_format}"
        self._format = trace_format
        self._block = _PARQUET_GROUP_ROWS if trace_format == "parquet" else _CSV_BLOCK_ROWS
        self._expected_rows = rows
        self._files = contextlib.ExitStack()
        self._file = self._files.enter_context(open_replacing(self.path, "wb"))
        self._ready = threading.Condition()
        self._rows: np.ndarray = np.empty((0, len(COLUMNS)))  # the rows offered so far (guarded by _ready)
        self._ended = False  # no more rows: the thread writes the rest
        self._cancelled = False
        self._trace: Trace | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._write_all, name="trace-stream", daemon=True)
        self._thread.start()

    def offer(self, rows: np.ndarray) -> None:
        """The run's rows so far (they do not change after this); the thread wakes for each whole block."""
        if self._marks:
            raise RuntimeError("TraceStream.offer on a stream with marks: its rows carry the event column")
        with self._ready:
            if self._ended:
                return
            whole = len(rows) // self._block > len(self._rows) // self._block
            self._rows = rows
            if whole:
                self._ready.notify()

    def end(self, trace: Trace) -> None:
        """``trace`` is the run's (its rows begin with those offered): the thread writes the rest. Once only."""
        with self._ready:
            if self._ended:
                return
            self._trace, self._ended = trace, True
            if trace.marks == self._marks:
                self._rows = trace._columns()[0]
            else:
                self._cancelled = True  # its header or schema names other marks: Trace.write at place()
            self._ready.notify()

    def place(self) -> Path:
        """Wait for the thread, and rename the new file onto trace.csv/trace.parquet; raises what the thread raised."""
        if not self._ended:
            raise RuntimeError("TraceStream.place before end")
        self._thread.join()
        assert self._trace is not None
        if self._error is not None or self._cancelled:
            self._close(self._error or _StreamAbandonedError())
            if self._error is not None:
                raise self._error
            return self._trace.write(self.path.parent, self._format)
        self._close(None)
        return self.path

    def abandon(self) -> None:
        """Stop the thread and remove the new file; the target stays as it was. Safe to call more than once."""
        with self._ready:
            self._cancelled = self._ended = True
            self._ready.notify()
        self._thread.join()
        self._close(_StreamAbandonedError())

    def _close(self, error: BaseException | None) -> None:
        if error is None:
            self._files.close()
        else:
            self._files.__exit__(type(error), error, None)  # the new file removed, not placed
        self._files = contextlib.ExitStack()

    def _write_all(self) -> None:
        try:
            self._write_blocks()
        except BaseException as error:  # raised in the run's thread, by place()
            self._error = error

    def _write_blocks(self) -> None:
        """Each whole block as it is offered, the rest once ended; the writer opens with the first rows (pyarrow
        imports then, in this thread, while the run's kernel computes)."""
        written, writer = 0, None
        try:
            while True:
                with self._ready:
                    while not (self._cancelled or self._ended or len(self._rows) - written >= self._block):
                        self._ready.wait()
                    if self._cancelled:
                        return
                    rows, ended = self._rows, self._ended
                end = len(rows) if ended else written + (len(rows) - written) // self._block * self._block
                if writer is None:
                    writer = self._open_writer()
                for start in range(written, end, self._block):
                    block = rows[start : min(start + self._block, end)]
                    if isinstance(writer, _ParquetBlocks):
                        writer.write(block)
                    else:
                        self._file.write(_csv_block(block, writer))
                written = end
                if ended:
                    return
        finally:
            if isinstance(writer, _ParquetBlocks):
                writer.close()

    def _open_writer(self) -> _ParquetBlocks | bool:
        """The Parquet writer, or for CSV (its header written) whether pyarrow formats it; pyarrow imports here."""
        columns = (*COLUMNS, EVENT_COLUMN) if self._marks else COLUMNS
        if self._format == "parquet":
            return _ParquetBlocks(self._file, columns, self._marks)
        self._file.write((",".join(columns) + _LINE_END).encode("ascii"))
        return _worth_pyarrow(self._expected_rows)


class _StreamAbandonedError(Exception):
    """The reason given to a stream's new file when it is removed, not placed."""


class TraceRecorder:
    """Collects rows cheaply during a run; :meth:`trace` freezes them into a Trace."""

    def __init__(self) -> None:
        self._rows: list[Sequence[float]] = []

    def append(self, row: TraceRow) -> None:
        # Kept as a plain tuple of numbers: the garbage collector stops tracking those at its first pass
        # (named tuples it tracks for ever), so a long run's full collections do not walk every row.
        self._rows.append(tuple(row))

    def __len__(self) -> int:
        return len(self._rows)

    def trace(self, marks: Sequence[EventMark] = ()) -> Trace:
        # Flattened first (every row is a TraceRow, one value per column): np.fromiter takes the numbers
        # 4-8x as fast as np.array takes the row tuples, and gives the same values.
        width, rows = len(COLUMNS), self._rows
        flat = np.fromiter(itertools.chain.from_iterable(rows), dtype=float, count=width * len(rows))
        return Trace(flat.reshape(-1, width), tuple(marks))
