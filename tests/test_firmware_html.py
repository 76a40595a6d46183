"""The HTML page of a firmware test suite: escaped, linked only inside its folder, and real in a browser.

The unit tests read the page's text. The slow test builds an output folder as ``etcs-hil test``
leaves it (three tests, one with a real figure from ``etcs-hil simulate``), renders its page
in headless Chromium (installing Chromium first where CI runs as root without it), and looks
at the DOM Chromium built and at the screenshot it took: a PNG with the tables and the figures
painted, not a blank page.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hil.firmware.html import render_html, safe_relative, write_html_report
from tests.conftest import ROOT


def _test(name: str = "faults/tps_disagreement", verdict: str = "pass", **extra: Any) -> dict[str, Any]:
    folder = name.replace("/", "-")
    test: dict[str, Any] = {
        "name": name, "scenario": f"/abs/scenarios/{folder}.yaml", "verdict": verdict, "error": None,
        "wall_s": 3.1, "folder": folder,
        "checks": [{"name": "angle_bound", "kind": "check", "passed": True, "gating": True,
                    "message": "the angle bound held", "time_s": None}],
        "files": {"plot": f"{folder}/plot.png", "report": f"{folder}/report.json", "trace": f"{folder}/trace.csv",
                  "bus_log": f"{folder}/bus.log", "ecu_stdout": f"{folder}/ecu.stdout",
                  "ecu_stderr": f"{folder}/ecu.stderr"},
    }  # fmt: skip
    test.update(extra)
    return test


def _summary(*tests: dict[str, Any], **extra: Any) -> dict[str, Any]:
    summary: dict[str, Any] = {
        "suite": "conformance", "started_utc": "2026-12-23T17:40:00+00:00", "wall_s": 81.2,
        "ecu": "python fw.py -i {interface} -c {channel}", "clock": "lockstep", "interface": "udp_multicast",
        "counts": {"passed": 10, "failed": 2, "errors": 1}, "tests": list(tests) or [_test()],
    }  # fmt: skip
    summary.update(extra)
    return summary


def _hrefs(page: str) -> list[str]:
    return re.findall(r'(?:href|src)="([^"]*)"', page)


# --- the text of the page ------------------------------------------------------------------------------------


def test_a_hostile_test_name_and_message_come_out_escaped() -> None:
    hostile = "<script>alert(1)</script>"
    check = {"name": "<b>x</b>", "kind": "check", "passed": False, "gating": True,
             "message": 'stderr said "<img src=x onerror=alert(2)>" & left', "time_s": 0.5}  # fmt: skip
    page = render_html(_summary(_test(hostile, "fail", checks=[check], error="<iframe src=//evil>"),
                                suite="<svg onload=alert(3)>", ecu="fw --x '<a>'"))  # fmt: skip
    assert "<script>alert(1)</script>" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<script" not in page.lower()
    for raw in ("<img src=x", "<iframe", "<svg", "<b>x</b>", "'<a>'"):
        assert raw not in page
    assert "&lt;img src=x onerror=alert(2)&gt;" in page
    assert "&quot;" in page and "&amp; left" in page
    assert "&lt;svg onload=alert(3)&gt;" in page
    # the page's own fence: no script may run even if a string escaped the escaping
    assert "Content-Security-Policy" in page and "default-src 'none'" in page


def test_links_are_relative_and_quoted_and_unsafe_paths_are_text() -> None:
    files = {"plot": "a b/plot#1.png", "report": "/etc/passwd", "trace": "../../secret.csv",
             "bus_log": "javascript:alert(1)", "ecu_stdout": "x/../../y", "ecu_stderr": "C:\\Windows\\x.txt",
             "extra": "ok/d%ta?.txt"}  # fmt: skip
    page = render_html(_summary(_test("t", files=files)))
    hrefs = _hrefs(page)
    assert "a%20b/plot%231.png" in hrefs  # the figure's src and its link
    assert hrefs.count("a%20b/plot%231.png") == 2
    assert "javascript%3Aalert%281%29" in hrefs  # a relative file name, never a scheme
    assert "ok/d%25ta%3F.txt" in hrefs
    for href in hrefs:
        assert not href.startswith("/") and ".." not in href and ":" not in href
        assert not re.match(r"[a-z][a-z0-9+.-]*:", href, re.IGNORECASE), f"{href} has a scheme"
    # shown, not linked
    for shown in ("/etc/passwd", "../../secret.csv", "x/../../y", "C:\\Windows\\x.txt"):
        assert shown in page
        assert f'href="{shown}"' not in page
    assert all(h.startswith("#") or not h.startswith(("/", "\\")) for h in hrefs)


@pytest.mark.parametrize(
    ("path", "expected"),
    [("t/plot.png", "t/plot.png"), ("t x/é.png", "t%20x/%C3%A9.png"), ("/abs", None), ("..", None),
     ("a/../b", None), ("", None), ("  ", None), (None, None), (3, None), ("a\nb", None), ("\\\\host\\share", None),
     ("C:/x", None), ("//host/x", None), ("http://evil/x", "http%3A//evil/x")],
)  # fmt: skip
def test_safe_relative(path: Any, expected: str | None) -> None:
    assert safe_relative(path) == expected


def test_the_header_holds_what_ran_and_the_counts_in_their_colours() -> None:
    page = render_html(_summary())
    for text in ("conformance", "python fw.py -i {interface} -c {channel}", "lockstep", "udp_multicast",
                 "2026-12-23T17:40:00+00:00", "1 min 21.2 s"):  # fmt: skip
        assert text in page
    assert re.search(r'class="count pass"><b>10</b>passed', page)
    assert re.search(r'class="count fail"><b>2</b>failed', page)
    assert re.search(r'class="count error"><b>1</b>error<', page)
    css = page[page.index("<style>") : page.index("</style>")]
    assert re.search(r"--pass: #1a7f37", css) and re.search(r"--fail: #cf222e", css)
    assert re.search(r"--error: #bc4c00", css)
    assert "reference ECU" not in page
    assert "reference ECU" in render_html(_summary(ecu=None))


def test_counts_missing_are_taken_from_the_tests() -> None:
    summary = _summary(_test("a"), _test("b", "fail"), _test("c", "error"), _test("d", "error"))
    del summary["counts"]
    page = render_html(summary)
    assert "<b>1</b>passed" in page and "<b>1</b>failed" in page and "<b>2</b>errors" in page


def test_the_summary_table_links_each_section_and_names_failing_gating_checks_with_their_time() -> None:
    checks = [
        {"name": "angle_bound", "kind": "check", "passed": False, "gating": True, "message": "left", "time_s": 0.412},
        {"name": "limp_home", "kind": "conformance", "passed": False, "gating": True, "message": "no", "time_s": None},
        {"name": "soft_one", "kind": "expectation", "passed": False, "gating": False, "message": "meh", "time_s": 1.0},
        {"name": "fine", "kind": "check", "passed": True, "gating": True, "message": "ok", "time_s": 0.1},
    ]  # fmt: skip
    page = render_html(_summary(_test("faults/a"), _test("faults/b", "fail", checks=checks)))
    table = page[page.index('<table class="summary">') : page.index("</table>")]
    rows = table.split("<tr")[2:]
    assert len(rows) == 2
    anchors = re.findall(r'href="#([^"]+)"', table)
    assert len(anchors) == 2 and len(set(anchors)) == 2
    for anchor in anchors:
        assert f'<section id="{anchor}">' in page
    assert "angle_bound" in rows[1] and "t = 0.412 s" in rows[1]
    assert "limp_home" in rows[1]
    assert "soft_one" not in rows[1] and "fine" not in rows[1]  # not gating / passed: in its section only
    assert "angle_bound" not in rows[0]
    assert 'class="badge fail"' in rows[1] and 'class="badge pass"' in rows[0]
    section = page[page.index(f'<section id="{anchors[1]}">') :]
    for name in ("angle_bound", "limp_home", "soft_one", "fine"):
        assert name in section
    assert "not gating" in section and "expectation" in section and "conformance" in section


def test_two_tests_of_the_same_name_have_two_anchors() -> None:
    page = render_html(_summary(_test("x"), _test("x")))
    ids = re.findall(r'<section id="([^"]+)"', page)
    assert len(ids) == 2 and len(set(ids)) == 2


def test_an_error_test_without_files_or_checks() -> None:
    error = 'the ECU exited with code 3 before it was ready: Traceback...\n  File "fw.py" <oops>'
    test = {"name": "broken", "verdict": "error", "error": error}
    page = render_html(_summary(_test("good"), test))
    assert 'class="badge error"' in page
    assert "the ECU exited with code 3 before it was ready" in page
    assert "&lt;oops&gt;" in page
    assert page.count("<img") == 1  # the good test's figure only
    section = page[page.index("broken</span>") :]
    assert "No check was judged" in section and "<h3>Files</h3>" not in section


def test_every_key_may_be_missing() -> None:
    page = render_html({})
    assert page.startswith("<!DOCTYPE html>") and "The suite ran no test" in page
    bare = render_html({"tests": [{}, {"files": {}}, {"checks": [{}]}, "not a test", {"checks": "nope"}],
                        "counts": None, "wall_s": "n/a"})  # fmt: skip
    assert bare.count("<section") == 4
    assert "(unnamed)" in bare and "unknown" in bare
    odd = render_html(_summary(_test("t", wall_s=float("nan"), checks=[{"time_s": True, "passed": False}])))
    assert "nan s" not in odd and "t = True" not in odd


def test_a_figure_has_alt_text_and_its_width() -> None:
    page = render_html(_summary(_test("faults/tps")))
    img = re.search(r"<img [^>]*>", page)
    assert img is not None
    assert 'alt="Figure of the test faults/tps"' in img.group(0)
    assert 'src="faults-tps/plot.png"' in img.group(0)
    assert re.search(r"figure img \{[^}]*width: 100%;[^}]*max-width: 1100px", page)


def test_the_page_is_self_contained() -> None:
    page = render_html(_summary(_test("a"), _test("b", "fail"), {"name": "c", "verdict": "error"}))
    assert "<script" not in page and "<link" not in page and "@import" not in page
    assert "http://" not in page and "https://" not in page and "url(" not in page


def test_write_replaces_a_planted_link_without_following_it(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    target = tmp_path / "report.html"
    target.symlink_to(victim)
    write_html_report(target, _summary())
    assert victim.read_text() == "keep me"
    assert not target.is_symlink() and target.read_text(encoding="utf-8").startswith("<!DOCTYPE html>")
    assert [p.name for p in tmp_path.iterdir() if ".part" in p.name] == []


# --- in a real browser -----------------------------------------------------------------------------------------

CHROMIUM_NAMES = ("chromium", "chromium-browser")
APT_TIMEOUT_S = 900
BROWSER_TIMEOUT_S = 120


def _find_chromium() -> str | None:
    return next((found for name in CHROMIUM_NAMES if (found := shutil.which(name))), None)


def _chromium() -> str:
    """Chromium's binary; installed through apt where we are root without it, else the test is skipped."""
    found = _find_chromium()
    if found:
        return found
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.skip("chromium is not installed and this is not root with apt-get to install it "
                    "(apt-get install chromium)")  # fmt: skip
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-q", "chromium"]
    done = subprocess.run(install, capture_output=True, text=True, timeout=APT_TIMEOUT_S, env=env, check=False)
    if done.returncode != 0:
        subprocess.run(["apt-get", "update", "-qq"], capture_output=True, timeout=APT_TIMEOUT_S, env=env, check=True)
        done = subprocess.run(install, capture_output=True, text=True, timeout=APT_TIMEOUT_S, env=env, check=False)
    assert done.returncode == 0, f"apt-get install chromium failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    found = _find_chromium()
    assert found, "apt-get installed chromium but no chromium binary is on PATH"
    return found


