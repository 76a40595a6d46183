"""Clocks that drive the emulator node: real time, or lock-step with the controller.

Both take the node, a ``receive(timeout_s)`` callable (usually ``bus.recv``) and a stop
event, so the same node runs against a real ECU in real time, or as fast as the bus
allows and bit-for-bit repeatably in lock-step.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can
import numpy as np

from etcs_common.quantiles import percentile

Receive = Callable[[float], "can.Message | None"]
#: Called by the lock-step clock before each period starts: blocks while the run is paused (emulator.steering).
Gate = Callable[["threading.Event | None"], None]


class Node(Protocol):
    @property
    def finished(self) -> bool: ...

    @property
    def abort(self) -> object | None: ...

    @property
    def commands_this_period(self) -> int: ...

    @property
    def answers_this_period(self) -> int: ...

    @property
    def awaits_answer(self) -> bool: ...

    def publish(self, *, late: bool = False) -> None: ...

    def handle(self, msg: can.Message, offset_s: float = 0.0, *, not_before: float | None = None,
               latency_s: float | None = None) -> bool: ...

    def advance(self) -> None: ...

    def finish(self) -> None: ...


@dataclass
class ClockStats:
    """How well the clock kept its period. Lateness = wake-up time minus deadline."""

    kind: str
    period_s: float
    lateness_ns: list[int] = field(default_factory=list)
    overruns: int = 0  # periods whose work ended after the next deadline
    resyncs: int = 0  # times the schedule was re-based after falling too far behind
    wall_s: float = 0.0
    periods: int = 0
    rt_priority: str = "not requested"  # real time: the SCHED_FIFO priority granted, or why not
    busy_wait: bool = False
    command_waits_timed_out: int = 0  # lock-step: periods advanced without a command

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind,
            "period_s": self.period_s,
            "periods": self.periods,
            "wall_s": round(self.wall_s, 6),
            "realtime_factor": (self.periods * self.period_s / self.wall_s) if self.wall_s > 0 else None,
            "overruns": self.overruns,
            "resyncs": self.resyncs,
        }
        if self.lateness_ns:
            late = np.asarray(self.lateness_ns, dtype=float) / 1000.0
            out.update(
                period_error_p50_us=round(percentile(late, 50), 2),
                period_error_p99_us=round(percentile(late, 99), 2),
                period_error_max_us=round(float(late.max()), 2),
            )
        if self.kind == "lockstep":
            out["command_waits_timed_out"] = self.command_waits_timed_out
        else:
            out["rt_priority"] = self.rt_priority
            out["busy_wait"] = self.busy_wait
        return out


#: Lock-step command modes: a command answers the status before it, or every command
#: advances one period in arrival order (a recorded stream played by canplayer answers
#: no status at all).
LOCKSTEP_COMMANDS: tuple[str, ...] = ("answers", "stream")
#: Frames read at most between two periods when clearing out late commands.
_DRAIN_LIMIT = 256


class LockStepClock:
    """The plant advances exactly one period per command received.

    After publishing period k it waits (up to ``wall_timeout_s`` of wall time) for an
    answer, then advances. A command the ETB rejects (CRC, counter, length, range) answers
    the status too: the period advances on it, the command in force stays, and the ETB's
    command timeout applies as in real time (a firmware whose commands are all rejected
    would otherwise cost a wall timeout per period). Without a controller it still advances, once per wall
    timeout, and the node's plant-time command timeout takes over.

    With ``commands="answers"`` (the default) only an answer to status k advances period
    k: a command sent before status k went out (its frame's timestamp is earlier), or
    still queued once period k has been advanced, answers an earlier status. It is
    dropped and counted (the node's ``stale_commands``), so an ECU that sends a burst of
    extra commands, or answers after a wall timeout, never puts the plant behind it for
    the rest of the run. A burst frame that arrives after status k went out cannot be
    told from status k's answer (the frame says nothing of the status it answers), so
    across processes it advances period k; an ECU that answers only its newest status
    is back in step at its next answer. With ``commands="stream"`` every valid command
    advances one period in the order it arrives.

    ``gate`` (the control API's pause and step) is called before each period starts; it may
    block, and returns when the period may go (or ``stop`` is set).
    """

    kind = "lockstep"

    def __init__(
        self,
        period_s: float,
        wall_timeout_s: float = 1.0,
        *,
        commands: str = "answers",
        wall_time: Callable[[], float] = time.time,
        gate: Gate | None = None,
    ) -> None:
        if commands not in LOCKSTEP_COMMANDS:
            raise ValueError(f"commands: expected one of {LOCKSTEP_COMMANDS}, but got {commands!r}")
        self.period_s = period_s
        self.wall_timeout_s = wall_timeout_s
        self.answers_only = commands == "answers"
        # Frames are stamped on the wall clock (python-can's virtual bus, SocketCAN, UDP).
        self.wall_time = wall_time
        self.gate = gate

    def run(self, node: Node, receive: Receive, stop: threading.Event | None = None) -> ClockStats:
        stats = ClockStats(self.kind, self.period_s)
        begin = time.perf_counter()
        status_sent = self._publish(node, stop)
        published = time.perf_counter()
        while not node.finished and node.abort is None and not (stop is not None and stop.is_set()):
            deadline = time.perf_counter() + self.wall_timeout_s
            # A period whose status never reached the ECU intact (a bus fault dropped, delayed,
            # corrupted or froze it) has no answer to wait for: advance at once, not after the
            # wall timeout (a 150 ms outage would take 150 s).
            answerable = node.awaits_answer or not self.answers_only
            while answerable and node.answers_this_period == 0 and node.abort is None:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    stats.command_waits_timed_out += 1
                    break
                msg = receive(remaining)
                if msg is not None:
                    node.handle(msg, 0.0, not_before=status_sent, latency_s=time.perf_counter() - published)
            node.advance()
            if node.abort is not None:
                break
            stats.periods += 1
            if self.answers_only:
                # Whatever is queued now was sent before the next status: it answers none.
                for _ in range(_DRAIN_LIMIT):
                    if (msg := receive(0.0)) is None:
                        break
                    node.handle(msg, 0.0, not_before=math.inf)
            if not node.finished:
                status_sent = self._publish(node, stop)
                published = time.perf_counter()
        node.finish()
        stats.wall_s = time.perf_counter() - begin
        return stats

    def _publish(self, node: Node, stop: threading.Event | None = None) -> float | None:
        """Publish the period once the gate lets it start; the wall time before, below which no command answers it."""
        if self.gate is not None:
            self.gate(stop)
        sent = self.wall_time() if self.answers_only else None
        node.publish()
        return sent


@dataclass(frozen=True)
class RealTimeOptions:
    """How hard the real-time clock may lean on the machine (both off by default)."""

    rt_priority: int = 0  # SCHED_FIFO priority for the clock's thread, 1-99; 0 = normal
    busy_wait: bool = False  # spin the whole period instead of blocking until 0.3 ms before it


class RealTimeClock:
    """Absolute deadlines on a monotonic nanosecond clock: deadline k = start + k T.

    Between deadlines it blocks in ``receive`` (handing frames over with their arrival
    offset in the period) until ``spin_s`` before the deadline, then spins to it, so the
    wake-up error is the spin loop's, not the OS timer's. Lateness of every wake-up is
    recorded. If the work of a period ends after the next deadline that is an overrun;
    beyond ``max_lag_periods`` behind, the schedule is re-based (a resync) rather than
    racing to catch up (periods run back to back leave the ECU no time to answer, so the
    plant would run open loop on an old command). Plant time stays tick x period either way.

    Frames that came in during the spin are handled before the period is integrated, but
    for at most ``drain_fraction`` of a period: under a flood on the IDs the node listens
    to, the rest waits for the next period rather than holding this one for ever.
    """

    kind = "realtime"

    def __init__(
        self,
        period_s: float,
        *,
        spin_s: float = 0.0003,
        max_lag_periods: int = 3,
        drain_fraction: float = 0.25,
        options: RealTimeOptions = RealTimeOptions(),
        time_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        self.period_ns = round(period_s * 1e9)
        self.period_s = period_s
        # Busy-waiting the whole period keeps the core and its caches hot: on a shared,
        # virtualised machine that halves the per-period work time and removes most of
        # the scheduler's wake-up jitter, at the price of one core.
        self.spin_ns = self.period_ns if options.busy_wait else round(spin_s * 1e9)
        self.options = options
        self.max_lag_periods = max_lag_periods
        self.drain_ns = round(self.period_ns * drain_fraction)
        self.time_ns = time_ns

    def run(self, node: Node, receive: Receive, stop: threading.Event | None = None) -> ClockStats:
        # A thread holding the GIL delays our wake-up by up to the switch interval (5 ms by
        # default); 100 us bounds that while a controller thread shares the process.
        previous_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(previous_switch, 1e-4))
        granted, restore = raise_priority(self.options.rt_priority)
        try:
            stats = self._run(node, receive, stop)
        finally:
            sys.setswitchinterval(previous_switch)
            restore()
        stats.rt_priority = granted
        stats.busy_wait = self.options.busy_wait
        return stats

    def _run(self, node: Node, receive: Receive, stop: threading.Event | None) -> ClockStats:
        now_ns = self.time_ns
        stats = ClockStats(self.kind, self.period_s)
        start = begin = now_ns()
        node.publish()
        # The ECU's time in a period counts from its status on the bus, as from a real throttle
        # body's sample at the deadline: the rig's own work after the deadline (integrating the
        # period, encoding its frames; at most a quarter period, or the period is the rig's
        # fault) is not put in the loop, nor counted in the ECU's latency.
        status_at = now_ns()
        k = 0
        period_start = start
        while not node.finished and node.abort is None and not (stop is not None and stop.is_set()):
            deadline = start + (k + 1) * self.period_ns
            while True:
                remaining = deadline - now_ns()
                if remaining <= self.spin_ns:
                    break
                msg = receive((remaining - self.spin_ns) / 1e9)
                if msg is not None:
                    node.handle(msg, (now_ns() - status_at) / 1e9)
            while now_ns() < deadline:
                # The last fraction of a millisecond is spun (OS timers are too coarse);
                # sched_yield releases the GIL, handing it to other threads (an in-process controller) meanwhile.
                os.sched_yield()
            woke = now_ns()
            stats.lateness_ns.append(woke - deadline)
            drain_until = woke + self.drain_ns
            while now_ns() < drain_until and (msg := receive(0.0)) is not None:  # what came in during the spin
                node.handle(msg, (woke - period_start) / 1e9)
            node.advance()
            if node.abort is not None:
                break
            stats.periods += 1
            if not node.finished:
                # Later than a quarter period after its deadline, the ECU had too little of its period to answer.
                node.publish(late=now_ns() - deadline > self.period_ns // 4)
                status_at = now_ns()
            k += 1
            period_start = deadline
            done = now_ns()
            if done > deadline + self.period_ns:
                stats.overruns += 1
            if done > start + (k + self.max_lag_periods) * self.period_ns:
                stats.resyncs += 1
                start = done - k * self.period_ns
                period_start = done
        node.finish()
        stats.wall_s = (now_ns() - begin) / 1e9
        return stats


def raise_priority(priority: int) -> tuple[str, Callable[[], None]]:
    """Ask for SCHED_FIFO at ``priority`` for this thread; say what was granted, and how to undo it.

    On a loaded machine a normal-priority thread is preempted for milliseconds at a time;
    a real-time one is not (measured: p99 wake-up error 2 ms -> 30 us). It needs root or
    CAP_SYS_NICE; without them the clock runs at normal priority and says so.
    """
    if priority <= 0:
        return "not requested", lambda: None
    if not hasattr(os, "sched_setscheduler"):
        return "unavailable on this OS", lambda: None
    previous_policy = os.sched_getscheduler(0)
    previous = os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return f"denied ({exc.strerror}): needs root or CAP_SYS_NICE", lambda: None

    def restore() -> None:
        os.sched_setscheduler(0, previous_policy, previous)

    return f"SCHED_FIFO {priority}", restore
