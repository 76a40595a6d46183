"""OS processes meeting on ``vcan0`` inside the VM: our nodes, can-utils, handshakes.

Why this module: every in-VM test starts several processes that must meet on the
bus in a known order (a receiver bound before anyone sends to it, the controller
answering before the emulator's first status) and must stop with their files
flushed. Fixed sleeps would make that order a guess on an emulated CPU whose speed
varies with the host's load, so every wait here polls a condition the kernel or the
process itself reports (a READY line, a receiver in ``/proc/net/can/rcvlist_all``,
a sentinel frame in a log), always with a deadline.

How the product nodes are started (:func:`start_node`): a fresh Python process needs
10-15 s under QEMU's software emulation just to import python-can, cantools and
numpy (measured: see ``tests/vm/README.md``), and the emulator's ``plot.png`` another 30 s of
matplotlib. So by default a node is ``os.fork()``-ed from the test process, which has
all of that imported already, and runs the very ``main(argv)`` that the
``etcs-emulator`` / ``etcs-controller`` console scripts call: a separate OS process
with its own sockets, signals and exit code, started in milliseconds. With
``ETCS_VM_EXEC=1`` the installed console scripts are executed instead (slow, for a
full check of the entry points).
"""

from __future__ import annotations

import gc
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import pytest

#: Set by ``tests/vm/vmrun.py`` in the guest; these tests need its real vcan0.
IN_VM = os.environ.get("ETCS_IN_VM") == "1"

#: ``pytestmark`` of every in-VM test module: marked ``vm``, and skipped outside the
#: VM (where ``tests/vm/test_vm_suite.py`` runs them in one boot instead).
IN_VM_ONLY = [
    pytest.mark.vm,
    pytest.mark.skipif(not IN_VM, reason="needs the VM's vcan0: run by tests/vm/test_vm_suite.py"),
]

CHANNEL = "vcan0"
BUS_ARGS: tuple[str, ...] = ("-i", "socketcan", "-c", CHANNEL)

#: A frame no node of the contract uses: written last, so that once it is in a
#: recorder's file everything sent before it is there too.
SENTINEL_FRAME = "7FF#5E171E15"
SENTINEL_LINE_RE = re.compile(r"^\(\d+\.\d+\) \S+ 7FF#5E171E15\b")

#: candump's receive buffer: a cangen flood overflows the default one.
CANDUMP_RCVBUF = 8 * 1024 * 1024

#: Generous deadlines: the emulated CPU is 15-30x slower than the host and slower
#: still when the host is busy. They bound the waits; they never pace anything.
START_TIMEOUT_S = 120.0
STOP_TIMEOUT_S = 60.0

Tool = Literal["emulator", "controller"]

_RCVLIST = Path("/proc/net/can/rcvlist_all")
#: One receiver row: device, can_id, mask, function, userdata, matches, ident.
_RECEIVER_ROW = re.compile(r"^\s+(\S+)\s+[0-9A-Fa-f]{3,8}\s+[0-9A-Fa-f]{8}\s")


class ProcessFailedError(RuntimeError):
    """A helper process died, or did not reach the state a test waits for."""


def wait_until(
    condition: Callable[[], bool],
    *,
    what: str,
    timeout_s: float,
    alive: Callable[[], bool] | None = None,
    details: Callable[[], str] | None = None,
    poll_s: float = 0.02,
) -> float:
    """Poll ``condition`` until true; return the seconds it took.

    Raises :class:`ProcessFailedError` (with ``details()``) when the deadline passes or
    ``alive()`` turns false first, so a dead peer fails at once instead of at the
    deadline.
    """
    start = time.monotonic()
    deadline = start + timeout_s
    while not condition():
        if alive is not None and not alive():
            if condition():  # it may have got there just before exiting
                break
            raise ProcessFailedError(f"{what}: the process exited first" + _details(details))
        if time.monotonic() > deadline:
            raise ProcessFailedError(f"{what}: not within {timeout_s:g} s" + _details(details))
        time.sleep(poll_s)
    return time.monotonic() - start


def _details(details: Callable[[], str] | None) -> str:
    if details is None:
        return ""
    return "\n" + details()


def bound_receivers(channel: str = CHANNEL) -> int:
    """How many CAN receivers are registered on ``channel`` right now.

    A raw socket's receiver is listed once it is bound; a process that has bound
    its socket cannot miss a frame sent afterwards. Counting (not just finding a
    line) tells a new receiver from the ones already there.
    """
    if not _RCVLIST.exists():  # appears when the first CAN socket loads the can module
        return 0
    count = 0
    for line in _RCVLIST.read_text().splitlines():
        match = _RECEIVER_ROW.match(line)
        if match is not None and match.group(1) == channel:
            count += 1
    return count


def tail(path: Path, lines: int = 40) -> str:
    """The end of a process's output file, for failure messages."""
    if not path.is_file():
        return f"({path} does not exist)"
    text = path.read_text(errors="replace").splitlines()
    return f"--- {path.name} (last {min(lines, len(text))} of {len(text)} lines) ---\n" + "\n".join(text[-lines:])


