"""The live rig of a run in a process of its own: the monitor and the server, away from the loop's interpreter.

Measured (``benchmarks/live_cost.py``, 1 kHz real time, 2 cores): with the LiveMonitor and the
server as threads of the emulator's process, ``--control`` alone, no client, cost the loop
about 4 500 overruns in 8 000 periods against about 10 without: decoding and judging the run
holds Python's interpreter lock for milliseconds at a time, and the loop waits for it however
high its priority. So the monitor and the server run in a child process (this module's
:func:`serve_in_child`); the emulator's process keeps only what must be there:

* the :class:`~emulator.steering.Steering` (the loop applies its actions at period starts);
* a :class:`FrameForwarder`: a listener of the node's frames that appends each to a deque (the
  loop never waits), and a thread that sends them to the child in batches every
  :data:`BATCH_S` over a pipe;
* a thread answering the child's requests of the Steering (one at a time), blocked in the
  pipe's read between them; the Steering's state goes with every batch of frames and every
  answer, so the page's and the scripts' reads of the state wake nothing here.

The child serves the page, the state, the stream and the control API (:mod:`hil.live.server`)
with a :class:`SteeringProxy` that makes each call of the Steering over the pipe. It ignores
SIGINT and SIGTERM (a Ctrl-C reaches the whole process group: the emulator decides when the
live rig ends) and exits when its pipes close, so it never outlives the run.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from emulator.clocks import raise_priority
from emulator.steering import SteeringError
from etcs_common.errors import ConfigError

if TYPE_CHECKING:
    from emulator.scenario import Scenario
    from emulator.steering import Steering
    from hil.live.server import Limits

#: How often the forwarder sends the frames gathered (the page's stream pushes at most 30 a second).
BATCH_S = 0.02
#: The most frames one message to the child carries.
CHUNK = 64
#: How long the child may take to import, start its server and say where it listens.
START_TIMEOUT_S = 120.0
#: How long the child may take to finish once the run is over.
STOP_TIMEOUT_S = 10.0
#: How long the page is still served once the run is over, so its stream pushes the final state.
LINGER_S = 1.0
#: The Steering's methods the child may call (its request side, state and record).
STEERING_CALLS = frozenset({
    "set_stimulus", "clear_stimulus", "inject_fault", "clear_fault", "mark", "start_capture", "stop_capture",
    "pause", "resume", "step", "state", "record",
})  # fmt: skip


def frame_tuple(msg: can.Message) -> tuple[Any, ...]:
    """A frame as plain values (cheap to make in the loop's thread, to pickle, and to rebuild)."""
    return (msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
            msg.is_fd, msg.bitrate_switch, msg.dlc, bytes(msg.data), msg.channel, msg.is_rx)  # fmt: skip


def frame_of(values: tuple[Any, ...]) -> can.Message:
    ts, frame_id, extended, remote, error, fd, brs, dlc, data, channel, is_rx = values
    return can.Message(timestamp=ts, arbitration_id=frame_id, is_extended_id=extended, is_remote_frame=remote,
                       is_error_frame=error, is_fd=fd, bitrate_switch=brs, dlc=dlc, data=data, channel=channel,
                       is_rx=is_rx, check=False)  # fmt: skip


class FrameForwarder:
    """The node's frames to the child, in batches.

    :meth:`on_message_received` appends under a lock nobody holds for long (a list swap). The
    forwarding thread is woken by :meth:`idle`, which the loop calls just before it waits for a
    frame (its ``progress`` hook): the batch is then pickled and written while the loop's thread
    sleeps, not while it works (a thread that wakes while the loop works takes the interpreter
    from it after the switch interval, which is what a 1 kHz loop cannot spare).
    """

    def __init__(self, conn: Connection, state: Callable[[], dict[str, Any]] | None = None, *,
                 priority: int = 0) -> None:  # fmt: skip
        self._conn = conn
        self._state = state
        self._priority = priority
        self._frames: list[tuple[Any, ...]] = []
        self._lock = threading.Lock()
        self._due = threading.Event()
        self._next_s = 0.0
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="etcs-live-frames", daemon=True)
        self._thread.start()

    def on_message_received(self, msg: can.Message) -> None:
        values = frame_tuple(msg)
        with self._lock:
            self._frames.append(values)

    def idle(self, _tick: int = 0) -> None:
        """The loop is about to wait: send what came if a batch is due (every BATCH_S)."""
        now = time.monotonic()
        if now >= self._next_s:
            self._next_s = now + BATCH_S
            self._due.set()

    def _send(self) -> bool:
        with self._lock:
            batch, self._frames = self._frames, []
        for start in range(0, len(batch), CHUNK):
            # At most CHUNK frames a message: pickling one holds the interpreter lock for its whole
            # length (about 25 us for 64 frames here).
            try:
                self._conn.send(("frames", batch[start : start + CHUNK]))
            except (OSError, ValueError):  # the child went away: the run goes on without its page
                return False
        if self._state is not None:  # the steering's state with each batch: the child never has to ask
            try:
                self._conn.send(("state", self._state()))
            except (OSError, ValueError):
                return False
        return True

    def _run(self) -> None:
        raise_priority(self._priority)
        # Woken by idle(); without it (a loop that never waits) every BATCH_S all the same.
        while True:
            self._due.wait(10 * BATCH_S)
            self._due.clear()
            if self._closing or not self._send():
                return

    def close(self) -> None:
        """Send what is left, then say the run is over."""
        self._closing = True
        self._due.set()
        self._thread.join()
        if self._send():
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(("end",))


