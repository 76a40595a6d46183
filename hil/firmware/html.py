"""The HTML page of a firmware test suite (``report.html`` beside ``summary.json``).

One self-contained file: inline CSS, no script, no font, image or style from anywhere else,
so it reads the same offline, from an archive of CI artefacts or a mail attachment. Its
header says what ran (suite, ECU command, clock, interface, start and wall time, the counts);
a table gives one row per test (its verdict and the gating checks that failed, with their
times); a section per test lists every check, shows its figure and links its files.

Everything on the page that comes from the summary is text from the firmware or the user
(a test name, a check's message, the ECU's stderr in an error line) and is HTML-escaped. A
link is a relative path inside the output folder, URL-quoted: a path that is absolute, has a
``..`` part or is not a plain string is shown as text and never becomes an ``href`` or a
``src``. A Content-Security-Policy forbids scripts and outside resources as a second fence.
"""

from __future__ import annotations

import html
import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any
from urllib.parse import quote

from etcs_common.files import write_text

#: The files of a test, in the order they are listed, with the label the page gives them.
FILE_LABELS = {
    "plot": "figure",
    "report": "report",
    "trace": "trace",
    "bus_log": "bus log",
    "ecu_stdout": "ECU stdout",
    "ecu_stderr": "ECU stderr",
}
VERDICTS = ("pass", "fail", "error")
#: Longest error text shown in the summary table (the test's section has all of it).
SUMMARY_ERROR_CHARS = 240

_CSS = """
:root { color-scheme: light; --pass: #1a7f37; --fail: #cf222e; --error: #bc4c00; --muted: #57606a;
        --line: #d0d7de; --soft: #f6f8fa; }
* { box-sizing: border-box; }
body { margin: 0 auto; max-width: 1180px; padding: 24px 28px 48px; color: #1f2328; background: #fff;
       font: 15px/1.45 system-ui, -apple-system, "Segoe UI", "DejaVu Sans", Helvetica, Arial, sans-serif; }
h1 { font-size: 26px; margin: 0 0 12px; }
h2 { font-size: 20px; margin: 36px 0 10px; padding-top: 14px; border-top: 2px solid var(--line); }
h3 { font-size: 16px; margin: 18px 0 6px; }
a { color: #0550ae; }
code, .mono { font-family: ui-monospace, "DejaVu Sans Mono", Menlo, Consolas, monospace; font-size: 13px; }
.wrap, td, dd { overflow-wrap: anywhere; }
td.test { min-width: 18em; }
td.name { min-width: 16em; }
td.kind { min-width: 9em; }
td.message { min-width: 16em; }
dl.meta { display: grid; grid-template-columns: max-content 1fr; gap: 4px 18px; margin: 0 0 14px; }
dl.meta dt { color: var(--muted); }
dl.meta dd { margin: 0; }
.counts { display: flex; flex-wrap: wrap; gap: 10px; margin: 8px 0 4px; }
.count { padding: 6px 14px; border-radius: 6px; font-weight: 600; border: 1px solid var(--line); }
.count b { font-size: 20px; margin-right: 6px; }
.count.pass { color: var(--pass); background: #dafbe1; border-color: #aceebb; }
.count.fail { color: var(--fail); background: #ffebe9; border-color: #ffcecb; }
.count.error { color: var(--error); background: #fff1e5; border-color: #ffd8b5; }
.count.zero { color: var(--muted); background: var(--soft); border-color: var(--line); }
table { border-collapse: collapse; width: 100%; margin: 6px 0 12px; }
th, td { text-align: left; vertical-align: top; padding: 5px 9px; border-bottom: 1px solid var(--line); }
th { background: var(--soft); font-weight: 600; white-space: nowrap; }
tr.failed td { background: #fff8f7; }
td.num, th.num { text-align: right; white-space: nowrap; }
td.nowrap { white-space: nowrap; }
.badge { display: inline-block; min-width: 3.6em; text-align: center; padding: 1px 8px; border-radius: 10px;
         font-size: 12px; font-weight: 700; letter-spacing: .03em; text-transform: uppercase; color: #fff;
         white-space: nowrap; }
.badge.pass { background: var(--pass); }
.badge.fail { background: var(--fail); }
.badge.error { background: var(--error); }
.badge.unknown { background: var(--muted); }
.fails { margin: 0; padding-left: 1.1em; }
.fails li { margin: 0; }
.time { color: var(--muted); white-space: nowrap; }
.muted { color: var(--muted); }
.errorline { color: var(--error); }
pre.error { white-space: pre-wrap; overflow-wrap: anywhere; margin: 8px 0; padding: 10px 12px;
            background: #fff1e5; border-left: 4px solid var(--error); color: #6b2a00; border-radius: 4px;
            font-family: ui-monospace, "DejaVu Sans Mono", Menlo, Consolas, monospace; font-size: 13px; }
figure { margin: 10px 0; }
figure img { display: block; width: 100%; max-width: 1100px; height: auto; border: 1px solid var(--line); }
ul.files { margin: 4px 0; padding-left: 1.2em; columns: 2 280px; }
ul.files li { overflow-wrap: anywhere; }
footer { margin-top: 40px; color: var(--muted); font-size: 13px; }
"""

