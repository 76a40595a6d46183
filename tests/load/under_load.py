#!/usr/bin/env python3
"""Run pytest beside a CPU hog that keeps every core busy; exit with pytest's exit code.

Why: the suite must hold on a loaded CI machine (issue 6), so CI proves it by running
the non-VM tests once with every core taken by busy processes at the same priority as
the tests. Usage: ``python tests/load/under_load.py [PYTEST ARGS...]`` (default
``-m 'not vm'``). The hogs are plain Python busy loops, one per core (``UNDER_LOAD_HOGS_PER_CORE``
sets more), so nothing needs
installing; they are killed whatever happens to pytest.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

HOG = "import signal, sys; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\nwhile True: pass"


def main(argv: list[str]) -> int:
    pytest_args = argv or ["-m", "not vm"]
    cores = os.cpu_count() or 2
    per_core = int(os.environ.get("UNDER_LOAD_HOGS_PER_CORE", "1"))
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(cores * per_core)]
    started = time.monotonic()
    try:
        print(f"under_load: {len(hogs)} busy processes on {cores} cores; pytest {' '.join(pytest_args)}", flush=True)
        rc = subprocess.call([sys.executable, "-m", "pytest", *pytest_args])
    finally:
        for hog in hogs:
            hog.send_signal(signal.SIGTERM)
        for hog in hogs:
            try:
                hog.wait(timeout=5)
            except subprocess.TimeoutExpired:
                hog.kill()
    alive = sum(hog.returncode is None for hog in hogs)
    print(
        f"under_load: pytest exited {rc} after {time.monotonic() - started:.1f} s beside {len(hogs)} hogs"
        f" ({alive} still alive)",
        flush=True,
    )
    return rc


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
