"""``etcs-hil replay``: the timing core on a fake clock (every deadline checked), and real buses and processes."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable, Iterable
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli import main as hil_main
from hil.logs.replay import (
    MAX_REFUSED_IN_A_ROW,
    IdFilter,
    LatenessHistogram,
    Pacing,
    ReplayResult,
    Selection,
    bus_sender,
    parse_filters,
    replay,
)
from tests.conftest import REALDATA, ROOT


class FakeClock:
    """A monotonic clock that moves only when read (by ``tick``) or slept on (by the request + ``oversleep``)."""

    def __init__(self, tick: float = 1e-6, oversleep: float = 0.0) -> None:
        self.t = 1000.0
        self.tick = tick
        self.oversleep = oversleep
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        self.t += self.tick
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds + self.oversleep


def frames(stamps: Iterable[float]) -> list[can.Message]:
    return [can.Message(timestamp=ts, arbitration_id=0x100 + k % 7, data=bytes([k % 256]))
            for k, ts in enumerate(stamps)]  # fmt: skip


class Recorder:
    """The sender and observer of a fake-clock replay: what went out, when, against which deadline."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.sent: list[can.Message] = []
        self.sent_at: list[float] = []
        self.deadlines: list[float] = []

    def send(self, msg: can.Message) -> str | None:
        self.sent.append(msg)
        self.sent_at.append(self.clock.t)
        return None

    def observe(self, msg: can.Message, deadline: float, sent_at: float) -> None:
        del msg, sent_at
        self.deadlines.append(deadline)


def fake_replay(
    log: list[can.Message], pacing: Pacing, clock: FakeClock, selection: Selection | None = None, passes: int = 1
) -> tuple[ReplayResult, Recorder]:
    recorder = Recorder(clock)
    result = replay(lambda: iter(log), recorder.send, selection or Selection(), pacing, passes=passes,
                    monotonic=clock.monotonic, sleep=clock.sleep, observe=recorder.observe)  # fmt: skip
    return result, recorder


intervals = st.lists(st.sampled_from([0.0, 1e-5, 2.5e-4, 1e-3]) | st.floats(0.0, 0.02), min_size=1, max_size=60)


@settings(max_examples=60, deadline=None)
@given(
    steps=intervals,
    speed=st.sampled_from([0.25, 1.0, 2.5, 8.0]),
    spin_s=st.sampled_from([0.0, 3e-4]),
    oversleep=st.sampled_from([0.0, 5e-5, 1e-3]),
)
def test_every_frame_goes_out_at_its_absolute_deadline(
    steps: list[float], speed: float, spin_s: float, oversleep: float
) -> None:
    log = frames(1.7e9 + np.cumsum([0.0, *steps]))
    clock = FakeClock(tick=1e-6, oversleep=oversleep)
    result, rec = fake_replay(log, Pacing(speed, spin_s), clock)
    assert rec.sent == log  # all of them, in order
    anchor = rec.deadlines[0]
    assert rec.deadlines == [anchor + (msg.timestamp - log[0].timestamp) / speed for msg in log]
    # A sleep that wakes late makes each frame late by at most that much, however many came before:
    # the schedule is absolute, nothing accumulates.
    # (Frames due together go out back to back: each after the one before it.)
    bound = max(0.0, oversleep - spin_s) + 3 * clock.tick
    previous = -math.inf
    for deadline, sent_at in zip(rec.deadlines, rec.sent_at, strict=True):
        assert deadline <= sent_at <= max(deadline, previous) + bound
        previous = sent_at
    assert all(0 < s <= Pacing().max_sleep_s for s in clock.sleeps)
    assert result.sent == result.read == len(log)
    assert result.log_s == pytest.approx(log[-1].timestamp - log[0].timestamp)


