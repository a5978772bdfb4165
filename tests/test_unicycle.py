"""Unicycles: exact arcs against a high-precision reference, the near-identity mapping and
its inverse, saturation, the agent's virtual double integrator, and the cores with
``robot.model = "unicycle"``."""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.typing import NDArray

from delayfleet import unicycle
from delayfleet.agent.core import AgentCore, Odometry
from delayfleet.agent.virtual import VirtualDrive
from delayfleet.dynamics import step as di_step
from delayfleet.scenario import Scenario, load_scenario
from delayfleet.wire import CmdMsg, OdomMsg, StateMsg
from delayfleet.world.core import WorldCore
from delayfleet.world.truth import truth_message

Arr = NDArray[np.float64]
getcontext().prec = 60


def _dsin(x: Decimal) -> Decimal:
    """sin in 60-digit Decimal (Taylor series after reduction to |x| <= pi)."""
    pi = Decimal("3.14159265358979323846264338327950288419716939937510")
    x = x - 2 * pi * ((x + pi) / (2 * pi)).to_integral_value(rounding="ROUND_FLOOR")
    term, total, k = x, x, 1
    while abs(term) > Decimal(10) ** -55:
        term = -term * x * x / ((2 * k) * (2 * k + 1))
        total += term
        k += 1
    return total


def _dcos(x: Decimal) -> Decimal:
    half_pi = Decimal("1.57079632679489661923132169163975144209858469968755")
    return _dsin(x + half_pi)


def _reference(x: float, y: float, th: float, v: float, w: float, t: float) -> tuple[float, ...]:
    """The arc in 60-digit arithmetic: v/w (sin(th + w t) - sin th, cos th - cos(th + w t)), or the
    straight line v t (cos th, sin th) for w = 0."""
    X, Y, TH, V, W, T = (Decimal(repr(c)) for c in (x, y, th, v, w, t))
    # below |w t| = 1e-20 the straight line is the arc to O((w t)^2) < 1e-40; above, the
    # difference of sines loses at most 20 of the 60 digits
    if abs(W * T) < Decimal("1e-20"):
        return float(X + V * T * _dcos(TH)), float(Y + V * T * _dsin(TH)), float(TH + W * T)
    r = V / W
    return (
        float(X + r * (_dsin(TH + W * T) - _dsin(TH))),
        float(Y + r * (_dcos(TH) - _dcos(TH + W * T))),
        float(TH + W * T),
    )


def _one(x: float, y: float, th: float, v: float, w: float, t: float) -> tuple[float, ...]:
    z, theta = unicycle.step(np.array([[x, y]]), np.array([th]), np.array([v]), np.array([w]), t)
    return float(z[0, 0]), float(z[0, 1]), float(theta[0])


def test_a_straight_line_is_v_t_along_the_heading() -> None:
    got = _one(0.3, -0.2, 0.7, 0.2, 0.0, 2.5)
    assert got == pytest.approx(_reference(0.3, -0.2, 0.7, 0.2, 0.0, 2.5), abs=1e-16)
    assert got[0] == 0.3 + 0.5 * math.cos(0.7) and got[2] == 0.7


def test_a_full_circle_comes_back_and_a_half_circle_is_one_diameter_across() -> None:
    v, w = 0.2, 0.5  # radius v / w = 0.4 m
    back = _one(1.0, 2.0, 0.3, v, w, 2 * math.pi / w)
    assert back[:2] == pytest.approx((1.0, 2.0), abs=1e-15)
    x, y, th = _one(0.0, 0.0, 0.0, v, w, math.pi / w)  # heading 0, turning left
    assert (x, y) == pytest.approx((0.0, 2 * v / w), abs=1e-15) and th == pytest.approx(math.pi)


@given(
    th=st.floats(-7.0, 7.0),
    v=st.floats(-0.3, 0.3),
    w=st.one_of(st.floats(-4.0, 4.0), st.sampled_from([1e-15, -1e-12, 1e-9, 1e-6, 0.0])),
    t=st.floats(0.0, 0.1),
)
def test_arcs_agree_with_the_60_digit_reference_down_to_the_straight_limit(
    th: float, v: float, w: float, t: float
) -> None:
    got = _one(0.4, -0.6, th, v, w, t)
    want = _reference(0.4, -0.6, th, v, w, t)
    # a few ulps of the coordinates (|z| ~ 1 m): the omega -> 0 limit loses nothing; the
    # heading th + w t is one rounding
    assert got[:2] == pytest.approx(want[:2], abs=4e-16)
    assert got[2] == pytest.approx(want[2], abs=2e-15)  # |theta| <= 8: 2 ulps


