"""The live page in a real browser (Debian's headless Chromium): it follows a run, and its buttons steer it.

Two pages, each against a real run of ours in a process of its own:

* ``etcs-hil run --clock realtime --control``: the page the run serves itself. Its plots
  must move on while the run goes on (what they drew last ends later and later), and the
  fault panel's button must inject the fault: the page then shows it from ETC_FaultStatus
  (decoded by the run's own monitor), and after Ctrl-C the bus log's ETC_FaultStatus and the
  trace's ``faults_active`` carry its bit, and report.json's steering record the request.
* ``etcs-hil monitor --control URL`` watching a lock-step ``etcs-emulator --control`` and
  ``etcs-controller`` on ``udp_multicast``: a passive third node whose page forwards its
  buttons to the emulator. Its step button runs the paused loop, and the plot follows.

Nothing here is timed: every wait is for something to appear, with a generous deadline.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import start_browser
from conftest import ROOT, console

from dbc.contract import load_contract
from emulator.faults import KINDS
from emulator.trace import Trace
from hil.logs.decode import decode_log

pytestmark = pytest.mark.browser

DEADLINE_S = 90.0
URL_LINE = re.compile(r"(?:control API|the live page) on (http://[0-9.:]+)")
FAULT = "supply_sag"
FAULT_BIT = 1 << (KINDS[FAULT].code - 1)


def wait_for(what: str, check: Callable[[], Any], timeout_s: float = DEADLINE_S) -> Any:
    """``check()``'s first truthy answer; fail naming ``what`` after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while True:
        answer = check()
        if answer:
            return answer
        if time.monotonic() > end:
            pytest.fail(f"waited {timeout_s:g} s for {what}")
        time.sleep(0.1)


class Node:
    """A process of ours, its stderr read on a thread as it comes (so a full pipe never holds it, and a
    failure can say what it last said)."""

    def __init__(self, argv: list[str]) -> None:
        self.name = Path(argv[0]).name if argv[0] != sys.executable else argv[2]
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def said(self) -> str:
        return " | ".join(self.lines[-8:]) or "nothing"

    def url(self) -> str:
        """The URL it prints on stderr as it starts serving."""

        def printed() -> str | None:
            exited = self.proc.poll() is not None
            if exited:
                self._reader.join(timeout=10)  # what it wrote before it exited is all read
            match = next((m for line in list(self.lines) if (m := URL_LINE.search(line))), None)
            if match is None and exited:
                pytest.fail(f"{self.name} exited {self.proc.returncode} without a URL; its stderr: {self.said()}")
            return match.group(1) if match else None

        return str(wait_for(f"{self.name}'s URL on stderr", printed))

    def send_signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def exit_code(self, timeout_s: float = DEADLINE_S) -> int:
        """Its exit status, once it has exited; fail naming what it last said if it has not in ``timeout_s``."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} still running after {timeout_s:g} s; its stderr ended: {self.said()}")


@contextlib.contextmanager
def started(argv: list[str]) -> Iterator[Node]:
    node = Node(argv)
    try:
        yield node
    finally:
        if node.proc.poll() is None:
            node.proc.kill()
        node.proc.wait(timeout=30)


@contextlib.contextmanager
def browser(tmp_path: Path) -> Iterator[Any]:
    driver = start_browser(tmp_path / "profile")
    try:
        yield driver
    finally:
        driver.quit()


def drawn(driver: Any) -> tuple[int, float]:
    """The page's redraws and the last time it plotted (the page's data-* attributes)."""
    redraws, end = driver.execute_script("return [document.body.dataset.redraws, document.body.dataset.plotEnd]")
    return int(redraws or 0), float(end or 0.0)


def text(driver: Any, element_id: str) -> str:
    return str(driver.find_element("id", element_id).text)


def inject_by_button(driver: Any, kind: str, value: str) -> None:
    """Choose the fault kind and its parameter in the control panel, and press Inject."""
    from selenium.webdriver.support.ui import Select

    wait_for("the control panel", lambda: driver.find_element("id", "control").is_displayed())
    Select(driver.find_element("id", "fault-kind")).select_by_value(kind)
    field = driver.find_element("id", "fault-param")
    field.clear()
    field.send_keys(value)
    driver.find_element("id", "fault-inject").click()
    wait_for("the API's answer on the page", lambda: "queued" in text(driver, "control-result"))


def test_the_runs_own_page_follows_it_and_its_fault_button_injects_the_fault(tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = [console("etcs-hil"), "run", str(ROOT / "scenarios" / "case1.yaml"), "--clock", "realtime",
            "--duration", "120", "--control", "127.0.0.1:0", "--out", str(out), "--no-plot", "--quiet"]  # fmt: skip
    with started(argv) as run, browser(tmp_path) as driver:
        driver.get(run.url() + "/")
        wait_for("the first plot", lambda: drawn(driver)[1] > 0.2)
        redraws, end = drawn(driver)
        # The run goes on, and so does the plot: later rows drawn, by more redraws.
        wait_for("the plot to move on", lambda: drawn(driver)[0] > redraws and drawn(driver)[1] > end + 0.5)
        inject_by_button(driver, FAULT, "6")
        # The page shows it from ETC_FaultStatus, which the run's monitor decoded.
        wait_for(f"{FAULT} in the page's fault panel", lambda: FAULT in text(driver, "faults"))
        run.send_signal(signal.SIGINT)
        assert run.exit_code() == 130
    report = json.loads((out / "report.json").read_text())
    requests = [entry for entry in report["steering"] if entry["action"] == "fault"]
    assert len(requests) == 1 and requests[0]["fault"]["kind"] == FAULT, report["steering"]
    assert requests[0]["fault"]["supply_voltage_v"] == 6.0, requests
    decoded = decode_log(out / "bus.log", load_contract())
    mask = decoded.messages["ETC_FaultStatus"].signals["ActiveFaults"].astype(np.int64)
    assert np.any(mask & FAULT_BIT), "ETC_FaultStatus never carried the fault's bit"
    trace = Trace.read_csv(out / "trace.csv")
    active = (trace["faults_active"].astype(np.int64) & FAULT_BIT) > 0
    assert active.any() and not active[0], "faults_active: the fault is not in the trace, or was there from the start"


def paused_lockstep(out: Path, duration_s: float, *flags: str) -> tuple[list[str], list[str], list[str]]:
    """A private udp_multicast bus's flags, and on it a paused lock-step case 1 emulator with its
    control API (writing ``out``) and the reference controller: their command lines."""
    from etcs_common.cli import private_multicast_group

    group, port = private_multicast_group()
    bus = ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]
    scenario = str(ROOT / "scenarios" / "case1.yaml")
    emulator = [sys.executable, "-m", "hil.commands.emulator", scenario, *bus, "--clock", "lockstep",
                "--duration", f"{duration_s:g}", "--control", "127.0.0.1:0", "--control-paused", "--out", str(out),
                "--quiet", *flags]  # fmt: skip
    controller = [console("etcs-controller"), scenario, *bus, "--idle-timeout", "120"]
    return bus, emulator, controller


#: Page script: hold every step request this long before it goes (a slow network or a busy rig).
SLOW_STEP_JS = """
const sent = window.fetch;
window.fetch = (path, init) => String(path).endsWith("/api/simulation/step")
  ? new Promise((go) => setTimeout(go, 1500)).then(() => sent(path, init))
  : sent(path, init);