def test_a_late_send_delays_no_later_deadline_and_the_late_frames_go_out_at_once() -> None:
    log = frames([10.0 + k * 1e-3 for k in range(10)])
    clock = FakeClock(tick=1e-7)
    recorder = Recorder(clock)

    def slow_third(msg: can.Message) -> str | None:
        recorder.send(msg)
        if len(recorder.sent) == 3:
            clock.t += 4.2e-3  # this send blocked 4.2 ms
        return None

    replay(lambda: iter(log), slow_third, Selection(), Pacing(1.0, 3e-4),
           monotonic=clock.monotonic, sleep=clock.sleep, observe=recorder.observe)  # fmt: skip
    anchor = recorder.deadlines[0]
    assert recorder.deadlines == [anchor + (msg.timestamp - 10.0) for msg in log]
    late = [at - deadline for at, deadline in zip(recorder.sent_at, recorder.deadlines, strict=True)]
    # Frames 3..6 were due during the blocked send: out back to back (microseconds apart), no pause, no skip.
    assert all(late[k] > 1e-4 for k in (3, 4, 5, 6))
    assert np.diff(recorder.sent_at[3:7]).max() < 1e-5
    assert max(late[:3] + late[7:]) < 1e-5  # the others on time: the schedule did not move


def test_passes_follow_each_other_one_mean_interval_apart() -> None:
    stamps = [5.0, 5.001, 5.003]  # span 3 ms over 2 intervals: 1.5 ms between passes
    clock = FakeClock()
    result, rec = fake_replay(frames(stamps), Pacing(2.0, 0.0), clock, passes=3)
    anchor = rec.deadlines[0]
    expected = [anchor + (p * 4.5e-3 + ts - 5.0) / 2.0 for p in range(3) for ts in stamps]
    assert rec.deadlines == pytest.approx(expected, abs=1e-12)
    assert result.passes_done == 3 and result.sent == 9
    assert result.log_s == pytest.approx(3 * 3e-3 + 2 * 1.5e-3)


def test_a_pass_that_is_slow_to_reach_start_is_anchored_when_its_first_frame_is_read() -> None:
    clock = FakeClock()
    stamps = [0.0, 0.5, 1.0, 1.001, 1.002]

    def slow_to_read() -> Iterable[can.Message]:
        for msg in frames(stamps):
            if msg.timestamp < 1.0:
                clock.t += 0.01  # reading the frames before --start took 10 ms
            yield msg

    rec = Recorder(clock)
    replay(slow_to_read, rec.send, Selection(start_s=1.0), Pacing(1.0, 0.0), passes=2,
           monotonic=clock.monotonic, sleep=clock.sleep, observe=rec.observe)  # fmt: skip
    second_anchor = rec.deadlines[3]
    planned = rec.deadlines[0] + 0.002 + 0.001
    assert second_anchor > planned + 0.019  # not planned (its frames would all be late), but when it was ready
    assert rec.deadlines[3:] == [second_anchor, second_anchor + (1.001 - 1.0), second_anchor + (1.002 - 1.0)]


def test_ignore_timestamps_never_sleeps() -> None:
    clock = FakeClock()
    result, rec = fake_replay(frames([0.0, 10.0, 20.0]), Pacing(None), clock)
    assert clock.sleeps == [] and len(rec.sent) == 3
    assert result.as_dict(Pacing(None))["lateness_us"] is None


def test_a_stop_during_a_long_gap_ends_the_replay_without_sending_more() -> None:
    clock = FakeClock()
    stop = threading.Event()

    def sleep(seconds: float) -> None:
        clock.sleep(seconds)
        if len(clock.sleeps) == 3:
            stop.set()  # a signal arrived during the third sleep

    rec = Recorder(clock)
    result = replay(lambda: iter(frames([0.0, 3600.0, 7200.0])), rec.send, Selection(), Pacing(1.0),
                    monotonic=clock.monotonic, sleep=sleep, stop=stop)  # fmt: skip
    assert result.stopped and result.sent == 1 and len(rec.sent) == 1
    assert len(clock.sleeps) == 3  # each sleep at most MAX_SLEEP_S: it noticed at once


