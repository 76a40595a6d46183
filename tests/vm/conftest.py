"""Fixtures for tests that need a real SocketCAN ``vcan0``, run inside a VM.

Why a VM: the host kernel has no CAN, so these tests boot a Debian kernel
under QEMU (see ``vmrun.py``). Booting costs 8-25 s, so tests should batch
their checks into few :func:`vmrun.run_in_vm` calls.

Nothing is registered globally: the ``vm`` marker belongs in the project's
pytest configuration, and tests opt in with ``@pytest.mark.vm``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# pytest's default import mode already puts this folder on sys.path (it has
# no __init__.py); do it here too so "--import-mode=importlib" works.
_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

import vmrun  # noqa: E402


@pytest.fixture(scope="session")
def vm() -> vmrun.VmAssets:
    """The prepared VM assets, to pass as ``assets=`` to :func:`vmrun.run_in_vm`.

    Skips only when this host truly cannot run QEMU (not Linux, QEMU missing
    and not installable, no TCG). Any other problem, such as a failed kernel
    download, is raised, so a broken harness never passes as skipped.
    """
    can_run, reason = vmrun.host_can_run_vm()
    if not can_run:
        pytest.skip(f"the CAN VM cannot run on this host: {reason}")
    return vmrun.ensure_vm_assets()
