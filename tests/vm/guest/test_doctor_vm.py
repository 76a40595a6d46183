"""``etcs-hil doctor`` on a machine that has SocketCAN: ready on vcan0, exact fixes on a broken vcan.

Why: the host's tests can only show the doctor's "no CAN in this kernel"; the VM is the
one place where every later check (module, interface, up, MTU, queue, a real round trip)
meets the real kernel, including an interface we break on purpose.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from collections.abc import Iterator

import pytest
from canproc import IN_VM_ONLY, run_tool

from hil.commands import doctor

pytestmark = IN_VM_ONLY


def test_doctor_says_ready_on_the_vms_vcan0() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "hil.commands.doctor", "-c", "vcan0"],
        capture_output=True, text=True, timeout=120, check=False,
    )
    out = done.stdout
    assert done.returncode == 0, out + done.stderr
    assert re.search(r"\[  ok\] kernel CAN +socket\(AF_CAN", out), out
    assert re.search(r"\[  ok\] vcan module +(loaded|built into the kernel)", out), out
    assert "vcan0 is up" in out, out
    assert "72: CAN FD capable" in out, out
    assert "1000 frames" in out, out
    assert "arrived on a second socket" in out, out
    assert "FAIL" not in out and "WARN" not in out, out
    assert out.splitlines()[-1] == "ready: run with -i socketcan -c vcan0.", out


@pytest.fixture
def vcan1() -> Iterator[str]:
    """A second vcan, made the way a user who skipped the README would: down, classic MTU, 10-frame queue."""
    run_tool(["ip", "link", "add", "dev", "vcan1", "type", "vcan"])
    try:
        run_tool(["ip", "link", "set", "dev", "vcan1", "mtu", "16", "txqueuelen", "10"])
        yield "vcan1"
    finally:
        run_tool(["ip", "link", "del", "dev", "vcan1"])


def _doctor(channel: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = doctor.run(argparse.Namespace(channel=channel))
    return rc, capsys.readouterr().out


def test_doctor_names_the_fix_for_each_problem_of_a_misconfigured_vcan(
    vcan1: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out = _doctor(vcan1, capsys)
    assert rc == 1, out
    assert "[FAIL] vcan1" in out and "vcan1 is down" in out, out
    assert "fix: sudo ip link set vcan1 up" in out, out
    assert "[WARN] vcan1 txqueuelen" in out and "10 frames" in out, out
    assert "fix: sudo ip link set vcan1 txqueuelen 1000" in out, out
    assert "16: classical CAN only" in out, out
    assert "round trip" not in out, "no round trip on a broken interface"

    run_tool(["ip", "link", "set", "dev", "vcan1", "up"])
    rc, out = _doctor(vcan1, capsys)
    assert rc == 0, out  # a short queue is a warning: the bus works
    assert "vcan1 is up" in out and "[WARN] vcan1 txqueuelen" in out, out
    assert out.splitlines()[-1] == "ready: run with -i socketcan -c vcan1 (1 warning(s) above).", out


def test_doctor_says_how_to_create_a_missing_interface(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = _doctor("vcan9", capsys)
    assert rc == 1, out
    assert "no network interface named vcan9" in out, out
    assert "fix: sudo ip link add dev vcan9 type vcan" in out, out
    assert "fix: sudo ip link set vcan9 txqueuelen 1000 up" in out, out
    assert re.search(r"\[  ok\] kernel CAN ", out) and re.search(r"\[  ok\] vcan module ", out), out
