"""Steering: the run-time steering of one emulator run (the control API's side on the emulator floor).

Two threads meet here. The API thread (``hil/live/server.py``) calls the request methods:
each validates its input at once, with the scenario file's own rules and one-line problems
(:class:`SteeringError`, a :class:`ConfigError`), and queues an :class:`Action`. The loop
thread calls :meth:`Steering.at_period` at the start of every control period it starts:
the actions queued since take effect there, never in the middle of a period, and each is
recorded with its tick and plant time. So in lock-step, where plant time is the tick and
nothing else, a run steered by hand is a function of the actions and their ticks, and
:func:`steering_scenario` writes it back as a scenario file (``steering.yaml``) that replays
it frame for frame:

* a manual stimulus -> a ``stimulus:`` entry (a hold's target, envelope and bounds from the
  tick it was set to the tick it was cleared or replaced);
* an API fault -> a ``faults:`` entry after the scenario's own, in order of injection
  (a fault's noise is seeded from its index in the injector, so the order is kept), from
  its tick, with the ``duration_s`` that ends it at the tick it was cleared (or its own);
* a mark -> an ``events:`` entry at its tick.

What does not replay: faults commanded over the bus (ETC_RigFaultCommand) come from the bus
again, and one that was added before an API fault shifts that fault's index (its random
numbers); captures and pause/resume/step are recorded but change no frame; a real-time
run's ticks depend on the machine, so its replay is the same steering, not the same frames.

The loop side costs nothing when nothing is queued: :meth:`at_period` is an attribute store
and a list's truth test, :meth:`gate` a flag test, :meth:`publish` a reference swap.
"""

from __future__ import annotations

import copy
import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar

from emulator import CLOCKS
from emulator.faults import KINDS, FaultSpec
from emulator.scenario import NAME_PATTERN, Scenario, Stimulus, first_tick_at, label_problems, scenario_from_mapping
from etcs_common.config import ConfigError, build, read_yaml

T = TypeVar("T")
ActionKind = Literal["stimulus", "clear_stimulus", "fault", "clear_fault", "mark", "capture_start", "capture_stop"]
#: How an HTTP layer may answer a refused request: a bad value, no such thing, not now (state), too many.
Refusal = Literal["invalid", "not_found", "conflict", "busy"]

#: Actions waiting for the next period: more is a client flooding the loop, not a tester.
MAX_PENDING = 1000
#: Captures open at once, and started in one run (each is a file of every frame).
MAX_CAPTURES_OPEN = 8
MAX_CAPTURES = 64
#: Periods one step may let through (a step is a tester's, a run is its duration).
MAX_STEP_PERIODS = 1_000_000
#: How often a paused loop looks at its stop event (it cannot wait on it and on the steering at once).
GATE_POLL_S = 0.05
#: A request's keys that only the scenario file has: at run time the time is the next period's.
_NOT_AT_RUN_TIME = {
    "start_s": "the next control period", "end_s": "until cleared", "trigger": "the next control period",
}  # fmt: skip


class SteeringError(ConfigError):
    """A refused request: one-line problems (as a scenario file's), and what kind of refusal it is."""

    def __init__(self, problems: list[str], refusal: Refusal = "invalid") -> None:
        super().__init__(problems)
        self.refusal: Refusal = refusal


@dataclass(frozen=True)
class Action:
    """One request, validated, waiting for (or taken at) the start of a period."""

    id: int
    kind: ActionKind
    stimulus: Stimulus | None = None  # stimulus
    fault: FaultSpec | None = None  # fault (start_s set by the node to its tick's time)
    fault_ids: tuple[int, ...] = ()  # clear_fault: the API faults it ends (by their inject's id)
    label: str = ""  # mark
    name: str = ""  # capture_start / capture_stop

    def payload(self) -> dict[str, Any]:
        """The action's own data, JSON-ready (the record's entry without id, tick and time)."""
        if self.kind == "stimulus" and self.stimulus is not None:
            return {"stimulus": stimulus_dict(self.stimulus)}
        if self.kind == "fault" and self.fault is not None:
            return {"fault_id": self.id, "fault": fault_dict(self.fault)}
        if self.kind == "clear_fault":
            return {"fault_ids": list(self.fault_ids)}
        if self.kind == "mark":
            return {"label": self.label}
        if self.kind in ("capture_start", "capture_stop"):
            return {"name": self.name}
        return {}


