"""Pass or fail: the checks a run or a recorded log is judged by, and their episodes.

One verdict for every way a trace comes about (``simulate``, ``run``, ``etcs-emulator``,
``etcs-hil report`` over a log), so CI gates on the same rule whatever produced the data.

* ``angle_bound``: the angle stayed strictly inside [k_c low, k_c high] (the paper's
  constraint); ``error_bound``: z1 stayed strictly inside (-k_a1, k_b1) (eq. 7). A sample
  *on* a bound counts as outside, as in :mod:`hil.results.metrics`. These two always gate. A row
  where the angle, the bound, the target or the envelope is unknown (NaN: a log without
  ETC_Limits or ETC_Target before it) is *not judged*, and a check with a row not judged,
  or with no row at all, fails: a bound nobody knew cannot have held.
* ``command_timeouts``: the emulator never had to apply its command timeout;
  ``rejected_frames``: no frame of the contract was rejected; ``cycle_times``: every
  message kept its DBC cycle time; ``clock``: a real-time run kept its period (overruns
  at most a stated share). These gate only when asked for (``--fail-on``): a fault
  scenario causes timeouts and rejections on purpose, and a shared machine may not hold
  a real-time period; their failures are listed in ``reasons`` either way.

An *episode* is a maximal run of consecutive trace rows outside a bound: it starts at the
first such row's time, lasts rows x control period (the metrics' ``time_s``), and its
depth is the largest distance past the bound in it (0 for a row exactly on the bound).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from emulator.trace import Trace
from etcs_common.files import open_replacing
from hil.results import OPTIONAL_CHECKS
from hil.results.metrics import bound_depths

#: Episodes listed per kind in report.json (all are counted): a chattering loop can make
#: tens of thousands, and a report must stay readable.
MAX_EPISODES_LISTED = 100


@dataclass(frozen=True)
class Episode:
    kind: str  # "angle_bound" | "error_bound" | "command_timeout"
    start_s: float
    duration_s: float
    depth_rad: float | None = None  # None for command timeouts

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "start_s": self.start_s, "duration_s": self.duration_s}
        if self.depth_rad is not None:
            out["depth_rad"] = self.depth_rad
        return out


@dataclass(frozen=True)
class Check:
    """One check: its name, whether it held, a one-line message, and whether it decides the verdict."""

    name: str
    passed: bool
    message: str
    gating: bool = False
    time_s: float | None = None  # where it failed, when one time says it (an expectation's window)


@dataclass(frozen=True)
class Verdict:
    checks: tuple[Check, ...]
    violations: tuple[Episode, ...]
    timeouts: tuple[Episode, ...]
    episode_counts: dict[str, int] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks if c.gating)

    @property
    def reasons(self) -> list[str]:
        """One line per failed check, the gating ones first."""
        failed = [c for c in self.checks if not c.passed]
        return [c.message for c in sorted(failed, key=lambda c: not c.gating)]

    def as_dict(self) -> dict[str, Any]:
        """report.json's keys: verdict, reasons, violations, timeouts, checks."""
        by_kind: dict[str, list[Episode]] = {}
        for episode in self.violations:
            by_kind.setdefault(episode.kind, []).append(episode)
        listed = [e for kind in sorted(by_kind) for e in by_kind[kind][:MAX_EPISODES_LISTED]]
        return {
            "verdict": "pass" if self.passed else "fail",
            "reasons": self.reasons,
            "violations": [e.as_dict() for e in sorted(listed, key=lambda e: (e.start_s, e.kind))],
            "timeouts": [e.as_dict() for e in self.timeouts[:MAX_EPISODES_LISTED]],
            "episode_counts": dict(self.episode_counts),
            "checks": {c.name: {"passed": c.passed, "gating": c.gating, "message": c.message,
                                **({"time_s": c.time_s} if c.time_s is not None else {})} for c in self.checks},
        }


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last+1) of each maximal run of True in ``mask``."""
    if not len(mask):
        return []
    padded = np.concatenate(([False], mask.astype(bool), [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _episodes(kind: str, t: np.ndarray, depth: np.ndarray, period_s: float) -> list[Episode]:
    """Episodes where ``depth`` >= 0 (rows past or on the bound); NaN rows are never outside."""
    with np.errstate(invalid="ignore"):
        outside = depth >= 0
    return [
        Episode(kind, round(float(t[a]), 9), round((b - a) * period_s, 9), float(np.max(depth[a:b])))
        for a, b in true_runs(outside)
    ]


def judged_depths(trace: Trace, undriven: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hil.results.metrics.bound_depths`, with the rows of ``undriven`` never outside (-inf).

    Those rows are not the firmware's doing."""
    angle_depth, error_depth = bound_depths(trace)
    if undriven is not None and undriven.any():
        angle_depth, error_depth = angle_depth.copy(), error_depth.copy()
        angle_depth[undriven] = error_depth[undriven] = -np.inf
    return angle_depth, error_depth


