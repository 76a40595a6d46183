"""Shared fixtures: the contract, the paper's scenarios, and a guard against leaked buses."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from can.interfaces import virtual

from controller.params import ControllerParams, load_controller_params
from dbc.contract import Contract, load_contract
from emulator.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
#: Real DBC files and CAN logs written by others (never part of the repository): where
#: ``ETCS_REALDATA`` says, else the developers' data folder beside the checkout. Tests that
#: read them skip, saying so, on a machine that has neither.
REALDATA = Path(os.environ.get("ETCS_REALDATA") or ROOT.parent / "shared" / "realdata")
CASES = ("case1", "case2", "case3")


def same_trace_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Two traces equal bit for bit (NaN payloads and signed zeros included), as the golden digests judge."""
    return a.shape == b.shape and bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))


def console(name: str) -> str:
    """The installed console script ``name`` (beside this interpreter if it is not on PATH)."""
    path = shutil.which(name) or str(Path(sys.executable).parent / name)
    if not Path(path).exists():
        pytest.fail(f"console script {name} is not installed: pip install -e . first")
    return path


@pytest.fixture(scope="session")
def contract() -> Contract:
    return load_contract()


def case(name: str) -> tuple[Scenario, ControllerParams]:
    path = SCENARIOS / f"{name}.yaml"
    return load_scenario(path), load_controller_params(path)


@pytest.fixture(autouse=True)
def no_leaked_virtual_buses():
    """Every test must shut down the python-can virtual buses it opened."""
    before = set(virtual.channels)
    yield
    leaked = {name: len(queues) for name, queues in virtual.channels.items() if name not in before and queues}
    assert not leaked, f"virtual buses left open: {leaked}"


def lonely_bus() -> list[str]:
    """Bus flags of a private udp_multicast group: a node alone on it, across processes, meeting no other test."""
    from etcs_common.cli import private_multicast_group

    group, port = private_multicast_group()
    return ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]