class Proc:
    """A started process whose stdout and stderr go to one file."""

    def __init__(self, name: str, log: Path) -> None:
        self.name = name
        self.log = log
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        raise NotImplementedError

    def poll(self) -> int | None:
        raise NotImplementedError

    def alive(self) -> bool:
        return self.poll() is None

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.is_file() else ""

    def details(self) -> str:
        return tail(self.log)

    def signal(self, signum: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, signum)

    def wait(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Exit code (negative: killed by that signal); kills it after the deadline."""
        try:
            wait_until(lambda: self.poll() is not None, what=f"{self.name} exit", timeout_s=timeout_s, poll_s=0.02)
        except ProcessFailedError:
            self.kill()
            raise ProcessFailedError(
                f"{self.name} did not exit within {timeout_s:g} s (killed)\n{self.details()}"
            ) from None
        assert self.returncode is not None
        return self.returncode

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM (our nodes flush their files on it), then wait."""
        self.signal(signal.SIGTERM)
        return self.wait(timeout_s)

    def kill(self) -> None:
        if self.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
            deadline = time.monotonic() + 10.0
            while self.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)

    def wait_for_line(self, pattern: str, timeout_s: float = START_TIMEOUT_S) -> float:
        """Wait until a line of the output matches ``pattern`` (a handshake)."""
        regex = re.compile(pattern, re.MULTILINE)
        return wait_until(
            lambda: regex.search(self.output()) is not None,
            what=f"{self.name}: a line matching {pattern!r}",
            timeout_s=timeout_s,
            alive=self.alive,
            details=self.details,
        )


class ExecProc(Proc):
    """A program run with :class:`subprocess.Popen` (can-utils, gcc, console scripts)."""

    def __init__(self, name: str, argv: Sequence[str], log: Path, *, stdin: Path | None = None) -> None:
        super().__init__(name, log)
        self.argv = list(argv)
        with log.open("wb") as out:
            stdin_file = stdin.open("rb") if stdin is not None else subprocess.DEVNULL
            try:
                self._popen = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, stdin=stdin_file)
            finally:
                if stdin is not None and not isinstance(stdin_file, int):
                    stdin_file.close()

    @property
    def pid(self) -> int:
        return self._popen.pid

    def poll(self) -> int | None:
        self.returncode = self._popen.poll()
        return self.returncode


class ForkedNode(Proc):
    """``main(argv)`` of a CLI in a forked child (see the module docstring).

    The child gets its own stdout/stderr file and stdin (``/dev/null`` or a file),
    closes every other inherited file descriptor (no shared sockets with the test
    process), runs ``prepare`` (by default :func:`_skip_plot`), and leaves with
    ``os._exit`` so none of pytest's exit handlers run twice.
    """

    def __init__(
        self, name: str, main: Callable[[list[str]], int], argv: Sequence[str], log: Path, *,
        stdin: Path | None = None, prepare: Callable[[], None] | None = None,
    ) -> None:  # fmt: skip
        super().__init__(name, log)
        self.argv = list(argv)
        sys.stdout.flush()
        sys.stderr.flush()
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        stdin_fd = os.open(stdin if stdin is not None else os.devnull, os.O_RDONLY)
        # Frozen objects are never traversed by the child's garbage collector, which
        # would otherwise write to (and so copy) nearly every page it shares with us:
        # measured as a slow first period in a freshly forked emulator.
        gc.collect()
        gc.freeze()
        pid = os.fork()
        if pid == 0:  # the child: never returns
            code = 70
            try:
                os.dup2(stdin_fd, 0)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                os.closerange(3, _max_fd())
                sys.stdin = open(0, closefd=False)  # noqa: SIM115
                sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
                sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                (prepare or _skip_plot)()
                code = int(main(self.argv) or 0)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
            except BaseException as exc:  # report anything, then leave: this is a child
                print(f"{name}: {type(exc).__name__}: {exc}", file=sys.stderr)
                code = 70
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        gc.unfreeze()
        os.close(fd)
        os.close(stdin_fd)
        self._pid = pid

    @property
    def pid(self) -> int:
        return self._pid

    def poll(self) -> int | None:
        if self.returncode is None:
            done, status = os.waitpid(self._pid, os.WNOHANG)
            if done == self._pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode


def _max_fd() -> int:
    try:
        return int(os.sysconf("SC_OPEN_MAX"))
    except (ValueError, OSError):
        return 1024


def _skip_plot() -> None:
    """Let a forked emulator write trace.csv and report.json but not plot.png.

    Why: the figure is the only user of matplotlib, whose import takes ~30 s in the VM,
    more than the whole closed-loop run; nothing here looks at the picture. (Patched here
    rather than passing ``--no-plot``, so that no test can forget it.)
    """
    import hil.results.figure

    if not hasattr(hil.results.figure, "plot_runs"):
        raise RuntimeError("hil.results.figure.plot_runs is gone: update tests/vm/guest/canproc.py:_skip_plot")

    def no_plot(*_args: object, **_kwargs: object) -> None:
        return None

    hil.results.figure.plot_runs = no_plot  # type: ignore[assignment]


