"""Reading CAN log files for the rig: every format python-can reads, damaged files included.

:class:`LogFrames` reads a log with python-can's readers (``can.io``: candump ``-L`` .log,
Vector .asc and .blf, PEAK .trc, python-can .csv, each optionally ``.gz``), one frame at a
time, as python-can's ``LogReader`` does, and keeps reading past what a damaged file holds:
a malformed line is counted and skipped once the first frame has been read, an overlong one
is skipped in chunks, never held or echoed whole, and a read that breaks mid-way says where
(line, or byte offset of a binary log). Files are opened as regular files only (no FIFO, no
device), and errors quote nothing of a file's content. The decoders above it
(:mod:`hil.logs.decode`, :mod:`hil.logs.trace`, :mod:`hil.logs.translate`,
:mod:`hil.logs.replay`) take their frames from here.
"""

from __future__ import annotations

import gzip
import io
import logging
import math
import os
import re
import stat
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any, cast

import can
from can.io.generic import BinaryIOMessageReader, TextIOMessageReader

from etcs_common.errors import ConfigError

#: Characters per line of a text log: real lines are a few hundred; a longer one is
#: malformed and skipped in chunks, never held (or echoed) whole.
MAX_LINE_CHARS = 1 << 16
#: Longest reason quoted from an exception, and longest ``unreadable`` text.
_REASON_CHARS = 120
_SUMMARY_CHARS = 200
_FORMATS = {
    ".asc": "Vector ASC",
    ".blf": "Vector BLF",
    ".csv": "python-can CSV",
    ".db": "python-can SQLite",
    ".log": "candump -L",
    ".mf4": "ASAM MF4",
    ".trc": "PEAK TRC",
}




class LogFileError(Exception):
    """Reading the file itself failed (decompression, I/O): the read cannot go on."""


class _ReadStopped(BaseException):
    """A stop was requested (a signal) in the middle of a reader's loop.

    A BaseException: python-can's readers, and the handlers here that take any Exception of a
    reader for damage, must not catch it.
    """


#: Lines of a text log between two looks at the stop request (a look costs one test per line).
_LINES_PER_STOP_CHECK = 1 << 14


class OverlongLineError(ValueError):
    """A line of a text log longer than MAX_LINE_CHARS (skipped, never held whole)."""


class _Lines:
    """The lines of a text log, numbered, each at most MAX_LINE_CHARS long.

    python-can's text readers iterate over their file line by line; this stands in for
    the file, so the line number is known when a reader fails, an over-long line is
    skipped without being held, and a new reader can go on where a failed one stopped.
    """

    def __init__(self, stream: IO[str]) -> None:
        self._stream = stream
        self.number = 0
        self.stop: Callable[[], bool] | None = None  # asked every _LINES_PER_STOP_CHECK lines and per long-line chunk

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = self._readline(MAX_LINE_CHARS + 1)
        if not line:
            raise StopIteration
        self.number += 1
        if not self.number % _LINES_PER_STOP_CHECK and self.stop is not None and self.stop():
            raise _ReadStopped
        if len(line) > MAX_LINE_CHARS and not line.endswith("\n"):
            length = len(line)
            while (chunk := self._readline(MAX_LINE_CHARS)) and not chunk.endswith("\n"):
                if self.stop is not None and self.stop():
                    raise _ReadStopped
                length += len(chunk)
            length += len(chunk)
            raise OverlongLineError(f"expected a line of at most {MAX_LINE_CHARS} characters, but got {length}")
        return line

    def _readline(self, limit: int) -> str:
        try:
            return self._stream.readline(limit)
        except Exception as exc:  # gzip, zlib and OS errors of a damaged file: all of them end the read
            raise LogFileError(short_reason(exc)) from exc

    def close(self) -> None:
        self._stream.close()


class _Bytes:
    """A binary log stream that remembers how far it was read, also after its reader closed it."""

    def __init__(self, stream: io.BufferedIOBase) -> None:
        self._stream = stream
        self.position = 0
        self.stop: Callable[[], bool] | None = None  # asked at every read (a BLF reads once per container)

    def read(self, size: int | None = -1) -> bytes:
        if self.stop is not None and self.stop():
            raise _ReadStopped
        try:
            data = self._stream.read(size)
        except Exception as exc:  # gzip, zlib and OS errors of a damaged file: all of them end the read
            raise LogFileError(short_reason(exc)) from exc
        self.position += len(data)
        return data

    def __getattr__(self, name: str) -> Any:  # whatever else a reader needs of its file
        return getattr(self._stream, name)

    def close(self) -> None:
        self._stream.close()


