"""``etcs-hil doctor`` (hil/commands/doctor.py) on this host and on machines played by a fake /sys, /proc.

Why: the doctor is what a user runs when SocketCAN does not work, so each broken layer
must be named and its exact fix printed. This host really has no CAN, which is checked
for real; every other state (module missing, vcan0 absent, down, short queue, classic
MTU, a container without NET_ADMIN, all good) is a fake file tree handed to the same
code. Inside the VM, ``tests/vm/guest/test_doctor_vm.py`` checks it against a real vcan.
"""

from __future__ import annotations

import argparse
import errno
import socket
from collections.abc import Sequence
from pathlib import Path

import pytest

from hil.commands import doctor

#: In a container the module line reads "fix: on the host: sudo modprobe vcan".
FIX_LINES = (
    "sudo modprobe vcan",
    "fix: sudo ip link add dev vcan0 type vcan",
    "fix: sudo ip link set vcan0 txqueuelen 1000 up",
)


def _af_can_works() -> bool:
    """An independent probe: can this kernel open a CAN socket at all?"""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def test_on_this_host_the_doctor_agrees_with_the_kernel(capsys: pytest.CaptureFixture[str]) -> None:
    """Where the kernel has no CAN (this project's machines), it says so, exits 1, and prints the fixes."""
    rc = doctor.run(argparse.Namespace(channel="vcan0"))
    out = capsys.readouterr().out
    if _af_can_works():
        assert "no CAN in this kernel" not in out, out
        return
    assert rc == 1, out
    assert "[FAIL] kernel CAN" in out and "no CAN in this kernel" in out, out
    for line in FIX_LINES:
        assert line in out, out
    assert out.splitlines()[-1].startswith("not ready: 3 problem(s)"), out


# -- a fake machine ---------------------------------------------------------------------


class FakeCanBus:
    """Sockets bound to it see each other's frames, as raw CAN sockets on one vcan do."""

    def __init__(self) -> None:
        self.sockets: list[FakeSocket] = []


class FakeSocket:
    def __init__(self, bus: FakeCanBus) -> None:
        self.bus = bus
        self.queue: list[bytes] = []

    def settimeout(self, _timeout: float) -> None:
        return None

    def bind(self, _address: tuple[str]) -> None:
        self.bus.sockets.append(self)

    def send(self, frame: bytes) -> int:
        for other in self.bus.sockets:
            if other is not self:
                other.queue.append(frame)
        return len(frame)

    def recv(self, _size: int) -> bytes:
        if not self.queue:
            raise TimeoutError("timed out")
        return self.queue.pop(0)

    def close(self) -> None:
        return None


def _no_can() -> socket.socket:
    raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")


class Machine:
    """A fake root file system for :class:`doctor.System`."""

    def __init__(self, root: Path, *, release: str = "6.1.0-58-amd64") -> None:
        self.root = root
        self.release = release
        self.bus = FakeCanBus()
        self.can = True
        self.modinfo: tuple[int, str] | None = (1, "modinfo: ERROR: Module vcan not found.")
        self.environ: dict[str, str] = {}
        self.write("proc/modules", "")
        self.status(uid=0, admin=True)

    def write(self, relative: str, text: str) -> None:
        path = self.root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)

    def status(self, *, uid: int, admin: bool) -> None:
        caps = (1 << doctor.CAP_NET_ADMIN) if admin else 0
        self.write("proc/self/status", f"Name:\tpython\nUid:\t{uid}\t{uid}\t{uid}\t{uid}\nCapEff:\t{caps:016x}\n")

    def load_vcan(self) -> None:
        self.write("proc/modules", "vcan 16384 0 - Live 0x0000000000000000\ncan_raw 20480 0 - Live 0x0\n")
        (self.root / "sys/module/vcan").mkdir(parents=True, exist_ok=True)

    def add_interface(self, name: str = "vcan0", *, up: bool = True, mtu: int = 72, qlen: int = 1000) -> None:
        base = f"sys/class/net/{name}"
        self.write(f"{base}/type", f"{doctor.ARPHRD_CAN}\n")
        self.write(f"{base}/flags", "0xc1\n" if up else "0x80\n")
        self.write(f"{base}/operstate", "unknown\n" if up else "down\n")
        self.write(f"{base}/mtu", f"{mtu}\n")
        self.write(f"{base}/tx_queue_len", f"{qlen}\n")

    def system(self) -> doctor.System:
        def open_socket() -> socket.socket:
            if not self.can:
                return _no_can()
            return FakeSocket(self.bus)  # type: ignore[return-value]

        def run(argv: Sequence[str]) -> tuple[int, str] | None:
            assert argv[0] == "modinfo", argv
            return self.modinfo

        return doctor.System(
            root=self.root, open_can_socket=open_socket, run=run, kernel_release=self.release, environ=self.environ
        )


def _diagnose(machine: Machine, channel: str = "vcan0") -> tuple[int, str]:
    findings = doctor.diagnose(channel, machine.system())
    return (0 if doctor.ready(findings) else 1), doctor.render(findings, channel)


@pytest.fixture
def machine(tmp_path: Path) -> Machine:
    return Machine(tmp_path)


def test_a_ready_machine_passes_every_check_and_a_frame_round_trip(machine: Machine) -> None:
    machine.load_vcan()
    machine.add_interface()
    rc, out = _diagnose(machine)
    assert rc == 0, out
    assert "FAIL" not in out and "WARN" not in out and "fix:" not in out, out
    assert "vcan0 is up" in out and "72: CAN FD capable" in out and "1000 frames" in out, out
    assert "a frame sent on vcan0 arrived on a second socket" in out, out
    assert out.splitlines()[-1] == "ready: run with -i socketcan -c vcan0.", out


