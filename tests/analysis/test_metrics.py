"""Metrics on synthetic arrays with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from delayfleet.analysis import metrics as M

from .conftest import TRIANGLE

EI = np.array([0, 0, 1])
EJ = np.array([1, 2, 2])
D = np.ones(3)


def still(z: np.ndarray, records: int) -> np.ndarray:
    return np.repeat(z[np.newaxis], records, axis=0)


def test_formation_exactly_at_target_has_zero_error_and_converges_at_once() -> None:
    t = np.linspace(0.0, 10.0, 101)
    m = M.formation_metrics(t, still(TRIANGLE, 101), EI, EJ, D, diverged=False)
    assert m.final_rms_error_m == pytest.approx(0.0, abs=1e-15)
    assert m.tail_max_abs_error_m == pytest.approx(0.0, abs=1e-15)
    assert m.converged is True
    assert m.time_to_converge_s == 0.0
    assert m.diverged is False


def test_edge_errors_of_a_scaled_triangle() -> None:
    z = still(1.5 * TRIANGLE, 3)
    err = M.edge_errors(z, EI, EJ, D)
    assert err.shape == (3, 3)
    np.testing.assert_allclose(err, 0.5)
    np.testing.assert_allclose(M.edge_lengths(z, EI, EJ), 1.5)


def test_time_to_converge_of_an_exponential_approach() -> None:
    # two robots on a line at distance 1 + 0.5 exp(-t); within 5 % of d = 1 once t >= ln 10
    t = np.round(np.arange(0.0, 10.0 + 1e-9, 0.01), 10)
    gap = 1.0 + 0.5 * np.exp(-t)
    z = np.zeros((t.size, 2, 2))
    z[:, 1, 0] = gap
    m = M.formation_metrics(t, z, np.array([0]), np.array([1]), np.array([1.0]), diverged=False)
    assert m.time_to_converge_s == pytest.approx(math.ceil(100 * math.log(10.0)) / 100)
    assert m.tail_max_abs_error_m == pytest.approx(0.5 * math.exp(-8.0))
    assert m.final_rms_error_m == pytest.approx(0.5 * math.exp(-10.0))
    assert m.converged is True


def test_time_to_converge_restarts_after_a_late_excursion_and_is_none_if_it_ends_outside() -> None:
    t = np.arange(10, dtype=np.float64)
    err = np.zeros((10, 1))
    err[:3] = 0.2  # outside until t = 3
    err[6] = -0.06  # a late excursion beyond 5 % of d = 1 at t = 6
    assert M.time_to_converge(t, err, np.array([1.0])) == 7.0
    err[-1] = 0.051
    assert M.time_to_converge(t, err, np.array([1.0])) is None
    assert M.time_to_converge(np.zeros(0), np.zeros((0, 1)), np.array([1.0])) is None
    # exactly 5 % of d is within tolerance
    assert M.time_to_converge(t[:2], np.array([[0.2], [0.05]]), np.array([1.0])) == 1.0


def test_time_to_converge_needs_the_band_held_over_the_whole_tail() -> None:
    # a formation that swings in and out of 5 % of d until its last moments has not settled:
    # its last entry into the band is no time to converge (it would land at the run's end)
    t = np.arange(100, dtype=np.float64)  # the tail: records 80..99
    z = np.zeros((100, 2, 2))
    z[:, 1, 0] = 1.0 + 0.08 * (np.arange(100) % 2)  # e = 0.08 at every odd record, else 0
    z[95:, 1, 0] = 1.0
    i, j, d = np.array([0]), np.array([1]), np.array([1.0])
    m = M.formation_metrics(t, z, i, j, d, False)
    assert m.time_to_converge_s is None and m.converged is False
    err = M.edge_errors(z, i, j, d)
    assert M.time_to_converge(t, err, d) == 94.0  # without the rule: the band's last entry (93 out)
    z[80:, 1, 0] = 1.0  # in the band from the tail's first record on: settled there
    m = M.formation_metrics(t, z, i, j, d, False)
    assert m.time_to_converge_s == 80.0 and m.converged is True
    z[80, 1, 0] = 1.08  # one record later: no longer over the whole tail
    assert M.formation_metrics(t, z, i, j, d, False).time_to_converge_s is None
    err = M.edge_errors(z, i, j, d)
    assert M.time_to_converge(t, err, d, hold_from=81) == 81.0
    assert M.time_to_converge(t, err, d, hold_from=80) is None


def test_the_tail_is_the_last_fifth_of_the_records() -> None:
    assert M.tail_start(10) == 8
    assert M.tail_start(6001) == 6001 - 1201
    assert M.tail_start(1) == 0
    assert M.tail_start(0) == 0


def test_a_tail_error_above_one_centimetre_is_not_converged() -> None:
    t = np.linspace(0.0, 1.0, 11)
    z = still(TRIANGLE, 11)
    z[-1, 1, 0] += 0.011  # edges 0-1 and 1-2 change by about 1 cm at the very end
    m = M.formation_metrics(t, z, EI, EJ, D, diverged=False)
    assert m.tail_max_abs_error_m is not None and m.tail_max_abs_error_m > 0.01
    assert m.converged is False
    assert m.time_to_converge_s == 0.0  # still within 5 % of d all along


def test_a_diverged_run_never_converges() -> None:
    t = np.linspace(0.0, 1.0, 11)
    m = M.formation_metrics(t, still(TRIANGLE, 11), EI, EJ, D, diverged=True)
    assert m.diverged is True
    assert m.converged is False
    assert m.time_to_converge_s is None


def test_non_finite_positions_are_never_within_tolerance() -> None:
    t = np.linspace(0.0, 1.0, 11)
    z = still(TRIANGLE, 11)
    z[-1, 0, 0] = np.nan
    m = M.formation_metrics(t, z, EI, EJ, D, diverged=False)
    assert m.final_rms_error_m is None
    assert m.tail_max_abs_error_m is None
    assert m.converged is False
    assert m.time_to_converge_s is None


def test_no_records_or_no_edges_give_nothing() -> None:
    m = M.formation_metrics(np.zeros(0), np.zeros((0, 3, 2)), EI, EJ, D, diverged=False)
    assert (m.final_rms_error_m, m.converged, m.time_to_converge_s) == (None, False, None)
    e = np.zeros(0, dtype=np.int64)
    m = M.formation_metrics(np.zeros(3), np.zeros((3, 3, 2)), e, e, np.zeros(0), diverged=False)
    assert m.tail_max_abs_error_m is None


def test_energy_excess_finds_the_violating_robot_and_the_first_time() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    peak = np.array([[0.0, 0.01], [0.01, 0.02], [0.02, 0.035], [0.005, 0.01]])
    energy0 = np.array([0.0, 0.01])
    h = [np.array([0.02, 0.01]), np.array([0.03, -0.005])]
    m = M.energy_metrics(t, peak, energy0, 0.02, h)
    assert m.energy_excess_max == pytest.approx(0.005)
    assert m.energy_excess_max_per_robot == pytest.approx([0.0, 0.005])
    assert m.bound_held is False
    assert m.robots_violating == 1
    assert m.first_violation_s == 2.0
    assert m.h_min == -0.005


def test_energy_exactly_at_the_bound_holds() -> None:
    t = np.array([0.0, 1.0])
    peak = np.array([[0.0], [0.02 + 1e-17]])
    m = M.energy_metrics(t, peak, np.zeros(1), 0.02, [])
    assert m.bound_held is True
    assert m.robots_violating == 0
    assert m.first_violation_s is None
    assert m.h_min is None
    np.testing.assert_allclose(
        M.energy_excess(peak, np.zeros(1), 0.02), [[-0.02], [0.0]], atol=1e-15
    )


def test_distribution_ignores_non_finite_values() -> None:
    d = M.distribution([1.0, 2.0, np.nan, 3.0, np.inf, 4.0])
    assert d.count == 4
    assert d.mean == 2.5
    assert d.p50 == 2.5
    assert d.max == 4.0
    assert d.p99 == pytest.approx(np.percentile([1, 2, 3, 4], 99))
    assert M.distribution([]) == M.Distribution(0, None, None, None, None)


def test_qp_metrics_count_fallbacks_infeasible_and_numerical_failures_as_failures() -> None:
    s0 = np.array(["inactive", "active", "fallback_closed_form"])
    s1 = np.array(["infeasible", "active", "numerical_failure"])  # the last sent zero input
    m = M.qp_metrics([s0, s1], [np.array([1.0, 2.0, 3.0]), np.array([4.0, 100.0, 3.0])])
    assert m.solves == 6
    assert m.failures == 3
    assert m.status_counts == {
        "active": 2,
        "fallback_closed_form": 1,
        "inactive": 1,
        "infeasible": 1,
        "numerical_failure": 1,
    }
    assert m.active_fraction == pytest.approx(2 / 6)
    assert m.solve_time_us.p50 == 3.0
    assert m.solve_time_us.max == 100.0
    empty = M.qp_metrics([], [])
    assert (empty.solves, empty.failures, empty.active_fraction) == (0, 0, None)
    assert empty.solve_time_us == M.Distribution(0, None, None, None, None)


def test_intervention_is_the_norm_of_the_change() -> None:
    u_hat = np.array([[3.0, 4.0], [1.0, 1.0]])
    u_t = np.array([[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(M.intervention(u_t, u_hat), [5.0, 0.0])


def test_changed_fraction_ignores_solver_residue() -> None:
    u_hat = np.zeros((4, 2))
    u_t = np.array([[1e-10, 0.0], [0.0, 0.0], [0.5, 0.0], [0.0, 0.0]])
    sigma = np.array([1e-9, 0.0, 0.0, 0.3])
    # tick 0: PIQP residue only; tick 2 changed u_t; tick 3 injected damping
    assert M.changed_fraction([u_t], [u_hat], [sigma]) == 0.5
    assert M.changed_fraction([], [], []) is None


def test_changed_fraction_adds_up_over_robots_and_is_strict_at_eps() -> None:
    eps = M.CHANGE_EPS
    u_hat = [np.zeros((3, 2)), np.zeros((2, 2))]
    # robot 0: exactly eps in u_t (not changed), 2 eps (changed), nothing
    u_t = [np.array([[eps, 0.0], [2 * eps, 0.0], [0.0, 0.0]]), np.zeros((2, 2))]
    # robot 1: sigma exactly eps (not changed), then 2 eps (changed)
    sigma = [np.zeros(3), np.array([eps, 2 * eps])]
    assert M.changed_fraction(u_t, u_hat, sigma) == pytest.approx(2 / 5)
    assert M.changed_fraction(u_t, u_hat, sigma, eps=3 * eps) == 0.0
    with pytest.raises(ValueError):  # one robot's arrays missing: never silently dropped
        M.changed_fraction(u_t, u_hat[:1], sigma)


def test_energy_metrics_count_robots_not_records_and_are_strict_at_the_tolerance() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    tol = M.BOUND_TOLERANCE
    peak = np.zeros((4, 3))
    peak[2, 1] = peak[2, 2] = 0.5  # two robots over the bound, at the same record
    peak[1, 0] = tol  # robot 0 exactly at the tolerance: held
    m = M.energy_metrics(t, peak, np.zeros(3), 0.0, [np.array([0.1])])
    assert m.robots_violating == 2
    assert m.first_violation_s == 2.0
    assert m.energy_excess_max_per_robot == [tol, 0.5, 0.5]
    edge = M.energy_metrics(t, peak[:, :1], np.zeros(1), 0.0, [])
    assert edge.bound_held is True and edge.robots_violating == 0
    assert edge.energy_excess_max == tol


def test_energy_metrics_without_finite_truth_say_nothing() -> None:
    t = np.array([0.0, 1.0])
    peak = np.array([[np.nan, 0.01], [np.nan, 0.015]])
    m = M.energy_metrics(t, peak, np.array([np.nan, 0.0]), 0.02, [np.array([np.nan])])
    assert m.energy_excess_max_per_robot[0] is None
    assert m.energy_excess_max == pytest.approx(-0.005)
    assert m.h_min is None  # only non-finite budgets
    blind = M.energy_metrics(t, np.full((2, 1), np.nan), np.zeros(1), 0.02, [])
    assert (blind.energy_excess_max, blind.bound_held, blind.robots_violating) == (None, None, 0)


def test_formation_metrics_use_the_given_fractions_and_tolerance() -> None:
    # two robots at 1 + e(k) apart, e = 0.2, 0.1, 0.05, 0.03, 0.02 (d = 1)
    t = np.arange(5, dtype=np.float64)
    gaps = np.array([1.2, 1.1, 1.05, 1.03, 1.02])
    z = np.zeros((5, 2, 2))
    z[:, 1, 0] = gaps
    i, j, d = np.array([0]), np.array([1]), np.array([1.0])
    err = M.edge_errors(z, i, j, d)[:, 0]
    m = M.formation_metrics(t, z, i, j, d, False)
    assert m.final_max_abs_error_m == err[-1]
    assert m.tail_max_abs_error_m == err[-1]  # 20 % of 5 records: the last one
    # within 5 % of d from t = 3 (1.05 - 1 rounds to just above 0.05)
    assert m.time_to_converge_s == 3.0
    half = M.formation_metrics(
        t, z, i, j, d, False, tail_fraction=0.4, settle_fraction=0.11, tolerance_m=float(err[-2])
    )
    assert half.tail_max_abs_error_m == err[-2]  # the last 2 records
    assert half.converged is True  # exactly at the tolerance counts as converged
    assert half.time_to_converge_s == 1.0  # from e = 0.1 <= 11 % of d on
    strict = M.formation_metrics(t, z, i, j, d, False, tolerance_m=float(np.nextafter(err[-1], 0)))
    assert strict.converged is False
    z[-1, 0, 0] = np.nan
    m = M.formation_metrics(t, z, i, j, d, False)
    assert (m.final_max_abs_error_m, m.final_rms_error_m) == (None, None)
    none = M.formation_metrics(np.zeros(0), np.zeros((0, 2, 2)), i, j, d, True)
    assert none.diverged is True and none.converged is False


# --------------------------------------------------------------------------- proximity


def _three_robots() -> tuple[np.ndarray, np.ndarray]:
    """t = 0, 0.1, ..., 2.0 s. Robot 0 at the origin; robot 1 on the x axis at the
    distance table below; robot 2 right above robot 1, 0.15 m away at t = 0 and then
    moving away at 1 m/s."""
    t = np.round(np.arange(21) * 0.1, 10)
    z = np.zeros((21, 3, 2))
    # distance 0-1: 0.5 everywhere except two dips below 0.2 (two episodes) and its
    # minimum 0.07 at t = 1.3
    d01 = np.full(21, 0.5)
    d01[[4, 5]] = [0.15, 0.19]
    d01[[12, 13, 14]] = [0.1, 0.07, 0.12]
    z[:, 1, 0] = d01
    z[:, 2, 0] = d01  # robot 2 sits above robot 1: 0.15 m at t = 0, then leaves
    z[:, 2, 1] = 0.15 + t
    return t, z


def test_minimum_distance_between_any_two_robots_and_when() -> None:
    t, z = _three_robots()
    m = M.proximity_metrics(t, z, None)
    assert m.min_distance_m == pytest.approx(0.07)
    assert m.min_distance_t_s == pytest.approx(1.3)
    assert m.min_distance_pair == [0, 1]
    assert m.radius_m is None
    assert m.collisions is None and m.collision_pairs is None and m.first_collision_s is None


def test_collisions_count_contact_episodes_per_pair() -> None:
    t, z = _three_robots()
    m = M.proximity_metrics(t, z, 0.1)  # contact: distance < 0.2 m
    # pair 0-1: records 4-5 and 12-14 (two episodes); pair 1-2: in contact at the first
    # record only (0.15 and then 0.25 m: one episode); pair 0-2 never
    assert m.collisions == 3
    assert m.collision_pairs == [[0, 1], [1, 2]]
    assert m.first_collision_s == 0.0
    m = M.proximity_metrics(t, z, 0.0725)  # 2r = 0.145: only the dip to 0.1 / 0.07 / 0.12
    assert (m.collisions, m.collision_pairs) == (1, [[0, 1]])
    assert m.first_collision_s == pytest.approx(1.2)
    assert M.proximity_metrics(t, z, 0.035).collisions == 0  # 2r = 0.07 is not < 0.07


def test_proximity_in_chunks_equals_at_once_and_ignores_non_finite_records() -> None:
    t, z = _three_robots()
    whole = M.proximity_metrics(t, z, 0.1)
    for chunk in (1, 3, 7, 10):  # chunk // 3 pairs: 1, 1, 2, 3 records at a time
        assert M.proximity_metrics(t, z, 0.1, chunk=chunk) == whole
    z = z.copy()
    z[13, 1] = np.nan  # the minimum's record is lost: the next lowest is 0.1 at t = 1.2
    m = M.proximity_metrics(t, z, 0.1)
    assert m.min_distance_m == pytest.approx(0.1) and m.min_distance_t_s == pytest.approx(1.2)
    assert m.collisions == 3  # an unknown record does not split the episode 1.2 - 1.4 s
    empty = M.proximity_metrics(t[:0], z[:0], 0.1)
    assert empty.min_distance_m is None and empty.collisions is None
    one = M.proximity_metrics(t, z[:, :1], 0.1)
    assert one.min_distance_m is None


def test_virtual_energy_bound_per_robot_with_the_first_breach_and_the_lowest_budget() -> None:
    """Robot 0 stays within H(t0) + h0 (exactly at it once), robot 1 exceeds it from its
    third tick, robot 2 has no ticks; h's minimum over every robot, NaN ignored."""
    h0 = 0.5
    t = [np.array([0.0, 0.1, 0.2]), np.array([0.05, 0.15, 0.25, 0.35]), np.zeros(0)]
    energy = [
        np.array([1.0, 1.5, 1.2]),  # peak excess exactly 0: held
        np.array([2.0, 2.1, 2.6, 2.3]),  # 2.6 - 2.0 - 0.5 = 0.1 at t = 0.25
        np.zeros(0),
    ]
    h = [np.array([0.5, 0.2, np.nan]), np.array([-0.3, 0.1]), np.zeros(0)]
    m = M.virtual_energy_metrics(t, energy, h0, h)
    assert m.energy_excess_max_per_robot[0] == pytest.approx(0.0, abs=1e-15)
    assert m.energy_excess_max_per_robot[1] == pytest.approx(0.1)
    assert m.energy_excess_max_per_robot[2] is None
    assert m.energy_excess_max == pytest.approx(0.1)
    assert m.bound_held is False and m.robots_violating == 1
    assert m.first_violation_s == pytest.approx(0.25)
    assert m.h_min == pytest.approx(-0.3)
    held = M.virtual_energy_metrics(t[:1], energy[:1], h0, h[:1])
    assert held.bound_held is True and held.robots_violating == 0
    assert held.first_violation_s is None and held.h_min == pytest.approx(0.2)
    # the earliest breach over robots, not the first robot's
    late = M.virtual_energy_metrics(
        [np.array([0.0, 0.9]), np.array([0.0, 0.4])],
        [np.array([0.0, 1.0]), np.array([0.0, 1.0])],
        h0,
        [],
    )
    assert late.first_violation_s == pytest.approx(0.4) and late.robots_violating == 2
    assert late.h_min is None
    assert M.virtual_energy_metrics([], [], h0, []).energy_excess_max is None