"""


def test_the_panel_sends_its_requests_in_the_order_clicked(tmp_path: Path) -> None:
    """Step, then Resume at once, while the step's request is slow: the run steps, then runs to its end.

    A browser sends concurrent requests on connections of their own; had the page not waited
    for each answer, the rig would have resumed first and then stepped, and the run would have
    stayed paused after its steps (what most likely kept a CI run's emulator from ending, until
    it was killed 90 s after its resume: the monitor's page test did not wait for its second
    step's answer before it resumed).
    """
    _, emulator, controller = paused_lockstep(tmp_path / "emu", 1.0, "--no-plot")
    with started(controller), started(emulator) as emu, browser(tmp_path) as driver:
        driver.get(emu.url() + "/")
        wait_for("the control panel", lambda: driver.find_element("id", "control").is_displayed())
        driver.execute_script(SLOW_STEP_JS)
        field = driver.find_element("id", "step-periods")
        field.clear()
        field.send_keys("50")
        driver.find_element("id", "sim-step").click()
        driver.find_element("id", "sim-resume").click()
        assert emu.exit_code() == 0
    report = json.loads((tmp_path / "emu" / "report.json").read_text())
    actions = [entry["action"] for entry in report["steering"]]
    assert actions == ["pause", "step", "resume"], report["steering"]


def test_the_monitors_page_steps_a_paused_emulator_through_its_control_url(tmp_path: Path) -> None:
    bus, emulator, controller = paused_lockstep(tmp_path / "emu", 3.0)
    with started(controller), started(emulator) as emu:
        control_url = emu.url()
        monitor = [console("etcs-hil"), "monitor", *bus, "--port", "0", "--control", control_url,
                   "--out", str(tmp_path / "monitor")]  # fmt: skip
        with started(monitor) as mon, browser(tmp_path) as driver:
            driver.get(mon.url() + "/")
            wait_for("the control panel", lambda: driver.find_element("id", "control").is_displayed())
            for periods in (300, 600):
                before = drawn(driver)[1]
                field = driver.find_element("id", "step-periods")
                field.clear()
                field.send_keys(str(periods))
                driver.find_element("id", "sim-step").click()
                # The emulator runs the periods, the monitor sees their frames, the page plots them.
                wait_for(f"the plot past {before:.2f} s", lambda before=before: drawn(driver)[1] > before + 0.1)
            inject_by_button(driver, FAULT, "6")
            driver.find_element("id", "sim-resume").click()
            wait_for(f"{FAULT} in the monitor's fault panel", lambda: FAULT in text(driver, "faults"))
            assert emu.exit_code() == 0
            mon.send_signal(signal.SIGINT)
            assert mon.exit_code() == 130
    report = json.loads((tmp_path / "emu" / "report.json").read_text())
    actions = [entry["action"] for entry in report["steering"]]
    # The fault takes effect at the start of the next period, the resume at once: either may be recorded first.
    assert actions[:3] == ["pause", "step", "step"] and sorted(actions[3:]) == ["fault", "resume"], actions
    watched = json.loads((tmp_path / "monitor" / "report.json").read_text())
    # Every status the emulator sent, unless UDP lost some on the way to the monitor (then counted).
    assert watched["rows"] == report["rows"] or watched["receive"]["lost_frames"] > 0, (watched["rows"], report["rows"])