def bound_episodes(
    trace: Trace, period_s: float, undriven: np.ndarray | None = None
) -> tuple[list[Episode], list[Episode]]:
    """(violations of both bounds in time order, command-timeout episodes); ``undriven`` rows are not judged."""
    t = trace["t"]
    angle_depth, error_depth = judged_depths(trace, undriven)
    violations = _episodes("angle_bound", t, angle_depth, period_s) + _episodes("error_bound", t, error_depth, period_s)
    violations.sort(key=lambda e: (e.start_s, e.kind))
    timeouts = [
        Episode("command_timeout", round(float(t[a]), 9), round((b - a) * period_s, 9))
        for a, b in true_runs(np.nan_to_num(trace["command_timeout"]) > 0)
    ]
    return violations, timeouts


def _times(n: int) -> str:
    return "once" if n == 1 else f"{n} times"


def _bound_check(name: str, what: str, episodes: Sequence[Episode], t: np.ndarray, depth: np.ndarray,
                 undriven: int = 0) -> Check:  # fmt: skip
    """Held when no episode and every row judged; a row not judged (NaN depth), or no row, fails it."""
    unjudged = np.flatnonzero(np.isnan(depth))
    if not len(depth):
        return Check(name, False, f"{what} not judged: the trace has no rows", gating=True)
    left_out = (f"; {undriven} periods with the H-bridge off by the firmware's safe state or the ETB's command "
                "timeout not judged (the spring has the plate)") if undriven else ""  # fmt: skip
    not_judged = ""
    if len(unjudged):
        not_judged = (
            f"{what} not judged on {len(unjudged)} of {len(depth)} rows from t = {float(t[unjudged[0]]):.4f} s: "
            "no bound or target known there (no ETC_Limits or ETC_Target before them, and no scenario)"
        )
    if not episodes:
        return Check(name, not not_judged, (not_judged or f"the {what} held") + left_out, gating=True)
    worst = max(episodes, key=lambda e: e.depth_rad or 0.0)
    total = sum(e.duration_s for e in episodes)
    first = episodes[0]
    violated = (
        f"{what} violated {_times(len(episodes))} for {total:.4g} s in all: first at t = {first.start_s:.4f} s "
        f"for {first.duration_s:.4g} s, deepest {worst.depth_rad:.4g} rad past it at t = {worst.start_s:.4f} s"
    )
    return Check(name, False, (f"{violated}; {not_judged}" if not_judged else violated) + left_out, gating=True)


