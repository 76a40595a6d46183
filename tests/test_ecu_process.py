"""The firmware under test as a child process: ready, crashed, hung, flooding, deaf to SIGTERM, forking.

Real processes throughout (small Python scripts written to ``tmp_path``). Time bounds are
generous: CI runs this beside CPU hogs, where a Python process may take a second to start.
"""

from __future__ import annotations

import os
import stat
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from etcs_common.errors import ConfigError
from hil.firmware import ecu_process
from hil.firmware.ecu_process import PLACEHOLDERS, EcuError, EcuProcess, _ReadyScanner, ecu_argv, ecu_environment

#: A bound for things that take well under a second on an idle machine.
SLOW_MACHINE_S = 30.0
VALUES = {"interface": "socketcan", "channel": "vcan0", "scenario": "scenarios/case1.yaml", "out": "out/run 1"}


def _until(condition: Callable[[], bool], timeout_s: float = SLOW_MACHINE_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.02)


def _survivors(marker: str) -> list[int]:
    """Pids of running processes with ``marker`` in their command line (zombies have an empty one)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if marker.encode() in cmdline:
                found.append(int(entry.name))
    return found


@pytest.fixture
def run(tmp_path: Path) -> Iterator[Callable[..., EcuProcess]]:
    """An EcuProcess of a Python script (started), stopped at the end of the test whatever happened."""
    made: list[EcuProcess] = []

    def make(script: str, *args: str, name: str = "fw") -> EcuProcess:
        path = tmp_path / f"{name}.py"
        path.write_text(script)
        ecu = EcuProcess([sys.executable, str(path), *args], env=dict(os.environ), cwd=tmp_path,
                         stdout_path=tmp_path / f"{name}.stdout", stderr_path=tmp_path / f"{name}.stderr")  # fmt: skip
        made.append(ecu)
        ecu.start()
        return ecu

    yield make
    for ecu in made:
        ecu.stop(grace_s=0.2)


SLEEPER = "import sys, time\n{before}\ntime.sleep(600)\n"


# -- ready ---------------------------------------------------------------------------------------


def test_ready_via_a_ready_line_and_the_output_is_copied_byte_for_byte(run: Callable[..., EcuProcess],
                                                                        tmp_path: Path) -> None:  # fmt: skip
    noise = b"boot\r\n\x00\xff\xfe not utf-8\nXREADY\nREADY2\n"
    before = (f"sys.stdout.buffer.write({noise!r}); sys.stdout.flush(); time.sleep(0.2)\n"
              "sys.stdout.write('  REA'); sys.stdout.flush(); time.sleep(0.2)\n"
              "sys.stdout.write('DY \\r\\n'); sys.stdout.flush()\n"
              "sys.stderr.write('a warning\\n'); sys.stderr.flush()")  # fmt: skip
    ecu = run(SLEEPER.format(before=before))
    ecu.wait_ready(SLOW_MACHINE_S)
    assert ecu.ready_via == "READY"
    assert ecu.poll() is None
    ended = ecu.stop()
    assert (ended.signal, ended.code, ended.needed_kill, ended.early) == ("SIGTERM", None, False, False)
    assert (tmp_path / "fw.stdout").read_bytes() == noise + b"  READY \r\n"
    assert (tmp_path / "fw.stderr").read_bytes() == b"a warning\n"
    assert ecu.stop() is ended  # twice is fine


def test_ready_via_the_first_frame(run: Callable[..., EcuProcess]) -> None:
    calls = []

    def first_frame_seen() -> bool:
        calls.append(1)
        return len(calls) >= 5

    ecu = run(SLEEPER.format(before="print('no ready line here', flush=True)"))
    ecu.wait_ready(SLOW_MACHINE_S, first_frame_seen=first_frame_seen)
    assert ecu.ready_via == "first frame"
    assert len(calls) == 5


def test_a_program_that_exits_at_once_names_its_code_and_stderr(run: Callable[..., EcuProcess]) -> None:
    ecu = run("import sys\nprint('starting')\n"
              "sys.stderr.write('\\x1b[31mfatal:\\x1b[0m calibration\\tmissing\\x07\\n')\nsys.exit(3)\n")  # fmt: skip
    with pytest.raises(EcuError) as caught:
        ecu.wait_ready(SLOW_MACHINE_S)
    message = str(caught.value)
    assert message == "the ECU exited with code 3 before it was ready: fatal: calibration missing"
    ended = ecu.stop()
    assert (ended.code, ended.signal, ended.early, ended.needed_kill) == (3, None, True, False)
    assert ended.describe() == "exited with code 3 before it was stopped"


def test_a_program_killed_by_a_signal_and_silent_says_so(run: Callable[..., EcuProcess]) -> None:
    ecu = run("import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n")
    with pytest.raises(EcuError, match=r"was ended by SIGSEGV before it was ready: nothing on stderr"):
        ecu.wait_ready(SLOW_MACHINE_S)
    assert ecu.stop().signal == "SIGSEGV"


def test_a_program_that_never_gets_ready_times_out(run: Callable[..., EcuProcess]) -> None:
    ecu = run(SLEEPER.format(before="print('booting', flush=True)"))
    started = time.monotonic()
    with pytest.raises(EcuError, match=r"^the ECU was not ready within 1 s: it printed no READY line and sent no fr"):
        ecu.wait_ready(1.0)
    assert time.monotonic() - started >= 1.0
    ended = ecu.stop()
    assert ended.signal == "SIGTERM" and not ended.early


def test_the_ready_scanner_takes_lines_however_the_writes_cut_them() -> None:
    def found(*chunks: bytes, end: bool = False) -> bool:
        scanner = _ReadyScanner()
        hit = False
        for chunk in chunks:
            hit = scanner.feed(chunk) or hit
        return scanner.finish() if end else hit

    assert found(b"READY\n")
    assert found(b"x\n R", b"EA", b"DY\t\r\nmore")
    assert found(b"READY", end=True)  # the last line, its stdout closed
    assert not found(b"READY")  # not a line yet
    assert not found(b"READY!\n", b"NOT READY\n", b"ready\n")
    assert not found(b"x" * 5000, b"READY\n")  # the tail of a long line is not a line


# -- stopping ------------------------------------------------------------------------------------


def test_a_firmware_that_ignores_sigterm_is_killed_after_the_grace(run: Callable[..., EcuProcess]) -> None:
    ecu = run(SLEEPER.format(before="import signal\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                                    "print('READY', flush=True)"))  # fmt: skip
    ecu.wait_ready(SLOW_MACHINE_S)
    started = time.monotonic()
    ended = ecu.stop(grace_s=0.5)
    assert time.monotonic() - started >= 0.5
    assert (ended.signal, ended.needed_kill, ended.early) == ("SIGKILL", True, False)
    assert ended.describe() == "ignored SIGTERM: ended by SIGKILL"


GRANDCHILD = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
              "print('grandchild up', flush=True)\ntime.sleep(600)\n")  # fmt: skip


def _spawner(marker: str, then: str) -> str:
    """A firmware that starts a grandchild deaf to SIGTERM (``marker`` in its argv), waits for it, then ``then``."""
    return ("import subprocess, sys, time\n"
            f"child = subprocess.Popen([sys.executable, '-c', {GRANDCHILD!r}, {marker!r}], stdout=subprocess.PIPE)\n"
            "child.stdout.readline()\n"
            f"{then}\n")  # fmt: skip


def test_a_grandchild_ignoring_sigterm_does_not_survive_stop(run: Callable[..., EcuProcess]) -> None:
    marker = f"etcs-test-marker-{uuid.uuid4().hex}"
    ecu = run(_spawner(marker, "print('READY', flush=True)\ntime.sleep(600)"))
    ecu.wait_ready(SLOW_MACHINE_S)
    assert _survivors(marker), "the grandchild should be running"
    ended = ecu.stop(grace_s=0.5)
    assert ended.signal == "SIGTERM" and ended.needed_kill and not ended.early  # the leader went, its child did not
    assert ended.describe() == "ended by SIGTERM (and SIGKILL ended its children)"
    assert not _survivors(marker)


def test_children_left_by_a_leader_that_ended_early_are_stopped(run: Callable[..., EcuProcess]) -> None:
    """A shell wrapper that exits while its firmware runs on (``sh -c 'fw &'``)."""
    marker = f"etcs-test-marker-{uuid.uuid4().hex}"
    ecu = run(_spawner(marker, "sys.exit(0)"))
    _until(lambda: ecu.poll() is not None)
    assert _survivors(marker)
    ended = ecu.stop(grace_s=0.3)
    assert (ended.code, ended.early, ended.needed_kill) == (0, True, True)
    assert not _survivors(marker)


def test_the_with_form_stops_it_on_an_interruption(tmp_path: Path) -> None:
    script = tmp_path / "fw.py"
    script.write_text(SLEEPER.format(before="print('READY', flush=True)"))
    marker = f"etcs-test-marker-{uuid.uuid4().hex}"
    ecu = EcuProcess([sys.executable, str(script), marker], env=dict(os.environ), cwd=tmp_path,
                     stdout_path=tmp_path / "out.log", stderr_path=tmp_path / "err.log")  # fmt: skip
    with pytest.raises(KeyboardInterrupt), ecu:
        ecu.wait_ready(SLOW_MACHINE_S)
        assert _survivors(marker)
        raise KeyboardInterrupt
    assert not _survivors(marker)
    assert ecu.stop().signal == "SIGTERM"  # stopped once, reported again


@pytest.mark.slow
def test_a_firmware_flooding_stdout_is_drained_and_its_file_capped(
    run: Callable[..., EcuProcess], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ecu_process, "OUTPUT_CAP_BYTES", 2**20)
    flood = ("import sys, time\nprint('READY', flush=True)\nblock = b'x' * 1023 + b'\\n'\nout = sys.stdout.buffer\n"
             "for _ in range(200 * 1024):\n    out.write(block)\nout.flush()\n"
             "sys.stderr.write('flooded\\n'); sys.stderr.flush()\ntime.sleep(600)\n")  # fmt: skip
    ecu = run(flood)
    ecu.wait_ready(SLOW_MACHINE_S)
    _until(lambda: "flooded" in ecu.stderr_tail(), 120)  # 200 MB went through: the readers never stopped draining
    ended = ecu.stop(grace_s=1.0)
    assert ended.signal == "SIGTERM"
    data = (tmp_path / "fw.stdout").read_bytes()
    cut = b"[etcs-hil: output cut at 1 MB]\n"
    assert data[2**20 :] == b"\n" + cut  # the cap's worth byte for byte, then the line on a line of its own
    assert data.startswith(b"READY\nxxx") and data[: 2**20].endswith(b"xxx")


def test_a_symlink_planted_at_the_output_is_replaced_not_followed(run: Callable[..., EcuProcess],
                                                                  tmp_path: Path) -> None:  # fmt: skip
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    (tmp_path / "fw.stdout").symlink_to(victim)
    (tmp_path / "fw.stderr").symlink_to(tmp_path / "dangling")
    ecu = run(SLEEPER.format(before="print('READY', flush=True)"))
    ecu.wait_ready(SLOW_MACHINE_S)
    ecu.stop()
    assert victim.read_text() == "keep me\n"
    assert not (tmp_path / "fw.stdout").is_symlink() and (tmp_path / "fw.stdout").read_text() == "READY\n"
    assert not (tmp_path / "dangling").exists()


def test_a_program_that_cannot_be_executed_is_one_line(tmp_path: Path) -> None:
    script = tmp_path / "fw"
    script.write_bytes(b"\x7fELF garbage")
    script.chmod(0o755)
    ecu = EcuProcess([str(script)], env={}, cwd=tmp_path, stdout_path=tmp_path / "o", stderr_path=tmp_path / "e")
    with pytest.raises(ConfigError, match=r"^--ecu: cannot start '.*fw': Exec format error$"):
        ecu.start()


# -- the command line ----------------------------------------------------------------------------


@pytest.fixture
def fw_on_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    program = tmp_path / "bin" / "fw"
    program.parent.mkdir()
    program.write_text("#!/bin/sh\nexit 0\n")
    program.chmod(0o755)
    monkeypatch.setenv("PATH", f"{program.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return program


def test_placeholders_are_filled_in_after_the_split(fw_on_path: Path) -> None:
    argv = ecu_argv("fw --name 'a b' -c {channel} -i{interface} --out={out}/log {scenario}", VALUES)
    assert argv == [str(fw_on_path), "--name", "a b", "-c", "vcan0", "-isocketcan", "--out=out/run 1/log",
                    "scenarios/case1.yaml"]  # fmt: skip


def test_double_braces_are_literal_and_other_braces_are_left_alone(fw_on_path: Path) -> None:
    argv = ecu_argv("fw {{literal}} {{{channel}}} '{print $1}' {} x}y", {**VALUES, "channel": "{out}"})
    assert argv[1:] == ["{literal}", "{{out}}", "{print $1}", "{}", "x}y"]  # a value is never read again


def test_an_unknown_placeholder_names_it_and_the_known_ones(fw_on_path: Path) -> None:
    with pytest.raises(ConfigError) as caught:
        ecu_argv("fw --bitrate {bitrate}", VALUES)
    message = str(caught.value)
    assert "{bitrate}" in message and all("{" + name + "}" in message for name in PLACEHOLDERS)
    assert message.startswith("--ecu: ") and "\n" not in message


@pytest.mark.parametrize(("command", "expected"), [
    ("fw --name 'a b", r"^--ecu \"fw --name 'a b\": cannot split it as a shell would \(No closing quotation\)$"),
    ("", r"^--ecu: expected the command that runs the firmware, but got an empty one$"),
    ("   ", r"^--ecu: expected the command"),
    ("no-such-firmware-xyz --flag", r"^--ecu: no program 'no-such-firmware-xyz' \(not on PATH\)$"),
    ("./no/such/fw", r"^--ecu: no program './no/such/fw' \(no such file\)$"),
])  # fmt: skip
def test_bad_commands_are_one_line_config_errors(fw_on_path: Path, command: str, expected: str) -> None:
    with pytest.raises(ConfigError, match=expected):
        ecu_argv(command, VALUES)


def test_a_program_given_by_path_must_be_an_executable_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("fw").write_text("#!/bin/sh\n")
    with pytest.raises(ConfigError, match=r"^--ecu: cannot run './fw': it is not executable$"):
        ecu_argv("./fw", VALUES)
    Path("fw").chmod(Path("fw").stat().st_mode | stat.S_IXUSR)
    assert ecu_argv("./fw {channel}", VALUES) == [str(tmp_path / "fw"), "vcan0"]  # absolute: the child runs elsewhere
    Path("dir").mkdir()
    with pytest.raises(ConfigError, match=r"it is a folder"):
        ecu_argv("./dir", VALUES)


def test_the_environment_carries_the_same_values() -> None:
    env = ecu_environment(VALUES, base={"PATH": "/bin"})
    assert env == {"PATH": "/bin", "ETCS_INTERFACE": "socketcan", "ETCS_CHANNEL": "vcan0",
                   "ETCS_SCENARIO": "scenarios/case1.yaml", "ETCS_OUT": "out/run 1"}  # fmt: skip
