"""One emulator session on an open bus: node + clock + bus log, shut down cleanly."""

from __future__ import annotations

import gc
import gzip
import io
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageWriter, TextIOMessageWriter

from dbc.contract import Contract
from dbc.mapping import BusMapping
from emulator.answers import EcuAnswers
from emulator.clocks import ClockStats, Gate, LockStepClock, RealTimeClock, RealTimeOptions
from emulator.faults import FaultLogEntry
from emulator.model.period import integrator_for
from emulator.node import EmulatorNode, status_cycle_note
from emulator.scenario import Scenario
from emulator.steering import Steering
from emulator.trace import Trace
from etcs_common.errors import Abort
from etcs_common.heartbeat import Heartbeat
from etcs_common.sending import PatientSender
from etcs_common.text import program_name

Receive = Callable[[float], can.Message | None]


@dataclass(frozen=True)
class EmulatorResult:
    trace: Trace
    clock: ClockStats
    receive: dict[str, Any]
    impacts: int
    peak_impact_speed_rad_s: float
    frames_sent: int
    completed: bool  # False if stopped (by a signal, or an abort) before the scenario ended
    stale_commands: int = 0  # lock-step: valid commands that answered no status, dropped
    abort: Abort | None = None  # why the run stopped early, if it was not a signal
    faults: tuple[FaultLogEntry, ...] = ()  # every injected fault: window as it happened, counts
    rig_commands: dict[str, Any] = field(default_factory=dict)  # ETC_RigFaultCommand: applied/ignored/refused
    plant_engine: str = "reference"  # the period integrator's: "compiled" (numba) or "reference" (pure Python)
    send: dict[str, Any] = field(default_factory=dict)  # the patient sender's counts: sent, retried, dropped
    answers: EcuAnswers = field(default_factory=EcuAnswers.empty)  # what the ECU answered, period by period

    def summary(self) -> dict[str, Any]:
        """The run's summary (report.json's ``bus``; the fault log goes to its top-level ``faults``)."""
        return {
            "completed": self.completed,
            "aborted": self.abort.reason if self.abort is not None else None,
            "frames_sent": self.frames_sent,
            "send": self.send,
            "stale_commands": self.stale_commands,
            "emulator_receive": self.receive,
            "end_stop_impacts": self.impacts,
            "peak_impact_speed_rad_s": self.peak_impact_speed_rad_s,
            "rig_commands": self.rig_commands,
            "plant_engine": self.plant_engine,
        }


def make_clock(
    kind: str,
    scenario: Scenario,
    *,
    lockstep_wall_timeout_s: float = 1.0,
    lockstep_commands: str = "answers",
    realtime: RealTimeOptions = RealTimeOptions(),
    gate: Gate | None = None,
) -> LockStepClock | RealTimeClock:
    """The clock of ``kind``; ``gate`` (lock-step only: a real-time clock never waits) holds it before a period."""
    if kind == "lockstep":
        return LockStepClock(
            scenario.control_period_s, wall_timeout_s=lockstep_wall_timeout_s, commands=lockstep_commands, gate=gate
        )
    return RealTimeClock(scenario.control_period_s, options=realtime)


#: Log formats python-can writes, by suffix (each also ``.gz`` but BLF); the suffix picks one.
LOG_FORMATS = {".log": "candump -L", ".asc": "Vector ASC", ".blf": "Vector BLF", ".trc": "PEAK TRC", ".csv": "CSV"}


def log_format_problem(path: Path) -> str | None:
    """Why python-can cannot write a log at ``path`` (its suffix), or None."""
    suffixes = [s.lower() for s in path.suffixes]
    compressed = bool(suffixes) and suffixes[-1] == ".gz"
    suffix = (suffixes[-2] if len(suffixes) > 1 else "") if compressed else (suffixes[-1] if suffixes else "")
    if suffix in LOG_FORMATS and not (compressed and suffix == ".blf"):
        return None
    known = ", ".join(LOG_FORMATS)
    return f"expected a log file name ending in {known} (or .gz of one but .blf), but got {path.name!r}"


