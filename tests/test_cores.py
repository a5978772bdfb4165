"""The role cores on their own: agent, world, relay, driven call by call without a bus,
a router or a clock (each test runs in milliseconds)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from delayfleet.agent.core import CLOCK_RACE_NS, HISTORY, NOT_RECORDED, AgentCore, Odometry
from delayfleet.agent.law import nominal_input
from delayfleet.dynamics import step
from delayfleet.errors import ScenarioError
from delayfleet.netem.core import (
    BATCH_GROUP_NS,
    BATCH_LEAD_NS,
    RelayCore,
    TickBatches,
    release_targets_ns,
)
from delayfleet.netem.links import LinkModel
from delayfleet.scenario import (
    DelaySpec,
    JitterSpec,
    LinkSpec,
    Scenario,
    parse_scenario,
)
from delayfleet.wire import CmdMsg, OdomMsg, StateMsg
from delayfleet.world.core import WorldCore, WorldEvent, WorldOutput
from tests.conftest import MEASURED_DIAG, hexagon, triangle_data

MS = 1_000_000
T0 = 5_000_000_000


def tri(**sections: dict[str, Any]) -> Scenario:
    data = triangle_data()
    for name, values in sections.items():
        data.setdefault(name, {}).update(values)
    return parse_scenario(data)


def odom(stamp: int, z: tuple[float, float], x: tuple[float, float]) -> Odometry:
    return Odometry(stamp, np.array(z), np.array(x))


# ----------------------------------------------------------------------------- agent core


def test_agent_ticks_on_its_phase_and_counts_skipped_slots() -> None:
    sc = tri()  # 50 Hz, spread phases: robot 1 ticks a third of a period after robot 0
    core = AgentCore(sc, 1, T0)
    period = sc.control.period_ns
    assert core.next_due_ns == T0 + period // 3
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    due = core.next_due_ns
    out = core.decide(due + 2 * period + period // 2)  # two and a half periods late
    assert out is not None
    assert core.missed == 2
    assert out.diag.fields["missed_ticks"] == 2
    assert out.diag.fields["tick_late_ms"] == pytest.approx((period // 2) * 1e-6)
    assert core.next_due_ns == due + 3 * period  # the lost slots are skipped, not replayed
    out = core.decide(core.next_due_ns)
    assert out is not None and out.diag.fields["tick_late_ms"] == 0.0 and core.missed == 2


def test_agent_without_odometry_sends_nothing_but_keeps_its_schedule() -> None:
    sc = tri()
    core = AgentCore(sc, 0, T0)
    assert core.state(T0) is None
    assert core.decide(T0) is None
    assert core.ticks == 0 and core.next_due_ns == T0 + sc.control.period_ns
    assert core.blind_ticks == 1 and core.missed == 0  # counted, and not as missed
    assert core.decide(core.next_due_ns) is None
    assert core.blind_ticks == 2  # each blind tick counts


def test_agent_command_is_stamped_with_the_tick_and_its_state_with_the_odometry() -> None:
    sc = tri()
    core = AgentCore(sc, 0, T0)
    core.on_odometry(odom(T0 - 3 * MS, (0.1, 0.2), (0.01, -0.02)))
    state, out = core.tick(T0)
    assert state == StateMsg(0, 0, T0, (0.1, 0.2), (0.01, -0.02))
    assert out is not None and out.cmd.stamp_ns == T0 and out.cmd.tick == 0
    assert out.diag.fields["odom_age_ms"] == pytest.approx(3.0)
    assert out.diag.fields["prediction_ms"] == 0.0  # predict_state is off by default


def test_a_core_told_to_build_no_diagnostics_sends_a_placeholder_that_cannot_pass_for_one() -> None:
    """Without a recorder the simulator's agents build no diagnostics record: the tick's
    message carries the one placeholder, whose status says so and whose every number is
    NaN or zero, so that nothing could mistake it for a tick's record (its deliveries, which
    the link tally needs, are still the tick's own)."""
    core = AgentCore(tri(), 0, T0, diagnostics=False)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    core.on_neighbour(StateMsg(1, 0, T0 - 5 * MS, (-1.0, -0.5), (0.0, 0.0)), T0 - MS)
    out = core.decide(T0)
    assert out is not None and out.cmd.tick == 0  # the command is the tick's
    rec = out.diag.record
    assert rec is NOT_RECORDED
    assert rec.status == rec.solver_status == "not_recorded"
    numbers = [rec.t, *rec.u_hat, *rec.u_t, rec.sigma, *rec.u, rec.h, rec.energy, rec.constraint]
    assert all(math.isnan(v) for v in numbers), numbers
    assert (rec.robot, rec.tick, rec.damping, rec.iterations, rec.solve_time_us) == (0, 0, 0, 0, 0)
    assert rec.neighbours == 0 and rec.neighbour_z is None
    assert [src for src, _ in out.diag.deliveries] == [1]


def test_agent_keeps_the_newest_odometry() -> None:
    core = AgentCore(tri(), 0, T0)
    core.on_odometry(odom(T0, (1.0, 0.0), (0.0, 0.0)))
    core.on_odometry(odom(T0 - MS, (2.0, 0.0), (0.0, 0.0)))  # older: ignored
    assert core.odometry is not None and core.odometry.z[0] == 1.0


