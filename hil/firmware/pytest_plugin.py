"""A pytest plugin: firmware teams write their HIL tests in pytest, against the emulated throttle body.

Loaded by the ``pytest11`` entry point ``etcs_hil`` (``pip install etcs-hil``; ``-p no:etcs_hil``
turns it off). It gives two fixtures:

* ``etb_rig`` (session): the rig the options describe (:class:`EtbRig`);
* ``etb`` (per test): :meth:`Etb.run` runs a whole scenario and returns its judged result
  (:class:`EtbResult`: the bounds, the conformance checks, the scenario's expectations, as
  ``etcs-hil test`` judges them); :meth:`Etb.start` starts one in a background thread
  (:class:`EtbRun`) for a test that watches the run (:meth:`EtbRun.wait_until`) and switches
  faults while it runs (:meth:`EtbRun.inject`, :meth:`EtbRun.clear`: ETC_RigFaultCommand
  frames on the bus, as a tester sends them), then :meth:`EtbRun.finish` judges it.

``etb.start(path, control=True)`` also serves the run's control API (:mod:`hil.live.server`, on
127.0.0.1, any free port) and gives its Python client as :attr:`EtbRun.control`
(:class:`hil.live.client.ControlClient`): the test injects and clears any fault kind at run time
(``run.control.inject_fault("tps_offset", "tps1", offset_v=0.4)``, ``run.control.clear_fault(id)``),
sets a manual stimulus, marks events (in report.json and the trace), starts captures
(``<run folder>/captures``), as a script would against ``etcs-emulator --control``. Wait with
:meth:`EtbRun.wait_until` (it holds a lock-step run where it holds, so what the test does then lands
in the same period on every run); the run's record goes into its report.json (``steering``).

The firmware under test: ``--etb-ecu CMD`` (placeholders as ``etcs-hil test --ecu``:
``{interface} {channel} {scenario} {out} {port}``), started fresh for each run on a private
bus (udp_multicast by default) and stopped after it; without it, the reference ECU in this
process on python-can's ``virtual`` bus. In lock-step (the default) the plant advances only
when the ECU answers, and a run whose ``wait_until`` predicate holds is held there (before
the ECU answers the status that made it hold) until the test's next call on the run: what
the test does then (an injected fault) lands in the same period on every run.

Each run writes a folder under the test's ``tmp_path`` (trace.csv, report.json, bus.log,
ecu.log and ecu.err.log for a firmware process, plot.png with ``--etb-plot``); the files are
the test's ``user_properties`` (``etb_files``, in pytest's JUnit XML) and an ``etcs-hil``
section of its report, with the failing checks. Every thread, process and bus of a run is
closed when the test ends, however it ends.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import inspect
import math
import os
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from emulator import CLOCKS

if TYPE_CHECKING:
    import can

    from emulator.runner import EmulatorResult
    from emulator.scenario import Scenario
    from hil.firmware.ecu_process import EcuProcess
    from hil.live.client import ControlClient

#: etcs_common.cli's: the buses inside one process (not imported at pytest's start: python-can is slow to import).
IN_PROCESS_INTERFACES = ("virtual", "etcs_local")
#: The bus log's channel name for a private virtual channel (etcs_common.cli's DEFAULT_VIRTUAL_CHANNEL).
DEFAULT_VIRTUAL_CHANNEL = "etcs"
#: How long the firmware has to print READY or send a frame; how long it may take to exit after SIGTERM.
ECU_READY_TIMEOUT_S = 20.0
ECU_GRACE_S = 3.0
#: Lock-step: wall seconds the rig waits for an answer (in this process; a process, as ``etcs-hil test``).
LOCKSTEP_TIMEOUT_S = 1.0
LOCKSTEP_PROCESS_TIMEOUT_S = 2.0
#: A run held by ``wait_until`` goes on by itself after this long when the firmware is a process
#: (its own watchdog would see the silence); the reference ECU in this process waits for the test.
HOLD_LIMIT_S = 2.0
#: How long the rig waits for a tester's frame sent during a hold to come back through the bus.
AWAIT_TESTER_S = 1.0
#: Real time: the rig's own overruns allowed (``etcs-hil test``'s default).
MAX_OVERRUN_SHARE = 0.01
#: ETC_RigFaultCommand's Value and Duration as the DBC carries them.
_RIG_VALUE_LIMIT = 8388.607
_RIG_DURATION_LIMIT_S = 65.535
_RIG_DURATION_STEP_S = 0.001

_RIG_KEY = pytest.StashKey["EtbRig"]()
#: The runs not closed yet: closed at exit too, should pytest never reach a test's teardown (no firmware survives).
_LIVE: weakref.WeakSet[EtbRun] = weakref.WeakSet()
_RUNS_KEY = pytest.StashKey[list["_Attached"]]()


class EtbError(Exception):
    """The rig could not run the test (the firmware did not start, crashed, or the bus failed): one line."""


# -- the options and the rig -----------------------------------------------------------------------


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("etcs-hil", "etcs-hil: the emulated throttle body (the etb fixture)")
    group.addoption("--etb-interface", default=None, metavar="NAME",
                    help="python-can interface of the rig's bus (default: virtual in this process without "
                    "--etb-ecu, else udp_multicast on a private group per run)")  # fmt: skip
    group.addoption("--etb-channel", default=None, metavar="CHANNEL",
                    help="the bus channel (default: a private one per run; socketcan: vcan0)")  # fmt: skip
    group.addoption("--etb-ecu", default=None, metavar="CMD",
                    help="the firmware's command line, split as a shell would; {interface}, {channel}, {scenario}, "
                    "{out}, {port} are filled in (as in etcs-hil test --ecu). Default: the reference ECU")  # fmt: skip
    group.addoption("--etb-clock", choices=CLOCKS, default="lockstep",
                    help="lockstep (the plant waits for each answer; default) or realtime")  # fmt: skip
    group.addoption("--etb-plot", action="store_true", default=False,
                    help="write plot.png for each run (off by default: matplotlib is slow)")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class EtbRig:
    """The rig the options describe: which bus, which firmware, which clock."""

    interface: str
    channel: str | None
    ecu: str | None  # --etb-ecu as given; None: the reference ECU
    clock: str
    plot: bool = False
    cwd: Path = dataclasses.field(default_factory=Path.cwd)  # where the firmware runs (pytest's invocation folder)

    @property
    def in_process(self) -> bool:
        """Both nodes in this process (python-can's virtual bus): the reference ECU, no firmware process."""
        return self.interface in IN_PROCESS_INTERFACES

    @property
    def command(self) -> str | None:
        """The firmware's command line (the reference ECU's on a bus between processes); None in this process."""
        if self.in_process:
            return None
        return self.ecu if self.ecu is not None else _reference_command(self)

    def describe(self) -> str:
        ecu = "the reference ECU in this process" if self.in_process else (
            f"--etb-ecu {self.ecu!r}" if self.ecu is not None else "the reference ECU as a process")  # fmt: skip
        where = f" -c {self.channel}" if self.channel else ""
        return f"etcs-hil: {self.interface}{where}, {self.clock}, {ecu}"


def resolve_rig(config: pytest.Config) -> EtbRig:
    """The options as an :class:`EtbRig`, or a one-line :class:`pytest.UsageError`."""
    ecu = config.getoption("etb_ecu")
    interface = config.getoption("etb_interface") or ("udp_multicast" if ecu is not None else "virtual")
    rig = EtbRig(interface=interface, channel=config.getoption("etb_channel"), ecu=ecu,
                 clock=config.getoption("etb_clock"), plot=bool(config.getoption("etb_plot")),
                 cwd=Path(config.invocation_params.dir))  # fmt: skip
    if ecu is not None and rig.in_process:
        raise pytest.UsageError(f"--etb-interface {interface} is a bus inside this process, which a firmware process "
                                "(--etb-ecu) cannot reach: use udp_multicast (the default with --etb-ecu) or socketcan")
    if ecu is not None:  # a typo in the command is one line now, not an error in every test
        from etcs_common.errors import ConfigError
        from hil.firmware.ecu_process import ecu_argv

        try:
            ecu_argv(ecu, {"interface": "x", "channel": "x", "scenario": "x", "out": "x", "port": "1"})
        except ConfigError as error:
            raise pytest.UsageError(_etb_flag(str(error))) from None
    return rig


def _etb_flag(message: str) -> str:
    """ecu_process' errors name ``--ecu``; here the option is ``--etb-ecu``."""
    return "--etb-ecu" + message[len("--ecu"):] if message.startswith("--ecu") else message


def _reference_command(rig: EtbRig) -> str:
    """The reference ECU as a firmware process (as ``etcs-hil test`` runs it without ``--ecu``)."""
    import shlex

    from hil.rig.closed_loop import LOCKSTEP_SILENCE_TIMEOUT_S

    words = [sys.executable, "-m", "controller", "{scenario}", "-i", "{interface}", "-c", "{channel}", "--ready"]
    if rig.interface == "udp_multicast":
        words += ["--bus-kwargs", "port={port}"]
    if rig.clock == "lockstep":
        words += ["--silence-timeout", str(LOCKSTEP_SILENCE_TIMEOUT_S)]
    return shlex.join(words)


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_RIG_KEY] = resolve_rig(config)


