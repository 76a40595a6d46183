"""A run and Python's garbage collector: the set-up frozen while the clock runs, the trace's rows untracked."""

from __future__ import annotations

import gc
from dataclasses import replace

import can

from dbc.contract import Contract
from emulator.trace import TraceRecorder, TraceRow
from etcs_common.signals import Reference
from hil.rig.closed_loop import run_virtual
from tests.conftest import case


def test_the_set_up_is_frozen_while_the_clock_runs_and_only_then(contract: Contract) -> None:
    scenario, params = case("case1")
    frozen_during: list[int] = []

    def watch(msg: can.Message) -> None:  # an extra listener: called per frame, inside the clock's run
        frozen_during.append(gc.get_freeze_count())

    assert gc.get_freeze_count() == 0
    run = run_virtual(replace(scenario, duration_s=0.05), params, contract, "lockstep", extra_listeners=[watch])
    assert run.emulator.completed and frozen_during
    assert min(frozen_during) > 0  # every frame of the run went by with the set-up out of the collector's sight
    assert gc.get_freeze_count() == 0  # and it is back in sight once the run ends (nothing kept for ever)


def test_trace_rows_are_plain_tuples_the_collector_lets_go_of() -> None:
    recorder = TraceRecorder()
    ref = Reference(0.5, 0.0, 0.0, 0.1, 1.2, -0.3, 0.3)
    for tick in range(100):
        recorder.append(TraceRow.at(tick * 1e-3, 0.4, 0.0, ref, u_request=1.0, u_applied=1.0, z1=-0.1, z2=0.0,
                                    eta_hat=0.0, command_timeout=False, end_stop_contact=False, impact_speed=0.0))
    gc.collect()
    rows = recorder._rows
    assert all(type(row) is tuple and not gc.is_tracked(row) for row in rows)
    trace = recorder.trace()
    assert trace["t"][-1] == 99e-3 and trace["theta_ref"][0] == 0.5
