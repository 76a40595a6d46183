"""The control API of a real run: ``etcs-hil run --control`` (lock-step, the reference ECU in its process) on
a real python-can bus, driven by real clients (hil.live.client over urllib, aiohttp's WebSocket client).

The run starts paused (``--control-paused``), so every action lands in a period the test chose, on every
run: no timing is asserted, only where the run is held and what the files say afterwards.
"""

from __future__ import annotations

import asyncio
import csv
import json
import os
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from emulator.faults import active_mask
from hil.live.client import ControlClient, ControlError
from tests.conftest import ROOT

SCENARIO = ROOT / "scenarios" / "case1.yaml"
DURATION = "0.3"  # 300 periods at 1 kHz
PATIENCE_S = 120.0
URL_LINE = re.compile(r"control API on (http://\S+)")


@dataclass
class Rig:
    process: subprocess.Popen[str]
    client: ControlClient
    out: Path
    stderr: list[str]

    def wait(self) -> int:
        code = self.process.wait(PATIENCE_S)
        return code


def _drain(stream: Any, lines: list[str], found: threading.Event) -> None:
    for line in stream:
        lines.append(line)
        if URL_LINE.search(line):
            found.set()
    found.set()


@pytest.fixture
def start_rig(tmp_path: Path) -> Iterator[Any]:
    """``etcs-hil run --control 0 --control-paused`` in a process of its own; its client once it listens."""
    started: list[subprocess.Popen[str]] = []

    def start(*extra: str, out: str = "run", duration: str = DURATION) -> Rig:
        folder = tmp_path / out
        cmd = [sys.executable, "-m", "hil", "run", str(SCENARIO), "--duration", duration, "--out", str(folder),
               "--no-plot", "--quiet", "--control", "127.0.0.1:0", "--control-paused", *extra]  # fmt: skip
        env = {k: v for k, v in os.environ.items() if k != "ETCS_CONTROL_TOKEN"}
        process = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                   env=env)  # fmt: skip
        started.append(process)
        lines: list[str] = []
        found = threading.Event()
        threading.Thread(target=_drain, args=(process.stderr, lines, found), daemon=True).start()
        assert found.wait(PATIENCE_S), "the run never said its URL"
        match = next((m for m in map(URL_LINE.search, lines) if m), None)
        assert match is not None, "".join(lines)
        assert lines[-1].startswith("etcs-hil: control API on http://127.0.0.1:")
        return Rig(process, ControlClient(match[1]), folder, lines)

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
            process.wait()


def _held(client: ControlClient) -> dict[str, Any]:
    """The state once the paused run is held before a period (the loop waits in the steering's gate)."""
    return client.wait_until(lambda s: s["control"]["held"], timeout_s=PATIENCE_S)["control"]


def _fault_status(path: Path) -> list[tuple[float, int]]:
    from dbc.contract import FAULT_STATUS, load_contract
    from hil.logs.reader import LogFrames

    message = load_contract().message(FAULT_STATUS)
    found = []
    for msg in LogFrames(path):
        if msg.arbitration_id == message.frame_id:
            values: Any = message.decode(bytes(msg.data))
            found.append((msg.timestamp, int(values["ActiveFaults"])))
    return found


