"""YAML into frozen dataclasses, with every broken rule reported at once.

A field declares its rule with :func:`param` (bounds, unit, choices); :func:`build`
walks a ``yaml.safe_load`` mapping against the dataclass, rejects unknown keys, checks
types and ranges, and raises one :class:`ConfigError` naming the file, the dotted key
and the rule for every problem found.

Files are untrusted input: :func:`read_yaml` reads only regular files of at most
:data:`MAX_FILE_BYTES`, refuses nesting deeper than :data:`MAX_DEPTH`, more than
:data:`MAX_NODES` values once aliases are expanded, recursive aliases and duplicate keys,
before anything is constructed; and every message quotes user values through
:func:`shorten`, so an error stays one line of about 200 characters whatever the input.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import stat
import types
import typing
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from etcs_common.errors import ConfigError
from etcs_common.text import QUOTE_CHARS, shorten, shorten_path

T = TypeVar("T")

_RULE = "etcs_rule"

#: A scenario is a few kB; a cap keeps ``base: /dev/zero``-like mistakes from reading gigabytes.
MAX_FILE_BYTES = 1 << 20
#: The deepest real section is 5 levels (plant.realism.sensors.<key>); pyyaml's composer
#: recurses per level, and thousands of levels end in a RecursionError.
MAX_DEPTH = 32
#: Values in a file once aliases are expanded: a real scenario has a few hundred; an alias
#: bomb ("billion laughs") has 10^9 and would hang whatever walks it.
MAX_NODES = 100_000
#: ``base:`` chains (a variant of a variant of ...).
MAX_BASE_DEPTH = 8


@dataclasses.dataclass(frozen=True)
class Rule:
    """Range and meaning of one numeric or string field."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    unit: str = ""
    choices: tuple[str, ...] = ()
    infinite: str = ""  # what +inf means where it is allowed (e.g. "no limit"); "" = finite numbers only
    pattern: str = ""  # a string field's full-match regular expression
    pattern_doc: str = ""  # why (it goes into the error message)

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        low = "(" + _fmt(self.gt) if self.gt is not None else "[" + _fmt(self.ge) if self.ge is not None else "(-inf"
        high = _fmt(self.lt) + ")" if self.lt is not None else _fmt(self.le) + "]" if self.le is not None else "inf)"
        unit = f" {self.unit}" if self.unit else ""
        infinite = f", or .inf ({self.infinite})" if self.infinite else ""
        return f"a number in {low}, {high}{unit}{infinite}"

    def accepts(self, value: float) -> bool:
        if math.isnan(value):
            return False
        if math.isinf(value):  # inf passes an open-ended range, but no physical quantity is infinite
            return bool(self.infinite) and value > 0
        if self.gt is not None and not value > self.gt:
            return False
        if self.ge is not None and not value >= self.ge:
            return False
        if self.lt is not None and not value < self.lt:
            return False
        return not (self.le is not None and not value <= self.le)


def _fmt(x: float | None) -> str:
    return f"{x:g}"


def param(
    default: Any = dataclasses.MISSING,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    unit: str = "",
    choices: tuple[str, ...] = (),
    infinite: str = "",
    pattern: str = "",
    pattern_doc: str = "",
    doc: str = "",
) -> Any:
    """A dataclass field with a validation rule (``doc`` is for readers of the code).

    Numbers must be finite unless ``infinite`` says what +inf means there.
    """
    del doc
    rule = Rule(
        gt=gt, ge=ge, lt=lt, le=le, unit=unit, choices=choices, infinite=infinite, pattern=pattern,
        pattern_doc=pattern_doc,
    )  # fmt: skip
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default; use a tuple")
    return dataclasses.field(default=default, metadata={_RULE: rule})


BASE_KEY = "base"


#: What a YAML input file is called: anything else (``/etc/shadow``, a log) is refused unread.
YAML_SUFFIXES = (".yaml", ".yml")