#: A candump line's end: received or sent (python-can's CanutilsLogWriter).
_RX_END, _TX_END = " R\n", " T\n"

#: python-can's writer of each format (what ``can.Logger`` picks by suffix).
_WRITERS: dict[str, type[Any]] = {
    ".log": can.CanutilsLogWriter, ".asc": can.ASCWriter, ".blf": can.BLFWriter, ".trc": can.TRCWriter,
    ".csv": can.CSVWriter,
}  # fmt: skip


class LogWriter(can.Listener):
    """python-can's writer for a log's format, on a file this process created fresh at the log's name.

    Not ``can.Logger(name)``: that opens the name as it finds it, through a link planted there
    (see :func:`etcs_common.files.open_fresh`). ``stop()`` flushes and closes everything.
    """

    def __init__(self, path: Path, channel_name: str) -> None:
        from etcs_common.files import open_fresh

        problem = log_format_problem(path)
        if problem is not None:
            raise ValueError(problem)
        suffixes = [s.lower() for s in path.suffixes]
        compressed = suffixes[-1] == ".gz"
        writer_class = _WRITERS[suffixes[-2] if compressed else suffixes[-1]]
        options = {"channel": channel_name} if writer_class is can.CanutilsLogWriter else {}
        self._raw = open_fresh(path)
        file: Any = gzip.GzipFile(fileobj=self._raw, mode="wb") if compressed else self._raw
        if issubclass(writer_class, TextIOMessageWriter):
            file = io.TextIOWrapper(file, encoding="utf-8")
        self.writer: MessageWriter = writer_class(file=file, **options)

    def on_message_received(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)

    def channel_free_listener(self) -> Callable[[can.Message], None]:
        """``channel_free(self.on_message_received)``, and for a candump log python-can's line made here, in one call.

        A run logs every frame it sends and takes, so this is per frame. The frames of a run
        (classical, standard identifier, data) get ``CanutilsLogWriter``'s very line (tested byte
        for byte against it); the first frame and any other kind go through the writer itself.
        """
        writer = self.writer
        if type(writer) is not can.CanutilsLogWriter:
            return channel_free(self.on_message_received)
        candump = writer
        base, write = candump.on_message_received, candump.file.write
        channel = candump.channel
        if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
            channel = f"can{channel}"  # as the writer names a numbered channel

        # The frames of a lock-step period share one stamp, and a run has a handful of IDs: both texts are kept.
        heads: dict[int, str] = {}
        stamp: float | None = None
        stamp_text = ""

        def write_frame(msg: can.Message) -> None:
            nonlocal stamp, stamp_text
            msg.channel = None  # as channel_free: the writer's own name, stable across runs
            first = candump.last_timestamp  # the writer keeps its first frame's stamp: none goes before it
            if first is None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
                base(msg)
                return
            timestamp = msg.timestamp
            if timestamp is None or timestamp < first:
                timestamp = first
            if timestamp != stamp or not timestamp:  # 0.0 and -0.0 are equal, not written alike
                stamp, stamp_text = timestamp, f"({timestamp:f}) {channel} "
            head = heads.get(msg.arbitration_id)
            if head is None:
                head = heads[msg.arbitration_id] = f"{msg.arbitration_id:03X}#"
            write(f"{stamp_text}{head}{msg.data.hex().upper()}{_RX_END if msg.is_rx else _TX_END}")

        return write_frame

    def comment(self, text: str, timestamp: float) -> None:
        """A comment line in the log where the format has one: ASC (an event line), BLF (a global marker).

        Nowhere else: candump, TRC and CSV logs have no comment python-can writes (TRC's
        ``log_event`` writes its frame lines), so an event mark is not in them.
        """
        if isinstance(self.writer, can.ASCWriter):
            self.writer.log_event(text, timestamp)
        elif isinstance(self.writer, can.BLFWriter):  # its markers are ASCII (python-can encodes them so off Windows)
            self.writer.log_event(text.encode("ascii", "backslashreplace").decode("ascii"), timestamp)

    def stop(self) -> None:
        try:
            self.writer.stop()
        finally:
            self._raw.close()  # a GzipFile leaves the file it was given open


