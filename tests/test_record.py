"""``etcs-hil record``: every frame on the bus to a log, until silence, a start timeout or a signal.

The pure :func:`hil.logs.record.record` on python-can ``virtual`` buses (how each of its three
endings comes about, and its heartbeat), then the command as a real process on a private
``udp_multicast`` group and port, fed by a python-can bus in this test process: the exact
frames in order in a candump ``-L`` log naming the group, a SIGTERM mid-recording (exit 143,
the log complete), the start timeout (exit 1), bad input (exit 2, one line), and the
formats chosen by the suffix (.asc, .blf).

Nothing here asserts how fast the machine is. The sender waits, between batches, until the
recorder's socket queue is empty (read from ``/proc``), so no datagram can be dropped however
loaded the machine is; everything else waits for conditions with generous deadlines.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from etcs_common.cli import private_multicast_group
from etcs_common.heartbeat import HEARTBEAT_ENV, Heartbeat
from hil.logs.record import Recording, record
from tests.conftest import ROOT, console

#: Long enough for any start-up on a loaded machine; only a hang reaches it.
DEADLINE_S = 60.0
PROG = "etcs-hil record"

try:
    import msgpack  # noqa: F401  (python-can's udp_multicast needs it)
except ImportError:
    pytestmark = pytest.mark.skip(reason="msgpack missing (python-can's udp_multicast needs it): pip install -e .")


def _frames(n: int, *, first_id: int = 0x100) -> list[can.Message]:
    """``n`` standard frames with distinct IDs and data, lengths 1 to 8, the index in the first bytes."""
    frames = []
    for i in range(n):
        data = (i.to_bytes(2, "big") + bytes([(i * 37 + k) & 0xFF for k in range(6)]))[: 1 + i % 8]
        if len(data) == 1:
            data = bytes([i & 0xFF])
        frames.append(can.Message(arbitration_id=first_id + i, data=data, is_extended_id=False))
    return frames


def _same_frames(got: list[can.Message], sent: list[can.Message]) -> None:
    assert [(m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) for m in got] == [
        (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) for m in sent
    ]


# -- the pure function, on virtual buses --------------------------------------------------


@pytest.fixture
def virtual_pair(request: pytest.FixtureRequest) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"record-{request.node.name}-{id(request)}"
    sender = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    receiver = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    try:
        yield sender, receiver
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_record_ends_on_idle_with_every_frame_in_order(virtual_pair: tuple[can.BusABC, can.BusABC]) -> None:
    sender, receiver = virtual_pair
    sent = _frames(50)
    for msg in sent:
        sender.send(msg)
    got: list[can.Message] = []
    result = record(receiver, got.append, threading.Event(), idle_timeout_s=0.3, start_timeout_s=None)
    assert isinstance(result, Recording)
    assert result.ended_by == "idle" and result.frames == len(sent) == len(got)
    assert result.seconds >= 0.0
    _same_frames(got, sent)


def test_record_ends_on_the_start_timeout_without_a_frame(virtual_pair: tuple[can.BusABC, can.BusABC]) -> None:
    _, receiver = virtual_pair
    got: list[can.Message] = []
    result = record(receiver, got.append, threading.Event(), idle_timeout_s=0.3, start_timeout_s=0.2)
    assert result == Recording(frames=0, seconds=0.0, ended_by="start_timeout") and got == []


def test_the_start_timeout_does_not_apply_once_frames_have_come(virtual_pair: tuple[can.BusABC, can.BusABC]) -> None:
    sender, receiver = virtual_pair
    sender.send(_frames(1)[0])
    got: list[can.Message] = []
    result = record(receiver, got.append, threading.Event(), idle_timeout_s=0.3, start_timeout_s=0.01)
    assert result.ended_by == "idle" and result.frames == 1 == len(got)


def test_record_ends_when_stop_is_set_from_another_thread(virtual_pair: tuple[can.BusABC, can.BusABC]) -> None:
    sender, receiver = virtual_pair
    sent = _frames(5)
    for msg in sent:
        sender.send(msg)
    stop = threading.Event()
    timer = threading.Timer(0.3, stop.set)
    timer.start()
    got: list[can.Message] = []
    try:
        # No idle and no start timeout: only the stop event ends it.
        result = record(receiver, got.append, stop, idle_timeout_s=None, start_timeout_s=None)
    finally:
        timer.cancel()
        timer.join()
    assert result.ended_by == "stop" and result.frames == len(sent)
    _same_frames(got, sent)


def test_record_with_stop_already_set_records_nothing(virtual_pair: tuple[can.BusABC, can.BusABC]) -> None:
    sender, receiver = virtual_pair
    sender.send(_frames(1)[0])
    stop = threading.Event()
    stop.set()
    got: list[can.Message] = []
    result = record(receiver, got.append, stop, idle_timeout_s=0.3, start_timeout_s=0.2)
    assert result == Recording(frames=0, seconds=0.0, ended_by="stop") and got == []


def test_record_beats_its_heartbeat_in_the_loop(virtual_pair: tuple[can.BusABC, can.BusABC], tmp_path: Path) -> None:
    _, receiver = virtual_pair
    heartbeat = Heartbeat(tmp_path / "hb")
    result = record(receiver, lambda msg: None, threading.Event(), idle_timeout_s=None, start_timeout_s=0.2,
                    heartbeat=heartbeat)  # fmt: skip
    assert result.ended_by == "start_timeout"
    assert heartbeat.beats >= 1 and heartbeat.path.read_text() == f"{os.getpid()}\n"  # closing is the caller's


# -- the command, as a real process on udp_multicast --------------------------------------


class Recorder:
    """``etcs-hil record`` on a private udp_multicast group and port, and a bus here to feed it."""

    def __init__(self, log: Path, *extra: str, heartbeat: Path | None = None) -> None:
        self.log = log
        self.group, self.port = private_multicast_group()
        self.heartbeat = heartbeat or log.with_name(log.name + ".hb")
        env = {key: value for key, value in os.environ.items() if key != HEARTBEAT_ENV}
        self.child = subprocess.Popen(
            [console("etcs-hil"), "record", str(log), "-i", "udp_multicast", "-c", self.group,
             "--bus-kwargs", f"port={self.port}", "--heartbeat", str(self.heartbeat), *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env,
        )  # fmt: skip
        self.bus: Any = None

    def wait_listening(self) -> None:
        """The heartbeat is touched first thing in the loop: once it exists, the bus is open and joined."""
        deadline = time.monotonic() + DEADLINE_S
        while not self.heartbeat.exists():
            if self.child.poll() is not None:
                pytest.fail(f"the recorder ended ({self.child.returncode}) before listening: {self.child.stderr}")
            if time.monotonic() > deadline:
                pytest.fail(f"the recorder did not start listening within {DEADLINE_S:g} s")
            time.sleep(0.01)
        self.bus = can.Bus(interface="udp_multicast", channel=self.group, port=self.port, ignore_config=True)

    def socket_queue(self) -> tuple[int, int]:
        """(bytes waiting, datagrams dropped) on the recorder's UDP socket, from /proc."""
        fd_dir = Path(f"/proc/{self.child.pid}/fd")
        inodes = set()
        for fd in fd_dir.iterdir():
            try:
                target = fd.readlink()
            except OSError:
                continue
            match = re.fullmatch(r"socket:\[(\d+)\]", str(target))
            if match:
                inodes.add(match.group(1))
        queued = dropped = found = 0
        for table in ("udp", "udp6"):
            lines = Path(f"/proc/{self.child.pid}/net/{table}").read_text().splitlines()[1:]
            for line in lines:
                fields = line.split()
                if fields[9] in inodes:
                    found += 1
                    queued += int(fields[4].split(":")[1], 16)
                    dropped += int(fields[12])
        assert found == 1, f"expected the recorder's one UDP socket, but found {found}"
        return queued, dropped

    def wait_drained(self) -> None:
        deadline = time.monotonic() + DEADLINE_S
        while self.socket_queue()[0] > 0:
            if self.child.poll() is not None:
                pytest.fail(f"the recorder ended ({self.child.returncode}) while frames were waiting")
            if time.monotonic() > deadline:
                pytest.fail(f"the recorder did not read its socket within {DEADLINE_S:g} s")
            time.sleep(0.002)

    def send_all(self, frames: list[can.Message], batch: int = 20) -> None:
        """Every frame, a batch at a time, each batch once the recorder has read the one before: none dropped."""
        for start in range(0, len(frames), batch):
            self.wait_drained()
            for msg in frames[start : start + batch]:
                self.bus.send(msg)
        self.wait_drained()
        assert self.socket_queue()[1] == 0, "the kernel dropped datagrams for the recorder"

    def finish(self) -> tuple[int, str]:
        """Wait for the recorder to end by itself (a hang guard only): its exit code and stderr."""
        _, err = self.child.communicate(timeout=DEADLINE_S)
        return self.child.returncode, err

    def close(self) -> None:
        if self.child.poll() is None:
            self.child.kill()
            self.child.communicate()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None