def read_yaml(path: str | Path, *, kind: str = "YAML", known: Collection[str] = (),
              _seen: tuple[Path, ...] = ()) -> dict[str, Any]:  # fmt: skip
    """Load a YAML mapping (pyyaml's safe loader, within the limits above); any failure is a one-line ConfigError.

    A file may name another with ``base: other.yaml`` (relative to itself): it is loaded
    first and this file's mappings are merged into it key by key (lists and scalars
    replace), so a variant states only what differs.

    ``known``: the top-level keys a file of this ``kind`` may have. Each file of the chain
    that has keys must have one of them: one that has none is not a file of this kind (a
    secrets file named as a ``base:``), and is refused without quoting any of its keys.
    """
    path = Path(path)
    shown = shorten_path(path)
    data = _read_one(path)
    if known and data and not any(isinstance(key, str) and (key in known or key == BASE_KEY) for key in data):
        raise ConfigError([f"{shown}: expected a {kind} file, but none of its top-level keys is one "
                           f"({shorten(', '.join(sorted(known)), 80)})"])  # fmt: skip
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    where = f"{shown}: key '{BASE_KEY}'"
    if not isinstance(base, str) or not base or "\0" in base:
        wanted = "a file name" if not isinstance(base, str) or base else "a file name, not an empty string"
        raise ConfigError([f"{where}: expected {wanted} (without NUL bytes), but got {describe_given(base)}"])
    if len(_seen) >= MAX_BASE_DEPTH:
        raise ConfigError([f"{where}: expected at most {MAX_BASE_DEPTH} files chained by '{BASE_KEY}', but got more"])
    try:
        base_path = (path.parent / base).resolve()
        own = path.resolve()
    except (OSError, RuntimeError, ValueError) as exc:  # a symlink loop, a name the OS refuses
        raise ConfigError([f"{where}: cannot resolve {describe_given(base)} ({exc})"]) from exc
    if base_path in _seen or base_path == own:
        raise ConfigError([f"{where}: {describe_given(base)} includes itself"])
    merged = read_yaml(base_path, kind=kind, known=known, _seen=(*_seen, own))
    return _merge(merged, data)


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_one(path: Path) -> dict[str, Any]:
    shown = shorten_path(path)
    raw = _read_bytes(path, shown)
    if path.suffix.lower() not in YAML_SUFFIXES:  # after the regular-file check: a FIFO or device says so
        raise ConfigError([f"{shown}: expected a YAML file (a name ending in {' or '.join(YAML_SUFFIXES)}), "
                           "but got another name"])  # fmt: skip
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{shown}: not UTF-8 text ({exc.reason} at byte {exc.start})"]) from exc
    try:
        data = _parse(text)
    except yaml.YAMLError as exc:
        raise ConfigError([f"{shown}: invalid YAML{_yaml_problem(exc)}"]) from exc
    except (ValueError, TypeError, OverflowError) as exc:  # a constructor's own error, e.g. a date 2001-13-45
        raise ConfigError([f"{shown}: invalid YAML value ({shorten(str(exc), 60)})"]) from exc
    except RecursionError as exc:  # the limits above should make this unreachable
        raise ConfigError([f"{shown}: invalid YAML: nested too deeply"]) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{shown}: expected a mapping at the top level, but got {_type_name(data)}"])
    return data


def read_bounded(path: str | Path, *, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """An untrusted input file's bytes: a regular file of at most ``max_bytes``, else one ConfigError line.

    The reader of every input file (YAML and DBC alike): never blocks on a FIFO, never reads a device.
    """
    path = Path(path)
    return _read_bytes(path, shorten_path(path), max_bytes)


def _read_bytes(path: Path, shown: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The file's bytes, if it is a regular file within the size cap (never blocks on a FIFO or device)."""
    fd = -1
    try:
        # stat first: merely opening some devices does something; O_NONBLOCK: a FIFO swapped in meanwhile
        info = path.stat()
        if stat.S_ISREG(info.st_mode):
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError([f"{shown}: no such file"]) from None
    except ValueError as exc:  # embedded NUL byte
        raise ConfigError([f"{shown}: expected a file name without NUL bytes"]) from exc
    except OSError as exc:
        raise ConfigError([f"{shown}: cannot read ({exc.strerror})"]) from exc
    if fd < 0:
        raise ConfigError([f"{shown}: expected a regular file, but got {describe_file_kind(info.st_mode)}"])
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError([f"{shown}: expected a regular file, but got {describe_file_kind(info.st_mode)}"])
        # /proc files say size 0 and have content: the read itself is capped too
        raw = f.read(max_bytes + 1) if info.st_size <= max_bytes else b""
    if info.st_size > max_bytes or len(raw) > max_bytes:
        size = f"{info.st_size} bytes" if info.st_size > max_bytes else "more"
        raise ConfigError([f"{shown}: expected a file of at most {max_bytes} bytes, but got {size}"])
    return raw


def describe_file_kind(mode: int) -> str:
    """What a file that is not a regular one is, for an error line: "a FIFO", "a character device", ..."""
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))  # fmt: skip
    return next((name for test, name in kinds if test(mode)), "a special file")


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """' at line L, column C: what pyyaml says', each part shortened (it may quote the file)."""
    if isinstance(exc, yaml.reader.ReaderError):
        char = exc.character if isinstance(exc.character, int) else ord(exc.character)
        return f" at character {exc.position}: unacceptable character #x{char:04x}"
    if not isinstance(exc, yaml.MarkedYAMLError):
        return ": " + shorten(str(exc), 80)
    mark = exc.problem_mark
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = shorten(exc.problem or "invalid YAML", 100)
    if exc.context:
        line = f" (line {exc.context_mark.line + 1})" if exc.context_mark is not None else ""
        problem = f"{shorten(exc.context, 60)}{line}, {problem}"
    return f"{where}: {problem}"


