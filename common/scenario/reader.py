"""The validating reader: TOML text, ``--set`` overrides, and a table view that collects issues.

:class:`Table` reads one TOML table: each key it is asked for is recorded, each problem
becomes an :class:`~delayfleet.errors.Issue` with its dotted key path, and
:meth:`Table.finish` reports every key that was never asked for as unknown, with the
closest valid key as a suggestion. :meth:`Table.fields` reads every scalar key a section
class declares (:func:`delayfleet.scenario.model.key`), taking type, default and range
from the declaration.
"""

from __future__ import annotations

import datetime
import difflib
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from delayfleet.errors import Issue, ScenarioError
from delayfleet.scenario.model import MISSING, Key, choices, fmt, key_fields

__all__ = [
    "KeyLines",
    "Table",
    "apply_overrides",
    "key_lines",
    "line_of",
    "override_keys",
    "override_source",
    "override_value",
    "read_toml",
    "shown",
    "typename",
    "unknown_key_message",
]


def shown(value: Any) -> str:
    """A value as TOML writes it, for messages about a scenario file: ``[-0.5, "x"]``,
    ``true``, ``{ uniform = [0, 1] }`` (not Python's ``[-0.5, 'x']``, ``True``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):  # a TOML basic string (DEL is a control character there)
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)  # inf, -inf, 1e+300: TOML as well
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(shown(v) for v in value) + "]"
    if isinstance(value, Mapping):
        inner = ", ".join(f"{_toml_key(str(k))} = {shown(v)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    if isinstance(value, datetime.date | datetime.time):  # TOML dates and times
        return value.isoformat()
    return repr(value)


def _toml_key(key: str) -> str:
    """A table key as TOML writes it: bare when it can be, else quoted."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else shown(key)


def typename(value: Any) -> str:
    """The TOML kind of a value, with its article: "a string", "an array"..."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return type(value).__name__


def unknown_key_message(name: str, valid: Sequence[str]) -> str:
    """``unknown key 'x'`` with the closest valid key, or the valid keys if none is close."""
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.6)
    if close:
        return f"unknown key {name!r}; did you mean {close[0]!r}?"
    if valid:
        return f"unknown key {name!r}; valid keys here: {', '.join(valid)}"
    return f"unknown key {name!r}"


class Table:
    """A view of one TOML table that records every key it reads and every issue it finds.

    ``absent``: the table is missing or is no table, which is already reported: every
    issue found in it (a key it would need, a choice it would make) only follows from
    that, and is not reported again; nor is any in a table inside it."""

    def __init__(
        self, data: Mapping[str, Any], path: str, issues: list[Issue], *, absent: bool = False
    ) -> None:
        self.data = data
        self.path = path
        self.issues = issues
        self.absent = absent
        self.seen: list[str] = []

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> None:
        if not self.absent:  # (one missing [run] once read "run.duration_s: is required" too)
            self.issues.append(Issue(self.key(name), message))

    def raw(self, name: str) -> Any:
        if name not in self.seen:
            self.seen.append(name)
        return self.data.get(name, MISSING)

    def has(self, name: str) -> bool:
        return name in self.data

    # ------------------------------------------------------------------ typed reads

    def value(self, name: str, spec: Key, tp: Any, default: Any = MISSING) -> Any:
        """Read one scalar key by its declaration; on any problem: record it, return None.

        ``default`` replaces the declared default (netem link overrides inherit theirs
        from netem.default).
        """
        value = self.raw(name)
        if default is MISSING:
            default = spec.default
        if value is MISSING:
            if default is MISSING:
                self.error(name, "is required")
                return None
            return default
        words = choices(tp)
        if words is not None or tp is str:
            if not isinstance(value, str):
                self.error(name, f"must be a string, got {typename(value)}")
                return None
            if words is not None and value not in words:
                self.error(name, f"must be one of {', '.join(words)}; got {shown(value)}")
                return None
            if spec.pattern and not re.fullmatch(spec.pattern, value):
                self.error(
                    name, f"must use only letters, digits, '_', '-' and '.', got {shown(value)}"
                )
                return None
            return value
        if tp is bool:
            if not isinstance(value, bool):
                self.error(name, f"must be true or false, got {typename(value)}")
                return None
            return value
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.error(name, f"must be an integer, got {typename(value)}")
                return None
            return value if self._in_range(name, spec, value) else None
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.error(name, f"must be a number, got {typename(value)}")
            return None
        v = float(value)
        if not math.isfinite(v):
            self.error(name, f"must be finite, got {v}")
            return None
        return v if self._in_range(name, spec, v) else None

    def _in_range(self, name: str, spec: Key, v: float) -> bool:
        if spec.zero_ok and v == 0:
            return True
        bad = ""
        if spec.lo is not None and (v <= spec.lo if spec.lo_open else v < spec.lo):
            bad = f"must be {'>' if spec.lo_open else '>='} {fmt(spec.lo)}"
        elif spec.hi is not None and v > spec.hi:
            bad = f"must be <= {fmt(spec.hi)}"
        if not bad:
            return True
        # as written: an integer whole (not 1e+20), a float to its 15 digits (not 1e+06)
        got = str(v) if isinstance(v, int) else f"{v:.15g}"
        if spec.zero_ok:
            self.error(name, f"must be {spec.range_text()}, got {got}")
        else:
            self.error(name, f"{bad}, got {got} (allowed: {spec.range_text()})")
        return False

    def fields(self, cls: type, defaults: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Every scalar key ``cls`` declares, read and checked; a bad one maps to None."""
        return {
            name: self.value(name, spec, tp, (defaults or {}).get(name, MISSING))
            for name, spec, tp in key_fields(cls)
        }

    def table(self, name: str, *, required: bool = False) -> Table:
        value = self.raw(name)
        absent = False
        if value is MISSING:
            if required:
                self.error(name, "is required")
                absent = True
            value = {}
        elif not isinstance(value, Mapping):
            self.error(name, f"must be a table, got {typename(value)}")
            value, absent = {}, True
        return Table(value, self.key(name), self.issues, absent=absent or self.absent)

    def finish(self, also_valid: Sequence[str] = ()) -> None:
        """Report every key that was present but never read (unknown keys are errors)."""
        valid = [*self.seen, *(k for k in also_valid if k not in self.seen)]
        for name in self.data:
            if name not in self.seen:
                self.error(name, unknown_key_message(name, valid))