def judge(
    trace: Trace,
    period_s: float,
    *,
    extra: Iterable[Check] = (),
    fail_on: Iterable[str] = (),
    undriven: np.ndarray | None = None,
) -> Verdict:
    """The verdict on a trace: the bound checks, the timeout check, and ``extra`` checks of the caller.

    ``fail_on`` names optional checks that gate too (``OPTIONAL_CHECKS``, or an ``extra``
    check's name); an unknown name raises ValueError (the CLI refuses it first).
    ``undriven``: rows where the plate was not the firmware's to drive (its safe state, the
    ETB's command timeout: the spring has it), which the bound checks do not judge
    (:func:`hil.results.conformance.undriven_rows`).
    """
    fail_on, extra = set(fail_on), list(extra)
    known = [*OPTIONAL_CHECKS, *(c.name for c in extra if c.name not in OPTIONAL_CHECKS)]
    unknown = fail_on - set(known)
    if unknown:
        raise ValueError(f"unknown checks {sorted(unknown)}: expected some of {', '.join(known)}")
    violations, timeouts = bound_episodes(trace, period_s, undriven)
    angle = [e for e in violations if e.kind == "angle_bound"]
    error = [e for e in violations if e.kind == "error_bound"]
    angle_depth, error_depth = judged_depths(trace, undriven)
    left_out = int(np.count_nonzero(undriven)) if undriven is not None else 0
    checks = [
        _bound_check("angle_bound", "angle bound (k_c low < theta < k_c high)", angle, trace["t"], angle_depth,
                     left_out),
        _bound_check("error_bound", "error bound (-k_a1 < z1 < k_b1)", error, trace["t"], error_depth, left_out),
    ]  # fmt: skip
    if timeouts:
        total = sum(e.duration_s for e in timeouts)
        checks.append(Check(
            "command_timeouts", False,
            f"command timeout {_times(len(timeouts))} for {total:.4g} s in all (first at "
            f"t = {timeouts[0].start_s:.4f} s): the ECU's commands stopped coming",
        ))  # fmt: skip
    else:
        checks.append(Check("command_timeouts", True, "every period had a command in force"))
    checks += extra
    checks = [Check(c.name, c.passed, c.message, c.gating or c.name in fail_on, c.time_s) for c in checks]
    counts = {"angle_bound": len(angle), "error_bound": len(error), "command_timeout": len(timeouts)}
    return Verdict(tuple(checks), tuple(violations), tuple(timeouts), counts)


def clock_check(clock: dict[str, Any], max_overrun_share: float) -> Check:
    """Whether a real-time run kept its period: overruns at most ``max_overrun_share`` of its periods."""
    periods = int(clock.get("periods", 0))
    overruns = int(clock.get("overruns", 0))
    share = overruns / periods if periods else 0.0
    if share <= max_overrun_share:
        return Check("clock", True, f"the real-time clock kept its period ({overruns} overruns in {periods} periods)")
    return Check(
        "clock", False,
        f"the real-time clock fell behind: {overruns} of {periods} periods overran ({share:.1%}, more than "
        f"{max_overrun_share:.1%}); the firmware was not tested at its period",
    )  # fmt: skip


def rejected_check(rejected: dict[str, int]) -> Check:
    total = sum(rejected.values())
    if not total:
        return Check("rejected_frames", True, "no frame of the contract was rejected")
    detail = ", ".join(f"{n} {key}" for key, n in sorted(rejected.items(), key=lambda kv: -kv[1])[:5])
    return Check("rejected_frames", False, f"{total} frames of the contract were rejected ({detail})")


def write_junit(path: str, verdict: Verdict, *, suite: str, time_s: float = 0.0) -> None:
    """The verdict as JUnit XML: one testcase per check; a failed gating check is a failure.

    A failed check that does not gate passes, with its message in ``system-out``: the XML
    says the same as the exit code.
    """
    failures = sum(1 for c in verdict.checks if c.gating and not c.passed)
    root = ElementTree.Element(
        "testsuites", name="etcs-hil", tests=str(len(verdict.checks)), failures=str(failures), errors="0"
    )
    ts = ElementTree.SubElement(
        root, "testsuite", name=suite, tests=str(len(verdict.checks)), failures=str(failures), errors="0",
        skipped="0", time=f"{time_s:.3f}",
    )  # fmt: skip
    for check in verdict.checks:
        case = ElementTree.SubElement(ts, "testcase", classname=f"etcs-hil.{suite}", name=check.name, time="0")
        if check.gating and not check.passed:
            failure = ElementTree.SubElement(case, "failure", message=check.message, type=check.name)
            failure.text = check.message
        else:
            ElementTree.SubElement(case, "system-out").text = check.message
    ElementTree.indent(root)
    with open_replacing(Path(path), "wb") as file:
        ElementTree.ElementTree(root).write(file, encoding="utf-8", xml_declaration=True)