class _LimitError(yaml.MarkedYAMLError):
    """A limit of this loader, reported like pyyaml's own errors (with the line)."""


class _Loader(yaml.SafeLoader):
    """pyyaml's safe loader, refusing nesting deeper than MAX_DEPTH (its composer recurses per level)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def fetch_flow_collection_start(self, TokenClass: Any) -> None:  # noqa: N803 (pyyaml's name)
        # The scanner runs ahead of the composer, and its cost grows with the flow depth: stop it early too.
        if self.flow_level >= MAX_DEPTH:
            raise _LimitError(problem=f"expected at most {MAX_DEPTH} levels of nesting, but got more",
                              problem_mark=self.get_mark())  # fmt: skip
        super().fetch_flow_collection_start(TokenClass)

    def compose_node(self, parent: Node | None, index: Any) -> Node | None:
        if self._depth >= MAX_DEPTH:
            raise _LimitError(problem=f"expected at most {MAX_DEPTH} levels of nesting, but got more",
                              problem_mark=self.peek_event().start_mark)  # fmt: skip
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _parse(text: str) -> Any:
    """safe_load, with the node graph checked (size, depth, cycles, duplicate keys) before construction."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_graph(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _children(node: Node) -> list[Node]:
    if isinstance(node, SequenceNode):
        return list(node.value)
    if isinstance(node, MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _check_graph(root: Node) -> None:
    """Refuse what would hang or crash whatever walks the data, before it exists.

    Aliases make the node graph a DAG (or, pointing into their own anchor, a cycle):
    the expanded size and depth are computed once per node, without recursion.
    """
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[Node, bool]] = [(root, False)]
    while stack:
        node, finished = stack.pop()
        nid = id(node)
        kids = _children(node)
        if finished:
            on_path.discard(nid)
            size[nid] = 1 + sum(size[id(k)] for k in kids)
            depth[nid] = 1 + max((depth[id(k)] for k in kids), default=0)
            if size[nid] > MAX_NODES:
                raise _LimitError(problem=f"expected at most {MAX_NODES} values once aliases are expanded, "
                                  "but got more", problem_mark=node.start_mark)  # fmt: skip
            if depth[nid] > MAX_DEPTH:
                raise _LimitError(problem=f"expected at most {MAX_DEPTH} levels of nesting once aliases are "
                                  "expanded, but got more", problem_mark=node.start_mark)  # fmt: skip
            continue
        if nid in size:
            continue
        on_path.add(nid)
        stack.append((node, True))
        if isinstance(node, MappingNode):
            _check_duplicate_keys(node)
        for kid in kids:
            if id(kid) in on_path:
                raise _LimitError(problem="expected an alias outside the value it names, but got a recursive one",
                                  problem_mark=kid.start_mark)  # fmt: skip
            if id(kid) not in size:
                stack.append((kid, False))


def _check_duplicate_keys(node: MappingNode) -> None:
    """Two equal keys in one mapping: pyyaml keeps the last silently, which hides a mistake."""
    first: dict[tuple[str, str], int] = {}
    for key_node, _ in node.value:
        if not isinstance(key_node, ScalarNode) or key_node.tag == _MERGE_TAG:
            continue
        ident = (key_node.tag, key_node.value)
        line = key_node.start_mark.line + 1
        if ident in first:
            raise _LimitError(problem=f"expected each key once in a mapping, but got '{shorten(key_node.value)}' "
                              f"again (first at line {first[ident]})", problem_mark=key_node.start_mark)  # fmt: skip
        first[ident] = line


