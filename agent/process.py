"""The agent process: one robot, ticking on the wall clock, never waiting for anyone.

Thin shell around :class:`~delayfleet.agent.controller.Controller` (the simulator's
code). Zenoh callbacks only decode and store: odometry goes into a keep-newest ring that
the tick drains; neighbour states go into the NeighbourTable (newest by sender stamp)
together with their arrival delay. Each tick: take the newest odometry and the usable
neighbour data, run the controller, publish the command, the own state (to the netem
relay) and the diagnostics.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zenoh

from delayfleet.agent.controller import Controller, diag_message, phase_offset_ns
from delayfleet.agent.neighbours import NeighbourTable
from delayfleet.errors import WireError
from delayfleet.keys import Keys
from delayfleet.role import RECORD, Role
from delayfleet.scenario import Scenario
from delayfleet.wire import CmdMsg, DiagMsg, OdomMsg, StateMsg
from delayfleet.world.dynamics import step

__all__ = ["agent_main"]


class _Inbox:
    """Neighbour data arriving on Zenoh threads (guarded by one lock)."""

    def __init__(self, table: NeighbourTable) -> None:
        self.lock = threading.Lock()
        self.table = table
        self.deliveries: list[tuple[int, float]] = []


def agent_main(
    scenario: Scenario, robot: int, connect: str, run_id: str, *, start_timeout_s: float = 60.0
) -> int:
    """Run robot ``robot`` until the end of the run; returns the process exit code."""
    sc = scenario
    if not 0 <= robot < sc.robots:
        raise ValueError(f"robot id {robot} out of range 0..{sc.robots - 1}")
    keys = Keys(run_id)
    neighbours = sc.formation.neighbours(robot)
    known = {j for j, _ in neighbours}
    inbox = _Inbox(NeighbourTable(neighbours, round(sc.control.neighbour_timeout_s * 1e9)))
    controller = Controller.for_scenario(sc)
    damping = np.array([sc.robot.damping])
    with Role(f"agent/{robot}", keys, connect, sc.robots) as role:
        counters = role.counters

        def on_link(sample: Any) -> None:
            now = time.time_ns()
            key = str(sample.key_expr)
            try:
                msg = StateMsg.decode(sample.payload.to_bytes(), sc.robots)
                if msg.robot != keys.index(key, 1) or msg.robot not in known:
                    raise WireError(f"link message from robot {msg.robot} on {key}")
            except WireError:
                counters.drop("link/*/*")
                return
            with inbox.lock:
                inbox.table.offer(msg.robot, msg.stamp_ns, msg.z[0], msg.z[1])
                inbox.deliveries.append((msg.robot, (now - msg.stamp_ns) * 1e-6))

        _warm_up(sc, robot)
        odom = role.session.declare_subscriber(keys.odom, zenoh.handlers.RingChannel(1))
        role.subscribe(keys.link_to(robot), on_link)
        # declared before ready(): the first put on a key must not pay for routing at t0
        pub_cmd = role.session.declare_publisher(keys.cmd(robot))
        pub_state = role.session.declare_publisher(keys.state(robot))
        pub_diag = role.session.declare_publisher(keys.diag(robot), congestion_control=RECORD)
        role.ready()
        start = role.wait_start(start_timeout_s)
        if start is None:
            return 0 if role.stopping.is_set() else 3
        period = sc.control.period_ns
        phase = phase_offset_ns(sc, robot)
        z = np.zeros(2)
        x = np.zeros(2)
        odom_stamp = 0
        have_odom = False
        held_u = np.zeros((1, 2))  # what this agent last commanded (for state prediction)
        held_damping = np.zeros(1)
        predict = sc.control.predict_state
        actuation_ns = round(sc.control.actuation_delay_s * 1e9)
        k = 0
        tick = 0
        missed = 0
        last_stats = time.monotonic()
        while not role.stopping.is_set():
            due = start.t0_ns + phase + k * period
            if due > start.end_ns or not role.sleep_until(due):
                break
            now = time.time_ns()
            late = now - due
            if late >= period:  # fell behind: skip the slots that are gone, say so
                skipped = late // period
                missed += int(skipped)
                k += int(skipped)
                late -= skipped * period
            sample = odom.try_recv()
            if sample is not None:
                try:
                    o = OdomMsg.decode(sample.payload.to_bytes(), sc.robots)
                    z = np.array(o.z[2 * robot : 2 * robot + 2])
                    x = np.array(o.x[2 * robot : 2 * robot + 2])
                    odom_stamp = o.stamp_ns
                    have_odom = True
                except WireError:
                    counters.drop("odom")
            k += 1
            if not have_odom:
                continue
            with inbox.lock:
                view = inbox.table.view(now)
                deliveries = inbox.deliveries
                inbox.deliveries = []
            zc, xc, horizon_ns = z, x, 0
            if predict:
                # where the robot will be when this command acts: the odometry's age plus
                # the actuation delay, under the input this agent commanded last
                horizon_ns = now - odom_stamp + actuation_ns
                zp, xp = step(
                    z[None, :], x[None, :], held_u, damping + held_damping, horizon_ns * 1e-9
                )
                zc, xc = zp[0], xp[0]
            out = controller.step(zc, xc, view.z, view.d)
            held_u[0] = out.u
            held_damping[0] = out.damping
            stamp = time.time_ns()
            pub_cmd.put(
                CmdMsg(
                    robot, tick, stamp, (float(out.u[0]), float(out.u[1])), float(out.damping)
                ).encode(),
            )
            pub_state.put(
                StateMsg(
                    robot, tick, stamp, (float(z[0]), float(z[1])), (float(x[0]), float(x[1]))
                ).encode(),
            )
            fields = diag_message(robot, tick, (now - start.t0_ns) * 1e-9, out)
            fields["tick_late_ms"] = late * 1e-6
            fields["missed_ticks"] = missed
            fields["odom_age_ms"] = (now - odom_stamp) * 1e-6
            fields["prediction_ms"] = horizon_ns * 1e-6
            fields["neighbour_age_ms"] = {str(j): a for j, a in view.age_ms.items()}
            fields["stale_neighbours"] = view.stale
            pub_diag.put(DiagMsg(robot, stamp, fields, tuple(deliveries)).encode())
            tick += 1
            if time.monotonic() - last_stats > 1.0:
                counters.counts["ticks"] = tick
                counters.counts["missed_ticks"] = missed
                role.publish_stats()
                last_stats = time.monotonic()
        counters.counts["ticks"] = tick
        counters.counts["missed_ticks"] = missed
        role.publish_stats()
        for entity in (odom, pub_cmd, pub_state, pub_diag):
            entity.undeclare()
    return 0


def _warm_up(scenario: Scenario, robot: int) -> None:
    """Run the tick's code path once on a throwaway controller before t0, so that the
    first real ticks do not pay for first calls (lazy imports, PIQP set-up, caches)."""
    ctrl = Controller.for_scenario(scenario)
    x = np.array([0.01, 0.0])
    out = ctrl.step(np.zeros(2), x, np.ones((1, 2)), np.ones(1))
    fields = diag_message(robot, 0, 0.0, out)
    DiagMsg(robot, 0, fields, ()).encode()
    CmdMsg(robot, 0, 0, (0.0, 0.0), 0.0).encode()