def open_log_writer(path: Path, channel_name: str) -> LogWriter:
    """python-can's writer for ``path``'s suffix; candump logs name ``channel_name``.

    Only a candump log names its channel by text; ASC/BLF/TRC number channels, and a frame
    without a channel gets the writer's default.
    """
    return LogWriter(path, channel_name)


class CaptureSet:
    """The control API's extra captures: a candump log of every frame sent and received, from start to stop.

    Each is ``<folder>/<name>.log``, written fresh (:class:`LogWriter`); all still open are closed
    at the end of the run. The node calls :meth:`start` and :meth:`stop` at a period's start.
    """

    def __init__(self, folder: Path | None, channel_name: str) -> None:
        self._folder = folder
        self._channel = channel_name
        self._open: dict[str, LogWriter] = {}
        self._writers: tuple[LogWriter, ...] = ()

    def start(self, name: str) -> str | None:
        """Open capture ``name``; the problem, if it cannot be (no folder, the file system's refusal)."""
        if self._folder is None:
            return "the run has no captures folder"
        if name in self._open:
            return f"capture '{name}' is open already"
        try:
            self._folder.mkdir(parents=True, exist_ok=True)
            self._open[name] = LogWriter(self._folder / f"{name}.log", self._channel)
        except OSError as exc:
            return f"cannot write {name}.log ({exc.strerror or exc})"
        self._writers = tuple(self._open.values())
        return None

    def stop(self, name: str) -> None:
        writer = self._open.pop(name, None)
        self._writers = tuple(self._open.values())
        if writer is not None:
            writer.stop()

    def on_message_received(self, msg: can.Message) -> None:
        for writer in self._writers:
            writer.on_message_received(msg)

    def close(self) -> None:
        for name in list(self._open):
            self.stop(name)


def channel_free(write: Callable[[can.Message], None]) -> Callable[[can.Message], None]:
    """``write`` with the frame's channel cleared: the writer names it its own way (-c), stable across runs."""

    def write_frame(msg: can.Message) -> None:
        msg.channel = None
        write(msg)

    return write_frame


