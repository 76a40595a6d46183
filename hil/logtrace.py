"""Rebuild a :class:`Trace` from a CAN log, so a recorded bus gets the same metrics.

Any format python-can reads (candump ``-L`` .log, Vector .asc, .blf, PEAK .trc, .csv) is
read with :class:`can.LogReader` and every frame is checked (CRC, counter, length) and
decoded through the DBC. One row per ETC_Status: the angle and rate it carries, the
latest ETC_Target and ETC_Limits before it, and the ETC_Command (and the optional
ETC_ControllerDiag) that answered it before the next status. Frames that fail the checks
are counted, never used; lines the reader cannot parse end the read with a count, not a
traceback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from dbc.contract import COMMAND, CONTROLLER_DIAG, LIMITS, STATUS, TARGET, Contract, ReceiveStats
from emulator.trace import COLUMNS, Trace
from etcs_common.errors import ConfigError

_NAN = math.nan


@dataclass(frozen=True)
class LogTrace:
    trace: Trace
    frames: int
    receive: ReceiveStats
    unreadable: str | None  # why reading stopped early, if it did


def trace_from_log(path: str | Path, contract: Contract) -> LogTrace:
    """Decode a bus log into a Trace (times relative to the first ETC_Status)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError([f"{path}: no such file"])
    receiver = contract.receiver((STATUS, TARGET, LIMITS, COMMAND, CONTROLLER_DIAG))
    rows: list[list[float]] = []
    target: dict[str, float] = {}
    limits: dict[str, float] = {}
    diag: dict[str, float] = {}
    pending: list[float] | None = None
    t0: float | None = None
    frames = 0
    unreadable = None
    try:
        reader: Any = can.LogReader(str(path))
    except (ValueError, OSError) as exc:
        raise ConfigError([f"{path}: cannot read as a CAN log ({exc})"]) from exc
    try:
        for msg in reader:
            frames += 1
            checked = receiver.check(msg)
            if checked is None:
                continue
            name, v = checked
            if name == TARGET:
                target = v
            elif name == LIMITS:
                limits = v
            elif name == CONTROLLER_DIAG:
                diag = v
                if pending is not None:
                    pending[COLUMNS.index("z2")] = v["VirtualError"]
                    pending[COLUMNS.index("eta_hat")] = v["EtaHat"]
            elif name == COMMAND and pending is not None:
                request = v["VoltageRequest"] if v["Enable"] >= 0.5 else 0.0
                if math.isnan(pending[COLUMNS.index("u_request")]):
                    pending[COLUMNS.index("u_request")] = request
            elif name == STATUS:
                if pending is not None:
                    rows.append(pending)
                t0 = msg.timestamp if t0 is None else t0
                pending = _row(msg.timestamp - t0, v, target, limits, diag)
    except (ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
        unreadable = f"stopped after {frames} frames: {type(exc).__name__}: {exc}"
    finally:
        stop = getattr(reader, "stop", None)
        if callable(stop):
            stop()
    if pending is not None:
        rows.append(pending)
    data = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    # An impact is a rising edge of EndStopContact; its speed is the rate just before it.
    contact = data[:, COLUMNS.index("end_stop_contact")] > 0
    edges = np.nonzero(contact[1:] & ~contact[:-1])[0]
    data[edges + 1, COLUMNS.index("impact_speed")] = np.abs(data[edges, COLUMNS.index("omega")])
    return LogTrace(Trace(data), frames, receiver.stats, unreadable)


def _row(
    t: float, status: dict[str, float], target: dict[str, float], limits: dict[str, float], diag: dict[str, float]
) -> list[float]:
    theta = status["ThrottleAngle"]
    theta_ref = target.get("TargetAngle", _NAN)
    values = {
        "t": t,
        "theta": theta,
        "omega": status["AngularRate"],
        "theta_ref": theta_ref,
        "theta_ref_dot": target.get("TargetRate", _NAN),
        "u_request": _NAN,
        "u_applied": status["AppliedVoltage"],
        "z1": theta - theta_ref,
        "z2": diag.get("VirtualError", _NAN),
        "eta_hat": diag.get("EtaHat", _NAN),
        "bound_low": limits.get("BoundLow", _NAN),
        "bound_high": limits.get("BoundHigh", _NAN),
        "envelope_low": limits.get("EnvelopeLow", _NAN),
        "envelope_high": limits.get("EnvelopeHigh", _NAN),
        "command_timeout": status["CommandTimeout"],
        "end_stop_contact": status["EndStopContact"],
        "impact_speed": 0.0,
    }
    return [values.get(c, _NAN) for c in COLUMNS]  # columns the contract does not carry (yet) stay NaN