class SteeringServer:
    """Answers the child's calls of the Steering, one at a time, on a thread of the emulator's process."""

    def __init__(self, conn: Connection, steering: Steering, *, priority: int = 0) -> None:
        self._conn = conn
        self._steering = steering
        self._priority = priority
        self._thread = threading.Thread(target=self._run, name="etcs-live-steering", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        raise_priority(self._priority)
        while True:
            try:
                name, args = self._conn.recv()
            except (EOFError, OSError):
                return
            try:
                if name not in STEERING_CALLS:
                    raise ValueError(f"not a call of the Steering: {name!r}")
                answer: tuple[Any, ...] = ("ok", getattr(self._steering, name)(*args), self._steering.state())
            except SteeringError as exc:
                answer = ("refused", exc.problems, exc.refusal, self._steering.state())
            except ConfigError as exc:
                answer = ("refused", exc.problems, "invalid", self._steering.state())
            except Exception as exc:  # a bug of ours: the child says it as a 500, the run goes on
                answer = ("failed", f"{type(exc).__name__}: {exc}")
            try:
                self._conn.send(answer)
            except (OSError, ValueError):
                return

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout_s)


class SteeringProxy:
    """The Steering as the child's server calls it: each request made in the emulator's process, over the pipe.

    In real time, :meth:`state` answers from the latest state the emulator's process sent (with
    each batch of frames, at most BATCH_S old, and with the answer to each request): reading it
    wakes nothing in that process. In lock-step, where no deadline can be missed, it asks, so a
    script that steps the run reads exactly where it stands.
    """

    def __init__(self, conn: Connection, *, cached_state: bool) -> None:
        self._conn = conn
        self._lock = threading.Lock()
        self._cached = cached_state
        self._state: dict[str, Any] = {}

    def cache(self, state: dict[str, Any]) -> None:
        self._state = state

    def _call(self, name: str, *args: Any) -> Any:
        with self._lock:
            try:
                self._conn.send((name, args))
                answer = self._conn.recv()
            except (EOFError, OSError) as exc:
                raise SteeringError(["control: the run is over"], "conflict") from exc
        if answer[0] == "ok":
            self._state = answer[2]
            return answer[1]
        if answer[0] == "refused":
            self._state = answer[3]
            raise SteeringError(list(answer[1]), answer[2])
        raise RuntimeError(answer[1])

    def set_stimulus(self, data: Mapping[str, Any]) -> dict[str, Any]:
        return dict(self._call("set_stimulus", dict(data)))

    def clear_stimulus(self) -> dict[str, Any]:
        return dict(self._call("clear_stimulus"))

    def inject_fault(self, data: Mapping[str, Any]) -> dict[str, Any]:
        return dict(self._call("inject_fault", dict(data)))

    def clear_fault(self, fault_id: int | None) -> dict[str, Any]:
        return dict(self._call("clear_fault", fault_id))

    def mark(self, label: str) -> dict[str, Any]:
        return dict(self._call("mark", label))

    def start_capture(self, name: str) -> dict[str, Any]:
        return dict(self._call("start_capture", name))

    def stop_capture(self, name: str) -> dict[str, Any]:
        return dict(self._call("stop_capture", name))

    def pause(self) -> dict[str, Any]:
        return dict(self._call("pause"))

    def resume(self) -> dict[str, Any]:
        return dict(self._call("resume"))

    def step(self, periods: int = 1) -> dict[str, Any]:
        return dict(self._call("step", periods))

    def state(self) -> dict[str, Any]:
        return dict(self._state) if self._cached and self._state else dict(self._call("state"))

    def record(self) -> list[dict[str, Any]]:
        return list(self._call("record"))