def test_odometry_of_a_world_message_is_the_robots_own_part() -> None:
    msg = OdomMsg(T0, 3, (0.0, 1.0, -1.0, -0.5, 1.0, -0.4), (0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    o = Odometry.of(msg, 1)
    assert o.stamp_ns == T0
    assert o.z.tolist() == [-1.0, -0.5] and o.x.tolist() == [0.3, 0.4]
    assert o.z.dtype == np.float64 and o.x.dtype == np.float64
    assert Odometry.of(msg, 2).x.tolist() == [0.5, 0.6]


def test_odometry_of_a_robots_own_message_is_that_message_and_no_other_robots() -> None:
    msg = OdomMsg(T0, 7, (-1.0, -0.5), (0.3, 0.4), None, 1)
    o = Odometry.of(msg, 1)
    assert (o.stamp_ns, o.z.tolist(), o.x.tolist()) == (T0, [-1.0, -0.5], [0.3, 0.4])
    with pytest.raises(ValueError, match="odometry of robot 1 given to robot 2"):
        Odometry.of(msg, 2)


def test_diagnostics_give_each_neighbours_age_and_the_stale_ones() -> None:
    core = AgentCore(tri(control={"neighbour_timeout_s": 0.05}), 0, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    core.on_neighbour(StateMsg(1, 0, T0 - 60 * MS, (-1.0, -0.5), (0.0, 0.0)), T0)
    core.on_neighbour(StateMsg(2, 0, T0 - 20 * MS, (1.0, -0.4), (0.0, 0.0)), T0)
    out = core.decide(T0)
    assert out is not None
    rec = out.diag.record
    assert rec.neighbour_age_ms is not None
    assert sorted(rec.neighbour_age_ms) == [1, 2]
    assert rec.neighbour_age_ms[1] == pytest.approx(60.0)
    assert rec.neighbour_age_ms[2] == pytest.approx(20.0)
    assert rec.stale_neighbours == (1,) and rec.neighbours == 1  # the stale one is left out
    # where it believes each neighbour is, the stale one too (the scene's ghosts)
    assert rec.neighbour_z == {1: (-1.0, -0.5), 2: (1.0, -0.4)}


def _held(sc: Scenario, predict: bool) -> tuple[AgentCore, np.ndarray, float]:
    """A core that has ticked once (so it holds a command) and the command it holds."""
    sc2 = tri(control={"predict_state": predict, "actuation_delay_s": 0.002, "passivity": "none"})
    core = AgentCore(sc2, 0, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.05, 0.0)))
    for j, z in ((1, (-1.0, -0.5)), (2, (1.0, -0.4))):
        core.on_neighbour(StateMsg(j, 0, T0, z, (0.0, 0.0)), T0)
    first = core.decide(T0)
    assert first is not None
    return core, np.array(first.cmd.u), first.cmd.damping


def test_prediction_integrates_the_held_command_over_odometry_age_plus_actuation() -> None:
    sc = tri()
    core, u_held, damping = _held(sc, predict=True)
    period = sc.control.period_ns
    stamp = T0 + period - 3 * MS  # odometry 3 ms old at the tick
    z0, x0 = np.array([0.01, 1.0]), np.array([0.04, 0.01])
    core.on_odometry(Odometry(stamp, z0, x0))
    out = core.decide(T0 + period)
    assert out is not None
    assert out.diag.fields["prediction_ms"] == pytest.approx(3.0 + 2.0)
    _zp, xp = step(z0[None], x0[None], u_held[None], np.array([0.5 + damping]), 0.005)
    assert out.diag.fields["energy"] == pytest.approx(0.5 * float(xp[0] @ xp[0]), rel=1e-12)
    # without prediction the very same inputs use the odometry as it is
    plain, _, _ = _held(sc, predict=False)
    plain.on_odometry(Odometry(stamp, z0, x0))
    out2 = plain.decide(T0 + period)
    assert out2 is not None
    assert out2.diag.fields["energy"] == pytest.approx(0.5 * float(x0 @ x0), rel=1e-12)
    assert out2.diag.fields["prediction_ms"] == 0.0


def test_odometry_stamped_after_now_never_integrates_backwards() -> None:
    """The clock race: odometry sampled after the tick read its clock counts as age 0."""
    sc = tri()
    core, _, _ = _held(sc, predict=True)
    now = T0 + sc.control.period_ns
    core.on_odometry(odom(now + MS, (0.0, 1.0), (0.05, 0.0)))
    out = core.decide(now)
    assert out is not None
    assert out.diag.fields["odom_age_ms"] == 0.0
    assert out.diag.fields["prediction_ms"] == pytest.approx(2.0)  # the actuation delay only


def test_agent_ignores_states_of_robots_that_are_not_neighbours_and_measures_delays() -> None:
    data = triangle_data()
    data["formation"]["edges"] = [[0, 1], [1, 2]]
    core = AgentCore(parse_scenario(data), 0, T0)
    assert core.on_neighbour(StateMsg(2, 0, T0, (0.0, 0.0), (0.0, 0.0)), T0 + MS) is False
    assert core.on_neighbour(StateMsg(1, 0, T0, (0.0, 0.0), (0.0, 0.0)), T0 + 7 * MS) is True
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    out = core.decide(T0 + 10 * MS)
    assert out is not None
    ((src, delay),) = out.diag.deliveries
    assert src == 1 and delay == pytest.approx(7.0)
    assert out.diag.fields["neighbours"] == 1
    again = core.decide(core.next_due_ns)
    assert again is not None and again.diag.deliveries == ()  # reported once


@pytest.mark.parametrize(
    ("passivity", "solver"),
    [("none", "piqp"), ("qp2", "piqp"), ("qp1", "closed_form"), ("dtcbf", "piqp")],
)
@pytest.mark.filterwarnings("error")  # the overflow is expected: numpy must not warn of it
def test_a_non_finite_control_output_becomes_zero_input(passivity: str, solver: str) -> None:
    """An implausible neighbour state overflows the law: whatever the filter does with an
    infinite u_hat (PIQP refuses non-finite input), the robot gets zero input."""
    core = AgentCore(tri(control={"passivity": passivity, "solver": solver}), 0, T0)
    core.on_odometry(odom(T0, (0.0, 0.0), (0.0, 0.0)))
    core.on_neighbour(StateMsg(1, 0, T0, (1e200, 1e200), (0.0, 0.0)), T0)  # overflows the law
    out = core.decide(T0)
    assert out is not None
    assert out.cmd.u == (0.0, 0.0) and out.cmd.damping == 0.0
    if solver == "closed_form":  # the closed forms answer an overflow themselves: zero input
        assert out.diag.fields["status"] == "infeasible"
    else:
        assert out.diag.fields["status"] == "numerical_failure"
        assert core.numerical_failures == 1


def test_same_inputs_give_the_same_outputs() -> None:
    def run() -> list[tuple[Any, ...]]:
        sc = tri(control={"predict_state": True, "actuation_delay_s": 0.001})
        core = AgentCore(sc, 2, T0)
        outs = []
        for k in range(20):
            t = core.next_due_ns
            core.on_odometry(odom(t - MS, (0.01 * k, 1.0), (0.02, 0.01 * k)))
            core.on_neighbour(StateMsg(0, k, t - 40 * MS, (0.0, 0.3 * k), (0.0, 0.0)), t - MS)
            out = core.decide(t)
            assert out is not None
            f = {k2: v for k2, v in out.diag.fields.items() if k2 not in MEASURED_DIAG}
            outs.append((out.cmd, f))
        return outs

    assert run() == run()


def test_agent_robot_id_must_be_one_of_the_fleet() -> None:
    sc = tri()
    for robot in (-1, 3):
        with pytest.raises(ValueError, match=rf"^robot id {robot} out of range 0\.\.2$"):
            AgentCore(sc, robot, T0)
    assert AgentCore(sc, 2, T0).robot == 2


def test_agent_command_and_diagnostics_name_the_robot_tick_and_time() -> None:
    sc = tri()
    core = AgentCore(sc, 2, T0)
    period = sc.control.period_ns
    core.on_odometry(odom(T0, (1.0, -0.4), (0.0, 0.0)))
    ticks, times = [], []
    for _ in range(3):
        now = core.next_due_ns
        out = core.decide(now)
        assert out is not None
        assert out.cmd.robot == 2 and out.cmd.stamp_ns == now
        assert out.diag.robot == 2 and out.diag.stamp_ns == now
        ticks.append((out.cmd.tick, out.diag.fields["tick"]))
        times.append(out.diag.fields["t"])
    assert ticks == [(0, 0), (1, 1), (2, 2)] and core.ticks == 3
    phase = core.phase_ns
    assert times == pytest.approx([(phase + k * period) * 1e-9 for k in range(3)], rel=1e-12)


def test_agent_exactly_one_period_late_skips_one_slot_and_counts_every_skip() -> None:
    sc = tri()
    core = AgentCore(sc, 0, T0)
    period = sc.control.period_ns
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    out = core.decide(T0 + period)  # the T0 slot, exactly one period late
    assert out is not None and core.missed == 1
    assert out.diag.fields["tick_late_ms"] == 0.0
    assert core.next_due_ns == T0 + 2 * period
    out = core.decide(T0 + 5 * period)  # the 2-period slot, three periods late
    assert out is not None and core.missed == 4 and out.diag.fields["missed_ticks"] == 4
    assert core.next_due_ns == T0 + 6 * period


def test_agent_late_at_the_end_counts_no_slot_after_the_run_as_missed() -> None:
    # a tick that wakes periods late near the end ticks the run's last slot and counts
    # only the slots before it: ticks + missed never exceed the run's slots (a fleet
    # agent that woke 3 periods late at the end once reported 252 of 250)
    sc = tri()
    period = sc.control.period_ns
    end = T0 + 10 * period + 1  # slots 0..10 of robot 0 (phase 0) lie in [T0, end)
    core = AgentCore(sc, 0, T0, end_ns=end)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    for _ in range(9):  # slots 0..8 on time
        assert core.decide(core.next_due_ns) is not None
    out = core.decide(T0 + 9 * period + 3 * period + 1)  # slot 9 woken 3 periods late
    assert out is not None
    assert core.missed == 1  # slot 9 skipped; slot 10 ticked now; 11, 12 are after the end
    assert out.diag.fields["tick_late_ms"] == pytest.approx((2 * period + 1) * 1e-6)
    assert core.next_due_ns > end
    assert core.ticks + core.missed == 11
    # without an end the same wake counts the lost slots as before
    free = AgentCore(sc, 0, T0)
    free.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    for _ in range(9):
        free.decide(free.next_due_ns)
    free.decide(T0 + 9 * period + 3 * period + 1)
    assert free.missed == 3


def test_a_late_tick_uses_its_odometry_not_the_next_ticks_already_there() -> None:
    core = AgentCore(tri(), 0, T0)
    core.on_odometry(odom(T0 + 20 * MS, (1.0, 0.0), (0.0, 0.0)))  # for the tick at 20 ms
    core.on_odometry(odom(T0 + 40 * MS, (2.0, 0.0), (0.0, 0.0)))  # next tick's, sent ahead
    core.slot = 1
    state = core.state(T0 + 32 * MS)  # the 20 ms tick, 12 ms late
    assert state is not None and state.z == (1.0, 0.0)
    core.decide(T0 + 32 * MS)
    assert core.odometry is not None and core.odometry.stamp_ns == T0 + 20 * MS
    assert core.state(T0 + 40 * MS) is not None and core.odometry.stamp_ns == T0 + 40 * MS


def test_agent_odometry_of_the_same_stamp_replaces_the_one_held() -> None:
    core = AgentCore(tri(), 0, T0)
    core.on_odometry(odom(T0, (1.0, 0.0), (0.0, 0.0)))
    core.on_odometry(odom(T0, (2.0, 0.0), (0.0, 0.0)))
    assert core.odometry is not None and core.odometry.z[0] == 2.0


def test_agent_law_uses_each_neighbours_position_as_sent() -> None:
    sc = tri(control={"passivity": "none"})
    core = AgentCore(sc, 0, T0)
    core.on_odometry(odom(T0, (0.1, 0.9), (0.0, 0.0)))
    zn = {1: (-1.2, -0.3), 2: (0.8, -0.6)}
    for j, z in zn.items():
        core.on_neighbour(StateMsg(j, 0, T0, z, (0.0, 0.0)), T0)
    out = core.decide(T0)
    assert out is not None
    d = dict(sc.formation.neighbours(0))
    expected = nominal_input(
        np.array([0.1, 0.9]), np.array([zn[1], zn[2]]), np.array([d[1], d[2]]), 1.0
    )
    assert out.cmd.u == pytest.approx(tuple(expected.tolist()), rel=1e-12)


def test_agent_whole_second_actuation_delay_and_neighbour_timeout_are_exact() -> None:
    sc = tri(control={"predict_state": True, "actuation_delay_s": 1.0, "neighbour_timeout_s": 1.0})
    core = AgentCore(sc, 0, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    core.on_neighbour(StateMsg(1, 0, T0 - 10**9, (-1.0, -0.5), (0.0, 0.0)), T0)  # 1 s: used
    core.on_neighbour(StateMsg(2, 0, T0 - 10**9 - 1, (1.0, -0.4), (0.0, 0.0)), T0)  # stale
    out = core.decide(T0)
    assert out is not None
    assert out.diag.fields["prediction_ms"] == 10**9 * 1e-6
    assert out.diag.fields["stale_neighbours"] == [2] and out.diag.fields["neighbours"] == 1


def _split_qp2() -> Scenario:
    """qp2 (closed form) holding its sigma as extra damping (hold = split), with state
    prediction over a 2 ms actuation delay."""
    return tri(
        control={
            "passivity": "qp2",
            "hold": "split",
            "solver": "closed_form",
            "h0": 0.0,
            "kappa": 1e-3,
            "predict_state": True,
            "actuation_delay_s": 0.002,
        }
    )


def _far_neighbours(core: AgentCore) -> None:
    """Robot 0's neighbours 1 and 2, far below it, heard from at T0."""
    for j, z in ((1, (-1.0, -3.5)), (2, (1.0, -3.4))):
        core.on_neighbour(StateMsg(j, 0, T0, z, (0.0, 0.0)), T0)


def test_prediction_integrates_with_the_held_extra_damping() -> None:
    """qp2 with hold = split holds its sigma as extra damping: the prediction of the next
    tick integrates with the robot's damping plus that (and none before the first)."""
    sc = _split_qp2()
    core = AgentCore(sc, 0, T0)
    core.on_odometry(odom(T0 - 3 * MS, (0.0, 1.0), (0.0, -1.0)))
    _far_neighbours(core)
    first = core.decide(T0)
    assert first is not None
    x_first = np.exp(-0.5 * 0.005) * -1.0  # no held input, no held damping yet
    assert first.diag.fields["energy"] == pytest.approx(0.5 * x_first * x_first, rel=1e-12)
    u_held, damping = np.array(first.cmd.u), first.cmd.damping
    assert damping > 1.0  # the filter was active: sigma is held as damping
    period = sc.control.period_ns
    z0, x0 = np.array([0.0, 0.99]), np.array([0.0, -0.5])
    core.on_odometry(Odometry(T0 + period - 3 * MS, z0, x0))
    out = core.decide(T0 + period)
    assert out is not None
    _zp, xp = step(z0[None], x0[None], u_held[None], 0.5 + damping, 0.005)
    assert out.diag.fields["energy"] == pytest.approx(0.5 * float(xp[0] @ xp[0]), rel=1e-12)


def test_prediction_replays_every_command_sent_since_the_odometry() -> None:
    """Odometry two periods old: the prediction integrates no input until the first
    command acts (tick + actuation delay), then each command until the next one acts, to
    the instant this tick's command will act; not the last command over the whole age."""
    act = 2 * MS
    sc = tri(control={"passivity": "none", "predict_state": True, "actuation_delay_s": 0.002})
    core = AgentCore(sc, 0, T0)
    period = sc.control.period_ns
    z0, x0 = np.array([0.0, 1.0]), np.array([0.1, -0.2])
    core.on_odometry(Odometry(T0, z0, x0))
    _far_neighbours(core)
    sent = []
    for k in range(2):
        out = core.decide(T0 + k * period)
        assert out is not None
        sent.append(np.array(out.cmd.u))
    assert not np.allclose(sent[0], sent[1])  # two different inputs to replay
    out = core.decide(T0 + 2 * period)
    assert out is not None and out.diag.fields["prediction_ms"] == pytest.approx(42.0)
    a = sc.robot.damping
    zp, x = step(z0[None], x0[None], np.zeros((1, 2)), a, act * 1e-9)
    zp, x = step(zp, x, sent[0][None], a, period * 1e-9)
    zp, x = step(zp, x, sent[1][None], a, period * 1e-9)
    assert out.diag.fields["energy"] == pytest.approx(0.5 * float(x[0] @ x[0]), rel=1e-12)
    _, x_last = step(z0[None], x0[None], sent[1][None], a, (2 * period + act) * 1e-9)
    assert abs(float(x_last[0] @ x_last[0]) - float(x[0] @ x[0])) > 1e-6  # not the old way


@pytest.mark.filterwarnings("error")  # the overflow is expected: numpy must not warn of it
def test_an_overflow_in_one_component_only_is_a_numerical_failure_too() -> None:
    core = AgentCore(tri(control={"passivity": "none", "predict_state": True}), 0, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    # |diff|^2 ~ 1e308 is finite, times diff_x it is not; diff_y = 0: u = (+-inf, finite)
    core.on_neighbour(StateMsg(1, 0, T0, (1e154, 1.0), (0.0, 0.0)), T0)
    core.on_neighbour(StateMsg(2, 0, T0, (1.0, -0.4), (0.0, 0.0)), T0)
    out = core.decide(T0)
    assert out is not None
    assert not math.isfinite(out.diag.record.u_hat[0])
    assert math.isfinite(out.diag.record.u_hat[1])
    assert out.cmd.u == (0.0, 0.0) and out.diag.fields["status"] == "numerical_failure"
    again = core.decide(core.next_due_ns)  # still the same neighbour state: fails again
    assert again is not None and core.numerical_failures == 2
    # after a failure the held input is zero: the prediction integrates no input
    core.on_neighbour(StateMsg(1, 1, core.next_due_ns, (-1.0, -0.5), (0.0, 0.0)), T0)
    ok = core.decide(core.next_due_ns)
    assert ok is not None and ok.diag.fields["status"] != "numerical_failure"
    assert ok.diag.fields["energy"] == 0.0


def test_inputs_the_qp_refuses_are_reported_as_such() -> None:
    core = AgentCore(tri(control={"passivity": "qp2", "solver": "piqp"}), 0, T0)
    core.on_odometry(odom(T0, (0.0, 0.0), (0.3, 0.4)))
    core.on_neighbour(StateMsg(1, 0, T0, (1e200, 1e200), (0.0, 0.0)), T0)  # overflows the law
    out = core.decide(T0)
    assert out is not None
    f = out.diag.fields
    assert f["status"] == "numerical_failure" and f["solver_status"] == "invalid_input"
    assert f["iterations"] == 0 and f["solve_time_us"] == f["solve_cpu_us"] == 0.0
    assert f["energy"] == pytest.approx(0.125, rel=1e-12)  # |x|^2 / 2 at the tick
    assert f["neighbours"] == 1  # robot 2 was never heard from


# ----------------------------------------------------------------------------- world core


MOVING = [[0.1, 0.0], [0.0, -0.2], [0.3, 0.4]]  # start velocities of the triangle [m/s]


def world(**sections: dict[str, Any]) -> tuple[Scenario, WorldCore]:
    sc = tri(**sections)
    return sc, WorldCore(sc, T0)


def cmd(robot: int, stamp: int, u: tuple[float, float], damping: float = 0.0) -> CmdMsg:
    return CmdMsg(robot, 0, stamp, u, damping)


def test_world_integrates_a_held_command_exactly_from_its_act_instant() -> None:
    sc, w = world(control={"actuation_delay_s": 0.005})
    out = WorldOutput()
    w.advance(T0, out)
    w.receive(cmd(0, T0 + MS, (0.3, -0.1)), T0 + 2 * MS)  # acts at T0 + 6 ms
    w.advance(T0 + 10 * MS, out)
    z0 = np.array(sc.start.positions)
    x0 = np.zeros((3, 2))
    a = np.full(3, sc.robot.damping)
    z1, x1 = step(z0, x0, np.zeros((3, 2)), a, 0.006)
    u = np.zeros((3, 2))
    u[0] = (0.3, -0.1)
    z2, x2 = step(z1, x1, u, a, 0.004)
    np.testing.assert_allclose(w.z, z2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(w.x, x2, rtol=0, atol=1e-15)


def test_the_run_ends_in_a_record_with_the_energy_peak_since_the_last() -> None:
    """A record grid that does not divide the run (1 Hz, 2.5 s): finish records the end,
    with the peak since the grid's last record; nothing when the end is on the grid, or
    when a divergence was recorded already."""
    _sc, w = world(world={"record_hz": 1.0, "command_timeout_s": 10.0})
    for i in range(3):  # pushed along, faster and faster: the peak is at the end
        w.receive(cmd(i, T0, (0.4, 0.0)), T0)
    out = w.advance(T0 + 2500 * MS)
    assert [t.at_ns for t in out.truth] == [T0, T0 + 1000 * MS, T0 + 2000 * MS]
    end = w.finish().truth
    assert [t.at_ns for t in end] == [T0 + 2500 * MS]
    np.testing.assert_array_equal(end[0].peak, 0.5 * np.einsum("ij,ij->i", w.x, w.x))
    assert np.all(end[0].peak > out.truth[-1].peak)  # past the last grid record's
    assert w.finish().truth == []  # taken: not twice
    _sc, on_grid = world(world={"record_hz": 1.0})
    assert [t.at_ns for t in on_grid.advance(T0 + 2000 * MS).truth][-1] == T0 + 2000 * MS
    assert on_grid.finish().truth == []


def test_a_command_cannot_act_before_it_arrives() -> None:
    _sc, w = world()  # actuation delay 0: acts at max(stamp, arrival)
    w.advance(T0 + 10 * MS)
    w.receive(cmd(1, T0, (1.0, 0.0)), T0 + 10 * MS)
    w.advance(T0 + 20 * MS)
    x1 = float(np.exp(-0.5 * 0.01) * 0 + (1 - np.exp(-0.5 * 0.01)) / 0.5)
    assert w.x[1, 0] == pytest.approx(x1, rel=1e-12)


def test_stale_commands_zero_the_input_at_exactly_the_timeout_and_recover() -> None:
    _sc, w = world(world={"command_timeout_s": 0.1})
    out = WorldOutput()
    for i in range(3):
        w.receive(cmd(i, T0, (0.2, 0.0), 0.3), T0)
    w.advance(T0 + 40 * MS, out)
    for i in (1, 2):
        w.receive(cmd(i, T0 + 50 * MS, (0.2, 0.0)), T0 + 50 * MS)
    w.advance(T0 + 100 * MS - 1, out)
    assert not any(w.stale) and out.events == []
    w.advance(T0 + 200 * MS, out)
    faults = [e for e in out.events if e.kind == "fault"]
    assert [(e.robot, e.at_ns) for e in faults] == [
        (0, T0 + 100 * MS),
        (1, T0 + 150 * MS),
        (2, T0 + 150 * MS),
    ]
    assert "last command 100 ms ago" in faults[0].detail
    assert w.u[0].tolist() == [0.0, 0.0] and w.extra[0] == 0.0 and w.faults == 3
    w.receive(cmd(0, T0 + 210 * MS, (0.1, 0.0)), T0 + 210 * MS)
    w.advance(T0 + 220 * MS, out)
    assert (out.events[-1].kind, out.events[-1].robot) == ("recovered", 0)
    assert out.events[-1].at_ns == T0 + 210 * MS
    assert w.u[0].tolist() == [0.1, 0.0] and not w.stale[0]


def _commanded_at_t0() -> tuple[WorldCore, WorldOutput]:
    """A triangle's world with a 0.25 s command timeout, every robot's command (0.2, 0)
    m/s^2 received at t0, and an output to collect its events in."""
    _sc, w = world(world={"command_timeout_s": 0.25})
    for i in range(3):
        w.receive(cmd(i, T0, (0.2, 0.0)), T0)
    return w, WorldOutput()


def test_a_robot_whose_agent_ended_is_zeroed_then_not_at_its_timeout() -> None:
    """The launcher saw agent 1's process end at 30 ms: its input is zeroed from then (a
    fault saying why), not held for the command timeout; an instant already passed means
    now; the others are untouched."""
    w, out = _commanded_at_t0()
    w.advance(T0 + 20 * MS, out)
    w.expire(1, T0 + 30 * MS, "its agent's process ended, code 1")
    w.advance(T0 + 40 * MS, out)
    (fault,) = [e for e in out.events if e.kind == "fault"]
    assert (fault.robot, fault.at_ns) == (1, T0 + 30 * MS)
    assert fault.detail == "commands stale (its agent's process ended, code 1): input zeroed"
    assert w.u[1].tolist() == [0.0, 0.0] and w.u[0].tolist() == [0.2, 0.0] and w.stale[1]
    w.expire(2, T0, "late word")  # in the past: from now on
    w.advance(T0 + 41 * MS, out)
    assert (out.events[-1].robot, out.events[-1].at_ns) == (2, T0 + 40 * MS)
    w.expire(1, T0 + 50 * MS, "again")  # already stale: nothing more
    w.advance(T0 + 60 * MS, out)
    assert [e.robot for e in out.events if e.kind == "fault"] == [1, 2]


def test_a_dead_agents_last_command_taken_with_the_word_of_its_end_does_not_undo_it() -> None:
    """The last command and the launcher's word of the agent's exit drained in one step (a
    late world): the command is taken (in time order) and the end still holds; a command
    from after the end would be a recovery (none comes from a dead agent)."""
    w, out = _commanded_at_t0()
    w.advance(T0 + 20 * MS, out)
    w.receive(cmd(0, T0 + 28 * MS, (0.3, 0.0)), T0 + 29 * MS)  # its last, then it died
    w.expire(0, T0 + 30 * MS, "its agent's process ended, code -9")
    w.advance(T0 + 40 * MS, out)
    (fault,) = [e for e in out.events if e.kind == "fault"]
    assert (fault.robot, fault.at_ns) == (0, T0 + 30 * MS) and w.stale[0]
    assert "its agent's process ended" in fault.detail
    w.receive(cmd(1, T0 + 45 * MS, (0.2, 0.0)), T0 + 45 * MS)
    w.expire(1, T0 + 41 * MS, "ended")
    w.receive(cmd(1, T0 + 50 * MS, (0.2, 0.0)), T0 + 50 * MS)  # after its end: recovers
    w.advance(T0 + 60 * MS, out)
    kinds = [(e.kind, e.robot) for e in out.events if e.robot == 1]
    assert kinds == [("fault", 1), ("recovered", 1)] and not w.stale[1]


def test_after_a_stall_the_stalled_interval_is_integrated_as_it_happened() -> None:
    """The world process stopped for 2 s (SIGSTOP): when it resumes, a command that arrives
    now must not act over the stall. The robot went stale at its old deadline, free and
    damped from then on, and recovers at the new command's arrival."""
    sc, w = world(world={"command_timeout_s": 0.25})
    w.receive(cmd(0, T0, (0.5, 0.0)), T0)
    w.advance(T0 + 10 * MS)
    w.receive(cmd(0, T0 + 2010 * MS, (0.5, 0.0)), T0 + 2010 * MS)  # after the stall
    out = w.advance(T0 + 2010 * MS)
    assert [(e.kind, e.robot, e.at_ns) for e in out.events if e.robot == 0] == [
        ("fault", 0, T0 + 250 * MS),
        ("recovered", 0, T0 + 2010 * MS),
    ]
    a = np.full(3, sc.robot.damping)
    u = np.zeros((3, 2))
    u[0] = (0.5, 0.0)
    z = np.array(sc.start.positions)
    z1, x1 = step(z, np.zeros((3, 2)), u, a, 0.25)
    z2, x2 = step(z1, x1, np.zeros((3, 2)), a, 1.76)
    np.testing.assert_allclose(w.z[0], z2[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.x[0], x2[0], rtol=0, atol=1e-12)


def test_a_robot_that_never_commands_gets_a_fault_at_t0_plus_the_timeout() -> None:
    _sc, w = world(world={"command_timeout_s": 0.05})
    out = w.advance(T0 + 60 * MS)
    assert [(e.kind, e.robot, e.at_ns) for e in out.events] == [
        ("fault", i, T0 + 50 * MS) for i in range(3)
    ]
    assert "no command yet" in out.events[0].detail


def test_truth_on_the_record_grid_and_odometry_with_rate_and_latency() -> None:
    _sc, w = world(world={"record_hz": 100.0, "odom_rate_hz": 500.0, "odom_latency_s": 0.003})
    out = w.advance(T0 + 25 * MS + 1)
    assert [s.at_ns - T0 for s in out.truth] == [0, 10 * MS, 20 * MS]
    assert [o.stamp_ns - T0 for o in out.odometry] == [
        0,
        2 * MS,
        4 * MS,
        6 * MS,
        8 * MS,
        10 * MS,
        12 * MS,
        14 * MS,
        16 * MS,
        18 * MS,
        20 * MS,
        22 * MS,
    ]
    out2 = w.advance(T0 + 27 * MS)
    assert [o.stamp_ns - T0 for o in out2.odometry] == [24 * MS]


def _per_tick_samples(w: WorldCore, until_ms: int) -> list[tuple[int | None, int, int]]:
    out = [w.advance(T0 + t * MS).odometry for t in range(until_ms + 1)]
    return [(o.robot, o.stamp_ns - T0, o.step) for odom in out for o in odom]


def test_without_an_odometry_rate_each_robot_is_sampled_once_at_each_of_its_ticks() -> None:
    sc, w = world()  # 3 robots at 50 Hz, phases spread: 0, 6.67, 13.33 ms
    assert sc.world.odom_rate_hz == 0
    got = _per_tick_samples(w, 45)
    phase = [0, 6_666_666, 13_333_333]
    want = sorted(
        ((i, phase[i] + k * 20 * MS, k) for i in range(3) for k in range(3)),
        key=lambda r: r[1],
    )
    assert got == [r for r in want if r[1] <= 45 * MS]
    o = w.advance(T0 + 60 * MS).odometry[
        -1
    ]  # robot 0 at 60 ms; each carries its robot's state only
    assert (o.robot, len(o.z), len(o.x)) == (0, 2, 2)
    assert o.z == tuple(w.z[0].tolist()) and o.x == tuple(w.x[0].tolist())


def _released(w: WorldCore, until_ms: int) -> list[tuple[int, int, int, int]]:
    """(released at [ms], robot, stamp - T0 [ns], tick) of the per-tick odometry."""
    return [
        (t, int(o.robot or 0), o.stamp_ns - T0, o.step)
        for t in range(until_ms + 1)
        for o in w.advance(T0 + t * MS).odometry
    ]


def test_per_tick_odometry_leaves_the_lead_before_the_tick_stamped_with_the_tick() -> None:
    _sc, w = world(world={"odom_lead_s": 0.002})
    # robot 1's tick 0 at 6.67 ms is computed at 4.67 ms (out at the 5 ms advance), robot
    # 2's at 11.33 ms; robot 0's first tick is at t0 (never computed before the start)
    assert _released(w, 30) == [
        (0, 0, 0, 0),
        (5, 1, 6_666_666, 0),
        (12, 2, 13_333_333, 0),
        (18, 0, 20 * MS, 1),
        (25, 1, 26_666_666, 1),
    ]


def test_per_tick_odometry_is_the_state_at_the_tick_under_the_inputs_the_world_holds() -> None:
    _sc, w = world(
        world={"odom_lead_s": 0.004},
        start={"velocities": MOVING},
        control={"actuation_delay_s": 0.001},
    )
    w.advance(T0)
    w.receive(cmd(1, T0 + 2 * MS, (0.5, -0.25)), T0 + 2 * MS)  # acts at 3 ms
    w.advance(T0 + 2 * MS + 500_000)  # robot 1's is computed at 2.67 ms, for 6.67 ms
    (o,) = w.advance(T0 + 3 * MS).odometry
    assert (o.robot, o.stamp_ns) == (1, T0 + 6_666_666)
    w.advance(T0 + 6_666_666)  # the truth at the tick, integrated in pieces
    assert o.z == pytest.approx(tuple(w.z[1].tolist()), rel=1e-12, abs=1e-15)
    assert o.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12, abs=1e-15)
    assert w.odom_corrections == 0


def test_a_command_arriving_after_the_odometry_left_sends_it_again_corrected() -> None:
    _sc, w = world(world={"odom_lead_s": 0.004}, start={"velocities": [[0.0, 0.0]] * 3})
    w.advance(T0 + 3 * MS)  # robot 1's odometry for 6.67 ms left at 2.67 ms: at rest
    w.receive(cmd(1, T0 + 4 * MS, (1.0, 0.0)), T0 + 4 * MS)  # acts at once, before the tick
    (again,) = [o for o in w.advance(T0 + 4 * MS).odometry if o.robot == 1]
    assert (again.stamp_ns, again.step, w.odom_corrections) == (T0 + 6_666_666, 0, 1)
    w.advance(T0 + 6_666_666)
    assert again.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12)
    assert again.x[0] > 0.0  # the command's effect is in it


# (ms after t0 it leaves, robot, its tick's stamp - t0 [ns]) of the triangle's per-tick
# odometry with a 5 ms lead on a 5 ms grid, over 26 ms
GROUP_BURSTS = [
    (0, 0, 0),
    (0, 1, 6_666_666),
    (5, 2, 13_333_333),
    (15, 0, 20 * MS),
    (20, 1, 26_666_666),
    (25, 2, 33_333_333),
]


def test_per_tick_odometry_on_a_group_grid_leaves_in_bursts() -> None:
    sc = tri()  # ticks at 0, 6.67, 13.33 ms + k 20 ms
    w = WorldCore(sc, T0, min_odom_lead_ns=5 * MS, odom_group_ns=5 * MS)
    # tick - 5 ms down to the 5 ms grid: 6.67 -> 0 (with robot 0's first), 13.33 -> 5,
    # 20 -> 15, 26.67 -> 20, 33.33 -> 25
    assert [(t, r, st) for t, r, st, _ in _released(w, 26)] == GROUP_BURSTS


def test_the_drivers_floor_under_the_odometry_lead_wins_over_a_smaller_setting() -> None:
    sc = tri(world={"odom_lead_s": 0.001})
    assert WorldCore(sc, T0, min_odom_lead_ns=3 * MS).odom_lead_ns == 3 * MS
    assert WorldCore(sc, T0, min_odom_lead_ns=0).odom_lead_ns == MS
    late = WorldCore(tri(world={"odom_lead_s": 0.005}), T0, min_odom_lead_ns=3 * MS)
    assert late.odom_lead_ns == 5 * MS


def test_an_odometry_lead_of_a_whole_control_period_is_refused() -> None:
    with pytest.raises(ScenarioError, match=r"odom_lead_s.*below the control period"):
        tri(world={"odom_lead_s": 0.02})


def test_divergence_in_the_first_step_stops_the_world() -> None:
    sc = tri(
        run={"stop_radius_m": 2.0},
        start={
            "positions": [[0.0, 1.0], [-1.0, -0.5], [1.0, -0.4]],
            "velocities": [[0.0, 0.0], [0.0, 0.0], [50.0, 0.0]],
        },
    )
    w = WorldCore(sc, T0)
    out = w.advance(T0 + 100 * MS)
    assert w.diverged is not None and "robot 2" in w.diverged
    assert [e.kind for e in out.events] == ["diverged"]
    at = out.events[0].at_ns
    assert out.truth[-1].at_ns == at  # the state at divergence is recorded
    t_at = w.t_ns
    later = w.advance(T0 + 200 * MS)
    assert w.t_ns == t_at and later.truth == [] and later.odometry == []


def test_exactly_at_the_stop_radius_is_not_divergence() -> None:
    sc = tri(
        run={"stop_radius_m": 1.0}, start={"positions": [[0.0, 1.0], [-0.5, -0.5], [0.5, -0.4]]}
    )
    w = WorldCore(sc, T0)
    w.advance(T0 + MS)
    assert w.diverged is None


def test_whole_second_settings_land_on_exact_nanoseconds() -> None:
    """Delays, timeout and periods of whole seconds are exact integers of ns (no drift)."""
    s = 1_000_000_000
    _sc, w = world(
        control={"actuation_delay_s": 1.0},
        world={
            "command_timeout_s": 2.0,
            "record_hz": 1.0,
            "odom_rate_hz": 1.0,
            "odom_latency_s": 1.0,
        },
    )
    w.receive(cmd(0, T0, (1.0, 0.0)), T0)
    out = w.advance(T0 + s - 1)
    assert w.x[0].tolist() == [0.0, 0.0]  # not acting yet
    assert [o.stamp_ns for o in out.odometry] == []  # the T0 sample is 1 s late
    w.advance(T0 + 2 * s, out)
    assert [t.at_ns for t in out.truth] == [T0, T0 + s, T0 + 2 * s]
    assert [o.stamp_ns for o in out.odometry] == [T0, T0 + s]
    # it acts at exactly T0 + 1 s: 1 s of the held input by T0 + 2 s
    assert w.x[0, 0] == pytest.approx((1 - np.exp(-0.5)) / 0.5, rel=1e-12)
    assert [(e.kind, e.robot, e.at_ns) for e in out.events] == [
        ("fault", i, T0 + 2 * s) for i in range(3)
    ]
    assert "last command 2000 ms ago" in out.events[0].detail


def test_an_odometry_rate_below_one_hertz_is_a_rate_not_every_advance() -> None:
    _sc, w = world(world={"odom_rate_hz": 0.5})
    stamps = [o.stamp_ns - T0 for t in (0, 1, 2, 3) for o in w.advance(T0 + t * 10**9).odometry]
    assert stamps == [0, 2 * 10**9]


def test_with_an_odometry_rate_samples_are_only_on_its_grid() -> None:
    _sc, w = world(world={"odom_rate_hz": 500.0})
    out = w.advance(T0 + 3 * MS)  # ends between two samples: no extra sample at the end
    assert [o.stamp_ns - T0 for o in out.odometry] == [0, 2 * MS]
    assert [o.stamp_ns - T0 for o in w.advance(T0 + 4 * MS).odometry] == [4 * MS]


def test_without_an_odometry_rate_one_advance_samples_at_the_ticks_only() -> None:
    _sc, w = world()  # records every 10 ms
    w.advance(T0)
    out = w.advance(T0 + 25 * MS)
    assert [t.at_ns - T0 for t in out.truth] == [10 * MS, 20 * MS]
    # not at the record instants, nor at the end of the advance: at each robot's ticks
    assert [o.stamp_ns - T0 for o in out.odometry] == [6_666_666, 13_333_333, 20 * MS]


def test_odometry_numbers_its_samples_and_carries_the_state_at_the_sample() -> None:
    sc, w = world(start={"velocities": MOVING}, world={"odom_rate_hz": 250.0})
    outs = [w.advance(T0 + t * MS).odometry for t in (0, 4)]
    (first,), (second,) = outs
    assert (first.step, second.step) == (1, 2) and w.samples == 2
    assert first.z == tuple(np.ravel(sc.start.positions).tolist())
    assert first.x == (0.1, 0.0, 0.0, -0.2, 0.3, 0.4)
    assert second.z == tuple(w.z.ravel().tolist()) and second.x == tuple(w.x.ravel().tolist())
    assert second.x != first.x  # damped over the 4 ms


def test_truth_samples_carry_the_state_and_the_energy_peak_since_the_last_record() -> None:
    v = [[0.1, 0.0], [0.0, -0.2], [0.3, 0.4]]
    sc, w = world(start={"velocities": v})
    first, second = w.advance(T0 + 10 * MS).truth
    assert first.at_ns == T0 and first.z.tolist() == [list(p) for p in sc.start.positions]
    assert first.x.tolist() == v
    assert first.peak == pytest.approx([0.005, 0.02, 0.125], rel=1e-12)  # |x|^2 / 2 at rest
    assert second.at_ns == T0 + 10 * MS
    np.testing.assert_array_equal(second.z, w.z)
    np.testing.assert_array_equal(second.x, w.x)
    # no input: |x| only decays, so the peak since the previous record is at its start
    assert second.peak == pytest.approx([0.005, 0.02, 0.125], rel=1e-12)


@pytest.mark.parametrize("extra", [0.7, 1.0])
def test_a_commands_damping_adds_to_the_robots_damping(extra: float) -> None:
    _sc, w = world(start={"velocities": [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]})
    w.receive(cmd(0, T0, (0.0, 0.0), extra), T0)
    w.advance(T0 + 10 * MS)
    assert w.x[0, 0] == pytest.approx(np.exp(-(0.5 + extra) * 0.01), rel=1e-12)


def test_of_two_commands_acting_at_one_instant_the_later_received_holds() -> None:
    _sc, w = world(control={"actuation_delay_s": 0.005})
    w.receive(cmd(0, T0, (0.5, 0.0)), T0 + MS)
    w.receive(cmd(0, T0, (0.1, 0.0)), T0 + 2 * MS)  # the same tick stamp: acts with it
    w.receive(cmd(1, T0, (0.2, 0.0)), T0 + 2 * MS)  # and others at the same instant
    w.receive(cmd(2, T0, (0.3, 0.0)), T0 + 2 * MS)
    w.advance(T0 + 10 * MS)
    assert w.u[:, 0].tolist() == [0.1, 0.2, 0.3]


def test_of_two_commands_of_one_robot_arriving_at_one_instant_the_later_sent_holds() -> None:
    """A burst (the world resumes after a stall): both act on arrival, in receive order."""
    _sc, w = world()
    w.receive(cmd(0, T0, (0.5, 0.0)), T0 + 2 * MS)
    w.receive(cmd(0, T0 + MS, (0.1, 0.0)), T0 + 2 * MS)
    w.advance(T0 + 3 * MS)
    assert w.u[0].tolist() == [0.1, 0.0]


def test_fault_and_recovery_events_say_what_happened() -> None:
    _sc, w = world(world={"command_timeout_s": 0.05})
    out = w.advance(T0 + 50 * MS)
    assert out.events[0] == WorldEvent(
        T0 + 50 * MS, "fault", 0, "commands stale (no command yet): input zeroed"
    )
    assert w.stale == [True, True, True]
    w.receive(cmd(0, T0 + 60 * MS, (0.0, 0.0)), T0 + 60 * MS)
    out = w.advance(T0 + 70 * MS)
    assert out.events == [WorldEvent(T0 + 60 * MS, "recovered", 0, "commands resumed")]
    assert w.stale == [False, True, True]


def test_divergence_is_an_event_with_its_reason() -> None:
    sc = tri(
        run={"stop_radius_m": 2.0},
        start={
            "positions": [[0.0, 1.0], [-1.0, -0.5], [1.0, -0.4]],
            "velocities": [[0.0, 0.0], [0.0, 0.0], [50.0, 0.0]],
        },
    )
    w = WorldCore(sc, T0)
    out = w.advance(T0 + 100 * MS)
    (event,) = out.events
    assert event.kind == "diverged" and event.robot is None
    assert event.detail == w.diverged and "robot 2" in event.detail


def test_worst_edge_error_is_the_largest_absolute_length_error() -> None:
    _sc, w = world(start={"positions": [[1.0, 1.0], [4.0, 5.0], [1.0, 2.0]]})
    assert w.worst_edge_error_m([(0, 1, 5.0)]) == 0.0
    assert w.worst_edge_error_m([(0, 1, 4.5), (0, 2, 1.25)]) == pytest.approx(0.5)
    assert w.worst_edge_error_m([(0, 1, 5.0), (1, 0, 6.0), (0, 2, 1.0)]) == pytest.approx(1.0)
    assert w.worst_edge_error_m([]) == 0.0


# ----------------------------------------------------------------------------- relay core


def link(delay_ms: float, loss: float = 0.0, src: int = 0, dst: int = 1) -> LinkModel:
    spec = LinkSpec(DelaySpec("fixed", (delay_ms,)), JitterSpec("none", 0.0, 2.0), loss, "fifo")
    return LinkModel(spec, 0, src, dst)


def test_relay_releases_at_sender_stamp_plus_delay_and_keeps_every_fate() -> None:
    core: RelayCore[str] = RelayCore(
        {(0, 1): link(10.0), (0, 2): link(0.0, src=0, dst=2), (1, 0): link(5.0, 1.0, 1, 0)}
    )
    core.offer(0, T0, "a")
    core.offer(1, T0, "b")  # lost on its only link
    assert core.next_release_ns == T0
    rel = core.due(T0 + 3 * MS)
    assert [(r.src, r.dst, r.scheduled_ns, r.payload) for r in rel] == [(0, 2, T0, "a")]
    assert core.pending == 1 and core.due(T0 + 10 * MS - 1) == []
    assert [r.dst for r in core.due(T0 + 10 * MS)] == [1]
    assert core.take_events() == (
        (1, 0, 0, T0, None, None),
        (0, 2, 0, T0, T0, T0 + 3 * MS),
        (0, 1, 0, T0, T0 + 10 * MS, T0 + 10 * MS),
    )
    assert core.released == 2 and core.take_events() == ()


def test_relay_at_the_end_records_what_never_left_as_sent_not_lost() -> None:
    core: RelayCore[str] = RelayCore({(0, 1): link(100.0)})
    core.offer(0, T0, "a")
    assert core.abandon_pending() == 1 and core.pending == 0
    assert core.take_events() == ((0, 1, 0, T0, T0 + 100 * MS, None),)


def test_relay_on_time_records_each_release_at_its_scheduled_instant() -> None:
    core: RelayCore[str] = RelayCore({(0, 1): link(10.0)})
    core.offer(0, T0, "a")
    (rel,) = core.due(T0 + 25 * MS, on_time=True)  # a virtual clock delivers it on time
    assert rel.scheduled_ns == T0 + 10 * MS
    assert core.take_events() == ((0, 1, 0, T0, T0 + 10 * MS, T0 + 10 * MS),)


def test_relay_ignores_a_sender_it_owns_no_link_of() -> None:
    core: RelayCore[str] = RelayCore({(0, 1): link(10.0)})
    core.offer(2, T0, "a")
    assert core.pending == 0 and core.take_events() == () and core.next_release_ns is None
    assert list(core.links) == [(0, 1)]  # the relay node declares a publisher per link


def test_a_delay_beyond_any_run_is_capped_and_still_recorded_at_the_end() -> None:
    """A heavy pareto tail can draw a delay past 2^63 ns (shape 1.01, scale 60 s, netem.scale
    100: ~4e19 ns): capped at MAX_DELAY_NS (twice the longest run), its release stamp stays
    an int64, and at the end it is recorded as never released like any other (it vanished
    from the link events, and under fifo took every later message of its link along)."""
    from delayfleet.netem.links import MAX_DELAY_NS

    core: RelayCore[str] = RelayCore({(0, 1): link(4e13)})  # 4e13 ms = 4e19 ns
    core.offer(0, T0, "a")
    core.offer(0, T0 + MS, "b")  # capped too
    assert core.next_release_ns == T0 + MAX_DELAY_NS < 2**63
    assert core.abandon_pending() == 2
    assert core.take_events() == (
        (0, 1, 0, T0, T0 + MAX_DELAY_NS, None),
        (0, 1, 1, T0 + MS, T0 + MS + MAX_DELAY_NS, None),
    )


def test_relay_at_the_end_abandons_whatever_the_schedule() -> None:
    core: RelayCore[str] = RelayCore({(0, 1): link(0.0)})
    last = 2**63 - 1  # the latest int64 instant
    core.offer(0, last, "a")
    assert core.abandon_pending() == 1
    assert core.take_events() == ((0, 1, 0, last, last, None),)


# ------------------------------------------------------------ tick batches (netem.delivery)

P20 = 20 * MS  # the triangle's control period


def batches(lead_ns: int = 2 * MS) -> TickBatches:
    """Receivers 0, 1, 2 tick at T0 + 0, 5, 12 ms + k 20 ms."""
    return TickBatches(P20, {0: 0, 1: 5 * MS, 2: 12 * MS}, lead_ns, T0)


def test_tick_batches_on_a_group_grid_leave_at_its_last_instant_before_tick_minus_lead() -> None:
    b = TickBatches(P20, {0: 0, 1: 5 * MS, 2: 12 * MS}, 2 * MS, T0, group_ns=5 * MS)
    assert b.release_ns(1, T0 + MS) == T0  # tick 5 ms - 2 = 3 ms, down to the grid: 0
    assert b.release_ns(2, T0 + MS) == T0 + 10 * MS  # tick 12 - 2 = 10: on the grid
    assert b.release_ns(0, T0 + MS) == T0 + 15 * MS  # tick 20 - 2 = 18: down to 15


def test_a_tick_batch_is_due_the_lead_before_the_receivers_first_tick_at_or_after() -> None:
    b = batches()
    assert b.tick_ns(1, T0) == T0 + 5 * MS  # before the first tick: the first tick
    assert b.tick_ns(1, T0 + 5 * MS) == T0 + 5 * MS  # on a tick: that tick
    assert b.tick_ns(1, T0 + 5 * MS + 1) == T0 + 25 * MS  # just after: the next
    assert b.tick_ns(2, T0 + 71 * MS) == T0 + 72 * MS
    assert b.release_ns(1, T0 + 5 * MS + 1) == T0 + 23 * MS
    assert b.release_ns(0, T0 - 7 * MS) == T0 - 2 * MS
    for_sc = TickBatches.for_scenario(tri(), 3 * MS, T0)
    assert for_sc.phase_ns == {0: 0, 1: 6_666_666, 2: 13_333_333} and for_sc.lead_ns == 3 * MS


def test_the_relay_with_tick_batches_releases_by_the_receivers_tick_and_keeps_the_instant() -> None:
    links = {(0, 1): link(3.0), (2, 1): link(30.0, src=2, dst=1), (0, 2): link(0.0, src=0, dst=2)}
    core: RelayCore[str] = RelayCore(links, batches())
    core.begin(T0)
    core.offer(0, T0 + 1 * MS, "a")  # to 1 at 4 ms (tick 5): due 3 ms; to 2 at 1 ms (tick 12)
    core.offer(2, T0, "b")  # to 1 at 30 ms: tick 45, due 43 ms
    assert core.next_release_ns == T0 + 3 * MS
    assert core.due(T0 + 3 * MS - 1) == []
    (first,) = core.due(T0 + 3 * MS)
    assert (first.dst, first.scheduled_ns, first.due_ns) == (1, T0 + 4 * MS, T0 + 3 * MS)
    rel = core.due(T0 + 50 * MS)  # a late relay: both at once, in due order
    assert [(r.dst, r.payload, r.due_ns) for r in rel] == [
        (2, "a", T0 + 10 * MS),
        (1, "b", T0 + 43 * MS),
    ]
    events = core.take_events()  # the link events keep the emulated instant, and when it left
    assert events[0] == (0, 1, 0, T0 + MS, T0 + 4 * MS, T0 + 3 * MS)
    assert events[2] == (2, 1, 0, T0, T0 + 30 * MS, T0 + 50 * MS)


def test_without_tick_batches_the_due_instant_is_the_scheduled_one() -> None:
    core: RelayCore[str] = RelayCore({(0, 1): link(7.0)})
    core.offer(0, T0, "a")
    (rel,) = core.due(T0 + 7 * MS)
    assert rel.due_ns == rel.scheduled_ns == T0 + 7 * MS


def test_release_targets_follow_the_batches_only_for_a_fleet_run_with_tick_delivery() -> None:
    sc = tri()
    dst = np.array([1, 1, 0])
    sched = np.array([T0 + MS, T0 + 6_666_666, T0 + 20 * MS + 1], dtype=np.float64)
    sent = np.full(3, float(T0 - MS))
    got = release_targets_ns(sc, "run", T0, dst, sched, sent)
    # tick - 5 ms, down to the 5 ms grid: robot 1's 6.67 ms tick -> t0, robot 0's 40 -> 35
    assert got.tolist() == [T0, T0, T0 + 35 * MS]
    one_by_one = TickBatches.for_scenario(sc, BATCH_LEAD_NS, T0, BATCH_GROUP_NS)
    assert got.tolist() == [
        one_by_one.release_ns(int(j), int(t)) for j, t in zip(dst, sched, strict=True)
    ]
    assert release_targets_ns(sc, "sim", T0, dst, sched, sent) is sched
    # sent after its batch left: due at its sending
    late = release_targets_ns(sc, "run", T0, dst[:1], sched[:1], np.array([T0 + 2e6]))
    assert late.tolist() == [T0 + 2 * MS]
    per_message = tri(netem={"delivery": "message"})
    assert release_targets_ns(per_message, "run", T0, dst, sched, sent) is sched


def test_an_inbox_state_counts_as_delivered_at_its_instant_when_drained_at_its_tick() -> None:
    sc = tri()  # robot 1 ticks at T0 + 6.67 ms + k 20 ms
    core = AgentCore(sc, 1, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    tick = T0 + 6_666_666
    # drained by a late tick of the previous slot (1.5 ms before this tick): it is for this
    # tick, its instant is 1 ms ahead: held, not used before it
    early = StateMsg(0, 0, T0, (1.0, 0.0), (0.0, 0.0))
    assert core.on_neighbour(early, tick - 1_500_000, scheduled_ns=tick - MS)
    assert core.deliveries == [] and core.table.view(tick - 1_500_000).z.shape[0] == 0
    on_time = StateMsg(2, 0, T0 + 2 * MS, (-1.0, 0.0), (0.0, 0.0))
    assert core.on_neighbour(on_time, tick + 1, scheduled_ns=tick - 3 * MS)  # at its tick
    out = core.decide(tick + 1)
    assert out is not None
    # delivered at their instants: the one drained at its tick, the held one at the tick
    assert [src for src, _ in out.diag.deliveries] == [2, 0]
    assert [d for _, d in out.diag.deliveries] == pytest.approx(
        [(tick - 3 * MS - (T0 + 2 * MS)) * 1e-6, (tick - MS - T0) * 1e-6]
    )
    # one for this tick that only came by the next: late, delivered when drained
    late = StateMsg(2, 1, T0 + 3 * MS, (-1.0, 0.5), (0.0, 0.0))
    nxt = tick + 20 * MS
    assert core.on_neighbour(late, nxt + 2, scheduled_ns=tick - 3 * MS)
    out = core.decide(nxt + 2)
    assert out is not None
    ((src, delay),) = out.diag.deliveries
    assert src == 2 and delay == pytest.approx((nxt + 2 - (T0 + 3 * MS)) * 1e-6)
    assert (core.inbox_on_time, core.inbox_late) == (2, 1)  # counted for the benchmark
    assert not core.on_neighbour(StateMsg(1, 0, T0, (0.0, 0.0), (0.0, 0.0)), tick, tick)


def test_a_state_sent_after_its_batch_left_is_due_at_its_sending() -> None:
    core: RelayCore[str] = RelayCore({(0, 2): link(0.0, src=0, dst=2)}, batches())
    core.begin(T0)
    core.offer(0, T0 + 11 * MS, "late")  # for robot 2's 12 ms tick, whose batch left at 10
    (rel,) = core.due(T0 + 11 * MS)
    assert (rel.scheduled_ns, rel.due_ns) == (T0 + 11 * MS, T0 + 11 * MS)


# ------------------------------------------- boundaries the mutation run found unpinned


def test_first_commands_move_every_deadline_one_timeout_on() -> None:
    # every robot's deadline starts at t0 + timeout; first commands at 10 ms move them all
    # to 10 ms + timeout (the world's cached earliest deadline must follow them)
    _sc, w = world(world={"command_timeout_s": 0.05})
    for i in range(3):
        w.receive(cmd(i, T0 + 10 * MS, (0.1, 0.0)), T0 + 10 * MS)
    out = w.advance(T0 + 100 * MS)
    assert [(e.kind, e.robot, e.at_ns) for e in out.events] == [
        ("fault", i, T0 + 60 * MS) for i in range(3)
    ]


def test_a_command_arriving_at_the_sample_instant_corrects_it_one_at_the_tick_does_not() -> None:
    _sc, w = world(world={"odom_lead_s": 0.004}, start={"velocities": [[0.0, 0.0]] * 3})
    sample = T0 + 2_666_666  # robot 1's odometry for its 6.67 ms tick is computed here
    w.receive(cmd(1, sample, (1.0, 0.0)), sample)  # at that very instant: after the sample
    first, again = (o for o in w.advance(T0 + 3 * MS).odometry if o.robot == 1)
    assert first.x == (0.0, 0.0) and again.x[0] > 0.0 and w.odom_corrections == 1
    w.receive(cmd(1, T0 + 4 * MS, (0.5, 0.0)), T0 + 4 * MS)  # and another one: counted too
    (third,) = (o for o in w.advance(T0 + 5 * MS).odometry if o.robot == 1)
    assert w.odom_corrections == 2
    tick = T0 + 6_666_666
    w.receive(cmd(1, tick, (0.0, 0.0)), tick)  # acts at the tick: the state at it is the same
    assert [o for o in w.advance(tick).odometry if o.robot == 1] == []
    assert w.odom_corrections == 2
    assert third.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12)
    assert third.z == pytest.approx(tuple(w.z[1].tolist()), rel=1e-12)


def test_per_tick_odometry_predicts_with_a_pending_commands_extra_damping() -> None:
    _sc, w = world(
        world={"odom_lead_s": 0.004},
        start={"velocities": MOVING},
        control={"actuation_delay_s": 0.001},
    )
    w.advance(T0)
    w.receive(cmd(1, T0 + 2 * MS, (0.5, -0.25), damping=3.0), T0 + 2 * MS)  # acts at 3 ms
    (o,) = (o for o in w.advance(T0 + 3 * MS).odometry if o.robot == 1)
    w.advance(T0 + 6_666_666)
    assert w.extra[1] == 3.0
    assert o.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12, abs=1e-15)
    assert o.z == pytest.approx(tuple(w.z[1].tolist()), rel=1e-12, abs=1e-15)


T0_OFF = T0 + 1_234_567  # a t0 that is not on a 5 ms grid of the clock


def test_the_analysis_due_instants_agree_with_the_relays_at_a_host_clocks_magnitude() -> None:
    """At a host clock's ~1.8e18 ns a float64 holds 256 ns steps: the analysis's vectorized
    due instants (from the log's float columns) must still equal the relay's integer ones,
    up to that rounding. (In float64 on the absolute instants, 10 of 120 random (t0,
    receiver) pairs put a batch a whole 5 ms grid step early: a faithful fleet run read as
    relay error p99 5.4 ms.)"""
    rng = np.random.default_rng(7)
    sc = hexagon()
    for _ in range(20):
        t0 = 1_765_000_000_000_000_000 + int(rng.integers(0, 10**12))
        fleet = TickBatches.fleet(sc, t0)
        dst = rng.integers(0, 6, 400)
        sched = t0 + rng.integers(0, 60 * 10**9, 400)
        sent = sched - rng.integers(0, 300 * MS, 400)
        want = [
            fleet.due_ns(int(d), int(a), int(b)) for d, a, b in zip(dst, sched, sent, strict=True)
        ]
        got = fleet.due_ns_array(dst, sched.astype(np.float64), sent.astype(np.float64))
        assert np.abs(got - np.array(want, dtype=np.float64)).max() <= 512


def test_a_state_scheduled_within_the_logs_rounding_of_a_tick_takes_the_batch_it_left_in() -> None:
    """At ~1.8e18 ns a float64 instant holds steps of 256 ns: a state scheduled that close
    to its receiver's tick can read as being on the other side of it, a period off (a CI
    run's relay "released a message 19 ms before it was due": about one fleet run in ten).
    Given the release instants, such a state takes the batch its release is nearer."""
    sc = hexagon()
    t0 = 1_765_000_000_000_000_123
    fleet = TickBatches.fleet(sc, t0)
    tick = fleet.tick_ns(3, t0 + 10**9)  # a tick of robot 3
    flipped = []
    for off in range(-300, 301):
        sched = tick + off
        true = fleet.due_ns(3, sched, sched - 50 * MS)
        read = fleet.due_ns_array(
            np.array([3]), np.array([float(sched)]), np.array([float(sched - 50 * MS)])
        )
        if abs(read[0] - true) > 10 * MS:  # a period off, from the rounding alone
            fixed = fleet.due_ns_array(
                np.array([3]),
                np.array([float(sched)]),
                np.array([float(sched - 50 * MS)]),
                released_ns=np.array([float(true + 200_000)]),  # released 0.2 ms late
            )
            assert abs(fixed[0] - true) <= 512
            flipped.append(off)
    assert flipped and all(abs(off) <= 256 for off in flipped)  # the rounding's reach only


def test_tick_batches_lay_their_group_grid_from_t0() -> None:
    b = TickBatches(P20, {0: 0, 1: 5 * MS, 2: 12 * MS}, 2 * MS, T0_OFF, group_ns=5 * MS)
    assert b.release_ns(2, T0_OFF + MS) == T0_OFF + 10 * MS
    assert b.release_ns(0, T0_OFF + MS) == T0_OFF + 15 * MS
    due = b.due_ns_array(
        np.array([2, 0]), np.full(2, float(T0_OFF + MS)), np.full(2, float(T0_OFF))
    )
    assert due.tolist() == [T0_OFF + 10 * MS, T0_OFF + 15 * MS]
    sc = tri()
    dst = np.array([1, 0])
    sched = np.array([T0_OFF + MS, T0_OFF + 20 * MS + 1], dtype=np.float64)
    got = release_targets_ns(sc, "run", T0_OFF, dst, sched, np.full(2, float(T0_OFF)))
    fleet = TickBatches.fleet(sc, T0_OFF)
    assert got.tolist() == [fleet.release_ns(1, T0_OFF + MS), fleet.release_ns(0, sched[1])]
    assert got.tolist() == [T0_OFF, T0_OFF + 35 * MS]


def test_odometry_keeps_the_two_newest_and_falls_back_to_the_older_of_them() -> None:
    core = AgentCore(tri(), 0, T0)
    for k in (1, 2, 3):  # three samples sent ahead, stamped 10, 20, 30 ms
        core.on_odometry(odom(T0 + k * 10 * MS, (0.0, float(k)), (0.0, 0.0)))
    o = core._sense_at(T0)  # none is stamped by now: the older of the two kept
    assert o is not None and o.stamp_ns == T0 + 20 * MS
    # a sample stamped the clock race after now is the present
    race = core._sense_at(T0 + 30 * MS - CLOCK_RACE_NS)
    assert race is not None and race.stamp_ns == T0 + 30 * MS
    before = core._sense_at(T0 + 30 * MS - CLOCK_RACE_NS - 1)
    assert before is not None and before.stamp_ns == T0 + 20 * MS


def _inbox_core() -> tuple[AgentCore, int, int]:
    """Robot 1 of the triangle (ticks at T0 + 6.67 ms + k 20 ms), with odometry."""
    sc = tri()
    core = AgentCore(sc, 1, T0)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    return core, T0 + 6_666_666, sc.control.period_ns


def test_an_inbox_drained_exactly_at_a_tick_is_that_ticks_and_late_for_the_one_before() -> None:
    core, first, period = _inbox_core()
    tick2 = first + 2 * period
    # drained at tick 2 exactly: a state for tick 2 is on time, one for tick 1 came late
    assert core.on_neighbour(StateMsg(0, 0, T0, (1.0, 0.0), (0.0, 0.0)), tick2, tick2 - MS)
    assert (core.inbox_on_time, core.inbox_late) == (1, 0)
    assert core.on_neighbour(StateMsg(2, 0, T0, (-1.0, 0.0), (0.0, 0.0)), tick2, tick2 - period)
    assert core.on_neighbour(StateMsg(2, 1, T0, (-1.0, 0.0), (0.0, 0.0)), tick2, first + MS)
    assert (core.inbox_on_time, core.inbox_late) == (1, 2)
    # late: counted as delivered at the drain; on time: at its instant
    assert [d for _, d in core.deliveries] == pytest.approx(
        [(tick2 - MS - T0) * 1e-6, (tick2 - T0) * 1e-6, (tick2 - T0) * 1e-6]
    )


def test_states_held_for_an_instant_wait_for_it_even_two_for_the_same() -> None:
    core, first, period = _inbox_core()
    tick1 = first + period
    drain = first + MS  # a late tick 0 drains the inbox of tick 1, 1 ms after tick 0
    instant = tick1 - 2 * MS
    for j in (0, 2):  # two states for the same instant, ahead of it: held
        core.on_neighbour(StateMsg(j, 0, T0, (float(j), 0.0), (0.0, 0.0)), drain, instant)
    out = core.decide(drain)  # tick 0, late: before their instant, neither is used
    assert out is not None and out.diag.deliveries == () and out.diag.record.neighbours == 0
    core._release_held(instant - 1)
    assert core.deliveries == []
    core._release_held(instant)  # at exactly their instant
    assert [src for src, _ in core.deliveries] == [0, 2]


def test_a_slot_at_the_end_instant_itself_is_not_the_runs() -> None:
    """A run's ticks lie in [t0, end), as the simulator's (which stops at the end before
    any agent ticks): a robot whose slot falls on the end instant does not tick it (a
    fleet's robot 0 ticked once at 10.0014 s of a 10 s run, the simulator's never)."""
    sc = tri()
    period = sc.control.period_ns
    end = T0 + 10 * period  # robot 0's slot 10 is the end instant itself
    core = AgentCore(sc, 0, T0, end_ns=end)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    for _ in range(8):  # slots 0..7 on time
        assert core.decide(core.next_due_ns) is not None
    core.decide(T0 + 8 * period + 3 * period)  # slot 8 woken 3 periods late: ticks 9, the last
    assert core.missed == 1 and core.ticks + core.missed == 10


def test_a_late_tick_at_the_end_of_a_phased_robot_counts_only_the_runs_slots() -> None:
    sc = tri()  # robot 2 ticks at T0 + 13.33 ms + k 20 ms
    period = sc.control.period_ns
    phase = 13_333_333
    end = T0 + phase + 5 * period + period // 2  # slots 0..5 lie in the run
    core = AgentCore(sc, 2, T0, end_ns=end)
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    for _ in range(4):  # slots 0..3 on time
        assert core.decide(core.next_due_ns) is not None
    core.decide(T0 + phase + 4 * period + 3 * period)  # slot 4 woken 3 periods late
    assert core.missed == 1 and core.ticks + core.missed == 6  # ticks slot 5, the last
    core.decide(core.next_due_ns + 2 * period)  # past the end, late again: nothing missed
    assert core.missed == 1


def test_prediction_integrates_each_replayed_commands_extra_damping() -> None:
    sc = _split_qp2()
    core = AgentCore(sc, 0, T0)
    period = sc.control.period_ns
    z0, x0 = np.array([0.0, 1.0]), np.array([0.0, -1.0])
    core.on_odometry(Odometry(T0, z0, x0))
    _far_neighbours(core)
    sent = []
    for k in range(2):  # two commands since the odometry, both with extra damping
        out = core.decide(T0 + k * period)
        assert out is not None
        sent.append((np.array(out.cmd.u), out.cmd.damping))
    assert sent[0][1] > 0.0 and sent[1][1] > 0.0
    out = core.decide(T0 + 2 * period)
    assert out is not None
    a, act = sc.robot.damping, 2 * MS
    zp, x = step(z0[None], x0[None], np.zeros((1, 2)), a, act * 1e-9)
    for u, extra in sent:
        zp, x = step(zp, x, u[None], a + extra, period * 1e-9)
    assert out.diag.fields["energy"] == pytest.approx(0.5 * float(x[0] @ x[0]), rel=1e-12)


@pytest.mark.filterwarnings("error")  # numpy's overflow in the QP's set-up must stay silent
def test_an_overflowing_own_velocity_sends_zero_input_without_a_warning() -> None:
    core = AgentCore(tri(control={"passivity": "qp2", "solver": "piqp"}), 0, T0)
    core.on_odometry(odom(T0, (0.0, 0.0), (1e200, 1e200)))
    core.on_neighbour(StateMsg(1, 0, T0, (1.0, 1.0), (0.0, 0.0)), T0)
    out = core.decide(T0)
    assert out is not None
    assert out.cmd.u == (0.0, 0.0) and out.diag.fields["status"] == "numerical_failure"


def test_per_tick_odometry_predicts_a_timeout_between_the_sample_and_the_tick() -> None:
    # robot 1's tick 3 is at 66.67 ms, its odometry computed at 62.67 ms; its only command
    # (at 14 ms, with extra damping) goes stale at 64 ms, in between: zero input and no
    # extra damping from then on, as the world then integrates it
    _sc, w = world(
        world={"odom_lead_s": 0.004, "command_timeout_s": 0.05},
        start={"velocities": MOVING},
    )
    w.receive(cmd(1, T0 + 14 * MS, (0.5, -0.25), damping=0.7), T0 + 14 * MS)
    tick = T0 + 66_666_666
    w.advance(T0 + 60 * MS)  # the odometry of the earlier ticks
    (o,) = (o for o in w.advance(T0 + 63 * MS).odometry if o.robot == 1)
    assert o.stamp_ns == tick and not w.stale[1]
    out = w.advance(tick)
    assert [(e.kind, e.robot, e.at_ns) for e in out.events if e.robot == 1] == [
        ("fault", 1, T0 + 64 * MS)
    ]
    assert o.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12, abs=1e-15)
    assert o.z == pytest.approx(tuple(w.z[1].tolist()), rel=1e-12, abs=1e-15)


def test_a_deadline_off_every_grid_is_a_switch_instant() -> None:
    # the command at 3 ms goes stale at 53 ms: on no record, tick or odometry instant; the
    # robot moves under it until exactly then and is free from then on
    sc, w = world(world={"command_timeout_s": 0.05, "record_hz": 100.0})
    w.receive(cmd(0, T0 + 3 * MS, (0.4, 0.0)), T0 + 3 * MS)
    out = w.advance(T0 + 60 * MS)
    assert [(e.kind, e.at_ns) for e in out.events if e.robot == 0] == [("fault", T0 + 53 * MS)]
    a = np.full(3, sc.robot.damping)
    u = np.zeros((3, 2))
    z = np.array(sc.start.positions)
    x = np.zeros((3, 2))
    z, x = step(z, x, u, a, 0.003)
    u[0] = (0.4, 0.0)
    z, x = step(z, x, u, a, 0.05)
    z, x = step(z, x, np.zeros((3, 2)), a, 0.007)
    np.testing.assert_allclose(w.x[0], x[0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(w.z[0], z[0], rtol=1e-12, atol=1e-15)


def test_a_command_acting_later_skips_no_record_or_odometry_before_it() -> None:
    _sc, w = world(control={"actuation_delay_s": 0.025}, world={"record_hz": 100.0})
    w.receive(cmd(0, T0, (0.4, 0.0)), T0)  # acts at 25 ms
    out = w.advance(T0 + 40 * MS)
    assert [t.at_ns - T0 for t in out.truth] == [k * 10 * MS for k in range(5)]
    assert [o.stamp_ns - T0 for o in out.odometry if o.robot == 1] == [6_666_666, 26_666_666]


def test_without_a_lead_the_odometry_is_computed_at_the_tick_itself() -> None:
    _sc, w = world()
    w.advance(T0)
    assert [o.robot for o in w.advance(T0 + 6_666_665).odometry] == []
    assert [o.robot for o in w.advance(T0 + 6_666_666).odometry] == [1]


def test_per_tick_odometry_lays_its_group_grid_from_t0() -> None:
    w = WorldCore(tri(), T0_OFF, min_odom_lead_ns=5 * MS, odom_group_ns=5 * MS)
    got = [
        (t, o.robot, o.stamp_ns - T0_OFF)
        for t in range(27)
        for o in w.advance(T0_OFF + t * MS).odometry
    ]
    assert got == GROUP_BURSTS  # the same bursts as on T0's grid


def test_an_odometry_lead_over_half_a_second_is_exact_too() -> None:
    sc = tri(control={"rate_hz": 1.0}, world={"odom_lead_s": 0.7})
    assert WorldCore(sc, T0).odom_lead_ns == 700_000_000


def test_the_relays_begin_moves_its_tick_batches_to_the_runs_t0() -> None:
    # the relay's batches are made before t0 is known (at 0); begin puts them on t0's grid
    sc = tri()
    core: RelayCore[str] = RelayCore(
        {(0, 2): link(0.0, src=0, dst=2)}, TickBatches.for_scenario(sc, 2 * MS, 0, 5 * MS)
    )
    core.begin(T0_OFF)
    core.offer(0, T0_OFF + MS, "s")  # for robot 2's tick at 13.33 ms: 11.33, down to 10
    assert core.next_release_ns == T0_OFF + 10 * MS


def test_per_tick_odometry_ignores_a_command_that_would_act_after_its_timeout() -> None:
    # actuation 51 ms, timeout 50 ms: the command of 14 ms goes stale at 64 ms, before it
    # would act at 65 ms; the world never applies it, and the odometry for the 66.67 ms
    # tick (computed at 62.67 ms) must not either
    _sc, w = world(
        world={"odom_lead_s": 0.004, "command_timeout_s": 0.05},
        start={"velocities": MOVING},
        control={"actuation_delay_s": 0.051},
    )
    w.receive(cmd(1, T0 + 14 * MS, (0.5, -0.25), damping=0.7), T0 + 14 * MS)
    w.advance(T0 + 60 * MS)
    (o,) = (o for o in w.advance(T0 + 63 * MS).odometry if o.robot == 1)
    w.advance(T0 + 66_666_666)
    assert w.u[1].tolist() == [0.0, 0.0]  # never acted
    assert o.z == pytest.approx(tuple(w.z[1].tolist()), rel=1e-12, abs=1e-15)
    assert o.x == pytest.approx(tuple(w.x[1].tolist()), rel=1e-12, abs=1e-15)


def test_the_command_history_of_the_prediction_is_bounded() -> None:
    # odometry that never comes again (a 0.1 Hz rate): the agent keeps the last HISTORY
    # commands (5 s at 50 Hz), not every one since the odometry
    sc = tri(control={"passivity": "none", "predict_state": True, "neighbour_timeout_s": 3600.0})
    core = AgentCore(sc, 0, T0)
    assert core.odometry is None  # nothing sensed yet
    core.on_odometry(odom(T0, (0.0, 1.0), (0.0, 0.0)))
    _far_neighbours(core)
    for _ in range(300):
        assert core.decide(core.next_due_ns) is not None
    assert len(core.sent) == HISTORY == 256


def test_a_unicycle_core_without_a_heading_senses_the_axle_and_a_double_integrator_ignores_one() -> (
    None
):
    from delayfleet.scenario import load_scenario

    uni = AgentCore(load_scenario("robotarium"), 0, 0)
    uni.on_odometry(Odometry(0, np.array([0.5, 0.1]), np.zeros(2)))  # no heading
    state = uni.state(0)
    assert state is not None and state.z == (0.5, 0.1)
    di = AgentCore(tri(), 0, T0)
    di.on_odometry(Odometry(T0, np.array([0.0, 1.0]), np.array([0.1, 0.0]), 0.7))
    state = di.state(T0)
    assert state is not None and (state.z, state.x) == ((0.0, 1.0), (0.1, 0.0))


class _Clock:
    """A role's clock that moves 0.5 ms at every read, and its stop flag."""

    def __init__(self, now: int) -> None:
        import threading

        self.now = now
        self.stopping = threading.Event()

    def clock(self) -> int:
        self.now += 500_000
        return self.now


class _Node:
    """An agent node whose odometry arrives once the clock reaches ``arrive_ns``."""

    def __init__(self, role: _Clock, arrive_ns: int | None) -> None:
        self.core = AgentCore(tri(), 0, T0)
        self.role, self.arrive_ns = role, arrive_ns

    def sense(self) -> None:
        if self.arrive_ns is not None and self.role.now >= self.arrive_ns:
            self.core.on_odometry(odom(self.arrive_ns, (0.0, 1.0), (0.0, 0.0)))


def test_the_first_tick_waits_a_little_for_the_worlds_first_odometry() -> None:
    """The world can send the odometry of a tick at t0 no earlier than t0: robot 0 ticked
    blind there and sent its first command a period late. Its first tick now waits for it
    (up to 5 ms and under half a period), and ticks blind only if none comes."""
    from delayfleet.agent.process import _await_first_odometry

    role = _Clock(T0)
    node = _Node(role, T0 + 2 * MS)
    _await_first_odometry(role, node, T0)  # type: ignore[arg-type]
    assert node.core.odometry is not None and role.now < T0 + 5 * MS
    out = node.core.decide(role.clock())
    assert out is not None and node.core.blind_ticks == 0
    never = _Node(_Clock(T0), None)
    _await_first_odometry(never.role, never, T0)  # type: ignore[arg-type]
    assert never.core.odometry is None
    assert T0 + 5 * MS <= never.role.now <= T0 + 6 * MS  # gave up after 5 ms (20 ms period)
    fast = _Node(_Clock(T0), None)
    fast.core.period_ns = 4 * MS  # a 250 Hz agent: at most half a period
    _await_first_odometry(fast.role, fast, T0)  # type: ignore[arg-type]
    assert fast.role.now <= T0 + 2 * MS + 500_000


def test_start_neighbours_holds_each_neighbour_at_its_start_until_it_is_heard() -> None:
    """control.start_neighbours = "start": the first tick's u_hat uses every neighbour's
    start position (the authors' script's pre-filled queues); a state sent at t0 replaces
    it; "unheard" (the default) leaves a neighbour out until its first state."""
    sc = tri(control={"start_neighbours": "start"})
    core = AgentCore(sc, 0, T0)
    view = core.table.view(T0)
    assert view.stale == [] and sorted(view.ids) == [1, 2]
    starts = {j: tuple(sc.start.positions[j]) for j in (1, 2)}
    assert {j: tuple(z) for j, z in zip(view.ids, view.z.tolist(), strict=True)} == starts
    core.on_neighbour(StateMsg(1, 0, T0, (9.0, 9.0), (0.0, 0.0)), T0)  # its first state
    assert core.table.view(T0).held_z[1] == (9.0, 9.0)
    default = AgentCore(tri(), 0, T0).table.view(T0)
    assert sorted(default.stale) == [1, 2] and default.ids == []


def test_start_neighbours_are_placed_at_the_t0_a_fleets_agent_learns_later() -> None:
    """A fleet's agent builds its core with a placeholder t0 (0) and learns the run's t0
    from the launcher (AgentCore.begin): the start positions are then stamped just before
    the real t0, and its first tick uses them, as the simulator's core does (a review
    found them stamped before t0 = 0: 1.7e18 ns old at the first tick, dropped as stale)."""
    sc = tri(control={"start_neighbours": "start"})
    sim = AgentCore(sc, 0, T0).table.view(T0)
    fleet = AgentCore(sc, 0, 0)
    fleet.begin(T0, T0 + 10**9)
    view = fleet.table.view(T0)
    assert (fleet.t0_ns, fleet.end_ns, fleet.next_due_ns) == (T0, T0 + 10**9, T0)
    assert view.stale == [] and view.ids == sim.ids and view.z.tolist() == sim.z.tolist()
    unheard = AgentCore(tri(), 0, 0)
    unheard.begin(T0, None)
    assert sorted(unheard.table.view(T0).stale) == [1, 2]  # the default: none believed


def test_a_dead_agents_command_that_arrives_after_its_end_does_not_revive_it() -> None:
    """A command sent before the agent's end but received after its input was zeroed (in
    transit when the agent died) is no recovery: it never acts and is counted (a review
    found it taken as one, and the dead robot's input held for the whole timeout). A
    command sent after the end (the agent back) is a recovery."""
    w, out = _commanded_at_t0()
    w.advance(T0 + 20 * MS, out)
    w.expire(0, T0 + 30 * MS, "its agent's process ended, code -9")
    w.advance(T0 + 33 * MS, out)
    assert w.stale[0]
    w.receive(cmd(0, T0 + 28 * MS, (0.3, 0.0)), T0 + 35 * MS)  # sent at 28, came at 35
    w.advance(T0 + 100 * MS, out)
    assert [(e.kind, e.robot) for e in out.events] == [("fault", 0)]
    assert w.u[0].tolist() == [0.0, 0.0] and w.commands_after_end == 1  # still zeroed
    w.receive(cmd(0, T0 + 110 * MS, (0.1, 0.0)), T0 + 110 * MS)  # a new agent's
    w.advance(T0 + 120 * MS, out)
    assert out.events[-1].kind == "recovered" and w.u[0].tolist() == [0.1, 0.0]


def test_a_unicycles_start_neighbours_are_the_points_ahead_of_their_axles() -> None:
    """With unicycles the law controls the point ahead of each axle: a neighbour not heard
    yet is believed at its start point ahead (start position + l (cos, sin) heading)."""
    from delayfleet.scenario import load_scenario

    sc = load_scenario("robotarium", ["control.start_neighbours=start"])
    view = AgentCore(sc, 0, T0).table.view(T0)
    z, th, ell = (
        np.array(sc.start.positions),
        np.array(sc.start.headings),
        sc.robot.projection_distance_m,
    )
    ahead = z + ell * np.stack((np.cos(th), np.sin(th)), axis=-1)
    assert view.ids and np.allclose(view.z, ahead[view.ids], atol=0, rtol=1e-15)


def test_a_hung_agents_last_command_before_its_end_acts_only_until_the_end() -> None:
    """Robot 0 went stale at 250 ms (its agent hung), then its agent died (the word: 302
    ms): its last command, sent at 299 and received at 301, acts from 301 to the end at
    302 and is zeroed then with the end's reason, not held for the whole timeout (a
    review: the robot already stale was revived until 551 ms)."""
    w, out = _commanded_at_t0()
    for i in (1, 2):
        w.receive(cmd(i, T0 + 290 * MS, (0.2, 0.0)), T0 + 290 * MS)
    w.advance(T0 + 300 * MS, out)
    assert w.stale[0]
    w.expire(0, T0 + 302 * MS, "its agent's process ended, code -9")
    w.receive(cmd(0, T0 + 299 * MS, (0.3, 0.0)), T0 + 301 * MS)
    w.advance(T0 + 500 * MS, out)
    marks = [(e.kind, e.at_ns - T0) for e in out.events if e.robot == 0]
    assert marks == [("fault", 250 * MS), ("recovered", 301 * MS), ("fault", 302 * MS)]
    assert "its agent's process ended" in out.events[-1].detail
    assert w.u[0].tolist() == [0.0, 0.0]  # zeroed again


def test_a_robot_the_launcher_never_heard_exits_3_and_says_what_to_check() -> None:
    """A remote robot started with another robot's credentials: the router drops what it
    sends, the launcher stops the run on the roles it never heard ready, and the robot
    exited 0 after the launcher's 60 s, as if the launcher had stopped for another reason.
    A robot the launcher started itself leaves the failure to the launcher (exit 0)."""
    from delayfleet.agent.process import not_started
    from delayfleet.role import not_ready_reason, not_ready_roles

    why = f"stop requested: not started: {not_ready_reason(60.0, {'agent/2', 'agent/12'})}"
    code, text = not_started(2, why, stopped=True, remote=True)
    assert code == 3 and text.startswith(f"agent/2: the run did not start: {why}\n")
    assert text.endswith("check that --credentials is this robot's (agent-2.credentials)")
    assert not_started(12, why, stopped=True, remote=True)[0] == 3
    for other in (1, 21):  # agent/1 is not agent/12, nor listed: another role's fault
        assert not_started(other, why, stopped=True, remote=True) == (
            0,
            f"agent/{other}: the run did not start: {why}",
        )
    assert not_started(2, why, stopped=True, remote=False) == (
        0,
        f"agent/2: the run did not start: {why}",
    )
    refused = "stop requested: not started: refused: agent/5 (scenario digest 1234 ...)"
    assert not_started(5, refused, stopped=True, remote=True)[0] == 3
    assert not_started(4, refused, stopped=True, remote=True)[0] == 0
    assert not_started(4, "no start within 60 s", stopped=False, remote=True)[0] == 3
    # 986 robots unheard: whole names up to 800 characters, then how many more; the stop's
    # reason, cut at 1000 characters, then cuts no name (agent/1 inside agent/181 was read)
    many = {f"agent/{i}" for i in range(14, 1000)}
    cut = not_ready_reason(60.0, many)
    assert len(f"not started: {cut}") < 1000
    named, whole = not_ready_roles(cut)
    assert not whole and named < many and len(named) > 70
    assert cut.endswith(f" and {len(many) - len(named)} more")
    reason = f"stop requested: not started: {cut}"
    # agent/1 sorts before the last name listed: heard, so no word of the cut list
    assert not_started(1, reason, stopped=True, remote=True) == (
        0,
        f"agent/1: the run did not start: {reason}",
    )
    left_out = sorted(many - named)[0]
    code, text = not_started(int(left_out[6:]), reason, stopped=True, remote=True)
    assert code == 0 and text.endswith("list of roles it never heard was cut: this may be one")
    assert not_ready_roles("stop requested: end of run") == (set(), True)
