"""The heartbeat file a node's loop keeps touching, and the health check that reads it.

:class:`etcs_common.heartbeat.Heartbeat` with a fake clock (written at most once per
interval, removed by ``close()``, harmless when it cannot be written), :func:`check` and
``python -m etcs_common.heartbeat`` (exit 0 fresh, 1 stale or missing, 2 bad usage),
:func:`heartbeat_from` (the flag, else ``$ETCS_HEARTBEAT``), and real processes: an
``etcs-controller`` whose file exists while it serves and is gone after SIGTERM, and an
``etcs-hil run`` that writes its file during the run and removes it at the end.

Nothing here asserts how fast the machine is: mtimes are set with ``os.utime`` and ages
computed with ``now=``, and processes are waited for with generous deadlines.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from etcs_common.cli import private_multicast_group
from etcs_common.heartbeat import (
    BEAT_INTERVAL_S,
    DEFAULT_MAX_AGE_S,
    HEARTBEAT_ENV,
    Heartbeat,
    check,
    heartbeat_from,
    main,
)
from tests.conftest import ROOT, SCENARIOS, console

CASE1 = str(SCENARIOS / "case1.yaml")
#: Long enough for any start-up on a loaded machine; only a hang reaches it.
DEADLINE_S = 60.0
#: An mtime far in the past, and a "now" well after it (an age of exactly 100 s).
OLD_MTIME = 1_000_000.0


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _env_without_heartbeat() -> dict[str, str]:
    return {key: value for key, value in os.environ.items() if key != HEARTBEAT_ENV}


def _check_process(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "etcs_common.heartbeat", str(path), *args],
        capture_output=True, text=True, cwd=ROOT, env=_env_without_heartbeat(), timeout=DEADLINE_S, check=False,
    )  # fmt: skip


def _wait_for_file(path: Path, child: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not path.exists():
        if child.poll() is not None:
            _, err = child.communicate()
            pytest.fail(f"{child.args[0]} ended ({child.returncode}) before writing {path}: {err}")
        if time.monotonic() > deadline:
            pytest.fail(f"{path} did not appear within {DEADLINE_S:g} s")
        time.sleep(0.01)


# -- Heartbeat ----------------------------------------------------------------------------


def test_a_beat_writes_at_most_once_per_interval_and_close_removes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "hb"
    clock = FakeClock(100.0)
    heartbeat = Heartbeat(path, interval_s=0.5, clock=clock)
    assert not path.exists() and heartbeat.beats == 0

    heartbeat.beat()
    assert heartbeat.beats == 1
    assert path.read_text(encoding="ascii") == f"{os.getpid()}\n"

    os.utime(path, (OLD_MTIME, OLD_MTIME))  # a rewrite would show as a new mtime
    for t in (100.0, 100.1, 100.49):
        clock.t = t
        heartbeat.beat()
    assert heartbeat.beats == 1 and path.stat().st_mtime == OLD_MTIME

    clock.t = 100.5  # one interval after the first beat: written again
    heartbeat.beat()
    assert heartbeat.beats == 2 and path.stat().st_mtime != OLD_MTIME

    os.utime(path, (OLD_MTIME, OLD_MTIME))
    clock.t = 100.9  # the interval runs from the last write (100.5), not from the first
    heartbeat.beat()
    assert heartbeat.beats == 2 and path.stat().st_mtime == OLD_MTIME
    clock.t = 101.0
    heartbeat.beat()
    assert heartbeat.beats == 3 and path.stat().st_mtime != OLD_MTIME

    heartbeat.close()
    assert not path.exists()
    heartbeat.close()  # twice is fine
    assert not path.exists()


def test_the_default_interval_and_clock() -> None:
    heartbeat = Heartbeat(Path("unused"))
    assert heartbeat.interval_s == BEAT_INTERVAL_S == 0.5
    assert heartbeat._clock is time.monotonic


def test_a_beat_into_a_missing_folder_does_not_raise_and_retries_after_the_interval(tmp_path: Path) -> None:
    folder = tmp_path / "not-yet"
    path = folder / "hb"
    clock = FakeClock(0.0)
    heartbeat = Heartbeat(path, interval_s=0.5, clock=clock)
    heartbeat.beat()
    heartbeat.beat()
    assert heartbeat.beats == 0 and not folder.exists()
    heartbeat.close()  # nothing to remove: fine too

    folder.mkdir()
    clock.t = 0.25
    heartbeat.beat()  # still within the interval of the failed write
    assert heartbeat.beats == 0 and not path.exists()
    clock.t = 0.5
    heartbeat.beat()
    assert heartbeat.beats == 1 and path.exists()
    heartbeat.close()
    assert not path.exists()


# -- check() ------------------------------------------------------------------------------


def test_check_a_missing_file_names_its_path(tmp_path: Path) -> None:
    path = tmp_path / "missing-hb"
    alive, why = check(path, DEFAULT_MAX_AGE_S)
    assert alive is False
    assert str(path) in why and "no heartbeat" in why


def test_check_a_fresh_file_is_alive(tmp_path: Path) -> None:
    path = tmp_path / "hb"
    path.write_text("1\n")
    os.utime(path, (OLD_MTIME, OLD_MTIME))
    assert check(path, 5.0, now=OLD_MTIME + 1.0) == (True, f"the heartbeat {path} is 1.0 s old")
    assert check(path, 5.0, now=OLD_MTIME + 5.0)[0] is True  # exactly max_age: still alive
    future = time.time() + 3600.0  # fresh by the wall clock whatever the machine's load
    os.utime(path, (future, future))
    assert check(path, DEFAULT_MAX_AGE_S) == (True, f"the heartbeat {path} is 0.0 s old")


def test_check_a_stale_file_says_its_age(tmp_path: Path) -> None:
    path = tmp_path / "hb"
    path.write_text("1\n")
    os.utime(path, (OLD_MTIME, OLD_MTIME))
    alive, why = check(path, 5.0, now=OLD_MTIME + 100.0)
    assert alive is False
    assert why == f"the heartbeat {path} is 100.0 s old (at most 5 s): the loop has stopped"
    alive, why = check(path, 2.5)  # the real wall clock: decades old
    assert alive is False and "s old (at most 2.5 s)" in why


def test_check_an_unreadable_path_is_not_alive(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    alive, why = check(blocker / "hb", DEFAULT_MAX_AGE_S)  # NotADirectoryError, not FileNotFoundError
    assert alive is False and why.startswith(f"cannot read the heartbeat {blocker / 'hb'}: ")


# -- main() -------------------------------------------------------------------------------


def _fresh(path: Path) -> Path:
    path.write_text("1\n")
    future = time.time() + 60.0  # fresh for the default --max-age however slow the next lines run
    os.utime(path, (future, future))
    return path


def test_main_exit_0_for_a_fresh_file_from_the_environment(tmp_path: Path, monkeypatch, capsys) -> None:
    path = _fresh(tmp_path / "hb")
    monkeypatch.setenv(HEARTBEAT_ENV, str(path))
    assert main([]) == 0
    captured = capsys.readouterr()
    assert captured.out == f"the heartbeat {path} is 0.0 s old\n" and captured.err == ""
    assert main(["--max-age", "0.5"]) == 0
    capsys.readouterr()


def test_main_exit_1_for_a_missing_or_stale_file(tmp_path: Path, monkeypatch, capsys) -> None:
    path = tmp_path / "hb"
    monkeypatch.setenv(HEARTBEAT_ENV, str(path))
    assert main([]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1 and str(path) in captured.err

    path.write_text("1\n")
    os.utime(path, (OLD_MTIME, OLD_MTIME))
    assert main([]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert f"(at most {DEFAULT_MAX_AGE_S:g} s): the loop has stopped" in captured.err


def test_main_an_explicit_file_wins_over_the_environment(tmp_path: Path, monkeypatch, capsys) -> None:
    fresh = _fresh(tmp_path / "fresh")
    monkeypatch.setenv(HEARTBEAT_ENV, str(tmp_path / "missing"))
    assert main([str(fresh)]) == 0
    assert str(fresh) in capsys.readouterr().out
    monkeypatch.setenv(HEARTBEAT_ENV, str(fresh))
    assert main([str(tmp_path / "missing")]) == 1
    assert str(tmp_path / "missing") in capsys.readouterr().err


def test_main_exit_2_for_bad_usage(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.delenv(HEARTBEAT_ENV, raising=False)
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err == f"heartbeat: no file given and ${HEARTBEAT_ENV} is not set\n"

    monkeypatch.setenv(HEARTBEAT_ENV, "")  # set but empty: as unset
    assert main([]) == 2
    assert capsys.readouterr().err.count("\n") == 1

    path = _fresh(tmp_path / "hb")
    for bad in ("0", "-1", "nan"):
        assert main([str(path), "--max-age", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("heartbeat: --max-age must be > 0") and err.count("\n") == 1, err


# -- heartbeat_from() ---------------------------------------------------------------------


def test_heartbeat_from_the_flag_else_the_environment_else_none(tmp_path: Path, monkeypatch) -> None:
    flag, env = tmp_path / "flag", tmp_path / "env"
    monkeypatch.setenv(HEARTBEAT_ENV, str(env))
    chosen = heartbeat_from(flag)
    assert chosen is not None and chosen.path == flag
    chosen = heartbeat_from(None)
    assert chosen is not None and chosen.path == env
    monkeypatch.delenv(HEARTBEAT_ENV)
    assert heartbeat_from(None) is None
    chosen = heartbeat_from(flag)
    assert chosen is not None and chosen.path == flag
    monkeypatch.setenv(HEARTBEAT_ENV, "")
    assert heartbeat_from(None) is None
    assert not flag.exists() and not env.exists()  # choosing a heartbeat writes nothing yet


# -- real processes -----------------------------------------------------------------------


def test_a_serving_controller_is_healthy_until_sigterm(tmp_path: Path) -> None:
    hb = tmp_path / "controller.hb"
    group, port = private_multicast_group()
    child = subprocess.Popen(
        [console("etcs-controller"), CASE1, "-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}",
         "--idle-timeout", "0", "--heartbeat", str(hb)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env_without_heartbeat(),
    )  # fmt: skip
    try:
        _wait_for_file(hb, child)  # the loop runs (and its signal handlers are in)
        assert hb.read_text() == f"{child.pid}\n"
        # The default --max-age is for a container; a generous one here, so a loaded machine cannot fail it.
        alive = _check_process(hb, "--max-age", "60")
        assert alive.returncode == 0, alive.stderr
        assert alive.stdout.startswith(f"the heartbeat {hb} is ") and alive.stderr == ""
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=DEADLINE_S)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == 143, err
    assert err.count("\n") == 1 and err.endswith("stopped by SIGTERM\n") and "Traceback" not in err, err
    assert not hb.exists()
    dead = _check_process(hb, "--max-age", "60")
    assert dead.returncode == 1 and dead.stdout == ""
    assert dead.stderr == f"no heartbeat at {hb}: the loop has not started, or it has ended\n"


@pytest.mark.parametrize("how", ["flag", "env", "flag over env"])
def test_etcs_hil_run_writes_its_heartbeat_during_the_run_and_removes_it(how: str, tmp_path: Path) -> None:
    """The files exist before the run as stale heartbeats (a pid line, an hour old), as a killed node leaves them.

    The run takes such a file over: it renames a file of its own onto the name (a hard link to
    the old one, the witness, keeps the old inode untouched: nothing is written through it) and
    removes it at the end. The heartbeat the flag overrides is not touched at all.
    """
    hb, env_hb = tmp_path / "run.hb", tmp_path / "env.hb"
    witnesses = {}
    an_hour_ago = time.time() - 3600
    for path in (hb, env_hb):
        path.write_text("4000000\n")
        os.utime(path, (an_hour_ago, an_hour_ago))
        witnesses[path] = path.with_suffix(".witness")
        os.link(path, witnesses[path])
    out = tmp_path / "out"
    argv = [console("etcs-hil"), "run", CASE1, "--no-plot", "--quiet", "--out", str(out)]
    env = _env_without_heartbeat()
    if how == "flag":
        argv += ["--heartbeat", str(hb)]
    elif how == "env":
        env[HEARTBEAT_ENV] = str(hb)
    else:
        argv += ["--heartbeat", str(hb)]
        env[HEARTBEAT_ENV] = str(env_hb)
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        _wait_for_file_change(hb, witnesses[hb], child)
        assert hb.read_text() == f"{child.pid}\n"  # the run's own file, in place during the run
        stdout, err = child.communicate(timeout=600)
    finally:
        child.kill()
        child.wait()
    assert child.returncode == 0, err
    assert stdout == f"{out}\n" and (out / "report.json").exists()
    assert not hb.exists()
    for path in (hb, env_hb):  # the old files' inodes: neither written nor touched
        assert witnesses[path].read_text() == "4000000\n"
        assert witnesses[path].stat().st_mtime == pytest.approx(an_hour_ago)
    if how == "flag over env":
        assert env_hb.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporary left


def _wait_for_file_change(path: Path, old: Path, child: subprocess.Popen[str]) -> None:
    """Until ``path`` is another file than ``old`` (a hard link to what it was), or the child has ended."""
    deadline = time.monotonic() + 300
    while path.exists() and path.stat().st_ino == old.stat().st_ino:
        assert child.poll() is None and time.monotonic() < deadline, "the heartbeat never replaced the stale one"
        time.sleep(0.01)


# -- a heartbeat never writes through, touches or removes what is not its own ------------------


@pytest.mark.parametrize("kind", ["empty file", "file with content", "link to a file", "folder"])
def test_a_heartbeat_leaves_alone_what_is_not_a_heartbeat(kind: str, tmp_path: Path, capsys) -> None:
    """ETCS_HEARTBEAT=existing-file used to delete that file when the loop ended, and touch it meanwhile."""
    path, victim = tmp_path / "hb", tmp_path / "victim"
    victim.write_text("keep me\n")
    os.utime(victim, (OLD_MTIME, OLD_MTIME))
    if kind == "empty file":
        path.write_text("")
    elif kind == "file with content":
        path.write_text("keep me too\n")
    elif kind == "link to a file":
        path.symlink_to(victim)
    else:
        path.mkdir()
    before = (path.lstat().st_ino, path.lstat().st_mtime)
    clock = FakeClock(100.0)
    heartbeat = Heartbeat(path, interval_s=0.5, clock=clock)
    for t in (100.0, 101.0, 102.0):
        clock.t = t
        heartbeat.beat()
    heartbeat.close()
    assert heartbeat.beats == 0 and heartbeat.refused
    assert (path.lstat().st_ino, path.lstat().st_mtime) == before
    assert victim.read_text() == "keep me\n" and victim.stat().st_mtime == OLD_MTIME
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning: not touching the heartbeat" in err and len(err) < 300


def test_a_heartbeat_replaced_by_someone_else_is_neither_touched_nor_removed(tmp_path: Path) -> None:
    path = tmp_path / "hb"
    clock = FakeClock(100.0)
    heartbeat = Heartbeat(path, interval_s=0.5, clock=clock)
    heartbeat.beat()
    assert heartbeat.beats == 1 and path.read_text() == f"{os.getpid()}\n"
    path.unlink()
    path.write_text("someone else's\n")  # a new file at the name, with the name's old owner's rights
    os.utime(path, (OLD_MTIME, OLD_MTIME))
    clock.t = 101.0
    heartbeat.beat()
    heartbeat.close()
    assert path.read_text() == "someone else's\n" and path.stat().st_mtime == OLD_MTIME


def test_a_heartbeat_is_made_under_an_unpredictable_name(tmp_path: Path) -> None:
    """The old temporary, ``.<name>.<pid>.tmp``, could be a planted link: its target got the pid written into it."""
    path, victim = tmp_path / "hb", tmp_path / "victim"
    victim.write_text("keep me\n")
    for name in (f".hb.{os.getpid()}.tmp", f".hb.{os.getpid()}", "hb.tmp"):
        (tmp_path / name).symlink_to(victim)
    heartbeat = Heartbeat(path, interval_s=0.5, clock=FakeClock(100.0))
    heartbeat.beat()
    assert heartbeat.beats == 1 and path.read_text() == f"{os.getpid()}\n" and not path.is_symlink()
    heartbeat.close()
    assert victim.read_text() == "keep me\n" and not path.exists()
