"""Smoke tests proving the VM harness gives real SocketCAN on ``vcan0``.

Why: every other VM test relies on these facts (vcan0 up with a 1000-frame
queue, can-utils and python-can talking over it, output and exit codes coming
back), so they are checked here first, for real, inside the guest. Each VM
boot costs 8-25 s, so the SocketCAN checks share one boot
(:func:`vcan_boot`); the exit-code check needs a boot of its own.
"""

from __future__ import annotations

import dataclasses
import re
import shlex
import sys
import time
from pathlib import Path

import provision
import pytest
import vmrun

pytestmark = pytest.mark.vm

#: Generous: a busy 2-core host boots in up to 25 s and a fresh python-can
#: process needs up to 10 s inside the guest.
BOOT_TIMEOUT_S = 300.0

#: Runs inside the guest with the host's interpreter. Prints READY once the
#: socket is bound, so the shell sends only when a frame cannot be missed.
RECEIVER_PY = """\
import sys

import can

with can.Bus(interface="socketcan", channel="vcan0", ignore_config=True) as bus:
    print("READY", flush=True)
    msg = bus.recv(timeout=30.0)
if msg is None:
    print("TIMEOUT", flush=True)
    sys.exit(3)
print(f"RECV {msg.arbitration_id:03X}#{msg.data.hex().upper()}", flush=True)
"""

#: ``wait_for CONDITION...``: poll a condition every 50 ms for at most 60 s
#: (a handshake, not a fixed sleep); ``$1`` is a PID that must stay alive.
WAIT_FOR_SH = """\
wait_for() {
    pid=$1; shift; n=0
    until "$@"; do
        kill -0 "$pid" 2>/dev/null || return 1
        n=$((n + 1)); [ "$n" -ge 1200 ] && return 1
        sleep 0.05
    done
}
"""


@dataclasses.dataclass(frozen=True)
class VcanBoot:
    """What one VM boot left behind: the run result and its files."""

    result: vmrun.VmResult
    out: Path

    def read(self, name: str) -> str:
        """A file the guest wrote, with the whole VM output if it is missing."""
        path = self.out / name
        assert path.is_file(), f"guest wrote no {name}; VM output:\n{self.result.output}"
        return path.read_text()


def _vcan_script(out: Path) -> str:
    """Guest shell script: ip details, candump/cansend, python-can/cansend."""
    q = shlex.quote
    o = q(str(out))
    return "\n".join(
        [
            WAIT_FOR_SH,
            f"ip -details link show vcan0 >{o}/ip-details.txt 2>&1",
            f"echo $? >{o}/ip.rc",
            # (b) candump exits after one frame (-n 1), or after 20 s (-T).
            f"candump -L -n 1 -T 20000 vcan0 >{o}/candump.log 2>{o}/candump.err &",
            "dump=$!",
            # Its receiver shows in the kernel's list once its socket is bound.
            "wait_for $dump grep -qE '^ +vcan0 ' /proc/net/can/rcvlist_all",
            f"echo $? >{o}/candump-ready.rc",
            "cansend vcan0 123#DEADBEEF",
            "wait $dump",
            f"echo $? >{o}/candump.rc",
            # (c) python-can with the host venv's interpreter.
            f"{q(sys.executable)} {o}/receiver.py >{o}/receiver.out 2>&1 &",
            "py=$!",
            f"wait_for $py grep -q READY {o}/receiver.out",
            f"echo $? >{o}/receiver-ready.rc",
            "cansend vcan0 321#CAFE",
            "wait $py",
            f"echo $? >{o}/receiver.rc",
        ]
    )


@pytest.fixture(scope="module")
def vcan_boot(vm: provision.VmAssets, tmp_path_factory: pytest.TempPathFactory) -> VcanBoot:
    """One VM boot running all SocketCAN checks; the tests read its files."""
    out = tmp_path_factory.mktemp("vcan")
    (out / "receiver.py").write_text(RECEIVER_PY)
    result = vmrun.run_in_vm(_vcan_script(out), timeout_s=BOOT_TIMEOUT_S, rwdir=out, assets=vm)
    assert result.rc == 0, f"guest script exited {result.rc}:\n{result.output}"
    return VcanBoot(result=result, out=out)


def test_vcan0_is_up_with_a_1000_frame_queue(vcan_boot: VcanBoot) -> None:
    """``ip -details link show vcan0`` shows a vcan link, up, qlen 1000."""
    assert vcan_boot.read("ip.rc").strip() == "0", vcan_boot.read("ip-details.txt")
    details = vcan_boot.read("ip-details.txt")
    flags = re.search(r"^\d+: vcan0: <([A-Z_,]+)>", details, re.MULTILINE)
    assert flags is not None, f"expected a vcan0 link line, but got:\n{details}"
    assert "UP" in flags.group(1).split(","), details
    assert re.search(r"\bqlen 1000\b", details), details
    assert re.search(r"^\s+vcan\b", details, re.MULTILINE), details


def test_candump_records_the_frame_cansend_sends(vcan_boot: VcanBoot) -> None:
    """Frames really travel over vcan0 between two can-utils processes."""
    assert vcan_boot.read("candump-ready.rc").strip() == "0", vcan_boot.result.output
    assert vcan_boot.read("candump.rc").strip() == "0", vcan_boot.read("candump.err")
    lines = vcan_boot.read("candump.log").splitlines()
    assert len(lines) == 1, f"expected one frame, but got {lines}"
    assert re.fullmatch(r"\(\d+\.\d{6}\) vcan0 123#DEADBEEF", lines[0]), lines[0]


def test_python_can_socketcan_receives_a_cansend_frame(vcan_boot: VcanBoot) -> None:
    """python-can's socketcan backend, in the host's interpreter, works in the VM."""
    received = vcan_boot.read("receiver.out")
    assert vcan_boot.read("receiver-ready.rc").strip() == "0", received
    assert vcan_boot.read("receiver.rc").strip() == "0", received
    assert received.splitlines() == ["READY", "RECV 321#CAFE"], received


def test_exit_code_and_both_streams_reach_the_host(vm: provision.VmAssets) -> None:
    """The guest command's exit code and its stdout and stderr come back."""
    result = vmrun.run_in_vm(
        "echo to-stdout; echo to-stderr >&2; exit 7",
        timeout_s=BOOT_TIMEOUT_S,
        python_fast_mount=False,
        assets=vm,
    )
    assert result.rc == 7, result.output
    # Two virtio ports: their relative order on the host is not guaranteed.
    assert sorted(result.output.splitlines()) == ["to-stderr", "to-stdout"], result.output
    assert 0 < result.boot_s < result.elapsed_s


def test_a_hung_vm_is_killed_and_reported(vm: provision.VmAssets) -> None:
    """A run past its deadline raises instead of hanging or passing silently."""
    started = time.perf_counter()
    with pytest.raises(vmrun.VmTimeoutError, match="did not finish within 3 s"):
        vmrun.run_in_vm("sleep 600", timeout_s=3.0, assets=vm)
    assert time.perf_counter() - started < 20.0