def test_unicycle_metrics_of_known_speeds_turns_saturation_and_heading_errors() -> None:
    x = np.array([[[0.3, 0.4], [0.0, 0.0]], [[0.0, 0.1], [np.nan, 0.0]]])  # speeds .5 0 .1
    peak = np.array([[0.125, 0.0], [0.005, np.nan]])
    omega = [np.array([0.5, -2.0]), np.array([1.0])]
    saturated = [np.array([1, 0, -1]), np.array([0, 0])]  # -1: absent
    heading = [np.array([0.0, 0.2, np.nan]), np.array([0.4, 0.6, 0.8])]
    m = M.unicycle_metrics(x, peak, 0.05, omega, saturated, heading)
    assert m.projection_distance_m == 0.05
    assert m.speed_max_m_s == pytest.approx(0.5)
    assert m.speed_mean_m_s == pytest.approx(0.2)  # (0.5 + 0 + 0.1) / 3, NaN left out
    assert m.turn_rate_max_rad_s == pytest.approx(2.0)  # |omega|
    assert m.energy_max == pytest.approx(0.125)
    assert m.saturated_fraction == pytest.approx(0.25)  # 1 of the 4 present
    assert m.heading_error_mean_rad == pytest.approx(0.4)  # 0, .2, .4, .6, .8
    assert m.heading_error_p90_rad == pytest.approx(0.72)
    assert m.reversing_fraction is None  # no speeds given
    # 2 of 5 backing up: -1e-9 m/s is a settled robot's sign noise, not backing up
    v = [np.array([0.1, -0.2, 0.0, -1e-9]), np.array([-0.05, np.nan])]
    assert M.unicycle_metrics(x, peak, 0.05, omega, saturated, heading, v).reversing_fraction == 0.4
    none = M.unicycle_metrics(np.zeros((0, 2, 2)), np.zeros((0, 2)), 0.05, [], [], [])
    assert none.speed_max_m_s is None and none.speed_mean_m_s is None
    assert none.turn_rate_max_rad_s is None and none.saturated_fraction is None
    assert none.heading_error_mean_rad is None and none.heading_error_p90_rad is None


