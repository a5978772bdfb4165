"""``@value``: an immutable value class for the per-message hot path.

A ``dataclass(frozen=True)`` guards immutability at run time by routing every field of
``__init__`` through ``object.__setattr__``: about 0.15 us per field, so a five-field
message costs 0.9 us to build against 0.25 us for a plain slotted dataclass (measured
with ``timeit`` on this project's machine). The simulator builds some 20 such objects per
control tick (states, releases, commands, filter outputs), which was a tenth of its time.

``@value`` is a slotted dataclass with equality and a field hash, which the type checker
treats as frozen (``dataclass_transform(frozen_default=True)``): assigning a field is a
type error, caught by mypy rather than at run time. ``dataclasses.replace`` works as on
any dataclass. Use it for classes built per message or per tick; keep
``dataclass(frozen=True)`` elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar, dataclass_transform

__all__ = ["value"]

T = TypeVar("T")


@dataclass_transform(frozen_default=True)
def value(cls: type[T]) -> type[T]:
    """Make ``cls`` a slotted dataclass with equality and hashing, frozen for the type
    checker (see the module's docstring)."""
    return dataclass(slots=True, unsafe_hash=True)(cls)