def pytest_report_header(config: pytest.Config) -> str | None:
    rig = config.stash.get(_RIG_KEY, None)
    return rig.describe() if rig is not None else None


# -- the state a test waits on ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EtbState:
    """The run as the bus shows it, after a control period.

    ``t``: plant time of the last period the rig published; ``angle_rad`` and
    ``command_timeout`` from its ETC_Status, ``target_rad`` from its ETC_Target;
    ``ecu_enable``: the Enable of the last valid ETC_Command (None before the first);
    ``faults_active``: the kinds the rig injects now (ETC_FaultStatus), ``last_rig_command``
    what it did with the last ETC_RigFaultCommand (none, applied, ignored, refused).
    """

    t: float = 0.0
    angle_rad: float = math.nan
    target_rad: float = math.nan
    ecu_enable: int | None = None
    command_timeout: bool = False
    faults_active: tuple[str, ...] = ()
    last_rig_command: str = "none"

    def __str__(self) -> str:
        return (f"t = {self.t:.4f} s, angle {self.angle_rad:.4f} rad, target {self.target_rad:.4f} rad, "
                f"ecu_enable {self.ecu_enable}, command_timeout {self.command_timeout}, "
                f"faults_active {list(self.faults_active)}, last_rig_command {self.last_rig_command}")  # fmt: skip


