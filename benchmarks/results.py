"""The results file every benchmark writes: the machine, the date, the versions and the figures.

Each benchmark prints its JSON lines as before and, at the end, writes them all to
``docs/benchmarks/<name>.json`` (``--results PATH`` elsewhere, ``--results none`` not at all).
The docs' performance page renders those files (``docs/hooks/benchmarks.py``), so no figure
on it is pasted by hand.

    {"benchmark": "closed_loop", "date": "2026-...", "command": "python benchmarks/closed_loop.py ...",
     "machine": {"cpu": "...", "cores": 2, "platform": "..."}, "project_version": "0.1.0",
     "python": "3.11.2", "records": [{...}, ...]}
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = ROOT / "docs" / "benchmarks"


def add_results_argument(parser: argparse.ArgumentParser, name: str) -> None:
    """Add ``--results PATH`` (default ``docs/benchmarks/<name>.json``; ``none`` writes nothing)."""
    parser.add_argument(
        "--results", default=str(RESULTS_DIR / f"{name}.json"),
        help=f"write every record to this JSON file (default docs/benchmarks/{name}.json; 'none' skips it)",
    )  # fmt: skip


def cpu_model() -> str:
    """The CPU's model name, from /proc/cpuinfo where there is one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "usable_cores": usable, "platform": platform.platform()}


def project_version() -> str:
    try:
        return metadata.version("etcs-hil")
    except metadata.PackageNotFoundError:
        return "unknown"


def script_name() -> str:
    script = Path(sys.argv[0]).resolve()
    return script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else script.name


def options_of(args: argparse.Namespace) -> dict[str, Any]:
    """The benchmark's options as JSON values (what the figures depend on), without ``--results``."""
    return {k: v if isinstance(v, (int, float, str, bool, type(None))) else str(v)
            for k, v in vars(args).items() if k != "results"}  # fmt: skip


class Results:
    """Collects a benchmark's records: :meth:`emit` prints one as a JSON line, :meth:`write` saves them all."""

    def __init__(self, name: str, destination: str, options: dict[str, Any] | None = None) -> None:
        self.name = name
        self.destination = None if destination.lower() == "none" else Path(destination)
        self.options = options or {}
        self.records: list[dict[str, Any]] = []

    def emit(self, record: dict[str, Any], *, show: bool = True) -> None:
        self.records.append(record)
        if show:
            print(json.dumps(record), flush=True)

    def write(self) -> Path | None:
        if self.destination is None:
            return None
        document = {
            "benchmark": self.name,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(["python", script_name(), *sys.argv[1:]]),
            "options": self.options,
            "machine": machine(),
            "project_version": project_version(),
            "python": platform.python_version(),
            "records": self.records,
        }
        self.destination.parent.mkdir(parents=True, exist_ok=True)
        self.destination.write_text(json.dumps(document, indent=1) + "\n")
        print(f"results: {self.destination}", file=sys.stderr)
        return self.destination
