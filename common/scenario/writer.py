"""A small TOML writer for resolved scenarios: arrays inline, one item a line when long.

``tomli_w`` writes every array one element per line, so a formation of six points took
thirty lines of single numbers. This writer keeps an array on one line when it fits
(``points = [[0.0, 0.3], ...]``) and otherwise writes one item (one point, one edge) per
line. Tables one level down (``[run]``, ``[netem.default]``) get headers, arrays of
tables (``[[netem.link]]``) get theirs; anything deeper is an inline table.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["dumps_toml"]

LINE_WIDTH = 88
_BARE = re.compile(r"[A-Za-z0-9_-]+")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """``data`` as TOML text (a mapping of TOML values: no None, no non-finite floats)."""
    lines: list[str] = []
    _table(data, (), lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_header_table(value: Any, depth: int) -> bool:
    # [run], [control]...; [netem.default] (it holds tables of its own); deeper: inline
    if not isinstance(value, Mapping):
        return False
    return depth == 0 or (depth == 1 and any(isinstance(v, Mapping) for v in value.values()))


def _is_table_array(value: Any, depth: int) -> bool:
    return (
        depth <= 1
        and isinstance(value, list)
        and bool(value)
        and all(isinstance(v, Mapping) for v in value)
    )


def _table(data: Mapping[str, Any], path: tuple[str, ...], lines: list[str]) -> None:
    depth = len(path)
    plain = [
        (k, v)
        for k, v in data.items()
        if not _is_header_table(v, depth) and not _is_table_array(v, depth)
    ]
    if path and (plain or not data):
        lines += ["", f"[{_dotted(path)}]"]
    for k, v in plain:
        lines += _assignment(k, v)
    for k, v in data.items():
        if _is_header_table(v, depth):
            _table(v, (*path, k), lines)
        elif _is_table_array(v, depth):
            for entry in v:
                lines += ["", f"[[{_dotted((*path, k))}]]"]
                for k2, v2 in entry.items():
                    lines += _assignment(k2, v2)


def _assignment(k: str, v: Any) -> list[str]:
    head = f"{_key(k)} = "
    one = head + _inline(v)
    if len(one) <= LINE_WIDTH or not isinstance(v, list | tuple):
        return [one]
    if not any(isinstance(item, list | tuple | Mapping) for item in v):  # numbers: rows of 4
        rows = [", ".join(_inline(x) for x in v[k : k + 4]) for k in range(0, len(v), 4)]
        return [f"{head}[", *(f"    {row}," for row in rows), "]"]
    return [f"{head}[", *(f"    {_inline(item)}," for item in v), "]"]


def _inline(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML has no place for {v!r} here")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, Mapping):
        if not v:
            return "{}"
        return "{ " + ", ".join(f"{_key(k)} = {_inline(x)}" for k, x in v.items()) + " }"
    if isinstance(v, Sequence):
        return "[" + ", ".join(_inline(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _key(k: str) -> str:
    return k if _BARE.fullmatch(k) else json.dumps(k, ensure_ascii=False)


def _dotted(path: tuple[str, ...]) -> str:
    return ".".join(_key(p) for p in path)
