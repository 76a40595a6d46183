"""Rebuild a :class:`Trace` from a CAN log, so a recorded bus gets the same metrics.

Any format python-can reads (candump ``-L`` .log, Vector .asc, .blf, PEAK .trc, .csv, each
optionally ``.gz``) is read with python-can's readers and every frame is checked (CRC,
counter, length, range) and decoded through the DBC. One row per ETC_Status: the angle and
rate it carries, the latest ETC_Target and ETC_Limits before it, and the ETC_Command (and
the optional ETC_ControllerDiag) that answered it before the next status. Frames that fail
the checks are counted, never used.

A damaged log never raises anything but :class:`ConfigError`, and only when it cannot be
opened at all (missing, unknown suffix, not gzip, not BLF). A log that breaks mid-way keeps
the frames read so far and says in ``unreadable`` where it stopped (line, or byte offset in
a binary log). In a candump log a malformed line is counted and skipped once the first
frame has been read (before it, a line python-can cannot parse means the file is not a
candump log, and the read stops there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dbc.contract import COMMAND, CONTROLLER_DIAG, FAULT_STATUS, LIMITS, STATUS, TARGET, Contract, ReceiveStats
from dbc.messages import (
    DIAG_ETA_HAT,
    DIAG_FAIL_SAFE,
    DIAG_VIRTUAL_ERROR,
    FAULT_STATUS_ACTIVE,
    LIMITS_SIGNALS,
    STATUS_ANGLE,
    STATUS_APPLIED_VOLTAGE,
    STATUS_END_STOP,
    STATUS_RATE,
    STATUS_TIMEOUT,
    TARGET_ANGLE,
    TARGET_RATE,
    commanded_voltages,
)
from emulator.trace import COLUMNS, Trace

if TYPE_CHECKING:
    from hil.logs.decode import DecodedLog, TimeBase

_NAN = math.nan


@dataclass(frozen=True)
class LogTrace:
    trace: Trace
    frames: int
    receive: ReceiveStats
    unreadable: str | None  # one line: where reading stopped early, or which lines were skipped; None if all read
    malformed_lines: int = 0  # lines of a candump log that could not be parsed, skipped
    foreign: dict[str, int] = field(default_factory=dict)  # frames outside the contract, by kind (hil.logs.decode)
    time_base: str = "log"
    channel: str | None = None


def trace_from_log(
    path: str | Path,
    contract: Contract,
    *,
    channel: str | None = None,
    time_base: TimeBase = "auto",
    skip_bad: bool = True,
    cycle_s: float | None = None,
) -> LogTrace:
    """Decode a bus log into a Trace (times relative to the first ETC_Status, on the time base found or given).

    Lenient by default (``skip_bad=True``): a damaged log gives the rows read, and
    ``unreadable`` says what was lost; see :func:`hil.logs.decode.decode_log` for the rest.
    """
    from hil.logs.decode import decode_log

    decoded = decode_log(path, contract, channel=channel, time_base=time_base, skip_bad=skip_bad, cycle_s=cycle_s)
    return log_trace(decoded)


def log_trace(decoded: DecodedLog) -> LogTrace:
    """The trace of a decoded log, and its counts."""
    receive = ReceiveStats(
        accepted=dict(decoded.receive["accepted"]),
        rejected=dict(decoded.receive["rejected"]),
        unknown_id=sum(n for kind, n in decoded.foreign.items() if kind != "other_channel"),
        lost_frames=int(decoded.receive["lost_frames"]),
    )
    return LogTrace(
        trace_of(decoded), decoded.frames, receive, decoded.unreadable, decoded.malformed_lines,
        foreign=dict(decoded.foreign), time_base=decoded.time_base, channel=decoded.channel,
    )  # fmt: skip


def _last_before(before: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per position in ``before``: whether a frame (file positions ``index``) precedes it, and the last one's row."""
    k = np.searchsorted(index, before) - 1
    found = k >= 0
    return found, k[found]


def _latest(preceding: tuple[np.ndarray, np.ndarray], column: np.ndarray) -> np.ndarray:
    """The values of :func:`_last_before`'s frames, NaN where none precedes."""
    where, rows = preceding
    out = np.full(len(where), _NAN)
    out[where] = column[rows]
    return out


def trace_of(decoded: DecodedLog) -> Trace:
    """One row per accepted ETC_Status (vectorised over the file positions of the frames).

    The latest ETC_Target, ETC_Limits and ETC_FaultStatus before the status; the first
    ETC_Command after it and before the next status (its request, 0 V when not enabled);
    the last ETC_ControllerDiag before the next status (the answer to this one, or the
    latest before it).
    """
    status = decoded.messages[STATUS]
    n = len(status)
    data = np.full((n, len(COLUMNS)), _NAN, order="F")  # filled, and written to CSV, column by column
    col = {c: i for i, c in enumerate(COLUMNS)}
    at = status.index
    upto = np.append(at[1:], np.iinfo(np.int64).max) if n else at  # each status's period ends at the next status
    s = status.signals
    data[:, col["t"]] = status.t
    data[:, col["theta"]] = s[STATUS_ANGLE]
    data[:, col["omega"]] = s[STATUS_RATE]
    data[:, col["u_applied"]] = s[STATUS_APPLIED_VOLTAGE]
    data[:, col["command_timeout"]] = s[STATUS_TIMEOUT]
    data[:, col["end_stop_contact"]] = s[STATUS_END_STOP]
    data[:, col["impact_speed"]] = 0.0
    envelope_low, envelope_high, bound_low, bound_high = LIMITS_SIGNALS
    for message, pairs in (
        (TARGET, (("theta_ref", TARGET_ANGLE), ("theta_ref_dot", TARGET_RATE))),
        (LIMITS, (("bound_low", bound_low), ("bound_high", bound_high),
                  ("envelope_low", envelope_low), ("envelope_high", envelope_high))),
        (FAULT_STATUS, (("faults_active", FAULT_STATUS_ACTIVE),)),
    ):  # fmt: skip
        frames = decoded.messages[message]
        preceding = _last_before(at, frames.index)
        for column, signal in pairs:
            data[:, col[column]] = _latest(preceding, frames.signals[signal])
    diag = decoded.messages[CONTROLLER_DIAG]
    preceding = _last_before(upto, diag.index)
    for column, signal in (("z2", DIAG_VIRTUAL_ERROR), ("eta_hat", DIAG_ETA_HAT), ("ecu_fail_safe", DIAG_FAIL_SAFE)):
        data[:, col[column]] = _latest(preceding, diag.signals[signal])
    command = decoded.messages[COMMAND]
    first = np.searchsorted(command.index, at)
    answered = first < len(command)
    answered[answered] &= command.index[first[answered]] < upto[answered]
    data[answered, col["u_request"]] = commanded_voltages(command.signals)[first[answered]]
    data[:, col["z1"]] = data[:, col["theta"]] - data[:, col["theta_ref"]]
    # An impact is a rising edge of EndStopContact; its speed is the rate just before it.
    contact = data[:, col["end_stop_contact"]] > 0
    edges = np.nonzero(contact[1:] & ~contact[:-1])[0]
    data[edges + 1, col["impact_speed"]] = np.abs(data[edges, col["omega"]])
    return Trace(data)