def test_selection_by_window_channel_and_filter_is_counted() -> None:
    log = [
        can.Message(timestamp=100.0, arbitration_id=0x0F0, channel="can0", is_extended_id=False),
        can.Message(timestamp=100.5, arbitration_id=0x0F0, channel="can1", is_extended_id=False),
        can.Message(timestamp=101.0, arbitration_id=0x0F1, channel="can0", is_extended_id=False),
        can.Message(timestamp=101.5, arbitration_id=0x0F0, channel="can0", is_extended_id=True),
        can.Message(timestamp=102.0, arbitration_id=0x0F0, channel="can0", is_extended_id=False),
        can.Message(timestamp=103.5, arbitration_id=0x0F0, channel="can0", is_extended_id=False),
        can.Message(
            timestamp=104.0, arbitration_id=0x0F0, channel="can0", is_extended_id=False
        ),  # never read: past --stop
    ]
    selection = Selection(parse_filters("0F0"), start_s=0.5, stop_s=3.0, log_channel="can0")
    result, rec = fake_replay(log, Pacing(None), FakeClock(), selection=selection)
    assert [m.timestamp for m in rec.sent] == [102.0]
    assert result.skipped == {"range": 2, "log_channel": 1, "filter": 2}
    assert result.read == 6  # the read ends at the first frame past --stop
    assert result.log_channels == {"can0": 5, "can1": 1}


@settings(max_examples=200, deadline=None)
@given(can_id=st.integers(0, 0x1FFFFFFF), mask=st.integers(0, 0x1FFFFFFF), frame_id=st.integers(0, 0x1FFFFFFF),
       extended=st.booleans(), frame_extended=st.booleans())  # fmt: skip
def test_filters_match_as_candump_id_and_mask(
    can_id: int, mask: int, frame_id: int, extended: bool, frame_extended: bool
) -> None:
    if not extended:
        can_id &= 0x7FF
    if not frame_extended:
        frame_id &= 0x7FF
    id_text = f"{can_id:08X}" if extended else f"{can_id:03X}"
    (only_id,) = parse_filters(id_text)
    (with_mask,) = parse_filters(f"0x{id_text}:{mask:X}")
    assert only_id == IdFilter(can_id, 0x1FFFFFFF if extended else 0x7FF, extended)
    same_kind = frame_extended == extended
    assert with_mask.matches(frame_id, frame_extended) == (same_kind and frame_id & mask == can_id & mask)
    assert only_id.matches(frame_id, frame_extended) == (same_kind and frame_id == can_id)


@pytest.mark.parametrize("text", ["", "12G", "800", "FFF", "0F0:", "0F0:3FFFFFFF", "123456789", "0x", "1,,2", "-1"])
def test_bad_filter_text_is_refused(text: str) -> None:
    with pytest.raises(ValueError, match="expected"):
        parse_filters(text)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 2.0) | st.floats(0.0, 2e-3), min_size=1, max_size=300))
def test_lateness_percentiles_are_exact_below_a_millisecond_and_within_0_2_percent_above(samples: list[float]) -> None:
    histogram = LatenessHistogram()
    for s in samples:
        histogram.add(s)
    floors = np.sort(np.floor(np.asarray(samples) * 1e6))
    for share in (0.5, 0.99, 1.0):
        truth = floors[max(1, math.ceil(share * len(samples))) - 1]  # nearest rank
        got = histogram.percentile_us(share)
        assert got <= truth
        assert got == truth if truth < 1024 else truth - got <= truth / 512 + 1
    assert histogram.max_s == max(samples)


class RefusingBus:
    """A bus like most real interfaces: it cannot send error frames; and it can be told to refuse everything."""

    def __init__(self) -> None:
        self.refuse_all = False
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        del timeout
        if msg.is_error_frame or self.refuse_all:
            raise can.CanOperationError("Invalid argument [Error Code 22]")
        self.sent.append(msg)


