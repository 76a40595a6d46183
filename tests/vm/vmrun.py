#!/usr/bin/env python3
"""Run a command inside a small Linux VM that has a real ``vcan0``.

Why this exists: the host kernel is built without CAN, so SocketCAN code
(python-can ``interface="socketcan"``, can-utils) cannot be tested on it, and
containers share that kernel. A Debian kernel has ``vcan`` as a module, so we
boot it under QEMU (software emulation, because KVM guests hang here) with
virtme-ng, which shares the host's ``/`` read-only over 9p: the guest sees the
same Python, venv and work tree as the host, and only ``rwdir`` folders are
writable.

Used two ways:

* as a module: :func:`run_in_vm` (the pytest fixtures in ``conftest.py`` use it,
  with :func:`provision.ensure_vm_assets` and :func:`provision.host_can_run_vm`);
* as a script: ``python tests/vm/vmrun.py [--timeout S] -- COMMAND...`` runs
  COMMAND in the VM with ``vcan0`` up, streams its output and exits with its
  exit code; ``--prepare`` only installs the assets.

Everything the VM needs is installed by :mod:`provision` (the provisioning
tool; this module runs the VM).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shlex
import shutil
import signal
import site
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO

from provision import (  # the provisioning tool, beside this file
    VmAssetError,
    VmAssets,
    VmError,
    check_safe_path,
    ensure_vm_assets,
)

# --------------------------------------------------------------------------
# Constants
# --------------------------------------------------------------------------

#: Printed by the guest script right before the command; the host takes the
#: time it arrives as "boot to command" and drops the line from the output.
READY_MARKER = "@@etcs-vm-command-start@@"

#: Guest mount point of the second, ``cache=loose`` 9p share of ``/``.
FAST_MOUNT_POINT = "/run/etcs-fastroot"
FAST_MOUNT_TAG = "etcs_fastroot"

#: Host environment variables handed to the guest command when set (the
#: guest inherits none of them by itself).
PASSED_ENV_VARS: tuple[str, ...] = (
    "PATH",
    "HOME",
    "VIRTUAL_ENV",
    "PYTHONPATH",
    "PYTHONHASHSEED",
    "LANG",
    "LC_ALL",
    "TZ",
    "TERM",
    "CI",
)

#: Guest exit code that means "the harness's own setup failed".
SETUP_FAILED_RC = 125


# --------------------------------------------------------------------------
# Errors and results
# --------------------------------------------------------------------------


class VmBootError(VmError):
    """The VM did not reach the command (boot failure, lost I/O ports)."""


class VmNeverStartedError(VmBootError):
    """The VM died or hung before the command started: nothing ran, so booting again is safe.

    Seen here: QEMU under software emulation now and then aborts during boot
    (``msix_table_mmio_write: Assertion ... failed``), on an idle host too.
    """


class VmSetupError(VmError):
    """A guest setup step (modprobe vcan, fast mount, cd, ...) failed."""


class VmTimeoutError(VmError, TimeoutError):
    """The VM did not finish within its time limit and was killed."""


@dataclasses.dataclass(frozen=True)
class VmResult:
    """The outcome of one VM run.

    ``rc`` is the guest command's exit code, ``output`` its stdout and stderr
    interleaved (and, with ``verbose``, the boot console). ``boot_s`` is host
    time from starting vng to the command starting in the guest;
    ``elapsed_s`` the whole run. ``guest_phases_s`` are durations measured
    inside the guest: ``kernel_to_script`` (guest uptime when the script
    began), ``vcan_setup``, ``fast_mount``, ``command``.
    """

    rc: int
    output: str
    boot_s: float
    elapsed_s: float
    guest_phases_s: Mapping[str, float]


# --------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------


def python_bind_dirs() -> list[Path]:
    """Host folders holding this Python and its packages, outermost only.

    A self-contained installation (pyenv, a venv, uv, conda) is bound whole;
    a system prefix such as ``/usr`` is not (that would hide the guest's
    overlays and module links), only its Python library folders.
    """
    candidates: list[Path] = []
    for prefix in {sys.base_prefix, sys.prefix}:
        path = Path(prefix).resolve()
        if str(path) in ("/", "/usr", "/usr/local"):
            prefix_vars = {"base": prefix, "platbase": prefix, "installed_base": prefix}
            for key in ("stdlib", "platstdlib", "purelib", "platlib"):
                candidates.append(Path(sysconfig.get_path(key, vars=prefix_vars)).resolve())
            # Debian's /usr/lib/python3/dist-packages is in no sysconfig scheme.
            candidates += [Path(p).resolve() for p in site.getsitepackages([prefix])]
        else:
            candidates.append(path)
    unique: list[Path] = []
    for path in sorted({p for p in candidates if p.is_dir()}, key=lambda p: len(p.parts)):
        if not any(path.is_relative_to(kept) for kept in unique):
            unique.append(path)
    return unique


def _guest_env(extra: Mapping[str, str] | None) -> dict[str, str]:
    """The environment the guest command gets: chosen host variables + extra."""
    env = {name: os.environ[name] for name in PASSED_ENV_VARS if name in os.environ}
    # "python", "pytest" ... in the guest are this interpreter's, not a shim's.
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", os.defpath)])
    # The guest's root is read-only: do not try to write .pyc files, and flush
    # output at once so handshakes such as "READY" reach the shell.
    env.update({"PYTHONDONTWRITEBYTECODE": "1", "PYTHONUNBUFFERED": "1", "ETCS_IN_VM": "1"})
    if extra:
        env.update(extra)
    for name in env:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise VmError(f"expected an environment variable name, but got {name!r}")
    return env


def _guest_script(ctl: Path, cwd: Path, env: Mapping[str, str], bind_dirs: Sequence[Path]) -> str:
    """The shell script the guest runs: set up vcan0, fast mount, then the command."""
    q = shlex.quote
    lines = [
        "#!/bin/sh",
        "# Generated by tests/vm/vmrun.py for one VM run.",
        f"ctl={q(str(ctl))}",
        "PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        'phase() { read -r up _ </proc/uptime; echo "$1 $up" >>"$ctl/phases"; }',
        (f'fail() {{ echo "etcs-vm: setup failed: $1" >&2; echo "$1" >"$ctl/setup-failed"; exit {SETUP_FAILED_RC}; }}'),
        "phase script-start",
        'modprobe vcan || fail "modprobe vcan"',
        'ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan"',
        'ip link set dev vcan0 txqueuelen 1000 up || fail "ip link set dev vcan0 txqueuelen 1000 up"',
        "phase vcan-up",
    ]
    if bind_dirs:
        lines += [
            f"mkdir -p {FAST_MOUNT_POINT} || fail 'mkdir {FAST_MOUNT_POINT}'",
            (
                "mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,msize=512000 "
                f"{FAST_MOUNT_TAG} {FAST_MOUNT_POINT} || fail 'mount the cache=loose 9p share'"
            ),
        ]
        for path in bind_dirs:
            target = q(str(path))
            source = q(f"{FAST_MOUNT_POINT}{path}")
            lines.append(f"mount --bind {source} {target} || fail {q(f'bind {path}')}")
    lines.append("phase fast-mount")
    lines += [f"export {name}={q(value)}" for name, value in sorted(env.items())]
    lines += [
        f"cd {q(str(cwd))} || fail {q(f'cd {cwd}')}",
        f"echo {READY_MARKER}",
        "phase command-start",
        '/bin/sh "$ctl/command.sh" </dev/null',
        "rc=$?",
        "phase command-end",
        'echo "$rc" >"$ctl/command-rc"',
        'exit "$rc"',
        "",
    ]
    return "\n".join(lines)


def _vng_argv(
    assets: VmAssets,
    ctl: Path,
    rwdir: Path | None,
    *,
    fast_mount: bool,
    memory: str,
    cpus: int,
    verbose: bool,
) -> list[str]:
    """vng's command line. Paths go into its shell string, so they are checked."""
    for path, what in (
        (assets.kernel_image, "the kernel image"),
        (ctl, "the run folder"),
    ):
        check_safe_path(path, what)
    argv = [
        str(assets.vng),
        "--disable-kvm",  # KVM guests hang after "Probing EDD" here.
        "--force-9p",  # Saves ~3 s of trying virtiofsd.
        "--disable-microvm",  # Plain PCI, so our extra virtio-9p-pci fits.
        "--run",
        str(assets.kernel_image),
        "--memory",
        memory,
        "--cpus",
        str(cpus),
        "--rwdir",
        str(ctl),
    ]
    if rwdir is not None:
        check_safe_path(rwdir, "rwdir")
        argv += ["--rwdir", str(rwdir)]
    if verbose:
        argv.append("--verbose")
    argv += ["--exec", f"/bin/sh {ctl}/guest.sh"]
    if fast_mount:
        # One "--qemu-opts=..." value: vng pastes it unquoted into the
        # virtme-run command line, which must end with it.
        qemu_opts = (
            "-fsdev local,id=etcsfast,path=/,security_model=none,readonly=on,multidevs=remap"
            f" -device virtio-9p-pci,fsdev=etcsfast,mount_tag={FAST_MOUNT_TAG}"
        )
        argv.append(f"--qemu-opts={qemu_opts}")
    return argv


