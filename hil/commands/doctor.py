"""``etcs-hil doctor``: can this machine run the HIL on SocketCAN, and if not, what to type.

Why: the first thing a user tries is ``-i socketcan -c vcan0``, and every way that fails
(a kernel built without CAN, the ``vcan`` module not loaded, no ``vcan0``, ``vcan0``
down, a 10-frame transmit queue that drops bursts with ``ENOBUFS``, a container without
``NET_ADMIN``) shows up as one terse ``OSError`` from python-can. The doctor checks each
layer in order, says which one is missing, and prints the exact commands that fix it.

Only the standard library is used, so it runs in a second even where python-can or the
rest of the project would not import. Everything it reads (``/sys``, ``/proc``,
``/boot``, the socket call, ``modinfo``) goes through :class:`System`, so tests can
play any machine.
"""

from __future__ import annotations

import argparse
import errno
import os
import platform
import re
import shutil
import socket
import struct
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

DEFAULT_CHANNEL = "vcan0"

#: Below this the kernel's default of 10 frames overflows on bursts (ENOBUFS).
MIN_TXQUEUELEN = 1000

#: MTU of a CAN netdevice: classical frames only, or CAN FD capable.
CAN_MTU = 16
CANFD_MTU = 72

ARPHRD_CAN = 280
IFF_UP = 0x1
CAP_NET_ADMIN = 12

Level = Literal["ok", "warn", "fail", "info"]


@dataclass(frozen=True)
class Finding:
    """One checked fact: its level, one line of detail, and the commands that fix it."""

    level: Level
    topic: str
    detail: str
    fix: tuple[str, ...] = ()


def _open_can_socket() -> socket.socket:
    return socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)


