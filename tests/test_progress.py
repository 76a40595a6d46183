"""A long run draws a progress line on a terminal (tqdm on stderr), and nothing when stderr is not one."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

from tests.conftest import ROOT, SCENARIOS


def _on_a_terminal(argv: list[str]) -> tuple[int, bytes]:
    """Run with stderr on a pseudo-terminal of 100 columns; its exit code and what the terminal got."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 100, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    return proc.wait(timeout=300), b"".join(chunks)


def test_a_long_run_shows_its_progress_on_a_terminal(tmp_path: Path) -> None:
    # On the real-time clock: 5 s of wall time however fast the machine (the bar shows after 1 s).
    code, shown = _on_a_terminal(["hil", "run", str(SCENARIOS / "case2.yaml"), "--clock", "realtime", "--out",
                                  str(tmp_path / "o"), "--no-plot"])  # fmt: skip
    assert code in (0, 1)  # the verdict of a real-time run on a loaded machine is not this test's business
    assert b"period/s" in shown and b"/5000" in shown, shown[-500:]


def test_nothing_is_drawn_when_stderr_is_not_a_terminal_or_the_run_is_quiet(tmp_path: Path) -> None:
    piped = subprocess.run([sys.executable, "-m", "hil", "run", str(SCENARIOS / "case2.yaml"), "--out",
                            str(tmp_path / "p"), "--no-plot"], cwd=ROOT, capture_output=True, timeout=300,
                           check=False)  # fmt: skip
    assert piped.returncode == 0 and piped.stderr == b""
    code, shown = _on_a_terminal(["hil", "run", str(SCENARIOS / "case2.yaml"), "--out", str(tmp_path / "q"),
                                  "--no-plot", "--quiet"])  # fmt: skip
    assert code == 0 and b"period/s" not in shown
