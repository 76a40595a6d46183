"""A controller killed mid-run: the command timeout takes the throttle to limp-home; a new one recovers it.

Why: the first fault a real ECU shows on a bench is dying (a crash, a reflash, a cable).
The ETB must then stop driving the motor within its command timeout (three periods
here: see ``tests/vm/scenarios/case1_rt25.yaml``), let the return spring take the plate to the limp-home angle,
flag CommandTimeout, and track again as soon as a controller speaks again, without a
restart. Every step is awaited on the bus (the watcher's statuses), never slept for.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import numpy as np
from canproc import BUS_ARGS, IN_VM_ONLY, Proc, start_long_realtime_emulator, start_node
from loops import VM_SCENARIOS, command_silences_s, long_enough_for_a_timeout
from rig import StatusWatcher

from dbc.contract import Contract
from emulator.scenario import load_scenario
from emulator.trace import Trace
from hil.results.verdict import true_runs

pytestmark = IN_VM_ONLY

SCENARIO = VM_SCENARIOS / "case1_rt25.yaml"
#: "At limp-home": within this of the spring's rest angle, and nearly still (the
#: preload's sign term keeps the plate chattering by about a milliradian there).
LIMP_HOME_TOLERANCE_RAD = 0.002
STILL_RAD_S = 0.5


def test_killed_controller_gives_limp_home_and_a_new_one_recovers(
    work: Path, contract: Contract, figures: dict[str, Any]
) -> None:
    scenario = load_scenario(SCENARIO)
    target = scenario.phases[-1].target_rad  # after the scenario's opening hold
    band = scenario.metrics.settling_band_fraction * target
    limp_home = scenario.plant.params.limp_home_angle_rad
    out = work / "timeout"
    out.mkdir()

    def controller(name: str) -> Proc:
        return start_node(
            "controller", [str(SCENARIO), *BUS_ARGS, "--report", str(out / f"{name}.json")], out / f"{name}.out",
            name=name,
        )  # fmt: skip

    def tracking(s: Any) -> bool:
        return abs(s["ThrottleAngle"] - target) < band and s["CommandTimeout"] == 0

    def at_limp_home(s: Any) -> bool:
        return abs(s["ThrottleAngle"] - limp_home) < LIMP_HOME_TOLERANCE_RAD and abs(s["AngularRate"]) < STILL_RAD_S

    with StatusWatcher(contract) as watcher:
        first = controller("controller-a")
        emulator = start_long_realtime_emulator(SCENARIO, out)
        second: Proc | None = None
        try:
            watcher.wait_for_run(tracking, count=10, within=250, what="tracking with the first controller")
            first.signal(signal.SIGKILL)
            killed_rc = first.wait()
            killed_at = len(watcher.seen)
            watcher.wait_for(lambda s: s["CommandTimeout"] == 1, within=10, what="CommandTimeout after the kill")
            timeout_after = len(watcher.seen) - killed_at
            watcher.wait_for_run(at_limp_home, count=5, within=250, what="the plate at limp-home")
            second = controller("controller-b")
            restarted_at = len(watcher.seen)
            watcher.wait_for(lambda s: s["CommandTimeout"] == 0, within=500, what="commands again")
            watcher.wait_for_run(tracking, count=10, within=250, what="tracking with the second controller")
            recovered_after = len(watcher.seen) - restarted_at
            assert emulator.stop() == 143, emulator.details()  # SIGTERM: files written, exit 143
            assert second.stop() == 143, second.details()
        finally:
            for proc in (first, second, emulator):
                if proc is not None:
                    proc.kill()

    assert killed_rc == -signal.SIGKILL
    trace = Trace.read_csv(out / "emulator" / "trace.csv")
    timeout = trace["command_timeout"] > 0
    stretches = true_runs(timeout)
    assert stretches and stretches[0][0] > 0, f"expected CommandTimeout after the start, got rows {stretches}"
    # The kill's stretch is the long one. Any other needs a silence of a living controller
    # long enough to explain it (the VM stalls its processes now and then: see
    # loops.long_enough_for_a_timeout); the longest silence on the bus is the kill's.
    silences = sorted(command_silences_s(out / "emulator" / "bus.log", contract))[:-1]
    starving = [gap for gap in silences if long_enough_for_a_timeout(gap, scenario)]
    assert len(stretches) - 1 <= len(starving), f"CommandTimeout at rows {stretches}, controller silences {starving} s"
    start, end = max(stretches, key=lambda ab: ab[1] - ab[0])
    end -= 1  # the stretch's last row
    # A row's flag and its u_applied are both its period's last sub-step's (emulator.model.period).
    outage = slice(start, end + 1)
    assert np.all(trace["u_applied"][outage] == 0.0), "a voltage was applied during the timeout"
    settled = trace["theta"][end - 4 : end + 1]
    assert np.all(np.abs(settled - limp_home) < LIMP_HOME_TOLERANCE_RAD), settled
    assert np.all(np.abs(trace["theta"][-10:] - target) < band), trace["theta"][-10:]

    report = json.loads((out / "emulator" / "report.json").read_text())
    received = report["bus"]["emulator_receive"]
    # The new controller's counters start again at 0: if that equals the dead one's
    # last counter, its first frame of each message is (rightly) stale.
    for reason, count in received["rejected"].items():
        assert reason.endswith(":stale_counter") and count == 1, received
    figures["timeout_recovery"] = {
        "statuses_from_kill_to_timeout_flag": timeout_after,
        "statuses_from_restart_to_tracking": recovered_after,
        "timeout_rows": int(timeout.sum()),
        "timeout_stretches": len(stretches),
        "rejected": received["rejected"],
        "lost_frames": received["lost_frames"],
    }