def test_a_kernel_without_can_is_named_with_its_config_line(machine: Machine) -> None:
    machine.can = False
    machine.write(f"boot/config-{machine.release}", "CONFIG_NET=y\n# CONFIG_CAN is not set\n")
    rc, out = _diagnose(machine)
    assert rc == 1, out
    assert "no CAN in this kernel (6.1.0-58-amd64)" in out and "CONFIG_CAN is not set in /boot/config-" in out, out
    for line in FIX_LINES:
        assert line in out, out
    assert "round trip" not in out


def test_can_modules_present_but_not_loaded_say_modprobe(machine: Machine) -> None:
    machine.can = False
    (machine.root / f"lib/modules/{machine.release}/kernel/net/can").mkdir(parents=True)
    rc, out = _diagnose(machine)
    assert rc == 1
    assert "the CAN modules exist for 6.1.0-58-amd64 but are not loaded" in out, out
    assert "fix: sudo modprobe can && sudo modprobe can-raw" in out, out
    assert "no CAN in this kernel" not in out


def test_an_installed_vcan_module_that_is_not_loaded(machine: Machine) -> None:
    machine.modinfo = (0, "/lib/modules/6.1.0-58-amd64/kernel/drivers/net/can/vcan.ko")
    rc, out = _diagnose(machine)
    assert rc == 1
    assert "[FAIL] vcan module" in out and "installed (/lib/modules/" in out and "but not loaded" in out, out
    assert "fix: sudo modprobe vcan" in out
    assert "no network interface named vcan0" in out and "fix: sudo ip link add dev vcan0 type vcan" in out, out


def test_a_down_interface_with_a_short_queue_and_classic_mtu(machine: Machine) -> None:
    machine.load_vcan()
    machine.add_interface(up=False, mtu=16, qlen=10)
    rc, out = _diagnose(machine)
    assert rc == 1, out
    assert "[FAIL] vcan0" in out and "vcan0 is down (operstate down)" in out, out
    assert "fix: sudo ip link set vcan0 up" in out
    assert "[WARN] vcan0 txqueuelen" in out and "10 frames: bursts" in out and "ENOBUFS" in out, out
    assert "fix: sudo ip link set vcan0 txqueuelen 1000" in out
    assert "16: classical CAN only" in out and "mtu 72" in out, out


def test_a_short_queue_alone_is_a_warning_not_a_failure(machine: Machine) -> None:
    machine.load_vcan()
    machine.add_interface(qlen=10)
    rc, out = _diagnose(machine)
    assert rc == 0, out
    assert out.splitlines()[-1] == "ready: run with -i socketcan -c vcan0 (1 warning(s) above).", out


def test_a_network_interface_that_is_not_can(machine: Machine) -> None:
    machine.load_vcan()
    machine.add_interface("eth0")
    machine.write("sys/class/net/eth0/type", "1\n")
    rc, out = _diagnose(machine, "eth0")
    assert rc == 1
    assert "eth0 is not a CAN interface (link type 1, expected 280)" in out, out


def test_a_container_without_net_admin_gets_the_docker_flags(machine: Machine) -> None:
    machine.write(".dockerenv", "")
    machine.status(uid=1000, admin=False)
    machine.load_vcan()
    rc, out = _diagnose(machine)
    assert rc == 1
    assert "uid 1000 in a docker container without CAP_NET_ADMIN" in out, out
    assert "--cap-add NET_ADMIN" in out and "--network host" in out, out
    assert "fix: on the host: sudo modprobe vcan" not in out  # vcan is loaded here
    assert "[WARN] permissions" in out


def test_a_container_on_a_kernel_without_can_is_told_to_fix_the_host(machine: Machine) -> None:
    machine.environ["container"] = "podman"
    machine.can = False
    rc, out = _diagnose(machine)
    assert rc == 1
    assert "fix: on the host (a container shares its kernel): boot a kernel built with CAN" in out, out
    assert "fix: on the host: sudo modprobe vcan" in out, out
    assert "--network host" in out


def test_a_container_checking_another_channel_is_told_of_that_channel_only(machine: Machine) -> None:
    machine.environ["container"] = "docker"
    machine.status(uid=1000, admin=False)
    machine.can = False
    rc, out = _diagnose(machine, "can7")
    assert rc == 1
    assert "to see the host's can7" in out and "vcan0" not in out, out


def test_add_parser_wires_doctor_and_its_channel_into_a_cli(
    machine: Machine, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = argparse.ArgumentParser(prog="etcs-hil")
    sub = parser.add_subparsers(dest="command", required=True)
    doctor.add_parser(sub)
    args = parser.parse_args(["doctor", "-c", "vcan3"])
    assert (args.command, args.channel) == ("doctor", "vcan3")
    assert parser.parse_args(["doctor"]).channel == "vcan0"
    machine.load_vcan()
    machine.add_interface("vcan3")
    assert doctor.run(args, system=machine.system()) == 0
    assert "vcan3 is up" in capsys.readouterr().out


def test_the_permissions_line_comes_first_and_names_the_checked_channel(machine: Machine) -> None:
    machine.status(uid=1000, admin=False)
    machine.load_vcan()
    rc, out = _diagnose(machine, "vcan5")
    assert rc == 1
    lines = out.splitlines()
    assert lines[1].startswith("  [WARN] permissions"), out  # its text says "the fixes below"
    assert "creating or configuring vcan5 needs sudo" in lines[1], out
    assert "sudo ip link add dev vcan5 type vcan" in out


@pytest.mark.parametrize("name", ["bad name!", "a/b", "eth0:1", "x" * 16, ".", "", "..", "tab\there"])
def test_a_name_linux_cannot_give_an_interface_is_refused_in_one_line(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        doctor.main(["-c", name])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "expected a network interface name" in err[-1]
