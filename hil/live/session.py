"""The live rig of one emulator run (``--control``): its Steering here, the LiveMonitor and the server in a child.

``etcs-emulator --control`` and ``etcs-hil run --control`` (and the pytest plugin's controlled
runs) share this: :func:`start_session` before the run, :meth:`LiveSession.emulator_options`
into ``run_emulator``, :meth:`LiveSession.report_part` into
report.json, :meth:`LiveSession.write_replay` for ``<out>/steering.yaml``, :meth:`LiveSession.close`
after it (however the run ended).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from dbc.mapping import BusMapping
    from emulator.scenario import Scenario
    from emulator.steering import Steering
    from hil.live.server import Limits
    from hil.live.sidecar import ChildRig


@dataclass
class LiveSession:
    """The Steering (in this process: the loop applies it) and the child serving the page and the API."""

    steering: Steering
    rig: ChildRig

    @property
    def url(self) -> str:
        return self.rig.url

    def emulator_options(self, captures_dir: Path | None,
                         progress: Callable[[int], None] | None = None) -> dict[str, Any]:  # fmt: skip
        """``run_emulator``'s (and ``run_virtual``'s) keyword arguments for this session.

        The steering, the captures folder, the forwarder as a listener of every frame the node
        sends and takes (at plant time in lock-step, as the bus log has them), and ``progress``
        (the caller's, or None) with the forwarder's :meth:`~hil.live.sidecar.FrameForwarder.idle`
        after it: the loop calls it just before it waits for a frame.
        """
        idle = self.rig.forwarder.idle

        def progress_and_idle(tick: int) -> None:
            if progress is not None:
                progress(tick)
            idle(tick)

        return {"steering": self.steering, "captures_dir": captures_dir,
                "extra_listeners": [self.rig.forwarder.on_message_received], "progress": progress_and_idle}  # fmt: skip

    def report_part(self) -> dict[str, Any]:
        """report.json's share of the steering (its record)."""
        from emulator.steering import steering_report

        return steering_report(self.steering)

    def write_replay(self, out_dir: Path, scenario_path: Path) -> Path:
        """``<out_dir>/steering.yaml``: the scenario that replays the steered run."""
        from emulator.steering import write_steering_yaml

        return write_steering_yaml(out_dir, scenario_path, self.steering)

    def close(self) -> None:
        """The last frames to the child, then the child's end (its server and monitor)."""
        self.rig.close()


def start_session(
    host: str,
    port: int,
    token: str | None,
    scenario: Scenario,
    clock: str,
    *,
    layout: BusMapping | None = None,
    late_share: float = 0.01,
    prog: str = "etcs-emulator",
    mode: str = "emulator",
    announce: bool = True,
    limits: Limits | None = None,
    paused: bool = False,
    rt_priority: int = 0,
) -> LiveSession:
    """Steering, monitor and server of one run; the URL said on stderr (``PROG: control API on URL``).

    The monitor and the server run in a child process (:mod:`hil.live.sidecar`: in this one they
    cost a 1 kHz real-time loop thousands of overruns); the child decodes with the packaged
    contract, as the emulator's commands speak it. ``paused`` (lock-step): the run waits before
    its first period until a client resumes or steps it. ``rt_priority``: the loop's SCHED_FIFO
    priority (0: none); the session's two threads in this process get one less.
    """
    from emulator.steering import Steering
    from hil.live.server import Limits
    from hil.live.sidecar import ChildConfig, serve_in_child

    steering = Steering(scenario, clock)
    if paused:
        if clock != "lockstep":  # the flags are checked before (etcs_common.cli.check_control_arguments)
            raise ValueError("start_session: only a lock-step run can start paused")
        steering.pause()
    info = {
        "mode": mode, "clock": clock, "scenario": scenario.name, "period_s": scenario.control_period_s,
        "duration_s": scenario.duration_s, "layout": layout.path.name if layout is not None else None,
    }  # fmt: skip
    config = ChildConfig(host, port, token, scenario, layout.path if layout is not None else None, late_share,
                         limits or Limits(), info)  # fmt: skip
    rig = serve_in_child(config, steering, priority=max(rt_priority - 1, 1) if rt_priority > 0 else 0)
    if announce:
        print(f"{prog}: control API on {rig.url}", file=sys.stderr, flush=True)
    return LiveSession(steering, rig)