class _Watcher:
    """Keeps :class:`EtbState` from the frames the rig sends and the ECU commands it receives (the rig's thread)."""

    def __init__(self, period_s: float, plant_time: bool) -> None:
        from dbc.contract import COMMAND, FAULT_STATUS, STATUS, TARGET, load_contract
        from dbc.messages import COMMAND_ENABLE, parse_fault_status, parse_status, parse_target
        from emulator.faults import KIND_BY_CODE, RIG_COMMAND_RESULTS
        from emulator.node import PLANT_TIME_EPOCH_S

        contract = load_contract()
        self._period_s = period_s
        self._plant_time = plant_time  # lock-step frames carry plant time; real-time ones wall time
        self._kinds = KIND_BY_CODE
        self._results = {code: name for name, code in RIG_COMMAND_RESULTS.items()}
        self._parse = {contract.message(name).frame_id: (name, contract.codec(contract.message(name)).decode, parse)
                       for name, parse in ((STATUS, parse_status), (TARGET, parse_target),
                                           (FAULT_STATUS, parse_fault_status))}  # fmt: skip
        self._commands = contract.receiver((COMMAND,))
        self._command_id = contract.message(COMMAND).frame_id
        self._enable, self._epoch = COMMAND_ENABLE, PLANT_TIME_EPOCH_S
        self._values: dict[str, Any] = {}
        self.published_t = 0.0
        self.changed = True

    def sent(self, msg: can.Message) -> None:
        entry = self._parse.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id:
            return
        name, decode, parse = entry
        try:
            values = parse(decode(msg.data))
        except Exception:  # a frame the rig's own bus fault cut short: the state keeps what it had
            return
        self._values[name] = values
        if self._plant_time:
            self.published_t = round((msg.timestamp - self._epoch) / self._period_s) * self._period_s
        self.changed = True

    def received(self, msg: can.Message) -> None:
        if msg.arbitration_id != self._command_id or msg.is_extended_id:
            return
        got = self._commands.receive(msg)
        if got.accepted and got.values is not None:
            self._values["enable"] = round(got.values[self._enable])
            self.changed = True

    def state(self, tick: int) -> EtbState:
        from dbc.contract import FAULT_STATUS, STATUS, TARGET

        status, target, faults = (self._values.get(name) for name in (STATUS, TARGET, FAULT_STATUS))
        mask = faults.active_mask if faults is not None else 0
        return EtbState(
            t=self.published_t if self._plant_time else tick * self._period_s,
            angle_rad=status.angle_rad if status is not None else math.nan,
            target_rad=target.angle_rad if target is not None else math.nan,
            ecu_enable=self._values.get("enable"),
            command_timeout=bool(status.command_timeout) if status is not None else False,
            faults_active=tuple(kind for code, kind in sorted(self._kinds.items()) if mask >> (code - 1) & 1),
            last_rig_command=self._results.get(faults.last_rig_command, "none") if faults is not None else "none",
        )  # fmt: skip


