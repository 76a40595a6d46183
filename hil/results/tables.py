"""Run outputs: report.json, the metrics table on the console, and plot.png."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def write_json(path: Path, report: dict[str, Any]) -> None:
    """Strict JSON (RFC 8259 has no NaN or Infinity): every non-finite number becomes null."""
    text = json.dumps(finite_json(report), indent=2, sort_keys=False, allow_nan=False, default=str)
    from etcs_common.files import write_text

    write_text(path, text + "\n")


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None, recursively (numpy scalars made Python ones)."""
    if type(value).__module__ == "numpy" and hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    if value is None:
        return "not settled" if unit.strip() == "s" else "-"
    return f"{value:{spec}}{unit}"


def metrics_table(report: dict[str, Any]) -> str:
    """The console table: one row per metric, as Table 3 plus the constraint report."""
    return _aligned(metric_rows(report))


def comparison_table(reports: Sequence[dict[str, Any]]) -> str:
    """Several laws' runs of one scenario side by side, a column each (the paper's Table 3), and why any failed."""
    columns = [dict(metric_rows(report, reasons=False, split_windows=True)[1:]) for report in reports]
    names = list(dict.fromkeys(name for column in columns for name in column))
    rows = [("", [str(report["controller"]).upper() for report in reports])]
    rows += [(name, [column.get(name, "-") for column in columns]) for name in names]
    name_width = max(len("scenario"), *(len(name) for name, _ in rows))
    widths = [max(len(values[i]) for _, values in rows) for i in range(len(reports))]
    first = reports[0]
    lines = [f"{'scenario':<{name_width}}  {first['scenario']} ({first['mode']}, plant {first['plant_profile']})"]
    for name, values in rows:
        cells = "  ".join(f"{value:<{width}}" for value, width in zip(values, widths, strict=True))
        lines.append(f"{name:<{name_width}}  {cells}".rstrip())
    for report in reports:
        lines += [f"{str(report['controller']).upper()}: {reason}" for reason in report.get("reasons", [])]
    return "\n".join(lines)


def _aligned(rows: list[tuple[str, str]]) -> str:
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def metric_rows(report: dict[str, Any], *, reasons: bool = True, split_windows: bool = False) -> list[tuple[str, str]]:
    """(name, value) of every metric the console shows, the scenario first; ``reasons`` of a failed verdict last.

    ``split_windows``: a later window's settling, overshoot and max |z1| on rows of their own.
    """
    m = report["metrics"]
    band = f" (±{m['windows'][0]['settling_band_rad']:.4f} rad)" if m["windows"] else ""
    angle, error = m["angle_bound_violations"], m["error_bound_violations"]
    impacts, volts = m["end_stop_impacts"], m["voltage"]
    rows = [
        (
            "scenario",
            f"{report['scenario']} ({report['mode']}, {report['controller']}, plant {report['plant_profile']})",
        ),
        ("settling time (band)", _fmt(m["settling_time_s"], ".3f", " s") + band),
        ("overshoot", _fmt(m["overshoot_pct"], ".1f", " %")),
        ("max |z1|", _fmt(m["max_abs_error_rad"], ".4f", " rad")),
        ("final |z1|", _fmt(m["final_abs_error_rad"], ".2e", " rad")),
        ("angle bound violations", f"{angle['samples']} samples, {angle['time_s']:.3f} s"),
        ("error bound violations", f"{error['samples']} samples, {error['time_s']:.3f} s"),
        ("min margin to bounds", _fmt(m["min_margin_to_bounds_rad"], ".4f", " rad")),
        ("end-stop impacts", f"{impacts['count']} (peak {_fmt(impacts['peak_speed_rad_s'], '.2f', ' rad/s')})"),
        ("voltage peak / RMS", f"{_fmt(volts['peak_abs_v'], '.2f', ' V')} / {_fmt(volts['rms_v'], '.2f', ' V')}"),
    ]
    for w in m["windows"][1:]:
        window = f"  window {w['from_s']:g}-{w['to_s']:g} s"
        if not w.get("samples"):  # a log that ends, or has a hole, before the window: nothing measured
            rows.append((window, "no samples"))
            continue
        cells = (
            ("settling", _fmt(w["settling_time_s"], ".3f", " s")),
            ("overshoot", _fmt(w["overshoot_pct"], ".1f", " %")),
            ("max |z1|", _fmt(w["max_abs_error_rad"], ".4f", " rad")),
        )
        if split_windows:  # a narrow column each
            rows += [(f"{window}: {name}", value) for name, value in cells]
        else:
            rows.append((window, ", ".join(f"{name} {value}" for name, value in cells)))
    clock = report.get("clock")
    if clock:
        if "period_error_p50_us" in clock:
            late = f"{clock['period_error_p50_us']:.1f} / {clock['period_error_p99_us']:.1f}"
            late += f" / {clock['period_error_max_us']:.1f} us, {clock['overruns']} overruns"
            rows.append(("period error p50/p99/max", late))
        factor = clock.get("realtime_factor")
        speed = f" ({factor:.1f}x real time)" if factor else ""
        rows.append(("clock", f"{clock['kind']}, {clock['periods']} periods in {clock['wall_s']:.2f} s{speed}"))
    bus = report.get("bus")
    if bus:
        rej = bus["emulator_receive"]["rejected"]
        rows.append(("frames rejected (ETB)", str(sum(rej.values())) + (f" {rej}" if rej else "")))
    if not report.get("completed", True) and report.get("data_end_s") is not None:
        rows.insert(1, ("data ends at", f"{report['data_end_s']:.3f} s (the run stopped early: windows end there)"))
    if "verdict" in report:
        rows.append(("verdict", "pass" if report["verdict"] == "pass" else "FAIL"))
        if reasons:
            rows += [("", reason) for reason in report.get("reasons", [])]
    return rows


#: Points drawn per line: a figure 990 px wide shows no more, and matplotlib's time and memory
#: grow with every point (a 2-million-frame log's trace drew 385 000 per line, 435 MB).
MAX_PLOT_POINTS = 4000


def envelope(t: np.ndarray, *columns: np.ndarray, max_points: int = MAX_PLOT_POINTS) -> tuple[np.ndarray, ...]:
    """``t`` and ``columns`` thinned to at most ``max_points``: each bucket's min and max, in that order.

    What a plot of every row shows (the extremes, spikes and bound crossings included) is kept;
    short traces come back unchanged. A bucket with no finite value stays NaN (a gap).
    """
    rows = len(t)
    if rows <= max_points:
        return (t, *columns)
    size = math.ceil(rows / (max_points // 2))
    whole = rows // size  # buckets of ``size`` rows; a shorter last one is reduced on its own
    times = np.repeat(t[::size], 2)
    out = [times]
    for column in columns:
        # fmin/fmax skip NaN without copying the column (nanmin copies it twice); a bucket
        # with no finite value comes out NaN, a gap, as it should.
        blocks = column[: whole * size].reshape(whole, size)
        low, high = np.fmin.reduce(blocks, axis=1), np.fmax.reduce(blocks, axis=1)
        if whole * size < rows:
            rest = column[whole * size :]
            low, high = np.append(low, np.fmin.reduce(rest)), np.append(high, np.fmax.reduce(rest))
        out.append(np.column_stack([low, high]).ravel())
    return tuple(out)


def new_figure(**kwargs: Any) -> Any:
    """A matplotlib Figure on the Agg canvas, without pyplot (no global figure registry, no GUI backend).

    Imported here, not at module level: matplotlib takes about half a second to import and
    only a plot needs it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(**kwargs)
    FigureCanvasAgg(figure)
    return figure