def _read_phases(ctl: Path) -> dict[str, float]:
    phases: dict[str, float] = {}
    path = ctl / "phases"
    if path.is_file():
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2:
                phases[parts[0]] = float(parts[1])
    return phases


def _phase_durations(phases: Mapping[str, float]) -> dict[str, float]:
    spans = {
        "kernel_to_script": ("", "script-start"),
        "vcan_setup": ("script-start", "vcan-up"),
        "fast_mount": ("vcan-up", "fast-mount"),
        "command": ("command-start", "command-end"),
    }
    out: dict[str, float] = {}
    for name, (start, end) in spans.items():
        if end in phases and (start == "" or start in phases):
            out[name] = phases[end] - (phases[start] if start else 0.0)
    return out


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """Stop vng and the QEMU it started: their own process group, by its id.

    Waits until no process of the group is left, so a killed run leaves no
    QEMU behind (orphaned ones are reaped by init, hence the polling).
    """
    pgid = proc.pid
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            proc.poll()  # Reap our own child; init reaps the rest.
            try:
                os.killpg(pgid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)


def run_in_vm(
    command: str,
    *,
    timeout_s: float,
    rwdir: Path | None = None,
    python_fast_mount: bool = True,
    env: Mapping[str, str] | None = None,
    cwd: Path | None = None,
    assets: VmAssets | None = None,
    echo: IO[str] | None = None,
    memory: str = "1G",
    cpus: int = 2,
    verbose: bool = False,
    boot_attempts: int = 3,
) -> VmResult:
    """Boot the VM, bring up ``vcan0`` and run the shell ``command`` in it.

    ``command`` is run by ``/bin/sh`` in ``cwd`` (default: the current
    folder), with the chosen host variables plus ``env``; ``rwdir`` is a host
    folder the guest may write (everything else is read-only or vanishes).
    With ``python_fast_mount`` the Python installation and venv are served
    by a second 9p share with ``cache=loose``, which makes imports 2-3x
    faster. Output is streamed, line by line, to ``echo`` if given.

    Returns the command's exit code and output. Raises :class:`VmError`
    subclasses when the harness fails: :class:`VmTimeoutError` after
    ``timeout_s`` (the VM is killed), :class:`VmBootError` if the command
    never started (after ``boot_attempts`` boots) or its exit code was lost,
    :class:`VmSetupError` if a guest setup step failed.
    """
    for attempt in range(1, boot_attempts + 1):
        try:
            return _run_in_vm_once(
                command, timeout_s=timeout_s, rwdir=rwdir, python_fast_mount=python_fast_mount, env=env, cwd=cwd,
                assets=assets, echo=echo, memory=memory, cpus=cpus, verbose=verbose,
            )  # fmt: skip
        except VmNeverStartedError as exc:
            if attempt == boot_attempts:
                raise
            first_line = str(exc).splitlines()[0]
            print(f"vmrun: boot {attempt} of {boot_attempts} failed ({first_line}); booting again", file=sys.stderr)
    raise AssertionError("unreachable")