class LogFrames:
    """The frames of a log file, whatever damage it has; never raises once open.

    Opening raises :class:`ConfigError` (the file cannot be read at all). Iterating yields
    frames until the end or until the reader fails; :meth:`summary` says what was lost.
    ``stop``, when given, is asked while reading (also through long stretches of lines that
    hold no frame); True ends the iteration there and sets :attr:`stopped_by_request`.
    """

    def __init__(self, path: Path, *, stop: Callable[[], bool] | None = None) -> None:
        self.path = path
        self.stopped_by_request = False
        self.frames = 0
        self.malformed = 0
        self._first_malformed: str | None = None
        self._stopped: str | None = None
        suffix, compressed = log_format(path)
        reader_class = can.io.MESSAGE_READERS[suffix]
        self.kind = _FORMATS.get(suffix, suffix)
        self._candump = suffix == ".log"
        self._lines: _Lines | None = None
        self._binary: _Bytes | None = None
        try:
            # A reader may read in its constructor (ASC: up to its header, which may never come): stop asked there too.
            if issubclass(reader_class, TextIOMessageReader):
                self._lines = _Lines(self._open_text(compressed))
                self._lines.stop = stop
                self._reader: Any = reader_class(cast(Any, self._lines))
            elif issubclass(reader_class, BinaryIOMessageReader):
                self._binary = _Bytes(self._open_binary(compressed))
                self._binary.stop = stop
                self._reader = reader_class(cast(Any, self._binary))
            else:  # readers that take only a path (SQLite)
                self._reader = reader_class(str(path))
        except ConfigError:
            raise
        except _ReadStopped:
            self.stopped_by_request = True
            self._reader = iter(())  # nothing more is read: iterating ends at once
        except Exception as exc:  # python-can's readers raise many types on a file they cannot parse
            self.close()
            raise ConfigError([f"{path}: expected a {self.kind} log, but got {short_reason(exc)}"]) from None

    def _open_text(self, compressed: bool) -> IO[str]:
        # Undecodable bytes become U+FFFD: the line is then malformed, not the whole file.
        raw = self.open_gzip() if compressed else open_regular(self.path)
        return io.TextIOWrapper(raw, encoding="utf-8", errors="replace", newline=None)

    def _open_binary(self, compressed: bool) -> io.BufferedIOBase:
        return self.open_gzip() if compressed else open_regular(self.path)

    def open_gzip(self) -> gzip.GzipFile:
        return open_gzip(self.path, self.kind)

    def __iter__(self) -> Iterator[can.Message]:
        with _quiet_readers():
            while True:
                try:
                    for msg in self._reader:
                        if not math.isfinite(msg.timestamp):
                            self._malformed(ValueError(f"expected a finite timestamp, but got {msg.timestamp!r}"))
                            continue
                        self.frames += 1
                        yield msg
                    self._check_complete()
                    return
                except _ReadStopped:
                    self.stopped_by_request = True
                    return
                except LogFileError as exc:
                    self._stop(str(exc))
                    return
                except Exception as exc:  # what python-can's readers raise on bad content varies by format
                    if self._candump and self.frames > 0 and self._lines is not None:
                        # The failed reader's file (the line source) is past the bad line: a new one goes on.
                        self._malformed(exc)
                        self._reader = can.CanutilsLogReader(cast(Any, self._lines))
                        continue
                    self._stop(short_reason(exc))
                    return

    def _check_complete(self) -> None:
        """A BLF cut at an object boundary reads without error: its header says how long it was."""
        expected = getattr(self._reader, "file_size", None)
        if self._binary is not None and isinstance(expected, int) and self._binary.position < expected:
            self._stop(f"expected {expected} bytes (the BLF header's file size), but the file ends here")

    def _position(self) -> str:
        if self._lines is not None:
            return f"line {self._lines.number}"
        if self._binary is not None:
            return f"byte {self._binary.position}"
        return ""

    def _malformed(self, exc: Exception) -> None:
        self.malformed += 1
        if self._first_malformed is None:
            self._first_malformed = f"{self._position()}: {short_reason(exc)}"

    def _stop(self, reason: str) -> None:
        position = self._position()
        if self.frames == 0 and position in ("", "line 0", "byte 0"):
            # Nothing could be read at all: the file is not a log of this kind.
            raise ConfigError([f"{self.path}: expected a {self.kind} log, but got {reason}"])
        if self._candump and self.frames == 0:
            reason = f"not a {self.kind} log: {reason}"
        where = f" ({position})" if position else ""
        self._stopped = f"stopped after {self.frames} frames{where}: {reason}"

    def summary(self) -> str | None:
        return read_summary(self.malformed, self._first_malformed, self._stopped)

    def close(self) -> None:
        reader = getattr(self, "_reader", None)
        for owner, method in ((reader, "stop"), (self._lines, "close"), (self._binary, "close")):
            if (close := getattr(owner, method, None)) is not None:
                with suppress(Exception):  # closing a damaged gzip stream may raise again; nothing is left to read
                    close()