def run_emulator(
    bus: can.BusABC,
    scenario: Scenario,
    contract: Contract,
    clock_kind: str,
    *,
    log_path: Path | None = None,
    channel_name: str = "can0",
    stop: threading.Event | None = None,
    lockstep_wall_timeout_s: float = 1.0,
    lockstep_commands: str = "answers",
    receive: Receive | None = None,
    realtime: RealTimeOptions = RealTimeOptions(),
    on_ready: Callable[[], None] | None = None,
    heartbeat: Heartbeat | None = None,
    layout: BusMapping | None = None,
    progress: Callable[[int], None] | None = None,
    steering: Steering | None = None,
    captures_dir: Path | None = None,
    extra_listeners: Sequence[Callable[[can.Message], Any]] = (),
) -> EmulatorResult:
    """Run the scenario to its end (or until ``stop``); the bus log is flushed in every case.

    ``steering``: the control API's steering of the run (:mod:`emulator.steering`): its actions
    take effect at the start of a period; in lock-step it pauses and steps the clock. Its
    captures go into ``captures_dir`` (None: a capture is refused). Event marks (the steering's,
    the scenario's ``events:``) go into the bus log as comments where its format has them.

    ``extra_listeners`` get every frame the node sends and takes, after the bus log (a live monitor's
    queue: each must return at once, the loop calls it per frame).
    ``layout``: the bus layout to speak (a mapping); None: the built-in contract's.
    ``progress`` is told the periods done, on every receive (it rate-limits itself).

    ``on_ready`` is called once everything is set up, just before the clock starts.
    ``heartbeat`` is touched while the clock runs (every receive; it rate-limits itself).
    """
    _note_once(status_cycle_note(scenario, contract))
    writer = open_log_writer(log_path, channel_name) if log_path is not None else None
    listeners = [writer.channel_free_listener()] if writer is not None else []
    captures = CaptureSet(captures_dir, channel_name) if steering is not None else None
    if captures is not None:
        listeners.append(channel_free(captures.on_message_received))
    listeners.extend(extra_listeners)
    if steering is not None:
        steering.attach(captures=captures_dir is not None, layout_name=layout.path.name if layout else None)
    integrator = integrator_for(clock_kind, scenario.ticks, fmu=scenario.plant.fmu is not None)
    if scenario.plant.fmu is None:  # an FMU is instantiated once, by the node
        integrator.warm_up(scenario.plant_model())
    send = PatientSender(bus)
    node = EmulatorNode(
        scenario, contract, send, listeners=listeners,
        plant_timestamps=clock_kind == "lockstep", wall_time=time.time, integrator=integrator, layout=layout,
        steering=steering, captures=captures, on_event=writer.comment if writer is not None else None,
    )  # fmt: skip
    # Only the frames the node looks at reach it (kernel filters on SocketCAN).
    bus.set_filters(node.receiver.can_filters())
    clock = make_clock(
        clock_kind, scenario, lockstep_wall_timeout_s=lockstep_wall_timeout_s, lockstep_commands=lockstep_commands,
        realtime=realtime, gate=_gate(steering, node) if steering is not None and clock_kind == "lockstep" else None,
    )  # fmt: skip
    receive_frame: Receive = receive or bus.recv
    if heartbeat is not None:
        receive_frame = _beating(receive_frame, heartbeat)
    if progress is not None:
        receive_frame = _reporting(receive_frame, node, progress)
    try:
        if on_ready is not None:
            on_ready()
        # What the set-up made lives through the run (numba's compiler, once loaded, is most of it): out of the
        # collector's sight while the clock runs, a full collection walks only what the run makes. In 50 s of
        # case 2 the loop made one of 96 ms before; in real time that is a stall of about 100 periods.
        gc.freeze()
        try:
            stats = clock.run(node, receive_frame, stop)
        finally:
            gc.unfreeze()
    finally:
        if steering is not None:
            steering.close()
        if captures is not None:
            captures.close()
        if heartbeat is not None:
            heartbeat.close()
        if writer is not None:
            writer.stop()
    return EmulatorResult(
        trace=node.trace(),
        clock=stats,
        receive=node.receiver.stats.as_dict(),
        impacts=node.impacts.count,
        peak_impact_speed_rad_s=node.impacts.peak_speed_rad_s,
        frames_sent=node.frames_sent,
        completed=node.finished,
        stale_commands=node.stale_commands,
        abort=node.abort,
        faults=node.faults.log(),
        rig_commands={**node.faults.rig_commands, "refusals": list(node.faults.refusals)},
        plant_engine=node.integrator.engine,
        send=send.as_dict(),
        answers=node.answers.record(),
    )


#: The notes already said by this process: a sweep's thousand runs at one period say it once.
_NOTES_SAID: set[str] = set()


def _note_once(note: str) -> None:
    if note and note not in _NOTES_SAID:
        _NOTES_SAID.add(note)
        print(f"{program_name()}: note: {note}", file=sys.stderr)


def _gate(steering: Steering, node: EmulatorNode) -> Gate:
    """The lock-step clock's gate: the steering's, at the node's tick."""

    def gate(stop: threading.Event | None) -> None:
        steering.gate(node.tick, stop)

    return gate


def _reporting(receive: Receive, node: EmulatorNode, progress: Callable[[int], None]) -> Receive:
    """``receive`` that tells ``progress`` the periods done first (every period calls it)."""

    def receive_and_report(timeout_s: float) -> can.Message | None:
        progress(node.tick)
        return receive(timeout_s)

    return receive_and_report


def _beating(receive: Receive, heartbeat: Heartbeat) -> Receive:
    """``receive`` that touches the heartbeat first: every period calls it, so the file says the clock runs."""
    beat = heartbeat.beat

    def receive_and_beat(timeout_s: float) -> can.Message | None:
        beat()
        return receive(timeout_s)

    return receive_and_beat
