"""Closed loops on vcan0 (emulator + controller + candump) and how to check their records.

Why a module of its own: several in-VM tests look at the same runs (the canplayer
replay needs a recorded command stream, the flood test an unflooded run to compare
with), so the runs are made once per guest session (:class:`LoopRuns`) and the
checks that say "this log tells the same story as the emulator's own trace" live here,
with their tolerances derived from the DBC's scales rather than picked by hand.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from canproc import BUS_ARGS, Candump, Proc, start_node, wait_until

from dbc.contract import COMMAND, CONTROLLER_DIAG, Contract, load_contract
from emulator.scenario import Scenario, load_scenario
from emulator.trace import COLUMNS, Trace
from hil.results.metrics import settling_time

ROOT = Path(__file__).resolve().parents[3]
VM_SCENARIOS = ROOT / "tests" / "vm" / "scenarios"

#: The controller leaves on its own this long after the last frame (checked: a
#: controller that outlived its emulator exits cleanly, and one that waited longer
#: than this *before* the first frame did not).
CONTROLLER_IDLE_TIMEOUT_S = 1.0

#: Lock-step: wall time the emulator waits for a command before advancing without
#: one. Far above any answer time, so a timed-out wait means a lost command. The
#: controller's bus-silence watchdog gets as long: a lock-step emulator is silent while
#: it computes, and the emulated VM beside a busy host once took 1.6 s for a period as a
#: flood began (past the default 0.5 s: the controller went to its safe state, and the
#: flooded run was not the calm one).
LOCKSTEP_TIMEOUT_S = 10.0
#: Real time: the controller's late or doubled answers the emulator takes as scheduling noise
#: (``--max-late-share``; the default 1 % allows none in a 60-period run). The VM's stalls
#: delay a Python node's answer past the next status now and then. In CI runs: once in 60
#: periods of case 3 (the controller silent 64 ms at a 40 ms period, far from a command
#: timeout); twice in 60 of case 1, the first at t = 0 (the controller silent 51 ms at most).
#: In the VM the rig's own work after a deadline takes 10 ms or more, and the controller's answer
#: 4-7 ms (p50; up to 16 ms, its first answer 8-12 ms), so a stall of 20 ms at the wrong moment
#: is enough. 5 % allows 3 of 60; a firmware late every period still fails by far (the VM
#: conformance run's ``late_answer`` seed, at 3 %).
REALTIME_MAX_LATE_SHARE = 0.05


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """One closed-loop run: which scenario, which clock, how long."""

    key: str
    scenario: Path
    clock: str
    duration_s: float
    #: The controller is started this long before the emulator (longer than its
    #: idle timeout: that timeout must only count once frames have arrived).
    controller_head_start_s: float = 0.0
    #: Flags both nodes get on top (``--mapping FILE``: a layout of the firmware's).
    node_args: tuple[str, ...] = ()
    #: The controller's ``--idle-timeout``: it leaves this long after the last status.
    controller_idle_timeout_s: float = CONTROLLER_IDLE_TIMEOUT_S

    def load(self) -> Scenario:
        return dataclasses.replace(load_scenario(self.scenario), duration_s=self.duration_s)


#: Lock-step runs use the paper's 1 kHz scenarios, shortened (the emulated CPU does
#: 70-100 lock-step periods a second); real time runs the 25 Hz variants in
#: ``tests/vm/scenarios`` (see their comments for the rate, gains and hold).
SPECS: dict[str, LoopSpec] = {
    spec.key: spec
    for spec in (
        LoopSpec(
            "case1-lockstep",
            ROOT / "scenarios" / "case1.yaml",
            "lockstep",
            0.3,
            controller_head_start_s=1.5 * CONTROLLER_IDLE_TIMEOUT_S,
        ),
        LoopSpec("case3-lockstep", ROOT / "scenarios" / "case3.yaml", "lockstep", 0.3),
        LoopSpec("case1-realtime", VM_SCENARIOS / "case1_rt25.yaml", "realtime", 2.4),
        LoopSpec("case3-realtime", VM_SCENARIOS / "case3_rt25.yaml", "realtime", 2.4),
    )
}


@dataclasses.dataclass(frozen=True)
class LoopRun:
    """What one run left: the processes' exit codes, files and a few timestamps."""

    spec: LoopSpec
    scenario: Scenario
    out: Path
    emulator_rc: int
    controller_rc: int
    controller_ready_at: float
    controller_alive_at_emulator_start: bool
    emulator_started_at: float
    emulator_exited_at: float
    report: dict[str, Any]
    controller_report: dict[str, Any]
    trace: Trace
    candump_log: Path
    bus_log: Path
    logs: str  # the processes' output, for failure messages
    #: Real time: the longest silence of the controller candump saw (:func:`command_silences_s`).
    longest_command_gap_s: float

    @property
    def period_s(self) -> float:
        return self.scenario.control_period_s

    @property
    def held(self) -> bool:
        """Whether the VM held the loop's timing: lock-step always, real time unless the controller
        was silent long enough for a command timeout (:func:`long_enough_for_a_timeout`)."""
        starved = long_enough_for_a_timeout(self.longest_command_gap_s, self.scenario)
        return self.spec.clock == "lockstep" or not starved