def test_frames_the_bus_cannot_carry_are_counted_and_a_dead_bus_ends_the_replay() -> None:
    bus = RefusingBus()
    log = [*frames([0.0, 0.1]), can.Message(timestamp=0.2, is_error_frame=True), *frames([0.3])]
    result = replay(lambda: iter(log), bus_sender(bus), Selection(), Pacing(None))  # type: ignore[arg-type]
    assert result.sent == 3 and result.not_sendable["error"] == 1 and result.refused_data == 0
    assert result.first_refusal == "error frame 0: CanOperationError: Invalid argument [Error Code 22]"
    bus.refuse_all = True
    many = frames([k * 1e-3 for k in range(3 * MAX_REFUSED_IN_A_ROW)])
    result = replay(lambda: iter(many), bus_sender(bus), Selection(), Pacing(None))  # type: ignore[arg-type]
    assert result.refused_data == MAX_REFUSED_IN_A_ROW and result.read == MAX_REFUSED_IN_A_ROW
    assert result.aborted is not None and "in a row" in result.aborted


# --- real buses, files and processes --------------------------------------------------------------


def mixed_log(path: Path) -> Path:
    """A candump log of every kind of frame, on two channels, 1 ms apart."""
    kinds: list[dict[str, object]] = [
        {"arbitration_id": 0x0F0, "data": b"\x01\x02\x03\x04"},
        {"arbitration_id": 0x18DAF110, "is_extended_id": True, "data": b"\xaa\xbb"},
        {"arbitration_id": 0x123, "is_remote_frame": True},
        {"arbitration_id": 0x456, "is_fd": True, "bitrate_switch": True, "data": bytes(range(12))},
        {"arbitration_id": 0x0F1, "data": b""},
        {"arbitration_id": 0x4, "is_error_frame": True, "data": bytes(8)},
    ]
    with can.Logger(path) as logger:
        for k in range(60):
            spec = dict(kinds[k % len(kinds)])
            spec.setdefault("is_extended_id", False)
            logger(can.Message(timestamp=1.7e9 + k * 1e-3, channel=f"can{k % 4 // 3}", **spec))  # type: ignore[arg-type]
    return path


def fields(msg: can.Message) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd,
            msg.bitrate_switch, msg.dlc, bytes(msg.data))  # fmt: skip


def replay_in_process(argv: list[str], log: Path) -> tuple[int, list[can.Message]]:
    channel = f"replay-{uuid.uuid4().hex[:8]}"
    receiver = can.Bus(interface="virtual", channel=channel)
    try:
        code = hil_main(["replay", str(log), "-c", channel, "--quiet", *argv])
        received: list[can.Message] = []
        while (msg := receiver.recv(timeout=0)) is not None:
            received.append(msg)
    finally:
        receiver.shutdown()
    return code, received


@pytest.mark.parametrize(
    ("argv", "keep"),
    [
        ([], lambda k, ts, m: True),
        (["--ignore-timestamps"], lambda k, ts, m: True),
        (["--speed", "3", "--no-spin"], lambda k, ts, m: True),
        (["--filter", "0F0,18DAF110", "--filter", "450:7F0"],
         lambda k, ts, m: (m.arbitration_id, m.is_extended_id) in {(0x0F0, False), (0x18DAF110, True), (0x456, False)}),
        (["--start", "0.0105", "--stop", "0.0305"], lambda k, ts, m: 0.0105 <= ts <= 0.0305),
        (["--log-channel", "can1"], lambda k, ts, m: m.channel == "can1"),
    ],
)  # fmt: skip
def test_every_selected_frame_arrives_on_a_virtual_bus_in_order_with_its_content(
    argv: list[str], keep: Callable[[int, float, can.Message], bool], tmp_path: Path
) -> None:
    log = mixed_log(tmp_path / "mixed.log")
    recorded = list(can.LogReader(log))  # the log as python-can reads it
    t0 = recorded[0].timestamp
    expected = [fields(m) for k, m in enumerate(recorded) if keep(k, m.timestamp - t0, m)]
    code, received = replay_in_process(argv, log)
    assert code == 0
    assert [fields(m) for m in received] == expected
    assert all(m.channel == received[0].channel for m in received)  # the bus's own channel, not the log's


