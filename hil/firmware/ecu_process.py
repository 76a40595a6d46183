"""The firmware under test ("the ECU") as a child process of one test: started, waited on until ready, stopped.

``etcs-hil test SUITE --ecu "CMD"`` runs the user's firmware for each test. This module is the
process side only (no CLI):

* :func:`ecu_argv` turns ``--ecu``'s text into an argv: split as a shell would, the
  placeholders ``{interface}``, ``{channel}``, ``{scenario}``, ``{out}`` filled in *after* the
  split (a value with spaces stays one word), the program looked up before the run, so a typo
  is one line of error and not a test failure;
* :class:`EcuProcess` runs it in a process group of its own (a Ctrl-C at the terminal reaches
  the rig, which stops the firmware in order, and :meth:`EcuProcess.stop` reaches everything the
  firmware started, a shell wrapper's children too), copies its stdout and stderr to files,
  and watches stdout for a ``READY`` line.

The environment is the caller's: ``etcs-hil test`` passes its own plus ``ETCS_INTERFACE``,
``ETCS_CHANNEL``, ``ETCS_SCENARIO`` and ``ETCS_OUT`` (:func:`ecu_environment`), the same values
as the placeholders, for firmware that would rather read them there.

Linux is the target: the end of the whole process group is checked in ``/proc`` (elsewhere
only the leader's end is seen). A process that leaves the group (``setsid``) escapes
:meth:`EcuProcess.stop`, as it would escape a terminal's Ctrl-C.
"""

from __future__ import annotations

import contextlib
import os
import re
import selectors
import shlex
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

from etcs_common.errors import ConfigError, EtcsError, OutputError
from etcs_common.files import open_fresh
from etcs_common.text import shorten, shorten_path

#: The names ``--ecu`` may use as ``{name}``; ``{{`` and ``}}`` are literal braces.
#: ``{port}``: udp_multicast's UDP port (python-can's ``port`` bus argument; "" on other interfaces). Linux
#: hands a socket the datagrams of every group joined on its port, so concurrent tests need a port each.
PLACEHOLDERS = ("interface", "channel", "scenario", "out", "port")
#: Each of the ECU's output files stops growing here (the rest is drained and dropped): a
#: firmware printing in a loop must not fill the disk. Read when the process starts.
OUTPUT_CAP_BYTES = 64 * 2**20
#: How much of stderr is kept in memory, for the error line of an ECU that failed.
STDERR_TAIL_BYTES = 8 * 1024
#: One read from a pipe (a Linux pipe holds 64 kB).
READ_CHUNK = 64 * 1024
#: A stdout line longer than this is not ``READY``: the scanner holds no more of a line than this.
LINE_LIMIT = 1024
#: How often ``first_frame_seen`` and the process's end are looked at while waiting.
POLL_S = 0.01
#: How long the end of a SIGKILLed group, and the last output of the readers, is waited for.
#: Only a process stuck in the kernel (a dead NFS mount) takes this long.
KILL_WAIT_S = 10.0
READER_WAIT_S = 2.0

_PLACEHOLDER = re.compile(r"\{\{|\}\}|\{([A-Za-z_][A-Za-z0-9_]*)\}")
_ANSI = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b[@-_]")


class EcuError(EtcsError):
    """The firmware under test failed to start up (it exited, or never became ready); the message is one line."""


def _known() -> str:
    return ", ".join("{" + name + "}" for name in PLACEHOLDERS)


def ecu_argv(command: str, values: Mapping[str, str]) -> list[str]:
    """``--ecu``'s command as an argv, placeholders filled in from ``values``, the program resolved to a path.

    The split comes first (``shlex.split``, as a shell would), the substitution inside each word
    second: a channel or an output folder with a space in it stays one argument, and a value is
    never re-read as a quote or a placeholder. Only ``{identifier}`` is a placeholder: other
    braces (``awk '{print $1}'``) are left as they are. The program is resolved here, against
    this process's ``PATH`` and working folder, and given to the child as an absolute path: the
    child runs in another folder and perhaps with another ``PATH``, where ``./fw`` would not be
    the ``./fw`` the user meant.
    """
    try:
        words = shlex.split(command)
    except ValueError as exc:  # "No closing quotation", "No escaped character"
        raise ConfigError([f"--ecu {shorten(command)!r}: cannot split it as a shell would ({exc})"]) from None
    if not words:
        raise ConfigError(["--ecu: expected the command that runs the firmware, but got an empty one"])
    argv = [_substitute(word, values) for word in words]
    return [_resolve_program(argv[0]), *argv[1:]]