def test_the_arc_solves_the_ode() -> None:
    # fine RK4 of dx = v cos th, dy = v sin th, dth = w agrees with the closed form
    z, th, v, w, t, n = np.array([0.1, 0.2]), 1.1, 0.18, 2.7, 0.9, 4000
    h = t / n
    s = np.array([z[0], z[1], th])

    def f(s: Arr) -> Arr:
        return np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])

    for _ in range(n):
        k1 = f(s)
        k2 = f(s + h / 2 * k1)
        k3 = f(s + h / 2 * k2)
        k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert _one(0.1, 0.2, th, v, w, t) == pytest.approx(tuple(s), abs=1e-12)


@given(
    xi=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
    th=st.floats(-7.0, 7.0),
    dist=st.floats(0.01, 0.5),
)
def test_the_mapping_and_its_inverse(xi: tuple[float, float], th: float, dist: float) -> None:
    x = np.array([xi])
    theta = np.array([th])
    v, w = unicycle.si_to_uni(x, theta, dist)
    assert unicycle.uni_to_si(v, w, theta, dist) == pytest.approx(x, abs=1e-14)
    back_v, back_w = unicycle.si_to_uni(unicycle.uni_to_si(v, w, theta, dist), theta, dist)
    assert (float(back_v[0]), float(back_w[0])) == pytest.approx(
        (float(v[0]), float(w[0])), abs=1e-12
    )


def test_the_point_ahead_moves_with_the_mapped_velocity() -> None:
    # d/dt of p = z + l (cos, sin) under the mapped (v, omega) is xi at t = 0
    dist, th, xi = 0.05, 0.4, np.array([[0.05, -0.12]])
    v, w = unicycle.si_to_uni(xi, np.array([th]), dist)
    z0 = np.array([[0.2, 0.3]])
    p0 = unicycle.projected(z0, np.array([th]), dist)
    dt = 1e-6
    z1, th1 = unicycle.step(z0, np.array([th]), v, w, dt)
    assert (unicycle.projected(z1, th1, dist) - p0) / dt == pytest.approx(xi, abs=1e-6)


def test_saturation_clips_each_limit_and_says_so() -> None:
    v, w, sat = unicycle.saturate(
        np.array([0.1, 0.5, -0.3, 0.1]), np.array([1.0, 1.0, 0.0, -5.0]), 0.2, math.pi
    )
    assert v.tolist() == [0.1, 0.2, -0.2, 0.1]
    assert w.tolist() == [1.0, 1.0, 0.0, -math.pi]
    assert sat.tolist() == [False, True, True, True]


def test_heading_error() -> None:
    err = unicycle.heading_error(
        np.array([0.0, 0.0, math.pi / 2, 3.0]),
        np.array([[1.0, 0.0], [0.0, 0.5], [0.0, -0.2], [0.0, 0.0]]),
    )
    assert err[:3] == pytest.approx([0.0, math.pi / 2, math.pi]) and math.isnan(err[3])


# ----------------------------------------------------------------------------- the agent


def robotarium(*overrides: str) -> Scenario:
    return load_scenario("robotarium", list(overrides))


def test_the_virtual_velocity_is_the_exact_damped_double_integrator() -> None:
    sc = robotarium()
    drive = VirtualDrive(sc, 0)
    drive.advance(0)
    u = np.array([0.8, -0.4])
    cmd = drive.command(0.0, u, 0.0)
    ts = sc.control.period_ns * 1e-9
    disp, x_end = di_step(np.zeros((1, 2)), np.zeros((1, 2)), u[None, :], 1.0, ts)
    mean = disp[0] / ts  # the mean velocity over the period, handed to the robot
    assert cmd.v == pytest.approx(mean[0]) and cmd.omega == pytest.approx(mean[1] / 0.05)
    assert not cmd.saturated
    assert drive.advance(sc.control.period_ns) == pytest.approx(x_end[0], abs=1e-17)
    # a later tick integrates the whole interval that passed, exactly
    _, x_late = di_step(np.zeros((1, 2)), x_end, u[None, :], 1.0, 0.5)
    assert drive.advance(sc.control.period_ns + 500_000_000) == pytest.approx(x_late[0])