def test_arena_metrics_count_records_with_any_robot_outside_and_the_first() -> None:
    arena = ((-1.0, -1.0), (1.0, 1.0))
    t = np.array([0.0, 0.5, 1.0, 1.5])
    z = np.zeros((4, 3, 2))
    z[1, 2] = (1.5, 0.0)  # one robot out in record 1
    z[3, 0] = (0.0, -2.0)  # and another in record 3
    m = M.arena_metrics(t, z, arena)
    assert m == {"outside_arena_fraction": 0.5, "first_outside_arena_s": 0.5}
    inside = M.arena_metrics(t, np.zeros((4, 3, 2)), arena)
    assert inside == {"outside_arena_fraction": 0.0, "first_outside_arena_s": None}
    one = M.arena_metrics(t[:1], z[1:2], arena)  # a single record, outside
    assert one == {"outside_arena_fraction": 1.0, "first_outside_arena_s": 0.0}
    nothing = {"outside_arena_fraction": None, "first_outside_arena_s": None}
    assert M.arena_metrics(t, z, None) == nothing
    assert M.arena_metrics(np.zeros(0), np.zeros((0, 3, 2)), arena) == nothing


# ------------------------------------------- boundaries the mutation run found unpinned


def test_time_to_converge_scales_the_tolerance_with_each_edges_length() -> None:
    t = np.array([0.0, 1.0, 2.0])
    err = np.array([[0.5, 0.0], [0.15, 0.01], [0.15, 0.01]])  # edge 0 is 3 m long
    d = np.array([3.0, 0.5])
    assert M.time_to_converge(t, err, d, fraction=0.05) == 1.0  # 0.15 <= 0.05 * 3
    assert M.time_to_converge(t, err, np.array([2.9, 0.5]), fraction=0.05) is None


