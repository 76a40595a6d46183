"""Writing a run's files (trace.csv, report.json, plot.png) the same way for every mode."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from emulator.scenario import Scenario
from emulator.trace import Trace
from hil.metrics import compute_metrics
from hil.report import plot, write_json


def build_report(
    trace: Trace, scenario: Scenario, *, mode: str, law: str, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "mode": mode,
        "controller": law,
        "plant_profile": scenario.plant.profile,
        "realism": {
            "supply_saturation": scenario.plant.realism.supply_saturation,
            "end_stops": scenario.plant.realism.end_stops,
            "stiction": scenario.plant.realism.stiction,
        },
        "control_period_s": scenario.control_period_s,
        "substeps": scenario.substeps,
        "metrics": compute_metrics(trace, scenario),
    }
    report.update(extra or {})
    return report


def write_outputs(out_dir: Path, trace: Trace, report: dict[str, Any], *, plot_png: bool = True) -> dict[str, str]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"trace": out_dir / "trace.csv", "report": out_dir / "report.json"}
    if plot_png:
        files["plot"] = out_dir / "plot.png"
    trace.write_csv(files["trace"])
    report["files"] = {k: str(v) for k, v in files.items()}
    if (out_dir / "bus.log").exists() and report.get("mode") != "simulate":
        report["files"]["bus_log"] = str(out_dir / "bus.log")
    write_json(files["report"], report)
    title = f"{report['scenario']}: {report['controller'].upper()} ({report['mode']}, {report['plant_profile']} plant)"
    if plot_png:
        plot(trace, files["plot"], title)
    return report["files"]