#: No script, no frame, nothing from elsewhere: the page's own styles and its folder's images only.
_CSP = "default-src 'none'; style-src 'unsafe-inline'; img-src 'self' file:; base-uri 'none'; form-action 'none'"


def esc(value: Any) -> str:
    """Any value of the summary as escaped text (``None`` as an empty string)."""
    return "" if value is None else html.escape(str(value), quote=True)


def _mapping(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


def _number(value: Any) -> float | None:
    """A finite number of the summary, or None (booleans, strings and NaN are not times)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def format_seconds(value: Any) -> str:
    """A duration of the summary as text: ``3.1 s``, ``2 min 01.2 s``; an unknown one as ``—``."""
    number = _number(value)
    if number is None:
        return esc(value) if isinstance(value, str) and value else "—"
    if number >= 60:
        minutes, seconds = divmod(number, 60)
        return f"{int(minutes)} min {seconds:04.1f} s"
    return f"{number:.1f} s" if number >= 1 else f"{number:.3g} s"


def format_time(value: Any) -> str:
    """The time of a check within its run (``t = 0.412 s``), or empty when it is not known."""
    number = _number(value)
    if number is None:
        return f"t = {esc(value)}" if isinstance(value, str) and value else ""
    return f"t = {number:.6g} s"


def safe_relative(path: Any) -> str | None:
    """``path`` as a URL-quoted relative link, or None when it must not be a link.

    A link stays in the report's folder: no absolute path (POSIX or Windows), no ``..``,
    no empty or non-string value, no control character. Quoting leaves only ``/`` as is, so a
    ``javascript:`` or ``http:`` prefix becomes a harmless relative name (``javascript%3A...``).
    """
    if not isinstance(path, str) or not path.strip() or any(ord(char) < 32 or ord(char) == 127 for char in path):
        return None
    posix, windows = PurePosixPath(path), PureWindowsPath(path)
    if posix.is_absolute() or windows.is_absolute() or windows.drive or path.startswith(("/", "\\")):
        return None
    if ".." in posix.parts or ".." in windows.parts:
        return None
    return quote(path, safe="/")


def _link(path: Any, label: str | None = None) -> str:
    """A relative link to ``path``, or the path as plain text (marked) when it may not be linked."""
    href = safe_relative(path)
    text = esc(path if label is None else label)
    if href is None:
        return f'<span class="mono wrap" title="not linked: not a path inside this folder">{esc(path)}</span>'
    return f'<a href="{href}">{text}</a>'


def _name(name: Any) -> str:
    """A test's or check's name, escaped (``(unnamed)`` when it has none)."""
    return esc(name) if name is not None and str(name) else "(unnamed)"


def _badge(verdict: Any) -> str:
    kind = verdict if verdict in VERDICTS else "unknown"
    return f'<span class="badge {kind}">{esc(verdict if verdict is not None else "unknown")}</span>'


def _anchor(index: int, name: Any) -> str:
    """A unique, plain id for a test's section (its position keeps two equal names apart)."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", str(name) if name is not None else "").strip("-")[:60]
    return f"test-{index + 1}" + (f"-{slug}" if slug else "")


def _checks(test: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    checks = test.get("checks")
    if not isinstance(checks, list):
        return []
    return [check for check in checks if isinstance(check, Mapping)]


def _is_gating(check: Mapping[str, Any]) -> bool:
    """A check gates unless it says it does not (a failure of unknown weight is shown, not hidden)."""
    return check.get("gating") is not False


def failing_gating_checks(test: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    return [check for check in _checks(test) if check.get("passed") is False and _is_gating(check)]


def _counts(summary: Mapping[str, Any], tests: list[Mapping[str, Any]]) -> dict[str, Any]:
    """The summary's counts, or, where it has none, the ones its tests make."""
    given = _mapping(summary.get("counts"))
    derived = {
        "passed": sum(test.get("verdict") == "pass" for test in tests),
        "failed": sum(test.get("verdict") == "fail" for test in tests),
        "errors": sum(test.get("verdict") == "error" for test in tests),
    }
    return {key: given.get(key, derived[key]) for key in derived}


def _tests(summary: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    tests = summary.get("tests")
    if not isinstance(tests, list):
        return []
    return [test for test in tests if isinstance(test, Mapping)]


def _header(summary: Mapping[str, Any], tests: list[Mapping[str, Any]]) -> Iterable[str]:
    suite = summary.get("suite")
    ecu = summary.get("ecu")
    yield f'<h1>Firmware test suite <span class="wrap">{esc(suite) if suite is not None else "—"}</span></h1>'
    yield '<dl class="meta">'
    ecu_text = '<span class="muted">reference ECU</span>' if ecu is None else f'<code class="wrap">{esc(ecu)}</code>'
    rows = (
        ("ECU", ecu_text),
        ("clock", esc(summary.get("clock")) or "—"),
        ("interface", esc(summary.get("interface")) or "—"),
        ("started (UTC)", esc(summary.get("started_utc")) or "—"),
        ("wall time", format_seconds(summary.get("wall_s"))),
        ("tests", str(len(tests))),
    )
    for label, value in rows:
        yield f"<dt>{label}</dt><dd>{value}</dd>"
    yield "</dl>"
    counts = _counts(summary, tests)
    yield '<div class="counts">'
    for key, kind in (("passed", "pass"), ("failed", "fail"), ("errors", "error")):
        value = counts[key]
        zero = " zero" if _number(value) == 0 else ""
        label = "error" if key == "errors" and _number(value) == 1 else key
        yield f'<span class="count {kind}{zero}"><b>{esc(value)}</b>{label}</span>'
    yield "</div>"


def _failures_cell(test: Mapping[str, Any]) -> str:
    parts = []
    failing = failing_gating_checks(test)
    if failing:
        items = []
        for check in failing:
            time = format_time(check.get("time_s"))
            items.append(
                f"<li><code>{esc(check.get('name'))}</code>"
                + (f' <span class="time">{time}</span>' if time else "")
                + "</li>"
            )
        parts.append('<ul class="fails">' + "".join(items) + "</ul>")
    error = test.get("error")
    if error:
        text = str(error)
        if len(text) > SUMMARY_ERROR_CHARS:
            text = text[: SUMMARY_ERROR_CHARS - 1] + "…"
        parts.append(f'<span class="errorline">{esc(text)}</span>')
    return "".join(parts) or '<span class="muted">—</span>'


def _summary_table(tests: list[Mapping[str, Any]]) -> Iterable[str]:
    yield '<h2 id="summary">Tests</h2>'
    if not tests:
        yield '<p class="muted">The suite ran no test.</p>'
        return
    yield '<table class="summary">'
    yield (
        '<thead><tr><th class="num">#</th><th>test</th><th>verdict</th><th>failing gating checks</th>'
        '<th class="num">wall time</th></tr></thead><tbody>'
    )
    for index, test in enumerate(tests):
        verdict = test.get("verdict")
        row_class = ' class="failed"' if verdict in ("fail", "error") else ""
        yield (
            f'<tr{row_class}><td class="num">{index + 1}</td>'
            f'<td class="test"><a href="#{_anchor(index, test.get("name"))}">{_name(test.get("name"))}</a></td>'
            f"<td>{_badge(verdict)}</td><td>{_failures_cell(test)}</td>"
            f'<td class="num">{format_seconds(test.get("wall_s"))}</td></tr>'
        )
    yield "</tbody></table>"


def _check_row(check: Mapping[str, Any]) -> str:
    passed = check.get("passed")
    result = ('<span class="badge pass">passed</span>' if passed is True
              else '<span class="badge fail">failed</span>' if passed is False
              else '<span class="badge unknown">unknown</span>')  # fmt: skip
    gating = check.get("gating")
    gating_text = "gating" if gating is True else '<span class="muted">not gating</span>' if gating is False else "—"
    row_class = ' class="failed"' if passed is False else ""
    return (
        f'<tr{row_class}><td class="name"><code>{_name(check.get("name"))}</code></td>'
        f'<td class="kind">{esc(check.get("kind"))}</td><td>{result}</td><td class="nowrap">{gating_text}</td>'
        f'<td class="message">{esc(check.get("message"))}</td>'
        f'<td class="num">{format_time(check.get("time_s"))}</td></tr>'
    )


def _test_section(index: int, test: Mapping[str, Any]) -> Iterable[str]:
    name = test.get("name")
    yield f'<section id="{_anchor(index, name)}">'
    yield (f'<h2>{index + 1}. <span class="wrap">{_name(name)}</span> {_badge(test.get("verdict"))}</h2>')
    yield '<dl class="meta">'
    if test.get("scenario") is not None:
        yield f'<dt>scenario</dt><dd><code class="wrap">{esc(test.get("scenario"))}</code></dd>'
    yield f"<dt>wall time</dt><dd>{format_seconds(test.get('wall_s'))}</dd>"
    if test.get("folder") is not None:
        yield f"<dt>folder</dt><dd>{_link(test.get('folder'))}</dd>"
    yield "</dl>"
    error = test.get("error")
    if error:
        yield f'<pre class="error">{esc(error)}</pre>'
    checks = _checks(test)
    yield "<h3>Checks</h3>"
    if checks:
        yield (
            '<table class="checks"><thead><tr><th>check</th><th>kind</th><th>result</th><th>gating</th>'
            '<th>message</th><th class="num">time</th></tr></thead><tbody>'
        )
        yield from (_check_row(check) for check in checks)
        yield "</tbody></table>"
    else:
        yield '<p class="muted">No check was judged.</p>'
    files = _mapping(test.get("files"))
    plot = files.get("plot")
    plot_href = safe_relative(plot)
    if plot_href is not None:
        alt = f"Figure of the test {name}" if name is not None else "Figure of the test"
        yield f'<figure><img src="{plot_href}" alt="{esc(alt)}"></figure>'
    listed = [key for key in FILE_LABELS if files.get(key) is not None]
    listed += [key for key in files if key not in FILE_LABELS and files.get(key) is not None]
    if listed:
        yield '<h3>Files</h3><ul class="files">'
        for key in listed:
            label = FILE_LABELS.get(key, str(key))
            yield f'<li><span class="muted">{esc(label)}:</span> {_link(files[key])}</li>'
        yield "</ul>"
    yield "</section>"


def render_html(summary: dict[str, Any]) -> str:
    """The page of ``summary`` as one string (see :func:`write_html_report`)."""
    data = _mapping(summary)
    tests = _tests(data)
    suite = data.get("suite")
    title = f"etcs-hil test: {suite}" if suite is not None else "etcs-hil test"
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{_CSP}">',
        '<meta name="referrer" content="no-referrer">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title>",
        f"<style>{_CSS}</style></head><body>",
        "<header>",
        *_header(data, tests),
        "</header><main>",
        *_summary_table(tests),
    ]
    for index, test in enumerate(tests):
        parts.extend(_test_section(index, test))
    parts.append(
        "</main><footer>Written by <code>etcs-hil test</code>; every link is relative to this page's "
        "folder.</footer></body></html>"
    )
    return "\n".join(parts) + "\n"


def write_html_report(path: Path, summary: dict[str, Any]) -> None:
    """Write the page of ``summary`` to ``path`` (a new file renamed into place: a link there is replaced)."""
    write_text(Path(path), render_html(summary))
