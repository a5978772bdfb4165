"""What an agent knows of its neighbours (agent/neighbours.py): newest by sender stamp,
and the exact boundary of the timeout (data exactly `timeout` old is still used)."""

from __future__ import annotations

import numpy as np

from delayfleet.agent.neighbours import NeighbourTable

MS = 1_000_000  # ns
TIMEOUT = 100 * MS


def table() -> NeighbourTable:
    return NeighbourTable([(1, 0.5), (2, 0.7), (4, 0.9)], timeout_ns=TIMEOUT)


def test_data_exactly_timeout_old_is_used_one_nanosecond_more_is_stale() -> None:
    t = table()
    assert t.offer(1, 10 * MS, 1.0, 2.0)
    at = t.view(10 * MS + TIMEOUT)  # age == timeout
    assert at.ids == [1] and at.z.tolist() == [[1.0, 2.0]] and at.d.tolist() == [0.5]
    assert at.stale == [2, 4]
    assert at.age_ms == {1: 100.0}
    past = t.view(10 * MS + TIMEOUT + 1)  # age == timeout + 1 ns
    assert past.ids == [] and past.stale == [1, 2, 4]
    assert past.z.shape == (0, 2) and past.d.shape == (0,)
    assert past.age_ms == {1: 100.000001}  # the age is still reported


def test_views_keep_the_neighbour_order_and_their_distances() -> None:
    t = table()
    assert t.offer(4, 30 * MS, 4.0, 4.5)
    assert t.offer(2, 20 * MS, 2.0, 2.5)
    assert t.offer(9, 20 * MS, 9.0, 9.5)  # not a neighbour: held, never used
    v = t.view(50 * MS)
    assert v.ids == [2, 4]
    np.testing.assert_array_equal(v.z, [[2.0, 2.5], [4.0, 4.5]])
    np.testing.assert_array_equal(v.d, [0.7, 0.9])
    assert v.z.dtype == np.float64 and v.d.dtype == np.float64
    assert v.age_ms == {2: 30.0, 4: 20.0}
    assert v.stale == [1]  # never heard from
    assert v.held_z == {2: (2.0, 2.5), 4: (4.0, 4.5)}  # where this robot believes them


def test_a_view_without_detail_has_the_usable_neighbours_only() -> None:
    """``detail=False`` (no diagnostics to record): the same usable neighbours, stale ones
    still listed, but no ages and no believed positions."""
    t = table()
    t.offer(4, 30 * MS, 4.0, 4.5)
    full, lean = t.view(50 * MS), t.view(50 * MS, detail=False)
    assert lean.ids == full.ids == [4] and lean.stale == full.stale == [1, 2]
    np.testing.assert_array_equal(lean.z, full.z)
    assert lean.age_ms == {} and lean.held_z == {}
    assert full.held_z == {4: (4.0, 4.5)}


def test_newest_by_stamp_wins_and_equal_stamps_are_not_replaced() -> None:
    t = table()
    assert t.offer(1, 50 * MS, 1.0, 2.0)
    assert not t.offer(1, 40 * MS, 9.0, 9.0)  # older: overtaken on an "any" link
    assert not t.offer(1, 50 * MS, 8.0, 8.0)  # same stamp: the first one stays
    assert t.view(60 * MS).z.tolist() == [[1.0, 2.0]]
    assert t.offer(1, 50 * MS + 1, 3.0, 4.0)  # one nanosecond newer replaces it
    v = t.view(60 * MS)
    assert v.z.tolist() == [[3.0, 4.0]]
    assert v.age_ms == {1: (10 * MS - 1) * 1e-6}