@dataclass(frozen=True)
class ChildConfig:
    """What the child needs to build its monitor and server (picklable: the child is spawned)."""

    host: str
    port: int
    token: str | None
    scenario: Scenario
    layout_path: Path | None
    late_share: float
    limits: Limits
    info: dict[str, Any]


def child_main(config: ChildConfig, frames: Connection, calls: Connection | None, ready: Connection) -> None:
    """The child: the monitor fed from ``frames``, the server; ``ready`` gets its URL or its one-line error."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from dbc.contract import load_contract
    from dbc.layout import load_layout
    from hil.live.monitor import LiveMonitor
    from hil.live.server import serve

    try:
        layout = load_layout(config.layout_path, "monitor") if config.layout_path is not None else None
        monitor = LiveMonitor(load_contract(), layout=layout, scenario=config.scenario, late_share=config.late_share,
                              name=config.scenario.name)  # fmt: skip
        monitor.start()
        realtime = config.info.get("clock") == "realtime"
        steering = SteeringProxy(calls, cached_state=realtime) if calls is not None else None
        try:
            server = serve(monitor, steering, host=config.host, port=config.port, token=config.token,
                           limits=config.limits, info=config.info)  # fmt: skip
        except BaseException:
            monitor.stop()
            raise
    except ConfigError as exc:
        ready.send(("error", exc.problems))
        return
    ready.send(("ready", server.url))
    ended = False
    try:
        while True:
            try:
                message = frames.recv()
            except (EOFError, OSError):
                break
            if message[0] == "state":
                if steering is not None:
                    steering.cache(message[1])
                continue
            if message[0] != "frames":
                ended = message[0] == "end"
                break
            for values in message[1]:
                monitor.on_message_received(frame_of(values))
    finally:
        monitor.stop()  # the last frames decoded and judged
        if ended:  # the page gets the run's final state before the server goes
            time.sleep(LINGER_S)
        server.close()


@dataclass
class ChildRig:
    """The child process of one run's live rig, and the emulator-side ends of its pipes."""

    process: Any
    url: str
    forwarder: FrameForwarder
    steering_server: SteeringServer | None

    def close(self) -> None:
        """The last frames, then the end; the child is waited for (and killed past STOP_TIMEOUT_S)."""
        try:
            self.forwarder.close()
        finally:
            self.process.join(STOP_TIMEOUT_S)
            if self.process.is_alive():
                self.process.kill()
                self.process.join()
            if self.steering_server is not None:
                self.steering_server.join(STOP_TIMEOUT_S)


def serve_in_child(config: ChildConfig, steering: Steering | None, *, priority: int = 0) -> ChildRig:
    """Start the child; return once it listens. ConfigError (one line) if it cannot.

    ``priority``: SCHED_FIFO for the two threads this leaves in the emulator's process (0: none).
    Under a real-time loop they need one: a normal thread that holds the interpreter lock when a
    browser or any other process preempts it keeps the loop waiting for as long (priority
    inversion); the loop's own priority is one above, so they never preempt it.
    """
    context = multiprocessing.get_context("spawn")  # no fork of a process with threads and numba in it
    frames_child, frames_parent = context.Pipe(duplex=False)
    ready_parent, ready_child = context.Pipe(duplex=False)
    calls_parent, calls_child = context.Pipe() if steering is not None else (None, None)
    process = context.Process(target=child_main, args=(config, frames_child, calls_child, ready_child),
                              name="etcs-live", daemon=True)  # fmt: skip
    process.start()
    frames_child.close()
    ready_child.close()
    if calls_child is not None:
        calls_child.close()
    try:
        if not ready_parent.poll(START_TIMEOUT_S):
            raise ConfigError([f"--control: the live rig's process did not start in {START_TIMEOUT_S:g} s"])
        try:
            answer = ready_parent.recv()
        except EOFError as exc:
            ended = f"--control: the live rig's process ended as it started (exit {process.exitcode})"
            raise ConfigError([ended]) from exc
    except BaseException:
        process.kill()
        process.join()
        raise
    if answer[0] == "error":
        process.join(STOP_TIMEOUT_S)
        raise ConfigError(list(answer[1]))
    steering_server = (
        SteeringServer(calls_parent, steering, priority=priority) if steering is not None and calls_parent else None
    )
    forwarder = FrameForwarder(frames_parent, steering.state if steering is not None else None, priority=priority)
    return ChildRig(process, answer[1], forwarder, steering_server)


__all__ = ["ChildConfig", "ChildRig", "FrameForwarder", "SteeringProxy", "serve_in_child"]