class _WatchedBus:
    """The rig's bus, each frame it sends shown to the watcher after it went out."""

    def __init__(self, bus: can.BusABC, on_sent: Callable[[can.Message], None]) -> None:
        self._bus, self._on_sent = bus, on_sent

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        self._on_sent(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def set_filters(self, filters: Any = None) -> None:
        self._bus.set_filters(filters)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


# -- results ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EtbCheck:
    """One check of the verdict, as report.json has it."""

    name: str
    passed: bool
    gating: bool
    message: str
    time_s: float | None = None


@dataclasses.dataclass(frozen=True)
class EtbResult:
    """A judged run: ``verdict`` ("pass" or "fail"), its checks, report.json as a dict, the files written."""

    scenario: str
    folder: Path
    verdict: str
    checks: dict[str, EtbCheck]
    report: dict[str, Any]
    files: dict[str, Path]

    @property
    def passed(self) -> bool:
        return self.verdict == "pass"

    def failed_checks(self) -> list[EtbCheck]:
        """The gating checks that failed (the ones that made the verdict a fail)."""
        return [check for check in self.checks.values() if check.gating and not check.passed]

    def assert_passed(self) -> None:
        """An AssertionError listing each failing check's message, unless the run passed."""
        __tracebackhide__ = True
        if self.passed:
            return
        lines = [f"  {check.name}: {check.message}" for check in self.failed_checks()] or [
            f"  {reason}" for reason in self.report.get("reasons", [])]  # fmt: skip
        raise AssertionError(f"etcs-hil: {self.scenario} failed ({self.folder}):\n" + "\n".join(lines))


@dataclasses.dataclass
class _Attached:
    """A finished run, for the test's report section (once)."""

    scenario: str
    verdict: str
    folder: Path
    files: dict[str, Path]
    failing: list[str]
    note: str = ""
    shown: bool = False


# -- one run ---------------------------------------------------------------------------------------


class EtbRun:
    """One scenario running in a background thread; see :meth:`Etb.start`."""

    def __init__(self, etb: Etb, path: Path, scenario: Scenario, folder: Path, *, control: bool = False) -> None:
        self._etb = etb
        self.rig = etb.rig
        self.path = path
        self.scenario = scenario
        self.folder = folder
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._watcher = _Watcher(scenario.control_period_s, plant_time=self.rig.clock == "lockstep")
        self._state = EtbState()
        self._tick = -1
        self._waiter: Callable[[EtbState], Any] | None = None
        self._hit: EtbState | None = None
        self._waiter_error: BaseException | None = None
        self._ended = False
        self._emulator: EmulatorResult | None = None
        self._error: BaseException | None = None
        self._result: EtbResult | None = None
        self._closed = False
        self._buses: list[Any] = []
        self._ecu: EcuProcess | None = None
        self._bus_args: dict[str, Any] = {}
        self._channel = ""
        self._values: dict[str, str] = {}
        self._files: dict[str, Path] = {}
        self._injected: set[tuple[str, str]] = set()
        self._encoder: Any = None
        self._thread: threading.Thread | None = None
        self._rig_bus: Any = None
        self._log_channel = ""
        self._awaited: list[bytes] = []  # payloads of the tester's frames sent during a hold (a firmware process)
        self._ecu_exit: Any = None
        #: Lock-step runs are held where a wait_until holds, and at their start (the plant waits for the ECU anyway).
        self._holds = self.rig.clock == "lockstep"
        self._held = self._holds
        self._control = control
        self._steering: Any = None
        self._server: Any = None
        #: The run's control API client (``etb.start(..., control=True)``; else None).
        self.control: ControlClient | None = None
        _LIVE.add(self)

    # -- starting -------------------------------------------------------------------------------

    def _start(self) -> None:
        """Open the bus, start the firmware (a process: wait until it is ready), start the rig's thread."""
        from dbc.contract import RIG_FAULT_COMMAND, load_contract

        contract = load_contract()
        self._encoder = contract.encoder(RIG_FAULT_COMMAND)
        try:
            if self._control:
                self._serve_control()
            receive = self._open_in_process(contract) if self.rig.in_process else self._open_with_process()
            self._thread = threading.Thread(target=self._run, args=(contract, receive), daemon=True,
                                            name=f"etb-{self.scenario.name}")  # fmt: skip
            self._thread.start()
        except BaseException:
            self._close_resources()
            raise

    def _serve_control(self) -> None:
        """The run's Steering and its control API on 127.0.0.1 (any free port), and the client of it."""
        from emulator.steering import Steering
        from hil.live.client import ControlClient
        from hil.live.server import serve

        self._steering = Steering(self.scenario, self.rig.clock)
        self._server = serve(None, self._steering, info={
            "mode": "pytest", "clock": self.rig.clock, "scenario": self.scenario.name,
            "period_s": self.scenario.control_period_s, "duration_s": self.scenario.duration_s,
        })  # fmt: skip
        self.control = ControlClient(self._server.url)

    def _open_in_process(self, contract: Any) -> Callable[[float], can.Message | None]:
        import uuid

        import can

        from controller.node import ControllerNode
        from controller.params import load_controller_params

        params = load_controller_params(self.path)
        self._channel = self.rig.channel or f"etb-{uuid.uuid4().hex[:8]}"
        self._log_channel = self.rig.channel or DEFAULT_VIRTUAL_CHANNEL  # a bus log the same on every run
        self._bus_args = {"interface": self.rig.interface, "channel": self._channel, "ignore_config": True}
        emu_bus = can.Bus(**self._bus_args)
        self._buses.append(emu_bus)
        ecu_bus = can.Bus(**self._bus_args)
        self._buses.append(ecu_bus)
        ecu = ControllerNode(params, contract)
        self._rig_bus = _WatchedBus(emu_bus, self._watcher.sent)

        def receive(timeout_s: float) -> can.Message | None:
            """The reference ECU served in the rig's thread whenever the rig waits (as ``etcs-hil run`` does)."""
            msg = emu_bus.recv(0.0)
            if msg is None:
                batch = []
                while (frame := ecu_bus.recv(0.0)) is not None:
                    batch.append(frame)
                if batch:
                    for reply in ecu.on_batch(batch):
                        ecu_bus.send(reply)
                msg = emu_bus.recv(min(timeout_s, 0.01))
            if msg is not None:
                self._watcher.received(msg)
            return msg

        return receive

    def _open_with_process(self) -> Callable[[float], can.Message | None]:
        import argparse

        from etcs_common.cli import channel_of, open_bus
        from etcs_common.errors import ConfigError
        from hil.firmware.ecu_process import EcuError, EcuProcess, ecu_argv, ecu_environment

        rig = self.rig
        channel, port = rig.channel, ""
        kwargs: dict[str, Any] = {}
        if rig.interface == "udp_multicast":
            if channel is None:
                from etcs_common.cli import private_multicast_group

                channel, number = private_multicast_group()
            else:
                from can.interfaces.udp_multicast import UdpMulticastBus

                number = inspect.signature(UdpMulticastBus).parameters["port"].default  # python-can's
            port = str(number)
            kwargs["port"] = number
        args = argparse.Namespace(interface=rig.interface, channel=channel, bus_kwargs=kwargs, fd=False, bitrate=None,
                                  data_bitrate=None, timing=None, python_can_config=False)  # fmt: skip
        self._channel = self._log_channel = channel_of(args) or ""
        self._bus_args = {"interface": rig.interface, "channel": self._channel, "ignore_config": True, **kwargs}
        bus = open_bus(args)
        self._buses.append(bus)
        self._rig_bus = _WatchedBus(bus, self._watcher.sent)
        self._values = {"interface": rig.interface, "channel": self._channel, "scenario": str(self.path),
                        "out": str(self.folder), "port": port}  # fmt: skip
        self._files = {"ecu_stdout": self.folder / "ecu.log", "ecu_stderr": self.folder / "ecu.err.log"}
        command = rig.command
        assert command is not None
        try:
            argv = ecu_argv(command, self._values)
        except ConfigError as error:
            raise EtbError(_etb_flag(str(error))) from None
        files = self._files
        self._ecu = EcuProcess(argv, env=ecu_environment(self._values, os.environ), cwd=rig.cwd,
                               stdout_path=files["ecu_stdout"], stderr_path=files["ecu_stderr"])  # fmt: skip
        try:
            self._ecu.start()
        except ConfigError as error:
            raise EtbError(_etb_flag(str(error))) from None
        try:
            self._ecu.wait_ready(ECU_READY_TIMEOUT_S, first_frame_seen=lambda: bus.recv(0.0) is not None)
        except EcuError as error:
            ended = self._ecu.stop(ECU_GRACE_S)
            self._etb._attach(_Attached(self.scenario.name, "error", self.folder, self._existing_files(), [],
                                        note=f"{error} ({ended.describe()})"))  # fmt: skip
            raise EtbError(f"{error} ({ended.describe()}); its output: {self.folder}") from None
        while bus.recv(0.0) is not None:  # what it sent before the run answers none of the run's statuses
            pass
        recv = bus.recv
        queued: deque[can.Message] = deque()

        def receive(timeout_s: float) -> can.Message | None:
            if self._awaited:
                queued.extend(self._fetch_awaited(recv))
            msg = queued.popleft() if queued else recv(timeout_s)
            if msg is not None:
                self._watcher.received(msg)
            return msg

        return receive

    def _fetch_awaited(self, recv: Callable[[float], can.Message | None]) -> list[can.Message]:
        """The tester's frames sent while the run was held, first: what else came meanwhile, after them.

        Across processes the firmware may answer the held status before the tester's frame
        arrives; taken first, the frame lands in the held period, as it does in this process.
        """
        first: list[can.Message] = []
        others: list[can.Message] = []
        deadline = time.monotonic() + AWAIT_TESTER_S
        while self._awaited and (remaining := deadline - time.monotonic()) > 0:
            msg = recv(remaining)
            if msg is None:
                break
            payload = bytes(msg.data)
            if msg.arbitration_id == self._encoder.message.frame_id and payload in self._awaited:
                self._awaited.remove(payload)
                first.append(msg)
            else:
                others.append(msg)
        self._awaited.clear()
        return first + others

    # -- the rig's thread -----------------------------------------------------------------------

    def _run(self, contract: Any, receive: Callable[[float], can.Message | None]) -> None:
        from emulator.runner import run_emulator

        try:
            timeout = LOCKSTEP_TIMEOUT_S if self.rig.in_process else LOCKSTEP_PROCESS_TIMEOUT_S
            self._emulator = run_emulator(
                self._rig_bus, self.scenario, contract, self.rig.clock, log_path=self.folder / "bus.log",
                channel_name=self._log_channel or self.rig.interface, stop=self._stop, lockstep_wall_timeout_s=timeout,
                receive=receive, progress=self._on_period, **self._steered(),
            )  # fmt: skip
            self._watcher.changed = True
            self._on_period(self.scenario.ticks, hold=False, final=True)  # the last row's state (published too)
        except BaseException as error:
            self._error = error
        finally:
            with self._cond:
                self._ended = True
                self._held = False
                self._cond.notify_all()

    def _steered(self) -> dict[str, Any]:
        if self._steering is None:
            return {}
        return {"steering": self._steering, "captures_dir": self.folder / "captures"}

    def _on_period(self, tick: int, *, hold: bool = True, final: bool = False) -> None:
        """Before each receive of the rig: a new state is offered to the waiting predicate, held there if it holds.

        Nobody waiting, the state is taken once a period only (a real-time period has little to spare).
        """
        if tick == self._tick and not (self._watcher.changed and (final or self._waiter is not None)):
            return
        self._tick = tick
        self._watcher.changed = False
        state = self._watcher.state(tick)
        with self._cond:
            self._state = state
            if self._held and hold:  # the start of the run: held until the test's first wait_until or finish
                self._hold_here()
            waiter = self._waiter
        if waiter is None:
            return
        error: BaseException | None = None
        try:
            hit = bool(waiter(state))
        except Exception as exc:  # the test's predicate failed: it sees the error where it waits
            hit, error = True, exc
        if not hit:
            return
        with self._cond:
            if self._waiter is not waiter:  # the test gave up waiting meanwhile
                return
            self._waiter, self._hit, self._waiter_error = None, state, error
            self._held = hold and self._holds and error is None
            self._cond.notify_all()
            self._hold_here()

    def _hold_here(self) -> None:
        """The rig's thread waits (the lock held by the caller) while the run is held; a process ECU not for long."""
        limit = math.inf if self.rig.in_process else HOLD_LIMIT_S
        until = time.monotonic() + limit
        while self._held and not self._stop.is_set():
            remaining = until - time.monotonic()
            if remaining <= 0:
                self._held = False
                break
            self._cond.wait(min(remaining, 1.0))

    # -- the test's side ------------------------------------------------------------------------

    def __repr__(self) -> str:
        where = "finished" if self._result is not None else "ended" if self._ended else "running"
        return f"<EtbRun {self.scenario.name} {where} at t = {self._state.t:.4f} s, {self.folder}>"

    @property
    def state(self) -> EtbState:
        """The latest state (see :class:`EtbState`)."""
        with self._cond:
            return self._state

    @property
    def ecu_pid(self) -> int | None:
        """The firmware process's pid (None: the reference ECU in this process)."""
        return self._ecu.pid if self._ecu is not None else None

    @property
    def done(self) -> bool:
        """Whether the scenario has ended (or the run stopped)."""
        with self._cond:
            return self._ended

    def wait_until(self, predicate: Callable[[EtbState], Any], timeout_s: float = 30.0) -> EtbState:
        """Wait until ``predicate(state)`` holds after a control period; return that state.

        In lock-step the run is held there (before the ECU answers that period's status) until
        the next wait_until or finish: what the test injects meanwhile lands in that period, on
        every run. A run starts held the same way, at t = 0. An AssertionError, with the last
        state, if the run ends or ``timeout_s`` (wall time) passes first.
        """
        __tracebackhide__ = True
        self._check_open("wait_until")
        what = _describe(predicate)
        with self._cond:
            if (self._held or self._ended) and predicate(self._state):  # it holds where the run is held (or ended)
                return self._state
            self._waiter, self._hit, self._waiter_error = predicate, None, None
            self._held = False
            self._cond.notify_all()
            deadline = time.monotonic() + timeout_s
            while self._hit is None and not self._ended:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining, 0.5))
            hit, error, state, ended = self._hit, self._waiter_error, self._state, self._ended
            self._waiter = None
        if error is not None:
            raise error
        if hit is not None:
            return hit
        if self._error is not None:
            raise EtbError(f"the rig stopped: {self._error}") from self._error
        if ended:
            raise AssertionError(f"wait_until({what}): the run ended at t = {state.t:.4f} s before it held"
                                 f"{self._why_ended()}; last state: {state}")  # fmt: skip
        raise AssertionError(f"wait_until({what}): did not hold within {timeout_s:g} s (wall time); "
                             f"last state: {state}")  # fmt: skip

    def _why_ended(self) -> str:
        """Why a run ended before its scenario did (an abort, the firmware's exit), for an error; else ""."""
        why = ""
        if self._emulator is not None and self._emulator.abort is not None:
            why += f" (stopped: {self._emulator.abort.reason})"
        code = self._ecu.poll() if self._ecu is not None and self._ecu.pid is not None else None
        if code is not None:
            how = f"exited with code {code}" if code >= 0 else f"was ended by signal {-code}"
            why += f" (the ECU {how}: {self._ecu.stderr_tail() if self._ecu is not None else ''})"
        return why

    def inject(self, kind: str, target: str | None = None, value: float | None = None,
               duration_s: float | None = None) -> None:  # fmt: skip
        """Switch a fault on from the next control period: an ETC_RigFaultCommand on the bus.

        ``kind``, ``target`` and ``value`` (the kind's parameter, in its SI unit) as a scenario's
        ``faults:`` entry; ``duration_s`` None: until cleared. Checked as the scenario file is
        (a ConfigError, a ValueError, naming what is wrong) before anything is sent.
        """
        __tracebackhide__ = True
        from dbc.messages import RigFaultCommand

        spec = _fault_spec(kind, target, value, duration_s)
        self._check_open("inject")
        from emulator.faults import TARGET_BY_CODE

        codes = {name: code for code, name in TARGET_BY_CODE.items()}
        self._send(RigFaultCommand(True, spec.info.code, codes[spec.target], value, duration_s))
        self._injected.add((spec.kind, spec.target))

    def clear(self, kind: str | None = None, target: str | None = None) -> None:
        """Switch faults off from the next control period: every fault (``kind`` None), or those of ``kind``.

        With ``kind`` and no ``target``, the kind's faults on every target this run injected it
        on or the scenario declares it on (else on each target the kind takes).
        """
        __tracebackhide__ = True
        from dbc.messages import RigFaultCommand
        from emulator.faults import BUS_TARGETS, KINDS, SENSOR_TARGETS, TARGET_BY_CODE

        if kind is None:
            if target is not None:
                raise ValueError("clear: a target needs its fault kind")
            self._check_open("clear")
            self._send(RigFaultCommand(False, 0, 0, None, None))
            return
        if kind not in KINDS:
            raise _kind_error(kind)
        group = KINDS[kind].group
        allowed = {"sensor": SENSOR_TARGETS, "bus": BUS_TARGETS, "actuator": ("",)}[group]
        if target is not None:
            if target not in allowed:
                from etcs_common.errors import ConfigError

                raise ConfigError([f"etb: key 'fault.target': expected one of {', '.join(map(repr, allowed))} for a "
                                   f"'{kind}' fault, but got {target!r}"])  # fmt: skip
            targets = [target]
        elif group == "actuator":
            targets = [""]
        else:
            known = {t for k, t in self._injected if k == kind}
            known |= {f.target for f in self.scenario.faults if f.kind == kind}
            targets = sorted(known) or list(allowed)
        self._check_open("clear")
        codes = {name: code for code, name in TARGET_BY_CODE.items()}
        for each in targets:
            self._send(RigFaultCommand(False, KINDS[kind].code, codes[each], None, None))

    def _send(self, command: Any) -> None:
        """One ETC_RigFaultCommand, from a tester's bus of its own (opened for the frame, closed after it)."""
        import can

        from dbc.messages import rig_fault_command_signals

        frame = self._encoder.encode(rig_fault_command_signals(command))
        with self._cond:
            if self._held and not self.rig.in_process:  # the rig's thread waits for it before it goes on
                self._awaited.append(bytes(frame.data))
        with can.Bus(**self._bus_args) as tester:
            tester.send(frame)

    def _check_open(self, what: str) -> None:
        __tracebackhide__ = True
        if self._closed or self._result is not None:
            raise RuntimeError(f"{what}: this run is finished already")
        with self._cond:
            ended = self._ended
        if ended and what != "wait_until":
            raise RuntimeError(f"{what}: the run ended at t = {self._state.t:.4f} s (its scenario is "
                               f"{self.scenario.duration_s:g} s long)")  # fmt: skip

    # -- finishing ------------------------------------------------------------------------------

    def finish(self) -> EtbResult:
        """Let the scenario run to its end, stop the firmware and judge the run (its files written)."""
        __tracebackhide__ = True
        if self._result is not None:
            return self._result
        if self._closed:
            raise RuntimeError("finish: this run was stopped already")
        self._release()
        self._join(None)
        return self._judge(note="")

    def stop(self) -> EtbResult | None:
        """Stop the run where it is and judge what ran (a run stopped early fails ``completed``)."""
        if self._result is not None or self._closed:
            return self._result
        with self._cond:
            ended = self._ended
        self._stop.set()
        self._release()
        self._join(10.0)
        return self._judge(note="" if ended else "stopped before the end of its scenario (at the end of the test)")

    def _release(self) -> None:
        with self._cond:
            self._held = False
            self._waiter = None
            self._cond.notify_all()

    def _join(self, timeout_s: float | None) -> None:
        thread = self._thread
        if thread is None:
            return
        try:
            while thread.is_alive():
                thread.join(0.2 if timeout_s is None else timeout_s)
                if timeout_s is not None:
                    break
        except BaseException:  # a Ctrl-C in the test: the rig stops with it
            self._stop.set()
            self._release()
            thread.join(10.0)
            self._close_resources()
            raise

    def _judge(self, note: str) -> EtbResult:
        from hil.results.conformance import ecu_checks, undriven_rows
        from hil.results.outputs import build_report, write_outputs
        from hil.results.verdict import clock_check

        ended = self._close_resources()
        result = self._emulator
        if result is None:
            error = self._error or RuntimeError("the rig's thread did not end")
            self._etb._attach(_Attached(self.scenario.name, "error", self.folder, self._existing_files(), [],
                                        note=f"the rig stopped: {error}"))  # fmt: skip
            raise EtbError(f"the rig stopped: {error}") from error
        clock = self.rig.clock
        clock_summary = result.clock.summary()
        checks = ecu_checks(self.scenario, result.trace, result.answers, result.receive, clock=clock)
        if clock == "realtime":
            checks.append(clock_check(clock_summary, MAX_OVERRUN_SHARE))
        extra: dict[str, Any] = {"interface": self.rig.interface, "channel": self._channel, "clock": clock_summary,
                                 "bus": result.summary()}  # fmt: skip
        if self._steering is not None:
            from emulator.steering import steering_report

            extra.update(steering_report(self._steering))
        if self._ecu is not None and ended is not None:
            extra["ecu"] = {"argv": self._ecu.argv, "exit": ended.describe(), "early_exit": ended.early,
                            "ready_via": self._ecu.ready_via, "pid": ended.pid}  # fmt: skip
        report = build_report(
            result.trace, self.scenario, mode="pytest", law="external" if self.rig.ecu is not None else "reference",
            completed=result.completed, aborted=result.abort.reason if result.abort else None, faults=result.faults,
            extra=extra, checks=checks, source=self.path, undriven=undriven_rows(result.answers, result.trace),
        )  # fmt: skip
        written = write_outputs(self.folder, result.trace, report, plot_png=self.rig.plot,
                                bus_log=self.folder / "bus.log")  # fmt: skip
        files = {**{key: Path(value) for key, value in written.items()}, **self._existing_files()}
        checks_by_name = {name: EtbCheck(name, c["passed"], c["gating"], c["message"], c.get("time_s"))
                          for name, c in report["checks"].items()}  # fmt: skip
        self._result = EtbResult(self.scenario.name, self.folder, report["verdict"], checks_by_name, report, files)
        crashed = ended is not None and ended.early and not self._stop.is_set()
        failing = [f"{c.name}: {c.message}" for c in self._result.failed_checks()]
        if crashed:
            assert self._ecu is not None and ended is not None
            why = f"the ECU {ended.describe()} during the run: {self._ecu.stderr_tail()}"
            self._etb._attach(_Attached(self.scenario.name, "error", self.folder, files, failing, note=why))
            raise EtbError(why)
        self._etb._attach(_Attached(self.scenario.name, self._result.verdict, self.folder, files, failing, note=note))
        return self._result

    def _existing_files(self) -> dict[str, Path]:
        return {key: path for key, path in self._files.items() if path.exists()}

    def _close_resources(self) -> Any:
        """Stop the firmware and close every bus (safe to call twice); how the firmware ended, if it ran."""
        if self._closed:
            return self._ecu_exit if self._ecu is not None else None
        self._closed = True
        _LIVE.discard(self)
        self._ecu_exit = None
        if self._server is not None:
            self._server.close()
        try:
            if self._ecu is not None:
                with contextlib.suppress(RuntimeError):  # never started
                    self._ecu_exit = self._ecu.stop(ECU_GRACE_S)
        finally:
            for bus in self._buses:
                with contextlib.suppress(Exception):
                    bus.shutdown()
            self._buses = []
        return self._ecu_exit

    def _abandon(self) -> None:
        """The end of the test: whatever is still running stops, and everything is closed (errors said, not lost)."""
        try:
            if self._result is None and not self._closed:
                with contextlib.suppress(EtbError):  # said in the test's report section already
                    self.stop()
        finally:
            self._stop.set()
            self._release()
            if self._thread is not None and self._thread.is_alive():
                self._thread.join(10.0)
            self._close_resources()


