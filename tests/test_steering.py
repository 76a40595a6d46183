"""The control API's emulator side (emulator.steering): requests checked as a scenario's, actions at a period's
start, pause and step in lock-step, and a steered run replayed from its steering.yaml frame for frame."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.params import load_controller_params
from dbc.contract import Contract
from emulator.faults import active_mask
from emulator.node import PLANT_TIME_EPOCH_S
from emulator.scenario import Scenario, first_tick_at, scenario_from_mapping
from emulator.steering import (
    Steering,
    SteeringError,
    duration_for_ticks,
    steering_report,
    steering_scenario,
    time_for_tick,
    write_steering_yaml,
)  # fmt: skip
from emulator.trace import COLUMNS, Trace
from etcs_common.config import ConfigError, read_yaml
from hil.results.outputs import build_report
from hil.rig.closed_loop import RunResult, run_virtual
from tests.conftest import SCENARIOS

BASE = SCENARIOS / "realistic" / "case1.yaml"
PARAMS = load_controller_params(BASE)
DURATION_S = 0.2


def base_data(**top: Any) -> dict[str, Any]:
    return {**read_yaml(BASE), "duration_s": DURATION_S, **top}


def scenario(**top: Any) -> Scenario:
    return scenario_from_mapping(base_data(**top), source="test.yaml")


# -- requests: checked at once, one line per problem -----------------------------------------------
STIMULUS = {"target_rad": 0.5, "bounds_rad": [0.0, 0.9], "envelope_rad": [0.45, 0.55]}


@pytest.mark.parametrize(
    ("request_", "says"),
    [
        (lambda s: s.set_stimulus({**STIMULUS, "target_rad": 7}),
         "stimulus: key 'target_rad': expected a number in [-1, 3]"),
        (lambda s: s.set_stimulus({**STIMULUS, "envelope_rad": [-0.1, 0.55]}),
         "stimulus: key 'envelope_rad': expected inside the bounds"),
        (lambda s: s.set_stimulus({**STIMULUS, "bounds_rad": [0.2, 0.9]}),
         "stimulus: key 'initial_state.theta_rad': expected inside the bounds (0.2, 0.9) at t = 0"),
        (lambda s: s.set_stimulus({**STIMULUS, "envelope_rad": [0.51, 0.55]}),
         "(Assumption 1)"),
        (lambda s: s.set_stimulus({"target_rad": 0.5}),
         "stimulus: key 'bounds_rad': required, but missing"),
        (lambda s: s.set_stimulus({**STIMULUS, "start_s": 1}),
         "stimulus: key 'start_s': not given at run time"),
        (lambda s: s.set_stimulus({**STIMULUS, "targte_rad": 1}),
         "did you mean 'target_rad'?"),
        (lambda s: s.set_stimulus([1, 2]),
         "stimulus: top level: expected a mapping"),
        (lambda s: s.inject_fault({"kind": "tps_melt"}),
         "fault: key 'kind': no fault kind 'tps_melt' (GET /api/info lists them"),
        (lambda s: s.inject_fault({"kind": "tps_offset", "target": "tps1"}),
         "fault: key 'offset_v': required for a 'tps_offset' fault"),
        (lambda s: s.inject_fault({"kind": "tps_stuck", "target": "tps1", "voltage_v": 9}),
         "fault: key 'voltage_v': expected at most the sensor reference"),
        (lambda s: s.inject_fault({"kind": "plate_stuck", "angle_rad": 2.5}),
         "fault: key 'angle_rad': expected between the end stops"),
        (lambda s: s.inject_fault({"kind": "hbridge_disabled", "trigger": {"angle_above_rad": 1}}),
         "fault: key 'trigger': not given at run time"),
        (lambda s: s.inject_fault({"kind": "bus_drop", "target": "ETC_Nothing"}),
         "fault: key 'target': expected one of"),
        (lambda s: s.clear_fault(42),
         "fault: key 'id': no fault 42 was injected through the API"),
        (lambda s: s.mark(""),
         "mark: key 'label': expected 1 to 200 printable characters"),
        (lambda s: s.mark("x" * 201),
         "but got 201 characters"),
        (lambda s: s.mark("a\nb"),
         "but got non-printable characters"),
        (lambda s: s.start_capture("../etc/passwd"),
         "capture: key 'name': expected a file name matching"),
        (lambda s: s.stop_capture("never"),
         "capture: key 'name': no capture 'never' is open"),
        (lambda s: s.step(0),
         "step: key 'periods': expected an integer in [1, 1000000], but got 0"),
        (lambda s: s.step(True),
         "step: key 'periods': expected an integer"),
    ],
)  # fmt: skip
def test_a_bad_request_is_refused_at_once_in_one_line(request_: Callable[[Steering], Any], says: str) -> None:
    steering = Steering(scenario(), "lockstep")
    with pytest.raises(SteeringError) as caught:
        request_(steering)
    assert isinstance(caught.value, ConfigError)
    assert caught.value.problems and all("\n" not in p for p in caught.value.problems)
    assert says in caught.value.problems[0], caught.value.problems
    assert steering.at_period(0) == ()  # nothing was queued


def test_refusals_say_what_kind_they_are() -> None:
    realtime = Steering(scenario(), "realtime")
    for request in (realtime.pause, realtime.resume, lambda: realtime.step(2)):
        with pytest.raises(SteeringError, match="only a lock-step run can pause") as caught:
            request()
        assert caught.value.refusal == "conflict"
    steering = Steering(scenario(), "lockstep")
    with pytest.raises(SteeringError) as caught:
        steering.clear_fault(3)
    assert caught.value.refusal == "not_found"
    steering.attach(captures=False)
    with pytest.raises(SteeringError, match="no captures folder"):
        steering.start_capture("a")
    steering.attach(captures=True, layout_name="mapping.yaml")
    with pytest.raises(SteeringError, match=r"with the layout of mapping\.yaml"):
        steering.inject_fault({"kind": "bus_drop", "target": "ETC_Status"})
    steering.close()
    with pytest.raises(SteeringError, match="the run has ended") as caught:
        steering.mark("late")
    assert caught.value.refusal == "conflict"


def test_actions_take_effect_at_the_next_period_start_in_order() -> None:
    steering = Steering(scenario(), "lockstep")
    assert steering.at_period(0) == ()
    first = steering.mark("one")
    fault = steering.inject_fault({"kind": "tps_offset", "target": "tps1", "offset_v": 0.2})
    assert first["queued"] and first["tick"] == 1
    actions = steering.at_period(1)
    assert [a.kind for a in actions] == ["mark", "fault"]
    assert steering.at_period(2) == ()
    record = steering.record()
    assert [(r["action"], r["tick"], r["t_s"]) for r in record] == [("mark", 1, 0.001), ("fault", 1, 0.001)]
    assert record[1]["fault"] == {"kind": "tps_offset", "target": "tps1", "offset_v": 0.2}
    assert steering.state()["api_faults"][0]["state"] == "active"
    # A fault cleared before it took effect is withdrawn: never applied, never recorded, no injector index.
    late = steering.inject_fault({"kind": "hbridge_disabled"})
    assert steering.clear_fault(late["id"]) == {"queued": False, "fault_ids": [], "withdrawn": [late["id"]]}
    cleared = steering.clear_fault(None)
    assert cleared["fault_ids"] == [fault["id"]]
    with pytest.raises(SteeringError, match="cleared already"):
        steering.clear_fault(fault["id"])
    assert [a.kind for a in steering.at_period(5)] == ["clear_fault"]
    assert steering_report(steering)["steering"][-1] == {
        "id": cleared["id"], "action": "clear_fault", "tick": 5, "t_s": 0.005, "fault_ids": [fault["id"]]
    }  # fmt: skip


# -- scenario keys --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("top", "says"),
    [
        ({"stimulus": [{"start_s": 0.1, "target_rad": 0.5, "bounds_rad": [0.2, 0.9], "envelope_rad": [0.6, 0.7]}]},
         "key 'stimulus[0].envelope_rad': expected to contain the target's range"),
        ({"stimulus": [{"start_s": 0.3, "target_rad": 0.5, "bounds_rad": [0.2, 0.9]}]},
         "key 'stimulus[0].start_s': expected before the end of the run (0.2 s)"),
        ({"stimulus": [{"start_s": 0.1, "end_s": 0.05, "target_rad": 0.5, "bounds_rad": [0.2, 0.9]}]},
         "key 'stimulus[0].end_s': expected later than start_s"),
        ({"stimulus": [{"start_s": 0.05, "target_rad": 0.5, "bounds_rad": [0.2, 0.9]},
                       {"start_s": 0.1, "target_rad": 0.4, "bounds_rad": [0.2, 0.9]}]},
         "key 'stimulus[1].start_s': expected at or after stimulus[0]'s end (inf"),
        ({"events": [{"start_s": 0.1, "label": "b"}, {"start_s": 0.05, "label": "a"}]},
         "key 'events[1].start_s': expected at or after events[0].start_s"),
        ({"events": [{"start_s": 0.2, "label": "end"}]}, "key 'events[0].start_s': expected before the end"),
        ({"events": [{"start_s": 0.1, "label": ""}]}, "key 'events[0].label': expected 1 to 200 printable"),
    ],
)  # fmt: skip
def test_bad_stimulus_and_events_name_the_key(top: dict[str, Any], says: str) -> None:
    with pytest.raises(ConfigError) as caught:
        scenario(**top)
    assert any(says in p for p in caught.value.problems), caught.value.problems


def test_a_scenario_stimulus_replaces_the_reference_in_its_window_only() -> None:
    sc = scenario(stimulus=[{"start_s": 0.05, "end_s": 0.1, "target_rad": 0.5, "bounds_rad": [0.2, 0.9]}])
    plain = scenario()
    for tick in (0, 49, 100, 150):
        assert sc.reference(tick * 0.001) == plain.reference(tick * 0.001)
    for tick in (50, 75, 99):
        ref = sc.reference(tick * 0.001)
        assert (ref.angle_rad, ref.envelope_low_rad, ref.envelope_high_rad) == (0.5, 0.5, 0.5)
        assert (ref.bound_low_rad, ref.bound_high_rad, ref.rate_rad_s) == (0.2, 0.9, 0.0)
    assert first_tick_at(0.05, 0.001) == 50 and first_tick_at(0.1, 0.001) == 100


def test_without_the_new_keys_a_trace_has_its_columns_and_report_no_events(contract: Contract, tmp_path: Path) -> None:
    run = run_virtual(scenario(), PARAMS, contract, "lockstep")
    run.emulator.trace.write_csv(tmp_path / "trace.csv")
    assert (tmp_path / "trace.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    assert "events" not in build_report(run.emulator.trace, scenario(), mode="emulator", law="ablf", completed=True)
    assert Trace.read_csv(tmp_path / "trace.csv").marks == ()


def test_scenario_events_are_marked_in_trace_report_and_asc_comment(contract: Contract, tmp_path: Path) -> None:
    sc = scenario(events=[{"start_s": 0.05, "label": "tip-in"}, {"start_s": 0.05, "label": "again"},
                          {"start_s": 0.1501, "label": "late"}])  # fmt: skip
    run = run_virtual(sc, PARAMS, contract, "lockstep", log_path=tmp_path / "bus.asc")
    trace = run.emulator.trace
    assert [(m.id, m.label, m.tick) for m in trace.marks] == [(1, "tip-in", 50), (2, "again", 50), (3, "late", 151)]
    column = trace["event"]
    assert column[50] == 2 and column[151] == 3 and np.count_nonzero(column) == 2
    trace.write_csv(tmp_path / "trace.csv")
    back = Trace.read_csv(tmp_path / "trace.csv")
    assert np.array_equal(back.data, trace.data, equal_nan=True) and [m.tick for m in back.marks] == [50, 151]
    report = build_report(trace, sc, mode="emulator", law="ablf", completed=True)
    assert report["events"][0] == {"id": 1, "label": "tip-in", "tick": 50, "t_s": 0.05, "source": "scenario"}
    asc = (tmp_path / "bus.asc").read_text()
    assert "etcs event 1: tip-in" in asc and "etcs event 3: late" in asc
    assert list(can.LogReader(str(tmp_path / "bus.asc")))  # the comment lines do not trouble a reader


def test_an_event_mark_is_a_blf_marker_and_nothing_in_a_candump_log(
    contract: Contract, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    markers: list[tuple[str, float | None]] = []

    def log_event(_writer: can.BLFWriter, text: str, timestamp: float | None = None) -> None:
        markers.append((text, timestamp))

    monkeypatch.setattr(can.BLFWriter, "log_event", log_event)
    sc = scenario(events=[{"start_s": 0.05, "label": "tip-in é"}])
    run_virtual(sc, PARAMS, contract, "lockstep", log_path=tmp_path / "bus.blf")
    assert markers == [("etcs event 1: tip-in \\xe9", PLANT_TIME_EPOCH_S + 50 * 0.001)]  # BLF markers are ASCII
    run_virtual(sc, PARAMS, contract, "lockstep", log_path=tmp_path / "bus.log")
    assert b"etcs event" not in (tmp_path / "bus.log").read_bytes()


# -- a lock-step run steered from another thread ----------------------------------------------------
Plan = dict[int, list[Callable[[Steering], Any]]]


def wait_held(steering: Steering, tick: int, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while steering.state()["held_at"] != tick:
        if time.monotonic() > end:
            raise AssertionError(f"the loop was not held at tick {tick}: {steering.state()}")
        time.sleep(0.001)


@contextmanager
def steered_run(sc: Scenario, contract: Contract, **kw: Any) -> Iterator[tuple[Steering, list[RunResult]]]:
    """A lock-step run in a thread, paused before its first period; the caller steps it; resumed and joined after."""
    steering = Steering(sc, "lockstep")
    steering.pause()
    results: list[RunResult] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            results.append(run_virtual(sc, PARAMS, contract, "lockstep", steering=steering, **kw))
        except BaseException as exc:  # handed to the test's thread
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    try:
        yield steering, results
    finally:
        if thread.is_alive() and steering.state()["paused"]:
            steering.resume()
        thread.join(60)
    if errors:
        raise errors[0]


def steer(steering: Steering, plan: Plan) -> None:
    """Hold the loop at each tick of the plan (stepping to it), make its requests there, then let it run."""
    at = 0
    wait_held(steering, 0)
    for tick in sorted(plan):
        if tick > at:
            steering.step(tick - at)
            wait_held(steering, tick)
            at = tick
        for request in plan[tick]:
            request(steering)
    steering.resume()


def test_pause_holds_the_loop_and_step_lets_exactly_n_periods_through(contract: Contract) -> None:
    with steered_run(scenario(), contract) as (steering, results):
        wait_held(steering, 0)
        time.sleep(0.2)
        assert steering.state()["tick"] is None  # not one period ran while paused
        steering.step(3)
        wait_held(steering, 3)
        assert steering.state()["tick"] == 2  # the last period published: ticks 0, 1, 2 ran
        steering.step(1)
        wait_held(steering, 4)
        steering.resume()
    assert results[0].emulator.completed
    actions = [(r["action"], r["tick"]) for r in steering.record()]
    assert actions == [("pause", 0), ("step", 0), ("step", 3), ("resume", 4)]
    assert steering.state()["ended"] and not steering.state()["held"]


def test_a_step_ends_the_hold_at_once_though_the_loop_has_not_woken_yet(contract: Contract) -> None:
    """A client polling for "held" after a step waits for the new hold, not the one the step ended.

    The test holds the steering's lock across the step and the read, so the loop (waiting in the
    gate for that lock) cannot have woken: what a loaded machine does to a late-waking loop, for sure.
    """
    with steered_run(scenario(), contract) as (steering, _):
        wait_held(steering, 0)
        with steering._cond:  # the loop cannot take its step before this block ends
            steering.step(5)
            stepped = steering.state()
            assert (stepped["held"], stepped["held_at"], stepped["steps_left"]) == (False, None, 5)
        wait_held(steering, 5)
        assert steering.state()["tick"] == 4
        with steering._cond:
            steering.resume()
            assert not steering.state()["held"]


def test_a_paused_run_ends_on_its_stop_event(contract: Contract) -> None:
    stop = threading.Event()
    with steered_run(scenario(), contract, stop=stop) as (steering, results):
        wait_held(steering, 0)
        stop.set()
        deadline = time.monotonic() + 5
        while not results and time.monotonic() < deadline:
            time.sleep(0.01)
        assert results, "the paused run did not see its stop event"
    assert not results[0].emulator.completed


def test_stimulus_fault_mark_and_capture_act_from_their_tick(contract: Contract, tmp_path: Path) -> None:
    plan: Plan = {
        20: [lambda s: s.set_stimulus(STIMULUS), lambda s: s.mark("manual"), lambda s: s.start_capture("cap")],
        40: [lambda s: s.inject_fault({"kind": "hbridge_disabled"})],
        60: [lambda s: s.clear_fault(None), lambda s: s.stop_capture("cap")],
        80: [lambda s: s.clear_stimulus()],
    }
    with steered_run(scenario(), contract, log_path=tmp_path / "bus.log", captures_dir=tmp_path / "captures") as (
        steering, results,
    ):  # fmt: skip
        steer(steering, plan)
    run = results[0].emulator
    assert run.completed
    target, mask, applied = run.trace["theta_ref"], run.trace["faults_active"], run.trace["u_applied"]
    plain = run_virtual(scenario(), PARAMS, contract, "lockstep").emulator.trace["theta_ref"]
    assert np.array_equal(target[:20], plain[:20]) and np.all(target[20:80] == 0.5)
    assert np.array_equal(target[80:], plain[80:])
    bit = active_mask(["hbridge_disabled"])
    assert np.all(mask[40:60] == bit) and not np.any(mask[:40]) and not np.any(mask[60:])
    assert np.all(applied[40:60] == 0.0)
    assert [(m.label, m.tick, m.source) for m in run.trace.marks] == [("manual", 20, "api")]
    assert [e.source for e in run.faults] == ["api"] and run.faults[0].start_s == 0.04
    assert run.faults[0].end_s == 0.06
    frames = list(can.LogReader(str(tmp_path / "captures" / "cap.log")))
    stamps = sorted({round(f.timestamp - frames[0].timestamp, 6) for f in frames})
    assert stamps[0] == 0.0 and stamps[-1] == pytest.approx(0.039, abs=1e-6)  # ticks 20 .. 59 (and the answers)
    everything = (tmp_path / "bus.log").read_text().splitlines()
    captured = (tmp_path / "captures" / "cap.log").read_text().splitlines()
    start = everything.index(captured[0])
    assert everything[start : start + len(captured)] == captured  # the same lines, in the same order
    record = steering.record()
    assert [r["action"] for r in record if r["action"] not in ("pause", "step", "resume")] == [
        "stimulus", "mark", "capture_start", "fault", "clear_fault", "capture_stop", "clear_stimulus",
    ]  # fmt: skip
    assert all(r["t_s"] == round(r["tick"] * 0.001, 9) for r in record)


def test_a_steered_run_replays_from_steering_yaml_byte_for_byte(contract: Contract, tmp_path: Path) -> None:
    sc_path = tmp_path / "scenario.yaml"
    data = base_data(faults=[{"kind": "tps_noise", "target": "tps2", "noise_v_rms": 0.01, "start_s": 0.01}],
                     events=[{"start_s": 0.0305, "label": "from the file"}])  # fmt: skip
    sc_path.write_text(yaml.safe_dump(data))
    sc = scenario_from_mapping(read_yaml(sc_path), source=str(sc_path))
    plan: Plan = {
        7: [lambda s: s.inject_fault({"kind": "tps_noise", "target": "tps1", "noise_v_rms": 0.02})],
        31: [lambda s: s.mark("a"), lambda s: s.set_stimulus({"target_rad": 0.3, "bounds_rad": [0.0, 0.8]})],
        33: [
            lambda s: s.inject_fault(
                {"kind": "bus_drop", "target": "ETC_Sensors", "probability": 0.5, "duration_s": 0.05}
            )
        ],
        90: [lambda s: s.clear_fault(s.state()["api_faults"][0]["id"]), lambda s: s.set_stimulus(STIMULUS)],
        91: [lambda s: s.mark("b")],
        150: [lambda s: s.clear_stimulus(), lambda s: s.mark("c")],
    }
    with steered_run(sc, contract, log_path=tmp_path / "steered.log") as (steering, results):
        steer(steering, plan)
    out = tmp_path / "out"
    out.mkdir()
    replay_path = write_steering_yaml(out, sc_path, steering)
    assert "does not load" not in replay_path.read_text()
    replay = scenario_from_mapping(read_yaml(replay_path), source=str(replay_path))
    assert [f.source for f in results[0].emulator.faults] == ["scenario", "api", "api"]
    assert len(replay.faults) == 3 and len(replay.stimulus) == 2 and len(replay.events) == 4
    again = run_virtual(replay, PARAMS, contract, "lockstep", log_path=tmp_path / "replay.log")
    assert (tmp_path / "steered.log").read_bytes() == (tmp_path / "replay.log").read_bytes()
    run_virtual(sc, PARAMS, contract, "lockstep", log_path=tmp_path / "unsteered.log")
    assert (tmp_path / "unsteered.log").read_bytes() != (tmp_path / "steered.log").read_bytes()
    for name, run in (("steered", results[0]), ("replay", again)):
        run.emulator.trace.write_csv(tmp_path / f"{name}.csv")
    assert (tmp_path / "steered.csv").read_bytes() == (tmp_path / "replay.csv").read_bytes()
    assert [m.as_dict() for m in again.emulator.trace.marks] == [
        {**m.as_dict(), "source": "scenario"} for m in results[0].emulator.trace.marks
    ]


# -- properties -------------------------------------------------------------------------------------
@given(tick=st.integers(0, 10**7), period=st.sampled_from([1e-3, 4e-2, 2.5e-4, 1e-4, 0.0125, 1 / 3000]))
def test_a_written_time_maps_back_to_its_tick(tick: int, period: float) -> None:
    t = time_for_tick(tick, period)
    assert first_tick_at(t, period) == tick
    assert len(repr(t)) <= len(repr(tick * period))
    end = tick + 1 + tick % 97
    assert first_tick_at(t + duration_for_ticks(t, end, period), period) == end


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    ticks=st.lists(st.integers(0, 190), min_size=3, max_size=3),
    kinds=st.lists(st.sampled_from(["stimulus", "fault", "mark", "clear"]), min_size=3, max_size=3),
)
def test_actions_at_any_ticks_replay_identically(contract: Contract, tmp_path: Path, ticks: list[int],
                                                 kinds: list[str]) -> None:  # fmt: skip
    requests = {
        "stimulus": lambda s: s.set_stimulus(STIMULUS),
        "fault": lambda s: s.inject_fault({"kind": "bus_drop", "target": "ETC_Target", "probability": 0.4}),
        "mark": lambda s: s.mark("m"),
        "clear": lambda s: (s.clear_fault(None), s.clear_stimulus()),
    }
    plan: Plan = {}
    for tick, kind in zip(ticks, kinds, strict=True):
        plan.setdefault(tick, []).append(requests[kind])
    folder = tmp_path / f"run-{'-'.join(map(str, ticks))}-{'-'.join(kinds)}"
    folder.mkdir(exist_ok=True)
    sc = scenario()
    with steered_run(sc, contract, log_path=folder / "steered.log") as (steering, _):
        steer(steering, plan)
    replay = scenario_from_mapping(steering_scenario(base_data(), steering.record(), scenario=sc), source="replay")
    run_virtual(replay, PARAMS, contract, "lockstep", log_path=folder / "replay.log")
    assert (folder / "steered.log").read_bytes() == (folder / "replay.log").read_bytes()


def test_a_real_time_run_takes_actions_and_never_waits(contract: Contract) -> None:
    sc = scenario(duration_s=0.1)
    steering = Steering(sc, "realtime")
    steering.mark("before the start")
    run = run_virtual(sc, PARAMS, contract, "realtime", steering=steering).emulator
    assert run.completed and [(m.label, m.tick) for m in run.trace.marks] == [("before the start", 0)]
    assert steering.state()["tick"] == sc.ticks - 1 and steering.state()["theta_rad"] == run.trace["theta"][-2]


def test_a_simulation_follows_a_scenario_stimulus_on_the_reference_path() -> None:
    from hil.offline.simulate import STIMULUS_NOTE, simulate

    sc = scenario(stimulus=[{"start_s": 0.05, **STIMULUS}])
    result = simulate(sc, PARAMS)
    assert result.engine == "reference" and result.engine_note == STIMULUS_NOTE
    assert np.all(result.trace["theta_ref"][50:] == 0.5)
