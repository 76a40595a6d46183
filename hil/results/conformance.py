"""The contract's answer rules, checked on every run and gating by default: what any firmware must do on the bus.

A firmware that never leaves its safe state, answers late or twice, or repeats its alive
counter keeps the plate inside its bounds as well as a good one; these checks see it in the
ECU's answers (:mod:`emulator.answers`), whatever the plate did:

* ``rejected_frames``: no frame of the ECU's messages (ETC_Command, ETC_ControllerDiag) was
  rejected (CRC, alive counter, length, range); rejections of a tester's frames are listed,
  not held against the ECU;
* ``unanswered_statuses``: every status the ECU could accept was answered within its period
  (lock-step: before the rig gave up waiting; real time: before the next status);
* ``extra_commands``: at most one ETC_Command per status;
* ``commands_without_status``: no command in a period without a status to answer (the ETC
  contract: nothing is sent while no status comes), nor, in lock-step, one sent before the
  period's status went out;
* ``enable_off_request``: no valid command with Enable = 0 and a VoltageRequest other than 0;
* ``ecu_role``: no frame of a message the DBC gives the ETB or the rig came from anyone else.

The rig's own injected bus faults act on the rig's frames (a dropped, delayed or corrupted
status is no status the ECU could accept), so they never count against the ECU. From a
recorded log (``report``), rejected commands are known only by their count: they are not
in the per-status answers, and ``rejected_frames`` says them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from dbc.contract import COMMAND, CONTROLLER_DIAG
from emulator.answers import ANSWER_COLUMNS, EcuAnswers
from etcs_common.quantiles import percentile
from hil.results.verdict import Check

#: The contract's messages that the ECU sends (the DBC's transmitter ECU).
ECU_MESSAGES = (COMMAND, CONTROLLER_DIAG)
#: The conformance checks, in report order; all gate unless a run is told otherwise.
CONFORMANCE_CHECKS = (
    "rejected_frames", "unanswered_statuses", "extra_commands", "commands_without_status", "enable_off_request",
    "ecu_role",
)  # fmt: skip


def _periods(what: str, mask: np.ndarray, t: np.ndarray, total: int) -> str:
    first = float(t[np.flatnonzero(mask)[0]])
    n = int(np.count_nonzero(mask))
    return f"{what} in {n} of {total} periods (first at t = {first:.4f} s)"


def rejected_frames_check(rejected: Mapping[str, int]) -> Check:
    """The ECU's rejected frames gate; others (a tester's) are said, not held against the ECU."""
    ecu = {key: n for key, n in rejected.items() if key.split(":")[0] in ECU_MESSAGES}
    other = {key: n for key, n in rejected.items() if key not in ecu}
    said = f"; not the ECU's: {sum(other.values())} ({_detail(other)})" if other else ""
    if not ecu:
        return Check("rejected_frames", True, "no frame of the ECU's was rejected" + said, gating=True)
    rejected_line = f"{sum(ecu.values())} frames of the ECU's were rejected ({_detail(ecu)}){said}"
    return Check("rejected_frames", False, rejected_line, gating=True)


def _detail(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{n} {key}" for key, n in sorted(counts.items(), key=lambda kv: -kv[1])[:5])


def conformance_checks(answers: EcuAnswers, receive: Mapping[str, Any], *, clock: str,
                       late_share: float = 0.0) -> list[Check]:  # fmt: skip
    """The checks of the module's docstring on one run's answers and its receiver's counts (all gating).

    A period the rig spoiled (``rig_fault``: a status published late in real time, a status
    missing from a log), and the period after it (where a late answer lands), are not held
    against the ECU; the ``clock`` check says how often a real-time rig fell behind.

    ``late_share`` (real time only): the answer checks allow breaches in up to this share of
    the statuses. On a machine that is not real-time, a process is now and then descheduled
    for longer than a period; a firmware that is late every time fails all the same.
    """
    checks = [rejected_frames_check(receive.get("rejected", {}))]
    t, total = answers["t"], len(answers)
    spoiled = answers["rig_fault"] > 0
    excused = spoiled | np.concatenate(([False], spoiled[:-1]))
    fresh = (answers["status_fresh"] > 0) & ~excused
    count = np.where(excused, 1, answers["answers"])
    within = "before the rig stopped waiting" if clock == "lockstep" else "before the next status"
    if excused.any():
        within += f" ({int(np.count_nonzero(excused))} periods the rig spoiled left out: a late or lost status)"
    allowed = int(late_share * total) if clock == "realtime" else 0
    if allowed:
        within += f", {allowed} allowed ({late_share:.1%} of the statuses: scheduling noise)"
    # A real-time rig that spoiled more periods than that did not test the firmware at its period: the answer
    # checks then say what they saw, but do not gate (the clock check says why).
    behind = clock == "realtime" and np.count_nonzero(spoiled) > max(allowed, 0)
    if behind:
        within += "; not judged: the rig itself fell behind its period"
    unanswered = fresh & (count == 0)
    checks.append(Check(
        "unanswered_statuses", bool(np.count_nonzero(unanswered) <= allowed),
        _periods(f"a status was not answered {within}", unanswered, t, total) if unanswered.any()
        else f"every status was answered {within} ({int(np.count_nonzero(fresh))} statuses)", gating=not behind,
    ))  # fmt: skip
    extra = count > 1
    checks.append(Check(
        "extra_commands", bool(np.count_nonzero(extra) <= allowed),
        _periods("more than one ETC_Command answered a status", extra, t, total) if extra.any()
        else "at most one ETC_Command per status", gating=not behind,
    ))  # fmt: skip
    unsolicited = (~fresh & ~excused & (count > 0)) | (answers["early"] > 0)
    checks.append(Check(
        "commands_without_status", bool(np.count_nonzero(unsolicited) <= allowed),
        _periods("ETC_Command sent with no status to answer", unsolicited, t, total) if unsolicited.any()
        else "no ETC_Command without a status to answer", gating=not behind,
    ))  # fmt: skip
    off = answers["enable_off_request"] > 0
    checks.append(Check(
        "enable_off_request", not off.any(),
        _periods("Enable = 0 with a non-zero VoltageRequest", off, t, total) if off.any()
        else "no command with Enable = 0 asked for a voltage", gating=True,
    ))  # fmt: skip
    foreign = dict(receive.get("foreign_own_frames", {}))
    checks.append(Check(
        "ecu_role", not foreign,
        f"{sum(foreign.values())} frames of the ETB's or the rig's messages came from another node ({_detail(foreign)})"
        if foreign else "no node sent a frame of the ETB's or the rig's messages", gating=True,
    ))  # fmt: skip
    return checks


def answers_from_log(statuses: Any, commands: Any, *, realtime: bool = True) -> EcuAnswers:
    """The answer record of a recorded log: ``statuses`` and ``commands`` are its accepted frames (MessageArrays).

    A period is an accepted status up to the next one; the commands logged in it answer it.
    Latency is the logged time from the status to its first answer (a lock-step log stamps
    plant time: 0 there). Rejected commands are not in the log's accepted frames, and a log
    has no ``early``.
    """
    n = len(statuses.timestamp)
    data = np.full((n, len(ANSWER_COLUMNS)), np.nan)
    col = {c: i for i, c in enumerate(ANSWER_COLUMNS)}
    data[:, col["t"]] = statuses.t
    data[:, col["status_fresh"]] = 1.0
    at = statuses.index
    upto = np.append(at[1:], np.iinfo(np.int64).max) if n else at
    first = np.searchsorted(commands.index, at)
    end = np.searchsorted(commands.index, upto)
    counts = end - first
    data[:, col["answers"]] = counts
    data[:, col["rejected"]] = 0.0
    data[:, col["early"]] = 0.0
    # The rig spoiled a period: the next status is missing (a gap in its alive counter), or, on a wall-time
    # real-time log, this one came over a quarter period late.
    counter = statuses.signals["Counter"].astype(np.int64) if n else np.zeros(0, dtype=np.int64)
    lost_next = np.append((np.diff(counter) % 16) != 1, False) if n else np.zeros(0, dtype=bool)
    late = np.zeros(n, dtype=bool)
    if realtime and n > 2:
        gaps = np.diff(statuses.timestamp, prepend=statuses.timestamp[:1])
        late = gaps > 1.25 * float(np.median(gaps[1:]))
    data[:, col["rig_fault"]] = lost_next | late
    answered = counts > 0
    if len(commands.timestamp):
        last = np.clip(end - 1, 0, None)
        enable, request = commands.signals["Enable"], commands.signals["VoltageRequest"]
        data[answered, col["latency_s"]] = commands.timestamp[first[answered]] - statuses.timestamp[answered]
        data[answered, col["enable"]] = enable[last[answered]]
        data[answered, col["request_v"]] = request[last[answered]]
        off = ((enable < 0.5) & (request != 0.0)).astype(np.int64)
        cumulative = np.concatenate(([0], np.cumsum(off)))
        data[:, col["enable_off_request"]] = cumulative[end] - cumulative[first]
    else:
        data[:, col["enable_off_request"]] = 0.0
    return EcuAnswers(data)



def ecu_checks(scenario: Any, trace: Any, answers: EcuAnswers, receive: Mapping[str, Any], *, clock: str,
               roles_known: bool = True, late_share: float = 0.0) -> list[Check]:  # fmt: skip
    """Every check on the firmware: the conformance checks, then the scenario's expectations (all gating).

    ``roles_known``: False for a recorded log, which does not say who sent a frame (``ecu_role`` is left out).
    """
    from hil.results.expectations import expectation_checks

    checks = conformance_checks(answers, receive, clock=clock, late_share=late_share)
    if not roles_known:
        checks = [c for c in checks if c.name != "ecu_role"]
    return checks + expectation_checks(scenario.expect, trace, answers, scenario)


def undriven_rows(answers: EcuAnswers, trace: Any) -> np.ndarray:
    """The trace's rows where the plate was not the firmware's to drive: the bounds there are not the firmware's.

    A row is undriven when the command in force (the last valid one, held) has Enable = 0, the
    firmware's safe state, or when the ETB applies its command timeout: the H-bridge is off and
    the spring has the plate. Whether the firmware was right to let go is judged by the
    conformance checks and the scenario's expectations, not by the bounds. Rows before the
    first command, and the final row, follow the rule as well (the final row: as the last period).
    """
    n = len(trace)
    enable = np.full(n, np.nan)
    rows = min(n, len(answers))
    enable[:rows] = answers["enable"][:rows]
    known = np.flatnonzero(np.isfinite(enable))
    if len(known):  # the command in force: forward fill of the last valid command's Enable
        held = np.maximum.accumulate(np.where(np.isfinite(enable), np.arange(n), -1))
        in_force = np.where(held >= 0, enable[np.clip(held, 0, None)], np.nan)
    else:
        in_force = enable
    timeout = np.nan_to_num(trace["command_timeout"]) > 0
    with np.errstate(invalid="ignore"):
        return (in_force < 0.5) | timeout


def answers_summary(answers: EcuAnswers) -> dict[str, Any]:
    """report.json's ``ecu_answers``: statuses, answers, and the ECU's latency from status to answer."""
    latency = answers["latency_s"]
    known = latency[np.isfinite(latency)]
    out: dict[str, Any] = {
        "periods": len(answers),
        "statuses": int(np.count_nonzero(answers["status_fresh"] > 0)),
        "answers": int(np.nansum(answers["answers"])),
        "rejected": int(np.nansum(answers["rejected"])),
        "early": int(np.nansum(answers["early"])),
        "rig_spoiled_periods": int(np.count_nonzero(answers["rig_fault"] > 0)),
        "safe_periods": int(np.count_nonzero(answers["enable"] < 0.5)),
    }
    if len(known):
        out.update(latency_first_s=float(known[0]), latency_p50_s=percentile(known, 50),
                   latency_p99_s=percentile(known, 99), latency_max_s=float(known.max()))  # fmt: skip
    return out