def candump_line(channel: str) -> re.Pattern[str]:
    """A candump -L line as python-can writes a received standard frame, naming ``channel``."""
    return re.compile(rf"\(\d+\.\d{{6}}\) {re.escape(channel)} [0-9A-F]{{3}}#(?:[0-9A-F]{{2}}){{0,8}} R")


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and err.endswith("\n") and "Traceback" not in err, err
    return err


def test_record_writes_exactly_the_frames_sent_and_stops_when_the_bus_falls_silent(tmp_path: Path) -> None:
    log = tmp_path / "bus.log"
    recorder = Recorder(log, "--idle-timeout", "2")
    sent = _frames(200)
    try:
        recorder.wait_listening()
        recorder.send_all(sent)
        code, err = recorder.finish()  # by itself, 2 s after the last frame
    finally:
        recorder.close()
    assert code == 0, err
    assert re.fullmatch(
        rf"{PROG}: 200 frames over [\d.]+ s to {re.escape(str(log))} \(the bus was silent for 2 s\)\n", _one_line(err)
    ), err
    assert not recorder.heartbeat.exists()  # removed when the loop ended
    text = log.read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    pattern = candump_line(recorder.group)
    bad = [line for line in lines if not pattern.fullmatch(line)]
    assert not bad, bad[:3]
    got = list(can.LogReader(str(log)))
    _same_frames(got, sent)
    assert all(msg.channel == recorder.group for msg in got)
    stamps = [msg.timestamp for msg in got]
    assert stamps == sorted(stamps) and stamps[0] > 0


