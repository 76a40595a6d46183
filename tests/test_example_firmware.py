"""The example third-party firmware (examples/firmware-py): its contract on a real bus, and its seedable bugs.

The closed-loop tests run the firmware and ``etcs-emulator --clock lockstep`` as two real
processes on a private udp_multicast group each, with the repository's packages blocked in
the firmware's interpreter (it is written from the DBC alone). The bugs are checked on the
firmware's pure logic (:class:`ThrottleFirmware`: decoded frames in, frames out), each doing
what its name says; whether a rig catches them is the rig's tests' business.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import cantools
import pytest

from dbc.codec import frame_crc
from etcs_common.cli import private_multicast_group
from tests.conftest import ROOT

FIRMWARE = ROOT / "examples" / "firmware-py" / "etb_firmware.py"
PERIOD = 0.001
#: The repository's packages: the firmware must do without them.
REPOSITORY = ("dbc", "controller", "emulator", "hil", "etcs_common")
#: Runs the firmware file as __main__ in an interpreter where importing a repository package fails.
BLOCKED = (
    "import runpy, sys\n"
    f"for name in {REPOSITORY!r}:\n"
    "    sys.modules[name] = None\n"
    "sys.argv = sys.argv[1:]\n"
    "runpy.run_path(sys.argv[0], run_name='__main__')\n"
)


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("etb_firmware", FIRMWARE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["etb_firmware"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


fw = _load()


# --- helpers: one period of the rig's frames, as the logic takes them ---------------------


def _tps(angle: float, disagreement_v: float = 0.0) -> tuple[float, float]:
    tps1 = 0.5 + angle * 4.0 / (3.141592653589793 / 2)
    return tps1, 5.0 - tps1 - disagreement_v


class Rig:
    """Feeds a firmware target, sensors and status once per period, and keeps what it answers."""

    def __init__(self, firmware: Any, target_rad: float = 0.4) -> None:
        self.firmware = firmware
        self.target_rad = target_rad
        self.tick = 0
        self.status_counter = 0

    def period(
        self,
        *,
        angle: float = 0.1,
        rate: float = 0.0,
        applied_v: float = 0.0,
        disagreement_v: float = 0.0,
        status: str = "fresh",  # fresh | bad_crc | repeated | absent
        skip: int = 0,  # counter values lost before this status
    ) -> list[Any]:
        t = self.tick * PERIOD
        self.tick += 1
        counter = self.tick % 16
        self.firmware.handle(fw.Incoming("ETC_Target", {"Counter": counter, "TargetAngle": self.target_rad,
                                                        "TargetRate": 0.0, "TargetAccel": 0.0}), t)  # fmt: skip
        tps1, tps2 = _tps(angle, disagreement_v)
        self.firmware.handle(fw.Incoming("ETC_Sensors", {"Counter": counter, "Tps1Voltage": tps1,
                                                         "Tps2Voltage": tps2, "MotorCurrent": 0.0}), t)  # fmt: skip
        if status == "absent":
            return []
        if status != "repeated":
            self.status_counter = (self.status_counter + 1 + skip) % 16
        signals = {"Counter": self.status_counter, "ThrottleAngle": angle, "AngularRate": rate,
                   "AppliedVoltage": applied_v, "CommandTimeout": 0, "SupplySaturated": 0, "EndStopContact": 0,
                   "CommandRejected": 0}  # fmt: skip
        return self.firmware.handle(fw.Incoming("ETC_Status", signals, valid=status != "bad_crc"), t)

    def run(self, n: int, **kwargs: Any) -> list[list[Any]]:
        return [self.period(**kwargs) for _ in range(n)]


def _firmware(*bugs: str) -> Any:
    return fw.ThrottleFirmware(period_s=PERIOD, bugs=frozenset(bugs))


def _commands(answers: list[list[Any]]) -> list[Any]:
    return [frame for answer in answers for frame in answer if frame.name == "ETC_Command"]


def _enables(answers: list[list[Any]]) -> list[int]:
    return [int(frame.signals["Enable"]) for frame in _commands(answers)]


@pytest.fixture(scope="module")
def codec() -> Any:
    return fw.Codec(cantools.database.load_file(str(ROOT / "dbc" / "etcs.dbc")))


# --- the firmware is written from the DBC alone -------------------------------------------


def test_the_firmware_imports_nothing_of_the_repository() -> None:
    from tests.test_layering import _imports

    names = _imports(FIRMWARE)
    allowed = {"__future__", "can", "cantools", "math", "argparse", "time", "signal", "sys", "os",
               "collections", "dataclasses", "pathlib", "typing"}  # fmt: skip
    assert names <= allowed, f"the firmware imports {sorted(names - allowed)}"


def test_its_crc_is_the_contracts(codec: Any) -> None:
    for name in ("ETC_Command", "ETC_Target"):
        message = codec.encode(fw.Outgoing(name, {"Counter": 3}))
        assert message.data[0] == frame_crc(message.arbitration_id, message.data)
    for payload in (bytes(8), bytes(range(8)), b"\xff" * 8, b"\x00\x12\x34\x56\x78\x9a\xbc\xde"):
        assert fw.frame_crc(0x110, payload) == frame_crc(0x110, payload)
        assert fw.frame_crc(0x0F0, payload[:4]) == frame_crc(0x0F0, payload[:4])


def test_the_codec_checks_crc_and_length(codec: Any) -> None:
    db = codec.db
    status = db.get_message_by_name("ETC_Status")
    data = bytearray(status.encode({"CRC": 0, "Counter": 5, "CommandTimeout": 0, "SupplySaturated": 0,
                                    "EndStopContact": 0, "CommandRejected": 0, "ThrottleAngle": 0.25,
                                    "AngularRate": -1.5, "AppliedVoltage": 2.0}))  # fmt: skip
    data[0] = frame_crc(status.frame_id, data)
    good = codec.decode(can.Message(arbitration_id=status.frame_id, data=data, is_extended_id=False))
    assert good.valid and good.name == "ETC_Status"
    assert good.signals["ThrottleAngle"] == pytest.approx(0.25) and good.signals["Counter"] == 5
    data[0] ^= 1
    assert not codec.decode(can.Message(arbitration_id=status.frame_id, data=data, is_extended_id=False)).valid
    assert not codec.decode(can.Message(arbitration_id=status.frame_id, data=data[:7], is_extended_id=False)).valid
    assert codec.decode(can.Message(arbitration_id=0x130, data=bytes(8), is_extended_id=False)) is None
    command = codec.encode(fw.Outgoing("ETC_Command", {"Counter": 1, "Enable": 1, "VoltageRequest": -3.2}))
    assert command.arbitration_id == 0xF0 and command.dlc == 4 and not command.is_extended_id


# --- the contract, correct firmware ---------------------------------------------------------


def test_every_fresh_status_gets_exactly_one_command() -> None:
    rig = Rig(_firmware())
    answers = rig.run(40)
    assert [len(a) for a in answers] == [1] * 40
    commands = _commands(answers)
    assert [int(c.signals["Counter"]) for c in commands] == [i % 16 for i in range(40)]
    assert all(c.signals["Enable"] == 1 and c.dlc is None and not c.corrupt_crc and c.delay_s == 0 for c in commands)
    assert commands[0].signals["VoltageRequest"] > 0  # the target is above: it opens


def test_a_repeated_or_corrupt_status_is_not_answered() -> None:
    rig = Rig(_firmware())
    rig.run(3)
    assert rig.period(status="repeated") == []
    assert rig.period(status="bad_crc") == []
    assert len(rig.period()) == 1


def test_silence_gets_no_commands() -> None:
    firmware = _firmware()
    Rig(firmware).run(5)
    assert all(firmware.tick(t) == [] for t in (0.01, 0.1, 1.0))


def test_a_tps_disagreement_is_safe_from_that_status_and_recovers_on_the_tenth_plausible_one() -> None:
    rig = Rig(_firmware())
    assert _enables(rig.run(5)) == [1] * 5
    answers = rig.run(3, disagreement_v=0.2)
    assert _enables(answers) == [0, 0, 0]
    assert all(c.signals["VoltageRequest"] == 0 for c in _commands(answers))
    assert _enables(rig.run(5)) == [0] * 5
    assert _enables(rig.run(1, disagreement_v=0.2)) == [0]  # restarts the count
    assert _enables(rig.run(10)) == [0] * 9 + [1]
    assert rig.firmware.entries == 1 and rig.firmware.recoveries == 1


def test_the_tracks_agree_within_0_127_v_and_stay_inside_their_range() -> None:
    rig = Rig(_firmware())
    assert _enables(rig.run(3, disagreement_v=0.12)) == [1] * 3
    assert _enables(rig.run(3, disagreement_v=-0.12)) == [1] * 3
    assert _enables(rig.run(1, disagreement_v=0.13)) == [0]
    rig = Rig(_firmware())
    assert _enables(rig.run(3, angle=1.6)) == [1] * 3  # TPS1 4.57 V, TPS2 0.43 V: inside 0.25-4.75 V
    assert _enables(rig.run(1, angle=1.75)) == [0]  # TPS1 4.96 V, TPS2 0.04 V
    rig = Rig(_firmware())
    assert _enables(rig.run(1, angle=-0.1)) == [0]  # TPS1 0.245 V


@pytest.mark.parametrize("kind", ["bad_crc", "repeated", "absent", "counter_jump"])
def test_ten_missing_statuses_make_the_next_one_safe(kind: str) -> None:
    for missing, enabled in ((9, 1), (10, 0)):
        rig = Rig(_firmware())
        rig.run(5)
        if kind == "counter_jump":
            answers = [rig.period(skip=missing)]
        else:
            assert rig.run(missing, status=kind) == [[]] * missing  # nothing sent while they are missing
            answers = [rig.period()]
        assert _enables(answers) == [enabled], (kind, missing)


def test_the_integral_stops_at_the_limit_and_resets_on_recovery() -> None:
    rig = Rig(_firmware(), target_rad=0.4)
    answers = rig.run(20, angle=0.395)
    assert rig.firmware.law.integral > 0
    rig.run(1, disagreement_v=0.3)
    rig.run(10, angle=0.395)
    assert rig.firmware.law.integral == pytest.approx(0.005 * PERIOD)  # reset, then one status of law
    assert all(c.signals["Enable"] == 1 for c in _commands(answers))
    law = fw.Law(PERIOD)
    assert law.step(0.381, -20.0, (0.4, 0.0, 0.0), 84.0) == 12.0  # clipped, pushing the error's way
    assert law.integral == 0.0  # so no integrating, though 19 mrad is close enough to integrate
    law.step(0.381, 0.0, (0.4, 0.0, 0.0), 84.0)
    assert law.integral == pytest.approx(0.019 * PERIOD)
    law.step(0.3, 0.0, (0.4, 0.0, 0.0), 84.0)
    assert law.integral == pytest.approx(0.019 * PERIOD)  # 0.1 rad away: on its way, no integrating


# --- the seeded bugs: each does what it says ----------------------------------------------


def test_bug_no_tps_check() -> None:
    rig = Rig(_firmware("no_tps_check"))
    assert _enables(rig.run(20, disagreement_v=0.5)) == [1] * 20


def test_bug_slow_safe() -> None:
    rig = Rig(_firmware("slow_safe"))
    assert _enables(rig.run(31, disagreement_v=0.3)) == [1] * 29 + [0, 0]


def test_bug_no_recovery() -> None:
    rig = Rig(_firmware("no_recovery"))
    rig.run(2, disagreement_v=0.3)
    assert _enables(rig.run(100)) == [0] * 100


def test_bug_repeat_counter() -> None:
    counters = [int(c.signals["Counter"]) for c in _commands(Rig(_firmware("repeat_counter")).run(21))]
    assert counters[5] == counters[6] and counters[12] == counters[13] and counters[19] == counters[20]
    assert counters[:8] == [0, 1, 2, 3, 4, 5, 5, 6]


def test_bug_bad_crc(codec: Any) -> None:
    commands = _commands(Rig(_firmware("bad_crc")).run(200))
    assert [i for i, c in enumerate(commands) if c.corrupt_crc] == [99, 199]
    wrong, right = codec.encode(commands[99]), codec.encode(commands[98])
    assert wrong.data[0] != frame_crc(wrong.arbitration_id, wrong.data)
    assert right.data[0] == frame_crc(right.arbitration_id, right.data)


def test_bug_late_answer(codec: Any) -> None:
    commands = _commands(Rig(_firmware("late_answer")).run(3))
    assert [c.delay_s for c in commands] == [pytest.approx(1.5 * PERIOD)] * 3
    # ... and the loop waits it out before sending.
    bus = FakeBus(_one_period(codec))
    with pytest.raises(fw._Stopped):
        fw.run(bus, codec, _firmware("late_answer"))
    assert len(bus.sent) == 1 and bus.sent[0][0] - bus.last_recv_at >= 1.5 * PERIOD


def test_bug_enable_with_request() -> None:
    rig = Rig(_firmware("enable_with_request"))
    law = _commands(rig.run(5))[-1].signals["VoltageRequest"]
    safe = _commands(rig.run(3, disagreement_v=0.3))
    assert law != 0
    assert all(c.signals["Enable"] == 0 and c.signals["VoltageRequest"] == law for c in safe)


def test_bug_talks_in_silence() -> None:
    firmware = _firmware("talks_in_silence")
    Rig(firmware).run(5)  # the last status at t = 4 ms
    last = 4 * PERIOD
    assert firmware.tick(last + 2.9 * PERIOD) == []  # not silent yet
    first = firmware.tick(last + 3.1 * PERIOD)
    assert [f.name for f in first] == ["ETC_Command"] and first[0].signals["Counter"] == 5
    assert firmware.tick(last + 3.5 * PERIOD) == []  # its own timer: once a period
    assert len(firmware.tick(last + 4.2 * PERIOD)) == 1


def test_bug_double_answer() -> None:
    answers = Rig(_firmware("double_answer")).run(100)
    assert [i for i, a in enumerate(answers) if len(a) != 1] == [49, 99]
    first, second = answers[49]
    assert second.signals["Counter"] == (first.signals["Counter"] + 1) % 16
    assert second.signals["VoltageRequest"] == first.signals["VoltageRequest"]


def test_bug_sluggish() -> None:
    target = (0.4, 0.1, 0.0)
    right, slow = fw.Law(PERIOD), fw.Law(PERIOD, gain_scale=1 / 6)
    feed_forward = fw.Law(PERIOD, gain_scale=0.0).step(0.35, 0.2, target, 1400.0)  # the same in both
    feedback = right.step(0.35, 0.2, target, 1400.0) - feed_forward
    assert slow.step(0.35, 0.2, target, 1400.0) - feed_forward == pytest.approx(feedback / 6, rel=1e-9)
    assert _firmware("sluggish").law.gain_scale == pytest.approx(1 / 6)


def test_bug_stale_reaction() -> None:
    firmware = _firmware("stale_reaction")
    seen: list[float] = []
    step = firmware.law.step
    firmware.law.step = lambda angle, rate, target, gain: seen.append(angle) or step(angle, rate, target, gain)
    rig = Rig(firmware)
    angles = [0.1 + 0.001 * k for k in range(60)]
    for angle in angles:
        rig.period(angle=angle)
    assert seen[30:] == angles[:30]


def test_bug_wrong_dlc(codec: Any) -> None:
    commands = _commands(Rig(_firmware("wrong_dlc")).run(200))
    assert [i for i, c in enumerate(commands) if c.dlc is not None] == [99, 199]
    padded = codec.encode(commands[99])
    assert padded.dlc == 8 and bytes(padded.data[4:]) == bytes(4)
    assert codec.encode(commands[98]).dlc == 4


def test_bug_sends_target(codec: Any) -> None:
    answers = Rig(_firmware("sends_target")).run(200)
    extra = [(i, f) for i, a in enumerate(answers) for f in a if f.name != "ETC_Command"]
    assert [i for i, _ in extra] == [99, 199] and all(f.name == "ETC_Target" for _, f in extra)
    assert codec.encode(extra[0][1]).arbitration_id == 0x120
    assert len(_commands(answers)) == 200  # the commands are as they were


def test_every_bug_has_a_test_and_a_readme_row() -> None:
    names = {name.removeprefix("test_bug_") for name in globals() if name.startswith("test_bug_")}
    assert names == set(fw.BUGS)
    readme = (FIRMWARE.parent / "README.md").read_text()
    assert all(f"`{name}`" in readme for name in fw.BUGS)


# --- the loop, on a fake bus ----------------------------------------------------------------


def _encoded(codec: Any, name: str, signals: dict[str, float]) -> can.Message:
    message = codec.db.get_message_by_name(name)
    values = {signal: 0 for signal in message.signal_tree}
    values.update(signals)
    data = bytearray(message.encode(values))
    data[0] = frame_crc(message.frame_id, data)
    return can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)


def _one_period(codec: Any) -> list[can.Message]:
    """The rig's frames of one period, the status last, as the repository's own CRC makes them."""
    return [
        _encoded(codec, "ETC_Target", {"Counter": 1, "TargetAngle": 0.4}),
        _encoded(codec, "ETC_Sensors", {"Counter": 1, "Tps1Voltage": 0.75, "Tps2Voltage": 4.25}),
        _encoded(codec, "ETC_Status", {"Counter": 1, "ThrottleAngle": 0.1}),
    ]


class FakeBus:
    """Hands out its frames (and, with ``loopback``, the ones sent), then stops the loop as a signal would."""

    def __init__(self, frames: list[can.Message], *, loopback: bool = False) -> None:
        self.frames = list(frames)
        self.loopback = loopback
        self.sent: list[tuple[float, can.Message]] = []
        self.received = 0
        self.last_recv_at = 0.0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self.frames:
            raise fw._Stopped
        self.received += 1
        self.last_recv_at = time.monotonic()
        return self.frames.pop(0)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((time.monotonic(), msg))
        if self.loopback:
            self.frames.append(msg)


def test_the_loop_ignores_its_own_frames_coming_back(codec: Any) -> None:
    """udp_multicast hands a sender its own frames: neither its commands nor a seeded ETC_Target may count."""
    firmware = _firmware("sends_target")
    firmware._statuses = 99  # the next status is the 100th: an ETC_Target goes out with its command
    bus = FakeBus(_one_period(codec), loopback=True)
    with pytest.raises(fw._Stopped):
        fw.run(bus, codec, firmware)
    assert [m.arbitration_id for _, m in bus.sent] == [0xF0, 0x120]
    assert bus.received == 5  # the rig's three, then both echoes, which changed nothing:
    assert firmware.target == (pytest.approx(0.4), 0.0, 0.0) and firmware._last_counter["ETC_Target"] == 1
    command = codec.db.decode_message(0xF0, bus.sent[0][1].data, decode_choices=False)
    assert command["Counter"] == 0 and command["Enable"] == 1


# --- the program: real processes ------------------------------------------------------------


def _start(*argv: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", BLOCKED, str(FIRMWARE), *argv], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, env=env if env is not None else os.environ.copy(),
    )  # fmt: skip


def _wait_ready(process: subprocess.Popen[str], timeout_s: float = 20.0) -> None:
    assert process.stdout is not None
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline and process.poll() is None:
        line = process.stdout.readline()
        if line.strip() == "READY":
            return
    _, err = process.communicate(timeout=5)
    raise AssertionError(f"no READY (rc {process.returncode}): {line!r} {err}")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_ready_then_a_signal_ends_it_with_0(signum: int) -> None:
    group, port = private_multicast_group()
    env = {**os.environ, "ETCS_INTERFACE": "udp_multicast", "ETCS_CHANNEL": group}  # the rig's way
    process = _start("--bus-kwargs", f"port={port}", env=env)
    try:
        _wait_ready(process)
        time.sleep(0.2)
        sent = time.monotonic()
        process.send_signal(signum)
        process.wait(timeout=5)
        assert time.monotonic() - sent < 2.0
        assert process.returncode == 0, process.stderr.read() if process.stderr else ""
    finally:
        process.kill()
        process.communicate()


@pytest.mark.parametrize(
    "argv",
    [["-i", "udp_multicast", "-c", "239.74.1.1", "--bug", "nonsense"], ["-i", "virtual", "-c", "x", "--period", "0"],
     ["-i", "virtual", "-c", "x", "--frobnicate"], []],
    ids=["unknown-bug", "bad-period", "unknown-flag", "no-bus"],
)  # fmt: skip
def test_a_bad_flag_is_one_line_and_exit_2(argv: list[str]) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("ETCS_INTERFACE", "ETCS_CHANNEL")}
    process = _start(*argv, env=env)
    out, err = process.communicate(timeout=30)
    assert process.returncode == 2
    assert out == "" and len(err.splitlines()) == 1 and err.startswith("etb_firmware.py: error: "), err


def _closed_loop(scenario: str, tmp_path: Path) -> dict[str, Any]:
    group, port = private_multicast_group()
    bus = ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]
    firmware = _start(*bus)
    try:
        _wait_ready(firmware)
        emulator = subprocess.run(  # noqa: PLW1510 (the return code is asserted, with the emulator's stderr)
            [sys.executable, "-m", "hil.commands.emulator", str(ROOT / scenario), *bus, "--clock", "lockstep",
             "--out", str(tmp_path), "--quiet", "--no-plot", "--lockstep-timeout", "5"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert emulator.returncode == 0, emulator.stderr
        firmware.send_signal(signal.SIGTERM)
        firmware.wait(timeout=5)
        assert firmware.returncode == 0
    finally:
        firmware.kill()
        _, err = firmware.communicate()
    assert err == ""
    return json.loads((tmp_path / "report.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["scenarios/case1.yaml", "scenarios/realistic/case1.yaml"])
def test_the_correct_firmware_passes_in_lockstep(scenario: str, tmp_path: Path) -> None:
    report = _closed_loop(scenario, tmp_path)
    metrics = report["metrics"]
    assert report["verdict"] == "pass", report["reasons"]
    assert report["completed"] is True
    assert metrics["final_abs_error_rad"] <= 0.002
    assert metrics["settling_time_s"] is not None and metrics["settling_time_s"] < 0.2
    assert metrics["angle_bound_violations"]["samples"] == 0
    failed = {name: check["message"] for name, check in report["checks"].items() if not check["passed"]}
    assert not failed  # the rig's contract checks too (rejected frames, extra commands, ...)
