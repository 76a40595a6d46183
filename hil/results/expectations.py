"""Judging a scenario's ``expect:`` (:mod:`emulator.expectations`) on a run: one gating check each.

The same function judges a run (``run``, ``etcs-emulator``) and a recorded log (``report
--scenario``): the plant trace and the ECU's answer record (:mod:`emulator.answers`) are
what every path has. Fault anchors are read from the trace's ``faults_active`` (the rig's
ETC_FaultStatus): when the fault was *reported* active, as it happened, whether it was
declared with a time, a trigger, or commanded at run time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from emulator.answers import EcuAnswers
from emulator.expectations import Anchor, Expectation
from emulator.faults import KINDS
from emulator.scenario import Scenario
from emulator.trace import Trace
from hil.results.metrics import settling_time
from hil.results.verdict import Check

#: The signals of the ECU's answers (none in the run's last row, its final state).
ANSWER_SIGNALS = ("ETC_Command.Enable", "ETC_Command.VoltageRequest", "ETC_Status.CommandRejected", "answers",
                  "latency_s")  # fmt: skip
#: Float rules compare within this (decoded CAN values are exact multiples of their scale).
_TOLERANCE = 1e-9


class _NotJudged(Exception):  # noqa: N818 (a reason, not an error)
    """The window could not be made (an anchor that never happened, no rows): the check fails, saying why."""


def expectation_checks(expect: Sequence[Expectation], trace: Trace, answers: EcuAnswers,
                       scenario: Scenario) -> list[Check]:  # fmt: skip
    """One check per expectation, named ``expect.<name>``, gating; a failed one says where it failed."""
    series = _Series(trace, answers, scenario)
    checks = []
    for item in expect:
        name = f"expect.{item.name}"
        try:
            passed, message, at = _judge(item, series)
        except _NotJudged as why:
            checks.append(Check(name, False, f"{item.name}: not judged: {why}", gating=True))
            continue
        checks.append(Check(name, passed, f"{item.name}: {message}", gating=True, time_s=at))
    return checks


class _Series:
    """The per-period values expectations read, on the trace's rows."""

    def __init__(self, trace: Trace, answers: EcuAnswers, scenario: Scenario) -> None:
        self.t = trace["t"]
        self.period_s = scenario.control_period_s
        self.scenario = scenario
        n = len(self.t)
        padded = np.full((n, answers.data.shape[1]), np.nan)
        rows = min(n, len(answers))
        padded[:rows] = answers.data[:rows]
        #: Rows with an answer record: the run's last row (its final state) is answered by no one.
        self.answered_rows = rows
        self.answers = EcuAnswers(padded)
        self.trace = trace

    def signal(self, name: str) -> np.ndarray:
        tr, an = self.trace, self.answers
        with np.errstate(invalid="ignore"):
            values = {
                "ETC_Command.Enable": lambda: self.in_force(an["enable"]),
                "ETC_Command.VoltageRequest": lambda: self.in_force(an["request_v"]),
                "ETC_Status.ThrottleAngle": lambda: tr["theta"],
                "ETC_Status.AngularRate": lambda: tr["omega"],
                "ETC_Status.AppliedVoltage": lambda: tr["u_applied"],
                "ETC_Status.CommandTimeout": lambda: tr["command_timeout"],
                "ETC_Status.EndStopContact": lambda: tr["end_stop_contact"],
                "ETC_Status.CommandRejected": lambda: np.where(np.isnan(an["rejected"]), np.nan, an["rejected"] > 0),
                "ETC_ControllerDiag.FailSafe": lambda: tr["ecu_fail_safe"],
                "ETC_FaultStatus.ActiveFaults": lambda: tr["faults_active"],
                "angle_rad": lambda: tr["theta"],
                "target_rad": lambda: tr["theta_ref"],
                "error_rad": lambda: tr["theta"] - tr["theta_ref"],
                "abs_error_rad": lambda: np.abs(tr["theta"] - tr["theta_ref"]),
                "margin_rad": lambda: np.minimum(tr["theta"] - tr["bound_low"], tr["bound_high"] - tr["theta"]),
                "answers": lambda: an["answers"],
                "latency_s": lambda: an["latency_s"],
            }[name]()
        return np.asarray(values, dtype=np.float64)

    def in_force(self, answered: np.ndarray) -> np.ndarray:
        """A command field as the ETB holds it: the last valid command's value, carried over the
        periods without a new one, until the ETB's command timeout (then no value).

        A missing answer is the business of ``unanswered_statuses`` (with its allowance for
        scheduling noise in real time); an expectation judges what the firmware asked the
        throttle to do, and one late answer on a starved machine does not change that.
        """
        known = np.isfinite(answered)
        last = np.maximum.accumulate(np.where(known, np.arange(len(answered)), -1))
        held = np.where(last >= 0, answered[np.maximum(last, 0)], np.nan)
        timed_out = np.nan_to_num(self.trace["command_timeout"][: len(held)]) > 0
        return np.where(timed_out & ~known, np.nan, held)

    def time_of(self, anchor: Anchor, *, end: bool) -> float:
        """The anchor's plant time; raises _NotJudged when its event never happened."""
        if anchor.fault_start is not None or anchor.fault_end is not None:
            kind = anchor.fault_start or anchor.fault_end
            assert kind is not None
            mask = np.nan_to_num(self.trace["faults_active"]).astype(np.int64)
            on = ((mask >> (KINDS[kind].code - 1)) & 1) > 0
            started = np.flatnonzero(on)
            if not len(started):
                raise _NotJudged(f"the rig never reported {kind} active")
            if anchor.fault_start is not None:
                at = float(self.t[started[0]])
            else:
                after = np.flatnonzero(~on[started[0]:])
                if not len(after):
                    if end:  # a window until a fault's end that never came runs to the run's end
                        return self.end_s
                    raise _NotJudged(f"{kind} never ended")
                at = float(self.t[started[0] + after[0]])
        elif anchor.step is not None:
            at = self.scenario.phases[anchor.step].start_s
        elif anchor.t_s is not None:
            at = anchor.t_s
        else:
            at = self.end_s if end else 0.0
        return at + anchor.plus_s

    @property
    def end_s(self) -> float:
        return float(self.t[-1]) + self.period_s if len(self.t) else 0.0