def test_sigterm_mid_recording_leaves_a_complete_log(tmp_path: Path) -> None:
    log = tmp_path / "bus.log"
    recorder = Recorder(log, "--idle-timeout", "0")  # only the signal ends it
    done = threading.Event()
    sent = [0]

    def keep_sending() -> None:
        """Frame n has ID n % 0x800 and n in its first 4 bytes, until the recorder is gone."""
        while not done.is_set():
            n = sent[0]
            recorder.bus.send(can.Message(arbitration_id=n % 0x800, data=n.to_bytes(4, "big") + b"\xa5",
                                          is_extended_id=False))  # fmt: skip
            sent[0] += 1
            time.sleep(0.001)

    sender = threading.Thread(target=keep_sending, daemon=True)
    try:
        recorder.wait_listening()
        sender.start()
        deadline = time.monotonic() + DEADLINE_S
        while not log.exists() or log.stat().st_size == 0:  # made at the first frame; its buffer written once
            assert recorder.child.poll() is None and time.monotonic() < deadline, "the recorder wrote nothing"
            time.sleep(0.01)
        recorder.child.send_signal(signal.SIGTERM)
        code, err = recorder.finish()
    finally:
        done.set()
        if sender.is_alive():
            sender.join(DEADLINE_S)
        recorder.close()
    assert code == 143, err
    match = re.fullmatch(rf"{PROG}: (\d+) frames over [\d.]+ s to \S+ \(stopped by SIGTERM\)\n", _one_line(err))
    assert match, err
    assert not recorder.heartbeat.exists()
    text = log.read_text()
    assert text.endswith("\n")  # the last line is whole: flushed and closed
    lines = text.splitlines()
    pattern = candump_line(recorder.group)
    bad = [line for line in lines if not pattern.fullmatch(line)]
    assert not bad, bad[-3:]
    assert len(lines) == int(match.group(1)) > 0  # every frame it counted is in the log
    got = list(can.LogReader(str(log)))
    assert len(got) == len(lines)
    # The sender's frames in its order (a loaded machine may drop some datagrams, never reorder them).
    numbers = [int.from_bytes(msg.data[:4], "big") for msg in got]
    assert numbers == sorted(set(numbers)) and numbers[-1] < sent[0]
    assert all(msg.arbitration_id == n % 0x800 and msg.data[4:] == b"\xa5" for msg, n in zip(got, numbers, strict=True))


