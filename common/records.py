"""The log contract, defined once: every MCAP record type as one frozen dataclass.

Design
------
Each record type (run info, truth, diagnostics, command, delivery, event, link events,
link stats, stats) is a frozen dataclass whose fields are declared with :func:`spec`:
the field's JSON kind (:class:`Kind`: number, integer, string, vectors, lists, maps,
nested records), its unit, a description, whether it is *optional* (may be absent: the
record holds None, the JSON leaves the key out) and, for numbers, whether it is
*nullable* (may be non-finite: NaN in the record, null in JSON). From that one
declaration come, per type:

- :meth:`Record.schema`: the JSON Schema written to the MCAP channel (every property
  with its type and a description naming its unit; ``required`` lists what is always
  written; no other property is allowed);
- :meth:`Record.to_json`: the plain values that are written (to MCAP, and over the wire
  for diagnostics): tuples become lists, non-finite floats null. It checks every field
  against its kind in the same pass, so a record the code built itself is validated when
  it is encoded, at no extra cost (a wrong value raises :class:`WireError` naming the
  field);
- :meth:`Record.validate`: a mapping from outside (a wire message, a log record) checked
  field by field, every field, into a record; :class:`WireError` names the field. With
  ``robots`` the robot ids are checked to be in range. ``partial=True`` (the log reader)
  accepts absent fields, which get their kind's *missing* value (NaN, -1, "", empty), and
  ignores unknown keys; the wire (``partial=False``) requires every required field and
  rejects unknown ones;
- :meth:`Record.decode_columns`: :meth:`Record.validate` (``partial=True``) of many
  mappings at once, straight into one :class:`Column` per field (the log reader's fast
  path: C-level checks of whole columns instead of a Python call per value); it gives up
  (None) where a value might not validate, and the reader then validates those mappings
  one by one and takes :meth:`Record.record_columns` of the records that passed: the
  same columns either way;
- :func:`columns`: the reader's typed column decoding, numpy arrays per field of a list
  of records (numbers float64, NaN when null or absent; integers int64, -1 when absent;
  strings; 2-vectors (K, 2)).

``CHANNEL_RECORDS`` maps every schema name to its record type; ``delayfleet.channels``
takes its SCHEMAS from here and keeps the topic names.

Units: seconds since the run's t0 for every ``t``; metres, m/s, m/s^2, J/kg, 1/s;
milliseconds where a name ends in ``_ms``, microseconds ``_us``, nanoseconds of the host
clock ``_ns``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import chain
from operator import is_not, itemgetter
from typing import Any, ClassVar, TypeVar, dataclass_transform

import numpy as np
from numpy.typing import NDArray

from delayfleet.errors import WireError

__all__ = [
    "CHANNEL_RECORDS",
    "FAILURE_STATUSES",
    "ClockOffset",
    "ClocksRecord",
    "Column",
    "CommandRecord",
    "DeliveryRecord",
    "DiagRecord",
    "EdgeErrorsRecord",
    "EventRecord",
    "Kind",
    "LinkEventsRecord",
    "LinkInfo",
    "LinkStat",
    "LinkStatsRecord",
    "PointMap",
    "Record",
    "RunInfoRecord",
    "StatsRecord",
    "TruthRecord",
    "columns",
    "spec",
]

_I64 = 1 << 63
_not_none = partial(is_not, None)
_MAX_LIST = 1 << 20  # no honest list in a record is this long
_MAX_MAP = 4096


# --------------------------------------------------------------------------- columns

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]
_NUMBER_TYPES = frozenset({float, int})
_NULLABLE_NUMBER_TYPES = frozenset({float, int, type(None)})
_SEQ_TYPES = frozenset({list, tuple})


@dataclass(frozen=True)
class Column:
    """One field of K records as arrays (:meth:`Record.decode_columns`).

    Attributes
    ----------
    values: numbers float64 (NaN: null or absent); integers int64 (-1: absent), nullable
        integers float64 (NaN: null); strings str; booleans int8 (1, 0; -1: absent);
        2-vectors (K, 2) float64. Of a list or a map: its entries, those of every record
        one after the other, (M,) or (M, 2).
    lengths: (K,) entries of each record's list or map (0: absent or empty), else None.
    keys: (M,) the robot id of each entry of a map, else None.
    """

    values: NDArray[Any]
    lengths: I64 | None = None
    keys: I64 | None = None


_EMPTY = Column(np.zeros(0))


def _lengths(values: Sequence[Any]) -> I64:
    return np.fromiter(map(len, values), dtype=np.int64, count=len(values))


def _flat(values: Sequence[Any]) -> list[Any]:
    return list(chain.from_iterable(values))


# --------------------------------------------------------------------------- kinds


def _finite(v: float) -> bool:
    return v - v == 0.0  # False for nan and +-inf; faster than math.isfinite


def _num_value(v: Any, nullable: bool) -> float:
    """A Python number from a record or JSON value (None -> NaN if nullable)."""
    if v is None:
        if nullable:
            return math.nan
        raise WireError("expected a number, got null")
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError(f"expected a number, got {type(v).__name__}")
    f = float(v)
    if not nullable and not _finite(f):
        raise WireError("not finite")
    return f


def _int_value(v: Any, lo: int, nullable: bool, robots: int | None, robot: bool) -> int | None:
    if v is None and nullable:
        return None
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise WireError(f"expected an integer, got {type(v).__name__}")
    i = int(v)
    if not lo <= i < _I64:
        raise WireError(f"{i} out of range [{lo}, {_I64 - 1}]")
    if robot and robots is not None and i >= robots:
        raise WireError(f"unknown robot {i} (there are {robots})")
    return i


def _seq(v: Any, what: str, max_len: int = _MAX_LIST) -> Sequence[Any]:
    if not isinstance(v, list | tuple):
        raise WireError(f"expected {what}, got {type(v).__name__}")
    if len(v) > max_len:
        raise WireError(f"{len(v)} entries exceed {max_len}")
    return v


class Kind:
    """The JSON type of one field: its schema, encoder, validator and missing value.

    Subclasses implement :meth:`encode` (record value -> plain JSON value, checking the
    type) and :meth:`decode` (JSON or msgpack value -> record value, checking type,
    shape, finiteness and robot ids).
    """

    json: ClassVar[dict[str, Any]] = {}
    missing: Any = None
    column: str | None = None  # "f64" | "i64" | "str" | "vec2": what :func:`columns` makes

    def __init__(self, *, nullable: bool = False) -> None:
        self.nullable = nullable

    def schema(self) -> dict[str, Any]:
        return dict(self.json)

    def encode(self, v: Any) -> Any:
        return self.decode(v, None)

    def decode(self, v: Any, robots: int | None) -> Any:
        raise NotImplementedError

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        """:meth:`decode` of every value at once, as one column; None when some value may
        not decode (or the kind has no column): the caller decodes them one by one."""
        return None

    def check_column(self, values: Sequence[Any], robots: int | None) -> bool:
        """Whether every value decodes (True only when :meth:`decode_column` would give a
        column); for fields whose column nobody keeps."""
        return self.decode_column(values, robots) is not None

    def record_column(self, values: Sequence[Any]) -> Column:
        """The column of values that :meth:`decode` returned (None: absent)."""
        return Column(np.array(values, dtype=object))


class Number(Kind):
    """A float; nullable: may be non-finite (NaN in the record, null in JSON)."""

    column = "f64"
    missing = math.nan

    def schema(self) -> dict[str, Any]:
        return {"type": ["number", "null"] if self.nullable else "number"}

    def encode(self, v: Any) -> Any:
        if isinstance(v, float):  # the hot path: one check, one subtraction
            if _finite(v):
                return float(v)
            if self.nullable:
                return None
            raise WireError("not finite")
        return _num_value(v, self.nullable)

    def decode(self, v: Any, robots: int | None) -> float:
        return _num_value(v, self.nullable)

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        allowed = _NULLABLE_NUMBER_TYPES if self.nullable else _NUMBER_TYPES
        if not set(map(type, values)) <= allowed:  # bool is not int here: refused, as decode
            return None
        try:
            arr = np.array(values, dtype=np.float64)  # null -> NaN
        except (OverflowError, ValueError, TypeError):
            return None
        if not self.nullable and not np.isfinite(arr).all():
            return None
        return Column(arr)

    def record_column(self, values: Sequence[Any]) -> Column:
        return Column(np.array([math.nan if v is None else v for v in values], dtype=np.float64))


class Integer(Kind):
    """An int >= ``lo``; ``robot``: a robot id (< robots when known); nullable: or None."""

    column = "i64"
    missing = -1

    def __init__(self, *, lo: int = 0, robot: bool = False, nullable: bool = False) -> None:
        super().__init__(nullable=nullable)
        self.lo = lo
        self.robot = robot

    def schema(self) -> dict[str, Any]:
        s: dict[str, Any] = {"type": ["integer", "null"] if self.nullable else "integer"}
        if self.lo > -_I64:
            s["minimum"] = self.lo
        return s

    def encode(self, v: Any) -> Any:
        if type(v) is int and v >= self.lo:
            return v
        return self.decode(v, None)

    def decode(self, v: Any, robots: int | None) -> int | None:
        return _int_value(v, self.lo, self.nullable, robots, self.robot)

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        if self.nullable:  # float64, NaN: null
            return self._nullable_column(values, robots)
        if not set(map(type, values)) <= {int}:
            return None
        try:  # int64 holds [-2^63, 2^63): a Python int beyond raises OverflowError
            ints = np.array(values, dtype=np.int64)
        except OverflowError:
            return None
        if ints.size and not self._in_range(int(ints.min()), int(ints.max()), robots):
            return None
        return Column(ints)

    def _in_range(self, low: float, top: float, robots: int | None) -> bool:
        if low < self.lo or top >= _I64:
            return False
        return not (self.robot and robots is not None and top >= robots)

    def _nullable_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        """As float64 (NaN: null), range checked on the floats: exact for the lower bound
        and robot ids (small), and at 2^63 it only refuses more (a float rounded up to 2^63
        from just below: those are validated one by one)."""
        if not set(map(type, values)) <= {int, type(None)} or abs(self.lo) >= 1 << 53:
            return None
        if None not in values:  # all known: through int64, a third faster than from None
            ints = Integer(lo=self.lo, robot=self.robot).decode_column(values, robots)
            return None if ints is None else Column(ints.values.astype(np.float64))
        try:
            arr = np.array(values, dtype=np.float64)
        except OverflowError:
            return None
        known = arr[~np.isnan(arr)]
        if known.size and not self._in_range(float(known.min()), float(known.max()), robots):
            return None
        return Column(arr)

    def record_column(self, values: Sequence[Any]) -> Column:
        if self.nullable:
            return Column(
                np.array([math.nan if v is None else v for v in values], dtype=np.float64)
            )
        return Column(np.array([-1 if v is None else v for v in values], dtype=np.int64))


class String(Kind):
    """A string of at most ``max_len`` characters."""

    column = "str"
    missing = ""

    def __init__(self, max_len: int = 256) -> None:
        super().__init__()
        self.max_len = max_len

    def schema(self) -> dict[str, Any]:
        return {"type": "string", "maxLength": self.max_len}

    def encode(self, v: Any) -> Any:
        if type(v) is str and len(v) <= self.max_len:
            return v
        return self.decode(v, None)

    def decode(self, v: Any, robots: int | None) -> str:
        if not isinstance(v, str) or len(v) > self.max_len:
            raise WireError(f"expected a string of at most {self.max_len} characters")
        return v

    def check_column(self, values: Sequence[Any], robots: int | None) -> bool:
        return set(map(type, values)) <= {str} and max(map(len, values), default=0) <= self.max_len

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        if not self.check_column(values, robots):
            return None
        return Column(np.array(values, dtype=np.str_))

    def record_column(self, values: Sequence[Any]) -> Column:
        return Column(np.array(["" if v is None else v for v in values], dtype=np.str_))


class Vec2(Kind):
    """[x, y] as a tuple of two floats (nullable: each may be non-finite)."""

    column = "vec2"
    missing = (math.nan, math.nan)

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": Number(nullable=self.nullable).schema(), **_two}

    def encode(self, v: Any) -> Any:
        if type(v) is tuple and len(v) == 2:
            a, b = v
            if isinstance(a, float) and isinstance(b, float) and _finite(a) and _finite(b):
                return [float(a), float(b)]
        return [c if _finite(c) else None for c in self.decode(v, None)]

    def decode(self, v: Any, robots: int | None) -> tuple[float, float]:
        s = _seq(v, "2 numbers", 2)
        if len(s) != 2:
            raise WireError("expected 2 numbers")
        return (_num_value(s[0], self.nullable), _num_value(s[1], self.nullable))

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        if not set(map(type, values)) <= _SEQ_TYPES or not set(map(len, values)) <= {2}:
            return None
        flat = Number(nullable=self.nullable).decode_column(_flat(values), robots)
        return None if flat is None else Column(flat.values.reshape(len(values), 2))

    def record_column(self, values: Sequence[Any]) -> Column:
        pairs = [(math.nan, math.nan) if v is None else v for v in values]
        return Column(np.array(pairs, dtype=np.float64).reshape(len(values), 2))


_two = {"minItems": 2, "maxItems": 2}
_ID = re.compile(r"0|[1-9][0-9]{0,17}")


class ListOf(Kind):
    """A list of one scalar kind, as a tuple."""

    missing = ()

    def __init__(self, item: Kind) -> None:
        super().__init__()
        self.item = item

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": self.item.schema()}

    def encode(self, v: Any) -> Any:
        if (type(v) is tuple or type(v) is list) and not v:  # e.g. no stale neighbour
            return []
        seq = _seq(v, "a list")
        item = self.item
        # fast paths (C-level checks of the whole list) for the long lists of link events
        kinds = set(map(type, seq))
        if isinstance(item, Integer) and kinds <= ({int, type(None)} if item.nullable else {int}):
            if min(filter(_not_none, seq), default=item.lo) >= item.lo:
                return list(seq)
        elif (
            isinstance(item, Number) and kinds <= {float, int} and all(map(math.isfinite, seq))
        ) or (isinstance(item, Boolean) and kinds <= {bool}):
            return list(seq)
        enc = item.encode
        if isinstance(item, Vec2):  # positions, velocities: Vec2.encode's hot path inlined
            pairs: list[Any] = []
            for p in seq:
                if type(p) is tuple and len(p) == 2:
                    a, b = p
                    if type(a) is float and type(b) is float and _finite(a) and _finite(b):
                        pairs.append([a, b])
                        continue
                pairs.append(enc(p))
            return pairs
        return [enc(x) for x in seq]

    def decode(self, v: Any, robots: int | None) -> tuple[Any, ...]:
        dec = self.item.decode
        return tuple(dec(x, robots) for x in _seq(v, "a list"))

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        if not set(map(type, values)) <= _SEQ_TYPES:
            return None
        lengths = _lengths(values)
        if lengths.size and lengths.max() > _MAX_LIST:
            return None
        items = self.item.decode_column(_flat(values), robots)
        return None if items is None else Column(items.values, lengths)

    def record_column(self, values: Sequence[Any]) -> Column:
        present = [() if v is None else v for v in values]
        return Column(self.item.record_column(_flat(present)).values, _lengths(present))


class Boolean(Kind):
    """true | false."""

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}

    def encode(self, v: Any) -> Any:
        if type(v) is bool:
            return v
        return self.decode(v, None)

    def decode(self, v: Any, robots: int | None) -> bool:
        if not isinstance(v, bool | np.bool_):
            raise WireError(f"expected a boolean, got {type(v).__name__}")
        return bool(v)

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        if not set(map(type, values)) <= {bool}:
            return None
        return Column(np.frombuffer(bytes(values), dtype=np.int8))  # 0, 1: 4x np.array

    def record_column(self, values: Sequence[Any]) -> Column:
        return Column(np.array([-1 if v is None else int(v) for v in values], dtype=np.int8))


def _map_column(
    values: Sequence[Any], robots: int | None, item: Kind, keep: bool = True
) -> Column | None:
    """The column of maps {robot id: item} (AgeMap, PointMap), or None (see decode_column):
    every distinct key is checked once, as decode checks each. ``keep=False``: only
    checked, an empty column when every map decodes."""
    if not set(map(type, values)) <= {dict}:
        return None
    lengths = _lengths(values)
    if lengths.size and lengths.max() > _MAX_MAP:
        return None
    names = _flat(values)  # the keys, record after record
    ids: dict[Any, int] = {}
    for k in set(names):
        if not isinstance(k, str) or not _ID.fullmatch(k):
            return None
        j = int(k)
        if robots is not None and j >= robots:
            return None
        ids[k] = j
    entries = list(chain.from_iterable(map(dict.values, values)))
    if not keep:
        return _EMPTY if item.check_column(entries, robots) else None
    got = item.decode_column(entries, robots)
    if got is None:
        return None
    keys = np.fromiter(map(ids.__getitem__, names), dtype=np.int64, count=len(names))
    return Column(got.values, lengths, keys)


def _map_record_column(values: Sequence[Any], item: Kind) -> Column:
    """The column of decoded maps {robot id: item} (None: absent)."""
    present: list[dict[Any, Any]] = [{} if v is None else v for v in values]
    keys = np.fromiter(chain.from_iterable(present), dtype=np.int64)
    got = item.record_column(list(chain.from_iterable(map(dict.values, present))))
    return Column(got.values, _lengths(present), keys)


class AgeMap(Kind):
    """{robot id: ms} (JSON object keys: the ids as decimal strings); finite values."""

    missing: Any = None

    def schema(self) -> dict[str, Any]:
        return {
            "type": "object",
            "propertyNames": {"pattern": "^(0|[1-9][0-9]*)$"},
            "additionalProperties": {"type": "number"},
        }

    def encode(self, v: Any) -> Any:
        if type(v) is dict:  # the hot path (a tick's record): int keys, finite floats
            fast = {}
            for k, ms in v.items():
                if type(k) is not int or k < 0 or type(ms) is not float or not _finite(ms):
                    break
                fast[str(k)] = ms
            else:
                return fast
        if not isinstance(v, Mapping):
            raise WireError(f"expected a map, got {type(v).__name__}")
        out = {}
        for k, ms in v.items():
            if type(k) is not int or k < 0:
                raise WireError(f"key {k!r}: expected a robot id")
            out[str(k)] = _num_value(ms, False)
        return out

    def decode(self, v: Any, robots: int | None) -> dict[int, float]:
        if not isinstance(v, Mapping) or len(v) > _MAX_MAP:
            raise WireError("expected a map {robot id: ms}")
        out: dict[int, float] = {}
        for k, ms in v.items():
            if not isinstance(k, str) or not _ID.fullmatch(k):
                raise WireError(f"key {str(k)[:32]!r}: expected a robot id")
            j = _int_value(int(k), 0, False, robots, True)
            assert j is not None
            try:
                out[j] = _num_value(ms, False)
            except WireError as exc:
                raise WireError(f"[{k}]: {exc}") from None
        return out

    def check_column(self, values: Sequence[Any], robots: int | None) -> bool:
        return _map_column(values, robots, _NUMBER, keep=False) is not None

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        return _map_column(values, robots, _NUMBER)

    def record_column(self, values: Sequence[Any]) -> Column:
        return _map_record_column(values, _NUMBER)


class PointMap(Kind):
    """{robot id: [x, y]} (JSON object keys: the ids as decimal strings); finite values."""

    missing: Any = None

    def schema(self) -> dict[str, Any]:
        return {
            "type": "object",
            "propertyNames": {"pattern": "^(0|[1-9][0-9]*)$"},
            "additionalProperties": Vec2().schema(),
        }

    def encode(self, v: Any) -> Any:
        if type(v) is dict:  # the hot path (a tick's record): int keys, pairs of finite floats
            fast = {}
            for k, p in v.items():
                if type(k) is not int or k < 0 or type(p) is not tuple or len(p) != 2:
                    break
                a, b = p
                if type(a) is not float or type(b) is not float or not (_finite(a) and _finite(b)):
                    break
                fast[str(k)] = [a, b]
            else:
                return fast
        if not isinstance(v, Mapping):
            raise WireError(f"expected a map, got {type(v).__name__}")
        out = {}
        for k, p in v.items():
            if type(k) is not int or k < 0:
                raise WireError(f"key {k!r}: expected a robot id")
            out[str(k)] = list(_VEC2.decode(p, None))
        return out

    def decode(self, v: Any, robots: int | None) -> dict[int, tuple[float, float]]:
        if not isinstance(v, Mapping) or len(v) > _MAX_MAP:
            raise WireError("expected a map {robot id: [x, y]}")
        out: dict[int, tuple[float, float]] = {}
        for k, p in v.items():
            if not isinstance(k, str) or not _ID.fullmatch(k):
                raise WireError(f"key {str(k)[:32]!r}: expected a robot id")
            j = _int_value(int(k), 0, False, robots, True)
            assert j is not None
            try:
                out[j] = _VEC2.decode(p, robots)
            except WireError as exc:
                raise WireError(f"[{k}]: {exc}") from None
        return out

    def check_column(self, values: Sequence[Any], robots: int | None) -> bool:
        return _map_column(values, robots, _VEC2, keep=False) is not None

    def decode_column(self, values: Sequence[Any], robots: int | None) -> Column | None:
        return _map_column(values, robots, _VEC2)

    def record_column(self, values: Sequence[Any]) -> Column:
        return _map_record_column(values, _VEC2)


_VEC2 = Vec2()
_NUMBER = Number()


class Counts(Kind):
    """Counters {name: n}, where ``invalid`` (and any map value) is {topic: n}."""

    missing: Any = None

    def schema(self) -> dict[str, Any]:
        n = {"type": "integer", "minimum": 0}
        return {
            "type": "object",
            "additionalProperties": {"oneOf": [n, {"type": "object", "additionalProperties": n}]},
        }

    def decode(self, v: Any, robots: int | None) -> dict[str, Any]:
        if not isinstance(v, Mapping) or len(v) > _MAX_MAP:
            raise WireError("expected a map of counters")
        out: dict[str, Any] = {}
        for k, n in v.items():
            if not isinstance(k, str):
                raise WireError("expected counter names")
            if isinstance(n, Mapping):
                if len(n) > _MAX_MAP or not all(isinstance(t, str) for t in n):
                    raise WireError(f"{k}: expected a map {{topic: n}}")
                out[k] = {t: _int_value(c, 0, False, None, False) for t, c in n.items()}
            else:
                out[k] = _int_value(n, 0, False, None, False)
        return out


class JsonObject(Kind):
    """Any JSON object (its own contract lives elsewhere: the scenario's)."""

    missing: Any = None

    def schema(self) -> dict[str, Any]:
        return {"type": "object"}

    def decode(self, v: Any, robots: int | None) -> dict[str, Any]:
        if not isinstance(v, Mapping):
            raise WireError(f"expected an object, got {type(v).__name__}")
        return dict(v)


class Nested(Kind):
    """A list of nested records."""

    missing = ()

    def __init__(self, cls: type[Record]) -> None:
        super().__init__()
        self.cls = cls

    def schema(self) -> dict[str, Any]:
        inner = self.cls.schema()
        del inner["title"]
        return {"type": "array", "items": inner}

    def encode(self, v: Any) -> Any:
        return [r.to_json() for r in _seq(v, "a list")]

    def decode(self, v: Any, robots: int | None) -> tuple[Record, ...]:
        return self.decode_partial(v, robots, False)

    def decode_partial(self, v: Any, robots: int | None, partial: bool) -> tuple[Record, ...]:
        out = []
        for k, x in enumerate(_seq(v, "a list")):
            try:
                out.append(self.cls.validate(x, robots, partial=partial))
            except WireError as exc:
                raise WireError(f"[{k}].{exc}") from None
        return tuple(out)


# --------------------------------------------------------------------------- fields


@dataclass(frozen=True)
class FieldSpec:
    """One field of a record: JSON name, kind, unit, description, optional."""

    key: str
    kind: Kind
    unit: str
    doc: str
    optional: bool

    def description(self) -> str:
        return f"{self.doc} [{self.unit}]" if self.unit else self.doc


_REQUIRED: Any = object()


def spec(
    kind: Kind, unit: str = "", doc: str = "", *, key: str | None = None, default: Any = _REQUIRED
) -> Any:
    """Declare a record field: its kind, unit and description; ``key``: its JSON name when
    it is not the attribute's (``from`` is a Python keyword); ``default=None``: the field
    is optional (may be absent; None is left out of the JSON)."""
    optional = default is not _REQUIRED
    if optional and default is not None:
        raise ValueError("an optional field defaults to None")
    meta = {"spec": (kind, unit, doc, key, optional)}
    if optional:
        return dataclasses.field(default=None, metadata=meta)
    return dataclasses.field(metadata=meta)


R = TypeVar("R", bound="Record")


class Record:
    """Base of the record types: derives schema, encoder and validator from the fields."""

    NAME: ClassVar[str]  # the schema name, ``delayfleet.<Type>``
    DESCRIPTION: ClassVar[str]
    _fields: ClassVar[tuple[tuple[str, FieldSpec], ...]]
    _by_key: ClassVar[dict[str, tuple[str, FieldSpec]]]
    _enc: ClassVar[tuple[tuple[str, str, Callable[[Any], Any], bool], ...]]

    @classmethod
    def _setup(cls) -> None:
        specs = []
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            kind, unit, doc, key, optional = f.metadata["spec"]
            specs.append((f.name, FieldSpec(key or f.name, kind, unit, doc, optional)))
        cls._fields = tuple(specs)
        cls._by_key = {s.key: (name, s) for name, s in specs}
        cls._enc = tuple((name, s.key, s.kind.encode, s.optional) for name, s in specs)

    @classmethod
    def fields(cls) -> tuple[FieldSpec, ...]:
        """Every field, in declaration order."""
        return tuple(s for _, s in cls._fields)

    @classmethod
    def schema(cls) -> dict[str, Any]:
        """The JSON Schema (draft 2020-12) of this record type, with units."""
        return {
            "type": "object",
            "title": cls.NAME,
            "description": cls.DESCRIPTION,
            "properties": {
                s.key: {**s.kind.schema(), "description": s.description()} for _, s in cls._fields
            },
            "required": [s.key for _, s in cls._fields if not s.optional],
            "additionalProperties": False,
        }

    def to_json(self) -> dict[str, Any]:
        """Plain JSON values (tuples as lists, non-finite floats as null, optional fields
        that are None left out); raises WireError naming a field of the wrong type."""
        out: dict[str, Any] = {}
        for name, key, enc, optional in self._enc:
            v = getattr(self, name)
            if v is None and optional:
                continue
            try:
                out[key] = enc(v)
            except WireError as exc:
                raise WireError(f"{self.NAME}.{key}: {exc}") from None
        return out

    @classmethod
    def validate(
        cls: type[R], mapping: Any, robots: int | None = None, *, partial: bool = False
    ) -> R:
        """A record from a mapping from outside, every field checked; WireError names the
        field. ``robots``: check robot ids against the fleet size. ``partial``: absent
        fields get their kind's missing value and unknown keys are ignored (the log
        reader); otherwise required fields must be present and nothing else (the wire)."""
        if not isinstance(mapping, Mapping):
            raise WireError(f"{cls.NAME}: expected a map, got {type(mapping).__name__}")
        if not partial:
            for k in mapping:
                if k not in cls._by_key:
                    raise WireError(f"{cls.NAME}: unknown field {str(k)[:64]!r}")
        values: dict[str, Any] = {}
        for name, s in cls._fields:
            if s.key not in mapping:
                if s.optional:
                    values[name] = None
                elif partial:
                    values[name] = s.kind.missing
                else:
                    raise WireError(f"{cls.NAME}.{s.key}: is required")
                continue
            v = mapping[s.key]
            try:
                if v is None and s.optional and not s.kind.nullable:
                    values[name] = None
                elif isinstance(s.kind, Nested):
                    values[name] = s.kind.decode_partial(v, robots, partial)
                else:
                    values[name] = s.kind.decode(v, robots)
            except WireError as exc:
                raise WireError(f"{cls.NAME}.{s.key}: {exc}") from None
        return cls(**values)

    @classmethod
    def decode_columns(
        cls, mappings: Sequence[Any], robots: int | None = None, keep: Collection[str] = ()
    ) -> dict[str, Column] | None:
        """``validate(m, robots, partial=True)`` of every mapping at once, into one column
        per field named in ``keep`` (attribute names; every field is checked): the columns
        :meth:`record_columns` gives of the records; None when some mapping may not
        validate or the mappings do not all have the same keys (validate them one by one
        then). Absent fields get their missing value."""
        k = len(mappings)
        if k == 0 or set(map(type, mappings)) != {dict}:
            return None
        present = _transposed(mappings)
        if present is None:
            return None
        out: dict[str, Column] = {}
        for name, s in cls._fields:
            col = present.get(s.key)
            if col is None or (s.optional and not s.kind.nullable and None in col):
                if col is not None and col.count(None) != k:  # null here, a value there
                    return None
                if name in keep:  # absent from every mapping, or null (None) in every one
                    out[name] = s.kind.record_column([None if s.optional else s.kind.missing] * k)
            elif name in keep:
                got = s.kind.decode_column(col, robots)
                if got is None:
                    return None
                out[name] = got
            elif not s.kind.check_column(col, robots):
                return None
        return out

    @classmethod
    def robot_id_fields(cls) -> frozenset[str]:
        """The attributes whose values are robot ids (one, or a list of them)."""
        kinds = (
            (name, s.kind.item if isinstance(s.kind, ListOf) else s.kind) for name, s in cls._fields
        )
        return frozenset(name for name, k in kinds if isinstance(k, Integer) and k.robot)

    @classmethod
    def record_columns(cls, recs: Sequence[Record], keep: Collection[str]) -> dict[str, Column]:
        """One column per field named in ``keep`` (attribute names) of records of this type."""
        return {
            name: s.kind.record_column([getattr(r, name) for r in recs])
            for name, s in cls._fields
            if name in keep
        }


def _transposed(mappings: Sequence[dict[Any, Any]]) -> dict[Any, tuple[Any, ...]] | None:
    """{key: its value in every mapping} when every mapping has the same keys, else None."""
    keys = list(mappings[0])
    if set(map(len, mappings)) != {len(keys)}:
        return None
    if not keys:
        return {}
    try:  # every mapping has the first one's keys and as many: the same keys
        if len(keys) == 1:
            return {keys[0]: tuple(m[keys[0]] for m in mappings)}
        return dict(zip(keys, zip(*map(itemgetter(*keys), mappings), strict=True), strict=True))
    except KeyError:
        return None


@dataclass_transform(frozen_default=True, field_specifiers=(spec,))
def record(name: str, description: str) -> Callable[[type[R]], type[R]]:
    """Class decorator: a frozen dataclass record named ``delayfleet.<name>``."""

    def wrap(cls: type[R]) -> type[R]:
        cls.NAME = f"delayfleet.{name}"
        cls.DESCRIPTION = description
        dc = dataclass(frozen=True, slots=True)(cls)
        dc._setup()
        return dc

    return wrap


def _num(nullable: bool = False) -> Number:
    return Number(nullable=nullable)


_ROBOT = Integer(robot=True)
_ROBOTS = ListOf(Integer(robot=True))
_T = "seconds since the run's t0"


# --------------------------------------------------------------------------- records


@record(
    "LinkInfo",
    "One directed link as configured: the drawn base delay and the configured mean [ms].",
)
class LinkInfo(Record):
    src: int = spec(_ROBOT, "", "sending robot", key="from")
    dst: int = spec(_ROBOT, "", "receiving robot", key="to")
    base_delay_ms: float = spec(_num(), "ms", "drawn base delay")
    configured_mean_ms: float = spec(_num(), "ms", "configured mean delay")
    jitter: str = spec(String(64), "", "jitter distribution")
    loss: float = spec(_num(), "", "loss probability (0..1)")
    order: str = spec(String(64), "", "ordering policy")


@record(
    "RunInfo",
    "How the log was made: mode (sim | run), version, t0 [ns], the resolved scenario and "
    "the drawn link delays [ms].",
)
class RunInfoRecord(Record):
    t: float = spec(_num(), "s", _T)
    mode: str = spec(String(16), "", "sim | run")
    version: str = spec(String(128), "", "delayfleet version")
    t0_ns: int = spec(Integer(), "ns", "the run's t0 (host clock)")
    scenario: dict[str, Any] = spec(JsonObject(), "", "the resolved scenario")
    links: tuple[LinkInfo, ...] = spec(Nested(LinkInfo), "", "every directed link")
    access: str | None = spec(
        String(32),
        "",
        "fleet runs: authenticated (per-run credentials and access control), authenticated "
        "with tls, or insecure (--insecure: any local user could put messages in the run)",
        default=None,
    )


@record(
    "Truth",
    "Ground truth of every robot at record_hz: positions z [m], velocities x [m/s], "
    "energy H = |x|^2/2 [J/kg], energy_peak = max H since the previous record [J/kg]; "
    "unicycles: z is the axle centre, x its velocity, theta the heading [rad].",
)
class TruthRecord(Record):
    t: float = spec(_num(), "s", _T)
    z: tuple[tuple[float, float], ...] = spec(ListOf(Vec2(nullable=True)), "m", "positions (N x 2)")
    x: tuple[tuple[float, float], ...] = spec(
        ListOf(Vec2(nullable=True)), "m/s", "velocities (N x 2)"
    )
    energy: tuple[float, ...] = spec(ListOf(_num(True)), "J/kg", "H_i at the record (N)")
    energy_peak: tuple[float, ...] = spec(
        ListOf(_num(True)), "J/kg", "max H_i since the previous record (N)"
    )
    theta: tuple[float, ...] | None = spec(
        ListOf(_num(True)), "rad", "unicycles: heading of every robot (N)", default=None
    )


@record(
    "Diagnostics",
    "One control tick of one robot: inputs u_hat, u_t, u [m/s^2], damping sigma and "
    "damping [1/s], budget h and energy [J/kg], filter status, solve time and CPU [us], neighbour "
    "ages [ms]; timing (tick_late_ms, odom_age_ms, prediction_ms [ms], missed_ticks) is 0 "
    "in the simulator (virtual clock).",
)
class DiagRecord(Record):
    t: float = spec(_num(), "s", _T)
    robot: int = spec(_ROBOT, "", "robot id")
    tick: int = spec(Integer(), "", "tick index")
    u_hat: tuple[float, float] = spec(Vec2(nullable=True), "m/s^2", "nominal input")
    u_t: tuple[float, float] = spec(Vec2(nullable=True), "m/s^2", "filtered input")
    sigma: float = spec(_num(True), "1/s", "damping injection of the filter")
    u: tuple[float, float] = spec(Vec2(), "m/s^2", "applied (held) input")
    damping: float = spec(_num(), "1/s", "extra damping applied")
    h: float = spec(_num(True), "J/kg", "passivity budget")
    energy: float = spec(_num(True), "J/kg", "H at the tick")
    constraint: float = spec(_num(True), "", "filter constraint value at the solution")
    status: str = spec(
        String(64),
        "",
        "filter status: inactive | active | fallback_closed_form | infeasible | numerical_failure",
    )
    solver_status: str = spec(String(64), "", "solver status")
    iterations: int = spec(Integer(), "", "solver iterations")
    solve_time_us: float = spec(_num(), "us", "time in the filter")
    neighbours: int = spec(Integer(), "", "neighbours whose data entered u_hat")
    solve_cpu_us: float | None = spec(
        _num(),
        "us",
        "CPU time of the agent's thread in the filter (the time in it less any time off the CPU)",
        default=None,
    )
    neighbour_age_ms: dict[int, float] | None = spec(
        AgeMap(), "ms", "age of each neighbour's newest state {id: ms}", default=None
    )
    stale_neighbours: tuple[int, ...] | None = spec(
        _ROBOTS, "", "neighbours not used (never heard, or timed out)", default=None
    )
    intervention: float | None = spec(
        _num(True), "m/s^2", "|u_t - u_hat|, what the filter changed", default=None
    )
    neighbour_z: dict[int, tuple[float, float]] | None = spec(
        PointMap(),
        "m",
        "where this robot believes each neighbour is: its newest state's position {id: [x, y]}",
        default=None,
    )
    tick_late_ms: float | None = spec(_num(), "ms", "lateness of the tick", default=None)
    missed_ticks: int | None = spec(Integer(), "", "cumulative missed ticks", default=None)
    odom_age_ms: float | None = spec(
        _num(), "ms", "age of the odometry the tick used", default=None
    )
    prediction_ms: float | None = spec(
        _num(), "ms", "state prediction horizon (0: no prediction)", default=None
    )
    v: float | None = spec(_num(), "m/s", "unicycles: commanded forward speed", default=None)
    omega: float | None = spec(_num(), "rad/s", "unicycles: commanded turn rate", default=None)
    saturated: bool | None = spec(
        Boolean(), "", "unicycles: v or omega was clipped to its limit", default=None
    )
    heading_error: float | None = spec(
        _num(True),
        "rad",
        "unicycles: angle between the heading and the virtual velocity (null when |xi| < 1 mm/s)",
        default=None,
    )


FAILURE_STATUSES = ("fallback_closed_form", "infeasible", "numerical_failure")
"""Diagnostics statuses that count as a failure of the filter: the QP fell back or was
infeasible, or the controller's output was not finite (the agent then sent zero input)."""


@record(
    "EdgeErrors",
    "Length error |p_i - p_j| - d_ij of every formation edge [m], p the positions (unicycles: "
    "the points ahead of the axles), from the ground truth, at the scene rate (world.scene_hz).",
)
class EdgeErrorsRecord(Record):
    t: float = spec(_num(), "s", _T)
    src: tuple[int, ...] = spec(_ROBOTS, "", "first robot of each edge (i)", key="i")
    dst: tuple[int, ...] = spec(_ROBOTS, "", "second robot of each edge (j)", key="j")
    error_m: tuple[float, ...] = spec(
        ListOf(_num(True)),
        "m",
        "|p_i - p_j| - d_ij per edge, p the positions (unicycles: the points ahead of the axles, as the analysis); null when not finite",
    )


@record(
    "Command",
    "A command as the world received it: held input u [m/s^2], continuous extra damping "
    "[1/s], age from the sender stamp [ms].",
)
class CommandRecord(Record):
    t: float = spec(_num(), "s", _T)
    robot: int = spec(_ROBOT, "", "robot id")
    tick: int = spec(Integer(), "", "the agent's tick index")
    u: tuple[float, float] = spec(Vec2(), "m/s^2", "input")
    damping: float = spec(_num(), "1/s", "extra damping")
    age_ms: float = spec(_num(), "ms", "sender stamp to receipt by the world")


@record(
    "Delivery",
    "Neighbour messages an agent received since its previous tick: sender ids and delay "
    "from sender stamp to arrival [ms].",
)
class DeliveryRecord(Record):
    t: float = spec(_num(), "s", _T + " (the agent's tick)")
    robot: int = spec(_ROBOT, "", "receiving robot")
    src: tuple[int, ...] = spec(_ROBOTS, "", "sending robot per message", key="from")
    delay_ms: tuple[float, ...] = spec(ListOf(_num()), "ms", "sender stamp to arrival per message")


@record(
    "Event",
    "start, stop, diverged, fault, recovered (fleets also stall, child_exit, unfaithful), "
    "with the robot concerned (or null) and a detail text.",
)
class EventRecord(Record):
    t: float = spec(_num(), "s", _T)
    kind: str = spec(
        String(64),
        "",
        "start | stop | diverged | fault | recovered | stall | child_exit | unfaithful",
    )
    robot: int | None = spec(Integer(robot=True, nullable=True), "", "robot id, or null")
    detail: str = spec(String(4096), "", "what happened")


@record(
    "LinkEvent",
    "A batch of messages through the emulated network, one list entry per message: "
    "sender, receiver, per-link sequence number, sent/scheduled/released stamps [ns] "
    "(null when lost), lost.",
)
class LinkEventsRecord(Record):
    t: float = spec(_num(), "s", _T + " (the first message's sent stamp)")
    shard: int = spec(Integer(), "", "relay shard")
    src: tuple[int, ...] = spec(_ROBOTS, "", "sending robot", key="from")
    dst: tuple[int, ...] = spec(_ROBOTS, "", "receiving robot", key="to")
    seq: tuple[int, ...] = spec(ListOf(Integer()), "", "per-link sequence number")
    sent_ns: tuple[int, ...] = spec(ListOf(Integer()), "ns", "sender stamp")
    scheduled_ns: tuple[int | None, ...] = spec(
        ListOf(Integer(nullable=True)), "ns", "scheduled release (null when lost)"
    )
    released_ns: tuple[int | None, ...] = spec(
        ListOf(Integer(nullable=True)), "ns", "actual release (null when lost)"
    )
    lost: tuple[bool, ...] = spec(ListOf(Boolean()), "", "lost by the link model")


@record(
    "LinkStat",
    "One directed link: configured and base delay, sent, delivered and lost counts, "
    "measured delay [ms] (null when nothing was delivered).",
)
class LinkStat(Record):
    src: int = spec(_ROBOT, "", "sending robot", key="from")
    dst: int = spec(_ROBOT, "", "receiving robot", key="to")
    configured_mean_ms: float = spec(_num(), "ms", "configured mean delay")
    base_delay_ms: float = spec(_num(), "ms", "drawn base delay")
    sent: int = spec(Integer(), "", "messages sent")
    delivered: int = spec(Integer(), "", "messages delivered")
    lost: int = spec(Integer(), "", "messages lost")
    measured_mean_ms: float = spec(_num(True), "ms", "measured mean delay")
    measured_p50_ms: float = spec(_num(True), "ms", "measured median delay")
    measured_p99_ms: float = spec(_num(True), "ms", "measured 99th percentile delay")


@record("LinkStats", "Once at the end, per directed link: delays [ms] and counts.")
class LinkStatsRecord(Record):
    t: float = spec(_num(), "s", _T)
    links: tuple[LinkStat, ...] = spec(Nested(LinkStat), "", "every directed link")


@record(
    "Stats",
    "Cumulative counters of one role: invalid messages per topic, ticks, missed ticks, "
    "late steps, faults, ...",
)
class StatsRecord(Record):
    t: float = spec(_num(), "s", _T)
    role: str = spec(String(64), "", "the role (world, agent/<i>, netem/<k>)")
    counters: dict[str, Any] = spec(
        Counts(), "", "{invalid: {topic: n}, ticks, missed_ticks, late_steps, ...}"
    )


@record(
    "ClockOffset",
    "One role's clock against the launcher's, measured before t0 by a round-trip exchange.",
)
class ClockOffset(Record):
    role: str = spec(String(64), "", "the role (world, agent/<i>, netem/<k>)")
    offset_ms: float = spec(
        _num(), "ms", "role clock - launcher clock, at the probe with the shortest round trip"
    )
    rtt_ms: float = spec(
        _num(), "ms", "that probe's round trip (the offset's uncertainty is half of it)"
    )


@record(
    "Clocks",
    "Every role's clock offset from the launcher's (fleet runs): delays between hosts are "
    "measured from the sender's stamp to the receiver's clock, so an offset adds to them.",
)
class ClocksRecord(Record):
    t: float = spec(_num(), "s", _T)
    roles: tuple[ClockOffset, ...] = spec(Nested(ClockOffset), "", "one entry per role")


CHANNEL_RECORDS: dict[str, type[Record]] = {
    r.NAME: r
    for r in (
        RunInfoRecord,
        TruthRecord,
        DiagRecord,
        EventRecord,
        LinkStatsRecord,
        CommandRecord,
        LinkEventsRecord,
        DeliveryRecord,
        StatsRecord,
        EdgeErrorsRecord,
        ClocksRecord,
    )
}


# --------------------------------------------------------------------------- columns


def columns(cls: type[Record], recs: Sequence[Record]) -> dict[str, NDArray[Any]]:
    """The reader's typed columns of records of one type: per scalar or 2-vector field (by
    attribute name), float64 (NaN: null or absent), int64 (-1: absent), str, or (K, 2)."""
    names = [
        name
        for name, s in cls._fields
        if s.kind.column is not None and not (isinstance(s.kind, Integer) and s.kind.nullable)
    ]
    return {name: c.values for name, c in cls.record_columns(recs, names).items()}
