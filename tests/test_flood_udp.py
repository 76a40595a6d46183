"""A flood of bad frames from another OS process, over python-can's udp_multicast (real sockets).

The emulator (lock-step) and the controller run as two processes on one multicast group
while a third floods the same group as fast as it can with frames that break the contract
(wrong CRC, wrong length, remote, FD, error, extended, random IDs). Both nodes must keep
going, count what they reject, and never apply a flood frame. Rates are figures, printed
and written to ``flood.json``: this shared 2-core machine's speed is not asserted.

Each test takes its own group *and* port: on Linux a udp_multicast bus (bound to
("", port), IP_MULTICAST_ALL on) receives every group joined on its port by anyone on
the host, so two runs on different groups but one port hear each other
(``test_two_groups_on_one_port_hear_each_other``).
"""

from __future__ import annotations

import json
import os
import random
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest

from dbc.contract import COMMAND, frame_crc, load_contract
from tests.conftest import ROOT
from tests.test_frames_hostile import Oracle

CASE1 = str(ROOT / "scenarios" / "case1.yaml")
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux

try:
    import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
except ImportError:
    pytestmark = pytest.mark.skip(
        reason="msgpack missing (python-can's udp_multicast needs it): pip install -e '.[test]'"
    )


def _group_and_port(rng: random.Random) -> tuple[str, int]:
    return f"239.{rng.randrange(100, 255)}.{rng.randrange(256)}.{rng.randrange(1, 255)}", rng.randrange(40000, 60000)


def _bus(group: str, port: int) -> Any:
    return can.Bus(interface="udp_multicast", channel=group, port=port, ignore_config=True)


@pytest.mark.skipif(sys.platform != "linux", reason="IP_MULTICAST_ALL is Linux behaviour")
def test_two_groups_on_one_port_hear_each_other() -> None:
    """Evidence for 'concurrent runs must not collide': a distinct group is not enough, the port must differ."""
    rng = random.Random()
    group_a, port = _group_and_port(rng)
    group_b, other_port = _group_and_port(rng)
    listeners = {"same group": _bus(group_a, port), "other group, same port": _bus(group_b, port),
                 "other group, other port": _bus(group_b, other_port)}  # fmt: skip
    sender = _bus(group_a, port)
    try:
        sender.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        heard = {name: bus.recv(timeout=1.0) is not None for name, bus in listeners.items()}
        cross = listeners["other group, same port"]._multicast._socket.getsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL)
    finally:
        for bus in (*listeners.values(), sender):
            bus.shutdown()
    assert heard == {"same group": True, "other group, same port": bool(cross), "other group, other port": False}
    print(json.dumps({"IP_MULTICAST_ALL": cross, "heard": heard}))


def _flood_pool(rng: random.Random, size: int = 4096) -> list[tuple[str, can.Message]]:
    """Frames that break the contract, each with its kind; none passes a receiver's checks."""
    contract = load_contract()
    messages = contract.database.messages
    pool = []
    for _ in range(size):
        message = rng.choice(messages)
        kind = rng.choices(["bad_crc", "bad_length", "remote", "fd", "random_id", "extended", "error"],
                           weights=[35, 15, 10, 10, 10, 10, 10])[0]  # fmt: skip
        ident, length = message.frame_id, message.length
        if kind == "bad_length":
            length = rng.choice([n for n in range(9) if n != message.length])
        elif kind == "random_id":
            ident, length = rng.randrange(0x800), rng.randrange(9)
        data = bytearray(rng.getrandbits(8) for _ in range(length))
        if data and data[0] == frame_crc(ident, data):
            data[0] ^= 0xFF  # a lucky random frame would be valid: the flood is meant to be all bad
        msg = can.Message(
            arbitration_id=rng.randrange(1 << 29) if kind == "extended" else ident, data=bytes(data),
            is_extended_id=kind == "extended", is_remote_frame=kind == "remote", is_fd=kind == "fd",
            is_error_frame=kind == "error", dlc=length,
        )  # fmt: skip
        pool.append((kind, msg))
    return pool