def run_loop(
    spec: LoopSpec, out: Path, *, during: Any = None, tolerated_failures: frozenset[str] = frozenset()
) -> LoopRun:
    """candump first, then the controller, then the emulator; wait for both to end.

    ``during(emulator, controller)``, if given, runs while the loop runs (the flood
    test injects traffic with it). A lock-step run may exit 1 only if every gating check
    that failed is in ``tolerated_failures`` (the flood's bad commands on the ECU's ID fail
    ``rejected_frames``, as the rig cannot tell them from the ECU's).
    """
    out.mkdir(parents=True, exist_ok=True)
    emu_dir = out / "emulator"
    candump = Candump(out / "candump.log")
    procs: list[Proc] = []
    try:
        controller = start_node(
            "controller",
            [str(spec.scenario), *BUS_ARGS, "--report", str(out / "controller.json"),
             "--idle-timeout", str(spec.controller_idle_timeout_s), *spec.node_args,
             *(["--silence-timeout", str(LOCKSTEP_TIMEOUT_S)] if spec.clock == "lockstep" else [])],
            out / "controller.out",
        )  # fmt: skip
        procs.append(controller)
        ready_at = time.monotonic()
        if spec.controller_head_start_s:
            # Not a synchronisation: idling longer than the idle timeout is the
            # condition under test (it must not count before the first frame).
            time.sleep(spec.controller_head_start_s)
        alive = controller.alive()
        started_at = time.monotonic()
        emulator = start_node(
            "emulator",
            [str(spec.scenario), *BUS_ARGS, "--clock", spec.clock, "--duration", str(spec.duration_s),
             "--out", str(emu_dir), "--quiet", "--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S), *spec.node_args,
             *(["--max-late-share", str(REALTIME_MAX_LATE_SHARE)] if spec.clock == "realtime" else [])],
            out / "emulator.out",
        )  # fmt: skip
        procs.append(emulator)
        if during is not None:
            during(emulator, controller)
        periods = spec.load().ticks
        emulator_rc = emulator.wait(timeout_s=120.0 + 0.2 * periods)
        exited_at = time.monotonic()
        controller_rc = controller.wait(timeout_s=60.0)
    finally:
        for proc in procs:
            proc.kill()
        candump.stop()
    logs = "\n".join(p.details() for p in procs)
    # A real-time run the VM starved may complete with its checks failed (exit 1): the
    # tests judge it by LoopRun.held. Anything else is a failed run.
    allowed = (0, 1) if spec.clock == "realtime" else (0,)
    report_path = emu_dir / "report.json"
    if emulator_rc == 1 and tolerated_failures and report_path.is_file():
        report = json.loads(report_path.read_text())
        failed = {name for name, check in report["checks"].items() if check["gating"] and not check["passed"]}
        if failed <= tolerated_failures:
            allowed = (0, 1)
        logs += f"\nfailed gating checks: {sorted(failed)}"
    assert emulator_rc in allowed, f"etcs-emulator exited {emulator_rc}\n{logs}"
    return LoopRun(
        spec=spec,
        scenario=spec.load(),
        out=out,
        emulator_rc=emulator_rc,
        controller_rc=controller_rc,
        controller_ready_at=ready_at,
        controller_alive_at_emulator_start=alive,
        emulator_started_at=started_at,
        emulator_exited_at=exited_at,
        report=json.loads((emu_dir / "report.json").read_text()),
        controller_report=json.loads((out / "controller.json").read_text()),
        trace=Trace.read_csv(emu_dir / "trace.csv"),
        candump_log=out / "candump.log",
        bus_log=emu_dir / "bus.log",
        logs=logs,
        longest_command_gap_s=(
            max(command_silences_s(out / "candump.log", load_contract()), default=0.0)
            if spec.clock == "realtime"
            else 0.0  # a lock-step period lasts as long as the nodes need: nothing to judge by it
        ),
    )


