"""The validation framework of the cell file: YAML that remembers lines, and value parsers.

Every validation error names the YAML path and line, and all errors are collected before
raising, so a user fixes a broken cell file in one pass: a ``_Section`` reads one mapping and
records what is wrong instead of raising; a parser raises ``_Invalid`` with the part of the
message after "must be".
"""

from __future__ import annotations

import ipaddress
import math
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import yaml


class _LineDict(dict[str, Any]):
    line: int = 0
    key_lines: dict[str, int]


class _LineList(list[Any]):
    line: int = 0
    item_lines: list[int]


# libyaml's scanner and parser where PyYAML was built with it (the bundled cell parses in ~7 ms
# instead of ~50): the same nodes with the same marks, constructed and resolved as below.
_SafeLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _LineLoader(_SafeLoader):  # type: ignore[valid-type,misc]  # a base chosen at import
    """SafeLoader that remembers the line of every mapping key and sequence item."""


def _construct_mapping(loader: _LineLoader, node: yaml.MappingNode) -> _LineDict:
    out = _LineDict()
    out.line = node.start_mark.line + 1
    out.key_lines = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, str):
            key = str(key)
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        out[key] = loader.construct_object(value_node, deep=True)
        out.key_lines[key] = key_node.start_mark.line + 1
    return out


def _construct_sequence(loader: _LineLoader, node: yaml.SequenceNode) -> _LineList:
    out = _LineList(loader.construct_object(n, deep=True) for n in node.value)
    out.line = node.start_mark.line + 1
    out.item_lines = [n.start_mark.line + 1 for n in node.value]
    return out


# YAML 1.1 (PyYAML) reads 2.2e6 as a string; accept the YAML 1.2 float forms users write.
_LineLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)(?:[eE][-+]?[0-9]+)?$"),
    list("-+0123456789."),
)
_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)

T = TypeVar("T")
_MISSING: Any = object()


class _Invalid(Exception):
    """A value failed its check; the message is the part after 'must ...'."""


class _Section:
    """Reads one mapping of the YAML, recording errors instead of raising."""

    def __init__(self, data: Any, path: str, line: int, errors: list[str]) -> None:
        self.path = path
        self.errors = errors
        self.line = line
        self.seen: set[str] = set()
        if isinstance(data, _LineDict):
            self.data: _LineDict = data
        else:
            self.data = _LineDict()
            self.data.key_lines = {}
            if data is not None:
                self.error_here(f"must be a mapping, got {_show(data)}")

    def key_path(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def line_of(self, key: str) -> int:
        return self.data.key_lines.get(key, self.data.line or self.line)

    def error_here(self, message: str) -> None:
        self.errors.append(f"{self.path or '<top>'} (line {self.line}): {message}")

    def error(self, key: str, message: str) -> None:
        self.errors.append(f"{self.key_path(key)} (line {self.line_of(key)}): {message}")

    def get(self, key: str, parse: Callable[[Any], T], default: Any = _MISSING) -> T:
        """The value at key converted by parse; on error, records it and returns default-ish."""
        self.seen.add(key)
        if key not in self.data:
            if default is _MISSING:
                self.errors.append(
                    f"{self.key_path(key)} (line {self.data.line or self.line}): "
                    "is required but missing"
                )
                return None  # type: ignore[return-value]
            return default  # type: ignore[no-any-return]
        try:
            return parse(self.data[key])
        except _Invalid as exc:
            self.error(key, f"must be {exc}, got {_show(self.data[key])}")
            return None  # type: ignore[return-value]

    def section(self, key: str, required: bool = True) -> _Section:
        self.seen.add(key)
        if key not in self.data and required:
            self.errors.append(
                f"{self.key_path(key)} (line {self.data.line or self.line}): "
                "is required but missing"
            )
        return _Section(self.data.get(key), self.key_path(key), self.line_of(key), self.errors)

    def items(self, key: str) -> Iterator[tuple[int, Any, int]]:
        """(index, item, line) of a sequence at key; records an error if it is not one."""
        self.seen.add(key)
        value = self.data.get(key)
        if value is None:
            self.errors.append(
                f"{self.key_path(key)} (line {self.line_of(key)}): is required but missing"
            )
            return
        if not isinstance(value, _LineList):
            self.error(key, f"must be a list, got {_show(value)}")
            return
        for i, item in enumerate(value):
            yield i, item, value.item_lines[i]

    def done(self) -> None:
        for key in self.data:
            if key not in self.seen:
                self.error(key, "unknown key (typo?)")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# --------------------------------------------------------------------------- value parsers


def _float(
    lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False
) -> Callable[[Any], float]:
    def parse(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise _Invalid(_range_text("a finite number", lo, hi, lo_open))
        x = float(v)
        if x < lo or x > hi or (lo_open and x == lo):
            raise _Invalid(_range_text("a number", lo, hi, lo_open))
        return x

    return parse


def _range_text(what: str, lo: float, hi: float, lo_open: bool) -> str:
    if lo == -math.inf and hi == math.inf:
        return what
    if hi == math.inf:
        return f"{what} {'>' if lo_open else '>='} {lo:g}"
    if lo == -math.inf:
        return f"{what} <= {hi:g}"
    return f"{what} in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def _int(lo: int, hi: int) -> Callable[[Any], int]:
    def parse(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise _Invalid(f"an integer in {lo}..{hi}")
        return int(v)

    return parse


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise _Invalid("true or false")
    return v


def _str(v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise _Invalid("a non-empty string")
    return v


def _choice(*options: str) -> Callable[[Any], Any]:
    def parse(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise _Invalid("one of " + ", ".join(repr(o) for o in options))
        return v

    return parse


def _ip(v: Any) -> str:
    try:
        return str(ipaddress.ip_address(v))
    except (ValueError, TypeError):
        raise _Invalid("an IP address such as 192.168.1.20") from None


_ANY_FLOAT = _float()


def _vec(
    n: int, item: Callable[[Any], float] = _ANY_FLOAT, scale: float = 1.0
) -> Callable[[Any], Any]:
    def parse(v: Any) -> tuple[float, ...]:
        if not isinstance(v, list) or len(v) != n:
            raise _Invalid(f"a list of {n} numbers")
        try:
            return tuple(item(x) * scale for x in v)
        except _Invalid as exc:
            raise _Invalid(f"a list of {n} items, each {exc}") from None

    return parse


_DEG = math.pi / 180.0


def _path_in(base: Path) -> Callable[[Any], Path]:
    def parse(v: Any) -> Path:
        if not isinstance(v, str) or not v:
            raise _Invalid("a file path")
        p = Path(v)
        p = p if p.is_absolute() else (base / p)
        if not p.is_file():
            raise _Invalid(f"an existing file (looked for {p})")
        return p

    return parse


def _choice_int(*options: int) -> Callable[[Any], int]:
    def parse(v: Any) -> int:
        if isinstance(v, bool) or v not in options:
            raise _Invalid("one of " + ", ".join(str(o) for o in options))
        return int(v)

    return parse


def _vec_ok(v: Any) -> bool:
    try:
        _vec(3)(v)
        return True
    except _Invalid:
        return False


def _int_list(v: Any) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(
        isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v
    ):
        raise _Invalid("a list of CPU numbers")
    return tuple(v)


def _line_at(data: Any, dotted: str) -> int:
    line = getattr(data, "line", 1)
    for key in dotted.split("."):
        if not isinstance(data, _LineDict) or key not in data:
            break
        line = data.key_lines[key]
        data = data[key]
    return line