def _run_in_vm_once(
    command: str,
    *,
    timeout_s: float,
    rwdir: Path | None,
    python_fast_mount: bool,
    env: Mapping[str, str] | None,
    cwd: Path | None,
    assets: VmAssets | None,
    echo: IO[str] | None,
    memory: str,
    cpus: int,
    verbose: bool,
) -> VmResult:
    assets = assets or ensure_vm_assets()
    workdir = (cwd or Path.cwd()).resolve()
    if rwdir is not None:
        rwdir = rwdir.resolve()
        if not rwdir.is_dir():
            raise VmError(f"rwdir {rwdir} is not a folder")
    guest_env = _guest_env(env)
    bind_dirs = python_bind_dirs() if python_fast_mount else []

    runs = assets.cache_dir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    ctl = Path(tempfile.mkdtemp(dir=runs, prefix="run-"))
    try:
        (ctl / "command.sh").write_text(command + "\n")
        (ctl / "guest.sh").write_text(_guest_script(ctl, workdir, guest_env, bind_dirs))
        argv = _vng_argv(
            assets,
            ctl,
            rwdir,
            fast_mount=bool(bind_dirs),
            memory=memory,
            cpus=cpus,
            verbose=verbose,
        )
        host_env = {
            **os.environ,
            "PATH": f"{assets.venv_dir / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
        }
        return _supervise(argv, host_env, ctl, timeout_s, echo)
    finally:
        shutil.rmtree(ctl, ignore_errors=True)


