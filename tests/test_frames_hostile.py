"""Hostile frames into both nodes' receive paths, and the residual risk of the contract's protection.

Random and mutated frames (any ID, length 0-8, any payload, flipped bits, replays, the
error/remote/extended/FD flags, valid CRC with an out-of-range value) go straight into
``EmulatorNode.handle`` and ``ControllerNode.on_batch``. An oracle written here from the
DBC (cantools decode, the catalogue CRC) says which frames are valid; the nodes must agree
frame by frame, count every invalid frame of their messages, and never act on one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.node import ControllerNode
from dbc.codec import crc8_j1850
from dbc.contract import COMMAND, CONTROLLER_DIAG, LIMITS, SENSORS, STATUS, TARGET, Contract, load_contract
from emulator.node import EmulatorNode
from etcs_common.errors import BusConflictError
from tests.conftest import case

HOSTILE = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class Oracle:
    """What the contract says a receiver must accept: length, CRC, every range, a fresh counter."""

    def __init__(self, contract: Contract, accept: tuple[str, ...], own: tuple[str, ...] = ()) -> None:
        self._messages = {contract.message(n).frame_id: contract.message(n) for n in accept}
        self._own = {contract.message(n).frame_id: contract.message(n) for n in own}
        self._last: dict[int, int] = {}
        self.accepted_counters: dict[int, list[int]] = {}
        self.foreign_own = 0

    def two_sequences(self) -> bool:
        """Some message's accepted counters interleave two sequences, 4 frames in a row (replays do that)."""
        for counters in self.accepted_counters.values():
            run = 0
            for n in range(2, len(counters)):
                follows_before_last = (counters[n] - counters[n - 2]) % 16 == 1
                run = run + 1 if follows_before_last and (counters[n] - counters[n - 1]) % 16 != 1 else 0
                if run >= 3:
                    return True
        return False

    def is_frame_of(self, msg: can.Message) -> bool:
        """A data or remote frame with the 11-bit ID of a message this node receives."""
        return not msg.is_error_frame and not msg.is_extended_id and msg.arbitration_id in self._messages

    def valid(self, msg: can.Message) -> dict[str, float] | None:
        """The decoded values if the receiver must accept ``msg`` (and then remember its counter)."""
        if msg.arbitration_id in self._own and _intact(msg, self._own[msg.arbitration_id]):
            self.foreign_own += 1
        if not self.is_frame_of(msg) or msg.is_remote_frame or msg.is_fd:
            return None
        message = self._messages[msg.arbitration_id]
        data = bytes(msg.data)
        if len(data) != message.length or not _intact(msg, message):
            return None
        values = message.decode(data, decode_choices=False, scaling=True)
        if any(not (s.minimum <= values[s.name] <= s.maximum) for s in message.signals):
            return None
        if self._last.get(msg.arbitration_id) == values["Counter"]:
            return None
        self._last[msg.arbitration_id] = int(values["Counter"])
        self.accepted_counters.setdefault(msg.arbitration_id, []).append(int(values["Counter"]))
        return values


def _intact(msg: can.Message, message: Any) -> bool:
    data = bytes(msg.data)
    ident = bytes([msg.arbitration_id & 0xFF, (msg.arbitration_id >> 8) & 0xFF])
    plain = not (msg.is_remote_frame or msg.is_error_frame or msg.is_extended_id or msg.is_fd)
    return plain and len(data) == message.length and data[0] == crc8_j1850(ident + data[1:])


def _flags(draw: Any) -> dict[str, bool]:
    return {
        "is_extended_id": draw(st.booleans()),
        "is_remote_frame": draw(st.booleans()),
        "is_error_frame": draw(st.booleans()),
        "is_fd": draw(st.booleans()),
    }


