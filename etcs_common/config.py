"""YAML into frozen dataclasses, with every broken rule reported at once.

A field declares its rule with :func:`param` (bounds, unit, choices); :func:`build`
walks a ``yaml.safe_load`` mapping against the dataclass, rejects unknown keys, checks
types and ranges, and raises one :class:`ConfigError` naming the file, the dotted key
and the rule for every problem found.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from etcs_common.errors import ConfigError

T = TypeVar("T")

_RULE = "etcs_rule"


@dataclasses.dataclass(frozen=True)
class Rule:
    """Range and meaning of one numeric or string field."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    unit: str = ""
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        low = "(" + _fmt(self.gt) if self.gt is not None else "[" + _fmt(self.ge) if self.ge is not None else "(-inf"
        high = _fmt(self.lt) + ")" if self.lt is not None else _fmt(self.le) + "]" if self.le is not None else "inf)"
        unit = f" {self.unit}" if self.unit else ""
        return f"a number in {low}, {high}{unit}"

    def accepts(self, value: float) -> bool:
        if math.isnan(value):
            return False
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
    doc: str = "",
) -> Any:
    """A dataclass field with a validation rule (``doc`` is for readers of the code)."""
    del doc
    rule = Rule(gt=gt, ge=ge, lt=lt, le=le, unit=unit, choices=choices)
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default; use a tuple")
    return dataclasses.field(default=default, metadata={_RULE: rule})


BASE_KEY = "base"


def read_yaml(path: str | Path, *, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Load a YAML mapping with ``safe_load``; any failure is a one-line ConfigError.

    A file may name another with ``base: other.yaml`` (relative to itself): it is loaded
    first and this file's mappings are merged into it key by key (lists and scalars
    replace), so a variant states only what differs.
    """
    path = Path(path)
    data = _read_one(path)
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError([f"{path}: key '{BASE_KEY}': expected a file name, but got {_kind(base)}"])
    base_path = (path.parent / base).resolve()
    if base_path in _seen or base_path == path.resolve():
        raise ConfigError([f"{path}: key '{BASE_KEY}': {base} includes itself"])
    merged = read_yaml(base_path, _seen=(*_seen, path.resolve()))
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
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file"]) from None
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read ({exc.strerror})"]) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})"]) from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError([f"{path}: invalid YAML{where}: {problem}"]) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: expected a mapping at the top level, but got {_kind(data)}"])
    return data


def build(cls: type[T], data: Any, *, source: str, key: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; raise ConfigError listing every problem."""
    problems: list[str] = []
    result = _build(cls, data, source, key, problems)
    if problems:
        raise ConfigError(problems)
    return typing.cast(T, result)


def check(problems: list[str], ok: bool, source: str, key: str, message: str) -> None:
    """Record a cross-field rule (``message`` says what was expected and what was found)."""
    if not ok:
        problems.append(f"{source}: key '{key}': {message}")


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _build(cls: type, data: Any, source: str, key: str, problems: list[str]) -> Any:
    where = f"key '{key}'" if key else "top level"
    start = len(problems)
    if not isinstance(data, Mapping):
        problems.append(f"{source}: {where}: expected a mapping, but got {_kind(data)}")
        return None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    for name in unknown:
        allowed = ", ".join(sorted(fields))
        problems.append(f"{source}: key '{_join(key, str(name))}': unknown key (allowed here: {allowed})")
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
            problems.append(f"{source}: key '{key}': expected a list, but got {_kind(value)}")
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
            problems.append(f"{source}: key '{key}': expected true or false, but got {_kind(value)}")
            return _INVALID
        return value
    if tp is str or origin is typing.Literal:
        choices = tuple(str(a) for a in args) if origin is typing.Literal else rule.choices
        if not isinstance(value, str) or (choices and value not in choices):
            wanted = "one of " + ", ".join(repr(c) for c in choices) if choices else "a string"
            problems.append(f"{source}: key '{key}': expected {wanted}, but got {_kind(value)}")
            return _INVALID
        return value
    if tp in (float, int):
        ok_type = isinstance(value, (int, float)) and not isinstance(value, bool)
        if tp is int and not (isinstance(value, int) and not isinstance(value, bool)):
            ok_type = False
        if isinstance(value, str) and tp is float and value.strip().lower() in ("inf", ".inf", "+inf"):
            value, ok_type = math.inf, True
        if not ok_type or not rule.accepts(float(value)):
            kind = "an integer" if tp is int else "a number"
            wanted = rule.describe().replace("a number", kind, 1) if rule != Rule() else kind
            problems.append(f"{source}: key '{key}': expected {wanted}, but got {_kind(value)}")
            return _INVALID
        return tp(value)
    raise TypeError(f"unsupported config field type {tp!r} at {key}")
