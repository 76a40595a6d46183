"""The live rig of one emulator run (``--control``): its Steering, a LiveMonitor of its frames, and the server.

``etcs-emulator --control`` and ``etcs-hil run --control`` (and the pytest plugin's controlled
runs) share this: :func:`start_session` before the run, :attr:`LiveSession.listeners` and
:attr:`LiveSession.steering` into ``run_emulator``, :meth:`LiveSession.report_part` into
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
    import can

    from dbc.contract import Contract
    from dbc.mapping import BusMapping
    from emulator.scenario import Scenario
    from emulator.steering import Steering
    from hil.live.monitor import LiveMonitor
    from hil.live.server import Limits, LiveServer


@dataclass
class LiveSession:
    steering: Steering
    monitor: LiveMonitor
    server: LiveServer

    @property
    def url(self) -> str:
        return self.server.url

    @property
    def listeners(self) -> list[Callable[[can.Message], None]]:
        """What the node hands every frame it sends and takes (the monitor's queue: an append)."""
        return [self.monitor.on_message_received]

    def emulator_options(self, captures_dir: Path | None) -> dict[str, Any]:
        """``run_emulator``'s (and ``run_virtual``'s) keyword arguments for this session.

        The steering, the captures folder, and the monitor as a listener of every frame the node
        sends and takes (at plant time in lock-step, as the bus log has them).
        """
        return {"steering": self.steering, "captures_dir": captures_dir, "extra_listeners": self.listeners}

    def report_part(self) -> dict[str, Any]:
        """report.json's share of the steering (its record)."""
        from emulator.steering import steering_report

        return steering_report(self.steering)

    def write_replay(self, out_dir: Path, scenario_path: Path) -> Path:
        """``<out_dir>/steering.yaml``: the scenario that replays the steered run."""
        from emulator.steering import write_steering_yaml

        return write_steering_yaml(out_dir, scenario_path, self.steering)

    def close(self) -> None:
        """The server first (no request reaches a stopped monitor), then the monitor's worker."""
        try:
            self.server.close()
        finally:
            self.monitor.stop()


def start_session(
    host: str,
    port: int,
    token: str | None,
    scenario: Scenario,
    contract: Contract,
    clock: str,
    *,
    layout: BusMapping | None = None,
    late_share: float = 0.01,
    prog: str = "etcs-emulator",
    mode: str = "emulator",
    announce: bool = True,
    limits: Limits | None = None,
    paused: bool = False,
) -> LiveSession:
    """Steering, monitor and server of one run; the URL said on stderr (``PROG: control API on URL``).

    ``paused`` (lock-step): the run waits before its first period until a client resumes or steps it.
    """
    from emulator.steering import Steering
    from hil.live.monitor import LiveMonitor
    from hil.live.server import Limits, serve

    steering = Steering(scenario, clock)
    if paused:
        if clock != "lockstep":
            from etcs_common.errors import ConfigError

            raise ConfigError(["--control-paused: only a lock-step run waits (this clock is realtime)"])
        steering.pause()
    monitor = LiveMonitor(contract, layout=layout, scenario=scenario, late_share=late_share, name=scenario.name)
    monitor.start()
    try:
        server = serve(monitor, steering, host=host, port=port, token=token, limits=limits or Limits(), info={
            "mode": mode, "clock": clock, "scenario": scenario.name, "period_s": scenario.control_period_s,
            "duration_s": scenario.duration_s, "layout": layout.path.name if layout is not None else None,
        })  # fmt: skip
    except BaseException:
        monitor.stop()
        raise
    if announce:
        print(f"{prog}: control API on {server.url}", file=sys.stderr, flush=True)
    return LiveSession(steering, monitor, server)