def hostile(draw: Any, contract: Contract, valid: can.Message, history: list[can.Message]) -> can.Message:
    """One hostile frame, built around ``valid`` (a fresh valid frame of the node's input)."""
    ids = sorted(m.frame_id for m in contract.database.messages)
    kind = draw(st.sampled_from(["random", "flip", "flip_id", "replay", "flags", "length", "range"]))
    if kind == "random":
        ident = draw(st.one_of(st.sampled_from(ids), st.integers(0, 0x7FF)))
        data = draw(st.binary(min_size=0, max_size=8))
        flags = _flags(draw) if draw(st.booleans()) else {}
        return can.Message(arbitration_id=ident, data=data, **{"is_extended_id": False, **flags})
    if kind == "flip":
        data = bytearray(valid.data)
        for bit in draw(st.lists(st.integers(0, 8 * len(data) - 1), min_size=1, max_size=3, unique=True)):
            data[bit // 8] ^= 1 << (bit % 8)
        return can.Message(arbitration_id=valid.arbitration_id, data=data, is_extended_id=False)
    if kind == "flip_id":
        ident = valid.arbitration_id ^ (1 << draw(st.integers(0, 10)))
        return can.Message(arbitration_id=ident, data=valid.data, is_extended_id=False)
    if kind == "replay" and history:
        return draw(st.sampled_from(history))
    if kind == "flags":
        flags = _flags(draw)
        return can.Message(arbitration_id=valid.arbitration_id, data=valid.data, **flags)
    if kind == "length":
        data = bytes(valid.data)
        data = (
            data[: draw(st.integers(0, len(data) - 1))]
            if draw(st.booleans())
            else data + draw(st.binary(min_size=1, max_size=4))
        )
        return can.Message(arbitration_id=valid.arbitration_id, data=data[:8], is_extended_id=False)
    # A valid CRC and counter around a value outside its DBC range (or anywhere in its bits).
    message = contract.database.get_message_by_frame_id(valid.arbitration_id)
    values = message.decode(bytes(valid.data), decode_choices=False, scaling=True)
    signal = draw(st.sampled_from([s for s in message.signals if s.name not in ("CRC", "Counter")]))
    raw_low, raw_high = (-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1) if signal.is_signed else (
        0, (1 << signal.length) - 1)  # fmt: skip
    values[signal.name] = draw(st.integers(raw_low, raw_high)) * signal.scale + signal.offset
    payload = bytearray(message.encode(values, scaling=True, strict=False))
    ident = bytes([valid.arbitration_id & 0xFF, valid.arbitration_id >> 8])
    payload[0] = crc8_j1850(ident + bytes(payload[1:]))
    return can.Message(arbitration_id=valid.arbitration_id, data=payload, is_extended_id=False)


def _command_rejections(node: EmulatorNode) -> int:
    return sum(n for reason, n in node.receiver.stats.rejected.items() if reason.startswith(f"{COMMAND}:"))


@HOSTILE
@given(data=st.data())
def test_the_emulator_applies_only_valid_commands(data: st.DataObject) -> None:
    contract = load_contract()
    scenario, _ = case("case1")  # the paper's plant: no supply limit, so applied = commanded
    sent: list[can.Message] = []
    node = EmulatorNode(scenario, contract, sent.append)
    oracle = Oracle(contract, (COMMAND, CONTROLLER_DIAG))
    encoder = contract.encoder(COMMAND)
    volts = contract.message(COMMAND).get_signal_by_name("VoltageRequest")
    commanded = {0.0}  # every voltage a valid command asked for, and the timeout's 0 V
    history: list[can.Message] = []
    rejected_since_status = False
    node.publish()
    for _ in range(data.draw(st.integers(1, 60), label="frames")):
        valid = encoder.encode(
            {"Enable": data.draw(st.sampled_from([0.0, 1.0])), "VoltageRequest": data.draw(st.floats(-30, 30))}
        )
        frame = valid if data.draw(st.booleans()) else hostile(data.draw, contract, valid, history)
        history.append(frame)
        before = _command_rejections(node)
        expected = oracle.valid(frame)
        accepted = node.handle(can.Message(**{k: getattr(frame, k) for k in _FIELDS}))
        if expected is not None and frame.arbitration_id == valid.arbitration_id:
            assert accepted
            assert volts.minimum <= expected["VoltageRequest"] <= volts.maximum
            commanded.add(expected["VoltageRequest"] if expected["Enable"] >= 0.5 else 0.0)
        else:
            assert not accepted
        if oracle.is_frame_of(frame) and frame.arbitration_id == valid.arbitration_id and expected is None:
            assert _command_rejections(node) == before + 1, frame  # counted, once
            rejected_since_status = True
        else:
            assert _command_rejections(node) == before
        if data.draw(st.integers(0, 4), label="end period") == 0:
            node.advance()
            assert node.command.voltage_v in commanded
            node.publish()
            status = contract.message(STATUS).decode(bytes(sent[-1].data))
            assert status["CommandRejected"] == rejected_since_status
            rejected_since_status = False
    node.advance()
    assert node.command.voltage_v in commanded
    assert set(node.recorder.trace()["u_applied"].tolist()) <= commanded


_FIELDS = ("arbitration_id", "data", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd", "timestamp")


def _period(contract: Contract, encoders: dict[str, Any], angle: float) -> list[can.Message]:
    """One period of a healthy rig: limits, target, sensors, then the status."""
    tps1 = 0.5 + angle / (np.pi / 2) * 4.0
    return [
        encoders[LIMITS].encode({"EnvelopeLow": 0.4, "EnvelopeHigh": 0.4, "BoundLow": 0.0, "BoundHigh": 0.5}),
        encoders[TARGET].encode({"TargetAngle": 0.4, "TargetRate": 0.0, "TargetAccel": 0.0}),
        encoders[SENSORS].encode({"Tps1Voltage": tps1, "Tps2Voltage": 5.0 - tps1, "MotorCurrent": 0.0}),
        encoders[STATUS].encode({"ThrottleAngle": angle, "AngularRate": 0.0, "AppliedVoltage": 0.0}),
    ]


def _command_of(contract: Contract, replies: list[can.Message]) -> tuple[float, float] | None:
    command = contract.message(COMMAND)
    frames = [r for r in replies if r.arbitration_id == command.frame_id]
    if not frames:
        return None
    values = command.decode(bytes(frames[-1].data), decode_choices=False)
    return float(values["Enable"]), float(values["VoltageRequest"])


@HOSTILE
@given(data=st.data())
def test_the_controller_never_acts_on_an_invalid_frame(data: st.DataObject) -> None:
    """An invalid status is never answered by the law: no answer, the last command held, or 0 V."""
    contract = load_contract()
    _, params = case("case1")
    node = ControllerNode(params, contract)
    inputs = (STATUS, SENSORS, TARGET, LIMITS)
    oracle = Oracle(contract, inputs, own=(COMMAND, CONTROLLER_DIAG))
    rig = {name: contract.encoder(name) for name in inputs}
    history: list[can.Message] = []
    last_command: tuple[float, float] | None = None
    for _ in range(data.draw(st.integers(1, 30), label="periods")):
        clean = _period(contract, rig, data.draw(st.floats(0.0, 0.5)))
        frames = list(clean)
        for _ in range(data.draw(st.integers(0, 6), label="hostile frames")):
            position = data.draw(st.integers(0, len(frames)))
            frames.insert(position, hostile(data.draw, contract, data.draw(st.sampled_from(clean)), history))
        for frame in frames:
            history.append(frame)
            before = node.receiver.stats.rejected_total
            laws_before, state_before = node.counters.commands, node.state
            expected = oracle.valid(frame)
            try:
                replies = node.on_batch([can.Message(**{k: getattr(frame, k) for k in _FIELDS})])
            except BusConflictError:
                # Valid frames of its own IDs it did not send (a second ECU), or replayed frames
                # whose counters interleave two sequences (a second sender of a message it reads).
                assert oracle.foreign_own >= 3 or oracle.two_sequences()
                return
            counted = oracle.is_frame_of(frame) and expected is None
            assert node.receiver.stats.rejected_total == before + counted, frame
            answer = _command_of(contract, replies)
            if expected is not None and frame.arbitration_id == contract.message(STATUS).frame_id:
                assert answer is not None  # every valid status is answered
            else:
                assert node.counters.commands == laws_before and node.state is state_before  # the law did not run
                assert answer in (None, (0.0, 0.0), last_command)
            last_command = answer if answer is not None else last_command


def test_residual_risk_of_the_contracts_protection(contract: Contract, tmp_path: Path) -> None:
    """Measured: the share of random command frames that pass CRC, then counter and range."""
    samples = 1_000_000
    rng = np.random.default_rng(20261216)
    payloads = rng.integers(0, 256, size=(samples, 4), dtype=np.uint8)
    # The CRC table from the public CRC itself: crc8_j1850([b]) = T[0xFF ^ b] ^ 0xFF.
    table = np.array([crc8_j1850([x ^ 0xFF]) ^ 0xFF for x in range(256)], dtype=np.uint8)
    ident = contract.message(COMMAND).frame_id
    crc = np.full(samples, 0xFF, dtype=np.uint8)
    for column in [np.full(samples, ident & 0xFF), np.full(samples, ident >> 8), *payloads[:, 1:].T]:
        crc = table[crc ^ column.astype(np.uint8)]
    passing = payloads[(crc ^ 0xFF) == payloads[:, 0]]
    expected = samples / 256
    assert abs(len(passing) - expected) < 6 * np.sqrt(expected * 255 / 256)
    # Each frame that passes the CRC meets a receiver whose last good command had counter 0.
    primer = contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 0.0})
    outcomes: dict[str, int] = {}
    for payload in passing:
        receiver = contract.receiver([COMMAND])
        receiver.receive(primer)
        frame = can.Message(arbitration_id=ident, data=bytes(payload), is_extended_id=False)
        key = "accepted" if receiver.receive(frame).accepted else next(iter(receiver.stats.rejected))
        outcomes[key] = outcomes.get(key, 0) + 1
    assert set(outcomes) == {"accepted", f"{COMMAND}:stale_counter", f"{COMMAND}:range"}
    assert sum(outcomes.values()) == len(passing)
    # A replay k frames after the original: accepted unless k is a multiple of 16.
    encoder, receiver = contract.encoder(COMMAND), contract.receiver([COMMAND])
    frames = [encoder.encode({"Enable": 1, "VoltageRequest": 1.0}) for _ in range(33)]
    replays_accepted = 0
    for k in range(1, 33):
        receiver = contract.receiver([COMMAND])
        receiver.receive(frames[k])
        replays_accepted += receiver.receive(frames[0]).accepted if k % 16 else 0
        assert (not receiver.receive(frames[0]).accepted) or k % 16  # a second copy is stale
    assert replays_accepted == 30
    figures = {
        "random_frames": samples,
        "pass_crc": len(passing),
        "pass_crc_fraction": len(passing) / samples,
        "then_stale_counter": outcomes[f"{COMMAND}:stale_counter"],
        "then_out_of_range": outcomes[f"{COMMAND}:range"],
        "accepted": outcomes["accepted"],
        "accepted_fraction": outcomes["accepted"] / samples,
        "replays_accepted_of_32": replays_accepted,
    }
    (tmp_path / "residual_risk.json").write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures))


