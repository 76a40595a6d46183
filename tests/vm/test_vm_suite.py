"""The in-VM tests (``tests/vm/guest``), run in one VM boot and reported here one by one.

Why this shape: a boot costs 10-25 s and a fresh Python process 10-15 s more in the
guest, so all tests that need a real vcan0 run in a single pytest process inside one
VM. This module makes that run visible from the host: one host test per guest test,
failing with the guest's own failure text, plus a check that every guest test really
ran (a guest test that was skipped, or never collected, fails here: no silent pass).
"""

from __future__ import annotations

import pytest
from conftest import GuestSession, guest_test_names

pytestmark = pytest.mark.vm


def test_the_guest_suite_ran_every_test_and_nothing_was_skipped(guest_session: GuestSession) -> None:
    ran = {case.base for case in guest_session.cases}
    expected = set(guest_test_names())
    assert ran == expected, f"not run in the VM: {sorted(expected - ran)}; unexpected: {sorted(ran - expected)}"
    skipped = [case.name for case in guest_session.cases if case.outcome == "skipped"]
    assert skipped == [], f"skipped in the VM: {skipped}"


@pytest.mark.parametrize("name", guest_test_names())
def test_in_vm(guest_session: GuestSession, name: str) -> None:
    """The guest's outcome for ``name`` (every parametrisation of it)."""
    cases = [case for case in guest_session.cases if case.base == name]
    assert cases, f"{name} did not run in the VM (guest exit code {guest_session.result.rc})"
    bad = [case for case in cases if case.outcome != "passed"]
    if bad:
        text = "\n\n".join(f"--- {case.name}: {case.outcome} ---\n{case.text}" for case in bad)
        pytest.fail(f"{len(bad)} of {len(cases)} failed in the VM (files: {guest_session.out}):\n{text}", pytrace=False)


def test_the_guest_pytest_exited_cleanly(guest_session: GuestSession) -> None:
    """Its exit code agrees with the per-test outcomes (no error outside a test)."""
    failed = any(case.outcome != "passed" for case in guest_session.cases)
    assert (guest_session.result.rc != 0) == failed, guest_session.result.output[-4000:]
