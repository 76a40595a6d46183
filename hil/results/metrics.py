"""Table 3's metrics and the constraint report, computed from a :class:`Trace`.

Definitions (also in docs/results.md):

* A *window* is a hold or sine phase, measured from the start of the transition before it
  if there is one (a shift is one step response), to the start of the next phase. A run
  that stopped early (a signal, an abort) has its windows cut at the data's last time,
  and windows that start after it are left out.
* Step e0 = theta(window start) - theta*(phase start); S = |e0|.
* Overshoot ('over-adjustment') = the largest excursion of z1 = theta - theta* past the
  target in the direction of travel, in % of S: max(0, max(-sgn(e0) z1)) / S * 100.
* Settling ('adjustment') time = time from the window start until |z1| stays within the
  band = ``settling_band_fraction`` x |theta*(phase start)| (2 % by default) until the
  window ends; ``None`` if it never settles.
* Max |z1| ('adjustment error') over the whole run.
* A quantity that is unknown (NaN: a log without ETC_Target or ETC_Limits before a row) is
  never taken for a good one: a row whose error is unknown has not settled, a window whose
  target is unknown has no overshoot (None), maxima and margins are over the known rows
  (None if there is none), and a row whose bound is unknown is no violation here but is not
  judged by :mod:`hil.results.verdict`, which fails it.
* Bound violations: samples with theta <= k_c low or >= k_c high (the angle constraint),
  and samples with z1 <= -k_a1 or >= k_b1 (the error constraint of eq. 7), with the
  time spent there (samples x control period).
* End-stop impacts: control periods in which the plate hit a stop, and the peak speed.
* Voltage: peak and RMS of the applied voltage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from emulator.scenario import Scenario
from emulator.trace import Trace


@dataclass(frozen=True)
class Window:
    phase_index: int
    measure_from_s: float
    phase_start_s: float
    end_s: float


def windows_of(scenario: Scenario) -> list[Window]:
    out = []
    phases = scenario.phases
    for i, phase in enumerate(phases):
        if phase.kind == "transition":
            continue
        start = phases[i - 1].start_s if i > 0 and phases[i - 1].kind == "transition" else phase.start_s
        end = phases[i + 1].start_s if i + 1 < len(phases) else scenario.duration_s
        out.append(Window(i, start, phase.start_s, end))
    return out


def clip_windows(windows: list[Window], data_end_s: float) -> list[Window]:
    """Windows as far as the data goes: a window never claims time the trace does not have."""
    return [replace(w, end_s=min(w.end_s, data_end_s)) for w in windows if w.measure_from_s <= data_end_s + 1e-12]


def _none_if_nan(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def settling_time(t: np.ndarray, z1: np.ndarray, band: float, measure_from_s: float) -> float | None:
    """From ``measure_from_s`` until |z1| stays within ``band`` to the last row (None: it is outside at the end).

    The last row outside counts for its whole period: the error is back inside from the next row on. A row
    whose error (or band) is unknown counts as outside: it cannot show that the plate settled.
    """
    outside = np.nonzero(~(np.abs(z1) <= band))[0]
    if len(outside) == 0:
        return 0.0
    if outside[-1] == len(t) - 1:
        return None
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    return float(t[outside[-1]] + dt - measure_from_s)


def window_metrics(trace: Trace, window: Window, settling_band_fraction: float) -> dict[str, Any]:
    t = trace["t"]
    inside = (t >= window.measure_from_s - 1e-12) & (t <= window.end_s + 1e-12)
    if not np.any(inside):
        return {"from_s": window.measure_from_s, "to_s": window.end_s, "samples": 0}
    tw, z1, theta, ref = t[inside], trace["z1"][inside], trace["theta"][inside], trace["theta_ref"][inside]
    level_index = int(np.searchsorted(tw, window.phase_start_s - 1e-12))
    level = float(ref[min(level_index, len(ref) - 1)])
    e0 = float(theta[0] - level)
    step = abs(e0)
    travel = -math.copysign(1.0, e0) if e0 != 0 else 1.0
    known = np.isfinite(z1)
    overshoot: float | None = None  # not judged: the step or every error of the window is unknown
    if math.isfinite(step) and known.any():
        overshoot = max(0.0, float(np.max(travel * z1[known]))) / step * 100.0 if step > 0 else 0.0
    band = settling_band_fraction * abs(level)
    settling = settling_time(tw, z1, band, window.measure_from_s)
    return {
        "from_s": round(window.measure_from_s, 9),
        "to_s": round(window.end_s, 9),
        "samples": int(np.count_nonzero(inside)),
        "target_rad": level,
        "step_rad": step,
        "settling_band_rad": band,
        "settling_time_s": settling,
        "overshoot_pct": overshoot,
        "max_abs_error_rad": _finite_max(np.abs(z1)),
    }


#: The settling band of a log measured without a scenario (the scenarios' default).
DEFAULT_SETTLING_BAND_FRACTION = 0.02


def compute_metrics(trace: Trace, scenario: Scenario) -> dict[str, Any]:
    t = trace["t"]
    phases = windows_of(scenario) if not len(t) else clip_windows(windows_of(scenario), float(t[-1]))
    return metrics_of(
        trace, period_s=scenario.control_period_s, windows=phases,
        settling_band_fraction=scenario.metrics.settling_band_fraction,
    )  # fmt: skip


def whole_window(trace: Trace) -> list[Window]:
    """One window over the whole trace, for a log without a scenario: from its first row to its last."""
    t = trace["t"]
    return [Window(0, float(t[0]), float(t[0]), float(t[-1]))] if len(t) else []


def _finite_max(values: np.ndarray) -> float | None:
    """The largest known value (NaN rows left out), None when none is known."""
    known = values[np.isfinite(values)]
    return float(np.max(known)) if len(known) else None


def _finite_min(values: np.ndarray) -> float | None:
    """The smallest known value (NaN rows left out), None when none is known."""
    known = values[np.isfinite(values)]
    return float(np.min(known)) if len(known) else None


def barrier_of(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """The barrier (k_a1, k_b1) on z1 at every row: the room the envelope leaves inside the bounds."""
    return trace["envelope_low"] - trace["bound_low"], trace["bound_high"] - trace["envelope_high"]


def bound_depths(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """Per row, how far past the angle bound and past the error bound (>= 0 outside, NaN where not judged)."""
    theta, z1 = trace["theta"], trace["z1"]
    k_a1, k_b1 = barrier_of(trace)
    return np.maximum(trace["bound_low"] - theta, theta - trace["bound_high"]), np.maximum(-k_a1 - z1, z1 - k_b1)


def bound_masks(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """(rows with the angle on or past a bound k_c, rows with z1 on or past the barrier (-k_a1, k_b1))."""
    theta, z1 = trace["theta"], trace["z1"]
    k_a1, k_b1 = barrier_of(trace)
    return (theta <= trace["bound_low"]) | (theta >= trace["bound_high"]), (z1 <= -k_a1) | (z1 >= k_b1)


def metrics_of(
    trace: Trace, *, period_s: float, windows: list[Window], settling_band_fraction: float
) -> dict[str, Any]:
    """The metrics over ``windows``, samples counted as ``period_s`` each (see the module's docstring)."""
    t, theta, z1 = trace["t"], trace["theta"], trace["z1"]
    dt = period_s
    angle_out, error_out = bound_masks(trace)
    u = trace["u_applied"]
    u_valid = u[np.isfinite(u)]
    impacts = trace["impact_speed"]
    measured = [window_metrics(trace, w, settling_band_fraction) for w in windows]
    first = measured[0] if measured else {}
    return {
        "settling_time_s": first.get("settling_time_s"),
        "overshoot_pct": first.get("overshoot_pct"),
        "max_abs_error_rad": _finite_max(np.abs(z1)),
        "final_abs_error_rad": _none_if_nan(float(abs(z1[-1]))) if len(z1) else None,
        "angle_bound_violations": {"samples": int(angle_out.sum()), "time_s": float(angle_out.sum() * dt)},
        "error_bound_violations": {"samples": int(error_out.sum()), "time_s": float(error_out.sum() * dt)},
        "min_margin_to_bounds_rad": _finite_min(np.minimum(theta - trace["bound_low"], trace["bound_high"] - theta)),
        "end_stop_impacts": {
            "count": int(np.sum(impacts > 0)),
            "peak_speed_rad_s": float(np.max(impacts)) if len(impacts) else 0.0,
        },
        "voltage": {
            "peak_abs_v": float(np.max(np.abs(u_valid))) if len(u_valid) else None,
            "rms_v": float(np.sqrt(np.mean(u_valid**2))) if len(u_valid) else None,
        },
        "command_timeout_time_s": float(np.sum(trace["command_timeout"] > 0) * dt),
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "windows": measured,
    }
