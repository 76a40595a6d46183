"""The run's figure, as the paper's Fig. 3-5 draw it: one or several laws on one scenario, in one picture.

Four panels share the time axis:

1. the angle of each law against the target, with the bounds k_c low/high, the target's
   envelope (Y_l, Y_h) and the 2 % settling band; each law's settling instant is marked on
   its curve, and the time its angle spent outside the bounds is shaded in its colour;
2. the tracking error z1 against the asymmetric barrier (-k_a1, k_b1), shaded where it left it;
3. |z1| on a log scale: the residual of 1e-4 rad a barrier law ends with is a flat line at 0 on
   the linear panel above;
4. the applied voltage (and the requested one, dashed), with the supply limit where the plant
   saturates.

Legends stand to the right of the panels, so they never cover a curve. Long traces are thinned
to each bucket's extremes (:func:`hil.results.tables.envelope`); the shaded spans come from every row.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emulator.trace import Trace
from etcs_common.files import replacing
from hil.results.metrics import barrier_of, bound_masks
from hil.results.tables import envelope, new_figure
from hil.results.verdict import true_runs

#: Each law's colour, the same in every figure (matplotlib's first three: blue, orange, green).
LAW_COLOURS = {"ablf": "tab:blue", "qlf": "tab:orange", "pid": "tab:green"}
OTHER_COLOURS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")

#: Shaded spans per law and panel: more are merged across their shortest gaps (a chattering
#: law can cross a bound thousands of times; each span is a matplotlib patch).
MAX_SPANS = 60

#: The log panel keeps matplotlib's minor ticks (2-9 of every decade) up to this many decades.
#: Beyond, they are a ruler (at 8 decades, one every 3 px) and a third of the panel's tick work.
MINOR_TICKS_MAX_DECADES = 3.0
#: A tick at every decade up to this many (LogLocator thins its ticks to ``numticks``).
_DECADE_TICKS = 64

#: Exponents as Unicode superscripts: "10⁻⁶" is plain text, where matplotlib's "$10^{-6}$" goes
#: through its mathtext parser (a tenth of the figure's time, for the log panel's 7 or so labels).
_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")
_MATHTEXT_POWER = re.compile(r"\$\\mathdefault\{(?:(-?)([0-9.]+)\\times)?10\^\{(-?[0-9]+)\}\}\$")

#: The lowest floor of the log panel [rad]: |z1| is exactly 0 at some samples, which a log axis cannot show.
LOG_FLOOR_RAD = 1e-12


def log_floor(traces: Sequence[Trace]) -> float:
    """Where the log panel's zeros go: half the smallest |z1| above 0 of any run, so no residual is clipped."""
    magnitudes = np.abs(np.concatenate([trace["z1"] for trace in traces]))
    positive = magnitudes[magnitudes > 0]  # NaN compares False: gone too
    return max(LOG_FLOOR_RAD, 0.5 * float(positive.min())) if len(positive) else LOG_FLOOR_RAD


@dataclass(frozen=True)
class PlottedRun:
    """One law's run in a figure: its label, trace, and report (windows, realism, verdict)."""

    label: str
    trace: Trace
    report: dict[str, Any]


def plain_log_label(label: str) -> str:
    """A log axis' tick label as matplotlib's scientific formatter writes it, in plain text.

    ``$\\mathdefault{10^{-6}}$`` becomes ``10⁻⁶`` and ``$\\mathdefault{2\\times10^{-3}}$``
    ``2×10⁻³``; an empty label stays empty, and any other form is left to mathtext as it is.
    """
    match = _MATHTEXT_POWER.fullmatch(label)
    if match is None:
        return label
    sign, coefficient, exponent = match.groups()
    mantissa = f"{'−' if sign else ''}{coefficient}×" if coefficient else ""
    return f"{mantissa}10{exponent.translate(_SUPERSCRIPT)}"


@functools.cache
def _plain_log_formatter() -> type:
    """matplotlib's ``LogFormatterSciNotation`` (the same ticks labelled, minor ones thinned alike), in plain text."""
    from matplotlib.ticker import LogFormatterSciNotation

    class PlainLogFormatter(LogFormatterSciNotation):
        def __call__(self, x: float, pos: int | None = None) -> str:
            return plain_log_label(super().__call__(x, pos))

    return PlainLogFormatter


def _log_ticks(ax: Any) -> None:
    """The log panel's tick labels in plain text, and its minor ticks only where they can be told apart.

    Past :data:`MINOR_TICKS_MAX_DECADES` the minor ticks are the decades alone: the major ones
    then stand every other decade or further apart, and each decade keeps its tick and label.
    """
    from matplotlib.ticker import LogLocator

    formatter = _plain_log_formatter()
    ax.yaxis.set_major_formatter(formatter())
    ax.yaxis.set_minor_formatter(formatter(labelOnlyBase=False))
    low, high = ax.get_ylim()  # the autoscaled view
    if low > 0 and math.log10(high / low) > MINOR_TICKS_MAX_DECADES:
        ax.yaxis.set_minor_locator(LogLocator(subs=(1.0,), numticks=_DECADE_TICKS))


