"""Reading typed fields out of a located YAML mapping, collecting every
problem as ``FILE:LINE:COL: path: expected WHAT, got VALUE``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from .located import LList, LMap, Mark

MISSING = object()
#: A value longer than this is shown shortened after ``got``.
LONG = 200


def describe(value: Any) -> str:
    """How a bad value is shown after ``got``."""
    if value is MISSING:
        return "nothing"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        if len(value) > LONG:
            return f"{value[:LONG // 2]!r}... ({len(value)} characters)"
        return repr(value)
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, int) and len(text := str(value)) > LONG:
        return f"{text[:LONG // 2]}... ({len(text)} digits)"
    return str(value)


class Problems:
    """Collects problems of one file."""

    def __init__(self, source: str) -> None:
        self.source = source
        self._items: list[tuple[int, int, int, str]] = []
        self._warnings: list[tuple[int, int, int, str]] = []

    def add(self, mark: Mark, path: str, expected: str, got: Any) -> None:
        text = f"{self.source}:{mark.line}:{mark.col}: {path}: expected {expected}, got {describe(got)}"
        self._items.append((mark.line, mark.col, len(self._items), text))

    def add_text(self, mark: Mark, path: str, expected: str, got_text: str) -> None:
        text = f"{self.source}:{mark.line}:{mark.col}: {path}: expected {expected}, got {got_text}"
        self._items.append((mark.line, mark.col, len(self._items), text))

    def warn(self, mark: Mark, path: str, expected: str, got: Any) -> None:
        """Not an error (the model loads), but likely to fail when used."""
        text = f"{self.source}:{mark.line}:{mark.col}: warning: {path}: expected {expected}, got {describe(got)}"
        self._warnings.append((mark.line, mark.col, len(self._warnings), text))

    def lines(self) -> list[str]:
        return [item[3] for item in sorted(self._items)]

    def warnings(self) -> list[str]:
        return [item[3] for item in sorted(self._warnings)]

    def __bool__(self) -> bool:
        return bool(self._items)


#: Names listed in a message about an unknown one, at most.
KNOWN_LISTED = 20


def known(names: Iterable[str]) -> str:
    names = sorted(names)
    if len(names) > KNOWN_LISTED:
        return ", ".join(names[:KNOWN_LISTED]) + f", ... ({len(names) - KNOWN_LISTED} more)"
    return ", ".join(names) if names else "none are defined"


@dataclass(frozen=True)
class Check:
    """A value check: ``convert`` returns the value or raises ValueError."""

    expected: str
    convert: Callable[[Any], Any]


def _int(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError
    return value


def _bounded(what: str, cap: float | None) -> Callable[[int | float], int | float]:
    """The upper bound every number has (``cap``): past it the message says
    so, in place of the check's own."""
    def check(value: int | float) -> int | float:
        if cap is not None and value > cap:
            raise ValueError(f"{what} of at most {cap:.15g}")
        return value

    return check


def integer(lo: int | None = None, hi: int | None = None, what: str = "an integer",
            *, cap: int | None = None) -> Check:
    capped = _bounded(what, cap)

    def convert(value: Any) -> int:
        value = _int(value)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ValueError
        return capped(value)

    if lo is not None and hi is not None:
        what = f"{what} in {lo}..{hi}"
    elif lo is not None:
        what = f"{what} >= {lo}"
    return Check(what, convert)


def number(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False,
           open_hi: bool = False, what: str = "a number", cap: float | None = None) -> Check:
    """A finite number in the range; ``cap`` bounds a range open above."""
    capped = _bounded(what, cap)

    def convert(value: Any) -> int | float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError
        if lo is not None and (value < lo or (open_lo and value == lo)):
            raise ValueError
        if hi is not None and (value > hi or (open_hi and value == hi)):
            raise ValueError
        return capped(value)

    if lo is not None and hi is not None:
        left, right = ("(" if open_lo else "["), (")" if open_hi else "]")
        what = f"{what} in {left}{lo:g}, {hi:g}{right}"
    elif lo is not None:
        what = f"{what} {'>' if open_lo else '>='} {lo:g}"
    return Check(what, convert)


