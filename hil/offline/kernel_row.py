"""What the two offline kernels share: the trace row they write, and the key of their disk cache.

The scalar kernel (``run_periods`` of :mod:`hil.offline.simulate`) and the batch kernel's
trajectory loop (:func:`hil.offline.batch._advance`) both end a period in :func:`write_row`,
which puts each value at its :class:`emulator.trace.TraceRow` column: the row's layout is
TraceRow's, written nowhere else. Imported only where numba is (as the kernels of
:mod:`emulator.model.compiled` are).
"""

from __future__ import annotations

import hashlib
import math
import sys
import types
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from emulator.trace import COLUMNS, TraceRow
from etcs_common.jit import compiled

#: Each column's place in a row: TraceRow's fields, each holding its own index.
PLACES = TraceRow._make(range(len(COLUMNS)))


def _row_writer(places: TraceRow) -> Callable[..., None]:
    """:func:`write_row`, its column places in its closure.

    numba keys a cached kernel on its bytecode and closure, not on the globals it read: held in
    the closure, a reordered TraceRow makes a new cache entry instead of loading a writer of the
    old order.
    """
    t_at, theta_at, omega_at = int(places.t), int(places.theta), int(places.omega)
    theta_ref_at, theta_ref_dot_at = int(places.theta_ref), int(places.theta_ref_dot)
    u_request_at, u_applied_at = int(places.u_request), int(places.u_applied)
    z1_at, z2_at, eta_hat_at = int(places.z1), int(places.z2), int(places.eta_hat)
    bound_low_at, bound_high_at = int(places.bound_low), int(places.bound_high)
    envelope_low_at, envelope_high_at = int(places.envelope_low), int(places.envelope_high)
    command_timeout_at, end_stop_contact_at = int(places.command_timeout), int(places.end_stop_contact)
    impact_speed_at, faults_active_at = int(places.impact_speed), int(places.faults_active)
    ecu_fail_safe_at = int(places.ecu_fail_safe)

    def write_row(
        row: np.ndarray, t: float, theta: float, omega: float, ref: tuple[float, ...], out: tuple[float, ...],
        u_applied: float, end_stop_contact: bool, impact_speed: float,
    ) -> None:  # fmt: skip
        """The offline row of the state (t, theta, omega) into ``row``.

        ``ref`` is a reference tuple of :mod:`emulator.model.compiled`, ``out`` a law output tuple of
        :mod:`controller.compiled`. Offline, no command times out, no fault acts, no fail-safe is reported.
        """
        angle, rate, _, envelope_low, envelope_high, bound_low, bound_high = ref
        voltage, z1, z2, eta_hat = out
        row[t_at], row[theta_at], row[omega_at] = t, theta, omega
        row[theta_ref_at], row[theta_ref_dot_at] = angle, rate
        row[u_request_at], row[u_applied_at] = voltage, u_applied
        row[z1_at], row[z2_at], row[eta_hat_at] = z1, z2, eta_hat
        row[bound_low_at], row[bound_high_at] = bound_low, bound_high
        row[envelope_low_at], row[envelope_high_at] = envelope_low, envelope_high
        row[command_timeout_at], row[end_stop_contact_at] = 0.0, 1.0 if end_stop_contact else 0.0
        row[impact_speed_at], row[faults_active_at], row[ecu_fail_safe_at] = impact_speed, 0.0, math.nan

    return write_row


_write_row_python = _row_writer(PLACES)
write_row = compiled(_write_row_python)


def unwritten_columns() -> list[str]:
    """The trace's columns :func:`write_row` leaves as they were (a TraceRow field it does not know yet).

    Run in Python on a row of a value the writer never writes: the kernels are not used while this is not empty.
    """
    never = -1.25e300
    row = np.full(len(COLUMNS), never)
    _write_row_python(row, 1.0, 1.0, 1.0, (1.0,) * 7, (1.0,) * 4, 1.0, True, 1.0)
    return [name for name, value in zip(COLUMNS, row.tolist(), strict=True) if value == never]


def callees_digest(modules: Sequence[types.ModuleType]) -> str:
    """The cache key a kernel calling into ``modules`` and :func:`write_row` holds in its closure.

    numba keys a cached kernel on its own source file only: its callees' files (this one's
    included) enter the key through this digest, so editing them cannot leave a stale kernel
    behind. Their module names too (a cached kernel refers to its callees by module, so one
    cached before a module moved would fail to load), and the trace's columns (a cached kernel
    holds the writer's code, its places included).
    """
    parts = [",".join(COLUMNS).encode()]
    for module in (*modules, sys.modules[__name__]):
        if module.__file__ is None:
            raise RuntimeError(f"{module.__name__} has no source file to key the kernel cache on")
        parts += [module.__name__.encode(), Path(module.__file__).read_bytes()]
    return hashlib.sha256(b"\0".join(parts)).hexdigest()