def _judge(item: Expectation, series: _Series) -> tuple[bool, str, float | None]:
    start = series.time_of(item.after, end=False)
    stop = series.time_of(item.until, end=True) if item.until is not None else series.end_s
    half = series.period_s / 2
    rows = np.flatnonzero((series.t >= start - 1e-12) & (series.t < stop - 1e-12))
    if item.signal in ANSWER_SIGNALS or item.measure == "max_latency_s":
        rows = rows[rows < series.answered_rows]
    where = item.window_text()
    if not len(rows):
        raise _NotJudged(f"the window {where} (t = {start:.4f} to {stop:.4f} s) holds no period of the run")
    t = series.t[rows]
    if item.measure is not None:
        return _judge_measure(item, series, rows, start, where)
    assert item.signal is not None
    values = series.signal(item.signal)[rows]
    ok = np.ones(len(rows), dtype=bool)
    with np.errstate(invalid="ignore"):
        if item.equals is not None:
            ok &= np.abs(values - item.equals) <= _TOLERANCE * max(1.0, abs(item.equals))
        if item.at_most is not None:
            ok &= values <= item.at_most + _TOLERANCE
        if item.at_least is not None:
            ok &= values >= item.at_least - _TOLERANCE
    rule = f"{item.signal} {item.rule_text()}"
    bad = np.flatnonzero(~ok)
    if item.within_s is None:
        if not len(bad):
            return True, f"{rule} {where}: held in all {len(rows)} periods", None
        first = int(bad[0])
        return False, (f"{rule} {where}: not held in {len(bad)} of {len(rows)} periods, first at t = {t[first]:.4f} s "
                       f"({_value(values[first])})"), float(t[first])  # fmt: skip
    if not len(bad):
        held_from = float(t[0])
    elif bad[-1] == len(rows) - 1:
        last = int(bad[-1])
        return False, (f"{rule} within {item.within_s:g} s, {where}: not held at the window's end "
                       f"(t = {t[last]:.4f} s, {_value(values[last])})"), start + item.within_s  # fmt: skip
    else:
        held_from = float(t[bad[-1] + 1])
    reaction = max(0.0, held_from - start)
    said = f"held from t = {held_from:.4f} s, {reaction:.4g} s after {item.after.describe()}"
    if reaction <= item.within_s + half:
        return True, f"{rule} within {item.within_s:g} s, {where}: {said}", None
    return False, f"{rule} within {item.within_s:g} s, {where}: {said} (at most {item.within_s:g} s)", float(
        start + item.within_s
    )


def _judge_measure(item: Expectation, series: _Series, rows: np.ndarray, start: float,
                   where: str) -> tuple[bool, str, float | None]:  # fmt: skip
    t = series.t[rows]
    value: float | None
    if item.measure == "settling_time_s":
        error = series.signal("error_rad")[rows]
        band = item.band_rad
        if band is None:
            level = abs(float(series.signal("target_rad")[rows[0]]))
            band = series.scenario.metrics.settling_band_fraction * level
        value = settling_time(t, error, band, start)
        band_text = f" (band {band:.4g} rad)"
    else:
        band_text = ""
        samples = {
            "max_latency_s": lambda: series.signal("latency_s")[rows],
            "max_abs_error_rad": lambda: series.signal("abs_error_rad")[rows],
            "final_abs_error_rad": lambda: series.signal("abs_error_rad")[rows[-1:]],
            "min_margin_rad": lambda: series.signal("margin_rad")[rows],
        }[str(item.measure)]()
        known = samples[np.isfinite(samples)]
        if not len(known):
            raise _NotJudged(f"{item.measure} {where}: no value in the window")
        value = float(np.min(known) if item.measure == "min_margin_rad" else np.max(known))
    rule = f"{item.measure} {item.rule_text()}"
    if value is None:
        return False, f"{rule} {where}{band_text}: it never settled", float(t[-1])
    passed = (item.at_most is None or value <= item.at_most + _TOLERANCE) and (
        item.at_least is None or value >= item.at_least - _TOLERANCE
    )
    return passed, f"{rule} {where}{band_text}: {value:.4g}", None if passed else float(t[0])


def _value(x: float) -> str:
    return "no value: no command in force" if math.isnan(x) else f"value {x:g}"