def assert_clock_guarantees(clock: Mapping[str, Any], duration_s: float) -> None:
    """What the real-time clock guarantees, however little CPU the VM gets.

    Not that the machine is fast: the VM's vCPUs are threads on a shared host that steals
    them for 10-70 ms now and then (with the host loaded, 10 of one run's real-time checks
    failed when they asserted overrun fractions and median lateness). The clock itself
    guarantees one period per tick, never early (absolute deadlines), every wake-up's
    lateness measured, overruns and resyncs counted; the figures say how well the machine
    held the period, and are reported, not asserted.
    """
    assert clock["kind"] == "realtime", clock
    periods = clock["periods"]
    assert periods == round(duration_s / clock["period_s"]), clock
    assert 0 <= clock["resyncs"] <= clock["overruns"] <= periods, clock
    assert clock["wall_s"] >= duration_s - clock["period_s"], clock  # never ahead of real time
    assert 0.0 <= clock["period_error_p50_us"] <= clock["period_error_p99_us"] <= clock["period_error_max_us"], clock


def command_silences_s(log: Path, contract: Contract) -> list[float]:
    """The wall time between each two ETC_Command frames of a log, in order: how long the controller was silent.

    candump is a third process and the emulator's log stamps received frames with the
    kernel's time, so this says how long the VM kept the controller from answering,
    whoever was to blame.
    """
    command_id = contract.message(COMMAND).frame_id
    stamps = [f.timestamp for f in read_frames(log) if f.arbitration_id == command_id]
    return [float(gap) for gap in np.diff(stamps)]


def long_enough_for_a_timeout(gap_s: float, scenario: Scenario) -> bool:
    """Whether a silence of the controller on the bus is long enough for a command timeout.

    The ETB times out after ``command_timeout_s`` of plant time without a valid command.
    Plant time never runs ahead of wall time, and it falls behind only while the emulator
    itself stalls, when no status goes out and so no command can come either; a command
    lands at most a period later than it was on the bus. So a timeout needs a silence of
    at least ``command_timeout_s`` minus a period, and a shorter one cannot cause it.

    Why it matters beyond the timeout: up to that long, the plate runs on one held
    voltage, and on this plant (nearly no spring against a large preload) a transient's
    voltage held for three periods sends it through its bounds. A VM emulated without KVM
    on a shared host stalls its processes for 10-70 ms now and then, longer once in a
    while (with a CPU hog beside it, for 100 ms); what the loop did then says how much CPU
    it got, not how well the emulator and the controller work.
    """
    return gap_s >= scenario.command_timeout_s - scenario.control_period_s