def build(cls: type[T], data: Any, *, source: str, key: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; raise ConfigError listing every problem."""
    problems: list[str] = []
    result = _build(cls, data, shorten_path(source), key, problems)
    if problems:
        raise ConfigError(problems)
    return typing.cast(T, result)


def check(problems: list[str], ok: bool, source: str, key: str, message: str) -> None:
    """Record a cross-field rule (``message`` says what was expected and what was found)."""
    if not ok:
        problems.append(f"{source}: key '{key}': {message}")


def describe_given(value: Any) -> str:
    """What the user wrote, for "but got ...": the value itself, shortened (every loader words it so)."""
    if isinstance(value, bool) or value is None or not isinstance(value, (int, float, str)):
        return _type_name(value)
    if isinstance(value, str):
        return f"the string '{shorten(value)}'"
    text = _number_text(value)
    return f"a number {text}" if text.startswith("of ") else f"the number {text}"


def _type_name(value: Any) -> str:
    """What kind of value it is, without quoting it (a whole file can be one string)."""
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return shorten(type(value).__name__)


def _number_text(value: float) -> str:
    if isinstance(value, int) and value.bit_length() > 3 * QUOTE_CHARS:  # str() refuses > 4300 digits
        magnitude, exponent = abs(value), int(math.log10(abs(value)))  # the float log may be one off
        exponent += (10 ** (exponent + 1) <= magnitude) - (10**exponent > magnitude)
        return f"of {exponent + 1} digits"
    return shorten(repr(value))


def _key_text(name: Any) -> str:
    """A mapping key the user wrote, for a dotted key in a message."""
    if isinstance(name, str):
        return shorten(name)
    return _number_text(name) if isinstance(name, (int, float)) and not isinstance(name, bool) else describe_given(name)


def suggest(name: Any, fields: Iterable[str]) -> str:
    """'did you mean ...?' for a typo, else the allowed keys (shortened: some sections have a dozen)."""
    close = difflib.get_close_matches(name, list(fields), n=1) if isinstance(name, str) and len(name) < 100 else []
    if close:
        return f"did you mean '{close[0]}'?"
    return "allowed here: " + shorten(", ".join(sorted(fields)), 80)


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _build(cls: type, data: Any, source: str, key: str, problems: list[str]) -> Any:
    where = f"key '{key}'" if key else "top level"
    start = len(problems)
    if not isinstance(data, Mapping):
        problems.append(f"{source}: {where}: expected a mapping, but got {describe_given(data)}")
        return None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    for name in unknown:
        problems.append(f"{source}: key '{_join(key, _key_text(name))}': unknown key ({suggest(name, fields)})")
    values: dict[str, Any] = {}
    for name, fld in fields.items():
        sub = _join(key, name)
        if name not in data:
            if fld.default is dataclasses.MISSING and fld.default_factory is dataclasses.MISSING:
                problems.append(f"{source}: key '{sub}': required, but missing")
            continue
        rule = fld.metadata.get(_RULE, Rule())
        values[name] = _convert(hints[name], data[name], rule, source, sub, problems)
    if len(problems) > start:
        return None
    try:
        obj = cls(**values)
    except ConfigError as exc:
        problems.extend(exc.problems)
        return None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate(problems, source, key)
    return obj


_INVALID = object()


def _convert(tp: Any, value: Any, rule: Rule, source: str, key: str, problems: list[str]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, rule, source, key, problems)
    if dataclasses.is_dataclass(tp):
        obj = _build(typing.cast(type, tp), value, source, key, problems)
        return _INVALID if obj is None else obj
    if origin is tuple:
        if not isinstance(value, list):
            problems.append(f"{source}: key '{key}': expected a list, but got {describe_given(value)}")
            return _INVALID
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                problems.append(f"{source}: key '{key}': expected a list of {len(args)} items, but got {len(value)}")
                return _INVALID
            item_types = list(args)
        items = [
            _convert(t, v, rule, source, f"{key}[{i}]", problems)
            for i, (t, v) in enumerate(zip(item_types, value, strict=True))
        ]
        return _INVALID if any(i is _INVALID for i in items) else tuple(items)
    if tp is bool:
        if not isinstance(value, bool):
            problems.append(f"{source}: key '{key}': expected true or false, but got {describe_given(value)}")
            return _INVALID
        return value
    if tp is str or origin is typing.Literal:
        choices = tuple(str(a) for a in args) if origin is typing.Literal else rule.choices
        ok = isinstance(value, str) and (not choices or value in choices)
        if ok and rule.pattern and not re.fullmatch(rule.pattern, value):
            ok = False
        if not ok:
            wanted = "one of " + ", ".join(repr(c) for c in choices) if choices else "a string"
            if rule.pattern:
                wanted += f" matching {rule.pattern}" + (f" ({rule.pattern_doc})" if rule.pattern_doc else "")
            problems.append(f"{source}: key '{key}': expected {wanted}, but got {describe_given(value)}")
            return _INVALID
        return value
    if tp in (float, int):
        ok_type = isinstance(value, (int, float)) and not isinstance(value, bool)
        if tp is int and not (isinstance(value, int) and not isinstance(value, bool)):
            ok_type = False
        spelled_inf = isinstance(value, str) and value.strip().lower() in ("inf", ".inf", "+inf")
        if spelled_inf and tp is float and rule.infinite:
            value, ok_type = math.inf, True
        if not ok_type or not rule.accepts(_as_float(value)):
            kind = "an integer" if tp is int else "a number"
            wanted = rule.describe().replace("a number", kind, 1) if rule != Rule() else kind
            problems.append(f"{source}: key '{key}': expected {wanted}, but got {describe_given(value)}")
            return _INVALID
        return tp(value)
    raise TypeError(f"unsupported config field type {tp!r} at {key}")


def _as_float(value: float) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer of hundreds of digits: out of every range
        return math.nan