# --------------------------------------------------------------------------- TOML and --set


def read_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text; a syntax error becomes a ScenarioError with the line number."""
    try:
        data: dict[str, Any] = tomllib.loads(text)
        return data
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
        line = int(m.group(1)) if m else None
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg)
        if m:
            reason = f"{reason} (column {m.group(2)})"
        if line is not None and reason.startswith("Invalid value"):
            reason += _bare_word_hint(text.splitlines()[line - 1 : line])
        raise ScenarioError([Issue("", f"TOML syntax error: {reason}", line)], source) from None


def _bare_word_hint(lines: list[str]) -> str:
    """'; strings need quotes: passivity = "dtcbf"' for a line ``passivity = dtcbf``."""
    m = re.fullmatch(
        r"\s*([A-Za-z0-9_.-]+)\s*=\s*([A-Za-z_][A-Za-z0-9_.-]*)\s*(#.*)?", "".join(lines)
    )
    if m is None or m.group(2) in ("true", "false", "inf", "nan"):
        return ""
    if m.group(2) in ("True", "False"):
        return f"; TOML booleans are lower case: {m.group(1)} = {m.group(2).lower()}"
    return f'; strings need quotes: {m.group(1)} = "{m.group(2)}"'


_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


TABLE_ARRAYS = ("netem.link", "netem.event")
"""The scenario's arrays of tables ([[netem.link]], [[netem.event]])."""


def _malformed(text: str, key: str, sep: str, data: Mapping[str, Any]) -> str:
    """The message for an override that is not ``dotted.key=value``; one that picks an
    entry of an array the scenario holds (``netem.link.0.delay_ms``) is told to give the
    whole array (``netem.link[0].delay_ms`` too)."""
    parts = re.sub(r"\[(\d+)\]", r".\1", key).split(".")
    index = next((k for k, p in enumerate(parts) if p.isdigit()), None)
    if sep and index is not None and index > 0 and _DOTTED.fullmatch(".".join(parts[:index])):
        array = ".".join(parts[:index])
        node: Any = data
        for part in parts[:index]:
            node = node.get(part) if isinstance(node, Mapping) else None
        tables = isinstance(node, list) and node and all(isinstance(v, Mapping) for v in node)
        if tables or (node is None and array in TABLE_ARRAYS):
            return (
                f"--set cannot pick entry {parts[index]} of the array of tables {array} "
                f"([[{array}]]): give the whole array, e.g. --set "
                f"'{array}=[{{ ... }}, {{ ... }}]', got {text!r}"
            )
        if isinstance(node, list):
            return (
                f"--set cannot pick entry {parts[index]} of the array {array}: give the whole "
                f"array, e.g. --set '{array}=[...]', got {text!r}"
            )
    return f"--set needs dotted.key=value, got {text!r}"


