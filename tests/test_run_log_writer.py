"""The bus log's per-frame listener: the same bytes as python-can's CanutilsLogWriter behind ``channel_free``."""

from __future__ import annotations

import io
from pathlib import Path

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.runner import LogWriter, channel_free

frames = st.builds(
    can.Message,
    # a few stamps over and over too, as a lock-step period's frames share one (the listener keeps its text)
    timestamp=st.one_of(st.none(), st.sampled_from([0.0, 1.0, 1.7e9 + 0.001]), st.floats(0.0, 2e9, allow_nan=False)),
    arbitration_id=st.integers(0, 0x7FF),
    is_extended_id=st.booleans(),
    is_remote_frame=st.booleans(),
    is_error_frame=st.booleans(),
    channel=st.sampled_from([None, "vcan0", 1]),
    data=st.binary(max_size=8),
    is_fd=st.booleans(),
    is_rx=st.booleans(),
    bitrate_switch=st.booleans(),
)


def _copies(messages: list[can.Message]) -> list[can.Message]:
    """Fresh frames with the same fields (the listeners clear ``channel``)."""
    return [
        can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                    is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame, channel=m.channel,
                    data=m.data, is_fd=m.is_fd, is_rx=m.is_rx, bitrate_switch=m.bitrate_switch)
        for m in messages
    ]  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(st.lists(frames, max_size=12), st.sampled_from(["etcs", "0", "can1"]))
def test_the_fast_candump_line_is_python_cans(tmp_path_factory, messages: list[can.Message], channel: str) -> None:
    folder = tmp_path_factory.mktemp("log")
    ours = LogWriter(folder / "ours.log", channel)
    listener = ours.channel_free_listener()
    for msg in _copies(messages):
        listener(msg)
        assert msg.channel is None  # as channel_free leaves it for the listeners after the log
    ours.stop()
    theirs = can.CanutilsLogWriter(io.StringIO(), channel=channel)
    write = channel_free(theirs.on_message_received)
    for msg in _copies(messages):
        write(msg)
    assert (folder / "ours.log").read_text() == theirs.file.getvalue()


def test_other_formats_keep_the_writer_itself(tmp_path: Path) -> None:
    writer = LogWriter(tmp_path / "bus.asc", "etcs")
    listener = writer.channel_free_listener()
    msg = can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(8), timestamp=1.0, channel="x")
    listener(msg)
    writer.stop()
    assert msg.channel is None and " 110 " in (tmp_path / "bus.asc").read_text()
