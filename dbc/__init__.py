"""The bus contract: ``etcs.dbc`` and the code every node uses to speak it.

The names below load :mod:`dbc.contract` (cantools, python-can) when first used, not when
the package is imported: a module that needs only :mod:`dbc.names` stays light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dbc.codec import crc8_j1850
    from dbc.contract import (
        COMMAND,
        CONTROLLER_DIAG,
        LIMITS,
        SENSORS,
        STATUS,
        TARGET,
        Contract,
        FrameEncoder,
        FrameReceiver,
        ReceiveStats,
        dbc_path,
        load_contract,
    )

__all__ = [
    "COMMAND",
    "CONTROLLER_DIAG",
    "LIMITS",
    "SENSORS",
    "STATUS",
    "TARGET",
    "Contract",
    "FrameEncoder",
    "FrameReceiver",
    "ReceiveStats",
    "crc8_j1850",
    "dbc_path",
    "load_contract",
]


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module 'dbc' has no attribute {name!r}")
    module = importlib.import_module("dbc.codec" if name == "crc8_j1850" else "dbc.contract")
    return getattr(module, name)