def _substitute(word: str, values: Mapping[str, str]) -> str:
    def fill(match: re.Match[str]) -> str:
        text = match.group(0)
        if text in ("{{", "}}"):
            return text[0]
        name = match.group(1)
        if name not in PLACEHOLDERS:
            raise ConfigError([f"--ecu: unknown placeholder {{{shorten(name)}}} (known: {_known()}; "
                               "write {{ and }} for literal braces)"])  # fmt: skip
        if name not in values:
            raise ConfigError([f"--ecu: the placeholder {{{name}}} has no value in this command"])
        return values[name]

    return _PLACEHOLDER.sub(fill, word)


def _resolve_program(program: str) -> str:
    if not program:
        raise ConfigError(["--ecu: the program's name is empty"])
    found = shutil.which(program)
    if found is not None:
        return str(Path(found).absolute())
    if os.sep not in program:
        raise ConfigError([f"--ecu: no program {shorten(program)!r} (not on PATH)"])
    path = Path(program)
    if not path.exists():
        raise ConfigError([f"--ecu: no program {shorten_path(program)!r} (no such file)"])
    what = "a folder" if path.is_dir() else "not executable" if path.is_file() else "not a regular file"
    raise ConfigError([f"--ecu: cannot run {shorten_path(program)!r}: it is {what}"])