def _supervise(
    argv: Sequence[str],
    host_env: Mapping[str, str],
    ctl: Path,
    timeout_s: float,
    echo: IO[str] | None,
) -> VmResult:
    """Run vng, stream its output, enforce the deadline, check what came back."""
    started = time.perf_counter()
    # Output goes to a pipe, never a regular file: QEMU reopens
    # /proc/self/fd/1 with truncation and its writers would overwrite each
    # other. stdin is /dev/null so QEMU never touches a terminal.
    proc = subprocess.Popen(
        list(argv),
        env=dict(host_env),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    timed_out = threading.Event()

    def on_deadline() -> None:
        timed_out.set()
        _kill_group(proc)

    timer = threading.Timer(timeout_s, on_deadline)
    timer.daemon = True
    timer.start()
    chunks: list[str] = []
    boot_s = float("nan")
    try:
        assert proc.stdout is not None
        for raw in proc.stdout:
            line = raw.decode("utf-8", errors="replace")
            if line.rstrip("\r\n") == READY_MARKER:
                boot_s = time.perf_counter() - started
                continue
            chunks.append(line)
            if echo is not None:
                echo.write(line)
                echo.flush()
        rc = proc.wait()
    except BaseException:
        _kill_group(proc)
        raise
    finally:
        timer.cancel()
    elapsed_s = time.perf_counter() - started
    output = "".join(chunks)

    if timed_out.is_set():
        raise VmTimeoutError(f"the VM run did not finish within {timeout_s:g} s and was killed", output)
    setup_failed = ctl / "setup-failed"
    if setup_failed.is_file():
        raise VmSetupError(f"guest setup failed: {setup_failed.read_text().strip()}", output)
    phases = _read_phases(ctl)
    if "command-start" not in phases:
        raise VmNeverStartedError(
            f"the VM never started the command (vng exited {rc}); run with verbose=True "
            "(--verbose) to see the boot console",
            output,
        )
    rc_file = ctl / "command-rc"
    if "command-end" not in phases or not rc_file.is_file():
        raise VmBootError(f"the VM stopped while the command was running (vng exited {rc})", output)
    guest_rc = int(rc_file.read_text().strip())
    if guest_rc != rc:
        raise VmBootError(
            f"the command exited {guest_rc} in the guest but vng returned {rc}: "
            "the exit code was lost (are the /dev/virtio-ports links made? see udevd)",
            output,
        )
    return VmResult(
        rc=rc,
        output=output,
        boot_s=boot_s,
        elapsed_s=elapsed_s,
        guest_phases_s=_phase_durations(phases),
    )


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def _parse_env(items: Sequence[str]) -> dict[str, str]:
    env: dict[str, str] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE, but got {item!r}")
        env[name] = value
    return env


def main(argv: Sequence[str] | None = None) -> int:
    """``vmrun.py [options] -- COMMAND...``: run COMMAND in the VM, return its code."""
    parser = argparse.ArgumentParser(
        prog="vmrun.py",
        description="Run a command inside a QEMU VM that has vcan0 up (the host kernel has no CAN).",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=300.0,
        metavar="S",
        help="kill the VM after S seconds (default 300); exit 124",
    )
    parser.add_argument("--rwdir", type=Path, help="host folder the guest may write")
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="extra environment variable for the guest command",
    )
    parser.add_argument(
        "--no-fast-mount",
        action="store_true",
        help="serve Python over the plain 9p root (slow imports)",
    )
    parser.add_argument("--memory", default="1G", help="guest memory (default 1G)")
    parser.add_argument("--cpus", type=int, default=2, help="guest CPUs (default 2)")
    parser.add_argument("--verbose", action="store_true", help="show the boot console")
    parser.add_argument(
        "--prepare",
        action="store_true",
        help="only install the VM assets and print what was done",
    )
    parser.add_argument(
        "command",
        nargs="*",
        help="one shell command string, or a command and its arguments",
    )
    args = parser.parse_args(argv)

    def log(message: str) -> None:
        print(f"vmrun: {message}", file=sys.stderr, flush=True)

    try:
        env = _parse_env(args.env)
        assets = ensure_vm_assets(log=log)
        timings = ", ".join(f"{k} {v:.2f} s" for k, v in assets.timings_s.items())
        log(f"assets ready ({timings}); kernel {assets.kernel_release}")
        if args.prepare:
            return 0
        if not args.command:
            parser.error("expected a COMMAND after --")
        command = args.command[0] if len(args.command) == 1 else shlex.join(args.command)
        result = run_in_vm(
            command,
            timeout_s=args.timeout,
            rwdir=args.rwdir,
            python_fast_mount=not args.no_fast_mount,
            env=env,
            echo=sys.stdout,
            memory=args.memory,
            cpus=args.cpus,
            verbose=args.verbose,
        )
    except VmTimeoutError as exc:
        log(f"error: {exc.args[0]}")  # Its output was streamed already.
        return 124
    except VmAssetError as exc:
        log(f"error: {exc}")  # With the failing tool's output.
        return SETUP_FAILED_RC
    except VmError as exc:
        log(f"error: {exc.args[0]}")
        return SETUP_FAILED_RC
    except argparse.ArgumentTypeError as exc:
        parser.error(str(exc))
    phases = ", ".join(f"{k} {v:.2f} s" for k, v in result.guest_phases_s.items())
    log(f"rc {result.rc}; boot to command {result.boot_s:.2f} s; total {result.elapsed_s:.2f} s (guest: {phases})")
    return result.rc


if __name__ == "__main__":
    sys.exit(main())
