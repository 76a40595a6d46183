"""Outputs under attack: links planted in the output folder, predictable names, files that must not be replaced.

Every command that writes is run for real, with a symbolic link planted under every name it
writes, each pointing at a victim file outside the output folder: the victim must come out
byte for byte as it went in, and each output must be a regular file of the run's. A file a
command cannot replace (read-only, a folder) is refused in one line before the run.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from etcs_common.cli import prepare_out_dir
from etcs_common.errors import OutputError
from etcs_common.files import open_fresh, open_replacing, replacing, write_text
from hil.cli import main as hil_main
from tests.conftest import ROOT, SCENARIOS, lonely_bus

CASE1 = str(SCENARIOS / "case1.yaml")
VICTIM_TEXT = "the victim's own content\n"


class Victims:
    """Files outside the output folder, each linked from one name inside it."""

    def __init__(self, root: Path) -> None:
        self.root = root / "elsewhere"
        self.root.mkdir()
        self.files: dict[str, Path] = {}

    def plant(self, link: Path) -> None:
        victim = self.root / f"victim-{len(self.files)}"
        victim.write_text(VICTIM_TEXT)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(victim)
        self.files[str(link)] = victim

    def assert_untouched(self) -> None:
        changed = [str(v) for v in self.files.values() if v.read_text() != VICTIM_TEXT]
        assert not changed, f"written through a planted link: {changed}"
        assert sorted(p.name for p in self.root.iterdir()) == sorted(v.name for v in self.files.values())

    def assert_replaced(self, *names: Path) -> None:
        """The outputs written: regular files now, the links gone (replaced, not followed)."""
        for path in names:
            assert path.is_file() and not path.is_symlink(), path


def _no_leftovers(folder: Path) -> None:
    leftovers = [p.name for p in folder.iterdir() if ".part" in p.name or "write-probe" in p.name]
    assert not leftovers, leftovers


@pytest.fixture(scope="module")
def recorded_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded")
    assert hil_main(["run", CASE1, "--duration", "0.3", "--out", str(out), "--no-plot", "--quiet"]) == 0
    return out / "bus.log"


def test_simulate_replaces_links_under_every_output_name(tmp_path: Path) -> None:
    victims, out = Victims(tmp_path), tmp_path / "o"
    names = [out / name for name in ("report.json", "trace.csv", "plot.png")]
    for path in names:
        victims.plant(path)
    assert hil_main(["simulate", CASE1, "--duration", "0.2", "--out", str(out), "--quiet"]) == 0
    victims.assert_untouched()
    victims.assert_replaced(*names)
    _no_leftovers(out)


def test_run_replaces_links_for_its_outputs_and_its_log(tmp_path: Path) -> None:
    victims, out = Victims(tmp_path), tmp_path / "o"
    names = [out / name for name in ("report.json", "trace.csv", "bus.log")] + [tmp_path / "logs" / "mine.asc"]
    for path in names:
        victims.plant(path)
    argv = ["run", CASE1, "--duration", "0.2", "--out", str(out), "--no-plot", "--quiet"]
    assert hil_main(argv) == 0
    assert hil_main([*argv, "--log", str(names[-1])]) == 0
    victims.assert_untouched()
    victims.assert_replaced(*names)
    assert "Begin Triggerblock" in names[-1].read_text()  # python-can's ASC writer, on our file
    _no_leftovers(out)


def test_report_replaces_links_for_its_outputs_and_junit(tmp_path: Path, recorded_log: Path) -> None:
    victims, out = Victims(tmp_path), tmp_path / "o"
    names = [out / name for name in ("report.json", "trace.csv", "plot.png", "junit.xml")]
    for path in names:
        victims.plant(path)
    assert hil_main(["report", str(recorded_log), "--out", str(out), "--junit", str(names[-1]), "--quiet"]) == 0
    victims.assert_untouched()
    victims.assert_replaced(*names)
    assert names[-1].read_text().startswith("<?xml")


def test_diff_and_resim_replace_links(tmp_path: Path, recorded_log: Path) -> None:
    victims, out = Victims(tmp_path), tmp_path / "resim"
    diff_report = tmp_path / "d" / "diff.json"
    names = [diff_report, *(out / name for name in ("resim.json", "resim.csv", "resim.png"))]
    for path in names:
        victims.plant(path)
    assert hil_main(["diff", str(recorded_log), str(recorded_log), "--report", str(diff_report)]) == 0
    assert hil_main(["resim", str(recorded_log), "--scenario", CASE1, "--out", str(out), "--quiet"]) == 0
    victims.assert_untouched()
    victims.assert_replaced(*names)


def test_sweep_replaces_links_for_its_tables_and_plots(tmp_path: Path) -> None:
    matrix = tmp_path / "m.yaml"
    matrix.write_text(f"name: tiny\nseed: 1\nscenarios: [{CASE1}]\nlaws: [ablf]\ntrials: 2\nduration_s: 0.2\n"
                      "random:\n  plant.params.inertia_kg_m2: {dist: uniform, spread: 0.1}\n")  # fmt: skip
    victims, out = Victims(tmp_path), tmp_path / "o"
    names = [out / name for name in ("trials.csv", "trials.parquet", "summary.json", "histograms.png",
                                     "parameters.png", "trials.partial.csv")]  # fmt: skip
    for path in names:
        victims.plant(path)
    assert hil_main(["sweep", str(matrix), "--out", str(out), "--quiet"]) == 0
    victims.assert_untouched()
    victims.assert_replaced(*names[:-1])
    assert not names[-1].exists()  # the partial table is removed once the whole one is written
    _no_leftovers(out)


def test_record_never_writes_through_a_link_even_when_no_frame_comes(tmp_path: Path) -> None:
    victims = Victims(tmp_path)
    log = tmp_path / "rec" / "bus.log"
    victims.plant(log)
    assert hil_main(["record", str(log), *lonely_bus(), "--start-timeout", "0.3"]) == 1
    victims.assert_untouched()


def test_the_controller_report_replaces_a_link(tmp_path: Path) -> None:
    victims = Victims(tmp_path)
    report = tmp_path / "c" / "controller.json"
    victims.plant(report)
    argv = [sys.executable, "-m", "controller", CASE1, *lonely_bus(), "--ready", "--report", str(report)]
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert child.stdout is not None and child.stdout.readline() == "READY\n"
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=60)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == 143, err
    victims.assert_untouched()
    victims.assert_replaced(report)


def test_the_write_probe_has_an_unpredictable_name(tmp_path: Path) -> None:
    """``.etcs-write-probe-<pid>`` links planted for the next pids emptied their targets before any run."""
    victims, out = Victims(tmp_path), tmp_path / "o"
    for pid in range(os.getpid() - 5, os.getpid() + 50):
        victims.plant(out / f".etcs-write-probe-{pid}")
    prepare_out_dir(out, files=("report.json",))
    victims.assert_untouched()
    assert len([p for p in out.iterdir() if p.name.startswith(".etcs-write-probe-")]) == 55  # nothing of ours left


@pytest.mark.parametrize("flag", ["--log", "--junit", "--report", "record"])
def test_an_existing_read_only_file_is_refused_before_the_run(flag: str, tmp_path: Path, capsys,
                                                              recorded_log: Path) -> None:  # fmt: skip
    """It used to be found after the whole run, as a PermissionError traceback."""
    target = tmp_path / ("keep.log" if flag in ("--log", "record") else "keep.xml")
    target.write_text(VICTIM_TEXT)
    target.chmod(0o444)
    argv = {
        "--log": ["run", CASE1, "--out", str(tmp_path / "o"), "--no-plot", "--log", str(target)],
        "--junit": ["report", str(recorded_log), "--out", str(tmp_path / "o"), "--junit", str(target)],
        "--report": ["diff", str(recorded_log), str(recorded_log), "--report", str(target)],
        "record": ["record", str(target), *lonely_bus(), "--start-timeout", "5"],
    }[flag]
    assert hil_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "read-only" in err and len(err) < 300, err
    assert target.read_text() == VICTIM_TEXT
    assert not (tmp_path / "o" / "trace.csv").exists()  # refused before the run


def test_a_folder_where_an_output_goes_is_refused_before_the_run(tmp_path: Path, capsys) -> None:
    out = tmp_path / "o"
    (out / "report.json").mkdir(parents=True)
    assert hil_main(["simulate", CASE1, "--out", str(out), "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert "report.json" in err and "not a regular file" in err and err.count("\n") == 1


# -- the helpers themselves -----------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_new_one(tmp_path: Path) -> None:
    target = tmp_path / "report.json"
    target.write_text("old\n")
    with pytest.raises(RuntimeError), open_replacing(target) as file:
        file.write("half of the new")
        raise RuntimeError("the writer failed")
    with pytest.raises(RuntimeError), replacing(target) as new:
        new.write_text("half")
        raise RuntimeError("the writer failed")
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_outputs_get_the_mode_open_would_give_them(tmp_path: Path) -> None:
    """mkstemp makes 0600 files: a report other users cannot read would be a regression."""
    old = os.umask(0o027)
    try:
        write_text(tmp_path / "a.json", "{}\n")
        with replacing(tmp_path / "b.png") as new:
            new.write_bytes(b"png")
        open_fresh(tmp_path / "c.log").close()
    finally:
        os.umask(old)
    for name in ("a.json", "b.png", "c.log"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o640, name


def test_open_fresh_removes_a_link_and_never_follows_one(tmp_path: Path) -> None:
    victims = Victims(tmp_path)
    log = tmp_path / "bus.log"
    victims.plant(log)
    with open_fresh(log) as file:
        file.write(b"ours\n")
    victims.assert_untouched()
    assert log.read_bytes() == b"ours\n" and not log.is_symlink()


def test_prepare_out_dir_names_the_reason_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "x").mkfifo() if hasattr(Path, "mkfifo") else os.mkfifo(tmp_path / "o" / "x")
    with pytest.raises(OutputError, match="not a regular file"):
        prepare_out_dir(tmp_path / "o", files=("x",))
