"""The READY handshake with the controller child: a child that dies is reported at once."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from etcs_common.errors import BusSetupError
from hil.rig.closed_loop import _wait_ready


def _child(code: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_a_child_that_exits_before_ready_is_reported_without_waiting_for_the_timeout() -> None:
    child = _child("import sys; sys.stderr.write('etcs-controller: error: no bus\\n'); sys.exit(2)")
    started = time.monotonic()
    with pytest.raises(BusSetupError, match=r"exited with 2 before it was ready: etcs-controller: error: no bus"):
        _wait_ready(child, timeout_s=60.0)
    # Not a speed assertion: the alternative is waiting out the whole 60 s timeout.
    assert time.monotonic() - started < 30.0


def test_ready_returns() -> None:
    child = _child("print('READY', flush=True); import time; time.sleep(0.2)")
    _wait_ready(child, timeout_s=60.0)
    child.wait()


def test_a_silent_child_times_out() -> None:
    child = _child("import time; time.sleep(30)")
    with pytest.raises(BusSetupError, match=r"did not get ready within 0.5 s"):
        _wait_ready(child, timeout_s=0.5)
    child.wait()