def test_the_agent_controls_the_point_ahead_and_sends_v_omega_within_limits() -> None:
    sc = robotarium("control.passivity=none")
    core = AgentCore(sc, 0, 0)
    th = 0.3
    core.on_odometry(Odometry(0, np.array([0.5, 0.1]), np.zeros(2), th))
    state = core.state(0)
    assert state is not None
    assert state.z == pytest.approx((0.5 + 0.05 * math.cos(th), 0.1 + 0.05 * math.sin(th)))
    assert state.x == (0.0, 0.0)  # the virtual velocity, at rest
    for j in core.known:  # every neighbour far away: a big nominal input
        core.on_neighbour(StateMsg(j, 0, 0, (-1.0, -1.0), (0.0, 0.0)), 0)
    out = core.decide(0)
    assert out is not None
    assert (out.cmd.robot, out.cmd.tick, out.cmd.stamp_ns) == (0, 0, 0)
    v, w = out.cmd.u
    assert abs(v) <= 0.2 and abs(w) <= math.pi and out.cmd.damping == 0.0
    # the command is the virtual drive's for this heading (not for heading 0 or 1)
    twin = VirtualDrive(sc, 0)
    twin.xi = np.zeros(2)
    twin.advance(0)
    want = twin.command(th, np.array(out.diag.record.u), 0.0)
    assert (v, w) == pytest.approx((want.v, want.omega), abs=1e-12)
    rec = out.diag.record
    assert rec.v == v and rec.omega == w and rec.saturated is True
    assert rec.heading_error is not None and 0.0 <= rec.heading_error <= math.pi


def test_the_world_moves_a_unicycle_along_the_exact_arc_and_stops_it_when_stale() -> None:
    sc = robotarium("world.command_timeout_s=0.5")
    world = WorldCore(sc, 0)
    assert world.theta is not None
    z0, th0 = world.z.copy(), world.theta.copy()
    world.receive(CmdMsg(2, 0, 0, (0.15, 1.2), 0.0), 0)
    out = world.advance(400_000_000)
    want_z, want_th = unicycle.step(z0[2:3], th0[2:3], np.array([0.15]), np.array([1.2]), 0.4)
    assert world.z[2] == pytest.approx(want_z[0], abs=1e-15)
    assert world.theta[2] == pytest.approx(want_th[0], abs=1e-15)
    assert world.z[0].tolist() == z0[0].tolist()  # no command: it stays
    assert out.truth[-1].theta is not None
    odom = out.odometry[-1]
    assert odom.theta is not None and OdomMsg.decode(odom.encode(), 6).theta == odom.theta
    assert math.hypot(*world.x[2]) == pytest.approx(0.15)
    world.advance(2_000_000_000)  # stale after 0.5 s: zero (v, omega), the robot stops
    stopped = world.z[2].copy()
    world.advance(3_000_000_000)
    assert world.z[2].tolist() == stopped.tolist() and world.stale[2]


def test_a_unicycles_odometry_computed_ahead_is_its_pose_at_the_tick() -> None:
    """With world.odom_lead_s > 0 the world computes a robot's odometry before its tick, by
    integrating the pose along the arc of the (v, omega) it holds and of the command that
    will act in between: it equals the pose the world then has at the tick (exact up to
    the rounding of one arc split in two)."""
    sc = robotarium("world.odom_lead_s=0.01", "control.actuation_delay_s=0.004")
    world = WorldCore(sc, 0)
    assert world.theta is not None and world.odom_lead_ns == 10_000_000
    tick0 = world._tick_ns[2]  # robot 2's first tick (the sample for the next is ahead)
    world.receive(CmdMsg(2, 0, tick0, (0.15, 1.2), 0.0), tick0)  # acts at tick0 + 4 ms
    period = sc.control.period_ns
    tick1 = tick0 + period
    out = world.advance(tick1 - 1)  # past the sample instant (tick1 - 10 ms), before tick1
    sent = [o for o in out.odometry if o.robot == 2 and o.stamp_ns == tick1]
    assert len(sent) == 1 and sent[0].theta is not None
    world.advance(tick1)
    assert world.theta is not None
    assert sent[0].z == pytest.approx(tuple(world.z[2]), abs=1e-14)
    assert sent[0].theta[0] == pytest.approx(float(world.theta[2]), abs=1e-14)
    assert sent[0].x == pytest.approx(tuple(world.x[2]), abs=1e-14)
    assert math.hypot(*sent[0].x) == pytest.approx(0.15)  # moving: the command acted


def test_a_unicycles_odometry_keeps_its_heading() -> None:
    msg = OdomMsg(7, 1, (0.0, 1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 0.0), (0.25, -0.5))
    o = Odometry.of(msg, 1)
    assert o.theta == -0.5 and o.z.tolist() == [2.0, 3.0] and o.z.dtype == np.float64
    own = Odometry.of(OdomMsg(7, 1, (2.0, 3.0), (0.0, 0.0), (-0.5,), 1), 1)
    assert own.theta == -0.5 and own.z.tolist() == [2.0, 3.0]


def test_the_double_integrator_has_no_heading() -> None:
    sc = load_scenario("hexagon")
    world = WorldCore(sc, 0)
    out = world.advance(100_000_000)
    assert world.theta is None and out.truth[0].theta is None
    assert out.odometry[0].theta is None
    assert OdomMsg.decode(out.odometry[0].encode(), 6).theta is None