def test_loops_repeat_the_whole_selection(tmp_path: Path) -> None:
    log = mixed_log(tmp_path / "mixed.log")
    standard = [m for m in can.LogReader(log) if not m.is_extended_id]
    once = [fields(m) for m in standard]
    span = standard[-1].timestamp - standard[0].timestamp
    report = tmp_path / "replay.json"
    code, received = replay_in_process(["--loop", "3", "--speed", "4", "--filter", "0:0", "--report", str(report)], log)
    assert code == 0 and [fields(m) for m in received] == once * 3
    summary = json.loads(report.read_text())
    assert summary["passes_done"] == 3 and summary["sent"] == 3 * len(once) and summary["completed"]
    assert summary["lateness_us"]["p50_us"] <= summary["lateness_us"]["p99_us"] <= summary["lateness_us"]["max_us"]
    assert summary["log_s"] == pytest.approx(3 * span + 2 * span / (len(once) - 1), abs=1e-6)


@pytest.mark.skipif(not (REALDATA / "logs" / "python-can").is_dir(), reason="no real logs on this machine")
def test_a_real_vector_log_of_every_frame_kind_replays_whole(tmp_path: Path) -> None:
    log = REALDATA / "logs" / "python-can" / "logfile.asc"
    recorded = list(can.LogReader(log))
    code, received = replay_in_process(["--ignore-timestamps"], log)
    assert code == 0 and [fields(m) for m in received] == [fields(m) for m in recorded]
    code, received = replay_in_process(["--ignore-timestamps", "--log-channel", "1"], log)
    assert [fields(m) for m in received] == [fields(m) for m in recorded if m.channel == 1]


def run_replay(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil.cli", "replay", *argv], capture_output=True, text=True,
                          timeout=60, check=False, cwd=ROOT)  # fmt: skip


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    log = mixed_log(tmp_path / "mixed.log")
    damaged = tmp_path / "damaged.log"
    lines = log.read_text().splitlines(keepends=True)
    damaged.write_text("".join([*lines[:5], "(1700000000.010000) can0 zz#\n", *lines[5:]]))
    cases = [
        (["--filter", "12G", str(log)], "--filter: expected ID as 1 to 8 hex digits"),
        (["--speed", "-2", str(log)], "--speed: expected a finite number > 0"),
        (["--loop", "0", str(log)], "--loop: expected a whole number >= 1"),
        (["--start", "2", "--stop", "1", str(log)], "--start 2: expected a time before --stop 1"),
        ([str(tmp_path / "missing.log")], "missing.log: no such file"),
        (["--ignore-timestamps", str(damaged)], "damaged.log: line 6: "),
    ]
    for argv, message in cases:
        done = run_replay("--quiet", *argv)
        assert done.returncode == 2, (argv, done.stderr)
        last = done.stderr.strip().splitlines()[-1]
        assert message in last and "Traceback" not in done.stderr
    report = tmp_path / "r.json"
    done = run_replay("--ignore-timestamps", "--skip-bad", "--report", str(report), str(damaged))
    assert done.returncode == 0, done.stderr
    assert "skipped 1 malformed line (first: line 6" in done.stdout
    summary = json.loads(report.read_text())
    assert summary["malformed_lines"] == 1 and summary["sent"] == 60


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_replay_promptly_with_its_summary(sig: signal.Signals, tmp_path: Path) -> None:
    log = tmp_path / "long.log"
    with can.Logger(log) as logger:
        for k in range(600):  # a minute of log, one frame every 100 ms
            logger(can.Message(timestamp=1.7e9 + k * 0.1, arbitration_id=0x0F0, is_extended_id=False, data=b"\x00"))
    report = tmp_path / "r.json"
    child = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(log), "--report", str(report)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    try:
        assert child.stderr is not None
        assert "Ctrl-C stops" in child.stderr.readline()  # printed once the handlers stop the replay
        child.send_signal(sig)
        out, err = child.communicate(timeout=30)
    finally:
        child.kill()
    assert child.returncode == 128 + sig, err
    assert f"stopped by {sig.name}" in out and "Traceback" not in err
    summary = json.loads(report.read_text())
    assert summary["stopped_by"] == sig.name and not summary["completed"]
    assert summary["sent"] < 600  # a minute of log, stopped long before its end