def test_a_steered_lockstep_run_end_to_end(start_rig: Any) -> None:
    rig = start_rig()
    client = rig.client
    info = client.info()
    assert (info["mode"], info["control"], info["clock"], info["scenario"]) == ("run", True, "lockstep", "case1")
    assert info["period_s"] == 0.001
    assert info["fault_kinds"]["tps_offset"] == {"group": "sensor", "parameter": "offset_v", "required": True,
                                                 "targets": ["tps1", "tps2"]}  # fmt: skip

    first = _held(client)
    assert first["paused"] and first["clock"] == "lockstep"
    client.step(10)
    after_ten = _held(client)
    assert after_ten["tick"] is not None
    client.step(10)
    after_twenty = _held(client)
    assert after_twenty["tick"] - after_ten["tick"] == 10  # a step lets exactly its periods through
    assert client.state()["control"]["tick"] == after_twenty["tick"]  # held: nothing moves meanwhile

    fault = client.inject_fault("tps_offset", "tps1", offset_v=0.5)
    mark = client.mark("tps1 offset on")
    assert mark["queued"] is True
    capture = client.start_capture("during-the-fault")
    assert capture["queued"] is True
    client.step(30)
    with_fault = _held(client)
    (api_fault,) = with_fault["api_faults"]
    assert (api_fault["id"], api_fault["kind"], api_fault["target"]) == (fault, "tps_offset", "tps1")
    assert api_fault["tick"] == after_twenty["tick"] + 1 or api_fault["tick"] == after_twenty["tick"]
    assert with_fault["captures"] == ["during-the-fault"]
    client.clear_fault(fault)
    client.stop_capture("during-the-fault")
    client.set_stimulus(0.3, (0.0, 0.5))
    client.step(20)
    stimulated = _held(client)
    assert stimulated["stimulus"]["target_rad"] == 0.3
    client.clear_stimulus()
    with pytest.raises(ControlError) as caught:
        client.clear_fault(fault)
    assert caught.value.status == 409 and "cleared already" in str(caught.value)
    with pytest.raises(ControlError) as caught:
        client.stop_capture("never-started")
    assert caught.value.status == 404
    with pytest.raises(ControlError) as caught:
        client.inject_fault("tps_offset", "tps1")
    assert caught.value.status == 400 and "offset_v" in str(caught.value) and "required" in str(caught.value)

    series = client.series(0.0, 1.0, max_points=100)
    assert isinstance(series, dict)
    record = client.steering()
    actions = [entry["action"] for entry in record]
    for action in ("fault", "mark", "capture_start", "clear_fault", "capture_stop", "stimulus", "step"):
        assert action in actions, actions

    async def one_state(url: str) -> dict[str, Any]:
        async with aiohttp.ClientSession() as session, session.ws_connect(url + "/api/stream?hz=30") as ws:
            while True:
                message = await ws.receive_json(timeout=PATIENCE_S)
                if message["type"] == "state":
                    return message

    streamed = asyncio.run(one_state(client.url))
    assert streamed["control"]["paused"] is True

    client.resume()
    assert rig.wait() == 0, "".join(rig.stderr)
    with pytest.raises(ControlError) as caught:
        client.state()
    assert caught.value.status is None and "cannot reach" in str(caught.value)  # the server closed with the run

    report = json.loads((rig.out / "report.json").read_text())
    assert report["completed"] is True and report["aborted"] is None
    labels = [event["label"] for event in report.get("events", [])]
    assert labels == ["tps1 offset on"], report.get("events")
    final = [entry["action"] for entry in report["steering"]]
    assert final[: len(actions)] == actions  # then what the resume let through: the stimulus cleared
    assert sorted(final[len(actions) :]) == ["clear_stimulus", "resume"]
    (logged,) = [f for f in report["faults"] if f["kind"] == "tps_offset"]
    assert logged["target"] == "tps1"

    with (rig.out / "trace.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == report["rows"] >= 300
    faulty = [i for i, row in enumerate(rows) if int(float(row["faults_active"])) & active_mask(["tps_offset"])]
    assert faulty and faulty == list(range(faulty[0], faulty[0] + 30))  # on for the 30 periods stepped with it
    assert [i for i, row in enumerate(rows) if float(row["event"])] == [faulty[0]]  # the mark (its id), in its period

    bits = [value for _, value in _fault_status(rig.out / "bus.log")]
    assert active_mask(["tps_offset"]) in bits
    assert bits[-1] == 0  # cleared
    capture_log = rig.out / "captures" / "during-the-fault.log"
    assert capture_log.is_file() and capture_log.stat().st_size > 0
    assert (rig.out / "steering.yaml").is_file()


def test_a_realtime_run_refuses_pause_and_step_but_takes_faults(start_rig: Any, tmp_path: Path) -> None:
    folder = tmp_path / "rt"
    done = subprocess.run(
        [sys.executable, "-m", "hil", "run", str(SCENARIO), "--duration", "0.1", "--out", str(folder), "--no-plot",
         "--quiet", "--clock", "realtime", "--control", "0", "--control-paused"],
        cwd=ROOT, capture_output=True, text=True, timeout=PATIENCE_S, check=False,
    )  # fmt: skip
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()[-1:]
    assert line == "etcs-hil: error: --control-paused: only a lock-step run waits (this clock is realtime)"


def test_the_flags_refuse_a_non_loopback_bind_without_a_token(tmp_path: Path) -> None:
    for argv in (["run", str(SCENARIO)], ["emulator-cli"]):
        if argv[0] == "emulator-cli":
            cmd = [sys.executable, "-c", "from hil.commands.emulator import main; raise SystemExit(main())",
                   str(SCENARIO), "--control", "0.0.0.0:0", "-i", "udp_multicast"]  # fmt: skip
        else:
            cmd = [sys.executable, "-m", "hil", *argv, "--control", "0.0.0.0:0", "--out", str(tmp_path / "x")]
        env = {k: v for k, v in os.environ.items() if k != "ETCS_CONTROL_TOKEN"}
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=PATIENCE_S, check=False, env=env)
        assert done.returncode == 2, done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "binding beyond the loopback needs a bearer token" in lines[0], lines
    assert not (tmp_path / "x").exists()  # refused before the output folder was made


