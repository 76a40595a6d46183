"""``cangen -g 0`` floods vcan0 while the loop runs: it runs exactly as without, no bad command acts.

Why: a bench shares its bus with whatever else is on it, and a misbehaving node can
flood it. Once the loop runs (three statuses seen), for about a second, two kinds of
traffic go out:

* a live ``cangen -g 0 -e`` flood of random extended frames (random IDs, lengths and
  data): pure load, which the nodes' acceptance filters (applied by the kernel) keep
  away from them; candump records all of it;
* random standard frames made by ``cangen`` (its ``-x`` mode sends them nowhere; ``-v``
  prints them), half on the command ID 0F0 with its length, half on random IDs, played
  by ``canplayer`` one per millisecond (slower than a node can read, so they do reach
  the emulator). A random payload carries a valid CRC-8 once in 256 frames, and such
  a frame *would* be applied (the residual error rate of an 8-bit CRC, not a bug), so
  those few are screened out beforehand and counted: every injected frame the emulator
  reads must be rejected.

The loop runs lock-step, because timing is not what this tests: in real time at 25 Hz the
flood's three processes take the VM's two emulated CPUs from the Python nodes (measured:
10 of 60 periods overran, wake-up lateness p99 21.5 ms, two statuses answered late), and
the 25 Hz controller then leaves its barrier set: that measures the machine, not the bus
handling. In lock-step the flooded run must be the calm run, bit for bit.
"""

from __future__ import annotations

import dataclasses
import random
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from canproc import CHANNEL, IN_VM_ONLY, ExecProc, Proc, run_tool
from loops import SPECS, LoopRuns, contract_ids, frame_multiset, read_frames, run_loop
from rig import StatusWatcher

from dbc.contract import COMMAND, Contract, frame_crc
from emulator.trace import Trace

pytestmark = IN_VM_ONLY

#: Live flood: cangen's full speed in the VM is ~30 k frames/s.
EXTENDED_FRAMES = 20000
#: Random standard frames, made by cangen beforehand, screened, played 1 ms apart.
COMMAND_FRAMES = 600
RANDOM_ID_FRAMES = 600
GAP_S = 0.001
#: The controller's idle timeout during the flood (see the test).
FLOOD_CONTROLLER_IDLE_TIMEOUT_S = 10.0

_VERBOSE_FRAME = re.compile(r"^\s*\S+\s+([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F.]*)\s*$")


def cangen_frames(argv: list[str]) -> list[tuple[int, bytes]]:
    """Frames ``cangen -x -v`` generates (with local loopback off they reach no socket)."""
    output = run_tool(["cangen", CHANNEL, "-x", "-v", "-g", "0", *argv], timeout_s=120.0)
    frames = []
    for line in output.splitlines():
        match = _VERBOSE_FRAME.match(line)
        assert match is not None, f"expected cangen -v frame lines, but got {line!r}"
        frames.append((int(match.group(1), 16), bytes.fromhex(match.group(2).replace(".", ""))))
    return frames


def screen(frames: list[tuple[int, bytes]], contract: Contract) -> tuple[list[tuple[int, bytes]], int]:
    """Drop the frames our contract would accept by chance (right length, valid CRC)."""
    lengths = {m.frame_id: m.length for m in contract.database.messages}
    kept = [
        (can_id, data)
        for can_id, data in frames
        if not (lengths.get(can_id) == len(data) and data[0] == frame_crc(can_id, data))
    ]
    return kept, len(frames) - len(kept)


def _volts(contract: Contract, data: bytes) -> float:
    decoded = contract.message(COMMAND).decode(data, decode_choices=False)
    assert isinstance(decoded, dict)
    volts = decoded["VoltageRequest"]
    assert isinstance(volts, float | int)
    return float(volts)


