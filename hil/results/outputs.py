"""Writing a run's files (trace.csv, report.json, plot.png) the same way for every mode."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from emulator.scenario import Scenario
from emulator.trace import Trace
from etcs_common.cli import received_signal
from etcs_common.errors import EXIT_FAILED
from hil.results.metrics import compute_metrics
from hil.results.tables import write_json
from hil.results.verdict import Check, judge

if TYPE_CHECKING:
    from emulator.faults import FaultLogEntry
    from emulator.trace import TraceStream
    from etcs_common.errors import Abort

#: What a run may write into its output folder (checked writable before the run starts).
OUTPUT_FILES = ("trace.csv", "trace.parquet", "report.json", "plot.png", "bus.log")


def build_report(
    trace: Trace,
    scenario: Scenario,
    *,
    mode: str,
    law: str,
    completed: bool,
    aborted: str | None = None,
    faults: Sequence[FaultLogEntry] | None = None,
    extra: dict[str, Any] | None = None,
    checks: Sequence[Check] = (),
    fail_on: Sequence[str] = (),
    source: Path | None = None,
    undriven: Any = None,
) -> dict[str, Any]:
    """The report; ``completed`` False (a signal, an abort) says so at the top, with where the data ends.

    ``source``: the scenario file the run was given, for the report's ``provenance``.
    ``undriven``: the rows the bound checks leave out (:func:`hil.results.conformance.undriven_rows`).

    ``faults``: the emulator's fault log; None where no emulator ran (``simulate`` injects no
    faults, so the scenario's are listed as not applied). The verdict (:mod:`hil.results.verdict`)
    comes first: the bounds, the command timeouts, ``checks`` of the caller, and whether the
    run reached its end (a run stopped early never passes).
    """
    t = trace["t"]
    if completed:
        ended = Check("completed", True, "the run reached the end of its scenario", gating=True)
    else:
        why = aborted or (f"stopped by {received_signal()}" if received_signal() else "stopped early")
        data_end = f"t = {float(t[-1]):.3f} s" if len(t) else "t = 0"
        ended = Check(
            "completed", False, f"the run stopped at {data_end} of {scenario.duration_s:g} s: {why}", gating=True
        )
    verdict = judge(trace, scenario.control_period_s, extra=[ended, *checks], fail_on=fail_on, undriven=undriven)
    report: dict[str, Any] = {
        **verdict.as_dict(),
        "scenario": scenario.name,
        "mode": mode,
        "controller": law,
        "completed": completed,
        "aborted": aborted,
        "stopped_by": received_signal(),
        "data_end_s": float(t[-1]) if len(t) else None,
        "rows": len(trace),
        "plant_profile": scenario.plant.profile,
        "realism": {
            "supply_saturation": scenario.plant.realism.supply_saturation,
            "supply_voltage_v": scenario.plant.realism.supply_voltage_v,
            "end_stops": scenario.plant.realism.end_stops,
            "stiction": scenario.plant.realism.stiction,
        },
        "control_period_s": scenario.control_period_s,
        "substeps": scenario.substeps,
        "metrics": compute_metrics(trace, scenario),
    }
    if trace.marks:  # the run's event marks (a scenario's events:, the control API's); extra may add "steering"
        report["events"] = [mark.as_dict() for mark in trace.marks]
    report.update(extra or {})
    if source is not None:
        report["provenance"] = provenance(source)
    report["faults"] = (
        [entry.as_dict() for entry in faults]
        if faults is not None
        else [{"kind": f.kind, "target": f.target or None, "applied": False, "reason": f"{mode} injects no faults"}
              for f in scenario.faults]
    )  # fmt: skip
    return report


def write_outputs(
    out_dir: Path, trace: Trace, report: dict[str, Any], *, plot_png: bool = True, bus_log: Path | None = None,
    trace_format: str = "csv", trace_stream: TraceStream | None = None,
) -> dict[str, str]:  # fmt: skip
    """trace.csv (or trace.parquet, ``trace_format``), report.json and plot.png; returns them by kind.

    The trace is written in a thread of its own (:class:`emulator.trace.TraceStream`) while report.json
    and the figure are (pyarrow's formatter lets go of the interpreter lock); every file is placed
    whole, the trace last, also when report.json or the figure failed. ``trace_stream``: the trace
    file already being written while the run computed it (in ``out_dir``, in ``trace_format``): it is
    finished instead of begun.
    """
    from emulator.trace import TraceStream

    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"trace": out_dir / f"trace.{trace_format}", "report": out_dir / "report.json"}
    if plot_png:
        files["plot"] = out_dir / "plot.png"
    stream = trace_stream or TraceStream(out_dir, trace_format, len(trace), trace.marks)
    stream.end(trace)
    try:
        report["files"] = {k: str(v) for k, v in files.items()}
        if bus_log is not None and bus_log.exists():
            report["files"]["bus_log"] = str(bus_log)
        write_json(files["report"], report)
        if plot_png:
            from hil.results.figure import PlottedRun, plot_runs, title_of

            plot_runs([PlottedRun(report["controller"].upper(), trace, report)], files["plot"], title_of([report]))
    finally:
        stream.place()  # the trace is kept whatever failed after it (a failed write of its own removes it)
    return report["files"]


def log_path_of(args: Any, out_dir: Path | None) -> Path | None:
    """The bus log a run writes: ``--log FILE`` (its suffix picks the format), else ``bus.log`` in the output folder."""
    path: Path | None = args.log if args.log is not None else (out_dir / "bus.log" if out_dir is not None else None)
    return checked_log_path(path, flag="--log") if path is not None else None


def checked_log_path(path: Path, *, flag: str) -> Path:
    """A log to write: a suffix python-can writes, and a folder that takes it (one ConfigError line, else)."""
    from emulator.runner import log_format_problem
    from etcs_common.cli import prepare_out_file
    from etcs_common.config import shorten_path
    from etcs_common.errors import ConfigError

    problem = log_format_problem(path)
    if problem is not None:
        raise ConfigError([f"{flag} {shorten_path(path)}: {problem}"])
    return prepare_out_file(path, flag=flag)


def end_of_run(
    prog: str, trace: Trace, duration_s: float, abort: Abort | None, *, written: bool,
    foreign_frames: dict[str, int] | None = None, verdict_passed: bool = True,
) -> int:  # fmt: skip
    """The stderr line of a run that did not reach its end, and the exit code (0: run_cli makes a signal 130/143).

    The exit code: the abort's, else 0 after a signal (run_cli makes it 130/143), else 1 when
    the verdict failed (a bound was violated, or a check asked for with ``--fail-on``).

    ``foreign_frames``: valid frames of the emulator's own messages that another node sent,
    too few to prove a second rig (it may have stopped first, having seen ours): said, not
    kept quiet.
    """
    end = f"t = {trace['t'][-1]:.3f} s of {duration_s:g} s" if len(trace) else "t = 0"
    if written:
        end += "; everything up to there is written"
    if abort is not None:
        from etcs_common.cli import MAX_ERROR_LINE_CHARS, fit_error_line

        head, tail = f"{prog}: error: ", f" (stopped at {end})"
        reason = fit_error_line([abort.reason], MAX_ERROR_LINE_CHARS - len(head) - len(tail))  # one line, whatever
        print(head + reason + tail, file=sys.stderr)
        return abort.exit_code
    if foreign_frames:
        counts = ", ".join(f"{n} {name}" for name, n in sorted(foreign_frames.items()))
        print(f"{prog}: warning: another node sent {counts} frames with this emulator's IDs and valid CRCs "
              "(a second rig on the channel that stopped first?)", file=sys.stderr)  # fmt: skip
    signal_name = received_signal()
    if signal_name is not None:
        print(f"{prog}: stopped by {signal_name} at {end}", file=sys.stderr)
        return 0
    return 0 if verdict_passed else EXIT_FAILED


def provenance(path: Path) -> dict[str, Any]:
    """What a report was made from and with: versions, the input (a scenario, a log) and its SHA-256, the time (UTC).

    For a scenario the input is the file named on the command line (a ``base:`` it extends is
    part of what it means, but only the named file is hashed).
    """
    import datetime
    from importlib import metadata

    from etcs_common.files import file_sha256  # not hil.logs.decode's: it would load the DBC's codec into simulate

    def version(package: str) -> str | None:
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return None

    return {
        "etcs_hil": version("etcs-hil"),
        "python_can": version("python-can"),
        "cantools": version("cantools"),
        "numpy": version("numpy"),
        "input": str(path.resolve()),
        "input_bytes": path.stat().st_size,
        "input_sha256": file_sha256(path),
        "report_time_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