def _text(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError
    if "\0" in value:  # the OS refuses it in a name, a path or an argument, and only when used
        raise ValueError("a string without NUL bytes")
    return value


TEXT = Check("a non-empty string", _text)


def _flag(value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError
    return value


FLAG = Check("true or false", _flag)


def _argv(value: Any) -> tuple[str, ...]:
    if value == []:
        raise ValueError("a command as a list of strings (argv, no shell), not an empty one")
    if not isinstance(value, list):
        raise ValueError
    if not all(isinstance(item, str) and item for item in value):
        raise ValueError
    return tuple(value)


ARGV = Check("a command as a list of strings (argv, no shell)", _argv)


def _env(value: Any) -> dict[str, str]:
    if not isinstance(value, dict):
        raise ValueError
    out = {}
    for key, item in value.items():
        if not isinstance(key, str) or not key or "=" in key or isinstance(item, (dict, list)) \
                or item is None or "\0" in key or (isinstance(item, str) and "\0" in item):
            raise ValueError
        out[key] = item if isinstance(item, str) else describe(item)
    return out


ENV = Check("a mapping of variable names to strings", _env)


def _match(value: Any) -> dict[str, Any] | tuple[str, ...]:
    if isinstance(value, dict) and value:
        out = {}
        for key, item in value.items():
            if not isinstance(key, str) or not key or isinstance(item, (dict, list)):
                raise ValueError
            out[key] = item
        return out
    if isinstance(value, list) and value and all(isinstance(v, str) and v for v in value):
        return tuple(value)
    raise ValueError


#: what an event's payload must hold (docs/event-channel.md)
MATCH = Check("a mapping of JSON fields to the values they must have, or a list of the "
              "fields that must be there", _match)


def choice(values: Iterable[str]) -> Check:
    values = list(values)

    def convert(value: Any) -> str:
        if value not in values:
            raise ValueError
        return value

    return Check("one of " + ", ".join(values), convert)


def _names(value: Any) -> tuple[str, ...]:
    if isinstance(value, str) and value:
        return (value,)
    if isinstance(value, list) and all(isinstance(v, str) and v for v in value):
        return tuple(value)
    raise ValueError


NAMES = Check("a name or a list of names", _names)


class Fields:
    """Typed access to one mapping of the document at ``path``."""

    def __init__(self, problems: Problems, mapping: LMap, path: str,
                 allowed: Iterable[str]) -> None:
        self.p, self.m, self.path = problems, mapping, path
        allowed = list(allowed)
        for key, mark in mapping.duplicate_keys:
            problems.add(mark, self.sub(key), "each key once", f"duplicate key {key!r}")
        for key in mapping:
            if key not in allowed:
                problems.add(mapping.key_marks[key], self.sub(key),
                             "one of the keys " + ", ".join(allowed), key)

    def sub(self, key: Any) -> str:
        return f"{self.path}.{key}" if self.path else str(key)

    def mark(self, key: str) -> Mark:
        return self.m.value_marks.get(key, self.m.mark)

    def has(self, key: str) -> bool:
        return key in self.m

    def get(self, key: str, check: Check, default: Any = None, required: bool = False) -> Any:
        if key not in self.m:
            if required:
                self.p.add(self.m.mark, self.sub(key), check.expected, MISSING)
            return default
        value = self.m[key]
        try:
            return check.convert(value)
        except (ValueError, TypeError) as exc:
            expected = exc.args[0] if isinstance(exc, ValueError) and exc.args else check.expected
            self.p.add(self.mark(key), self.sub(key), expected, value)
            return default

    def argv(self, key: str, default: Any = None) -> tuple[str, ...] | None:
        """A command (:data:`ARGV`), an empty or NUL-holding item reported
        where it stands: the OS would refuse it only when the command runs."""
        raw = self.raw(key)
        if isinstance(raw, LList):
            bad = [(i, item, mark) for i, (item, mark) in enumerate(zip(raw, raw.item_marks))
                   if isinstance(item, str) and (not item or "\0" in item)]
            for i, item, mark in bad:
                self.p.add(mark, f"{self.sub(key)}[{i}]", "a non-empty string without NUL bytes", item)
            if bad:
                return default
        return self.get(key, ARGV, default=default)

    def mapping(self, key: str, required: bool = False) -> LMap | None:
        if key not in self.m:
            if required:
                self.p.add(self.m.mark, self.sub(key), "a mapping", MISSING)
            return None
        value = self.m[key]
        if value is None:
            return None
        if not isinstance(value, LMap):
            self.p.add(self.mark(key), self.sub(key), "a mapping", value)
            return None
        return value

    def raw(self, key: str) -> Any:
        return self.m.get(key, MISSING)


def as_map(problems: Problems, value: Any, mark: Mark, path: str, what: str = "a mapping") -> LMap | None:
    if isinstance(value, LMap):
        return value
    problems.add(mark, path, what, value)
    return None


def list_marks(value: Any, fallback: Mark) -> list[Mark]:
    if isinstance(value, LList):
        return value.item_marks
    return []