def _run(argv: Sequence[str]) -> tuple[int, str] | None:
    """(exit code, output) of a short command, or None if it is not installed."""
    if shutil.which(argv[0]) is None:
        return None
    try:
        done = subprocess.run(list(argv), capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.returncode, (done.stdout + done.stderr).strip()


@dataclass(frozen=True)
class System:
    """Where the doctor looks: the real machine by default, a fake tree in tests."""

    root: Path = Path("/")
    open_can_socket: Callable[[], socket.socket] = _open_can_socket
    run: Callable[[Sequence[str]], tuple[int, str] | None] = _run
    kernel_release: str = field(default_factory=platform.release)
    environ: dict[str, str] = field(default_factory=lambda: dict(os.environ))

    def path(self, absolute: str) -> Path:
        return self.root / absolute.lstrip("/")

    def read(self, absolute: str) -> str | None:
        try:
            return self.path(absolute).read_text(errors="replace")
        except OSError:
            return None


# -- the checks, in the order a fix has to happen ---------------------------------------


def check_kernel_can(system: System, channel: str = DEFAULT_CHANNEL) -> Finding:
    """Does ``socket(AF_CAN, SOCK_RAW, CAN_RAW)`` work (kernel CAN + the can-raw protocol)?"""
    container = _container_kind(system)
    on_host = "on the host (a container shares its kernel): " if container else ""
    try:
        sock = system.open_can_socket()
    except (OSError, AttributeError) as exc:  # AttributeError: a Python without socket.AF_CAN
        config = _kernel_config_can(system)
        if isinstance(exc, OSError) and exc.errno == errno.EAFNOSUPPORT and _can_modules_present(system):
            return Finding(
                "fail",
                "kernel CAN",
                f"socket(AF_CAN) failed: {exc} (the CAN modules exist for {system.kernel_release} but are not loaded)",
                (f"{on_host}sudo modprobe can && sudo modprobe can-raw",),
            )
        why = f"; {config}" if config else ""
        fix: tuple[str, ...] = (
            f"{on_host}boot a kernel built with CAN (CONFIG_CAN, CONFIG_CAN_RAW, CONFIG_CAN_VCAN), "
            "e.g. Debian's: sudo apt-get install linux-image-amd64 && sudo reboot",
            "or run inside the project's VM, which brings its own kernel: python tests/vm/vmrun.py -- COMMAND",
        )
        if container:
            fix += (f"then start the container with --network host to see the host's {channel}",)
        return Finding(
            "fail", "kernel CAN",
            f"no CAN in this kernel ({system.kernel_release}): socket(AF_CAN) failed: {exc}{why}", fix,
        )  # fmt: skip
    sock.close()
    return Finding("ok", "kernel CAN", "socket(AF_CAN, SOCK_RAW, CAN_RAW) works")


def _kernel_config_can(system: System) -> str:
    text = system.read(f"/boot/config-{system.kernel_release}")
    if text is None:
        return ""
    for line in text.splitlines():
        if line.startswith("CONFIG_CAN=") or line == "# CONFIG_CAN is not set":
            return f"{line.lstrip('# ')} in /boot/config-{system.kernel_release}"
    return ""


def _can_modules_present(system: System) -> bool:
    base = system.path(f"/lib/modules/{system.kernel_release}/kernel/net/can")
    return base.is_dir()


def check_vcan_module(system: System) -> Finding:
    """Is the ``vcan`` driver loaded (or built in), or at least installed?"""
    modules = system.read("/proc/modules") or ""
    loaded = any(line.split(" ", 1)[0] == "vcan" for line in modules.splitlines())
    if loaded or system.path("/sys/module/vcan").is_dir():
        return Finding("ok", "vcan module", "loaded" if loaded else "built into the kernel")
    on_host = "on the host: " if _container_kind(system) else ""
    info = system.run(["modinfo", "-F", "filename", "vcan"])
    if info is not None and info[0] == 0 and info[1]:
        where = info[1].splitlines()[0]
        return Finding("fail", "vcan module", f"installed ({where}) but not loaded", (f"{on_host}sudo modprobe vcan",))
    return Finding(
        "fail",
        "vcan module",
        f"not loaded, and no vcan module found for {system.kernel_release}",
        (
            f"{on_host}sudo modprobe vcan",
            "if modprobe says 'not found': install your kernel's extra modules "
            f"(Ubuntu: sudo apt-get install linux-modules-extra-{system.kernel_release}) or a kernel that has vcan",
        ),
    )


def check_interface(system: System, channel: str) -> list[Finding]:
    """Does ``channel`` exist, is it a CAN device, is it up; its MTU and transmit queue."""
    base = f"/sys/class/net/{channel}"
    if not system.path(base).is_dir():
        return [
            Finding(
                "fail",
                channel,
                f"no network interface named {channel}",
                (
                    f"sudo ip link add dev {channel} type vcan",
                    f"sudo ip link set {channel} txqueuelen {MIN_TXQUEUELEN} up",
                ),
            )
        ]
    findings: list[Finding] = []
    kind = _int(system.read(f"{base}/type"))
    if kind is not None and kind != ARPHRD_CAN:
        return [Finding("fail", channel, f"{channel} is not a CAN interface (link type {kind}, expected {ARPHRD_CAN})")]
    flags = _int(system.read(f"{base}/flags"), base=16)
    operstate = (system.read(f"{base}/operstate") or "?").strip()
    if flags is None or not flags & IFF_UP:
        findings.append(
            Finding("fail", channel, f"{channel} is down (operstate {operstate})", (f"sudo ip link set {channel} up",))
        )
    else:
        findings.append(Finding("ok", channel, f"{channel} is up (operstate {operstate})"))
    mtu = _int(system.read(f"{base}/mtu"))
    if mtu == CAN_MTU:
        findings.append(
            Finding(
                "info", f"{channel} MTU", f"{mtu}: classical CAN only (enough for etcs.dbc; CAN FD frames are refused)",
                (f"for CAN FD: sudo ip link set {channel} down && sudo ip link set {channel} mtu {CANFD_MTU} up",),
            )
        )  # fmt: skip
    elif mtu == CANFD_MTU:
        findings.append(Finding("ok", f"{channel} MTU", f"{mtu}: CAN FD capable (classical frames work too)"))
    else:
        findings.append(Finding("warn", f"{channel} MTU", f"{mtu}: neither {CAN_MTU} (CAN) nor {CANFD_MTU} (CAN FD)"))
    qlen = _int(system.read(f"{base}/tx_queue_len"))
    if qlen is not None and qlen < MIN_TXQUEUELEN:
        findings.append(
            Finding(
                "warn",
                f"{channel} txqueuelen",
                f"{qlen} frames: bursts (several frames per period, cangen, canplayer -t) fail with ENOBUFS",
                (f"sudo ip link set {channel} txqueuelen {MIN_TXQUEUELEN}",),
            )
        )
    elif qlen is not None:
        findings.append(Finding("ok", f"{channel} txqueuelen", f"{qlen} frames"))
    return findings


def _int(text: str | None, base: int = 10) -> int | None:
    if text is None:
        return None
    try:
        return int(text.strip(), base)
    except ValueError:
        return None


def check_permissions(system: System, *, needed: bool, channel: str = DEFAULT_CHANNEL) -> Finding:
    """Root or CAP_NET_ADMIN: needed to create or configure vcan0 (and candump -r)."""
    status = system.read("/proc/self/status") or ""
    caps = 0
    uid = None
    for line in status.splitlines():
        if line.startswith("CapEff:"):
            caps = int(line.split()[1], 16)
        elif line.startswith("Uid:"):
            uid = int(line.split()[1])
    admin = bool(caps & (1 << CAP_NET_ADMIN))
    who = "root" if uid == 0 else f"uid {uid}" if uid is not None else "this user"
    container = _container_kind(system)
    where = f" in a {container} container" if container else ""
    if admin:
        return Finding("ok", "permissions", f"{who}{where} with CAP_NET_ADMIN: the fixes below can be run as shown")
    fix: tuple[str, ...] = ()
    if container:
        fix = (
            "start the container with --cap-add NET_ADMIN (to configure CAN interfaces) "
            f"and --network host (to see the host's {channel}), e.g. docker run --cap-add NET_ADMIN --network host ...",
            "load the modules on the host, not in the container: sudo modprobe vcan",
        )
    level: Level = "warn" if needed else "info"
    return Finding(
        level,
        "permissions",
        f"{who}{where} without CAP_NET_ADMIN: creating or configuring {channel} needs sudo"
        + (" (or the container capability)" if container else ""),
        fix,
    )


def _container_kind(system: System) -> str:
    if system.path("/.dockerenv").exists():
        return "docker"
    if system.path("/run/.containerenv").exists():
        return "podman"
    kind = system.environ.get("container", "")
    if kind:
        return kind
    cgroup = system.read("/proc/1/cgroup") or ""
    for marker in ("docker", "kubepods", "libpod", "containerd", "lxc"):
        if marker in cgroup:
            return marker
    return ""


def check_round_trip(system: System, channel: str) -> Finding:
    """Two raw sockets on ``channel``: does a frame sent on one arrive on the other?"""
    frame_id, payload = 0x7FE, bytes.fromhex("E7C5D0C7")
    frame = struct.pack("=IB3x8s", frame_id, len(payload), payload.ljust(8, b"\0"))
    try:
        rx = system.open_can_socket()
        tx = system.open_can_socket()
    except OSError as exc:
        return Finding("fail", "round trip", f"cannot open CAN sockets: {exc}")
    try:
        rx.settimeout(2.0)
        rx.bind((channel,))
        tx.bind((channel,))
        tx.send(frame)
        for _ in range(100):  # other traffic may be on the bus: look for ours
            got = rx.recv(16)
            can_id, length = struct.unpack("=IB", got[:5])
            if can_id == frame_id and got[8 : 8 + length] == payload:
                return Finding("ok", "round trip", f"a frame sent on {channel} arrived on a second socket")
        return Finding("fail", "round trip", f"our test frame did not come back among 100 frames on {channel}")
    except OSError as exc:
        fix = (f"sudo ip link set {channel} txqueuelen {MIN_TXQUEUELEN} up",) if exc.errno == errno.ENOBUFS else ()
        return Finding("fail", "round trip", f"sending or receiving on {channel} failed: {exc}", fix)
    finally:
        rx.close()
        tx.close()


def diagnose(channel: str = DEFAULT_CHANNEL, system: System | None = None) -> list[Finding]:
    """Every check, in the order the fixes have to be applied."""
    system = system or System()
    findings = [check_kernel_can(system, channel), check_vcan_module(system)]
    findings += check_interface(system, channel)
    broken = any(f.level == "fail" for f in findings)
    needs_admin = broken or any(f.level == "warn" for f in findings)
    # First: whether the fixes that follow can be run as shown (its line says "the fixes below").
    findings.insert(0, check_permissions(system, needed=needs_admin, channel=channel))
    if not broken:
        findings.append(check_round_trip(system, channel))
    return findings


def ready(findings: Sequence[Finding]) -> bool:
    return not any(f.level == "fail" for f in findings)


_MARK = {"ok": "ok", "info": "info", "warn": "WARN", "fail": "FAIL"}


def render(findings: Sequence[Finding], channel: str) -> str:
    lines = [f"etcs-hil doctor: can this machine run the HIL on SocketCAN ({channel})?"]
    width = max(len(f.topic) for f in findings)
    for f in findings:
        lines.append(f"  [{_MARK[f.level]:>4}] {f.topic:<{width}}  {f.detail}")
        lines += [f"         {'':<{width}}  fix: {command}" for command in f.fix]
    problems = sum(f.level == "fail" for f in findings)
    warnings = sum(f.level == "warn" for f in findings)
    if problems:
        lines.append(f"not ready: {problems} problem(s); apply the fixes above in order, then run this again.")
    else:
        extra = f" ({warnings} warning(s) above)" if warnings else ""
        lines.append(f"ready: run with -i socketcan -c {channel}{extra}.")
    return "\n".join(lines)


# -- command line -----------------------------------------------------------------------


#: Linux network interface names: 1 to 15 bytes (IFNAMSIZ - 1), no whitespace, '/' or ':', not '.' or '..'.
_IFNAME = re.compile(r"[^\s/:]{1,15}")


def interface_name(text: str) -> str:
    """An argparse ``type``: a name Linux accepts for a network interface, or one line saying why not."""
    if not _IFNAME.fullmatch(text) or text in (".", ".."):
        raise argparse.ArgumentTypeError(
            f"expected a network interface name (1 to 15 characters, no spaces, '/' or ':'), but got {text[:40]!r}"
        )
    return text


def _configure(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument(
        "-c", "--channel", type=interface_name, default=DEFAULT_CHANNEL,
        help=f"CAN interface to check (default: {DEFAULT_CHANNEL})",
    )  # fmt: skip
    return parser


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``doctor`` to ``etcs-hil``'s subcommands (``subparsers`` from ``add_subparsers``)."""
    help_text = "check whether this machine can run on SocketCAN (kernel CAN, vcan, vcan0) and how to fix it"
    return _configure(subparsers.add_parser("doctor", help=help_text, description=help_text))


def run(args: argparse.Namespace, *, system: System | None = None) -> int:
    """Print the diagnosis; 0 when ready, 1 when something is missing."""
    channel = getattr(args, "channel", None) or DEFAULT_CHANNEL
    findings = diagnose(channel, system)
    print(render(findings, channel))
    return 0 if ready(findings) else 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.commands.doctor [-c CHANNEL]`` (the same as ``etcs-hil doctor``)."""
    parser = _configure(argparse.ArgumentParser(prog="etcs-hil doctor", description=__doc__.splitlines()[0]))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
