"""Debian's Chromium, headless, driven by Selenium through Debian's ChromeDriver: the live page's browser.

No browser can be downloaded on the machines this project is tested on (a test tool's own
browser download fails there), so the browser is the distribution's: ``apt-get install
chromium chromium-driver`` (``/usr/bin/chromium``, ``/usr/bin/chromedriver``), which
``python tests/browser/browser.py --prepare`` does when they are missing and this runs as
root with apt (``.ci/run`` calls it up front, so a failure there is reported on its own).
Selenium is pointed at both binaries, so its own driver manager never runs.

The flags: headless, no sandbox (root in a container or CI), no GPU, and no background
networking, component updates or sync: on a closed network those only fill the log with
refused connections and slow the start.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
DEBIAN_PACKAGES = ("chromium", "chromium-driver")
CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-quic",
    "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--window-size=1400,1000",
)  # fmt: skip


def missing() -> list[str]:
    """What of the browser is not installed (empty: ready)."""
    return [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.is_file()]


def prepare() -> None:
    """Install Debian's chromium and chromium-driver when missing (root and apt only); raise if that fails."""
    if not missing():
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        needed = " ".join(DEBIAN_PACKAGES)
        raise RuntimeError(f"the browser tests need {', '.join(missing())}: apt-get install {needed}")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    subprocess.run(["apt-get", "install", "-y", "-qq", *DEBIAN_PACKAGES], check=True, env=env, timeout=900)
    if missing():
        raise RuntimeError(f"apt-get installed {' '.join(DEBIAN_PACKAGES)}, but {', '.join(missing())} is missing")


def start_browser(profile_dir: Path | None = None) -> Any:
    """A headless Chromium under Selenium (the caller quits it); a fresh, empty profile each time."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    prepare()
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile_dir or tempfile.mkdtemp(prefix='etcs-chromium-')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(options=options, service=Service(executable_path=str(CHROMEDRIVER)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prepare", action="store_true", help="install the browser when missing")
    args = parser.parse_args(argv)
    if args.prepare:
        prepare()
        print(f"[browser] ready: {CHROMIUM}, {CHROMEDRIVER}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