@atexit.register
def _close_all() -> None:
    for run in list(_LIVE):
        with contextlib.suppress(Exception):
            run._stop.set()
            run._release()
            run._close_resources()


# -- the fixture's factory -------------------------------------------------------------------------


class Etb:
    """The ``etb`` fixture: runs scenarios on the rig (:attr:`rig`), each into a folder under :attr:`folder`."""

    def __init__(self, rig: EtbRig, folder: Path, item: pytest.Item | None = None) -> None:
        self.rig = rig
        self.folder = folder
        self._item = item
        self.runs: list[EtbRun] = []

    def run(self, scenario_path: str | os.PathLike[str], *, duration_s: float | None = None) -> EtbResult:
        """Run the scenario to its end and judge it (see :class:`EtbResult`)."""
        __tracebackhide__ = True
        return self.start(scenario_path, duration_s=duration_s).finish()

    def start(self, scenario_path: str | os.PathLike[str], *, duration_s: float | None = None,
              control: bool = False) -> EtbRun:  # fmt: skip
        """Start the scenario in a background thread, the rig obeying ETC_RigFaultCommand (:class:`EtbRun`).

        ``control``: serve the run's control API too; :attr:`EtbRun.control` is its client.
        """
        __tracebackhide__ = True
        from emulator.faults import RigControl
        from emulator.scenario import load_scenario
        from etcs_common.cli import prepare_out_dir
        from etcs_common.errors import ConfigError

        path = Path(scenario_path)
        if not path.is_absolute():
            path = self.rig.cwd / path
        try:
            scenario = load_scenario(path, duration_s=duration_s)
        except ConfigError as error:
            raise error.with_traceback(None) from None
        scenario = dataclasses.replace(scenario, rig_control=RigControl(accept_fault_commands=True))
        folder = self._new_folder(path.stem)
        prepare_out_dir(folder, files=("trace.csv", "report.json", "plot.png", "bus.log", "ecu.log", "ecu.err.log"))
        run = EtbRun(self, path.resolve(), scenario, folder, control=control)
        self.runs.append(run)
        run._start()
        return run

    def _new_folder(self, stem: str) -> Path:
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem) or "run"
        folder, n = self.folder / name, 1
        while folder.exists():
            n += 1
            folder = self.folder / f"{name}-{n}"
        return folder

    def _attach(self, attached: _Attached) -> None:
        if self._item is None:
            return
        self._item.user_properties.append(("etb_files", ", ".join(str(p) for p in attached.files.values())))
        self._item.user_properties.append(("etb_verdict", f"{attached.scenario}: {attached.verdict}"))
        self._item.stash.setdefault(_RUNS_KEY, []).append(attached)

    def close(self) -> None:
        """Stop every run still going and close everything (the fixture's teardown)."""
        errors: list[BaseException] = []
        for run in self.runs:
            try:
                run._abandon()
            except Exception as error:  # the others are closed all the same
                errors.append(error)
        if errors:
            raise errors[0]


