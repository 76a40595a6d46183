"""The run's figure and the comparison of several laws (``--controller ablf,qlf,pid``)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from matplotlib.colors import to_rgba

from emulator.trace import Trace
from hil.cli import main as hil_main
from hil.results.figure import (
    MINOR_TICKS_MAX_DECADES,
    PlottedRun,
    draw_runs,
    log_floor,
    plain_log_label,
    settling_instants,
    spans,
)
from tests.conftest import SCENARIOS

REALISTIC_CASE2 = SCENARIOS / "realistic" / "case2.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@settings(max_examples=200, deadline=None)
@given(mask=arrays(np.bool_, st.integers(0, 300)), max_spans=st.integers(1, 20))
def test_the_shaded_spans_cover_every_row_outside_and_are_few(mask: np.ndarray, max_spans: int) -> None:
    t = np.arange(len(mask)) * 1e-3
    shaded = spans(t, mask, 1e-3, max_spans=max_spans)
    assert len(shaded) <= max_spans
    assert all(a < b for a, b in shaded) and all(b1 <= a2 for (_, b1), (a2, _) in itertools.pairwise(shaded))
    for row in np.flatnonzero(mask):
        assert any(a <= t[row] < b for a, b in shaded), row
    runs = int(np.sum(np.diff(np.concatenate([[0], mask.astype(int)])) == 1))
    if runs <= max_spans:  # nothing merged: exactly the runs, each row standing for its period
        assert len(shaded) == runs
        covered = np.array([any(a <= x < b for a, b in shaded) for x in t + 1e-3 / 2], dtype=bool)
        assert np.array_equal(covered, mask)


def _simulate(tmp_path: Path, scenario: Path, law: str, capsys, *extra: str) -> Path:
    out = tmp_path / law.replace(",", "-")
    code = hil_main(["simulate", str(scenario), "--controller", law, "--out", str(out), *extra])
    capsys.readouterr()
    assert code in (0, 1)
    return out


def _heavy_scenario(tmp_path: Path) -> Path:
    """Realistic case 2 with 1.5x the inertia: PID overshoots through k_c high; the ABLF and QLF keep the bounds."""
    path = tmp_path / "heavy.yaml"
    path.write_text(
        f"base: {REALISTIC_CASE2}\nname: case2-heavy\nplant:\n  params: {{preload_band_rad: 0.001, "
        "inertia_kg_m2: 0.0017}\n"
    )
    return path


def test_several_laws_are_the_single_runs_side_by_side(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    code = hil_main(["simulate", str(REALISTIC_CASE2), "--controller", "ablf,qlf,pid", "--out", str(out)])
    printed = capsys.readouterr().out
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["ablf", "comparison.json", "pid", "plot.png", "qlf"]
    assert (out / "plot.png").read_bytes()[:8] == PNG_MAGIC
    summary = json.loads((out / "comparison.json").read_text())
    assert summary["laws"] == ["ablf", "qlf", "pid"]
    for law in ("ablf", "qlf", "pid"):
        alone = _simulate(tmp_path / "alone", REALISTIC_CASE2, law, capsys, "--no-plot")
        # the comparison's folder for a law is that law's own run, bit for bit
        assert (out / law / "trace.csv").read_bytes() == (alone / "trace.csv").read_bytes()
        report = json.loads((alone / "report.json").read_text())
        assert summary["runs"][law]["metrics"] == report["metrics"]
        assert summary["runs"][law]["verdict"] == report["verdict"] == "pass"
        assert f"{report['metrics']['settling_time_s']:.3f} s" in printed
    header = next(line for line in printed.splitlines() if "ABLF" in line)
    assert header.split() == ["ABLF", "QLF", "PID"]


def test_a_law_that_fails_makes_the_comparison_fail(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    code = hil_main(["simulate", str(_heavy_scenario(tmp_path)), "--controller", "ablf,pid", "--out", str(out),
                     "--no-plot"])  # fmt: skip
    printed = capsys.readouterr().out
    assert code == 1
    summary = json.loads((out / "comparison.json").read_text())
    assert summary["runs"]["ablf"]["verdict"] == "pass" and summary["runs"]["ablf"]["exit_code"] == 0
    assert summary["runs"]["pid"]["verdict"] == "fail" and summary["runs"]["pid"]["exit_code"] == 1
    assert "PID: angle bound" in printed
    assert not (out / "plot.png").exists()


def _runs(*folders: Path) -> list[PlottedRun]:
    runs = []
    for folder in folders:
        report = json.loads((folder / "report.json").read_text())
        runs.append(PlottedRun(report["controller"].upper(), Trace.read_csv(folder / "trace.csv"), report))
    return runs


def test_the_figure_shades_violations_marks_settling_and_keeps_legends_off_the_curves(tmp_path: Path, capsys) -> None:
    heavy = _heavy_scenario(tmp_path)
    ablf, pid = (_simulate(tmp_path, heavy, law, capsys, "--no-plot") for law in ("ablf", "pid"))
    runs = _runs(ablf, pid)
    fig = draw_runs(runs, "heavy")
    angle_ax, error_ax, log_ax, voltage_ax = fig.axes
    assert log_ax.get_yscale() == "log"
    pid_trace = runs[1].trace
    outside = (pid_trace["theta"] <= pid_trace["bound_low"]) | (pid_trace["theta"] >= pid_trace["bound_high"])
    assert outside.any()
    expected = spans(pid_trace["t"], outside, runs[1].report["control_period_s"])
    pid_colour = to_rgba("tab:green")[:3]
    pid_spans = [p for p in angle_ax.patches if tuple(p.get_facecolor()[:3]) == pid_colour]
    assert len(pid_spans) == len(expected) > 0  # the ABLF kept the bounds: no span of its own
    labels = [text.get_text() for text in angle_ax.get_legend().get_texts()]
    assert "PID outside the bounds" in labels and "ABLF outside the bounds" not in labels
    assert any(label.startswith("ABLF (settles in ") and label.endswith("pass)") for label in labels)
    assert any(label.startswith("PID (") and label.endswith("FAIL)") for label in labels)
    # each settled window is marked where the report says it settled
    marks = [line for line in angle_ax.get_lines() if line.get_marker() == "o"]
    instants = [instant for run in runs for instant in settling_instants(run.report)]
    assert sorted(float(m.get_xdata()[0]) for m in marks) == pytest.approx(sorted(instants))
    # the supply limit of the realistic plant, at +-12 V
    limits = [line.get_ydata()[0] for line in voltage_ax.get_lines() if line.get_color() == "tab:red"]
    assert sorted(limits) == [-12.0, 12.0]
    fig.canvas.draw()
    for ax in fig.axes:  # every legend stands right of its panel
        assert ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1
    assert error_ax.get_legend() is not None


def test_the_log_panel_shows_the_smallest_residual(tmp_path: Path, capsys) -> None:
    folder = _simulate(tmp_path, SCENARIOS / "case1.yaml", "ablf", capsys, "--no-plot")
    (run,) = _runs(folder)
    z1 = np.abs(run.trace["z1"])
    floor = log_floor([run.trace])
    assert 0 < floor < z1[z1 > 0].min()
    log_ax = draw_runs([run], "case1").axes[2]
    drawn = np.concatenate([line.get_ydata() for line in log_ax.get_lines() if line.get_label() == "|z1| ABLF"])
    assert drawn.min() >= floor and drawn.min() <= z1[z1 > 0].min()


def test_the_paper_plant_draws_no_supply_limit(tmp_path: Path, capsys) -> None:
    folder = _simulate(tmp_path, SCENARIOS / "case1.yaml", "qlf", capsys, "--no-plot")
    voltage_ax = draw_runs(_runs(folder), "case1").axes[3]
    assert "supply limit" not in [line.get_label() for line in voltage_ax.get_lines()]


@pytest.mark.parametrize("laws", ["ablf,foo", "ablf,ablf", "", "ablf,,pid"])
def test_a_bad_law_list_is_one_line(laws: str, tmp_path: Path, capsys) -> None:
    code = hil_main(["simulate", str(SCENARIOS / "case1.yaml"), "--controller", laws, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1].startswith("etcs-hil simulate: error: argument --controller: expected one of ablf, qlf, pid")
    assert not (tmp_path / "x").exists()


def test_run_compares_laws_over_the_bus_and_refuses_one_log_for_several(tmp_path: Path, capsys) -> None:
    case1 = str(SCENARIOS / "case1.yaml")
    code = hil_main(["run", case1, "--controller", "qlf,pid", "--duration", "0.2", "--out", str(tmp_path / "cmp"),
                     "--no-plot"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    for law in ("qlf", "pid"):
        assert (tmp_path / "cmp" / law / "bus.log").stat().st_size > 0
        assert json.loads((tmp_path / "cmp" / law / "report.json").read_text())["controller"] == law
    capsys.readouterr()
    code = hil_main(["run", case1, "--controller", "qlf,pid", "--log", str(tmp_path / "one.log"),
                     "--out", str(tmp_path / "refused")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--log" in err[0]
    assert not (tmp_path / "refused").exists()


def test_plot_png_is_the_pixels_of_matplotlibs_own_constrained_save(tmp_path: Path, capsys) -> None:
    """plot_runs lays the figure out once, not twice: the same image as savefig with the layout engine on."""
    from PIL import Image

    from hil.results.figure import PNG_DPI, plot_runs

    heavy = _heavy_scenario(tmp_path)
    runs = _runs(*(_simulate(tmp_path, heavy, law, capsys, "--no-plot") for law in ("ablf", "pid")))
    plot_runs(runs, tmp_path / "ours.png", "heavy")
    figure = draw_runs(runs, "heavy")
    assert figure.get_layout_engine() is not None
    figure.savefig(tmp_path / "matplotlib.png", dpi=PNG_DPI, format="png")
    ours, theirs = (np.asarray(Image.open(tmp_path / name)) for name in ("ours.png", "matplotlib.png"))
    assert ours.shape == theirs.shape == (11 * PNG_DPI, 11 * PNG_DPI, 4)
    assert np.array_equal(ours, theirs)


@pytest.mark.parametrize(
    ("mathtext", "plain"),
    [
        (r"$\mathdefault{10^{-6}}$", "10⁻⁶"),
        (r"$\mathdefault{10^{0}}$", "10⁰"),
        (r"$\mathdefault{10^{12}}$", "10¹²"),
        (r"$\mathdefault{2\times10^{-3}}$", "2×10⁻³"),
        (r"$\mathdefault{-5\times10^{1}}$", "−5×10¹"),
        ("", ""),
        (r"$\mathdefault{10^{1.50}}$", r"$\mathdefault{10^{1.50}}$"),  # any other form: mathtext's
        (r"$\mathdefault{0}$", r"$\mathdefault{0}$"),
    ],
)
def test_a_log_tick_label_is_written_in_plain_text(mathtext: str, plain: str) -> None:
    assert plain_log_label(mathtext) == plain


def test_the_log_panel_labels_matplotlibs_ticks_in_plain_text_and_drops_a_ruler_of_minor_ticks(
    tmp_path: Path, capsys
) -> None:
    from matplotlib.ticker import LogFormatterSciNotation, LogLocator

    from hil.results.figure import _log_ticks
    from hil.results.tables import new_figure

    folder = _simulate(tmp_path, SCENARIOS / "case2.yaml", "ablf", capsys, "--no-plot", "--duration", "20")
    fig = draw_runs(_runs(folder), "case2")
    fig.canvas.draw()
    log_ax = fig.axes[2]
    low, high = log_ax.get_ylim()
    assert np.log10(high / low) > MINOR_TICKS_MAX_DECADES  # the residual spans many decades
    # No ruler of 2-9 minor ticks: every decade in view has a tick (major or minor) and a label, nothing else.
    decades = np.arange(np.ceil(np.log10(low)), np.floor(np.log10(high)) + 1)
    ticked = np.concatenate([log_ax.yaxis.get_majorticklocs(), log_ax.yaxis.get_minorticklocs()])
    in_view = np.log10(ticked[(ticked >= low) & (ticked <= high)])
    assert np.array_equal(np.sort(in_view), decades)
    minor_labels = [tick.label1.get_text() for tick in log_ax.yaxis.get_minor_ticks()]
    assert len(log_ax.yaxis.get_minorticklocs()) < len(decades) and all(minor_labels)
    reference = LogFormatterSciNotation()  # matplotlib's own, on the same axis
    reference.set_axis(log_ax.yaxis)
    ticks = log_ax.yaxis.get_major_ticks()
    locations = log_ax.yaxis.get_majorticklocs()
    reference.set_locs(locations)
    labels = [tick.label1.get_text() for tick in ticks[: len(locations)]]
    assert [plain_log_label(reference(loc)) for loc in locations] == labels
    assert any(label.startswith("10⁻") for label in labels) and not any("$" in label for label in labels)

    # A narrow residual keeps matplotlib's minor ticks, labelled alike (2x10^-3 ...) in plain text.
    narrow = new_figure().subplots()
    narrow.semilogy([0.0, 1.0], [1.2e-3, 6e-3])
    _log_ticks(narrow)
    narrow.figure.canvas.draw()
    assert isinstance(narrow.yaxis.get_minor_locator(), LogLocator) and len(narrow.yaxis.get_minorticklocs()) > 4
    minor = [tick.label1.get_text() for tick in narrow.yaxis.get_minor_ticks()]
    assert any("×10⁻³" in label for label in minor) and not any("$" in label for label in minor)


def test_the_spines_left_out_of_the_layout_do_not_move_a_panel(tmp_path: Path, capsys) -> None:
    heavy = _heavy_scenario(tmp_path)
    runs = _runs(*(_simulate(tmp_path, heavy, law, capsys, "--no-plot") for law in ("ablf", "pid")))
    positions = []
    for every_spine in (False, True):
        figure = draw_runs(runs, "heavy")
        if every_spine:
            for ax in figure.axes:
                assert not ax.spines["left"].get_in_layout()
                for spine in ax.spines.values():
                    spine.set_in_layout(True)
        figure.get_layout_engine().execute(figure)
        positions.append([ax.get_position().bounds for ax in figure.axes])
    np.testing.assert_allclose(positions[0], positions[1], rtol=0, atol=1e-9)  # of the figure: 1e-6 px