def ecu_environment(values: Mapping[str, str], base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (this process's environment by default) plus ``ETCS_INTERFACE`` … ``ETCS_OUT`` from ``values``."""
    env = dict(os.environ if base is None else base)
    env.update({f"ETCS_{name.upper()}": values[name] for name in PLACEHOLDERS if name in values})
    return env


@dataclass(frozen=True)
class EcuExit:
    """How the ECU's process ended, for the test's report.

    ``code`` is its exit code, or ``signal`` the name of the signal that ended it (one of the
    two is None). ``needed_kill``: something of its group was still running ``grace_s`` after
    SIGTERM, and SIGKILL ended it (the firmware ignores SIGTERM). ``early``: it had ended before
    it was told to stop: a crash, or a firmware that does not run until stopped.
    """

    code: int | None
    signal: str | None
    needed_kill: bool
    early: bool
    pid: int

    def describe(self) -> str:
        """One line: ``exited with code 3 before it was stopped``, ``ignored SIGTERM: ended by SIGKILL``."""
        how = f"exited with code {self.code}" if self.code is not None else f"ended by {self.signal}"
        if self.needed_kill:
            how = f"ignored SIGTERM: {how}" if self.signal == "SIGKILL" else f"{how} (and SIGKILL ended its children)"
        return f"{how} before it was stopped" if self.early else how


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _exit_words(returncode: int) -> str:
    return f"exited with code {returncode}" if returncode >= 0 else f"was ended by {_signal_name(-returncode)}"


class _CappedFile:
    """A log file that takes bytes up to a cap, then one line saying so, then nothing (the reader keeps draining)."""

    def __init__(self, file: IO[bytes], cap: int) -> None:
        self._file = file
        self._cap = cap
        self._written = 0
        self._last = b"\n"
        self._open = True  # False once cut, or once a write failed (a full disk): draining goes on regardless

    def write(self, chunk: bytes) -> None:
        if not self._open:
            return
        room = self._cap - self._written
        part = chunk if len(chunk) <= room else chunk[:room]
        try:
            if part:
                self._file.write(part)
                self._written += len(part)
                self._last = part[-1:]
            if len(part) < len(chunk):
                self._open = False
                self._file.write(b"" if self._last == b"\n" else b"\n")
                self._file.write(f"[etcs-hil: output cut at {self._cap / 2**20:g} MB]\n".encode())
            self._file.flush()  # a reader following the log sees it as it grows, a killed rig leaves it whole
        except (OSError, ValueError):
            self._open = False

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._file.close()


class _ReadyScanner:
    """Finds a stdout line that is exactly ``READY`` (whitespace aside), however the writes cut it.

    Only the unfinished last line is kept between chunks, and no more than :data:`LINE_LIMIT`
    of it; whole chunks are skipped at C speed unless they hold ``READY`` at all, so a flood
    of output costs little before the line, and nothing after it.
    """

    def __init__(self) -> None:
        self.found = False
        self._partial = b""

    def feed(self, chunk: bytes) -> bool:
        if self.found:
            return True
        data = self._partial + chunk
        end = data.rfind(b"\n") + 1
        self._check(data[:end])
        partial = data[end:]
        # A too-long line keeps one non-blank byte: whatever ends it, it is not READY.
        self._partial = b"#" if len(partial) > LINE_LIMIT else partial
        return self.found

    def finish(self) -> bool:
        """The last line, which had no newline (the process closed its stdout)."""
        if not self.found:
            self._check(self._partial)
        self._partial = b""
        return self.found

    def _check(self, lines: bytes) -> None:
        if b"READY" in lines:
            self.found = any(line.strip() == b"READY" for line in lines.split(b"\n"))


def _group_alive(pgid: int, leader: int) -> bool:
    """Whether a process of group ``pgid`` is still running (zombies are not): read from ``/proc``.

    Without ``/proc``, only the leader can be asked (without reaping it).
    """
    try:
        entries = os.scandir("/proc")
    except OSError:
        return _leader_status(leader) is None
    with entries:
        for entry in entries:
            if not entry.name.isdigit():
                continue
            try:
                stat = Path(entry.path, "stat").read_bytes()
            except OSError:  # it ended while we looked
                continue
            fields = stat[stat.rfind(b")") + 2 :].split()
            if len(fields) > 2 and fields[2] == str(pgid).encode() and fields[0] not in (b"Z", b"X"):
                return True
    return False


def _leader_status(pid: int) -> int | None:
    """The leader's return code (negative: a signal) if it ended, left unreaped.

    Unreaped, the leader is a zombie that keeps its pid, and so the process group's id, from
    being given to an unrelated process: the group can still be killed safely by that id.
    """
    try:
        info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:  # reaped already (by stop)
        return None
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


class EcuProcess:
    """The firmware under test, run in its own process group, its output copied to files and watched for READY.

    ``with EcuProcess(...) as ecu:`` starts it and stops it when the block ends, however it
    ends (an assertion, a KeyboardInterrupt). ``env`` is the child's whole environment (see
    :func:`ecu_environment`); ``cwd`` its working folder. ``stdout_path`` and ``stderr_path``
    are created fresh (a link planted at the name is replaced, never followed), copied to byte
    for byte, and capped at :data:`OUTPUT_CAP_BYTES`.
    """

    def __init__(self, argv: list[str], *, env: Mapping[str, str], cwd: Path, stdout_path: Path,
                 stderr_path: Path) -> None:  # fmt: skip
        if not argv:
            raise ValueError("EcuProcess needs a program to run (see ecu_argv)")
        self.argv = list(argv)
        self.env = dict(env)
        self.cwd = Path(cwd)
        self.stdout_path = Path(stdout_path)
        self.stderr_path = Path(stderr_path)
        self._proc: subprocess.Popen[bytes] | None = None
        self._readers: list[threading.Thread] = []
        self._abandon = threading.Event()  # the readers give up a pipe that an escaped process holds open
        self._ready = threading.Event()
        self._ready_via: str | None = None
        self._tail = bytearray()
        self._tail_lock = threading.Lock()
        self._exit: EcuExit | None = None

    # -- starting ------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the firmware: a new session (its own process group), no stdin, stdout and stderr to reader threads."""
        if self._proc is not None:
            raise RuntimeError("this EcuProcess was started already")
        cap = OUTPUT_CAP_BYTES
        out = self._open_log(self.stdout_path)
        try:
            err = self._open_log(self.stderr_path)
        except BaseException:
            out.close()
            raise
        sinks = (_CappedFile(out, cap), _CappedFile(err, cap))
        try:
            self._proc = subprocess.Popen(
                self.argv, env=self.env, cwd=self.cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, start_new_session=True, close_fds=True, bufsize=0,
            )  # fmt: skip
        except OSError as exc:
            for sink in sinks:
                sink.close()
            where = exc.filename if exc.filename not in (None, self.argv[0]) else None
            reason = exc.strerror or str(exc)
            raise ConfigError([f"--ecu: cannot start {shorten_path(self.argv[0])!r}: {reason}"
                               + (f" ({shorten_path(str(where))})" if where else "")]) from None  # fmt: skip
        try:
            assert self._proc.stdout is not None and self._proc.stderr is not None
            scanner = _ReadyScanner()
            self._readers = [
                threading.Thread(target=self._pump, args=(self._proc.stdout, sinks[0], self._on_stdout, scanner),
                                 name=f"ecu-stdout-{self._proc.pid}", daemon=True),
                threading.Thread(target=self._pump, args=(self._proc.stderr, sinks[1], self._on_stderr, None),
                                 name=f"ecu-stderr-{self._proc.pid}", daemon=True),
            ]  # fmt: skip
            for reader in self._readers:
                reader.start()
        except BaseException:
            self._abandon.set()
            self._kill_now()
            raise

    @staticmethod
    def _open_log(path: Path) -> IO[bytes]:
        try:
            return open_fresh(path)
        except OSError as exc:
            raise OutputError(f"cannot create the ECU's log {shorten_path(path)}: {exc.strerror or exc}") from None

    def _pump(self, pipe: IO[bytes], sink: _CappedFile, on_chunk: Callable[[bytes, _ReadyScanner | None], None],
              scanner: _ReadyScanner | None) -> None:  # fmt: skip
        """Copy one pipe to its file until the pipe closes: never stops reading, so the firmware never blocks."""
        fd = pipe.fileno()
        try:
            with selectors.DefaultSelector() as selector:
                selector.register(fd, selectors.EVENT_READ)
                while not self._abandon.is_set():
                    if not selector.select(0.1):
                        continue
                    try:
                        chunk = os.read(fd, READ_CHUNK)
                    except OSError:
                        break
                    if not chunk:
                        break
                    sink.write(chunk)
                    on_chunk(chunk, scanner)
            if scanner is not None and scanner.finish():
                self._ready.set()
        finally:
            sink.close()
            with contextlib.suppress(OSError):
                pipe.close()

    def _on_stdout(self, chunk: bytes, scanner: _ReadyScanner | None) -> None:
        if scanner is not None and not self._ready.is_set() and scanner.feed(chunk):
            self._ready.set()

    def _on_stderr(self, chunk: bytes, _scanner: _ReadyScanner | None) -> None:
        with self._tail_lock:
            self._tail += chunk[-STDERR_TAIL_BYTES:]
            del self._tail[:-STDERR_TAIL_BYTES]

    # -- waiting -------------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float, *, first_frame_seen: Callable[[], bool] = lambda: False) -> None:
        """Return once the firmware printed a ``READY`` line or ``first_frame_seen()`` is true, whichever comes first.

        Firmware that cannot print (or will not) is ready when its first frame is on the bus.
        Raises :class:`EcuError` if the process ends first, or ``timeout_s`` passes.
        """
        proc = self._started()
        deadline = time.monotonic() + timeout_s
        while True:
            if self._ready.wait(POLL_S):
                self._ready_via = "READY"
                return
            if first_frame_seen():
                self._ready_via = "first frame"
                return
            returncode = self.poll()
            if returncode is not None:
                self._join_readers(READER_WAIT_S)  # its last words: a READY just before the end, the stderr tail
                if self._ready.is_set():
                    self._ready_via = "READY"
                    return
                raise EcuError(f"the ECU {_exit_words(returncode)} before it was ready: {self._tail_for_error()}")
            if time.monotonic() >= deadline:
                raise EcuError(f"the ECU was not ready within {timeout_s:g} s: it printed no READY line and sent no "
                               f"frame (pid {proc.pid})")  # fmt: skip

    @property
    def ready_via(self) -> str | None:
        """How :meth:`wait_ready` saw it ready: ``"READY"`` or ``"first frame"`` (None before)."""
        return self._ready_via

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def poll(self) -> int | None:
        """Its return code if it ended (negative: the signal that ended it), else None; the process is not reaped."""
        proc = self._started()
        if proc.returncode is not None:
            return proc.returncode
        return _leader_status(proc.pid)

    def stderr_tail(self, lines: int = 5, chars: int = 300) -> str:
        """The last ``lines`` non-blank lines of its stderr as one line (`` | `` between), cleaned for a message."""
        with self._tail_lock:
            text = bytes(self._tail).decode("utf-8", errors="replace")
        text = _ANSI.sub("", text).replace("\t", " ")
        kept = ["".join(c for c in line if c.isprintable()).strip() for line in text.splitlines()]
        kept = [line for line in kept if line]
        return shorten(" | ".join(kept[-lines:]), chars, keep_tail=True) if lines > 0 else ""

    def _tail_for_error(self) -> str:
        return self.stderr_tail() or f"nothing on stderr ({shorten_path(self.stderr_path)})"

    # -- stopping ------------------------------------------------------------------------------

    def stop(self, grace_s: float = 2.0) -> EcuExit:
        """End the firmware and everything in its process group; reap it; say how it ended. Safe to call twice.

        SIGTERM goes to the whole group (a shell wrapper's children too), then SIGKILL to the
        group if anything of it still runs after ``grace_s``. A leader that ended by itself
        (early) may have left children: they get the same treatment. Interrupted (a second
        Ctrl-C), it SIGKILLs the group before it lets the interruption through.
        """
        proc = self._started()
        if self._exit is not None:
            return self._exit
        pgid = proc.pid  # start_new_session: the leader's pid is the group's; unreaped, it stays the group's
        early = self.poll() is not None
        needed_kill = False
        try:
            if _group_alive(pgid, proc.pid):
                self._signal_group(signal.SIGTERM)
                if not self._wait_group_gone(grace_s):
                    needed_kill = True
                    self._signal_group(signal.SIGKILL)
                    self._wait_group_gone(KILL_WAIT_S)
        except BaseException:
            self._kill_now()
            raise
        self._signal_group(signal.SIGKILL)  # what was forked in between: the zombie leader still holds the group
        try:
            returncode = proc.wait(KILL_WAIT_S)
        except subprocess.TimeoutExpired:
            raise EcuError(f"the ECU (pid {proc.pid}) did not end even after SIGKILL (stuck in the kernel)") from None
        self._join_readers(READER_WAIT_S)
        self._abandon.set()  # a process that left the group holds a pipe: its reader gives up
        self._join_readers(1.0)
        self._exit = EcuExit(
            code=returncode if returncode >= 0 else None,
            signal=_signal_name(-returncode) if returncode < 0 else None,
            needed_kill=needed_kill, early=early, pid=proc.pid,
        )  # fmt: skip
        return self._exit

    def _signal_group(self, sig: signal.Signals) -> None:
        proc = self._started()
        if proc.returncode is not None:  # reaped: the id may belong to someone else now
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    def _wait_group_gone(self, timeout_s: float) -> bool:
        proc = self._started()
        deadline = time.monotonic() + timeout_s
        pause = 0.005
        while _group_alive(proc.pid, proc.pid):
            if time.monotonic() >= deadline:
                return False
            time.sleep(pause)
            pause = min(pause * 2, 0.05)
        return True

    def _kill_now(self) -> None:
        """SIGKILL the group and reap the leader, without a word: the path out of an interruption or a failed start."""
        if self._proc is None:
            return
        self._signal_group(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(KILL_WAIT_S)

    def _join_readers(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for reader in self._readers:
            reader.join(max(0.0, deadline - time.monotonic()))

    def _started(self) -> subprocess.Popen[bytes]:
        if self._proc is None:
            raise RuntimeError("the EcuProcess was not started")
        return self._proc

    # -- the with form -------------------------------------------------------------------------

    def __enter__(self) -> EcuProcess:
        self.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:  # fmt: skip
        if self._proc is None or self._exit is not None:
            return
        try:
            self.stop()
        except EcuError:
            if kind is None:
                raise