class LoopRuns:
    """Each :data:`SPECS` run made at most once per guest session, on first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._runs: dict[str, LoopRun] = {}
        self._failed: dict[str, BaseException] = {}

    def get(self, key: str) -> LoopRun:
        """The run, made now if it was not yet; a failed run fails every later test at once."""
        if key in self._failed:
            raise RuntimeError(f"the {key} run failed in an earlier test: {self._failed[key]}")
        if key not in self._runs:
            try:
                self._runs[key] = run_loop(SPECS[key], self.root / key)
            except Exception as exc:
                self._failed[key] = exc
                raise
        return self._runs[key]

    def made(self) -> Mapping[str, LoopRun]:
        return dict(self._runs)


# -- reading logs -----------------------------------------------------------------------

#: ``(1712345678.123456) vcan0 0F0#A1050000`` with python-can's optional `` R``/`` T``.
FRAME_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d+)\) (?P<channel>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>[0-9A-F]*)(?: (?P<dir>[RT]))?$"
)


@dataclasses.dataclass(frozen=True)
class Frame:
    timestamp: float
    arbitration_id: int
    data: bytes
    extended: bool
    #: python-can's `` R``/`` T`` (received, transmitted), None in candump's own lines.
    direction: str | None = None

    @property
    def key(self) -> tuple[int, bool, bytes]:
        return (self.arbitration_id, self.extended, self.data)


def read_frames(path: Path) -> list[Frame]:
    """Every frame line of a candump ``-L`` log; any other line is an error."""
    frames = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        match = FRAME_LINE.match(line)
        assert match is not None, f"{path.name}:{number}: expected a candump -L frame line, but got {line!r}"
        frames.append(
            Frame(
                float(match["ts"]),
                int(match["id"], 16),
                bytes.fromhex(match["data"]),
                extended=len(match["id"]) == 8,
                direction=match["dir"],
            )
        )
    return frames


def contract_ids(contract: Contract) -> dict[int, str]:
    return {m.frame_id: m.name for m in contract.database.messages}


def on_plant_time(trace: Trace, period_s: float) -> Trace:
    """The trace with t = k T: one ETC_Status per control period, whatever the wall clock said.

    candump stamps frames with wall time; in lock-step a period takes as long as the
    two processes need, so plant time is the status count.
    """
    data = trace.data.copy()
    data[:, COLUMNS.index("t")] = np.arange(len(trace)) * period_s
    return Trace(data)


# -- what "the same within the codec's resolution" means --------------------------------


@dataclasses.dataclass(frozen=True)
class Resolution:
    """One LSB of each signal the metrics are computed from, read from the DBC."""

    angle: float
    rate: float
    voltage: float
    target: float
    bound: float
    #: The DBC range of the state's signals: the codec clips to it, as a sensor saturates.
    angle_range: tuple[float, float]
    rate_range: tuple[float, float]

    @classmethod
    def of(cls, contract: Contract) -> Resolution:
        def signal(message: str, name: str) -> Any:
            return contract.message(message).get_signal_by_name(name)

        def scale(message: str, name: str) -> float:
            return float(signal(message, name).scale)

        def span(message: str, name: str) -> tuple[float, float]:
            found = signal(message, name)
            return float(found.minimum), float(found.maximum)

        return cls(
            angle=scale("ETC_Status", "ThrottleAngle"),
            rate=scale("ETC_Status", "AngularRate"),
            voltage=scale("ETC_Status", "AppliedVoltage"),
            target=scale("ETC_Target", "TargetAngle"),
            bound=scale("ETC_Limits", "BoundLow"),
            angle_range=span("ETC_Status", "ThrottleAngle"),
            rate_range=span("ETC_Status", "AngularRate"),
        )

    def carries(self, trace: Trace) -> bool:
        """Whether the state's signals can carry every row of ``trace`` (none is clipped)."""
        return all(
            bool(np.all((low <= trace[column]) & (trace[column] <= high)))
            for column, (low, high) in (("theta", self.angle_range), ("omega", self.rate_range))
        )

    @property
    def z1(self) -> float:
        """theta and theta* are each rounded to half an LSB."""
        return self.angle / 2 + self.target / 2


_EPS = 1e-9


