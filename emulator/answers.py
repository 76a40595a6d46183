"""What the ECU answered, period by period: the rig's side of the contract's answer rules.

The plant trace says what the throttle did; this record says what the firmware did on the
bus, so that a firmware that answers late, twice, not at all, or with Enable = 0 and a
non-zero request is seen, whatever the plate did. One row per control period the rig
advanced (the trace's rows but the last):

* ``status_fresh``: a status the ECU can accept (right CRC, a counter it has not seen) went
  out in the period; an ECU must answer it, and must send nothing in a period without one;
* ``answers``: the commands of the contract's ETC_Command that arrived after that status and
  before the period ended, valid or rejected (each answers the status);
* ``rejected``: of those, the ones the ETB rejected (CRC, counter, length, range);
* ``early``: lock-step only, commands sent before the period's status went out (a late
  answer to an earlier status, or one sent with no status): dropped, never applied;
* ``latency_s``: from the status to the first answer (real time: its offset in the period;
  lock-step: the wall time the ECU took); NaN without an answer;
* ``enable`` / ``request_v``: the last valid command's Enable and VoltageRequest (NaN: none);
* ``enable_off_request``: valid commands with Enable = 0 and a VoltageRequest other than 0;
* ``rig_fault``: the rig's own doing spoiled the period's answer window: in real time it
  published the status more than a quarter period after its deadline (a loaded machine), or,
  in a recorded log, the next status is missing (a gap in its counter: the answers of two
  statuses fall in one period); such a period, and the next, are not held against the ECU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: The record's columns, in order.
ANSWER_COLUMNS = (
    "t", "status_fresh", "answers", "rejected", "early", "latency_s", "enable", "request_v", "enable_off_request",
    "rig_fault",
)  # fmt: skip


@dataclass(frozen=True)
class EcuAnswers:
    """The record as arrays, one element per control period (see the module's docstring)."""

    data: np.ndarray  # (periods, len(ANSWER_COLUMNS)) float64

    def __getitem__(self, column: str) -> np.ndarray:
        return self.data[:, ANSWER_COLUMNS.index(column)]

    def __len__(self) -> int:
        return len(self.data)

    @classmethod
    def empty(cls) -> EcuAnswers:
        return cls(np.empty((0, len(ANSWER_COLUMNS))))


@dataclass
class AnswerRecorder:
    """Collects the current period's answers (:meth:`note_answer`) and closes the period (:meth:`close`)."""

    rows: list[tuple[float, ...]] = field(default_factory=list)
    answers: int = 0
    rejected: int = 0
    early: int = 0
    latency_s: float = math.nan
    enable: float = math.nan
    request_v: float = math.nan
    enable_off_request: int = 0

    def note_answer(self, *, rejected: bool, latency_s: float | None,
                    enable: float = math.nan, request_v: float = math.nan) -> None:  # fmt: skip
        """One command that answered this period's status (rejected or valid)."""
        self.answers += 1
        if math.isnan(self.latency_s) and latency_s is not None:
            self.latency_s = latency_s
        if rejected:
            self.rejected += 1
            return
        self.enable, self.request_v = enable, request_v
        if enable < 0.5 and request_v != 0.0:
            self.enable_off_request += 1

    def note_early(self) -> None:
        self.early += 1

    def close(self, t: float, *, status_fresh: bool, rig_fault: bool = False) -> None:
        self.rows.append((t, float(status_fresh), self.answers, self.rejected, self.early, self.latency_s,
                          self.enable, self.request_v, self.enable_off_request, float(rig_fault)))  # fmt: skip
        self.answers = self.rejected = self.early = self.enable_off_request = 0
        self.latency_s = self.enable = self.request_v = math.nan

    def record(self) -> EcuAnswers:
        if not self.rows:
            return EcuAnswers.empty()
        return EcuAnswers(np.asarray(self.rows, dtype=np.float64))