def test_the_start_timeout_with_nobody_sending_is_exit_1_and_leaves_the_log_alone(tmp_path: Path) -> None:
    """An earlier log at LOG is kept when no frame came: it used to be emptied."""
    log = tmp_path / "bus.log"
    log.write_text("(1.0) can0 123#00 R\n")
    recorder = Recorder(log, "--start-timeout", "1")
    try:
        code, err = recorder.finish()
    finally:
        recorder.close()
    assert code == 1, err
    assert "no frame" in _one_line(err), err
    assert err == f"{PROG}: no frame came within 1 s; {log} not written\n"
    assert log.read_text() == "(1.0) can0 123#00 R\n" and not recorder.heartbeat.exists()


def _bad_input(tmp_path: Path, *argv: str) -> str:
    done = subprocess.run(
        [console("etcs-hil"), "record", *argv, "-i", "udp_multicast", "-c", "239.74.1.1",
         "--bus-kwargs", "port=43199"],
        capture_output=True, text=True, cwd=tmp_path, timeout=DEADLINE_S, check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    return done.stderr


def test_a_bad_log_suffix_is_one_line_and_exit_2(tmp_path: Path) -> None:
    err = _one_line(_bad_input(tmp_path, str(tmp_path / "out.txt")))
    assert "error:" in err and "'out.txt'" in err and ".log" in err, err
    assert not (tmp_path / "out.txt").exists()


def test_a_log_in_a_folder_that_is_a_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    (tmp_path / "somefile").write_text("not a folder\n")
    err = _one_line(_bad_input(tmp_path, str(tmp_path / "somefile" / "x.log")))
    assert "error:" in err and "expected a folder" in err, err
    assert (tmp_path / "somefile").read_text() == "not a folder\n"


def test_a_negative_idle_timeout_is_exit_2_with_one_error_line(tmp_path: Path) -> None:
    err = _bad_input(tmp_path, str(tmp_path / "x.log"), "--idle-timeout", "-1")
    # argparse's way: the usage, then one error line (the line a user reads).
    errors = [line for line in err.splitlines() if "error:" in line]
    assert errors == [err.splitlines()[-1]], err
    assert errors[0] == f"{PROG}: error: argument --idle-timeout: expected a finite number >= 0, but got '-1'"
    assert not (tmp_path / "x.log").exists()


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_the_log_format_follows_the_suffix(suffix: str, tmp_path: Path) -> None:
    log = tmp_path / f"x{suffix}"
    recorder = Recorder(log, "--idle-timeout", "2")
    sent = _frames(12, first_id=0x7F0 - 12)
    try:
        recorder.wait_listening()
        recorder.send_all(sent)
        code, err = recorder.finish()
    finally:
        recorder.close()
    assert code == 0, err
    assert f"{PROG}: 12 frames over " in _one_line(err)
    got = list(can.LogReader(str(log)))
    _same_frames(got, sent)
    if suffix == ".blf":
        assert log.read_bytes()[:4] == b"LOGG"
    else:
        assert log.read_text().startswith("date ")