_TOML_BARE = r"[A-Za-z0-9_-]+"
_TOML_KEY = rf"(?:{_TOML_BARE}|\"[^\"\n]*\"|'[^'\n]*')"
_TOML_DOTTED = rf"{_TOML_KEY}(?:\s*\.\s*{_TOML_KEY})*"
_HEADER = re.compile(rf"\s*(\[\[?)\s*({_TOML_DOTTED})\s*\]\]?\s*(?:#.*)?$")
_ASSIGN = re.compile(rf"\s*({_TOML_DOTTED})\s*=")
# strings and comments, in one left-to-right pass: a "#" in a string is no comment, and a
# quote mark in a comment opens no string
_STRINGS_COMMENTS = re.compile(
    r'"""[\s\S]*?"""' + r"|'''[\s\S]*?'''" + r'|"(?:\\.|[^"\\\n])*"' + r"|'[^'\n]*'|#[^\n]*"
)


def _key_parts(dotted: str) -> list[str]:
    return [k.strip().strip("\"'") for k in re.findall(_TOML_KEY, dotted)]


@dataclass
class KeyLines:
    """Where the keys of a TOML text are written (:func:`key_lines`).

    Attributes
    ----------
    at: dotted key path (arrays of tables by 0-based index, as issues name them:
        ``netem.link[1].delay_ms``) -> its 1-based line; tables by their header's line.
    spanning: keys whose value spans lines (an array written over several): what lies
        inside them has no line of its own here.
    """

    at: dict[str, int]
    spanning: set[str]


def _blanked(m: re.Match[str]) -> str:
    """A string or comment blanked: its newlines kept (lines stay aligned), a string left
    as an empty one."""
    text = m.group(0)
    return "\n" * text.count("\n") + ("" if text.startswith("#") else '""')


def key_lines(text: str) -> KeyLines:
    """Where each key of a TOML text is written. For messages only: a line scanner, not a
    parser; a key it cannot place for sure (inside a value that spans lines, a quoted key
    with a dot, a path written twice) has no line, never a wrong one."""
    at: dict[str, int] = {}
    twice: set[str] = set()
    spanning: set[str] = set()
    table: list[str] | None = []  # None: under a header it cannot place
    counts: dict[str, int] = {}  # array of tables path -> entries so far
    depth = 0  # open brackets/braces of a value that spans lines

    def put(path: str, n: int) -> None:
        if path in at:
            twice.add(path)
        at.setdefault(path, n)

    # the structure is read with strings and comments blanked, the key names from the text
    # itself (a quoted key is a string too); lines end at "\n" only, as TOML's do (not at
    # U+2028 and the like, as splitlines() would have it)
    blank = _STRINGS_COMMENTS.sub(_blanked, text)
    for n, (line, real) in enumerate(zip(blank.split("\n"), text.split("\n"), strict=False), 1):
        line, real = line.rstrip("\r"), real.rstrip("\r")
        if depth > 0:  # inside a value that spans lines
            depth += line.count("[") + line.count("{") - line.count("]") - line.count("}")
            continue
        head = _HEADER.match(line)
        if head is not None:
            named = _HEADER.match(real)
            parts = _key_parts((named or head).group(2))
            if any("." in k or "[" in k for k in parts):
                table = None  # a quoted key with a dot in it: nothing below it is placed
                continue
            name = ".".join(parts)
            if head.group(1) == "[[":
                k = counts.get(name, 0)
                counts[name] = k + 1
                # a sub-table of an earlier array entry keeps that entry's index
                table = [*parts[:-1], f"{parts[-1]}[{k}]"]
            else:
                table = [_indexed(parts, counts)]
            put(".".join(table), n)
            continue
        assign = _ASSIGN.match(line)
        if assign is not None:
            named = _ASSIGN.match(real)
            parts = _key_parts((named or assign).group(1))
            rest = line[assign.end() :]
            depth = rest.count("[") + rest.count("{") - rest.count("]") - rest.count("}")
            if table is None or any("." in k or "[" in k for k in parts):
                continue
            path = ".".join([*table, *parts])
            put(path, n)
            if depth > 0:
                spanning.add(path)
    for path in twice:
        del at[path]
    return KeyLines(at, spanning)


