"""Every log of the real data through `etcs-hil report`: readable ones judged, broken ones one line and exit 2.

``REALDATA/SOURCES.md`` lists each log with python-can's check result; those whose result
says FAIL are broken on purpose (another format under a candump suffix, an unknown suffix,
a CSV python-can cannot read). The logs come from real cars and other projects: frames
outside the contract are counted, and real frames that happen to use a contract ID are
rejected (CRC, length), never accepted as ours.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from hil.cli import main
from tests.conftest import REALDATA

pytestmark = pytest.mark.skipif(not REALDATA.exists(), reason=f"no real data at {REALDATA} (set ETCS_REALDATA)")


def broken_logs() -> set[str]:
    """Log file names whose check result in SOURCES.md is FAIL."""
    text = (REALDATA / "SOURCES.md").read_text(encoding="utf-8")
    return {m.group(1) for m in re.finditer(r"^\| `([^`]+)` \|.*\| (?:\*\*)?FAIL", text, re.MULTILINE)}


def real_logs() -> list[Path]:
    return sorted(p for p in (REALDATA / "logs").rglob("*") if p.is_file()) if REALDATA.exists() else []


@pytest.mark.parametrize("log", real_logs(), ids=lambda p: p.name)
def test_every_real_log_gives_a_verdict_or_one_line(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    code = main(["report", str(log), "--out", str(out), "--no-plot", "--quiet"])
    captured = capsys.readouterr()
    if log.name in broken_logs():
        assert code == 2, captured
        err = captured.err.strip()
        assert len(err.splitlines()) == 1 and str(log) in err and "Traceback" not in err, err
        assert len(err.replace(str(log), "")) <= 300, err
        return
    assert code in (0, 1), captured.err
    report = json.loads((out / "report.json").read_text())
    accepted = sum(report["receive"]["accepted"].values())
    rejected = sum(report["receive"]["rejected"].values())
    assert accepted == 0 and report["rows"] == 0  # nothing of this world passes the CRC and the counter
    assert accepted + rejected + sum(report["foreign"].values()) == report["frames"]
    assert report["provenance"]["input_sha256"] and report["verdict"] in ("pass", "fail")


def test_the_list_of_broken_logs_is_read() -> None:
    broken = broken_logs()
    assert {"civic8th_vsslogfiltered_busmaster.log", "candump_screen_format.txt"} <= broken
    assert not broken & {"sample-can.log", "logfile.asc"}