def log_format(path: Path) -> tuple[str, bool]:
    """(the format's suffix, gzip-compressed) of a log python-can reads; ConfigError if none or missing."""
    suffixes = [s.lower() for s in path.suffixes]
    compressed = bool(suffixes) and suffixes[-1] == ".gz"
    suffix = suffixes[-2] if compressed and len(suffixes) > 1 else (suffixes[-1] if suffixes else "")
    regular_file(path)
    if can.io.MESSAGE_READERS.get(suffix) is None or (compressed and suffix not in _FORMATS):
        known = ", ".join(_FORMATS)
        raise ConfigError([f"{path}: expected a CAN log ({known}, or one of them .gz), but got {path.name!r}"])
    return suffix, compressed


def regular_file(path: Path) -> None:
    """ConfigError unless ``path`` is, after following links, a regular file: a device, FIFO or folder never is read.

    /dev/zero would be read for ever, a FIFO blocks until someone writes, and stat-ing
    first opens nothing (opening some devices does something).
    """
    from etcs_common.config import shorten_path

    try:
        info = path.stat()
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file"]) from None
    except ValueError:  # a NUL byte in the name
        raise ConfigError([f"{shorten_path(path)}: expected a file name without NUL bytes"]) from None
    except OSError as exc:
        raise ConfigError([f"{shorten_path(path)}: cannot read ({exc.strerror})"]) from None
    if stat.S_ISDIR(info.st_mode):
        raise ConfigError([f"{path}: expected a CAN log file, but got a folder"])
    if not stat.S_ISREG(info.st_mode):
        raise _not_a_regular_file(path, info.st_mode)


def _not_a_regular_file(path: Path, mode: int) -> ConfigError:
    from etcs_common.config import describe_file_kind, shorten_path

    return ConfigError([f"{shorten_path(path)}: expected a CAN log as a regular file, but got "
                        f"{describe_file_kind(mode)}"])  # fmt: skip


def open_regular(path: Path) -> io.BufferedReader:
    """``path`` opened for reading in binary, if it is still a regular file (never blocks on a FIFO put there since)."""
    from etcs_common.config import shorten_path

    def nonblocking(name: str, flags: int) -> int:
        return os.open(name, flags | getattr(os, "O_NONBLOCK", 0))

    try:
        stream = open(path, "rb", opener=nonblocking)  # noqa: SIM115 - the caller closes it
    except OSError as exc:
        raise ConfigError([f"{shorten_path(path)}: cannot read ({exc.strerror})"]) from None
    try:
        mode = os.fstat(stream.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise _not_a_regular_file(path, mode)
        os.set_blocking(stream.fileno(), True)
    except BaseException:
        stream.close()
        raise
    return stream


def open_gzip(path: Path, kind: str) -> gzip.GzipFile:
    raw = open_regular(path)
    stream = gzip.GzipFile(fileobj=raw, mode="rb")
    stream.myfileobj = cast(Any, raw)  # closed with the gzip stream, as when GzipFile opens the file by name
    try:
        stream.peek(1)  # reads the gzip header: a file that is not gzip fails here, not mid-way
    except Exception as exc:
        stream.close()
        raise ConfigError([f"{path}: expected a gzip-compressed {kind} log, but got {short_reason(exc)}"]) from None
    return stream


def read_summary(malformed: int, first_malformed: str | None, stopped: str | None) -> str | None:
    """One line: where the read stopped, and how many malformed lines were skipped; None if neither."""
    lines = "line" if malformed == 1 else "lines"
    skipped = f"skipped {malformed} malformed {lines} (first: {first_malformed})" if malformed else ""
    if stopped is not None:
        text = f"{stopped}; {skipped}" if skipped else stopped
    elif skipped:
        text = skipped
    else:
        return None
    return text if len(text) <= _SUMMARY_CHARS else text[: _SUMMARY_CHARS - 1] + "…"


#: A quoted stretch of an exception's message: readers and parsers quote the text they choked
#: on ("could not convert string to float: 'api_key=...'"), which is the file's content.
_QUOTED = re.compile(r"'[^']*'?|\"[^\"]*\"?")


def short_reason(exc: BaseException) -> str:
    """One short line for an exception, quoting nothing of what its message quotes (a reader may quote a line)."""
    text = _QUOTED.sub("'…'", " ".join(str(exc)[: 4 * _REASON_CHARS].split()))
    name = type(exc).__name__
    if name == "error":  # struct.error, zlib.error
        name = f"{type(exc).__module__}.error"
    reason = f"{name}: {text}" if text else name
    return reason if len(reason) <= _REASON_CHARS else reason[: _REASON_CHARS - 1] + "…"


@contextmanager
def _quiet_readers() -> Iterator[None]:
    """python-can's readers log skipped lines with their content: keep a damaged log off stderr."""
    logger = logging.getLogger("can.io")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)
