"""A recorded command stream, replayed by ``canplayer`` into a running emulator, replays the run.

Why: the point of a bus record is that it can drive the bench again (regression runs
against a captured ECU). A lock-step emulator with no controller, told that its commands come as a
stream (``--lockstep-commands stream``: they answer no status, so none is stale),
advances one period per command it receives, so playing back only the ETC_Command
frames of an earlier run, at their recorded pace, must reproduce the plant trajectory
exactly: the commands are the plant's only input and arrive at the start of their
period, as before.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from canproc import BUS_ARGS, IN_VM_ONLY, ExecProc, start_node
from loops import FRAME_LINE, LoopRuns

from dbc.contract import Contract
from emulator.trace import Trace

pytestmark = IN_VM_ONLY

#: Lock-step wall timeout while replaying: far longer than any gap in the recording,
#: so the emulator never advances on its own.
REPLAY_LOCKSTEP_TIMEOUT_S = 30.0


@pytest.mark.parametrize("player", ["canplayer", "etcs-hil replay"])
def test_a_replay_of_the_commands_reproduces_the_trajectory(
    loop_runs: LoopRuns, work: Path, contract: Contract, player: str
) -> None:
    original = loop_runs.get("case1-lockstep")
    command_id = contract.message("ETC_Command").frame_id
    recorded = [
        line
        for line in original.candump_log.read_text().splitlines()
        if (m := FRAME_LINE.match(line)) is not None and int(m["id"], 16) == command_id
    ]
    ticks = original.scenario.ticks
    # One command per period, and the controller's answer to the final state's status.
    assert len(recorded) == ticks + 1, f"expected {ticks + 1} recorded commands, but got {len(recorded)}"
    out = work / ("replay-canplayer" if player == "canplayer" else "replay-ours")
    out.mkdir()
    commands = out / "commands.log"
    commands.write_text("\n".join(recorded) + "\n")

    emulator = start_node(
        "emulator",
        [str(original.spec.scenario), *BUS_ARGS, "--clock", "lockstep", "--duration", str(original.spec.duration_s),
         "--out", str(out / "emulator"), "--quiet", "--lockstep-timeout", str(REPLAY_LOCKSTEP_TIMEOUT_S),
         "--lockstep-commands", "stream"],
        out / "emulator.out",
    )  # fmt: skip
    try:
        if player == "canplayer":
            # -I keeps the recorded gaps; vcan0=vcan0 maps the log's interface to ours.
            argv = ["canplayer", "-I", str(commands), "vcan0=vcan0"]
        else:  # ours, on its absolute deadlines
            argv = [sys.executable, "-m", "hil.cli", "replay", str(commands), *BUS_ARGS, "--quiet",
                    "--report", str(out / "replay.json")]  # fmt: skip
        proc = ExecProc(player, argv, out / "player.out")
        assert proc.wait(timeout_s=120.0) == 0, proc.details()
        assert emulator.wait(timeout_s=120.0) == 0, emulator.details()
    finally:
        emulator.kill()

    report = json.loads((out / "emulator" / "report.json").read_text())
    received = report["bus"]["emulator_receive"]
    assert received["accepted"] == {"ETC_Command": ticks}, received
    assert received["rejected"] == {}, received
    assert report["clock"]["command_waits_timed_out"] == 0, report["clock"]
    if player != "canplayer":
        summary = json.loads((out / "replay.json").read_text())
        assert summary["sent"] == ticks + 1 and summary["lateness_us"] is not None, summary
    replayed = Trace.read_csv(out / "emulator" / "trace.csv")
    assert len(replayed) == len(original.trace)
    # Bit for bit: same commands, same sub-steps, same arithmetic (trace.csv holds repr floats).
    for column in ("t", "theta", "omega", "u_request", "u_applied", "command_timeout"):
        same = np.array_equal(replayed[column], original.trace[column])
        worst = float(np.max(np.abs(replayed[column] - original.trace[column])))
        assert same, f"{column}: the replay differs from the original run by up to {worst:g}"
