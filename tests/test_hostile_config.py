"""Hostile scenario files: every one ends in a Scenario or one short ConfigError line, never a hang.

The named cases are the ones that used to end in a traceback, a hang, gigabytes read or
a file's content printed; the fuzz mutates the shipped scenarios thousands of times and
feeds them to both loaders, and a sample of them to the real command line.
"""

from __future__ import annotations

import contextlib
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import pytest

from controller.params import load_controller_params
from emulator.scenario import load_scenario
from etcs_common.config import MAX_FILE_BYTES
from etcs_common.errors import ConfigError
from tests.conftest import ROOT, SCENARIOS

CASE1 = (SCENARIOS / "case1.yaml").read_text()
#: An error line quotes at most 40 characters of a value and 100 of a path: with the short
#: paths below, a problem is never longer than this, whatever the file holds.
MAX_PROBLEM_CHARS = 220
#: A hang guard, not a speed test: a case takes milliseconds.
CASE_TIME_LIMIT_S = 10.0


class HangError(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise HangError in the main thread after ``seconds`` (SIGALRM interrupts a blocking open() too)."""

    def on_alarm(signum: int, frame: object) -> None:
        raise HangError(f"still running after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(loader: Callable[[Path], object], path: Path) -> list[str] | None:
    """None if it loaded, else its problems; anything else (an exception, a hang) fails the test."""
    with time_limit(CASE_TIME_LIMIT_S):
        try:
            loader(path)
        except ConfigError as exc:
            return exc.problems
    return None


def assert_short_lines(problems: list[str], *, not_containing: str = "") -> None:
    assert problems
    for problem in problems:
        assert "\n" not in problem and "\r" not in problem, problem
        assert len(problem) <= MAX_PROBLEM_CHARS, (len(problem), problem[:300])
        if not_containing:
            assert not_containing not in problem, problem[:300]


@pytest.fixture
def short_tmp() -> Iterator[Path]:
    """A temporary folder with a short path (pytest's are long, and paths are part of each line)."""
    path = Path(tempfile.mkdtemp(prefix="etcs-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def bomb(levels: int = 9) -> str:
    lines = ["l0: &l0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 10)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


HOSTILE = {
    "a 400-digit integer": (CASE1.replace("k1: 190", "k1: " + "9" * 400), "but got a number of 400 digits"),
    "a 400-digit integer in the scenario": (CASE1 + "seed: " + "9" * 400 + "\n", "key 'seed'"),
    "a 5000-digit integer": (CASE1 + "seed: " + "7" * 5000 + "\n", "invalid YAML value"),
    "a denormal control period": (
        CASE1.replace("control_period_s: 0.001", "control_period_s: 1.0e-320"),
        "key 'control_period_s': expected at most 2e+08 RK4 sub-steps",
    ),
    "5000 levels of nesting": ("name: " + "[" * 5000 + "]" * 5000 + "\n", "expected at most 32 levels of nesting"),
    "1000 levels of block nesting": ("".join(" " * i + f"k{i}:\n" for i in range(1000)), "levels of nesting"),
    "a megabyte of brackets": ("name: " + "[" * (MAX_FILE_BYTES - 10) + "\n", "expected at most 32 levels of nesting"),
    "a NUL byte in base": ('base: "case1\\0.yaml"\n', "key 'base': expected a file name (without NUL bytes)"),
    "a NUL byte in name": (CASE1.replace("name: case1", 'name: "ca\\0se1"'), "key 'name': expected a string matching"),
    "a 10000-character name": (CASE1.replace("name: case1", "name: " + "n" * 10000), "key 'name'"),
    "a recursive mapping": ("a: &a {b: *a}\n", "recursive"),
    "a recursive merge key": ("a: &a {<<: *a}\n", "recursive"),
    "an alias bomb": (bomb() + "phases: *l8\n", "expected at most 100000 values once aliases are expanded"),
    "a deep alias chain": (
        "a0: &a0 [0]\n" + "".join(f"a{i}: &a{i} [*a{i - 1}]\n" for i in range(1, 200)),
        "levels of nesting once aliases are expanded",
    ),
    "a duplicate key": (CASE1 + "duration_s: 3.0\n", "expected each key once in a mapping, but got 'duration_s' again"),
    "a name that leaves out/": (CASE1.replace("name: case1", "name: ../../x"), "but got the string '../../x'"),
    "an absolute name": (CASE1.replace("name: case1", "name: /tmp/x"), "but got the string '/tmp/x'"),
    "a control period of 1 ns": (
        CASE1.replace("control_period_s: 0.001", "control_period_s: 1.0e-9"),
        "but got 1 s / 1e-09 s x 10 = 1e+10",
    ),
    "an infinite inertia": (
        CASE1.replace("  realism:", "  params: {inertia_kg_m2: .inf}\n  realism:"),
        "key 'plant.params.inertia_kg_m2': expected a number in [1e-06, 1] kg m^2, but got the number inf",
    ),
    "a 1e-300 inertia": (
        CASE1.replace("  realism:", "  params: {inertia_kg_m2: 1.0e-300}\n  realism:"),
        "but got the number 1e-300",
    ),
    "a control character": ("name: a\x01b\n", "unacceptable character #x0001"),
    "a long unknown tag": ("name: !" + "t" * 5000 + " x\n", "could not determine a constructor"),
    "a date that is not one": ("name: 2001-13-45\n", "invalid YAML value"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_a_hostile_scenario_is_one_short_line(case: str, short_tmp: Path) -> None:
    text, expected = HOSTILE[case]
    path = short_tmp / "bad.yaml"
    path.write_text(text)
    (short_tmp / "case1.yaml").write_text(CASE1)
    found = []
    for loader in (load_scenario, load_controller_params):  # a key belongs to one of them
        problems = outcome(loader, path)
        if problems is not None:
            assert_short_lines(problems)
            found += problems
    assert any(expected in p for p in found), found


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("/dev/zero", "/dev/zero: expected a regular file, but got a character device"),
        ("fifo", "fifo: expected a regular file, but got a FIFO"),
        (".", "expected a regular file, but got a directory"),
        ("/etc/passwd", "/etc/passwd: expected a YAML file (a name ending in .yaml or .yml), but got another name"),
        ("/proc/self/environ", "/environ: expected a YAML file"),  # read (size 0, capped), then refused
        ("bomb.yaml", "bomb.yaml: invalid YAML at line 5, column 5: expected at most 100000 values"),
        ("recursive.yaml", "recursive.yaml: invalid YAML at line 1, column 4: expected an alias outside"),
        ("huge.yaml", f"huge.yaml: expected a file of at most {MAX_FILE_BYTES} bytes, but got {MAX_FILE_BYTES + 1}"),
        ("missing.yaml", "missing.yaml: no such file"),
    ],
)
def test_a_hostile_base_is_refused_without_reading_it(target: str, expected: str, short_tmp: Path) -> None:
    os.mkfifo(short_tmp / "fifo")  # nobody writes to it: reading it blocks for ever
    (short_tmp / "bomb.yaml").write_text(bomb() + "phases: *l8\n")
    (short_tmp / "recursive.yaml").write_text("a: &a {b: *a}\n")
    (short_tmp / "huge.yaml").write_text("#" * (MAX_FILE_BYTES + 1))
    path = short_tmp / "variant.yaml"
    path.write_text(f"base: {target}\nname: variant\n")
    problems = outcome(load_scenario, path)
    assert problems is not None and len(problems) == 1
    assert_short_lines(problems, not_containing="root:")  # /etc/passwd's content is never quoted
    assert expected in problems[0], problems


def test_a_fifo_or_a_big_log_as_the_scenario_itself(short_tmp: Path) -> None:
    os.mkfifo(short_tmp / "scenario.yaml")
    assert outcome(load_scenario, short_tmp / "scenario.yaml") == [
        f"{short_tmp}/scenario.yaml: expected a regular file, but got a FIFO"
    ]
    log = short_tmp / "bus.log"  # a candump log is one long YAML string: it used to be printed whole
    log.write_text("".join(f"({i / 1000:.6f}) vcan0 110#{i % 256:02X}00112233445566 R\n" for i in range(20000)))
    problems = outcome(load_scenario, log)
    assert problems == [f"{log}: expected a YAML file (a name ending in .yaml or .yml), but got another name"]
    log.rename(short_tmp / "bus.yaml")  # named as YAML, it is still not a mapping
    problems = outcome(load_scenario, short_tmp / "bus.yaml")
    assert problems == [f"{short_tmp}/bus.yaml: expected a mapping at the top level, but got a string"]


# -- the fuzz ---------------------------------------------------------------------------

SOURCES = sorted([*SCENARIOS.glob("*.yaml"), *SCENARIOS.glob("realistic/*.yaml"),
                  *(ROOT / "tests" / "vm" / "scenarios").glob("*.yaml")])  # fmt: skip
MUTANTS = 1600
SEED = 20240617
_VALUE = re.compile(rb"^(\s*(?:- )?[\w.]+:\s*)(\S[^\n#]*)", re.MULTILINE)
_NUMBER = re.compile(rb"(?<![\w.])-?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")
WEIRD_NUMBERS = [b"9" * 400, b"9" * 5000, b"1.0e+400", b"-1.0e+400", b"1.0e-320", b"1.0e-9", b".inf", b"-.inf",
                 b".nan", b"-0.0", b"0", b"1.0e+300", b"0x7fffffffffffffff", b"1_000_000", b"0o777"]  # fmt: skip
WRONG_TYPES = [b"[1, 2]", b"{a: 1}", b"'text'", b"true", b"null", b"~", b"2001-12-14", b"!!binary aGVsbG8=",
               b"!!set {a, b}", b"[]", b"{}", b"''", b"!!python/object/apply:os.system ['true']", b"\"a\\0b\"",
               b"*undefined", b"&anchor 1", b"!!float x", b"|\n  text", b"? [a, b]"]  # fmt: skip
SPECIAL_LINES = [b"---", b"...", b"%YAML 1.1", b"? [a, b]\n: c", b"<<: {seed: 3}", b"\t", b"- item",
                 b"name: x\nname: y", b"base: " + b"../" * 50 + b"etc/passwd", b"base: /dev/zero", b"base: .",
                 b"base: m.yaml", b"x" * 300 + b": 1", b"\xef\xbb\xbfname: bom"]  # fmt: skip


def _replace_value(rng: random.Random, text: bytes, new: bytes) -> bytes:
    matches = list(_VALUE.finditer(text))
    if not matches:
        return text + b"\nname: " + new + b"\n"
    m = rng.choice(matches)
    return text[: m.start(2)] + new + text[m.end(2) :]


def _flip(rng: random.Random, text: bytes) -> bytes:
    data = bytearray(text)
    for _ in range(rng.randint(1, 8)):
        if data:
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    return bytes(data)


def _truncate(rng: random.Random, text: bytes) -> bytes:
    return text[: rng.randrange(len(text) + 1)]


def _duplicate_line(rng: random.Random, text: bytes) -> bytes:
    lines = text.split(b"\n")
    i = rng.randrange(len(lines))
    lines.insert(rng.randrange(i, len(lines)) + 1, lines[i])
    return b"\n".join(lines)


def _delete_line(rng: random.Random, text: bytes) -> bytes:
    lines = text.split(b"\n")
    del lines[rng.randrange(len(lines))]
    return b"\n".join(lines)


def _nest(rng: random.Random, text: bytes) -> bytes:
    n = rng.choice([2, 31, 32, 33, 100, 5000])
    inner = _VALUE.search(text)
    value = inner.group(2) if inner else b"1"
    opening, closing = (b"[", b"]") if rng.random() < 0.5 else (b"{a: ", b"}")
    return _replace_value(rng, text, opening * n + value + closing * n)


def _number(rng: random.Random, text: bytes) -> bytes:
    matches = list(_NUMBER.finditer(text))
    if not matches:
        return text
    m = rng.choice(matches)
    return text[: m.start()] + rng.choice(WEIRD_NUMBERS) + text[m.end() :]


def _alias(rng: random.Random, text: bytes) -> bytes:
    kind = rng.randrange(4)
    if kind == 0:
        return bomb(rng.choice([3, 5, 9])).encode() + _replace_value(rng, text, b"*l2")
    if kind == 1:
        return _replace_value(rng, text, b"&self [*self]")
    if kind == 2:
        return b"anchors: &base {seed: 1}\n" + _replace_value(rng, text, b"{<<: *base}")
    return _replace_value(rng, text, b"*nowhere")


def _nul(rng: random.Random, text: bytes) -> bytes:
    if rng.random() < 0.5:
        i = rng.randrange(len(text) + 1)
        return text[:i] + b"\0" + text[i:]
    return _replace_value(rng, text, b'"x\\0y"')


def _non_utf8(rng: random.Random, text: bytes) -> bytes:
    i = rng.randrange(len(text) + 1)
    return text[:i] + bytes(rng.randrange(0x80, 0x100) for _ in range(rng.randint(1, 4))) + text[i:]


def _wrong_type(rng: random.Random, text: bytes) -> bytes:
    return _replace_value(rng, text, rng.choice(WRONG_TYPES))


def _special(rng: random.Random, text: bytes) -> bytes:
    lines = text.split(b"\n")
    lines.insert(rng.randrange(len(lines) + 1), rng.choice(SPECIAL_LINES))
    return b"\n".join(lines)


def _indent(rng: random.Random, text: bytes) -> bytes:
    lines = text.split(b"\n")
    i = rng.randrange(len(lines))
    lines[i] = b" " * rng.choice([1, 2, 3, 8]) + lines[i] if rng.random() < 0.5 else lines[i].lstrip()
    return b"\n".join(lines)


MUTATORS = (_flip, _truncate, _duplicate_line, _delete_line, _nest, _number, _alias, _nul, _non_utf8, _wrong_type,
            _special, _indent)  # fmt: skip


def mutant(index: int) -> bytes:
    """Mutant number ``index``: the same bytes on every run (seeded by the index)."""
    rng = random.Random(SEED * 100003 + index)
    text = SOURCES[index % len(SOURCES)].read_bytes()
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        text = rng.choice(MUTATORS)(rng, text)
    return text


def _mutant_path(folder: Path) -> Path:
    """``folder``/realistic/m.yaml, with the shipped scenarios beside it so ``base: ../case1.yaml`` resolves."""
    (folder / "realistic").mkdir(parents=True, exist_ok=True)
    for source in SCENARIOS.glob("*.yaml"):
        shutil.copy(source, folder / source.name)
    return folder / "realistic" / "m.yaml"


def _fuzz_chunk(folder: str, indices: list[int]) -> list[tuple[int, str, list[str]]]:
    """Load each mutant with both loaders: (index, 'ok' | 'config' | what went wrong, problems)."""
    path = _mutant_path(Path(folder) / f"w{os.getpid()}")
    results = []
    for index in indices:
        path.write_bytes(mutant(index))
        for loader in (load_scenario, load_controller_params):
            try:
                problems = outcome(loader, path)
            except BaseException as exc:  # the finding: report it, with the mutant's number
                results.append((index, f"{loader.__name__} raised {type(exc).__name__}: {exc!s:.200}", []))
                continue
            results.append((index, "ok" if problems is None else "config", problems or []))
    return results


@pytest.mark.slow
def test_mutated_scenario_files_load_or_fail_in_one_short_line(short_tmp: Path) -> None:
    """Thousands of mutants, on two processes (the loader is pure Python: ~3 ms a file)."""
    chunks = [list(range(start, MUTANTS, 8)) for start in range(8)]
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("fork")) as pool:
        results = [r for chunk in pool.map(_fuzz_chunk, [str(short_tmp)] * len(chunks), chunks) for r in chunk]
    crashes = [(i, what) for i, what, _ in results if what not in ("ok", "config")]
    assert not crashes, crashes[:5]
    for index, what, problems in results:
        if what == "config":
            try:
                assert_short_lines(problems)
            except AssertionError as exc:
                raise AssertionError(f"mutant {index}: {exc}") from None
    by_loader = Counter((n % 2, what) for n, (_, what, _) in enumerate(results))
    print(f"\nfuzz: {MUTANTS} mutants x 2 loaders: {dict(by_loader)} ((0 = load_scenario, 1 = controller))")
    # Both outcomes occur, or the mutator is broken (all rejected) or toothless (all accepted).
    assert by_loader[(0, "ok")] > MUTANTS // 20 and by_loader[(0, "config")] > MUTANTS // 2


def _console(name: str) -> str:
    path = shutil.which(name) or str(Path(sys.executable).parent / name)
    assert Path(path).exists(), f"console script {name} is not installed: pip install -e . first"
    return path


CLI_SAMPLE = 16


@pytest.mark.slow
def test_mutated_scenario_files_through_the_real_command_line(short_tmp: Path) -> None:
    """A sample of mutants (half that load, half that do not) through ``etcs-hil simulate``, as processes."""
    path = _mutant_path(short_tmp / "load")
    loads: list[int] = []
    fails: list[int] = []
    index = 0
    while len(loads) + len(fails) < CLI_SAMPLE and index < MUTANTS:
        path.write_bytes(mutant(index))
        ok = outcome(load_scenario, path) is None and outcome(load_controller_params, path) is None
        pile = loads if ok else fails
        if len(pile) < CLI_SAMPLE // 2:
            pile.append(index)
        index += 1
    codes: Counter[int] = Counter()
    sample = loads + fails
    for batch in range(0, len(sample), 2):  # two at a time: a 2-core machine
        running = []
        for i in sample[batch : batch + 2]:
            file = _mutant_path(short_tmp / f"cli{i}")
            file.write_bytes(mutant(i))
            cmd = [_console("etcs-hil"), "simulate", str(file), "--duration", "0.01", "--out", str(short_tmp / f"o{i}"),
                   "--no-plot", "--quiet"]  # fmt: skip
            running.append((i, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        for i, child in running:
            try:
                _, err = child.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                child.kill()
                pytest.fail(f"mutant {i} hangs the command line")
            codes[child.returncode] += 1
            assert "Traceback" not in err, (i, err[-2000:])
            if child.returncode == 0:
                assert err == "", (i, err)
            else:
                assert child.returncode == 2, (i, child.returncode, err)
                assert err.startswith("etcs-hil: error: ") and err.count("\n") == 1, (i, err[:500])
    print(f"\nCLI sample: {len(sample)} mutants, exit codes {dict(codes)}")
    assert codes[0] == len(loads) and codes[2] == len(fails)
