"""The bus contract: ``etcs.dbc`` and the code every node uses to speak it."""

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