def test_odometry_at_a_rate_and_the_truth_carry_every_unicycles_heading() -> None:
    sc = robotarium("world.odom_rate_hz=100")
    world = WorldCore(sc, 0)
    world.receive(CmdMsg(1, 0, 0, (0.1, 0.8), 0.0), 0)
    out = world.advance(55_000_000)
    assert out.truth[0].x.shape == (sc.robots, 2)  # at t0 too: at rest, a 2-vector each
    sample = out.odometry[-1]
    assert sample.robot is None and sample.stamp_ns == 50_000_000  # every robot's, at 50 ms
    assert sample.theta is not None and len(sample.theta) == sc.robots
    world2 = WorldCore(sc, 0)  # the same world, up to the sample instant
    world2.receive(CmdMsg(1, 0, 0, (0.1, 0.8), 0.0), 0)
    world2.advance(sample.stamp_ns)
    assert world2.theta is not None
    assert sample.theta == tuple(world2.theta.tolist())
    assert sample.theta[1] != sample.theta[0]  # robot 1 turned
    # the world's own truth sample at that instant carries the headings, and its record too
    (ts,) = (ts for ts in out.truth if ts.at_ns == sample.stamp_ns)
    assert ts.theta is not None and ts.theta.tolist() == list(sample.theta)
    rec = truth_message(0.05, ts.z, ts.x, list(ts.peak), ts.theta)
    assert rec["theta"] == list(sample.theta)


@pytest.mark.parametrize("th", [0.0, 0.3])
def test_the_agents_virtual_velocity_carries_its_commands_from_tick_to_tick(th: float) -> None:
    sc = robotarium("control.passivity=none")
    core = AgentCore(sc, 0, 0)
    period = sc.control.period_ns
    core.on_odometry(Odometry(0, np.array([0.5, 0.1]), np.zeros(2), th))  # 0: exactly
    for j in core.known:  # every neighbour near its place: a small input, not clipped
        core.on_neighbour(StateMsg(j, 0, 0, (0.4, 0.1), (0.0, 0.0)), 0)
    out = core.decide(0)
    assert out is not None and out.diag.record.saturated is False
    u = np.array(out.diag.record.u)
    twin = VirtualDrive(sc, 0)
    twin.advance(0)
    want = twin.command(th, u, 0.0)  # the command for this heading, not another
    assert out.cmd.u == pytest.approx((want.v, want.omega), abs=1e-12)
    core.on_odometry(Odometry(period, np.array([0.5, 0.1]), np.zeros(2), th))
    out = core.decide(period)
    assert out is not None
    state = core.state(period)
    assert state is not None
    # the virtual velocity now is the double integrator's under the first tick's input
    _, xi = di_step(np.zeros((1, 2)), np.zeros((1, 2)), u[None, :], twin.damping, period * 1e-9)
    assert state.x == pytest.approx(tuple(xi[0]), rel=1e-12) and abs(state.x[0]) > 1e-3


def test_a_unicycles_odometry_computed_ahead_stops_it_at_a_timeout_in_between() -> None:
    sc = robotarium("world.odom_lead_s=0.01", "world.command_timeout_s=0.05")
    world = WorldCore(sc, 0)
    period = sc.control.period_ns
    tick0 = world._tick_ns[2]
    tick = tick0 + 3 * period  # its odometry is computed 10 ms before; the timeout between
    stamp = tick - 5_000_000 - 50_000_000  # the command goes stale 5 ms before the tick
    world.receive(CmdMsg(2, 0, stamp, (0.15, 1.2), 0.0), stamp)
    out = world.advance(tick - 1)
    (sent,) = (o for o in out.odometry if o.robot == 2 and o.stamp_ns == tick)
    assert world.stale[2] and sent.theta is not None
    world.advance(tick)
    assert world.theta is not None
    assert sent.z == pytest.approx(tuple(world.z[2]), abs=1e-14)
    assert sent.theta[0] == pytest.approx(float(world.theta[2]), abs=1e-14)
    assert sent.x == (0.0, 0.0) == tuple(world.x[2])  # stopped since the timeout


def test_the_smallest_projection_distance_runs_and_turns_at_the_limit() -> None:
    """projection_distance_m may be any positive number: at 5e-324 m the mapping's omega
    overflows to +-inf, which is its exact limit, clipped to the turn rate (found by the
    schema's property test; the overflow warning was an error)."""
    import warnings

    from delayfleet.launch.sim import simulate
    from delayfleet.scenario import load_scenario

    sc = load_scenario(
        "hexagon",
        ["robot.model=unicycle", "robot.projection_distance_m=5e-324", "run.duration_s=0.5"],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = simulate(sc)
    assert result.diverged is None and result.ticks > 0
    v, w = unicycle.si_to_uni(np.array([[0.0, 1.0]]), np.array([0.0]), 5e-324)
    assert v.tolist() == [0.0] and w.tolist() == [np.inf]
