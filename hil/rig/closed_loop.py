"""Closing the loop over a real python-can bus.

On an in-process interface (python-can's ``virtual``, or this project's ``etcs_local``,
:mod:`hil.rig.localbus`) both nodes run in this process, each on its own bus object, the
controller served in the emulator's thread. On any other interface the controller runs as a
separate process (``etcs-controller``), so the frames really cross the OS's CAN stack.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can

from controller.cli import PROG as CONTROLLER_PROG
from controller.node import ControllerNode
from controller.params import ControllerParams
from dbc.contract import Contract
from dbc.mapping import BusMapping
from emulator.clocks import RealTimeOptions
from emulator.runner import EmulatorResult, run_emulator
from emulator.scenario import Scenario
from emulator.steering import Steering
from etcs_common.cli import DEFAULT_RUN_INTERFACE, DEFAULT_VIRTUAL_CHANNEL, IN_PROCESS_INTERFACES
from etcs_common.config import shorten
from etcs_common.errors import EXIT_BAD_INPUT, EXIT_FAILED, Abort, BusSetupError
from etcs_common.heartbeat import HEARTBEAT_ENV, Heartbeat

#: The interfaces whose buses reach only this process: ``run`` closes the loop here on them.


#: The child ``etcs-controller`` leaves this long after the last frame (the run is over).
CHILD_IDLE_TIMEOUT_S = 5.0
#: Its bus-silence watchdog in lock-step, where the bus is silent while the emulator
#: computes, for as long as a loaded machine makes it: a stall must not put the reference
#: ECU in its safe state and make the run differ from the same run on an idle machine.
#: Below the idle timeout, so a rig that really stopped is still seen before the child leaves.
LOCKSTEP_SILENCE_TIMEOUT_S = 4.0


@dataclass(frozen=True)
class RunResult:
    emulator: EmulatorResult
    controller: dict[str, Any]


def run_virtual(
    scenario: Scenario,
    controller_params: ControllerParams,
    contract: Contract,
    clock_kind: str,
    *,
    log_path: Path | None = None,
    channel: str | None = None,
    stop: threading.Event | None = None,
    realtime: RealTimeOptions = RealTimeOptions(),
    interface: str = DEFAULT_RUN_INTERFACE,
    heartbeat: Heartbeat | None = None,
    layout: BusMapping | None = None,
    progress: Callable[[int], None] | None = None,
    steering: Steering | None = None,
    captures_dir: Path | None = None,
    extra_listeners: Sequence[Callable[[can.Message], Any]] = (),
) -> RunResult:
    """Both nodes in this process on an in-process bus, ``etcs_local`` (the default) or ``virtual``; a fresh channel
    unless ``channel`` names one.

    The two interfaces give the same frames in the same order, so a lock-step run's trace and
    bus log are byte-identical on either; ``etcs_local`` only copies less.
    """
    if interface not in IN_PROCESS_INTERFACES:
        known = ", ".join(IN_PROCESS_INTERFACES)
        raise ValueError(f"expected an in-process interface ({known}), but got {interface!r}")
    log_channel = channel or DEFAULT_VIRTUAL_CHANNEL
    channel = channel or f"etcs-{uuid.uuid4().hex[:8]}"  # a private bus unless the user named one
    emu_bus = can.Bus(interface=interface, channel=channel, ignore_config=True)
    ecu_bus = can.Bus(interface=interface, channel=channel, ignore_config=True)
    ecu = ControllerNode(controller_params, contract, layout=layout)
    peer = _SameThreadPeer(emu_bus, ecu_bus, ecu)
    try:
        result = run_emulator(
            emu_bus, scenario, contract, clock_kind, log_path=log_path, channel_name=log_channel, stop=stop,
            receive=peer.receive, realtime=realtime, heartbeat=heartbeat, layout=layout, progress=progress,
            steering=steering, captures_dir=captures_dir, extra_listeners=extra_listeners,
        )  # fmt: skip
    finally:
        emu_bus.shutdown()
        ecu_bus.shutdown()
    return RunResult(result, ecu.report())


class _SameThreadPeer:
    """The controller served in the emulator's thread, whenever the emulator waits for frames.

    Every frame still goes through the bus (encoded, copied, queued,
    received, checked); only the scheduling differs. Two threads in one interpreter fight
    over the GIL: a thread hand-off costs tens of microseconds twice a period (capping
    lock-step at a few times real time) and a busy controller thread delays the real-time
    clock's wake-up by up to the GIL switch interval. Served here, the controller's reply
    still arrives when it is computed, and the real-time clock still timestamps it.
    """

    def __init__(self, emu_bus: can.BusABC, ecu_bus: can.BusABC, ecu: ControllerNode) -> None:
        self._emu_bus, self._ecu_bus, self._ecu = emu_bus, ecu_bus, ecu

    def receive(self, timeout_s: float) -> can.Message | None:
        msg = self._emu_bus.recv(0.0)
        if msg is not None:
            return msg
        batch = []
        while (frame := self._ecu_bus.recv(0.0)) is not None:  # what is queued, taken together (as serve() does)
            batch.append(frame)
        if batch:
            for reply in self._ecu.on_batch(batch):
                self._ecu_bus.send(reply)
        return self._emu_bus.recv(min(timeout_s, 0.01))


def run_two_processes(
    scenario_path: Path,
    scenario: Scenario,
    contract: Contract,
    clock_kind: str,
    bus: can.BusABC,
    bus_argv: list[str],
    *,
    law: str,
    log_path: Path | None,
    channel_name: str,
    stop: threading.Event | None = None,
    ready_timeout_s: float = 60.0,
    realtime: RealTimeOptions = RealTimeOptions(),
    heartbeat: Heartbeat | None = None,
    layout: BusMapping | None = None,
    progress: Callable[[int], None] | None = None,
    steering: Steering | None = None,
    captures_dir: Path | None = None,
    extra_listeners: Sequence[Callable[[can.Message], Any]] = (),
) -> RunResult:
    """The emulator here, ``etcs-controller`` as a child process on the same bus (and layout)."""
    with tempfile.TemporaryDirectory(prefix="etcs-ctrl-") as tmp:
        report_path = Path(tmp) / "controller.json"
        cmd = [
            sys.executable, "-m", "controller.cli", str(scenario_path), *bus_argv,
            "--law", law, "--report", str(report_path), "--ready", "--idle-timeout", str(CHILD_IDLE_TIMEOUT_S),
            *(["--silence-timeout", str(LOCKSTEP_SILENCE_TIMEOUT_S)] if clock_kind == "lockstep" else []),
            *(["--mapping", str(layout.path)] if layout is not None else []),
        ]  # fmt: skip
        env = {key: value for key, value in os.environ.items() if key != HEARTBEAT_ENV}  # the heartbeat is ours
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        try:
            _wait_ready(child, ready_timeout_s)
            result = run_emulator(
                bus, scenario, contract, clock_kind, log_path=log_path, channel_name=channel_name, stop=stop,
                realtime=realtime, heartbeat=heartbeat, layout=layout, progress=progress, steering=steering,
                captures_dir=captures_dir, extra_listeners=extra_listeners,
            )  # fmt: skip
        finally:
            child.terminate()
            try:
                _, err = child.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                _, err = child.communicate()
        controller = json.loads(report_path.read_text()) if report_path.exists() else {}
    if child.returncode not in _CONTROLLER_STOPPED_OK and result.abort is None:
        # The controller gave up (a second ECU on the bus, a bad setup): the run failed with it.
        last = _last_line(err).removeprefix(f"{CONTROLLER_PROG}: error: ")  # "... exited with N" names it
        code = EXIT_BAD_INPUT if child.returncode == EXIT_BAD_INPUT else EXIT_FAILED
        result = replace(result, abort=Abort(f"{CONTROLLER_PROG} exited with {child.returncode}: {last}", code))
    return RunResult(result, controller)


def _last_line(err: str) -> str:
    """The child's last stderr line: its own one-line error (ours, so bounded; shortened in case)."""
    return shorten((err.strip().splitlines() or ["no output"])[-1], 400)


#: How the controller child ends when all went well: on its own, or by our SIGTERM.
_CONTROLLER_STOPPED_OK = (0, -signal.SIGTERM, 128 + signal.SIGTERM)


def _wait_ready(child: subprocess.Popen[str], timeout_s: float) -> None:
    """Block until the child prints READY (its bus is open): a handshake, not a sleep."""
    assert child.stdout is not None
    done = threading.Event()
    ready: list[bool] = []

    def reader() -> None:
        assert child.stdout is not None
        for line in child.stdout:
            if line.strip() == "READY":
                ready.append(True)
                break
        done.set()  # READY, or the child closed its output (it exited): stop waiting either way

    threading.Thread(target=reader, daemon=True).start()
    in_time = done.wait(timeout_s)
    if in_time and ready:
        return
    child.kill()
    err = child.stderr.read() if child.stderr else ""
    last = _last_line(err)
    if not in_time:
        raise BusSetupError(f"etcs-controller did not get ready within {timeout_s:g} s: {last}")
    raise BusSetupError(f"etcs-controller exited with {child.wait()} before it was ready: {last}")