def colour_of(label: str, index: int) -> str:
    return LAW_COLOURS.get(label.lower(), OTHER_COLOURS[index % len(OTHER_COLOURS)])


def spans(
    t: np.ndarray, mask: np.ndarray, period_s: float | None = None, *, max_spans: int = MAX_SPANS
) -> list[tuple[float, float]]:
    """The time intervals where ``mask`` holds, each row standing for the ``period_s`` after it.

    ``period_s`` None: the rows' median spacing (a log's report has no control period).

    At most ``max_spans``: beyond that the spans with the shortest gaps between them are
    merged, until few enough are left (what is shaded then covers every true row, and some
    rows between them).
    """
    runs = true_runs(mask)
    if not runs:
        return []
    period = period_s if period_s is not None else (float(np.median(np.diff(t))) if len(t) > 1 else 0.0)
    first, stop = (np.array(side) for side in zip(*runs, strict=True))
    begin, end = t[first].astype(float), t[stop - 1].astype(float) + period
    if len(begin) > max_spans:
        # each gap merged removes one span: keep the widest gaps only
        gaps = begin[1:] - end[:-1]
        keep = np.ones(len(gaps), dtype=bool)
        keep[np.argsort(gaps, kind="stable")[: len(begin) - max_spans]] = False
        begin = np.concatenate([begin[:1], begin[1:][keep]])
        end = np.concatenate([end[:-1][keep], end[-1:]])
    return list(zip(begin.tolist(), end.tolist(), strict=True))


def settling_instants(report: dict[str, Any]) -> list[float]:
    """When each window settled (its start plus its settling time), for the windows that did."""
    return [
        float(window["from_s"]) + float(window["settling_time_s"])
        for window in report.get("metrics", {}).get("windows", [])
        if window.get("settling_time_s") is not None
    ]


def _band(trace: Trace, report: dict[str, Any]) -> np.ndarray:
    """The 2 % band's half-width at every row (each window's own; NaN outside every window)."""
    t = trace["t"]
    band = np.full(len(t), np.nan)
    for window in report.get("metrics", {}).get("windows", []):
        inside = (t >= window["from_s"] - 1e-12) & (t <= window["to_s"] + 1e-12)
        band[inside] = window.get("settling_band_rad", np.nan)  # a window with no rows has no band
    return band


def _supply_limit(report: dict[str, Any]) -> float | None:
    realism = report.get("realism") or {}
    if realism.get("supply_saturation") and realism.get("supply_voltage_v") is not None:
        return float(realism["supply_voltage_v"])
    return None


def _label(run: PlottedRun) -> str:
    """``ABLF (settles in 0.139 s, pass)``: each window's settling time, as the report gives it, and the verdict."""
    windows = run.report.get("metrics", {}).get("windows", [])
    times = [w.get("settling_time_s") for w in windows]
    if times and all(time is not None for time in times):
        parts = ["settles in " + ", ".join(f"{time:.3f}" for time in times) + " s"]
    elif times:
        parts = ["settles in " + ", ".join("never" if time is None else f"{time:.3f} s" for time in times)]
    else:
        parts = []
    verdict = run.report.get("verdict")
    if verdict is not None:
        parts.append("pass" if verdict == "pass" else "FAIL")
    return f"{run.label} ({', '.join(parts)})" if parts else run.label


def title_of(reports: Sequence[dict[str, Any]]) -> str:
    """``case1: ABLF vs QLF (simulate, paper plant)``."""
    first = reports[0]
    laws = " vs ".join(str(report.get("controller", "?")).upper() for report in reports)
    where = ", ".join(str(part) for part in (first.get("mode"), first.get("plant_profile")) if part)
    return f"{first.get('scenario', '?')}: {laws}" + (f" ({where} plant)" if where else "")


#: plot.png's resolution [dots per inch]: 1100 x 1100 pixels.
PNG_DPI = 100
#: zlib's level for plot.png: 3 encodes in 60 % of the default 6's time for a file 15 % larger
#: (35 ms against 59 ms, 112 KiB against 97 KiB, on 500 s of case 2); the pixels are the same.
PNG_COMPRESS_LEVEL = 3


def plot_runs(runs: Sequence[PlottedRun], path: Path, title: str) -> None:
    """Draw ``runs`` (one law or several, on the same scenario) into ``path`` (PNG)."""
    import matplotlib as mpl

    figure = draw_runs(runs, title)
    # The constrained layout once, at the saving dpi, then no layout engine at all: with one (even
    # matplotlib's "none" placeholder), savefig draws every artist twice, once without rendering to
    # lay out and once to render (the same pixels: tests/test_figure.py; a third of the figure's time).
    figure.set_dpi(PNG_DPI)
    figure.get_layout_engine().execute(figure)
    with mpl.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
        figure.set_layout_engine(None)  # None, with those two off: no engine (a user's matplotlibrc may set them)
    with replacing(path) as new:
        figure.savefig(new, dpi=PNG_DPI, format="png", pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})