@pytest.fixture(scope="session")
def etb_rig(pytestconfig: pytest.Config) -> EtbRig:
    """The rig the ``--etb-*`` options describe."""
    return pytestconfig.stash[_RIG_KEY]


@pytest.fixture
def etb(etb_rig: EtbRig, request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Etb]:
    """Runs scenarios on the rig for this test: ``etb.run(path)``, ``etb.start(path)``."""
    factory = Etb(etb_rig, tmp_path, request.node if isinstance(request.node, pytest.Item) else None)
    try:
        yield factory
    finally:
        factory.close()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    attached = item.stash.get(_RUNS_KEY, [])
    fresh = [a for a in attached if not a.shown]
    if fresh:
        for a in fresh:
            a.shown = True
        item.add_report_section(call.when, "etcs-hil", "\n".join(_section(a) for a in fresh))
    yield


def _section(attached: _Attached) -> str:
    lines = [f"{attached.scenario}: {attached.verdict.upper()}  {attached.folder}"]
    if attached.note:
        lines.append(f"  {attached.note}")
    lines += [f"  {path.name:12} {path}" for path in attached.files.values()]
    lines += [f"  FAILED {line}" for line in attached.failing]
    return "\n".join(lines)


# -- checks of the test's input --------------------------------------------------------------------


