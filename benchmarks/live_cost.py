"""What the live rig costs the real-time loop: overruns at 1 kHz with and without the page and a client.

A script, not a test: the machines are shared and noisy, so both sides are measured in one
run, interleaved (plain, live, plain, live, ...), each a whole ``etcs-hil run --clock realtime``
process of ``--seconds`` of case 1 at 1 kHz (emulator and reference ECU in that process, as
``etcs-hil run`` does). A "live" run adds ``--control 127.0.0.1:0`` (the Steering, a LiveMonitor
of every frame and the HTTP/WebSocket server in the run's process) and, for as long as it runs,
three clients in this process: the page open in Debian's headless Chromium (its plots drawing
from the stream), a WebSocket client reading ``/api/stream`` at 30 pushes a second, and a poller
of ``GET /api/state`` at 10 Hz. The clock's own figures come from each run's report.json:
overruns (a period whose work ended after the next deadline), resyncs, and the wake-up lateness
p50/p99/max.

Noise: the spread of the plain runs among themselves. Each configuration's summary line says
whether the live runs' mean overruns lie within the plain runs' range widened by that spread.
The configurations: which clients (the page in Chromium with the stream and the poller; only
the stream and the poller; none, ``--control`` alone) and the runs' ``--rt-priority`` (0, or
SCHED_FIFO 50: a browser on the same two cores otherwise takes the loop's CPU).

    python benchmarks/live_cost.py --seconds 8 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import urllib.request
from pathlib import Path
from statistics import mean
from typing import Any

from results import Results, add_results_argument, options_of

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests" / "browser"))

URL_LINE = re.compile(r"control API on (http://\S+)")


class Clients:
    """The page in headless Chromium, a WebSocket reader and a state poller, against ``url``, until stop()."""

    def __init__(self, url: str, page: bool) -> None:
        self.url = url
        self._stop = threading.Event()
        self.counts = {"stream_messages": 0, "state_polls": 0}
        self._threads = [threading.Thread(target=self._stream, daemon=True),
                         threading.Thread(target=self._poll, daemon=True)]  # fmt: skip
        self.browser = None
        if page:
            from browser import start_browser

            self.browser = start_browser()
            self.browser.get(url)
        for thread in self._threads:
            thread.start()

    def _stream(self) -> None:
        import asyncio

        import aiohttp

        async def read() -> None:
            async with aiohttp.ClientSession() as session, session.ws_connect(f"{self.url}api/stream?hz=30") as ws:
                while not self._stop.is_set():
                    try:
                        message = await ws.receive(timeout=0.5)
                    except asyncio.TimeoutError:
                        continue
                    if message.type != aiohttp.WSMsgType.TEXT:
                        return
                    self.counts["stream_messages"] += 1

        try:
            asyncio.run(read())
        except Exception:  # the run ended under it: the server went away
            return

    def _poll(self) -> None:
        while not self._stop.wait(0.1):
            try:
                with urllib.request.urlopen(f"{self.url}api/state", timeout=2) as answer:
                    json.loads(answer.read())
                self.counts["state_polls"] += 1
            except Exception:
                return

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        drawn = [0, 0.0]
        if self.browser is not None:
            drawn = self.browser.execute_script("return [document.body.dataset.redraws, document.body.dataset.plotEnd]")
            self.browser.quit()
        for thread in self._threads:
            thread.join(timeout=5)
        return {**self.counts, "page_redraws": int(drawn[0] or 0), "page_plot_end_s": float(drawn[1] or 0.0)}


def one_run(seconds: float, live: bool, work: Path, *, clients: str, rt_priority: int) -> dict[str, Any]:
    out = Path(tempfile.mkdtemp(dir=work))
    argv = [sys.executable, "-m", "hil.cli", "run", str(ROOT / "scenarios" / "case1.yaml"), "--clock", "realtime",
            "--duration", str(seconds), "--out", str(out / "run"), "--no-plot", "--quiet",
            "--rt-priority", str(rt_priority)]  # fmt: skip
    if live:
        argv += ["--control", "127.0.0.1:0"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    clients_kind = clients
    clients = None
    extra: dict[str, Any] = {"clients": clients_kind if live else "none", "rt_priority": rt_priority}
    if live:
        assert proc.stderr is not None
        for line in proc.stderr:
            match = URL_LINE.search(line)
            if match:
                if clients_kind != "none":
                    clients = Clients(match.group(1).rstrip("/") + "/", page=clients_kind == "page")
                break
    proc.wait(timeout=seconds * 10 + 120)
    if clients is not None:
        extra = clients.stop()
    report = json.loads((out / "run" / "report.json").read_text())
    clock = report["clock"]
    return {
        "name": "live_cost", "mode": "live" if live else "plain", "seconds": seconds, "exit_code": proc.returncode,
        "periods": clock["periods"], "overruns": clock["overruns"], "resyncs": clock["resyncs"],
        "lateness_p50_us": clock["period_error_p50_us"], "lateness_p99_us": clock["period_error_p99_us"],
        "lateness_max_us": clock["period_error_max_us"], **extra,
    }  # fmt: skip


def parse_configs(text: str) -> list[tuple[str, int]]:
    """``CLIENTS:PRIORITY,...`` (e.g. ``page:0,page:50``) as pairs."""
    configs = []
    for item in text.split(","):
        clients, _, priority = item.partition(":")
        if clients not in ("page", "api", "none"):
            raise argparse.ArgumentTypeError(f"expected page, api or none before ':', but got {clients!r}")
        configs.append((clients, int(priority or 0)))
    return configs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="plant seconds per run (default 8)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per mode and configuration, interleaved")
    parser.add_argument(
        "--configs", type=parse_configs, default=parse_configs("none:0,page:0,none:50,api:50,page:50"),
        help="CLIENTS:RT_PRIORITY pairs to measure, each plain against live: CLIENTS is page (the page in "
        "Chromium, the stream and the poller), api (the stream and the poller) or none (--control alone); "
        "RT_PRIORITY the runs' --rt-priority (0: none). Default none:0,page:0,none:50,api:50,page:50",
    )  # fmt: skip
    add_results_argument(parser, "live_cost")
    args = parser.parse_args()
    results = Results("live_cost", args.results, options_of(args))
    with tempfile.TemporaryDirectory(prefix="etcs-live-cost-") as work:
        for clients, priority in args.configs:
            runs: dict[str, list[dict[str, Any]]] = {"plain": [], "live": []}
            for _ in range(args.repeats):
                for live in (False, True):
                    record = one_run(args.seconds, live, Path(work), clients=clients, rt_priority=priority)
                    runs[record["mode"]].append(record)
                    results.emit(record)
            plain = [r["overruns"] for r in runs["plain"]]
            live_overruns = [r["overruns"] for r in runs["live"]]
            spread = max(plain) - min(plain)
            results.emit({
                "name": "live_cost_summary", "clients": clients, "rt_priority": priority,
                "periods_per_run": runs["plain"][0]["periods"], "plain_overruns": plain,
                "live_overruns": live_overruns, "noise_spread": spread,
                "plain_p99_us": [r["lateness_p99_us"] for r in runs["plain"]],
                "live_p99_us": [r["lateness_p99_us"] for r in runs["live"]],
                "within_noise": min(plain) - spread <= mean(live_overruns) <= max(plain) + spread,
            })  # fmt: skip
    results.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
