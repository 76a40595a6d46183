"""A scenario's ``expect:``: checks on the firmware's behaviour in time windows anchored to events.

Written for people who write test specifications: each expectation names a window, a
quantity and a rule. For example, in a fault scenario::

    expect:
      - name: goes_safe                       # the check's name: expect.goes_safe
        after: {fault_start: tps_disagreement}
        until: {fault_end: tps_disagreement}
        within_s: 0.003                       # allowed reaction time, from the window's start
        signal: ETC_Command.Enable
        equals: 0
      - name: settles
        after: {step: 1}                      # the first target step
        measure: settling_time_s
        at_most: 0.2

* The window runs from ``after`` (default: the run's start) to ``until`` (default: its end).
  An anchor is one of ``fault_start: KIND`` / ``fault_end: KIND`` (the first time the rig
  reports that fault active, ETC_FaultStatus, / no longer active), ``step: N`` (the start of
  the scenario's N-th phase after the first, N >= 1) or ``t_s: T`` (plant time), plus
  ``plus_s`` seconds.
* A ``signal`` is sampled once per control period (:data:`SIGNALS`); ``equals``, ``at_most``
  and ``at_least`` say what it must be. Without ``within_s`` it must hold in every period of
  the window; with it, from ``within_s`` after the window's start to its end (the check
  reports when it began to hold for good: the firmware's reaction time). A period without
  the value (no command answered the status) does not hold.
* A ``measure`` is one figure of the window (:data:`MEASURES`), bounded by ``at_most`` or
  ``at_least``.

Every mistake is one line naming the file and the key; an unknown signal or measure names
the closest one. The rules are judged in :mod:`hil.results.expectations`, the same way on a
run, on ``etcs-emulator`` and on a recorded log (``etcs-hil report --scenario``).
"""

from __future__ import annotations

from dataclasses import dataclass

from emulator.faults import KINDS
from etcs_common.config import check, param, suggest

#: The per-period signals an expectation can test, and what each is.
SIGNALS: dict[str, str] = {
    "ETC_Command.Enable": "the Enable of the ECU's last valid command in the period",
    "ETC_Command.VoltageRequest": "the VoltageRequest of the ECU's last valid command in the period [V]",
    "ETC_Status.ThrottleAngle": "the plate angle the ETB reported [rad]",
    "ETC_Status.AngularRate": "the plate rate the ETB reported [rad/s]",
    "ETC_Status.AppliedVoltage": "the armature voltage the ETB applied [V]",
    "ETC_Status.CommandTimeout": "1 while the ETB applies its command timeout",
    "ETC_Status.EndStopContact": "1 while the plate touches an end stop",
    "ETC_Status.CommandRejected": "1 in a period where the ETB rejected a command",
    "ETC_ControllerDiag.FailSafe": "the ECU's reported fail-safe code (ECUs that send ETC_ControllerDiag)",
    "ETC_FaultStatus.ActiveFaults": "the rig's active-fault mask",
    "angle_rad": "the plate angle [rad]",
    "target_rad": "the target angle [rad]",
    "error_rad": "the tracking error, angle - target [rad]",
    "abs_error_rad": "|angle - target| [rad]",
    "margin_rad": "the distance to the nearer angle bound [rad] (negative outside)",
    "answers": "the ECU's commands that answered the period's status",
    "latency_s": "from the status to the ECU's first answer [s]",
}
#: The figures of a window an expectation can bound.
MEASURES: dict[str, str] = {
    "settling_time_s": "from the window's start until |error| stays within the band (band_rad, or the scenario's "
    "settling band of the target there) to the window's end",
    "max_latency_s": "the longest time from a status to its answer",
    "max_abs_error_rad": "the largest |angle - target|",
    "final_abs_error_rad": "|angle - target| at the window's end",
    "min_margin_rad": "the smallest distance to the nearer angle bound",
}


@dataclass(frozen=True)
class Anchor:
    """Where a window starts or ends: one event (none: the run's start), plus ``plus_s``."""

    fault_start: str | None = param(None, doc="a fault kind: the first period the rig reports it active")
    fault_end: str | None = param(None, doc="a fault kind: the first period after it, the fault no longer active")
    step: int | None = param(None, ge=1, le=10000, doc="the start of the scenario's N-th phase after the first")
    t_s: float | None = param(None, ge=0, le=1e6, unit="s", doc="plant time")
    plus_s: float = param(0.0, ge=-1e6, le=1e6, unit="s", doc="added to the event's time")

    def validate(self, problems: list[str], source: str, key: str) -> None:
        given = [name for name in ("fault_start", "fault_end", "step", "t_s") if getattr(self, name) is not None]
        check(problems, len(given) <= 1, source, key, "expected one event of fault_start, fault_end, step, t_s, "
              f"but got {len(given)} ({', '.join(given)})")  # fmt: skip
        for name in ("fault_start", "fault_end"):
            kind = getattr(self, name)
            if kind is not None and kind not in KINDS:
                problems.append(f"{source}: key '{key}.{name}': unknown fault kind ({suggest(kind, KINDS)})")

    def describe(self) -> str:
        if self.fault_start is not None:
            event = f"{self.fault_start} starts"
        elif self.fault_end is not None:
            event = f"{self.fault_end} ends"
        elif self.step is not None:
            event = f"step {self.step}"
        elif self.t_s is not None:
            event = f"t = {self.t_s:g} s"
        else:
            event = "the start"
        return event + (f" {self.plus_s:+g} s" if self.plus_s else "")