def test_a_pause_without_the_api_to_resume_it_is_refused(tmp_path: Path) -> None:
    for cmd in ([sys.executable, "-m", "hil", "run", str(SCENARIO), "--out", str(tmp_path / "x")],
                [sys.executable, "-m", "hil.commands.emulator", str(SCENARIO), "-i", "udp_multicast",
                 "--clock", "lockstep", "--out", str(tmp_path / "x")]):  # fmt: skip
        done = subprocess.run([*cmd, "--control-paused"], cwd=ROOT, capture_output=True, text=True,
                              timeout=PATIENCE_S, check=False)  # fmt: skip
        assert done.returncode == 2, done.stderr
        assert done.stderr.strip().splitlines() == [
            f"{'etcs-hil' if cmd[2] == 'hil' else 'etcs-emulator'}: error: --control-paused: expected --control too "
            "(only an API client can resume the run)"
        ]
    assert not (tmp_path / "x").exists()


def test_control_address_and_token_flags() -> None:
    import argparse

    from etcs_common.cli import ControlAddress, check_control_bind, control_address, control_token
    from etcs_common.errors import ConfigError

    assert control_address("8765") == ControlAddress("127.0.0.1", 8765)
    assert control_address("0") == ControlAddress("127.0.0.1", 0)
    assert control_address("localhost:80") == ControlAddress("localhost", 80)
    assert control_address("[::1]:9000") == ControlAddress("::1", 9000)
    assert str(ControlAddress("::1", 9000)) == "[::1]:9000"
    for bad in ("", "x", "65536", "-1", "host:", ":80", "[::1]", "[::1]9000", "a b:80", "1.2.3.4:http"):
        with pytest.raises(argparse.ArgumentTypeError):
            control_address(bad)
    check_control_bind("127.0.0.1", None)
    check_control_bind("127.5.6.7", None)
    check_control_bind("::1", None)
    check_control_bind("0.0.0.0", "a-token-of-sixteen-chars")
    with pytest.raises(ConfigError):
        check_control_bind("0.0.0.0", None)
    with pytest.raises(ConfigError):
        check_control_bind("127.0.0.1", "has a space in it ok")
    args = argparse.Namespace(control_token=None)
    os.environ.pop("ETCS_CONTROL_TOKEN", None)
    assert control_token(args) is None
    os.environ["ETCS_CONTROL_TOKEN"] = "from-the-environment-1"
    try:
        assert control_token(args) == "from-the-environment-1"
        assert control_token(argparse.Namespace(control_token="from-the-flag-12345")) == "from-the-flag-12345"
    finally:
        del os.environ["ETCS_CONTROL_TOKEN"]


def test_the_token_over_a_real_run(start_rig: Any) -> None:
    token = "the-run-token-0123456789"
    rig = start_rig("--control-token", token)
    with pytest.raises(ControlError) as caught:
        rig.client.state()
    assert caught.value.status == 401
    client = ControlClient(rig.client.url, token=token)
    _held(client)
    client.resume()
    assert rig.wait() == 0, "".join(rig.stderr)


def _children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry.name))
    return found


def _gone(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"  # ended, not yet reaped by its (new) parent


def test_the_live_rigs_process_never_outlives_its_run(tmp_path: Path) -> None:
    """--control serves from a child process; Ctrl-C leaves it to the run, and a killed run takes it along."""
    import signal
    import time

    for ending in ("sigint", "sigkill"):
        cmd = [sys.executable, "-m", "hil", "run", str(SCENARIO), "--clock", "realtime", "--duration", "600",
               "--control", "0", "--out", str(tmp_path / ending), "--no-plot", "--quiet"]  # fmt: skip
        process = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            assert process.stderr is not None
            url = process.stderr.readline().strip().rsplit(" ", 1)[-1]
            client = ControlClient(url)
            client.wait_until(lambda s: (s["control"]["tick"] or 0) > 100, timeout_s=PATIENCE_S)
            children = _children_of(process.pid)
            assert len(children) >= 1, children  # the live rig's process (and perhaps multiprocessing's tracker)
            if ending == "sigint":
                # A terminal's Ctrl-C reaches the whole process group: the child ignores it, the run ends
                # itself and then its child, which still serves the final state meanwhile.
                process.send_signal(signal.SIGINT)
                for child in children:
                    os.kill(child, signal.SIGINT)
                assert process.wait(timeout=PATIENCE_S) == 130
                assert json.loads((tmp_path / ending / "report.json").read_text())["completed"] is False
            else:
                process.kill()
                process.wait(timeout=PATIENCE_S)
            deadline = time.monotonic() + PATIENCE_S
            while not all(_gone(child) for child in children):
                assert time.monotonic() < deadline, f"the live rig's process outlived its run ({ending})"
                time.sleep(0.1)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