def test_remote_and_flagged_frames_of_a_nodes_messages_are_counted(contract: Contract) -> None:
    receiver = contract.receiver([COMMAND])
    good = contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 1.0})
    receiver.receive(can.Message(arbitration_id=good.arbitration_id, is_remote_frame=True, dlc=4, is_extended_id=False))
    receiver.receive(can.Message(arbitration_id=good.arbitration_id, data=good.data, is_fd=True, is_extended_id=False))
    receiver.receive(can.Message(arbitration_id=good.arbitration_id, data=good.data, is_extended_id=True))
    assert receiver.stats.rejected == {f"{COMMAND}:remote": 1, f"{COMMAND}:length": 1}
    assert receiver.stats.unknown_id == 1  # an extended ID is another identifier
    assert receiver.receive(good).accepted


@pytest.mark.parametrize("node_kind", ["emulator", "controller"])
def test_an_out_of_range_frame_with_valid_crc_and_counter_is_rejected_and_not_applied(
    node_kind: str, contract: Contract
) -> None:
    def out_of_range(name: str, signal: str, value: float, counter: int) -> can.Message:
        message = contract.message(name)
        values = {s.name: 0 for s in message.signals} | {signal: value, "Counter": counter}
        payload = bytearray(message.encode(values, scaling=True, strict=False))
        payload[0] = crc8_j1850(bytes([message.frame_id & 0xFF, message.frame_id >> 8]) + bytes(payload[1:]))
        return can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)

    scenario, params = case("case1")
    if node_kind == "emulator":
        node = EmulatorNode(scenario, contract, lambda m: None)
        node.publish()
        assert node.handle(contract.encoder(COMMAND).encode({"Enable": 1, "VoltageRequest": 2.0}))
        assert not node.handle(out_of_range(COMMAND, "VoltageRequest", 30.0, counter=1))
        node.advance()
        assert node.applied_v == 2.0
        assert node.receiver.stats.rejected == {f"{COMMAND}:range": 1}
        return
    node_c = ControllerNode(params, contract)
    rig = {name: contract.encoder(name) for name in (STATUS, SENSORS, TARGET, LIMITS)}
    first = _command_of(contract, node_c.on_batch(_period(contract, rig, 0.1)))
    assert first is not None
    commands = node_c.counters.commands
    bad = out_of_range(STATUS, "ThrottleAngle", 3.0, counter=rig[STATUS].counter)
    answer = _command_of(contract, node_c.on_batch([bad]))
    assert node_c.receiver.stats.rejected == {f"{STATUS}:range": 1}
    assert node_c.counters.commands == commands  # the law never saw 3 rad
    assert answer in (None, (0.0, 0.0), first)  # nothing, 0 V, or the last command held