def _indexed(parts: list[str], counts: Mapping[str, int]) -> str:
    """A table header's path, with the index of the array entry it lies in
    (``[netem.link.jitter]`` after the second ``[[netem.link]]``: ``netem.link[1].jitter``)."""
    for cut in range(len(parts) - 1, 0, -1):
        prefix = ".".join(parts[:cut])
        if prefix in counts:
            return f"{prefix}[{counts[prefix] - 1}]." + ".".join(parts[cut:])
    return ".".join(parts)


def line_of(lines: KeyLines, path: str) -> int | None:
    """The line of ``path``, or of the nearest key above it that is written on one line (a
    value in an inline table or a one-line array: ``start.positions[3]`` on the line of
    ``start.positions``); None if that key's value spans lines, or only a table above it
    is written (a key that is missing is on no line)."""
    if path in lines.at:
        return lines.at[path]
    while (cut := max(path.rfind("."), path.rfind("["))) > 0:
        path = path[:cut]
        if path in lines.at:
            if path in lines.spanning or _is_table(lines, path):
                return None
            return lines.at[path]
    return None


def _is_table(lines: KeyLines, path: str) -> bool:
    """True if ``path`` is a table (some written key lies below it)."""
    return any(k.startswith((f"{path}.", f"{path}[")) for k in lines.at)


def override_keys(overrides: Sequence[str]) -> list[tuple[str, str]]:
    """(dotted key, the whole override text) of every well-formed override."""
    out = []
    for text in overrides:
        k, sep, _ = text.partition("=")
        if sep and _DOTTED.fullmatch(k.strip()):
            out.append((k.strip(), text))
    return out


def override_source(labels: Sequence[str]) -> str:
    """The source of an error that overrides caused, from the labels of the overrides it
    names: ``--set`` for ``--set`` ones, else each label (``--grid netem.scale=1,abc``)."""
    names = dict.fromkeys("--set" if b.startswith("--set ") else b for b in labels)
    return " and ".join(names) or "--set"


def override_value(text: str) -> Any:
    """An override's (or a grid value's) text as the scenario reads it: a TOML value,
    else a bare string (``0.5`` -> 0.5, ``qp2`` -> "qp2", ``[0, 1]`` -> [0, 1])."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def apply_overrides(
    data: dict[str, Any], overrides: Sequence[str], labels: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """Apply ``dotted.key=value`` overrides to a raw scenario dict (a deep copy is returned).

    The value is read as a TOML value (``3``, ``2.5``, ``true``, ``[0, 1]``,
    ``{ uniform = [0, 100] }``, ``"text"``); anything that is not valid TOML is taken as a
    bare string (``control.passivity=dtcbf``). Types are then checked by the schema.
    ``labels``: how a message names an override, by its text (default ``--set <text>``).
    """
    out: dict[str, Any] = _deepcopy(data)
    issues: list[Issue] = []
    blamed: list[str] = []
    for text in overrides:
        label = (labels or {}).get(text, f"--set {text}")
        key, sep, value = text.partition("=")
        key = key.strip()
        if not sep or not key or not _DOTTED.fullmatch(key):
            issues.append(Issue(key or text, _malformed(text, key, sep, out)))
            blamed.append(f"--set {text}")
            continue
        parsed = override_value(value)
        parts = key.split(".")
        node: Any = out
        for k, part in enumerate(parts[:-1]):
            nxt = node.get(part) if isinstance(node, dict) else None
            if nxt is None:
                nxt = {}
                node[part] = nxt
            if not isinstance(nxt, dict):
                issues.append(
                    Issue(
                        ".".join(parts[: k + 1]),
                        f"is not a table; cannot set a key inside it ({label})",
                    )
                )
                blamed.append(label)
                break
            node = nxt
        else:
            node[parts[-1]] = parsed
    if issues:
        raise ScenarioError(issues, override_source(blamed))
    return out


def _deepcopy(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _deepcopy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_deepcopy(v) for v in obj]
    return obj
