"""The fidelity thresholds and the world's monitor (delayfleet.fidelity), and the world
node's ``unfaithful`` events, on the in-memory bus."""

from __future__ import annotations

from delayfleet.fidelity import (
    DELIVERY_EXCESS_P99_MS_MAX,
    MISSED_PCT_MAX,
    RELAY_ERROR_P99_MS_MAX,
    TICK_LATE_P99_MS_MAX,
    WARN_EVERY_S,
    WINDOW_NS,
    FidelityMonitor,
    WarningThrottle,
    breaches,
)
from delayfleet.wire import ProgressMsg

S = 1_000_000_000


def test_each_threshold_is_a_strict_bound_and_unmeasured_figures_pass() -> None:
    at = (MISSED_PCT_MAX, TICK_LATE_P99_MS_MAX, RELAY_ERROR_P99_MS_MAX, DELIVERY_EXCESS_P99_MS_MAX)
    assert breaches(*at) == []
    assert breaches(None, None, None, None) == []
    for k, name in enumerate(("missed", "tick lateness", "relay release", "delivered")):
        over = list(at)
        over[k] = at[k] * 1.01
        (what,) = breaches(*over)
        assert what.startswith(name), what


def test_the_monitor_judges_each_window_once_and_starts_afresh() -> None:
    mon = FidelityMonitor()
    assert mon.due(10 * S) is None  # the first call opens the first window
    for _ in range(100):
        mon.tick(0, 0.5, 0)
        mon.release(0.3)
        mon.delivery(0.1)
    assert mon.due(10 * S + WINDOW_NS - 1) is None
    assert mon.due(10 * S + WINDOW_NS) == []  # faithful
    mon.tick(1, 0.5, 0)
    mon.tick(1, 0.5, 3)  # robot 1 missed 3 slots: 3 of 6 (3 ticks + 3 missed)
    mon.tick(0, 0.5, 0)
    found = mon.due(10 * S + 2 * WINDOW_NS)
    assert found is not None
    (what,) = found
    assert what.startswith("missed 50.00 % of ticks")
    mon.tick(1, 0.5, 3)  # cumulative: nothing new missed
    assert mon.due(10 * S + 3 * WINDOW_NS) == []
    mon.release(50.0)
    found = mon.due(10 * S + 4 * WINDOW_NS)
    assert found is not None and "relay release error p99 50.00 ms" in found[0]
    assert mon.unfaithful_windows == 2


def test_progress_carries_the_warning_only_when_there_is_one() -> None:
    quiet = ProgressMsg(1.0, 5, 0.01, 0)
    assert b"unfaithful" not in quiet.encode()
    assert ProgressMsg.decode(quiet.encode(), 6) == quiet
    loud = ProgressMsg(1.0, 5, 0.01, 0, "missed 3.00 % of ticks (> 0.1 %)")
    assert ProgressMsg.decode(loud.encode(), 6) == loud


def test_warnings_come_at_most_every_ten_seconds_and_say_what_they_held_back() -> None:
    th = WarningThrottle()
    assert th.every_s == WARN_EVERY_S == 10.0
    first = th.offer(2.0, "missed 5 % of ticks")
    assert first == "at 2.0 s the fleet is not the configured one: missed 5 % of ticks"
    assert th.offer(4.0, "a") is None and th.offer(11.9, "b") is None  # 9.9 s after
    third = th.offer(12.0, "c")  # 10 s after the first: shown, with the two held back
    assert third is not None and third.endswith(": c (2 more window(s) since the last warning)")
    assert th.flush() is None  # nothing held back since
    assert th.offer(14.0, "d") is None
    end = th.flush()
    assert end is not None and end.startswith(
        "1 more unfaithful window(s) until 14.0 s, the last: d"
    )
    assert th.flush() is None


def test_the_monitor_pays_numpys_first_percentile_when_built_not_in_the_run() -> None:
    """numpy imports numpy.ma on its first percentile (10 to 20 ms on this machine): the
    world's first fidelity window (t = 2 s) stalled every fleet's world by that much. The
    monitor is built before t0 and takes it then (a fresh interpreter: nothing imported
    it before)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from delayfleet.fidelity import FidelityMonitor\n"
        "before = 'numpy.ma' in sys.modules\n"
        "FidelityMonitor()\n"
        "print(before, 'numpy.ma' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]