def _kind_error(kind: object) -> Exception:
    from emulator.faults import FaultSpec
    from etcs_common.config import build

    try:
        build(FaultSpec, {"kind": kind}, source="etb", key="fault")
    except ValueError as error:
        return error.with_traceback(None)
    return ValueError(f"etb: unknown fault kind {kind!r}")


def _fault_spec(kind: str, target: str | None, value: float | None, duration_s: float | None) -> Any:
    """The fault as a scenario would declare it, checked the same way (ConfigError), and fit for the frame."""
    __tracebackhide__ = True
    from emulator.faults import KINDS, FaultSpec
    from etcs_common.config import build
    from etcs_common.errors import ConfigError

    if not isinstance(kind, str) or kind not in KINDS:
        raise _kind_error(kind)
    info = KINDS[kind]
    data: dict[str, Any] = {"kind": kind, "target": target or ""}
    problems: list[str] = []
    if duration_s is not None:
        data["duration_s"] = duration_s
        if isinstance(duration_s, (int, float)) and not _RIG_DURATION_STEP_S <= duration_s <= _RIG_DURATION_LIMIT_S:
            problems.append(f"etb: key 'fault.duration_s': ETC_RigFaultCommand carries {_RIG_DURATION_STEP_S:g} to "
                            f"{_RIG_DURATION_LIMIT_S:g} s, but got {duration_s:g}")  # fmt: skip
    if value is not None:
        if info.parameter is None:
            problems.append(f"etb: key 'fault.value': a '{kind}' fault takes no value, but got {value!r}")
        else:
            data[info.parameter] = value
            if isinstance(value, (int, float)) and not abs(value) <= _RIG_VALUE_LIMIT:
                problems.append(f"etb: key 'fault.value': ETC_RigFaultCommand carries |value| up to "
                                f"{_RIG_VALUE_LIMIT:g}, but got {value!r}")  # fmt: skip
    elif info.required:
        problems.append(f"etb: key 'fault.value': required for a '{kind}' fault (its {info.parameter}), but missing")
    if problems:
        raise ConfigError(problems)
    try:
        return build(FaultSpec, data, source="etb", key="fault")
    except ConfigError as error:
        raise error.with_traceback(None) from None


def _describe(predicate: Callable[..., Any]) -> str:
    """The predicate as the test wrote it (a lambda's source, up to its end), for the error."""
    name = getattr(predicate, "__name__", "")
    if name and name != "<lambda>":
        return name
    try:
        source = " ".join(inspect.getsource(predicate).split())
    except (OSError, TypeError):
        return repr(predicate)
    start = source.find("lambda")
    if start < 0:
        return repr(predicate)
    depth, end = 0, len(source)
    for i, char in enumerate(source[start:], start):
        depth += (char in "([{") - (char in ")]}")
        if depth < 0 or (depth == 0 and char == ","):
            end = i
            break
    text = source[start:end].strip()
    return text if len(text) <= 100 else text[:97] + "..."