@dataclass(frozen=True)
class Expectation:
    """One named check on a window of the run (see the module's docstring)."""

    name: str = param(pattern=r"[a-z][a-z0-9_]{0,62}", pattern_doc="lower-case letters, digits and _")
    description: str = param("")
    after: Anchor = param(Anchor(), doc="the window's start (default: the run's start)")
    until: Anchor | None = param(None, doc="the window's end (default: the run's end)")
    signal: str | None = param(None, doc="a per-period signal (SIGNALS)")
    measure: str | None = param(None, doc="a figure of the window (MEASURES)")
    equals: float | None = param(None, ge=-1e9, le=1e9)
    at_most: float | None = param(None, ge=-1e9, le=1e9)
    at_least: float | None = param(None, ge=-1e9, le=1e9)
    within_s: float | None = param(None, ge=0, le=1e6, unit="s", doc="allowed reaction time (signals only)")
    band_rad: float | None = param(None, gt=0, le=10, unit="rad", doc="settling_time_s's band")

    def validate(self, problems: list[str], source: str, key: str) -> None:
        def say(sub: str, message: str) -> None:
            problems.append(f"{source}: key '{key}.{sub}': {message}" if sub else f"{source}: key '{key}': {message}")

        if (self.signal is None) == (self.measure is None):
            say("", "expected one of signal (a per-period value) or measure (a figure of the window)")
            return
        if self.signal is not None and self.signal not in SIGNALS:
            say("signal", f"unknown signal ({suggest(self.signal, SIGNALS)})")
        if self.measure is not None and self.measure not in MEASURES:
            say("measure", f"unknown measure ({suggest(self.measure, MEASURES)})")
        rules = [r for r in ("equals", "at_most", "at_least") if getattr(self, r) is not None]
        if not rules:
            say("", "expected a rule: equals, at_most or at_least")
        if self.measure is not None and self.equals is not None:
            say("equals", "a measure takes at_most or at_least")
        if self.measure is not None and self.within_s is not None:
            say("within_s", "a reaction time applies to a signal, not to a measure")
        if self.band_rad is not None and self.measure != "settling_time_s":
            say("band_rad", "only settling_time_s takes a band")
        if self.at_most is not None and self.at_least is not None and self.at_least > self.at_most:
            say("at_least", f"expected at most at_most ({self.at_most:g}), but got {self.at_least:g}")

    def rule_text(self) -> str:
        parts = []
        if self.equals is not None:
            parts.append(f"= {self.equals:g}")
        if self.at_least is not None:
            parts.append(f">= {self.at_least:g}")
        if self.at_most is not None:
            parts.append(f"<= {self.at_most:g}")
        return " and ".join(parts)

    def window_text(self) -> str:
        end = self.until.describe() if self.until is not None else "the end"
        return f"from {self.after.describe()} to {end}"


def check_expectations(expect: tuple[Expectation, ...], fault_kinds: set[str], commanded: bool,
                       phases: int, problems: list[str], source: str) -> None:  # fmt: skip
    """Cross-field rules of a scenario's expect list: unique names, anchors on faults and steps the scenario has."""
    seen: set[str] = set()
    for i, item in enumerate(expect):
        key = f"expect[{i}]"
        check(problems, item.name not in seen, source, f"{key}.name", f"expected a unique name, but '{item.name}' "
              "is used before")  # fmt: skip
        seen.add(item.name)
        for side, anchor in (("after", item.after), ("until", item.until)):
            if anchor is None:
                continue
            for name in ("fault_start", "fault_end"):
                kind = getattr(anchor, name)
                check(problems, kind is None or kind in fault_kinds or commanded, source, f"{key}.{side}.{name}",
                      f"expected a fault kind of this scenario's faults ({', '.join(sorted(fault_kinds)) or 'none'}), "
                      f"but got '{kind}'")  # fmt: skip
            check(problems, anchor.step is None or anchor.step < phases, source, f"{key}.{side}.step",
                  f"expected a step of this scenario (it has {phases - 1}), but got {anchor.step}")  # fmt: skip
