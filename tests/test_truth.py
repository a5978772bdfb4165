"""Ground-truth bookkeeping (world/truth.py): the exact boundary of the stop radius, which
robot and which value a divergence names, the energy peaks and the initial state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from delayfleet.scenario import parse_scenario
from delayfleet.world.truth import EnergyPeak, divergence, initial_state, truth_message
from tests.conftest import triangle_data


def test_a_robot_exactly_at_the_stop_radius_has_not_diverged_just_beyond_has() -> None:
    x = np.zeros((2, 2))
    at = np.array([[0.0, 0.0], [3.0, 4.0]])  # |z_1| = 5 exactly (3-4-5 is exact in float64)
    assert divergence(at, x, 5.0) is None
    beyond = np.array([[0.0, 0.0], [3.0, math.nextafter(4.0, 5.0)]])
    assert divergence(beyond, x, 5.0) == "robot 1 is 5.0 m from the origin (> 5 m)"


def test_divergence_names_the_farthest_robot_and_any_non_finite_one() -> None:
    z = np.array([[0.0, 120.0], [-130.0, 0.0], [1.0, 1.0]])
    x = np.zeros((3, 2))
    assert divergence(z, x, 100.0) == "robot 1 is 130.0 m from the origin (> 100 m)"
    assert divergence(z, x, 130.0) is None
    # a velocity alone can be non-finite; the first bad robot is named
    x[2, 0] = math.inf
    x[1, 1] = math.nan
    assert divergence(z, x, 1000.0) == "robot 1 has a non-finite state"
    z2 = np.zeros((3, 2))
    z2[2, 1] = -math.inf
    assert divergence(z2, np.zeros((3, 2)), 1000.0) == "robot 2 has a non-finite state"
    assert divergence(np.zeros((3, 2)), np.zeros((3, 2)), 1e-9) is None


def test_energy_peak_is_the_running_max_since_the_last_take() -> None:
    peak = EnergyPeak(np.array([[0.2, 0.0], [0.0, 0.0]]))
    assert peak.peak.tolist() == pytest.approx([0.02, 0.0])
    np.testing.assert_allclose(peak.update(np.array([[0.1, 0.0], [0.0, 0.3]])), [0.005, 0.045])
    assert peak.take(np.array([[0.0, 0.1], [0.1, 0.0]])) == pytest.approx([0.02, 0.045])
    assert peak.take(np.zeros((2, 2))) == pytest.approx([0.005, 0.005])


def test_initial_state_is_the_scenarios_start_at_zero_input() -> None:
    data = triangle_data()
    data["start"]["velocities"] = [[0.1, 0.0], [0.0, 0.2], [-0.3, 0.4]]
    z, x, u, extra = initial_state(parse_scenario(data))
    assert z.shape == x.shape == u.shape == (3, 2) and extra.shape == (3,)
    assert z.dtype == x.dtype == np.float64
    np.testing.assert_array_equal(z, [[0.0, 1.0], [-1.0, -0.5], [1.0, -0.4]])
    np.testing.assert_array_equal(x, [[0.1, 0.0], [0.0, 0.2], [-0.3, 0.4]])
    assert not u.any() and not extra.any()


def test_truth_message_carries_every_field() -> None:
    z = np.array([[1.0, 2.0], [3.0, -4.0]])
    x = np.array([[0.3, 0.4], [0.0, -0.1]])
    msg = truth_message(2.5, z, x, [0.2, 0.01])
    assert msg == {
        "t": 2.5,
        "z": [[1.0, 2.0], [3.0, -4.0]],
        "x": [[0.3, 0.4], [0.0, -0.1]],
        "energy": pytest.approx([0.125, 0.005]),
        "energy_peak": [0.2, 0.01],
    }