def test_proximity_of_a_single_record_and_of_no_known_distance() -> None:
    z = np.array([[[0.0, 0.0], [0.3, 0.4]]])  # one record, 0.5 m apart
    one = M.proximity_metrics(np.array([2.0]), z, 0.1)
    assert (one.min_distance_m, one.min_distance_t_s, one.min_distance_pair) == (0.5, 2.0, [0, 1])
    assert one.collisions == 0
    unknown = M.proximity_metrics(np.array([0.0, 1.0]), np.full((2, 2, 2), np.nan), 0.1)
    assert unknown == M.ProximityMetrics(None, None, None, 0.1, None, None, None)
    nothing = M.proximity_metrics(np.zeros(0), np.zeros(0), 0.1)
    assert nothing == M.ProximityMetrics(None, None, None, 0.1, None, None, None)


def _pair(distances: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Two robots on the x axis at these distances (NaN: robot 1 unknown), t = 0, 1, ..."""
    z = np.zeros((len(distances), 2, 2))
    z[:, 1, 0] = distances
    return np.arange(len(distances), dtype=np.float64), z


def test_an_unknown_distance_keeps_the_contact_state_of_the_record_before() -> None:
    # contact below 2 r = 1 m; the unknown record carries the state of the one before it
    t, z = _pair([0.5, np.nan, 0.5])  # one episode through the gap
    assert M.proximity_metrics(t, z, 0.5).collisions == 1
    t, z = _pair([np.nan, 2.0, 0.5])  # unknown first: not in contact (nothing before)
    m = M.proximity_metrics(t, z, 0.5)
    assert (m.collisions, m.first_collision_s) == (1, 2.0)


def test_the_minimum_distance_is_its_first_record_in_any_chunking() -> None:
    t, z = _pair([0.7, 0.3, 0.9, 0.3])
    for chunk in (1, 2, 1 << 20):
        m = M.proximity_metrics(t, z, None, chunk=chunk)
        assert m.min_distance_m == pytest.approx(0.3) and m.min_distance_t_s == 1.0


def test_virtual_energy_exactly_at_the_tolerance_holds_and_any_robot_can_come_first() -> None:
    at_tol = M.virtual_energy_metrics(
        [np.array([0.0, 1.0])], [np.array([0.0, M.BOUND_TOLERANCE])], 0.0, []
    )
    assert at_tol.energy_excess_max == M.BOUND_TOLERANCE
    assert at_tol.bound_held is True and at_tol.robots_violating == 0
    # a robot without ticks first, then two that breach: the earliest breach is robot 1's
    m = M.virtual_energy_metrics(
        [np.zeros(0), np.array([0.0, 0.3]), np.array([0.0, 0.8])],
        [np.zeros(0), np.array([0.0, 1.0]), np.array([0.0, 1.0])],
        0.5,
        [],
    )
    assert m.energy_excess_max_per_robot == [None, 0.5, 0.5]
    assert (m.robots_violating, m.first_violation_s) == (2, 0.3)
    with pytest.raises(ValueError, match="zip"):  # per-robot lists of different lengths
        M.virtual_energy_metrics([np.zeros(1)], [], 0.5, [])


def test_event_window_boundaries() -> None:
    t = np.arange(10, dtype=np.float64)  # event over [4, 6) s; the spans of 2 s around it
    err = np.array([9.0, 0.1, 0.2, 0.3, 0.3, 5.0, 0.55, 0.4, 0.3, 0.3])
    w = M.event_window(t, err, 4.0, 2.0, tol_m=0.25)
    assert w.error_at_start_m == 0.3  # the record at the start instant: still undisturbed
    assert w.settled_at_start is False  # 0.3 m > the 1 cm of converged
    assert w.before_max_m == 0.3  # [2, 4): records 2 and 3
    assert w.during_max_m == 5.0 and w.after_max_m == 0.55  # [6, 8)
    assert w.ended is True
    # within the envelope before + 0.25 = 0.55 m (exactly) from the end itself on: at once
    assert w.time_to_recover_s == 0.0
    # with the default 1 mm, back from 8 s on (0.55 and 0.4 m are out)
    assert M.event_window(t, err, 4.0, 2.0).time_to_recover_s == 2.0
    settled = np.array([0.09, 0.001, 0.002, 0.003, 0.003, 0.05, 0.0055, 0.0035, 0.003, 0.003])
    # 3 mm at the start; within 3 + 3 mm at the end (6 s) itself: recovered at once
    assert M.event_window(t, settled, 4.0, 2.0, tol_m=0.003).time_to_recover_s == 0.0
    half = M.event_window(t * 0.25, settled, 1.0, 0.5, tol_m=0.001)  # records every 0.25 s
    assert half.time_to_recover_s == 0.25  # 5.5 mm at 1.5 s is out, 3.5 mm at 1.75 s back
    # the span before starts at its first instant: a record exactly there counts
    assert M.event_window(t, err, 2.0, 2.0).before_max_m == 9.0  # [0, 2): record 0
    lost = err.copy()
    lost[2:5] = np.nan  # nothing known before the event: no recovery to measure
    gone = M.event_window(t, lost, 4.0, 2.0)
    assert gone.error_at_start_m is None and gone.settled_at_start is None
    assert gone.time_to_recover_s is None


def test_an_event_at_t0_has_the_first_record_as_its_start() -> None:
    t = np.arange(10, dtype=np.float64)
    err = np.array([0.004, 0.3, 0.2, 0.004, 0.004, 0.004, 0.004, 0.004, 0.004, 0.004])
    w = M.event_window(t, err, 0.0, 2.0)
    assert (w.error_at_start_m, w.settled_at_start) == (0.004, True)
    assert w.before_max_m is None  # nothing before t0
    assert w.time_to_recover_s == 1.0  # 0.2 m at the end (2 s), back at 3 s


def test_an_event_still_on_at_the_end_has_no_after_and_no_recovery() -> None:
    t = np.arange(10, dtype=np.float64)
    w = M.event_window(t, np.full(10, 0.002), 8.0, 5.0)
    assert w.ended is False and w.after_max_m is None and w.time_to_recover_s is None
    assert w.during_max_m == 0.002
    at_end = M.event_window(t, np.full(10, 0.002), 8.0, 1.0)  # ends at the last record
    assert at_end.ended is True and at_end.time_to_recover_s == 0.0


def test_a_formation_still_converging_is_judged_against_its_envelope_before() -> None:
    t = np.arange(0.0, 12.0, 0.5)
    err = np.maximum(0.0, 1.0 - t / 8.0)  # closing in from 1 m, converged at 8 s
    w = M.event_window(t, err, 3.0, 1.0)
    assert w.error_at_start_m == 0.625 and w.settled_at_start is False
    assert w.before_max_m == 0.75 and w.time_to_recover_s == 0.0  # never above it after
    hit = err + np.where((t > 3.0) & (t < 5.5), 1.0, 0.0)  # thrown back until 5.5 s
    assert M.event_window(t, hit, 3.0, 1.0).time_to_recover_s == 1.5


def test_recovery_does_not_depend_on_the_phase_of_a_swinging_formation() -> None:
    """A formation swinging between 3 and 12 mm, an event that changes nothing: recovered
    at once whatever phase the event starts in (against one instant's error, the time to
    recover followed the swing: 0.57, 1.00, 1.11, 0.00 s for starts 0.5 s apart)."""
    t = np.arange(0, 6000) / 100  # 100 Hz records
    err = 0.0075 + 0.0045 * np.sin(2 * np.pi * t / 1.3)
    for at in (29.5, 30.0, 30.5, 31.0):
        w = M.event_window(t, err, at, 4.0)
        assert w.settled_at_start is False  # its envelope is above 1 cm
        assert w.time_to_recover_s == 0.0, at


def test_recovery_must_hold_only_up_to_the_next_event() -> None:
    t = np.arange(10, dtype=np.float64)
    # the next event (from 6 s) disturbs it after its own start instant
    err = np.array([0.002, 0.002, 0.002, 0.2, 0.002, 0.002, 0.002, 0.3, 0.3, 0.3])
    assert M.event_window(t, err, 2.0, 1.0).time_to_recover_s is None  # out again at 7 s
    w = M.event_window(t, err, 2.0, 1.0, until_s=6.0)  # the next event starts at 6 s
    assert w.time_to_recover_s == 1.0


def test_an_event_that_did_not_happen_bounds_no_recovery() -> None:
    """One shorter than the relay's 1 ns hits no message: the event before it is judged
    up to the run's end, as without it (its start cut the window: "not back for good")."""
    t = np.arange(0, 1001) / 100
    err = np.where((t > 4.0) & (t < 5.5), 0.5, 0.005)  # disturbed from 4 to 5.5 s
    (alone,) = M.event_windows(t, err, [(4.0, 1.0)], 10.0, 0.01)
    first, empty = M.event_windows(t, err, [(4.0, 1.0), (5.0, 1e-10)], 10.0, 0.01)
    assert alone.time_to_recover_s == first.time_to_recover_s == 0.5
    assert empty.ended is False and empty.time_to_recover_s is None


def test_back_to_back_events_each_recover_up_to_the_next_on_the_ns_grid() -> None:
    """A (0.1 s + 0.2 s) ends where B (0.3 s) starts: on the relay's grid, not in floats
    (0.30000000000000004). A's recovery holds up to B's start, whose own instant is still
    undisturbed: a formation that never left is back at once, and B's disturbance is not
    charged to A."""
    t = np.array([k / 100 for k in range(100)])  # 100 Hz records, ns / 1e9
    err = np.full(100, 0.005)
    err[(t > 0.3) & (t < 0.6)] = 0.5  # only during B
    a, b = M.event_windows(t, err, [(0.1, 0.2), (0.3, 0.3)], 1.0, 0.01)
    assert a.time_to_recover_s == 0.0
    assert b.during_max_m == 0.5 and b.time_to_recover_s == 0.0  # back at 0.6 s exactly
    # exactly adjacent as floats too (0.1 + 0.25 = 0.35): the same
    err2 = np.full(100, 0.005)
    err2[(t > 0.35) & (t < 0.6)] = 0.5  # only during B
    a2, _ = M.event_windows(t, err2, [(0.1, 0.25), (0.35, 0.2)], 1.0, 0.01)
    assert a2.time_to_recover_s == 0.0


def test_an_event_ending_at_the_runs_end_has_ended_though_the_last_record_came_earlier() -> None:
    t = np.arange(0, 101) / 100  # records to 1.00 s of a 1.005 s run
    (w,) = M.event_windows(t, np.full(101, 0.002), [(0.5, 0.505)], 1.005, 0.01)
    assert w.ended is True and w.time_to_recover_s == 0.0 and w.after_max_m is None
    cut = M.event_windows(t[:60], np.full(60, 0.002), [(0.5, 0.505)], 1.005, 0.01)
    assert cut[0].ended is False  # a run cut short (diverged, interrupted) at 0.59 s
    # a run that diverged within a record period of its end stopped there: an event that
    # would have ended after its last record never ended
    (early,) = M.event_windows(t, np.full(101, 0.002), [(0.5, 0.505)], 1.005, 0.01, True)
    assert early.ended is False and early.time_to_recover_s is None


def test_event_bounds_are_the_relays_nanoseconds() -> None:
    """0.1 + 0.2 s ends at 0.3 s (the relay's round((at + duration) * 1e9) ns), not at
    0.30000000000000004; and a formation that never left recovers in 0 s, not in a
    record period."""
    t = np.array([k / 100 for k in range(100)])  # 100 Hz records, ns / 1e9 as the world's
    err = np.full(100, 0.002)
    err[30] = 0.5  # the record at 0.3 s exactly: after the event
    w = M.event_window(t, err, 0.1, 0.2)
    assert w.end_s == 0.3 and w.during_max_m == 0.002 and w.after_max_m == 0.5
    t30 = np.array([round(k * 1e9 / 30) / 1e9 for k in range(300)])  # 30 Hz records
    flat = M.event_window(t30, np.full(300, 0.002), 5.0, 1.0)
    assert flat.time_to_recover_s == 0.0


@pytest.mark.filterwarnings("error")  # inf - inf inside: silent, and not counted as changed
def test_changed_fraction_of_infinite_inputs_warns_of_nothing() -> None:
    u = [np.array([[np.inf, 0.0], [0.1, 0.0]])]
    assert M.changed_fraction(u, [u[0].copy()], [np.zeros(2)]) == 0.0


def test_an_event_from_the_runs_start_has_nothing_to_recover_to() -> None:
    """No record before it, and not at the shape: the error at its start is the start's
    own, not a formation's (a partition at 0 s read as "back within its envelope 0.00 s
    after", an instant recovery in a sweep). Started at the shape, it has one
    (test_an_event_at_t0_has_the_first_record_as_its_start)."""
    t = np.arange(0, 101) / 100
    err = np.linspace(2.5, 0.001, 101)  # converging from the start, through the event
    (w,) = M.event_windows(t, err, [(0.0, 0.2)], 1.0, 0.01)
    assert (w.settled_at_start, w.time_to_recover_s, w.before_max_m) == (None, None, None)
    assert w.ended is True and w.error_at_start_m == 2.5
    # just after the start (one record before it, its span before reaching past 0 s): the
    # same; once its span before fits in the run, the formation before it is judged
    (early,) = M.event_windows(t, err, [(0.01, 0.2)], 1.0, 0.01)
    assert (early.settled_at_start, early.time_to_recover_s) == (None, None)
    (later,) = M.event_windows(t, err, [(0.3, 0.2)], 1.0, 0.01)
    assert later.settled_at_start is False and later.time_to_recover_s == 0.0
