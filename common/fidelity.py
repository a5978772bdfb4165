"""Is the fleet still the configured one? Thresholds, and a monitor the world runs.

A fleet on a loaded machine can stop being the experiment it was configured as: agents
miss ticks, the relay releases late, messages queue and arrive later than their links
say. A result from such a run answers a different question, so the run says so while it
happens (a ``/events`` record ``unfaithful`` and a warning on the launcher's display) and
the analysis says so afterwards (``fidelity`` in the report). The thresholds are those
the project's benchmark holds a 48-robot fleet to (README, "Benchmarks"):

- missed ticks above :data:`MISSED_PCT_MAX` % of the slots;
- tick lateness p99 above :data:`TICK_LATE_P99_MS_MAX` ms;
- relay release error (released - due) p99 above :data:`RELAY_ERROR_P99_MS_MAX` ms;
- delivered - configured delay p99 above :data:`DELIVERY_EXCESS_P99_MS_MAX` ms, on links
  whose delay is exact (no jitter: there the configured delay is the delay each message
  should have).

:class:`FidelityMonitor` judges windows of :data:`WINDOW_NS` of run time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "DELIVERY_EXCESS_P99_MS_MAX",
    "MISSED_PCT_MAX",
    "RELAY_ERROR_P99_MS_MAX",
    "TICK_LATE_P99_MS_MAX",
    "WARN_EVERY_S",
    "WINDOW_NS",
    "FidelityMonitor",
    "WarningThrottle",
    "breaches",
]

MISSED_PCT_MAX = 0.1  # [%]
TICK_LATE_P99_MS_MAX = 5.0  # [ms]
RELAY_ERROR_P99_MS_MAX = 2.0  # [ms]
DELIVERY_EXCESS_P99_MS_MAX = 5.0  # [ms]
WINDOW_NS = 2_000_000_000  # the monitor's window [ns of run time]


def _p99(values: list[float]) -> float | None:
    return float(np.percentile(values, 99)) if values else None


def breaches(
    missed_pct: float | None,
    tick_late_p99_ms: float | None,
    relay_error_p99_ms: float | None,
    delivery_excess_p99_ms: float | None,
) -> list[str]:
    """What is beyond its threshold, as short texts (empty: faithful). None: not measured."""
    out = []
    if missed_pct is not None and missed_pct > MISSED_PCT_MAX:
        out.append(f"missed {missed_pct:.2f} % of ticks (> {MISSED_PCT_MAX:g} %)")
    if tick_late_p99_ms is not None and tick_late_p99_ms > TICK_LATE_P99_MS_MAX:
        out.append(f"tick lateness p99 {tick_late_p99_ms:.2f} ms (> {TICK_LATE_P99_MS_MAX:g} ms)")
    if relay_error_p99_ms is not None and relay_error_p99_ms > RELAY_ERROR_P99_MS_MAX:
        out.append(
            f"relay release error p99 {relay_error_p99_ms:.2f} ms (> {RELAY_ERROR_P99_MS_MAX:g} ms)"
        )
    if delivery_excess_p99_ms is not None and delivery_excess_p99_ms > DELIVERY_EXCESS_P99_MS_MAX:
        out.append(
            f"delivered - configured delay p99 {delivery_excess_p99_ms:.2f} ms "
            f"(> {DELIVERY_EXCESS_P99_MS_MAX:g} ms)"
        )
    return out


@dataclass
class FidelityMonitor:
    """Collects one window of what the world hears, then judges it (:meth:`due`)."""

    window_ns: int = WINDOW_NS
    next_ns: int | None = None
    ticks: int = 0
    missed: int = 0
    late_ms: list[float] = field(default_factory=list)
    relay_ms: list[float] = field(default_factory=list)
    excess_ms: list[float] = field(default_factory=list)
    _missed_seen: dict[int, int] = field(default_factory=dict)
    unfaithful_windows: int = 0

    def __post_init__(self) -> None:
        # numpy imports numpy.ma on the first percentile (10 to 20 ms): done now, before
        # t0, not in the world's step that judges the first window (every fleet's world
        # stalled some 20 ms at t = 2 s, and its robots' ticks used odometry that old)
        _p99([0.0])

    def tick(self, robot: int, late_ms: float, missed_total: int) -> None:
        """One diagnostics record: its lateness and the robot's cumulative missed ticks."""
        self.ticks += 1
        self.late_ms.append(late_ms)
        self.missed += max(0, missed_total - self._missed_seen.get(robot, 0))
        self._missed_seen[robot] = max(missed_total, self._missed_seen.get(robot, 0))

    def delivery(self, excess_ms: float) -> None:
        """A delivery on an exact link: delivered - configured delay [ms]."""
        self.excess_ms.append(excess_ms)

    def release(self, error_ms: float) -> None:
        """A release by the relay: released - due [ms]."""
        self.relay_ms.append(error_ms)

    def due(self, now_ns: int) -> list[str] | None:
        """At the end of a window (``now_ns``: run clock [ns]): its breaches (empty when
        faithful), and a new window starts; None before the window's end."""
        if self.next_ns is None:
            self.next_ns = now_ns + self.window_ns
            return None
        if now_ns < self.next_ns:
            return None
        slots = self.ticks + self.missed
        found = breaches(
            100 * self.missed / slots if slots else None,
            _p99(self.late_ms),
            _p99(self.relay_ms),
            _p99(self.excess_ms),
        )
        self.unfaithful_windows += bool(found)
        self.ticks = self.missed = 0
        self.late_ms, self.relay_ms, self.excess_ms = [], [], []
        self.next_ns = now_ns + self.window_ns
        return found


WARN_EVERY_S = 10.0  # the launcher's warnings about fidelity come at most this often [s]


@dataclass
class WarningThrottle:
    """The launcher's warnings about unfaithful windows: the first at once, then at most
    one every ``every_s`` of run time, each saying how many unfaithful windows it stood
    for; :meth:`flush` at the end says what was held back. (A fleet unfaithful for a
    minute judged 30 windows: 30 warnings buried the display.)"""

    every_s: float = WARN_EVERY_S
    last_s: float | None = None  # run time of the last warning [s]
    held: int = 0  # unfaithful windows since the last warning, not warned of
    held_text: str = ""  # the newest of them
    held_t_s: float = 0.0

    def offer(self, t_s: float, what: str) -> str | None:
        """An unfaithful window that ended at run time ``t_s`` [s]: the warning to show now,
        or None (held back, counted)."""
        if self.last_s is not None and t_s - self.last_s < self.every_s:
            self.held += 1
            self.held_text, self.held_t_s = what, t_s
            return None
        more = self._more()
        self.last_s, self.held = t_s, 0
        return f"at {t_s:.1f} s the fleet is not the configured one: {what}{more}"

    def flush(self) -> str | None:
        """At the end of the run: what was held back since the last warning, or None."""
        if not self.held:
            return None
        text = (
            f"{self.held} more unfaithful window(s) until {self.held_t_s:.1f} s, the last: "
            f"{self.held_text} (the analysis lists them all)"
        )
        self.held = 0
        return text

    def _more(self) -> str:
        return f" ({self.held} more window(s) since the last warning)" if self.held else ""
