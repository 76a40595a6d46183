"""The run's trace: one row per control period, named columns, CSV in and out.

The same :class:`Trace` comes from the offline simulation, from the emulator node on the
bus, and (later) from a decoded CAN log, so metrics are computed one way for all three.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Column order of trace.csv. Units: s, rad, rad/s, V; flags are 0/1. ``faults_active`` is
#: the bit mask of the emulator's injected faults in force (0 = none); ``ecu_fail_safe`` the
#: fail-safe reason code the ECU reports in ETC_ControllerDiag (0 = normal, NaN = not sent).
COLUMNS: tuple[str, ...] = (
    "t",
    "theta",
    "omega",
    "theta_ref",
    "theta_ref_dot",
    "u_request",
    "u_applied",
    "z1",
    "z2",
    "eta_hat",
    "bound_low",
    "bound_high",
    "envelope_low",
    "envelope_high",
    "command_timeout",
    "end_stop_contact",
    "impact_speed",
    "faults_active",
    "ecu_fail_safe",
)
_INDEX = {name: i for i, name in enumerate(COLUMNS)}


@dataclass(frozen=True)
class Trace:
    """Columns of equal length as float64 arrays (NaN where a value is unknown)."""

    data: np.ndarray  # shape (rows, len(COLUMNS))

    def __getitem__(self, column: str) -> np.ndarray:
        return self.data[:, _INDEX[column]]

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def write_csv(self, path: str | Path) -> None:
        with Path(path).open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            for row in self.data:
                writer.writerow([_format(v) for v in row])

    @classmethod
    def read_csv(cls, path: str | Path) -> Trace:
        with Path(path).open(newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            header = next(reader)
            order = [header.index(c) for c in COLUMNS]
            rows = [[float(r[i]) for i in order] for r in reader]
        return cls(np.array(rows, dtype=float).reshape(-1, len(COLUMNS)))


def _format(value: float) -> str:
    if math.isnan(value):
        return "nan"
    # repr round-trips a float64 exactly: lock-step traces compare byte for byte.
    return repr(float(value))


class TraceRecorder:
    """Collects rows cheaply during a run; :meth:`trace` freezes them into a Trace."""

    def __init__(self) -> None:
        self._rows: list[Sequence[float]] = []

    def record(
        self,
        *,
        t: float,
        theta: float,
        omega: float,
        theta_ref: float,
        theta_ref_dot: float,
        u_request: float,
        u_applied: float,
        z1: float,
        z2: float,
        eta_hat: float,
        bound_low: float,
        bound_high: float,
        envelope_low: float,
        envelope_high: float,
        command_timeout: bool,
        end_stop_contact: bool,
        impact_speed: float,
        faults_active: int = 0,
        ecu_fail_safe: float = math.nan,
    ) -> None:
        self._rows.append(
            (
                t, theta, omega, theta_ref, theta_ref_dot, u_request, u_applied, z1, z2, eta_hat,
                bound_low, bound_high, envelope_low, envelope_high,
                float(command_timeout), float(end_stop_contact), impact_speed, float(faults_active), ecu_fail_safe,
            )
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self._rows)

    def trace(self) -> Trace:
        return Trace(np.array(self._rows, dtype=float).reshape(-1, len(COLUMNS)))
