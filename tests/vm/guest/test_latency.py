"""Round-trip latency between two processes on vcan0 inside the VM (a measurement with a sanity bound).

Why: it is the hop the real-time loop makes every period (status out, command back),
so it bounds the rate the VM can hold; the figure goes to the host's report next to the
same measurement on the host's virtual bus (``python tests/vm/latency.py -i virtual``).
"""

from __future__ import annotations

from typing import Any

import latency
from canproc import IN_VM_ONLY

pytestmark = IN_VM_ONLY

ROUND_TRIPS = 500
#: Far above the ~3 ms measured: only a broken bus or a stalled VM gets near it.
MAX_MEDIAN_US = 20000.0


def test_round_trip_between_two_processes_on_vcan0(figures: dict[str, Any]) -> None:
    result = latency.measure("socketcan", "vcan0", count=ROUND_TRIPS)
    figures["latency_vcan0_two_processes"] = result
    # The host's usual test bus, measured here too: how much is the VM, how much the kernel.
    figures["latency_virtual_two_threads_in_vm"] = latency.measure("virtual", "etcs-latency", count=ROUND_TRIPS)
    assert result["count"] == ROUND_TRIPS
    assert 0 < result["p50_us"] <= result["p99_us"] <= result["max_us"]
    assert result["p50_us"] < MAX_MEDIAN_US, result
