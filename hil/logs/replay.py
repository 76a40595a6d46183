"""Put a recorded log's frames back onto a CAN bus, with the recorded timing (``etcs-hil replay``).

The log is read lazily with the project's damaged-log-safe reader (any format python-can
reads), one frame at a time, so a log of any length replays in bounded memory. Frame k goes
out at the absolute deadline ``anchor + (ts_k - ts_first) / speed`` of a monotonic clock: the
replay sleeps until :data:`SPIN_S` before it and spins the rest (``--no-spin``: sleeps only).
A frame whose deadline has passed goes out at once; the deadlines never move, so a late frame
never delays the schedule of the next ones (no drift, no catch-up pause).

The timing core (:func:`replay`) takes its clock (``monotonic``, ``sleep``), its frame source
and its sender as parameters: the tests run it on a fake clock and check every deadline.
"""

from __future__ import annotations

import array
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from etcs_common.text import shorten_path

if TYPE_CHECKING:
    import can

#: Before each deadline the replay sleeps until this long before it, then spins: time.sleep
#: wakes 50-100 µs late on Linux, a spin of 0.3 ms costs little and lands within a few µs.
SPIN_S = 0.0003
#: Longest single sleep: a signal sets the stop event, and a long gap in the log ends this soon after.
MAX_SLEEP_S = 0.05
#: How long one send may block (a real adapter with no one to acknowledge): then the frame counts as refused.
SEND_TIMEOUT_S = 0.5
#: Classical data frames refused in a row before the replay gives up (the bus is down, not one odd frame).
MAX_REFUSED_IN_A_ROW = 100
#: Distinct log channels counted by name; more are counted together (a hostile log may name thousands).
MAX_LOG_CHANNELS = 64
OTHER_CHANNELS = "(others)"
#: Frame kinds, as counted: an error frame, a CAN FD frame, a classical remote frame, a classical data frame.
KINDS = ("data", "remote", "error", "fd")
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
_REASON_CHARS = 120
#: The command's default --max-gap [s]: a longer pause between frames (a capture left running, a
#: stamp years off) is shortened to it, as canplayer -s skips gaps longer than its argument. Long
#: enough to keep every silence an ECU's timeouts are tested with (they are tens of ms to a few s).
MAX_GAP_S = 10.0
#: The longest replay planned (passes x the selection's span / --speed, after --max-gap): beyond it
#: a replay would outlast any test bench, so it is refused before the bus is opened.
MAX_PLANNED_S = 7 * 86400.0


# --- which frames go out ------------------------------------------------------------------------


