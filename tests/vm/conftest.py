"""Fixtures for tests that need a real SocketCAN ``vcan0``, run inside a VM.

Why a VM: the host kernel has no CAN, so these tests boot a Debian kernel
under QEMU (see ``vmrun.py``). Booting costs 8-25 s, so tests should batch
their checks into few :func:`vmrun.run_in_vm` calls.

Nothing is registered globally: the ``vm`` marker belongs in the project's
pytest configuration, and tests opt in with ``@pytest.mark.vm``.

The tests that need vcan0 live in ``guest/`` and run inside the VM in one pytest
process (:func:`guest_session`, used by ``test_vm_suite.py``), because every boot and
every fresh Python process in the guest is expensive.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import pytest

# pytest's default import mode already puts this folder on sys.path (it has
# no __init__.py); do it here too so "--import-mode=importlib" works.
_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import provision  # noqa: E402
import vmrun  # noqa: E402

#: The tests in ``guest/`` need the VM's vcan0: inside the VM (``ETCS_IN_VM=1``, set
#: by vmrun) they are collected; on the host ``test_vm_suite.py`` runs them there, in
#: one boot, and reports each one.
collect_ignore = [] if os.environ.get("ETCS_IN_VM") == "1" else ["guest"]


@pytest.fixture(scope="session")
def vm() -> provision.VmAssets:
    """The prepared VM assets, to pass as ``assets=`` to :func:`vmrun.run_in_vm`.

    Skips only when this host truly cannot run QEMU (not Linux, QEMU missing
    and not installable, no TCG). Any other problem, such as a failed kernel
    download, is raised, so a broken harness never passes as skipped.
    """
    can_run, reason = provision.host_can_run_vm()
    if not can_run:
        pytest.skip(f"the CAN VM cannot run on this host: {reason}")
    return provision.ensure_vm_assets()


# -- the in-VM suite: one boot for every test in guest/ ---------------------------------

#: Generous: a busy host makes everything in the guest two or three times slower.
GUEST_SUITE_TIMEOUT_S = 1200.0

_ROOT = Path(__file__).resolve().parents[2]
_GUEST = Path(__file__).resolve().parent / "guest"
_SUMMARY = pytest.StashKey[dict]()


@dataclasses.dataclass(frozen=True)
class GuestCase:
    """One test as the guest's pytest reported it (JUnit XML)."""

    name: str  # "test_file.py::test_name[params]"
    outcome: str  # passed, failed, error, skipped
    text: str

    @property
    def base(self) -> str:
        return self.name.split("[", 1)[0]


@dataclasses.dataclass(frozen=True)
class GuestSession:
    """The guest suite's run: the VM result, each test's outcome, measured figures."""

    result: vmrun.VmResult
    cases: tuple[GuestCase, ...]
    figures: dict[str, Any]
    out: Path
    seconds: float  # the guest pytest's own wall time


def guest_test_names() -> list[str]:
    """``test_file.py::test_name`` of every test function in guest/, read without importing."""
    names = []
    for path in sorted(_GUEST.glob("test_*.py")):
        tree = ast.parse(path.read_text(), str(path))
        names += [f"{path.name}::{node.name}" for node in tree.body
                  if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")]  # fmt: skip
    return names


def _read_junit(path: Path) -> tuple[list[GuestCase], float]:
    root = ElementTree.parse(path).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    cases = []
    for case in root.iter("testcase"):
        module = case.get("classname", "").rsplit(".", 1)[-1]
        outcome, text = "passed", ""
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                outcome = {"failure": "failed"}.get(child.tag, child.tag)
                text = (child.get("message") or "") + "\n" + (child.text or "")
                break
        cases.append(GuestCase(f"{module}.py::{case.get('name')}", outcome, text))
    return cases, sum(float(s.get("time", 0.0)) for s in suites)


@pytest.fixture(scope="session")
def guest_session(
    vm: provision.VmAssets, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> GuestSession:
    """Boot once and run ``pytest tests/vm/guest`` inside; raise if the harness failed."""
    out = tmp_path_factory.mktemp("guest")
    junit = out / "junit.xml"
    command = shlex.join([
        sys.executable, "-m", "pytest", "tests/vm/guest", "-q", "-rfE",
        # the guest's root is read-only, and these plugins only cost import time there
        "-p", "no:cacheprovider", "-p", "no:benchmark", "-p", "no:hypothesispytest",
        f"--junitxml={junit}", "-o", "junit_family=xunit2", "--basetemp=/tmp/etcs-vm-tests",
    ])  # fmt: skip
    result = vmrun.run_in_vm(
        command, timeout_s=GUEST_SUITE_TIMEOUT_S, rwdir=out, env={"ETCS_VM_OUT": str(out)}, cwd=_ROOT, assets=vm
    )
    if not junit.is_file():
        raise AssertionError(f"the guest's pytest wrote no report (exit code {result.rc}):\n{result.output}")
    cases, seconds = _read_junit(junit)
    figures_path = out / "figures.json"
    figures = json.loads(figures_path.read_text()) if figures_path.is_file() else {}
    session = GuestSession(result, tuple(cases), figures, out, seconds)
    request.config.stash[_SUMMARY] = {
        "boot_s": result.boot_s,
        "vm_total_s": result.elapsed_s,
        "guest_pytest_s": seconds,
        "guest_phases_s": dict(result.guest_phases_s),
        "files": str(out),
        **figures,
    }
    return session


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    """After a run that booted the guest suite: its timings and measured figures."""
    del exitstatus
    summary = config.stash.get(_SUMMARY, None)
    if summary is None:
        return
    terminalreporter.section("VM figures (tests/vm)")
    terminalreporter.line(
        f"boot to command {summary['boot_s']:.1f} s, whole VM run {summary['vm_total_s']:.1f} s, "
        f"guest pytest {summary['guest_pytest_s']:.1f} s; files in {summary['files']}"
    )
    latency = summary.get("latency_vcan0_two_processes")
    if latency:
        terminalreporter.line(
            f"vcan0 round trip between two processes: p50 {latency['p50_us'] / 1000:.2f} ms, "
            f"p99 {latency['p99_us'] / 1000:.2f} ms ({latency['count']} round trips)"
        )
    for key in ("case1-realtime", "case3-realtime"):
        clock = summary.get("realtime", {}).get(key)
        if clock:
            p50, p99 = clock["period_error_p50_us"] / 1000, clock["period_error_p99_us"] / 1000
            line = (
                f"{key}: {1 / clock['period_s']:.0f} Hz, {clock['overruns']} of {clock['periods']} periods overran, "
                f"wake-up lateness p50 {p50:.2f} ms, p99 {p99:.2f} ms"
            )
            if "longest_command_gap_ms" in clock:
                line += (
                    f"; controller silent {clock['longest_command_gap_ms']:.0f} ms at most, "
                    f"{clock['skipped_statuses']} statuses skipped"
                )
                if not clock["tracking_judged"]:
                    line += " (long enough for a command timeout: tracking not judged)"
            terminalreporter.line(line)