def stimulus_dict(stimulus: Stimulus) -> dict[str, Any]:
    """A stimulus's target, envelope and bounds (lists: JSON and YAML alike)."""
    phase = stimulus.as_phase()
    assert phase.envelope_rad is not None and phase.bounds_rad is not None
    return {"target_rad": stimulus.target_rad, "envelope_rad": list(phase.envelope_rad),
            "bounds_rad": list(phase.bounds_rad)}  # fmt: skip


def fault_dict(spec: FaultSpec) -> dict[str, Any]:
    """A fault's kind, target, duration and parameter: the keys a scenario's ``faults:`` entry would give."""
    out: dict[str, Any] = {"kind": spec.kind}
    if spec.target:
        out["target"] = spec.target
    if spec.duration_s is not None:
        out["duration_s"] = spec.duration_s
    out.update(spec.parameters())
    return out


@dataclass
class _ApiFault:
    """An API fault as the steering knows it (the injector knows the rest)."""

    spec: FaultSpec
    tick: int | None = None  # when it took effect (None: queued)
    cleared_tick: int | None = None
    clear_queued: bool = False


class Steering:
    """The run-time steering of one emulator run: thread-safe (see the module's docstring).

    API thread: :meth:`set_stimulus`, :meth:`clear_stimulus`, :meth:`inject_fault`,
    :meth:`clear_fault`, :meth:`mark`, :meth:`start_capture`, :meth:`stop_capture`,
    :meth:`pause`, :meth:`resume`, :meth:`step`, :meth:`state`, :meth:`record`; each request
    returns a JSON-ready dict (``{"queued": True, "id": n}``) or raises :class:`SteeringError`.
    Loop thread: :meth:`at_period`, :meth:`gate` (lock-step only), :meth:`publish`, and
    :meth:`attach` / :meth:`close` (``emulator.runner.run_emulator`` calls them).
    """

    def __init__(self, scenario: Scenario, clock_kind: str) -> None:
        if clock_kind not in CLOCKS:
            raise ValueError(f"clock_kind: expected one of {CLOCKS}, but got {clock_kind!r}")
        self.scenario = scenario
        self.clock_kind = clock_kind
        self.period_s = scenario.control_period_s
        self._cond = threading.Condition()
        self._queue: list[Action] = []
        self._next_id = 1
        self._record: list[dict[str, Any]] = []
        self._snapshot: Mapping[str, Any] = {}
        self._tick = -1  # the period the loop started last (-1: none yet)
        self._paused = False
        self._steps = 0
        self._waiting_at: int | None = None  # the tick the loop is held before, while it is
        self._ended = False
        self._stimulus: dict[str, Any] | None = None  # the manual stimulus in force (None: the scenario's)
        self._faults: dict[int, _ApiFault] = {}
        self._captures_open: set[str] = set()  # started (queued or applied), not stopped
        self._captures_used: set[str] = set()
        self._captures_allowed = True
        self._layout_name: str | None = None
        self._marks: list[dict[str, Any]] = []

    # -- set-up by the runner ------------------------------------------------------------
    def attach(self, *, captures: bool, layout_name: str | None = None) -> None:
        """What the run can do: captures (a captures folder), bus faults (not on a mapped layout)."""
        with self._cond:
            self._captures_allowed = captures
            self._layout_name = layout_name

    def close(self) -> None:
        """The run ended: later requests are refused, a paused loop lets go, queued actions never apply."""
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    # -- requests (any thread) ---------------------------------------------------------------
    def set_stimulus(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """A manual stimulus in place of the scenario's reference: {"target_rad", "bounds_rad", "envelope_rad"?}."""
        _refuse_run_time_keys(data, "stimulus")
        stimulus = _built(Stimulus, data, "stimulus")
        if self._tick < 0:  # it may start the run: the scenario's rules of t = 0 (the plate inside the bounds)
            problems: list[str] = []
            replace(self.scenario, stimulus=(stimulus,)).validate(problems, "stimulus", "")
            if problems:
                raise SteeringError(problems)
        return self._queue_action("stimulus", stimulus=stimulus)

    def clear_stimulus(self) -> dict[str, Any]:
        """Back to the scenario's reference (its phases, and its own stimuli)."""
        return self._queue_action("clear_stimulus")

    def inject_fault(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """A fault from the next period, checked as a scenario's (kind, target, duration_s, the kind's parameter)."""
        _refuse_run_time_keys(data, "fault")
        kind = data.get("kind")
        if isinstance(kind, str) and kind not in KINDS:
            # The kinds are too many to list in one line (GET /api/info lists them): say what came.
            short = len(kind) <= 40 and kind.isprintable()
            shown = kind if short else kind[:40].encode("unicode_escape").decode() + "…"
            raise SteeringError([f"fault: key 'kind': no fault kind {shown!r} (GET /api/info lists them: fault_kinds)"])
        spec = _built(FaultSpec, data, "fault")
        problems: list[str] = []
        self.scenario.check_fault_fits(spec, problems, "fault", "")
        if self._layout_name is not None and spec.info.group == "bus":
            problems.append(f"fault: key 'kind': {spec.kind} acts on {spec.target}'s frames, a message of the "
                            f"built-in layout; with the layout of {self._layout_name}, only sensor, actuator and "
                            "plant faults apply")  # fmt: skip
        if problems:
            raise SteeringError(problems)
        with self._cond:
            answer = self._queue_locked("fault", fault=spec)
            self._faults[answer["id"]] = _ApiFault(spec)
        return answer

    def clear_fault(self, fault_id: int | None) -> dict[str, Any]:
        """End an API fault from the next period (``None``: every API fault still in force or queued)."""
        if fault_id is not None and (isinstance(fault_id, bool) or not isinstance(fault_id, int)):
            raise SteeringError([f"fault: key 'id': expected an integer, but got {type(fault_id).__name__}"])
        with self._cond:
            if fault_id is not None:
                fault = self._faults.get(fault_id)
                if fault is None:
                    raise SteeringError([f"fault: key 'id': no fault {fault_id} was injected through the API"],
                                        "not_found")  # fmt: skip
                if fault.cleared_tick is not None or fault.clear_queued:
                    raise SteeringError([f"fault: key 'id': fault {fault_id} is cleared already"], "conflict")
                ids = [fault_id]
            else:
                ids = [i for i, f in self._faults.items() if f.cleared_tick is None and not f.clear_queued]
            # A fault still queued goes with its inject: it never took effect (nor takes an index).
            unqueued = [i for i in ids if self._faults[i].tick is None]
            for i in unqueued:
                self._queue = [a for a in self._queue if a.id != i]
                del self._faults[i]
            ids = [i for i in ids if i not in unqueued]
            if not ids:
                return {"queued": False, "fault_ids": [], "withdrawn": unqueued}
            for i in ids:
                self._faults[i].clear_queued = True
            answer = self._queue_locked("clear_fault", fault_ids=tuple(ids))
        return {**answer, "fault_ids": ids, "withdrawn": unqueued}

    def mark(self, label: str) -> dict[str, Any]:
        """An event mark at the next period: the trace's ``event`` column, report.json, an ASC/BLF log comment."""
        if not isinstance(label, str):
            raise SteeringError([f"mark: key 'label': expected a string, but got {type(label).__name__}"])
        problems = [f"mark: key 'label': {p}" for p in label_problems(label)]
        if problems:
            raise SteeringError(problems)
        return self._queue_action("mark", label=label)

    def start_capture(self, name: str) -> dict[str, Any]:
        """An extra log of every frame from the next period on: <captures folder>/<name>.log (candump)."""
        _check_capture_name(name)
        with self._cond:
            if not self._captures_allowed:
                raise SteeringError(["capture: this run has no captures folder (give the run an output folder)"],
                                    "conflict")  # fmt: skip
            if name in self._captures_used:
                raise SteeringError([f"capture: key 'name': a capture named '{name}' was started already in this "
                                     "run (its file is kept: pick another name)"], "conflict")  # fmt: skip
            if len(self._captures_open) >= MAX_CAPTURES_OPEN or len(self._captures_used) >= MAX_CAPTURES:
                raise SteeringError([f"capture: expected at most {MAX_CAPTURES_OPEN} captures open and "
                                     f"{MAX_CAPTURES} in a run, but got more"], "busy")  # fmt: skip
            answer = self._queue_locked("capture_start", name=name)
            self._captures_open.add(name)
            self._captures_used.add(name)
        return answer

    def stop_capture(self, name: str) -> dict[str, Any]:
        """Close a capture at the next period's start."""
        _check_capture_name(name)
        with self._cond:
            if name not in self._captures_open:
                raise SteeringError([f"capture: key 'name': no capture '{name}' is open"], "not_found")
            answer = self._queue_locked("capture_stop", name=name)
            self._captures_open.discard(name)
        return answer

    def pause(self) -> dict[str, Any]:
        """Hold a lock-step run before its next period (a real-time run never waits)."""
        self._lockstep_only("pause")
        with self._cond:
            self._check_running()
            self._paused, self._steps = True, 0
            return self._control_locked("pause")

    def resume(self) -> dict[str, Any]:
        self._lockstep_only("resume")
        with self._cond:
            self._check_running()
            self._paused, self._steps = False, 0
            self._cond.notify_all()
            return self._control_locked("resume")

    def step(self, periods: int = 1) -> dict[str, Any]:
        """Let ``periods`` periods through, then hold (paused or not before)."""
        self._lockstep_only("step")
        if isinstance(periods, bool) or not isinstance(periods, int) or not 1 <= periods <= MAX_STEP_PERIODS:
            shown = repr(periods) if isinstance(periods, int) else type(periods).__name__
            raise SteeringError([f"step: key 'periods': expected an integer in [1, {MAX_STEP_PERIODS}], "
                                 f"but got {shown}"])  # fmt: skip
        with self._cond:
            self._check_running()
            self._paused, self._steps = True, periods
            self._cond.notify_all()
            return {**self._control_locked("step", periods=periods), "periods": periods}

    def state(self) -> dict[str, Any]:
        """The latest snapshot the loop published, and the steering's own state (JSON-ready)."""
        with self._cond:
            snapshot = dict(self._snapshot)
            faults = [
                {"id": i, **fault_dict(f.spec), "tick": f.tick, "cleared_tick": f.cleared_tick,
                 "state": _fault_state(f, self._tick, self.period_s)}
                for i, f in self._faults.items()
            ]  # fmt: skip
            # Held: waiting in the gate with nothing let through. Between a step (or a resume) and the loop's
            # waking it still waits, but is no longer held: a client polling for "held" after a step must not
            # read the hold the step ended (a loaded machine's loop wakes late).
            held_at = self._waiting_at if self._paused and self._steps == 0 else None
            return {
                "tick": None, "t_s": None, **snapshot, "clock": self.clock_kind, "paused": self._paused,
                "held": held_at is not None, "held_at": held_at, "steps_left": self._steps,
                "ended": self._ended,
                "pending": len(self._queue), "stimulus": copy.deepcopy(self._stimulus), "api_faults": faults,
                "events": [dict(m) for m in self._marks], "captures": sorted(self._captures_open),
            }  # fmt: skip

    def record(self) -> list[dict[str, Any]]:
        """Every action applied (and every pause, resume, step), in order, with its tick and plant time."""
        with self._cond:
            return copy.deepcopy(self._record)

    # -- the loop's side ----------------------------------------------------------------
    def at_period(self, tick: int) -> Sequence[Action]:
        """The actions that take effect at the start of period ``tick`` (recorded as applied there)."""
        self._tick = tick
        if not self._queue:
            return ()
        with self._cond:
            actions, self._queue = self._queue, []
            t_s = tick * self.period_s
            for action in actions:
                self._took_effect(action, tick)
                self._record.append({"id": action.id, "action": action.kind, "tick": tick, "t_s": round(t_s, 9),
                                     **action.payload()})  # fmt: skip
        return actions

    def refused(self, action: Action, reason: str) -> None:
        """The node could not apply ``action`` (a capture's file): said in its record entry."""
        with self._cond:
            for entry in reversed(self._record):
                if entry["id"] == action.id:
                    entry["applied"] = False
                    entry["reason"] = reason
                    break
            if action.kind == "capture_start":
                self._captures_open.discard(action.name)

    def gate(self, tick: int, stop: threading.Event | None) -> None:
        """Lock-step: called before period ``tick`` starts; holds while paused (a step lets periods through)."""
        if not self._paused:
            return
        with self._cond:
            try:
                while self._paused and not self._ended:
                    if self._steps > 0:
                        self._steps -= 1
                        return
                    if stop is not None and stop.is_set():
                        return
                    self._waiting_at = tick
                    self._cond.wait(GATE_POLL_S)
            finally:
                self._waiting_at = None

    def publish(self, snapshot: Mapping[str, Any]) -> None:
        """The node's state after a period (the API's state reads the latest)."""
        self._snapshot = snapshot

    # -- inside --------------------------------------------------------------------------
    def _lockstep_only(self, what: str) -> None:
        if self.clock_kind != "lockstep":
            raise SteeringError([f"{what}: only a lock-step run can pause and step; this one runs in real time"],
                                "conflict")  # fmt: skip

    def _check_running(self) -> None:
        if self._ended:
            raise SteeringError(["the run has ended: nothing more can be steered"], "conflict")

    def _queue_action(self, kind: ActionKind, **fields_: Any) -> dict[str, Any]:
        with self._cond:
            return self._queue_locked(kind, **fields_)

    def _queue_locked(self, kind: ActionKind, **fields_: Any) -> dict[str, Any]:
        self._check_running()
        if len(self._queue) >= MAX_PENDING:
            raise SteeringError([f"expected at most {MAX_PENDING} actions waiting for the next period, "
                                 "but got more (is the loop held?)"], "busy")  # fmt: skip
        action = Action(self._next_id, kind, **fields_)
        self._next_id += 1
        self._queue.append(action)
        return {"queued": True, "id": action.id, "action": kind, "tick": self._tick + 1}

    def _control_locked(self, kind: str, **payload: Any) -> dict[str, Any]:
        """pause/resume/step: in force at once (the loop is between periods or will be), recorded before the next."""
        ident, self._next_id = self._next_id, self._next_id + 1
        tick = self._tick + 1
        self._record.append({"id": ident, "action": kind, "tick": tick, "t_s": round(tick * self.period_s, 9),
                             **payload})  # fmt: skip
        return {"queued": False, "id": ident, "action": kind, "paused": self._paused, "tick": tick}

    def _took_effect(self, action: Action, tick: int) -> None:
        if action.kind == "stimulus" and action.stimulus is not None:
            self._stimulus = stimulus_dict(action.stimulus)
        elif action.kind == "clear_stimulus":
            self._stimulus = None
        elif action.kind == "fault":
            self._faults[action.id].tick = tick
        elif action.kind == "clear_fault":
            for i in action.fault_ids:
                self._faults[i].cleared_tick = tick
        elif action.kind == "mark":
            self._marks.append({"label": action.label, "tick": tick, "t_s": round(tick * self.period_s, 9)})


def _built(cls: type[T], data: Any, source: str) -> T:
    """``build``, its problems a SteeringError (the file-less source names the request)."""
    try:
        return build(cls, data, source=source)
    except ConfigError as exc:
        # A dataclass's own rules name their keys below the one it was given ("faults[2].offset_v"): here none.
        raise SteeringError([p.replace(": key '.", ": key '", 1) for p in exc.problems]) from None


def _refuse_run_time_keys(data: Any, what: str) -> None:
    if not isinstance(data, Mapping):
        return  # build() says what it expected
    problems = [f"{what}: key '{key}': not given at run time (it is in force from {when})"
                for key, when in _NOT_AT_RUN_TIME.items() if key in data]  # fmt: skip
    if problems:
        raise SteeringError(problems)


def _check_capture_name(name: Any) -> None:
    import re

    if not isinstance(name, str) or not re.fullmatch(NAME_PATTERN, name):
        shown = f"'{name[:40]}'" if isinstance(name, str) and name.isprintable() else type(name).__name__
        raise SteeringError([f"capture: key 'name': expected a file name matching {NAME_PATTERN}, but got {shown}"])


def _fault_state(fault: _ApiFault, tick: int, period_s: float) -> str:
    if fault.tick is None:
        return "queued"
    if fault.cleared_tick is not None:
        return "cleared"
    end = _natural_end(fault.tick, fault.spec.duration_s, period_s)
    return "ended" if end is not None and tick >= end else "active"


def _natural_end(tick: int, duration_s: float | None, period_s: float) -> int | None:
    """The first tick a fault started at ``tick`` (start_s = tick x period) is no longer in force by its duration."""
    if duration_s is None:
        return None
    return max(first_tick_at(tick * period_s + duration_s, period_s), tick)


# -- report.json and the replay -----------------------------------------------------------------
def steering_report(steering: Steering) -> dict[str, Any]:
    """report.json's ``steering`` key (the record). The events go in by the trace (``Trace.marks``, build_report)."""
    return {"steering": steering.record()}


def time_for_tick(tick: int, period_s: float, *, at_least: float = 0.0) -> float:
    """The shortest decimal time (>= ``at_least``) that a scenario key's start maps back to exactly ``tick``."""
    exact = tick * period_s
    for candidate in (*(round(exact, d) for d in range(1, 18)), exact):
        if candidate >= at_least and first_tick_at(candidate, period_s) == tick:
            return candidate
    if first_tick_at(at_least, period_s) == tick:
        return at_least
    raise ValueError(f"no time maps to tick {tick} at a period of {period_s!r} s")  # a period below TIME_EPS_S


def duration_for_ticks(start_s: float, end_tick: int, period_s: float, *, prefer: float | None = None) -> float:
    """A fault's ``duration_s`` ending its window (from ``start_s``) at ``end_tick``, as the injector computes."""
    span = end_tick * period_s - start_s
    for candidate in (*((prefer,) if prefer is not None else ()), *(round(span, d) for d in range(1, 18)), span):
        if 0 < candidate <= 1e6 and first_tick_at(start_s + candidate, period_s) == end_tick:
            return candidate
    raise ValueError(f"no duration ends at tick {end_tick} at a period of {period_s!r} s")


def steering_scenario(
    scenario_data: Mapping[str, Any],
    record: Sequence[Mapping[str, Any]],
    *,
    scenario: Scenario | None = None,
    check: bool = True,
) -> dict[str, Any]:
    """The scenario file that replays a steered run: ``scenario_data`` + the record's stimuli, faults and events.

    ``scenario_data``: the run's scenario file as read (``read_yaml``, its ``base:`` merged in);
    ``scenario``: the scenario the run used (its ``--duration``); default: built from the data.
    Every time written maps back to the tick the action took effect at (:func:`time_for_tick`).
    ``check``: load the result as a scenario (ConfigError if it does not: a bug of this function).
    """
    if scenario is None:
        scenario = scenario_from_mapping(dict(scenario_data), source="steering")
    period, ticks = scenario.control_period_s, scenario.ticks
    out: dict[str, Any] = copy.deepcopy(dict(scenario_data))
    if out.get("duration_s") != scenario.duration_s:
        out["duration_s"] = scenario.duration_s
    actions = [entry for entry in record if entry.get("applied", True)]
    stimuli = _replayed_stimuli(scenario, actions, period)
    if stimuli or "stimulus" in out:
        out["stimulus"] = stimuli
    faults = _replayed_faults(actions, period, ticks)
    if faults:
        out["faults"] = [*out.get("faults", []), *faults]
    events = _replayed_events(scenario, actions, period)
    if events or "events" in out:
        out["events"] = events
    if check:
        scenario_from_mapping(copy.deepcopy(out), source="steering.yaml")  # it loads, or this is a bug
    return out


def _replayed_stimuli(scenario: Scenario, actions: Sequence[Mapping[str, Any]], period: float) -> list[dict[str, Any]]:
    """The scenario's stimuli where no API stimulus was in force, and the API's, by ticks [start, end)."""
    api: list[tuple[int, int | None, dict[str, Any]]] = []
    for action in actions:
        if action["action"] not in ("stimulus", "clear_stimulus"):
            continue
        tick = int(action["tick"])
        if api and api[-1][1] is None:
            api[-1] = (api[-1][0], tick, api[-1][2])
        if action["action"] == "stimulus":
            api.append((tick, None, dict(action["stimulus"])))
    api = [(a, b, d) for a, b, d in api if b is None or b > a]  # replaced in its own period: never in force
    # (start tick, end tick, data, the scenario's own start and end times where a piece keeps them)
    pieces: list[tuple[int, int | None, dict[str, Any], float | None, float | None]] = [
        (a, b, d, None, None) for a, b, d in api
    ]
    for own in scenario.stimulus:
        start = first_tick_at(own.start_s, period)
        end = first_tick_at(own.end_s, period) if own.end_s is not None else None
        for a, b in _minus(start, end, [(a, b) for a, b, _ in api]):
            pieces.append((a, b, stimulus_dict(own), own.start_s if a == start else None,
                           own.end_s if b == end else None))  # fmt: skip
    pieces.sort(key=lambda p: p[0])
    written = []
    previous_end = 0.0
    for start, end, data, own_start, own_end in pieces:
        # Both map to the tick; the later keeps the list in order where two pieces meet in one tick.
        at = max(own_start if own_start is not None else time_for_tick(start, period), previous_end)
        entry: dict[str, Any] = {"start_s": at}
        if end is not None:
            entry["end_s"] = own_end if own_end is not None else time_for_tick(end, period, at_least=at)
            previous_end = entry["end_s"]
        written.append({**entry, **data})
    return written


def _minus(start: int, end: int | None, holes: Sequence[tuple[int, int | None]]) -> list[tuple[int, int | None]]:
    """[start, end) without the holes (None: unbounded), as sorted pieces."""
    pieces: list[tuple[int, int | None]] = [(start, end)]
    for h0, h1 in holes:
        cut: list[tuple[int, int | None]] = []
        for a, b in pieces:
            b_inf = math.inf if b is None else b
            h1_inf = math.inf if h1 is None else h1
            if h1_inf <= a or b_inf <= h0:
                cut.append((a, b))
                continue
            if a < h0:
                cut.append((a, h0))
            if h1 is not None and h1_inf < b_inf:
                cut.append((h1, b))
        pieces = cut
    return [(a, b) for a, b in pieces if b is None or b > a]


def _replayed_faults(actions: Sequence[Mapping[str, Any]], period: float, ticks: int) -> list[dict[str, Any]]:
    """The API faults in order of injection, each from its tick to the tick it ended (cleared, or its duration)."""
    cleared: dict[int, int] = {}
    for entry in actions:
        if entry["action"] == "clear_fault":
            for i in entry["fault_ids"]:
                cleared.setdefault(int(i), int(entry["tick"]))
    out = []
    for entry in actions:
        if entry["action"] != "fault":
            continue
        tick, spec = int(entry["tick"]), dict(entry["fault"])
        own = spec.pop("duration_s", None)
        start_s = time_for_tick(tick, period)
        natural = _natural_end(tick, own, period)
        ends = [e for e in (cleared.get(int(entry["fault_id"])), natural) if e is not None]
        end = min(ends) if ends else None
        fault: dict[str, Any] = {"kind": spec.pop("kind")}
        if "target" in spec:
            fault["target"] = spec.pop("target")
        fault["start_s"] = start_s
        if end is not None and end <= ticks and end > tick:
            fault["duration_s"] = duration_for_ticks(start_s, end, period, prefer=own if end == natural else None)
        elif own is not None:
            fault["duration_s"] = own
        out.append({**fault, **spec})
    return out


def _replayed_events(scenario: Scenario, actions: Sequence[Mapping[str, Any]], period: float) -> list[dict[str, Any]]:
    """The scenario's events and the API's marks, in the order the node marks them (by tick, the scenario's first)."""
    marks: list[tuple[int, int, float | None, str]] = [
        (first_tick_at(e.start_s, period), 0, e.start_s, e.label) for e in scenario.events
    ]
    marks += [(int(e["tick"]), 1, None, str(e["label"])) for e in actions if e["action"] == "mark"]
    marks.sort(key=lambda m: (m[0], m[1]))  # stable: each side keeps its own order
    out: list[dict[str, Any]] = []
    previous = 0.0
    for tick, _, own, label in marks:
        start = own if own is not None else time_for_tick(tick, period, at_least=previous)
        out.append({"start_s": start, "label": label})
        previous = start
    return out


def write_steering_yaml(out_dir: Path, scenario_path: Path, steering: Steering) -> Path:
    """``<out_dir>/steering.yaml``: the scenario file that replays the run (written fresh, never through a link)."""
    import yaml

    from emulator.scenario import scenario_keys
    from etcs_common.files import write_text

    data = read_yaml(scenario_path, kind="scenario", known=scenario_keys())
    replay = steering_scenario(data, steering.record(), scenario=steering.scenario, check=False)
    path = Path(out_dir) / "steering.yaml"
    header = f"# The steering of a run of {Path(scenario_path).name}, as a scenario: run it to replay the run.\n"
    header += "# (faults commanded over the bus by ETC_RigFaultCommand are not in it: they come from the bus again)\n"
    try:
        scenario_from_mapping(copy.deepcopy(replay), source="steering.yaml")
    except ConfigError as exc:  # written all the same: the run's steering is not lost at its end
        header += f"# It does not load as it is: {'; '.join(exc.problems)}\n"
    write_text(path, header + yaml.safe_dump(replay, sort_keys=False, allow_unicode=True))
    return path


#: The fault kinds and their parameter, for an API's ``info``: {kind: {"group", "parameter", "required", "targets"}}.
def fault_kinds() -> dict[str, dict[str, Any]]:
    """Every fault kind: its group, its parameter, whether required, the targets it takes (none: an actuator's)."""
    from emulator.faults import BUS_TARGETS, SENSOR_TARGETS

    targets = {"sensor": list(SENSOR_TARGETS), "bus": list(BUS_TARGETS), "actuator": []}
    return {kind: {"group": info.group, "parameter": info.parameter, "required": info.required,
                   "targets": targets[info.group]} for kind, info in KINDS.items()}  # fmt: skip


__all__ = [
    "Action", "Steering", "SteeringError", "duration_for_ticks", "fault_kinds", "steering_report",
    "steering_scenario", "time_for_tick", "write_steering_yaml",
]  # fmt: skip