def compare_traces(emulator: Trace, from_log: Trace, res: Resolution) -> list[str]:
    """Row by row: the log's values are the emulator's clipped to the DBC's range and rounded to its LSB.

    Every row of the emulator's trace is on the bus, the final state included.
    """
    problems = []
    rows = len(from_log)
    if rows != len(emulator):
        return [f"expected {len(emulator)} ETC_Status rows in the log, but got {rows}"]
    ranges = {"theta": res.angle_range, "omega": res.rate_range}
    limits = {
        "theta": res.angle / 2,
        "omega": res.rate / 2,
        "theta_ref": res.target / 2,
        "bound_low": res.bound / 2,
        "bound_high": res.bound / 2,
        "envelope_low": res.bound / 2,
        "envelope_high": res.bound / 2,
        "command_timeout": 0.0,
    }
    for column, limit in limits.items():
        expected = np.clip(emulator[column][:rows], *ranges.get(column, (-math.inf, math.inf)))
        error = np.abs(expected - from_log[column])
        worst = int(np.argmax(error))
        if not error[worst] <= limit + _EPS:
            problems.append(
                f"{column}: expected the log within {limit:g} of trace.csv, but row {worst} differs by "
                f"{error[worst]:.3g} ({emulator[column][worst]!r} vs {from_log[column][worst]!r})"
            )
    return problems


def flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(value, Mapping):
        for key, item in value.items():
            yield from flatten(item, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from flatten(item, f"{prefix}[{i}]")
    else:
        yield prefix, value


def compare_metrics(
    reported: Mapping[str, Any], from_log: Mapping[str, Any], emulator: Trace, log_rows: int, period_s: float,
    res: Resolution,
) -> list[str]:  # fmt: skip
    """Each metric of the log against the report, with the tolerance its inputs' LSBs allow.

    Angles: half an LSB of theta plus half of theta* (or of a bound). Settling times: within
    the bracket of :func:`settling_bracket`, one period either side. Counts: exact.
    Voltages: one LSB for the peak; the RMS over N rows may also differ by one row's share,
    because a status reports the voltage of the period before it. The final error and the
    duration come from the last row the bus carries (see :func:`compare_traces`).
    """
    z1 = emulator["z1"]
    last = log_rows - 1
    expected = dict(flatten(reported))
    got = dict(flatten(from_log))
    expected["final_abs_error_rad"] = float(abs(z1[last]))
    expected["duration_s"] = last * period_s
    problems = []
    if set(expected) != set(got):
        problems.append(f"expected the metrics {sorted(expected)}, but got {sorted(got)}")
    for name in sorted(set(expected) & set(got)):
        want, have = expected[name], got[name]
        if name.rsplit(".", 1)[-1] == "settling_time_s":
            low, high = settling_bracket(expected, name, emulator, log_rows, period_s, res)
            inside = (have is None and high is None) or (
                have is not None
                and low - period_s - _EPS <= have <= (math.inf if high is None else high + period_s + _EPS)
            )
            if not inside:
                problems.append(f"{name}: expected within [{low:g}, {high}] +- one period (reported {want!r}), "
                                f"but the log gives {have!r}")  # fmt: skip
            continue
        if want is None or have is None:
            if want is not have:
                problems.append(f"{name}: expected {want!r}, but the log gives {have!r}")
            continue
        limit = _tolerance(name, expected, log_rows, period_s, res)
        if not math.isclose(float(want), float(have), rel_tol=0.0, abs_tol=limit + _EPS):
            problems.append(f"{name}: expected {want!r} (within {limit:g}), but the log gives {have!r}")
    return problems


def settling_bracket(
    expected: Mapping[str, Any], name: str, emulator: Trace, rows: int, period_s: float, res: Resolution
) -> tuple[float, float | None]:
    """The settling times a log may give: the emulator's z1 against the band widened and narrowed by rounding.

    The log's z1 is theta and theta* each rounded to half an LSB, and its band is 2 % of a
    rounded target: when the plate lingers near the band's edge, that moves the last exit
    from the band by many periods, not one (seen: 1.44 s where 1.36 s was reported). So the
    bracket is the settling time with the band plus that error (the earliest) and minus it
    (the latest; None when the narrower band is never held).
    """
    window = name.rsplit(".", 1)[0] if name.startswith("windows[") else "windows[0]"
    start, end = float(expected[f"{window}.from_s"]), float(expected[f"{window}.to_s"])
    band, target = float(expected[f"{window}.settling_band_rad"]), abs(float(expected[f"{window}.target_rad"]))
    error = res.z1 + (band / target * res.target / 2 if target > 0 else 0.0)
    t, z1 = emulator["t"][:rows], emulator["z1"][:rows]
    inside = (t >= start - 1e-12) & (t <= end + 1e-12)
    earliest = settling_time(t[inside], z1[inside], band + error, start)
    latest = settling_time(t[inside], z1[inside], max(band - error, 0.0), start)
    return (0.0 if earliest is None else earliest), latest


_EXACT = ("samples", "count", "from_s", "to_s", "time_s", "command_timeout_time_s", "duration_s")


def _tolerance(name: str, expected: Mapping[str, Any], rows: int, period_s: float, res: Resolution) -> float:
    leaf = name.rsplit(".", 1)[-1]
    leaf = leaf.split("]")[-1] or leaf
    if leaf in _EXACT:
        return 0.0
    if leaf == "overshoot_pct":
        window = name.rsplit(".", 1)[0] if name.startswith("windows[") else "windows[0]"
        step = float(expected.get(f"{window}.step_rad") or 0.0)
        return 100.0 * res.z1 / step if step > 0 else 0.0
    if leaf == "min_margin_to_bounds_rad":
        return res.angle / 2 + res.bound / 2
    if leaf == "settling_band_rad":
        return res.target
    if leaf == "target_rad":
        return res.target / 2
    if leaf == "peak_speed_rad_s":
        return res.rate / 2
    if leaf == "peak_abs_v":
        return res.voltage
    if leaf == "rms_v":
        peak = float(expected.get("voltage.peak_abs_v") or 0.0)
        return peak / math.sqrt(max(rows, 1)) + res.voltage
    return res.z1  # the angle metrics: errors and steps


def frame_multiset(frames: Sequence[Frame]) -> Counter[tuple[int, bool, bytes]]:
    return Counter(f.key for f in frames)


#: The controller's frames on the contract (what it sends each period).
CONTROLLER_MESSAGES = (COMMAND, CONTROLLER_DIAG)


def controller_ids(contract: Contract) -> set[int]:
    return {contract.message(name).frame_id for name in CONTROLLER_MESSAGES}


def answers_after_the_run(run: LoopRun, contract: Contract) -> Counter[str]:
    """The controller's frames candump saw and the emulator never read, by message name.

    The emulator reads until its last period ends. What the controller sends after that
    (its answer to the final state, which is not waited for, and in real time an answer to
    the last period's status that came after that period's deadline) crossed vcan0 but
    not into the emulator's log: at most one answer in lock-step, two in real time. Those
    must be the controller's *last* frames: one missing from the middle of the run would
    be a frame lost, which this asserts never happens.
    """
    ids = controller_ids(contract)
    sent = [f for f in read_frames(run.candump_log) if f.arbitration_id in ids and not f.extended]
    read = [f for f in read_frames(run.bus_log) if f.arbitration_id in ids and not f.extended]
    unread = frame_multiset(sent) - frame_multiset(read)
    assert frame_multiset(read) - frame_multiset(sent) == Counter(), "the emulator read frames candump never saw"
    tail = sent[len(sent) - unread.total() :]
    assert frame_multiset(tail) == unread, (
        f"the emulator missed frames before the controller's last {unread.total()}: "
        f"{sorted((hex(i), d.hex()) for (i, _, d) in unread)}"
    )
    names = contract_ids(contract)
    after = Counter(names[f.arbitration_id] for f in tail)
    answers = 1 if run.spec.clock == "lockstep" else 2
    assert after <= Counter(dict.fromkeys(CONTROLLER_MESSAGES, answers)), after
    return after


def wait_for_file(path: Path, timeout_s: float = 30.0) -> None:
    wait_until(path.exists, what=f"{path} written", timeout_s=timeout_s)