def flood(group: str, port: int, out: str, seed: int, max_seconds: float) -> None:
    """Send bad frames as fast as possible until SIGTERM (or max_seconds); write what was sent to ``out``."""
    stop = False

    def on_term(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    pool = _flood_pool(random.Random(seed))
    bus = _bus(group, port)
    sent: dict[str, int] = {}
    print("READY", flush=True)
    start = time.perf_counter()
    while not stop and time.perf_counter() - start < max_seconds:
        for kind, msg in pool:
            bus.send(msg)
            sent[kind] = sent.get(kind, 0) + 1
    seconds = time.perf_counter() - start
    bus.shutdown()
    total = sum(sent.values())
    Path(out).write_text(
        json.dumps({"sent": total, "seconds": seconds, "frames_per_s": total / seconds, "by_kind": sent})
    )


def _start(cmd: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def _wait_ready(child: subprocess.Popen[str], timeout_s: float = 60.0) -> None:
    """A handshake on the child's stdout, not a sleep (with a hang guard)."""
    assert child.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([child.stdout], [], [], 1.0)
        if ready:
            line = child.stdout.readline()
            if line.strip() == "READY":
                return
            if not line:
                break
    child.kill()
    raise AssertionError(f"{child.args} never got ready: {child.stderr.read() if child.stderr else ''}")


def _stop(child: subprocess.Popen[str]) -> tuple[int, str]:
    child.send_signal(signal.SIGTERM)
    try:
        _, err = child.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        child.kill()
        _, err = child.communicate()
    return child.returncode, err


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_flood_from_another_process_is_rejected_counted_and_never_applied(clock: str, tmp_path: Path) -> None:
    """Both clocks: in real time the period's figures (overruns, lateness) are reported, not asserted."""
    group, port = _group_and_port(random.Random())
    # The nodes' CLIs read the port from python-can's environment config (their own flags name only the group).
    env = {**os.environ, "CAN_CONFIG": json.dumps({"port": port})}
    bus_args = ["-i", "udp_multicast", "-c", group, "--python-can-config"]
    controller = _start([sys.executable, "-m", "controller.cli", CASE1, *bus_args, "--ready", "--idle-timeout", "0",
                         "--report", str(tmp_path / "controller.json")], env)  # fmt: skip
    flooder = None
    try:
        _wait_ready(controller)
        flooder = _start([sys.executable, "-c", "import sys; from tests.test_flood_udp import flood; "
                          f"flood({group!r}, {port}, {str(tmp_path / 'flooder.json')!r}, 6, 600)"], env)  # fmt: skip
        _wait_ready(flooder)
        emulator = subprocess.run(
            [sys.executable, "-m", "hil.commands.emulator", CASE1, *bus_args, "--clock", clock,
             "--duration", "0.3" if clock == "lockstep" else "1.0",
             "--lockstep-timeout", "0.2", "--out", str(tmp_path), "--no-plot", "--quiet"],
            capture_output=True, text=True, env=env, cwd=ROOT, timeout=600, check=False,
        )  # fmt: skip
    finally:
        flood_rc, flood_err = _stop(flooder) if flooder is not None else (None, "")
        controller_rc, controller_err = _stop(controller)
    # The flood's commands are rejected frames on the ECU's ID: the rig cannot tell them from the ECU's
    # own, so rejected_frames fails the run (exit 1), honestly; in real time the flood also takes the CPU
    # the loop needs. What is asserted is the frame handling, and that nothing else failed in lock-step.
    assert emulator.returncode == 1, emulator.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    if clock == "lockstep":
        assert {k for k, c in report["checks"].items() if c["gating"] and not c["passed"]} <= {
            "rejected_frames", "commands_without_status", "extra_commands"}, report["reasons"]
    assert flood_rc == 0, flood_err
    assert controller_rc in (0, -signal.SIGTERM, 128 + signal.SIGTERM), controller_err
    report = json.loads((tmp_path / "report.json").read_text())
    ecu = json.loads((tmp_path / "controller.json").read_text())
    flooded = json.loads((tmp_path / "flooder.json").read_text())
    assert report["bus"]["completed"] and report["bus"]["aborted"] is None
    stats = report["clock"]
    assert stats["periods"] == round((0.3 if clock == "lockstep" else 1.0) / stats["period_s"]), stats
    assert 0 <= stats["resyncs"] <= stats["overruns"] <= stats["periods"], stats
    # Every frame the emulator received is in its bus.log: the oracle recounts its rejections.
    contract = load_contract()
    oracle = Oracle(contract, (COMMAND,))
    received = commanded_ok = 0
    invalid_commands = 0
    commanded = {0.0}
    for msg in can.LogReader(str(tmp_path / "bus.log")):
        if not msg.is_rx:
            continue
        received += 1
        values = oracle.valid(msg)
        if values is not None:
            commanded_ok += 1
            commanded.add(values["VoltageRequest"] if values["Enable"] >= 0.5 else 0.0)
        elif oracle.is_frame_of(msg):
            invalid_commands += 1
    emulator_receive = report["bus"]["emulator_receive"]
    rejected_commands = sum(n for k, n in emulator_receive["rejected"].items() if k.startswith(f"{COMMAND}:"))
    assert invalid_commands > 0 and rejected_commands == invalid_commands
    assert emulator_receive["foreign_own_frames"] == {} and ecu["receive"]["foreign_own_frames"] == {}
    assert sum(ecu["receive"]["rejected"].values()) > 0
    trace = (tmp_path / "trace.csv").read_text().splitlines()
    column = trace[0].split(",").index("u_applied")
    applied = {float(row.split(",")[column]) for row in trace[1:]}
    assert applied <= commanded  # only what the controller sent, or 0 V
    figures = {
        "flooder": flooded,
        "emulator": {"frames_received": received, "valid_commands": commanded_ok, "receive": emulator_receive,
                     "stale_commands": report["bus"].get("stale_commands")},
        "controller": {"statuses": ecu.get("statuses"), "commands": ecu.get("commands"), "receive": ecu["receive"]},
        "clock": report.get("clock"),
    }  # fmt: skip
    (tmp_path / "flood.json").write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures))