def draw_runs(runs: Sequence[PlottedRun], title: str) -> Any:
    """The figure of ``runs`` (a matplotlib Figure; its axes: angle, error, log |z1|, voltage)."""
    fig = new_figure(figsize=(11, 11), layout="constrained")
    angle_ax, error_ax, log_ax, voltage_ax = fig.subplots(4, 1, sharex=True, height_ratios=(3, 2, 2, 2))
    first = runs[0].trace
    t, theta_ref, low, high, env_low, env_high = envelope(
        first["t"], first["theta_ref"], first["bound_low"], first["bound_high"], first["envelope_low"],
        first["envelope_high"],
    )  # fmt: skip
    angle_ax.plot(t, theta_ref, "k--", lw=1.1, label="θ* target", zorder=3)
    angle_ax.plot(t, high, color="tab:red", lw=1.2, label="k_c high / low (bounds)")
    angle_ax.plot(t, low, color="tab:red", lw=1.2)
    if np.isfinite(env_low).any():
        angle_ax.plot(t, env_high, color="grey", ls="-.", lw=0.9, label="Y_h / Y_l (envelope)")
        angle_ax.plot(t, env_low, color="grey", ls="-.", lw=0.9)
    band_rows = _band(first, runs[0].report)
    if np.isfinite(band_rows).any():
        t_band, ref_low, ref_high = envelope(first["t"], first["theta_ref"] - band_rows, first["theta_ref"] + band_rows)
        angle_ax.fill_between(t_band, ref_low, ref_high, color="grey", alpha=0.2, lw=0, label="2 % band")
        t_band, band_half = envelope(first["t"], band_rows)
        error_ax.fill_between(t_band, -band_half, band_half, color="grey", alpha=0.2, lw=0, label="2 % band")
        log_ax.plot(t_band, band_half, color="grey", ls="--", lw=1.0, label="2 % band")
    k_a1, k_b1 = barrier_of(first)
    t_barrier, barrier_high, barrier_low = envelope(first["t"], k_b1, -k_a1)
    error_ax.plot(t_barrier, barrier_high, color="tab:red", lw=1.2, label="k_b1 / -k_a1 (barrier)")
    error_ax.plot(t_barrier, barrier_low, color="tab:red", lw=1.2)
    floor = log_floor([run.trace for run in runs])
    supply = _supply_limit(runs[0].report)
    if supply is not None:
        for sign in (1, -1):
            voltage_ax.axhline(sign * supply, color="tab:red", ls=":", lw=1.2,
                               label="supply limit" if sign > 0 else None)  # fmt: skip

    for index, run in enumerate(runs):
        colour, trace = colour_of(run.label, index), run.trace
        rows_t, theta, z1, u_applied, u_request = envelope(
            trace["t"], trace["theta"], trace["z1"], trace["u_applied"], trace["u_request"]
        )
        angle_ax.plot(rows_t, theta, color=colour, lw=1.5, label=_label(run))
        error_ax.plot(rows_t, z1, color=colour, lw=1.3, label=f"z1 {run.label}")
        log_ax.semilogy(rows_t, np.maximum(np.abs(z1), floor), color=colour, lw=1.2,
                        label=f"|z1| {run.label}")  # fmt: skip
        voltage_ax.plot(rows_t, u_applied, color=colour, lw=1.1, label=f"applied {run.label}")
        voltage_ax.plot(rows_t, u_request, color=colour, lw=0.8, ls="--", alpha=0.8,
                        label=f"requested {run.label}")  # fmt: skip
        full_t, full_theta = trace["t"], trace["theta"]
        angle_out, error_out = bound_masks(trace)
        for ax, mask, what in ((angle_ax, angle_out, "bounds"), (error_ax, error_out, "barrier")):
            for span, (start, stop) in enumerate(spans(full_t, mask, run.report.get("control_period_s"))):
                ax.axvspan(start, stop, color=colour, alpha=0.18, lw=0,
                           label=f"{run.label} outside the {what}" if span == 0 else None)  # fmt: skip
        for number, instant in enumerate(settling_instants(run.report)):
            row = min(int(np.searchsorted(full_t, instant)), len(full_t) - 1)
            first_mark = number == 0 and index == 0
            angle_ax.plot([instant], [full_theta[row]], marker="o", ms=6, mfc="white", mec=colour, mew=1.6,
                          ls="none", zorder=4, label="settled (2 %)" if first_mark else None)  # fmt: skip
            for ax in (error_ax, log_ax):
                ax.axvline(instant, color=colour, ls=":", lw=0.9)

    angle_ax.set_ylabel("angle θ [rad]")
    error_ax.set_ylabel("tracking error z1 [rad]")
    log_ax.set_ylabel("|z1| [rad], log")
    voltage_ax.set_ylabel("voltage [V]")
    voltage_ax.set_xlabel("time [s]")
    angle_ax.set_title(title)
    _log_ticks(log_ax)
    for ax in (angle_ax, error_ax, log_ax, voltage_ax):
        # The left, right and top spines carry no tick mark beyond a tick label or the title, so
        # the layout does not need their extents (the same positions: tests/test_figure.py); each
        # one costs a pass over its axis' ticks, twice per layout.
        for side in ("left", "right", "top"):
            ax.spines[side].set_in_layout(False)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False, borderaxespad=0)
    return fig