@dataclass(frozen=True)
class IdFilter:
    """candump's ``ID:MASK``: a frame of the filter's kind passes when ``frame_id & mask == can_id & mask``."""

    can_id: int
    mask: int
    extended: bool

    def matches(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return is_extended_id == self.extended and (arbitration_id & self.mask) == (self.can_id & self.mask)


def parse_filters(text: str) -> tuple[IdFilter, ...]:
    """``ID[:MASK][,ID[:MASK]...]`` in hexadecimal, as candump's ``-f``; raises ValueError with one line.

    An ID written with more than 3 hex digits (``000000F0``, candump's 8-digit form) is a 29-bit
    extended ID and passes extended frames only; up to 3 digits, standard frames only. MASK
    defaults to every bit of the ID's kind (an exact match).
    """
    filters = []
    for item in text.split(","):
        id_text, sep, mask_text = item.strip().partition(":")
        can_id, id_digits = _hex(id_text, "ID")
        extended = id_digits > 3
        limit = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
        if can_id > limit:
            raise ValueError(
                f"expected a standard ID of at most 7FF (up to 3 hex digits) or an extended ID of at most "
                f"1FFFFFFF (4 to 8 digits), but got {id_text[:40]!r}"
            )
        mask = limit
        if sep:
            mask, _ = _hex(mask_text, "MASK")
            if mask > MAX_EXTENDED_ID:
                raise ValueError(f"expected a MASK of at most 1FFFFFFF, but got {mask_text[:40]!r}")
        filters.append(IdFilter(can_id, mask, extended))
    return tuple(filters)


def _hex(text: str, what: str) -> tuple[int, int]:
    digits = text.strip()
    if digits[:2].lower() == "0x":
        digits = digits[2:]
    if not digits or len(digits) > 8 or any(c not in "0123456789abcdefABCDEF" for c in digits):
        raise ValueError(
            f"expected {what} as 1 to 8 hex digits (as candump -f: 0F0, 18DAF110:1FFFF00), but got {text[:40]!r}"
        )
    return int(digits, 16), len(digits)


@dataclass(frozen=True)
class Selection:
    """Which frames of the log are replayed: a time window, one log channel, ID filters (any may match)."""

    filters: tuple[IdFilter, ...] = ()
    start_s: float = 0.0  # seconds after the log's first frame
    stop_s: float = math.inf
    log_channel: str | None = None  # as python-can reads it: candump's "can0", an .asc/.blf channel number


#: What :func:`left_out_by` says of the first frame past ``--stop``: the pass ends there.
PAST_STOP = "past_stop"


def left_out_by(selection: Selection, since_start_s: float, channel: str, msg: can.Message) -> str | None:
    """Why ``msg`` is not replayed ("range", PAST_STOP, "log_channel", "filter"), or None when it is."""
    if since_start_s > selection.stop_s:
        return PAST_STOP
    if since_start_s < selection.start_s:
        return "range"
    if selection.log_channel is not None and channel != selection.log_channel:
        return "log_channel"
    filters = selection.filters
    if filters and not any(f.matches(msg.arbitration_id, msg.is_extended_id) for f in filters):
        return "filter"
    return None


@dataclass(frozen=True)
class ReplayPlan:
    """One pass over the log, read before the replay: what it will send and how long it will take."""

    frames: int  # frames selected
    span_s: float  # the selection's span in log time, gaps longer than --max-gap shortened
    min_offset_s: float  # the earliest offset of a frame from the first (below 0: stamps going back)
    gaps_shortened: int
    gap_time_removed_s: float
    first_ts: float = 0.0  # the first selected frame's timestamp, and the extremes of the selection's
    min_ts: float = 0.0
    max_ts: float = 0.0

    @property
    def schedulable(self) -> bool:
        """Whether every offset is a finite number (timestamps of ±1e308 overflow the subtraction)."""
        return math.isfinite(self.span_s) and math.isfinite(self.min_offset_s)

    def duration_s(self, passes: int, speed: float) -> float:
        """The planned wall time of ``passes`` passes at ``speed``, each one mean frame interval after the last."""
        gap = self.span_s / (self.frames - 1) if self.frames > 1 else 0.0
        return (passes * self.span_s + (passes - 1) * gap) / speed


def plan_replay(messages: Iterable[can.Message], selection: Selection, max_gap_s: float) -> ReplayPlan:
    """The plan of one pass over ``messages``: as :func:`replay` selects and times them.

    Read before the run starts: a signal then unwinds at once (etcs_common.cli's handlers).
    """
    log_t0: float | None = None
    timeline: Timeline | None = None
    frames = 0
    span = low = first_ts = min_ts = max_ts = 0.0
    for msg in messages:
        ts = msg.timestamp
        if log_t0 is None:
            log_t0 = ts
        left_out = left_out_by(selection, ts - log_t0, str(msg.channel), msg)
        if left_out == PAST_STOP:
            break
        if left_out is not None:
            continue
        if timeline is None:
            timeline = Timeline(ts, max_gap_s)
            first_ts = min_ts = max_ts = ts
        offset = timeline.offset(ts)
        frames += 1
        span, low = max(span, offset), min(low, offset)
        min_ts, max_ts = min(min_ts, ts), max(max_ts, ts)
    if timeline is None:
        return ReplayPlan(0, 0.0, 0.0, 0, 0.0)
    return ReplayPlan(frames, span, low, timeline.shortened, timeline.removed_s, first_ts, min_ts, max_ts)


# --- lateness, in bounded memory --------------------------------------------------------------------

#: Lateness below this many µs is counted per µs; above, in buckets 1/512 wide (0.2 %), up to 2^50 µs.
_LINEAR_US = 1024
_SUB_BUCKETS = 512
_BUCKETS = _LINEAR_US + 41 * _SUB_BUCKETS


def _bucket_of(us: int) -> int:
    if us < _LINEAR_US:
        return us
    shift = us.bit_length() - 10  # us >> shift lies in [512, 1024)
    return min(_LINEAR_US + (shift - 1) * _SUB_BUCKETS + (us >> shift) - _SUB_BUCKETS, _BUCKETS - 1)


def _bucket_floor_us(bucket: int) -> int:
    if bucket < _LINEAR_US:
        return bucket
    shift, sub = divmod(bucket - _LINEAR_US, _SUB_BUCKETS)
    return (sub + _SUB_BUCKETS) << (shift + 1)


class LatenessHistogram:
    """How late each frame went out after its deadline: exact per µs below 1 ms, within 0.2 % above.

    A fixed 172 KiB whatever the log's length (one float per frame would be 80 MB for 10^7 frames).
    Early sends (none with a monotonic clock) count as 0 µs.
    """

    def __init__(self) -> None:
        self.counts = array.array("Q", bytes(8 * _BUCKETS))
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0

    def add(self, lateness_s: float) -> None:
        if lateness_s <= 0.0:
            self.counts[0] += 1
        else:
            self.counts[_bucket_of(int(lateness_s * 1e6))] += 1
            self.total_s += lateness_s
            self.max_s = max(self.max_s, lateness_s)
        self.count += 1

    def percentile_us(self, share: float) -> int:
        """The smallest whole µs at or below which ``share`` of the frames went out (nearest rank)."""
        rank = max(1, math.ceil(share * self.count))
        seen = 0
        for bucket, n in enumerate(self.counts):
            seen += n
            if seen >= rank:
                return _bucket_floor_us(bucket)
        raise ValueError("no lateness recorded")

    def summary(self) -> dict[str, float] | None:
        if self.count == 0:
            return None
        return {
            "p50_us": float(self.percentile_us(0.50)),
            "p99_us": float(self.percentile_us(0.99)),
            "max_us": round(self.max_s * 1e6, 1),
            "mean_us": round(self.total_s / self.count * 1e6, 1),
        }


# --- the timing core --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pacing:
    """How the frames are timed: ``speed`` times the recorded pace, or ``None`` for as fast as the bus takes them."""

    speed: float | None = 1.0
    spin_s: float = SPIN_S  # 0: sleep only
    max_sleep_s: float = MAX_SLEEP_S
    #: A gap in log time longer than this (after the latest frame so far) is shortened to it; inf keeps them all.
    max_gap_s: float = math.inf


class Timeline:
    """A pass's schedule: each frame's offset from the pass's first, every gap longer than ``max_gap_s`` shortened.

    A gap is measured from the latest timestamp so far (a frame stamped earlier is due at once,
    as before; it opens no gap). Without a long gap the offset is ``ts - first_ts`` exactly:
    offsets are counted from the start of the current stretch, never summed frame by frame.
    """

    def __init__(self, first_ts: float, max_gap_s: float) -> None:
        self.max_gap_s = max_gap_s
        self._stretch_ts = first_ts  # the log time the current stretch (no long gap in it) starts at
        self._stretch_offset = 0.0  # and its offset in the schedule
        self._latest_ts = first_ts
        self.shortened = 0  # gaps shortened
        self.removed_s = 0.0  # log time they lost

    def offset(self, ts: float) -> float:
        gap = ts - self._latest_ts
        if gap > self.max_gap_s:
            self.shortened += 1
            self.removed_s += gap - self.max_gap_s
            self._stretch_offset = self.span_s + self.max_gap_s
            self._stretch_ts = self._latest_ts = ts
            return self._stretch_offset
        if gap > 0:
            self._latest_ts = ts
        return self._stretch_offset + (ts - self._stretch_ts)

    @property
    def span_s(self) -> float:
        """The offset of the latest frame so far."""
        return self._stretch_offset + (self._latest_ts - self._stretch_ts)


def wait_until(
    deadline: float,
    monotonic: Callable[[], float],
    sleep: Callable[[float], None],
    pacing: Pacing,
    stop: threading.Event,
) -> float:
    """Sleep until ``pacing.spin_s`` before ``deadline``, spin the rest; returns the clock's reading at the end.

    Returns at once when the deadline has passed, and early when ``stop`` is set.
    """
    now = monotonic()
    while deadline - now > pacing.spin_s:
        sleep(min(deadline - now - pacing.spin_s, pacing.max_sleep_s))
        now = monotonic()
        if stop.is_set():
            return now
    while now < deadline:
        now = monotonic()
    return now


def kind_of(msg: can.Message) -> str:
    if msg.is_error_frame:
        return "error"
    if msg.is_fd:
        return "fd"
    return "remote" if msg.is_remote_frame else "data"


def _counts(keys: Iterable[str]) -> dict[str, int]:
    return dict.fromkeys(keys, 0)


@dataclass
class ReplayResult:
    """What a replay did (filled in as it runs; a stopped replay's result holds what happened so far)."""

    passes_requested: int
    passes_done: int = 0
    read: int = 0  # frames read from the log, over all passes
    sent: int = 0
    sent_by_kind: dict[str, int] = field(default_factory=lambda: _counts(KINDS))
    skipped: dict[str, int] = field(default_factory=lambda: _counts(("range", "log_channel", "filter")))
    #: Frames the bus refused: remote, error and FD frames it cannot carry are "not sendable" (expected
    #: of most interfaces); refused classical data frames are failures.
    not_sendable: dict[str, int] = field(default_factory=lambda: _counts(("remote", "error", "fd")))
    refused_data: int = 0
    first_refusal: str | None = None
    log_channels: dict[str, int] = field(default_factory=dict)
    lateness: LatenessHistogram = field(default_factory=LatenessHistogram)
    log_s: float = 0.0  # log time covered by the frames sent (spans of the passes plus the gaps between them)
    gaps_shortened: int = 0  # gaps longer than --max-gap, over all passes
    gap_time_removed_s: float = 0.0  # the log time they lost (log_s counts them at --max-gap)
    wall_s: float = 0.0  # from the first frame's deadline to the end of the last send
    stopped: bool = False  # the stop event ended it
    aborted: str | None = None  # why it gave up (the bus refused frame after frame)

    def as_dict(self, pacing: Pacing) -> dict[str, Any]:
        data = asdict(self)
        data.pop("lateness")
        data["lateness_us"] = self.lateness.summary() if pacing.speed is not None else None
        data["log_s"] = round(self.log_s, 6)
        data["gap_time_removed_s"] = round(self.gap_time_removed_s, 6)
        data["wall_s"] = round(self.wall_s, 6)
        expected_s = self.log_s / pacing.speed if pacing.speed else None
        data["wall_over_schedule"] = round(self.wall_s / expected_s, 5) if expected_s else None
        return data


def replay(
    open_pass: Callable[[], Iterable[can.Message]],
    send: Callable[[can.Message], str | None],
    selection: Selection,
    pacing: Pacing,
    *,
    passes: int = 1,
    monotonic: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
    stop: threading.Event | None = None,
    observe: Callable[[can.Message, float, float], None] | None = None,
) -> ReplayResult:
    """Send the selected frames of ``passes`` passes over the log, each at its deadline.

    ``open_pass()`` gives the log's frames afresh for each pass (read lazily); ``send(msg)``
    puts one frame on the bus and returns None, or a one-line reason when the bus refused it.
    ``observe(msg, deadline, sent_at)``, if given, is called before each send (tests, tools).

    A pass starts at the first selected frame (``--start`` and the filters decide which). Pass
    p+1 starts one mean frame interval of pass p (its span over its frames minus one) after
    pass p's last deadline, or when its first frame has been read, if that is later (skipping
    to ``--start`` takes time): its deadlines are then anchored there.
    """
    stop = stop or threading.Event()
    result = ReplayResult(passes_requested=passes)
    speed = pacing.speed
    lateness = result.lateness
    channels = result.log_channels
    skipped = result.skipped
    first_anchor: float | None = None
    next_pass_at: float | None = None  # the planned anchor of the next pass (log-time gaps at speed)
    refused_in_a_row = 0
    for _ in range(passes):
        log_t0: float | None = None
        timeline: Timeline | None = None
        span = -math.inf  # the latest offset of a frame sent
        selected = 0
        anchor = 0.0
        for msg in open_pass():
            if stop.is_set():
                break
            result.read += 1
            ts = msg.timestamp
            channel = str(msg.channel)
            if channel in channels:
                channels[channel] += 1
            elif len(channels) < MAX_LOG_CHANNELS:
                channels[channel] = 1
            else:
                channels[OTHER_CHANNELS] = channels.get(OTHER_CHANNELS, 0) + 1
            if log_t0 is None:
                log_t0 = ts
            left_out = left_out_by(selection, ts - log_t0, channel, msg)
            if left_out is not None:
                skipped["range" if left_out == PAST_STOP else left_out] += 1
                if left_out == PAST_STOP:
                    break  # the read ends at the first frame past --stop
                continue
            if timeline is None:
                timeline = Timeline(ts, pacing.max_gap_s)
                now = monotonic()
                anchor = now if next_pass_at is None else max(next_pass_at, now)
                if first_anchor is None:
                    first_anchor = anchor
            selected += 1
            offset = timeline.offset(ts)
            if speed is not None:
                deadline = anchor + offset / speed
                sent_at = wait_until(deadline, monotonic, sleep, pacing, stop)
                if stop.is_set():
                    break
                lateness.add(sent_at - deadline)
                if observe is not None:
                    observe(msg, deadline, sent_at)
            elif observe is not None:
                now = monotonic()
                observe(msg, now, now)
            span = max(span, offset)
            kind = kind_of(msg)
            refusal = send(msg)
            if refusal is None:
                result.sent += 1
                result.sent_by_kind[kind] += 1
                if kind == "data":
                    refused_in_a_row = 0
                continue
            result.first_refusal = result.first_refusal or f"{kind} frame {msg.arbitration_id:X}: {refusal}"
            if kind != "data":
                result.not_sendable[kind] += 1
                continue
            result.refused_data += 1
            refused_in_a_row += 1
            if refused_in_a_row >= MAX_REFUSED_IN_A_ROW:
                result.aborted = (
                    f"the bus refused {refused_in_a_row} data frames in a row (first: {result.first_refusal})"
                )
                break
        ended_early = stop.is_set() or result.aborted is not None
        if timeline is not None:
            result.gaps_shortened += timeline.shortened
            result.gap_time_removed_s += timeline.removed_s
        if selected and span > -math.inf:
            result.log_s += span
            gap = span / (selected - 1) if selected > 1 else 0.0
            if not ended_early and result.passes_done + 1 < passes:
                result.log_s += gap
            if speed is not None:
                next_pass_at = anchor + (span + gap) / speed
        if ended_early:
            result.stopped = stop.is_set()
            break
        result.passes_done += 1
    if first_anchor is not None:
        result.wall_s = monotonic() - first_anchor
    return result


# --- the bus and the log passes -------------------------------------------------------------------


def bus_sender(bus: can.BusABC, timeout_s: float = SEND_TIMEOUT_S) -> Callable[[can.Message], str | None]:
    """``send(msg)`` for :func:`replay`: on the bus's own channel; a refusal becomes its one-line reason."""
    import struct

    import can

    refusals = (can.CanError, ValueError, TypeError, OverflowError, struct.error, OSError, NotImplementedError)

    def send(msg: can.Message) -> str | None:
        msg.channel = None  # socketcan sends to msg.channel when set: the log's channel name is not ours
        try:
            bus.send(msg, timeout_s)
        except refusals as exc:
            text = " ".join(str(exc).split())
            return f"{type(exc).__name__}: {text}"[:_REASON_CHARS]
        return None

    return send


@dataclass
class LogPasses:
    """Opens the log afresh for each pass; ends the replay at a malformed line unless ``skip_bad``."""

    path: Path
    skip_bad: bool
    malformed: int = 0
    unreadable: str | None = None  # the reader's summary of the first pass that lost something
    fatal: str | None = None  # one line: why the replay stopped on bad input
    stop: threading.Event | None = None  # asked inside the reader too (a long stretch of lines without a frame)

    def __call__(self) -> Iterator[can.Message]:
        from hil.logs.reader import LogFrames

        if self.fatal is not None:
            return
        log = LogFrames(self.path, stop=self.stop.is_set if self.stop is not None else None)
        try:
            for msg in log:
                if log.malformed and not self.skip_bad:
                    first = getattr(log, "_first_malformed", None) or log.summary()
                    self.fatal = f"{self.path}: {first} (--skip-bad skips such lines)"
                    break
                yield msg
            else:
                summary = log.summary()
                stopped = summary is not None and summary.startswith("stopped")
                if stopped and log.frames == 0:
                    self.fatal = f"{self.path}: {summary}"  # not a log at all: nothing to skip to
                elif stopped and not self.skip_bad:
                    self.fatal = f"{self.path}: {summary} (--skip-bad replays what can be read)"
                if log.malformed and not self.skip_bad and self.fatal is None:
                    first = getattr(log, "_first_malformed", None) or summary
                    self.fatal = f"{self.path}: {first} (--skip-bad skips such lines)"
        finally:
            self.malformed += log.malformed
            self.unreadable = self.unreadable or log.summary()
            log.close()


def check_plan(plan: ReplayPlan, log: Path, pacing: Pacing, passes: int) -> float | None:
    """The planned wall time [s] (None: as fast as the bus goes); ConfigError for a replay that would not end."""
    from etcs_common.errors import ConfigError

    shown = shorten_path(log)
    if plan.frames == 0:
        if passes > 1:
            raise ConfigError([f"--loop {passes}: expected a selection to repeat, but no frame of {shown} is "
                               "selected (see --start/--stop, --filter, --log-channel)"])  # fmt: skip
        return None if pacing.speed is None else 0.0
    if pacing.speed is None:
        return None
    if not plan.schedulable:
        extreme = plan.max_ts if plan.span_s == math.inf else plan.min_ts
        raise ConfigError([f"{shown}: expected timestamps a replay can be timed by, but they go from "
                           f"{plan.first_ts:g} to {extreme:g} s (--ignore-timestamps sends without them)"])  # fmt: skip
    planned = plan.duration_s(passes, pacing.speed)
    if not planned <= MAX_PLANNED_S:  # also NaN and inf
        raise ConfigError([
            f"{shown}: expected a replay planned for at most {MAX_PLANNED_S:.0f} s (7 days), but {passes} x "
            f"{plan.span_s:.6g} s of log at --speed {pacing.speed:g} make {planned:.4g} s (--speed, --max-gap, "
            "--start/--stop or --loop shorten it)"
        ])  # fmt: skip
    return planned