def _node_main(tool: Tool) -> Callable[[list[str]], int]:
    if tool == "emulator":
        from hil.commands.emulator import main as emulator_main

        return emulator_main
    from controller.cli import main as controller_main

    return controller_main


def use_exec() -> bool:
    """``ETCS_VM_EXEC=1``: run the installed console scripts instead of forking."""
    return os.environ.get("ETCS_VM_EXEC") == "1"


def start_node(tool: Tool, argv: Sequence[str], log: Path, *, ready: bool = True, name: str | None = None) -> Proc:
    """Start ``etcs-<tool> ARGV`` (``--ready`` added) and wait for its READY line.

    READY is printed once the node's bus is open, i.e. its socket is bound: frames
    sent after it cannot be missed.
    """
    name = name or f"etcs-{tool}"
    full = [*argv, "--ready"]
    proc: Proc
    if use_exec():
        script = shutil.which(f"etcs-{tool}")
        if script is None:
            raise ProcessFailedError(f"etcs-{tool} is not on PATH: install the project (pip install -e .)")
        proc = ExecProc(name, [script, *full], log)
    else:
        proc = ForkedNode(name, _node_main(tool), full, log)
    if ready:
        proc.wait_for_line(r"^READY$")
    return proc


class Candump:
    """``candump -L`` recording ``vcan0`` into a file, stopped without losing a frame.

    Started first in a test and waited for until its receiver is bound, so it sees
    every frame of the run. Stopping sends :data:`SENTINEL_FRAME` and waits until it
    is in the file (candump's stdout is line-buffered through ``stdbuf``) before
    SIGTERM: everything sent before the sentinel is then in the file too.
    """

    def __init__(self, path: Path, *, rcvbuf: int = CANDUMP_RCVBUF) -> None:
        self.path = path
        before = bound_receivers()
        argv = ["stdbuf", "-oL", "candump", "-L", "-r", str(rcvbuf), CHANNEL]
        self.proc = ExecProc("candump", argv, path)
        wait_until(
            lambda: bound_receivers() > before,
            what="candump bound to vcan0",
            timeout_s=START_TIMEOUT_S,
            alive=self.proc.alive,
            details=self.proc.details,
        )

    def stop(self) -> Path:
        """Flush through the sentinel, stop candump, return the file (sentinel removed)."""
        cansend(SENTINEL_FRAME)
        wait_until(
            lambda: any(SENTINEL_LINE_RE.match(line) for line in self.path.read_text().splitlines()[-5:]),
            what="candump wrote the sentinel frame",
            timeout_s=STOP_TIMEOUT_S,
            alive=self.proc.alive,
            details=self.proc.details,
        )
        self.proc.stop()
        lines = [line for line in self.path.read_text().splitlines() if not SENTINEL_LINE_RE.match(line)]
        self.path.write_text("\n".join(lines) + "\n")
        return self.path


def run_tool(argv: Sequence[str], *, timeout_s: float = STOP_TIMEOUT_S, stdin: str | None = None) -> str:
    """Run a short-lived program to its end; its output, or ProcessFailedError."""
    try:
        done = subprocess.run(list(argv), input=stdin, capture_output=True, text=True, timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired as exc:
        raise ProcessFailedError(f"{argv[0]} did not finish within {timeout_s:g} s") from exc
    if done.returncode != 0:
        raise ProcessFailedError(f"{' '.join(argv)} exited {done.returncode}:\n{done.stdout}{done.stderr}")
    return done.stdout


def _cantools_main(argv: list[str]) -> int:
    import cantools

    sys.argv = ["cantools", *argv]
    cantools._main()  # the `cantools` console script's entry point
    return 0


def _without_matplotlib() -> None:
    """The cantools CLI imports matplotlib (for ``cantools plot``) before any subcommand
    runs: ~30 s in the VM. Made unimportable, cantools only loses ``plot``."""
    sys.modules["matplotlib"] = None  # type: ignore[assignment]


def cantools_cli(argv: Sequence[str], log: Path, *, stdin: Path | None = None, timeout_s: float = 300.0) -> str:
    """Run the ``cantools`` command line (its own entry point, in a forked process); its output."""
    proc = ForkedNode("cantools", _cantools_main, argv, log, stdin=stdin, prepare=_without_matplotlib)
    rc = proc.wait(timeout_s)
    if rc != 0:
        raise ProcessFailedError(f"cantools {' '.join(argv)} exited {rc}\n{proc.details()}")
    return proc.output()


def cansend(frame: str) -> None:
    """``cansend vcan0 FRAME`` (e.g. ``0F0#A1050000``)."""
    run_tool(["cansend", CHANNEL, frame])


def start_long_realtime_emulator(scenario: Path, out: Path) -> Proc:
    """A real-time ``etcs-emulator`` that outlives its test (120 s); the test stops it with SIGTERM.

    Its outputs go to ``out/emulator``, its console to ``out/emulator.out``.
    """
    argv = [
        str(scenario),
        *BUS_ARGS,
        "--clock",
        "realtime",
        "--duration",
        "120",
        "--out",
        str(out / "emulator"),
        "--quiet",
    ]
    return start_node("emulator", argv, out / "emulator.out")
