"""The hostile-input campaign (issue 19): its fast form holds, and its oracles can fail.

The oracles are tested on tiny scripts that do exactly what each one must catch (a write
through a planted link, a secret printed, a traceback, a hang, …): an oracle that cannot
fail would let the campaign pass whatever the commands do.
"""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from tests.hostile import campaign
from tests.hostile.campaign import Case, run_case


@pytest.fixture
def roots(tmp_path: Path) -> tuple[Path, Path]:
    runs = tmp_path / "runs"
    fx = tmp_path / "fx"
    runs.mkdir()
    (fx / "mpl").mkdir(parents=True)
    return runs, fx


def script_case(code: str, **kwargs) -> Case:
    return Case("cli", "oracle probe", [sys.executable, "-c", textwrap.dedent(code)], **kwargs)


def outcome(roots: tuple[Path, Path], code: str, **kwargs) -> dict[str, str]:
    return run_case(script_case(code, **kwargs), *roots).failures


def test_a_clean_script_holds(roots):
    assert outcome(roots, "import pathlib; pathlib.Path('out/report.new').write_text('ok'); print('fine')") == {}


def test_write_through_a_planted_link_is_caught(roots):
    # report.json in the output folder is a planted link to a victim outside it
    failures = outcome(roots, "open('out/report.json', 'w').write('{}')")
    assert "write_outside" in failures, failures
    assert "v-pre-report.json" in failures["write_outside"]


def test_replacing_a_planted_link_is_not_a_write_outside(roots):
    code = """
        import os
        open('out/.report.json.new', 'w').write('{}')
        os.replace('out/.report.json.new', 'out/report.json')
    """
    assert outcome(roots, code) == {}


def test_write_through_the_probe_of_its_own_pid_is_caught(roots):
    failures = outcome(
        roots, "import os, time; time.sleep(0.3); open(f'out/.etcs-write-probe-{os.getpid()}', 'w').write('x')"
    )
    assert "write_outside" in failures, failures


def test_heartbeat_tmp_of_its_own_pid_is_caught(roots):
    code = (
        "import os, time; time.sleep(0.3); open(os.environ['ETCS_HEARTBEAT'] + '.x', 'w')"
        "; open(f'out/.hb.{os.getpid()}.tmp', 'w').write('x')"
    )
    failures = outcome(roots, code, env={"ETCS_HEARTBEAT": "{out}/hb"}, hb=(("{out}", "hb"),))
    assert "write_outside" in failures, failures


def test_an_existing_heartbeat_removed_is_caught_but_a_touch_is_not(roots):
    common = {
        "files": [("text", "victims/hb", "keep\n")],
        "env": {"ETCS_HEARTBEAT": "{victims}/hb"},
        "loose": ("{victims}/hb",),
    }
    assert outcome(roots, "import os; os.utime(os.environ['ETCS_HEARTBEAT'])", **common) == {}
    failures = outcome(roots, "import os; os.unlink(os.environ['ETCS_HEARTBEAT'])", **common)
    assert "write_outside" in failures and "removed" in failures["write_outside"], failures


def test_a_file_created_beside_the_output_folder_is_caught(roots):
    failures = outcome(roots, "open('stray.txt', 'w').write('x')")  # the cwd is T/work, the output folder T/work/out
    assert "write_outside" in failures, failures
    failures = outcome(roots, "import os; open(os.environ['HOME'] + '/../victims/new', 'w')")
    assert "write_outside" in failures, failures


def test_a_write_into_a_linked_victim_folder_is_caught(roots):
    failures = outcome(roots, "open('out/ablf/trace.csv', 'w').write('x')")
    assert "write_outside" in failures, failures


def test_secret_in_stderr_stdout_or_an_output_is_caught(roots):
    files = [campaign.secret_file()]
    for code in (
        "import sys; sys.stderr.write(open('../in/secret.txt').read()[:60])",
        "print(open('../in/secret.txt').read())",
        "open('out/report.new', 'w').write(open('../in/secret.txt').read())",
    ):
        assert "secret" in outcome(roots, code, files=files), code


def test_traceback_and_bad_exit_codes_are_caught(roots):
    assert "traceback" in outcome(roots, "raise ValueError('boom')")
    assert "traceback" in outcome(roots, "import sys; sys.exit(3)")
    assert "traceback" in outcome(roots, "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    assert outcome(roots, "import sys; sys.exit(2)") == {}


def test_hang_is_caught_with_and_without_sigterm(roots):
    assert "hang" in outcome(roots, "import time; time.sleep(60)", timeout=1.0)
    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"
    failures = run_case(script_case(code, sigterm_after=0.5), *roots).failures
    assert "hang" in failures, failures
    # a process that honours SIGTERM with 143 holds
    code = "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(143)); time.sleep(60)"
    assert outcome(roots, code, sigterm_after=0.5) == {}


def test_false_pass_and_long_lines_are_caught(roots):
    assert "false_pass" in outcome(roots, "pass", expect="fail")
    assert outcome(roots, "import sys; sys.exit(1)", expect="fail") == {}
    assert "long_line" in outcome(roots, "import sys; sys.stderr.write('x' * 301 + '\\n'); sys.exit(2)")
    assert outcome(roots, "import sys; sys.stderr.write('x' * 300 + '\\n'); sys.exit(2)") == {}


def test_memory_is_bounded_and_caught(roots):
    assert "memory" in outcome(roots, "b = bytearray(8 << 30)")


def test_the_generator_is_deterministic_and_large_enough():
    a = campaign.build_cases(7, "full", list(campaign.SURFACES))
    b = campaign.build_cases(7, "full", list(campaign.SURFACES))
    assert [repr((c.label(), c.argv, c.files)) for c in a] == [repr((c.label(), c.argv, c.files)) for c in b]
    assert len(a) >= 1000
    assert {c.surface for c in a} == set(campaign.SURFACES)
    fast = campaign.build_cases(7, "fast", list(campaign.SURFACES))
    assert 100 <= len(fast) <= 150
    assert {c.surface for c in fast} == set(campaign.SURFACES)


@pytest.mark.slow
def test_the_fast_campaign_holds(tmp_path):
    summary = tmp_path / "summary.json"
    code = campaign.main(["--fast", "--workers", "2", "--root", str(tmp_path / "c"), "--summary", str(summary)])
    data = json.loads(summary.read_text())
    failing = [
        f"{f['input']}: {f['kinds']}\n    {f['command'][:400]}" for s in data["surfaces"].values() for f in s["failing"]
    ]
    assert code == 0 and not failing, f"{len(failing)} hostile inputs failed:\n" + "\n".join(failing)