def test_the_loop_holds_under_a_cangen_flood_and_no_bad_command_is_applied(
    loop_runs: LoopRuns, work: Path, contract: Contract, figures: dict[str, Any]
) -> None:
    baseline = loop_runs.get("case1-lockstep")
    command_id = contract.message(COMMAND).frame_id
    out = work / "flood"
    out.mkdir()

    made = cangen_frames(["-n", str(COMMAND_FRAMES), "-I", f"{command_id:03X}", "-L", "4", "-D", "r"])
    made += cangen_frames(["-n", str(RANDOM_ID_FRAMES), "-I", "r", "-L", "r", "-D", "r"])
    assert len(made) == COMMAND_FRAMES + RANDOM_ID_FRAMES
    random.Random(3).shuffle(made)  # commands and random IDs interleaved
    injected, lucky = screen(made, contract)
    play = out / "standard-frames.log"
    play.write_text(
        "".join(f"({k * GAP_S:.6f}) {CHANNEL} {i:03X}#{d.hex().upper()}\n" for k, (i, d) in enumerate(injected))
    )

    flooders: list[Proc] = []

    def flood(_emulator: Proc, _controller: Proc) -> None:
        with StatusWatcher(contract) as watcher:
            for _ in range(3):
                watcher.next(timeout_s=60.0)
        flooders.append(
            ExecProc(
                "cangen", ["cangen", CHANNEL, "-g", "0", "-e", "-L", "r", "-D", "r", "-n", str(EXTENDED_FRAMES),
                           "-p", "100"],
                out / "cangen.out",
            )
        )  # fmt: skip
        flooders.append(ExecProc("canplayer", ["canplayer", "-I", str(play)], out / "canplayer.out"))
        for proc in flooders:
            assert proc.wait(timeout_s=60.0) == 0, proc.details()

    # The flood's processes can starve the emulator for longer than the controller's usual
    # 1 s of idling: the controller then leaves, and every later period waits out the 10 s
    # lock-step timeout (the likely cause of a CI run whose emulator never finished).
    # Silence is not under test here, so the controller waits longer.
    spec = dataclasses.replace(
        SPECS["case1-lockstep"], key="case1-lockstep-flood", controller_head_start_s=0.0,
        controller_idle_timeout_s=FLOOD_CONTROLLER_IDLE_TIMEOUT_S,
    )  # fmt: skip
    # The flood's bad commands on the ECU's ID are the ECU's rejected frames, sent with no status to
    # answer (rejected_frames, commands_without_status: exit 1), as the rig cannot tell them from the
    # ECU's; a random ID that lands on one of the ETB's messages fails ecu_role (about 2 of the 600
    # do). Nothing else may fail, as on the host (tests/test_flood_udp.py).
    tolerated = frozenset({"rejected_frames", "commands_without_status", "extra_commands", "ecu_role"})
    run = run_loop(spec, out / "loop", during=flood, tolerated_failures=tolerated)
    handled_all = read_frames(run.bus_log)
    # What the flood cost, recorded before any check can stop the test.
    names = contract_ids(contract)
    dumped = read_frames(run.candump_log)
    on_bus = Counter(names.get(f.arbitration_id, "other") for f in dumped if not f.extended)
    injected_keys = {(i, False, d) for i, d in injected}
    figures["flood"] = {
        "extended_frames": EXTENDED_FRAMES,
        "standard_frames_injected": len(injected),
        "screened_out_valid_crc": lucky,
        "emulator_rejected": run.report["bus"]["emulator_receive"]["rejected"],
        "emulator_unknown_id": run.report["bus"]["emulator_receive"]["unknown_id"],
        "emulator_lost_frames": run.report["bus"]["emulator_receive"]["lost_frames"],
        "emulator_handled_frames": len(handled_all),
        "injected_frames_the_emulator_read": sum(f.key in injected_keys for f in handled_all),
        "candump_frames": len(dumped),
        "standard_frames_on_bus": dict(on_bus),
        "clock": run.report["clock"],
        "command_timeout_time_s": run.report["metrics"]["command_timeout_time_s"],
        "controller_receive": run.controller_report["receive"],
        "controller_statuses": run.controller_report["statuses"],
    }

    # The flood was on the bus: candump saw all of it.
    assert sum(f.extended for f in dumped) == EXTENDED_FRAMES
    assert Counter((i, False, d) for i, d in injected) <= frame_multiset(dumped)

    # Every injected command frame the emulator read was rejected, and none applied.
    handled = [f for f in handled_all if f.arbitration_id == command_id and not f.extended]
    bad_crc = sum(len(f.data) == 4 and f.data[0] != frame_crc(command_id, f.data) for f in handled)
    received = run.report["bus"]["emulator_receive"]
    assert bad_crc > 0
    assert received["rejected"].get("ETC_Command:crc") == bad_crc, received
    assert run.emulator_rc == 1 and not run.report["checks"]["rejected_frames"]["passed"], run.report["reasons"]
    asked = {
        _volts(contract, f.data)
        for f in dumped
        if f.arbitration_id == command_id and not f.extended and len(f.data) == 4
        and f.data[0] == frame_crc(command_id, f.data)
    }  # fmt: skip
    assert len(asked) > 1
    trace: Trace = run.trace
    applied = set(np.unique(np.concatenate([trace["u_request"], trace["u_applied"]])))
    strangers = sorted(applied - asked - {0.0})  # 0 V: before the first command, and on a timeout
    assert strangers == [], f"voltages the controller never asked for were applied: {strangers[:10]}"

    # The loop held: no period waited out the lock-step timeout, and every command the controller
    # sent to a period's status arrived valid, and was applied in it or counted stale. A flood frame on the
    # command ID that comes first after a status answers it (a rejected frame of the ECU's, as far
    # as the rig can tell: the stall fix advances the period on it), and the controller's own
    # answer then arrives after the period moved on: it is dropped and counted as stale. Only
    # when no flood frame got in first is the trajectory the calm run's, bit for bit.
    clock, bus = run.report["clock"], run.report["bus"]
    ticks = run.scenario.ticks
    assert clock["periods"] == ticks and clock["command_waits_timed_out"] == 0, clock
    # Every status was answered or, when a flood frame had answered it first and the next status
    # was out before the controller read it, skipped (the controller answers only the newest of a
    # backlog); every one of the controller's answers arrived valid (the receiver's count includes
    # the stale ones), but perhaps its last, the answer to the final state, sent after the
    # emulator's last period, and those the emulator's socket dropped under the flood: the
    # kernel's receive queue overflows when the flood starves the emulator (a CI run lost 2 of
    # the ECU's frames at 0.04x real time), and the receiver counts each as lost by its counter
    # jump. A command the rig read and did not count is still an error.
    controller = run.controller_report
    assert controller["statuses"] + controller["skipped_statuses"] in (ticks, ticks + 1), controller
    sent = controller["commands"] + sum(controller["safe_commands"].values())
    missing = sent - received["accepted"].get("ETC_Command", 0)
    assert 0 <= missing <= 1 + received["lost_frames"], (bus, controller)
    assert bus["stale_commands"] <= run.report["ecu_answers"]["rejected"], (bus, run.report["ecu_answers"])
    assert run.report["metrics"]["angle_bound_violations"]["samples"] == 0, run.report["metrics"]
    if bus["stale_commands"]:
        return
    for column in ("theta", "omega", "u_request", "u_applied", "command_timeout"):
        worst = float(np.max(np.abs(trace[column] - baseline.trace[column])))
        assert np.array_equal(trace[column], baseline.trace[column]), f"{column} differs from the calm run by {worst:g}"