def _pids_with(marker: str) -> list[int]:
    """Processes whose command line holds ``marker`` (this test's own user-data folder)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            if marker.encode() in (entry / "cmdline").read_bytes():
                pids.append(int(entry.name))
    return pids


def _run_browser(binary: str, profile: Path, *flags: str, url: str) -> subprocess.CompletedProcess[str]:
    """One headless Chromium run in its own session and profile, killed with its whole group when it ends or hangs."""
    command = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
               "--disable-background-networking", "--disable-sync", "--metrics-recording-only",
               "--password-store=basic", f"--user-data-dir={profile}", *flags, url]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, cwd=profile)  # fmt: skip
    try:
        stdout, stderr = process.communicate(timeout=BROWSER_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        pytest.fail(f"chromium did not finish within {BROWSER_TIMEOUT_S} s:\n{stderr[-3000:]}")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def _simulated_test(out: Path, name: str, verdict: str, folder: str) -> dict[str, Any]:
    """A test of the suite whose figure, report and trace are a real ``etcs-hil simulate`` run's."""
    run_folder = out / folder
    done = subprocess.run([sys.executable, "-m", "hil", "simulate", str(ROOT / "scenarios" / "case1.yaml"),
                           "--duration", "0.3", "--out", str(run_folder)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads((run_folder / "report.json").read_text())
    checks = [{"name": key, "kind": "check", "passed": value["passed"], "gating": value["gating"],
               "message": value["message"], "time_s": None} for key, value in report["checks"].items()]  # fmt: skip
    assert checks, "simulate wrote no checks"
    for stream in ("bus.log", "ecu.stdout", "ecu.stderr"):
        (run_folder / stream).write_text(f"{stream} of {name}\n")
    files = {"plot": f"{folder}/plot.png", "report": f"{folder}/report.json", "trace": f"{folder}/trace.csv",
             "bus_log": f"{folder}/bus.log", "ecu_stdout": f"{folder}/ecu.stdout",
             "ecu_stderr": f"{folder}/ecu.stderr"}  # fmt: skip
    return {"name": name, "scenario": str(ROOT / "scenarios" / "case1.yaml"), "verdict": verdict, "error": None,
            "wall_s": 5.2, "folder": folder, "checks": checks, "files": files}  # fmt: skip


def _realistic_summary(out: Path) -> dict[str, Any]:
    passing = _simulated_test(out, "case1/paper_step", "pass", "case1-paper_step")
    failing = _simulated_test(out, "faults/tps_disagreement", "fail", "faults-tps_disagreement")
    long_word = "limp_home_entered_" + "x" * 300
    failing["checks"] += [
        {"name": "limp_home_within_window", "kind": "conformance", "passed": False, "gating": True,
         "message": "the ECU entered limp-home 0.412 s after the TPS disagreement began, the window is 0.250 s; "
                    "it kept commanding the throttle in between " * 3 + long_word, "time_s": 0.412},
        {"name": "dtc_reported", "kind": "expectation", "passed": False, "gating": False,
         "message": "no DTC frame was seen on the bus", "time_s": 1.05},
        {"name": "<script>alert(1)</script>", "kind": "check", "passed": False, "gating": True,
         "message": "<b>not bold</b>", "time_s": 0.2},
    ]  # fmt: skip
    error_folder = out / "faults-ecu_crash"
    error_folder.mkdir()
    stderr = 'Traceback (most recent call last):\n  File "fw.py", line 12, in <module>\nRuntimeError: <no bus>\n'
    (error_folder / "ecu.stderr").write_text(stderr)
    error = {"name": "faults/ecu_crash", "scenario": "/abs/scenarios/ecu_crash.yaml", "verdict": "error",
             "error": "the ECU exited with code 3 before it was ready: " + stderr, "wall_s": 0.8,
             "folder": "faults-ecu_crash", "files": {"ecu_stderr": "faults-ecu_crash/ecu.stderr"}}  # fmt: skip
    return {"suite": "conformance", "started_utc": "2026-12-23T17:40:00+00:00", "wall_s": 81.2,
            "ecu": "python fw.py -i {interface} -c {channel}", "clock": "lockstep", "interface": "udp_multicast",
            "counts": {"passed": 1, "failed": 1, "errors": 1}, "tests": [passing, failing, error]}  # fmt: skip


def _image_stats(path: Path) -> tuple[int, float, float, tuple[int, int]]:
    """Distinct colours, shares of non-white pixels and of rows with ink, and (height, width) of a PNG, decoded."""
    import numpy as np
    from matplotlib import image

    pixels = image.imread(str(path))
    if pixels.dtype != np.uint8:
        pixels = (pixels * 255).round().astype(np.uint8)
    rgb = pixels[..., :3].reshape(-1, 3)
    colours = len(np.unique(rgb.astype(np.uint32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.uint32)))
    ink = (pixels[..., :3] < 245).any(axis=2)
    return colours, float(ink.mean()), float(ink.any(axis=1).mean()), pixels.shape[:2]


@pytest.mark.slow
def test_the_page_in_headless_chromium(tmp_path: Path) -> None:
    binary = _chromium()
    out = tmp_path / "suite"
    out.mkdir()
    summary = _realistic_summary(out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    page = out / "report.html"
    write_html_report(page, summary)
    url = page.as_uri()
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    marker = str(profile)
    started = time.monotonic()
    try:
        dom = _run_browser(binary, profile, "--dump-dom", url=url)
        assert dom.returncode == 0, dom.stderr[-3000:]
        body = dom.stdout
        assert "<table" in body, f"no table in Chromium's DOM:\n{body[:2000]}\n{dom.stderr[-2000:]}"
        summary_rows = re.findall(r"<tr[^>]*>", body[body.index('class="summary"') : body.index("</table>")])
        assert len(summary_rows) == 1 + 3  # the head and one row per test
        assert len(re.findall(r'<table class="checks"', body)) == 2  # the error test has no checks
        imgs = re.findall(r"<img [^>]*>", body)
        assert len(imgs) == 2 and all('alt="Figure of the test' in img for img in imgs)
        assert "<script>alert(1)</script>" not in body and "&lt;script&gt;alert(1)&lt;/script&gt;" in body
        assert "t = 0.412 s" in body

        shot = tmp_path / "shot.png"
        taken = _run_browser(binary, profile, f"--screenshot={shot}", "--window-size=1280,2400", url=url)
        assert taken.returncode == 0 and shot.is_file(), taken.stderr[-3000:]
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        colours, non_white, inked_rows, shape = _image_stats(shot)
        assert shape == (2400, 1280)
        assert colours > 50, f"the screenshot has {colours} colours: a blank page?"
        # a sober page is mostly white between its lines: 3 % of its pixels and half its rows carry ink
        assert non_white > 0.03, f"only {non_white:.1%} of the screenshot's pixels are not white"
        assert inked_rows > 0.5, f"only {inked_rows:.0%} of the screenshot's rows hold anything"
        # the figures were painted: the page's own colours are a handful, matplotlib's curves add many more
        assert colours > 200, f"the screenshot has only {colours} colours: were the figures loaded?"
        if os.environ.get("ETCS_HTML_SHOT"):  # where a reviewer wants to look at the page (e.g. /tmp/report-shot.png)
            shutil.copyfile(shot, os.environ["ETCS_HTML_SHOT"])
    finally:
        deadline = time.monotonic() + 10
        while (left := _pids_with(marker)) and time.monotonic() < deadline:
            for pid in left:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.2)
    assert not _pids_with(marker), "a chromium process of this test survived it"
    assert time.monotonic() - started < 2 * BROWSER_TIMEOUT_S + 15
