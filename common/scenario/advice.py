"""Warnings about scenarios that are valid but cannot do what they seem to ask: a
formation no placement of the robots has, a scripted network event after the run's end.

A warning never refuses a scenario (a resolved scenario read back from a log must parse
as it did when it ran); the commands that start work print them (``validate``, ``sim``,
``run``, ``sweep``).

The formation: ``formation.edges`` may give each edge its own distance ``[i, j, d]``. Points
always have the distances between them, so only given distances can ask for a shape no
placement of the robots in the plane has. Two checks, both exact conditions:

- a triangle of the graph whose sides break the triangle inequality (d_ij > d_ik + d_kj);
- a complete graph whose squared distances are not those of points in the plane: the
  Gram matrix of classical scaling, B = -1/2 J D^2 J (J the centring matrix), of points in
  the plane is positive semi-definite of rank <= 2, so a third eigenvalue, or a negative
  one, beyond rounding says no planar placement exists (e.g. four robots all 1 m apart: a
  tetrahedron).

The formation law then settles where the errors balance, never at zero error: "converged"
(tail max |e_ij| <= 1 cm) cannot be reached. Given distances are in metres as written;
the tolerance (relative 1e-3 of the largest side or eigenvalue) lets distances rounded to
a tenth of a millimetre pass.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from delayfleet.scenario.model import FormationConfig, JitterSpec, RobotConfig, Scenario, key_of

__all__ = [
    "TRIANGLES_CHECKED_UP_TO",
    "control_warnings",
    "event_warnings",
    "formation_warnings",
    "jitter_warnings",
    "robot_warnings",
    "start_warnings",
    "warnings_of",
]

RELATIVE_TOLERANCE = 1e-3
TRIANGLES_CHECKED_UP_TO = 200
"""Robots up to which every triangle of a graph that is not complete is checked (beyond,
only complete graphs are, by classical scaling)."""


def warnings_of(scenario: Scenario) -> list[str]:
    """Every warning about ``scenario`` (the formation's, the starts', the jitter's, the
    events')."""
    return [
        *robot_warnings(scenario.robot),
        *control_warnings(scenario),
        *formation_warnings(scenario.formation),
        *start_warnings(scenario),
        *jitter_warnings(scenario),
        *event_warnings(scenario),
    ]


UNICYCLE_ONLY = ("projection_distance_m", "max_speed_m_s", "max_turn_rate_rad_s")
"""The robot's keys that only a unicycle has (a double integrator's speed is not clipped)."""


def robot_warnings(robot: RobotConfig) -> list[str]:
    """A unicycle's key set off its default for another model: it does nothing there (a
    trial 'capped' a double integrator's speed and saw nothing change, and no word of why).
    A warning, not an error: a resolved scenario lists every key, and it must read back."""
    if robot.unicycle:
        return []
    return [
        f'robot.{name} = {getattr(robot, name):g} does nothing with robot.model = "{robot.model}" '
        '(it is for robot.model = "unicycle" only)'
        for name in UNICYCLE_ONLY
        if getattr(robot, name) != key_of(RobotConfig, name).default
    ]


def control_warnings(scenario: Scenario) -> list[str]:
    """Settings that defeat the run: a control period longer than the world's command
    timeout (every robot's input is zeroed between its ticks, a fault each period: a trial
    at 3 Hz diverged with 24 faults, and only the analysis said why), dtcbf with no energy
    budget for robots that start at rest (its exact bound keeps them still), and a target
    shape that puts two robots in contact."""
    out: list[str] = []
    c, w = scenario.control, scenario.world
    period_s = c.period_ns * 1e-9
    if period_s > w.command_timeout_s:
        out.append(
            f"control.rate_hz = {c.rate_hz:g} gives a period of {period_s * 1e3:.0f} ms, longer "
            f"than world.command_timeout_s = {w.command_timeout_s:g} s: every robot's input "
            "is zeroed between its ticks (a fault event each period); raise the timeout"
        )
    still = not any(vx or vy for vx, vy in scenario.start.velocities)
    if c.passivity == "dtcbf" and c.h0 == 0.0 and still:
        out.append(
            "control.h0 = 0 with passivity dtcbf: the energy bound H_i <= H_i(t0) + h0 is 0 "
            "for robots that start at rest, so none of them will ever move"
        )
    r = scenario.robot.radius_m
    pts = np.asarray(scenario.formation.points, dtype=np.float64)
    if r > 0 and len(pts) >= 2:
        gaps = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
        gaps[np.diag_indices(len(pts))] = np.inf
        i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
        if gaps[i, j] < 2 * r:
            out.append(
                f"robot.radius_m = {r:g}: the target shape itself puts robots {min(i, j)} and "
                f"{max(i, j)} in contact ({gaps[i, j]:.4g} m apart, under 2 r = {2 * r:g} m): "
                "collisions will be counted at the goal"
            )
    return out


def start_warnings(scenario: Scenario) -> list[str]:
    """Starts that are valid but probably not meant: given headings beyond a full turn
    (degrees written where radians are read: 90 rad is over 14 turns), two robots at one
    start position, and start positions outside ``world.arena``."""
    out: list[str] = []
    st = scenario.start
    if not st.headings_drawn:
        for k, th in enumerate(st.headings):
            if abs(th) > 2.0 * math.pi:
                out.append(
                    f"start.headings[{k}] = {th:g} is more than a full turn (headings are "
                    f"read in radians); if it is in degrees, {th:g} degrees is "
                    f"{math.radians(th):.6g} rad"
                )
    seen: dict[tuple[float, float], int] = {}
    same = []
    for i, q in enumerate(st.positions):
        if q in seen:
            same.append(f"{seen[q]} and {i}")
        seen.setdefault(q, i)
    if same:  # they part only by unequal delays, velocities or headings
        out.append(
            f"start: robots {', '.join(same[:4])}{', ...' if len(same) > 4 else ''} start at "
            "the same point (in contact; the formation law's pull between them is zero "
            "there, so only unequal delays, start velocities or headings part them)"
        )
    arena = scenario.world.arena
    if arena is not None:
        (x0, y0), (x1, y1) = arena
        outside = [
            i for i, (x, y) in enumerate(st.positions) if not (x0 <= x <= x1 and y0 <= y <= y1)
        ]
        if outside:
            which = ", ".join(map(str, outside[:8])) + (", ..." if len(outside) > 8 else "")
            out.append(
                f"start: robot(s) {which} start outside world.arena "
                f"[[{x0:g}, {y0:g}], [{x1:g}, {y1:g}]]"
            )
    return out


def jitter_warnings(scenario: Scenario) -> list[str]:
    """Jitter settings that do nothing: a ``scale_ms`` with ``dist = "none"`` (no jitter is
    drawn: a dist was forgotten), a ``shape`` with a law other than pareto (the tail index
    of pareto alone)."""
    net = scenario.netem
    default_shape = JitterSpec().shape
    specs = [("netem.default.jitter", net.default.jitter)]
    specs += [  # an override's own law (one that names no dist adjusts the default's)
        (f"netem.link {a}->{b} jitter", net.links[(a, b)].jitter)
        for a, b, raw in net.overrides
        if "jitter" in raw and (a, b) in net.links and net.links[(a, b)].jitter != specs[0][1]
    ]
    out = []
    for where, j in specs:
        if j.dist == "none" and j.scale_ms > 0.0:
            out.append(
                f'{where}: scale_ms = {j.scale_ms:g} ms with dist = "none" draws no jitter '
                "(give dist: uniform, normal, exponential or pareto)"
            )
        elif j.dist != "pareto" and j.shape != default_shape:
            out.append(
                f'{where}: shape = {j.shape:g} is pareto\'s tail index; dist = "{j.dist}" '
                "ignores it"
            )
    return out


def event_warnings(scenario: Scenario) -> list[str]:
    """Scripted network events that start at or after the run's end: they never happen
    (e.g. ``--set run.duration_s=10`` on a scenario whose event is at 30 s); that end
    after it: still on when the run ends, so no recovery can be measured; that last less
    than the relay's nanosecond (its span rounds to nothing): they hit no message."""
    end = scenario.run.duration_s
    end_ns = round(end * 1e9)  # on the relay's grid, as the analysis compares them
    out = []
    for k, e in enumerate(scenario.netem.events):
        if round(e.at_s * 1e9) >= end_ns:
            out.append(
                f"netem.event[{k}] starts at {e.at_s:g} s, at or after the run's end "
                f"(run.duration_s = {end:g} s): it never happens"
            )
        elif e.empty:
            out.append(
                f"netem.event[{k}] lasts {e.duration_s:g} s, less than the relay's 1 ns: "
                "it hits no message"
            )
        elif round((e.at_s + e.duration_s) * 1e9) > end_ns:
            out.append(
                f"netem.event[{k}] ends at {e.at_s + e.duration_s:g} s, after the run's end "
                f"(run.duration_s = {end:g} s): still on when the run ends, no recovery to "
                "measure"
            )
    return out


def formation_warnings(formation: FormationConfig) -> list[str]:
    """What makes the formation's given distances unreachable in the plane ([] if nothing)."""
    n = formation.robots
    points = np.asarray(formation.points, dtype=np.float64).reshape(-1, 2)
    given = [
        e
        for e in formation.edges
        if not np.isclose(e.d, float(np.hypot(*(points[e.i] - points[e.j]))), rtol=1e-9, atol=0)
    ]
    if not given or n < 3:
        return []
    d = np.full((n, n), np.nan)
    for e in formation.edges:
        d[e.i, e.j] = d[e.j, e.i] = e.d
    np.fill_diagonal(d, 0.0)
    triangle = _broken_triangle(d) if n <= TRIANGLES_CHECKED_UP_TO else None
    if triangle is not None:
        sides = ", ".join(f"{a}-{b} = {dist:g} m" for a, b, dist in triangle)
        return [
            f"formation.edges: the distances {sides} break the triangle inequality (the "
            "longest is more than the sum of the others): no placement of the robots "
            "has them, and the formation cannot converge (the errors settle where they balance)"
        ]
    if not np.isnan(d).any() and n >= 4:
        eig = _scaling_eigenvalues(d)
        scale = max(abs(float(eig[0])), 1e-300)
        if (
            float(eig[2]) > RELATIVE_TOLERANCE * scale
            or float(eig[-1]) < -RELATIVE_TOLERANCE * scale
        ):
            return [
                "formation.edges: no placement of the robots in the plane has these distances "
                f"(classical scaling: eigenvalues {', '.join(f'{v:.3g}' for v in eig[:3])}, ..., "
                f"{float(eig[-1]):.3g} m^2; a planar shape has at most two non-zero, none "
                "negative), and the formation cannot converge"
            ]
    return []


def _broken_triangle(
    d: NDArray[np.float64],
) -> tuple[tuple[int, int, float], tuple[int, int, float], tuple[int, int, float]] | None:
    """The first triangle of the graph (edges where ``d`` is not NaN) whose longest side
    exceeds the sum of the two others beyond the tolerance: its sides, longest first."""
    n = d.shape[0]
    adj = [set(np.flatnonzero(~np.isnan(d[i])).tolist()) - {i} for i in range(n)]
    for i in range(n):
        for j in sorted(x for x in adj[i] if x > i):
            for k in sorted(x for x in adj[i] & adj[j] if x > j):
                sides = sorted(
                    [(i, j, float(d[i, j])), (j, k, float(d[j, k])), (i, k, float(d[i, k]))],
                    key=lambda s: -s[2],
                )
                longest, a, b = sides
                if longest[2] - (a[2] + b[2]) > RELATIVE_TOLERANCE * longest[2]:
                    return longest, a, b
    return None


def _scaling_eigenvalues(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eigenvalues of B = -1/2 J D^2 J, largest first [m^2]."""
    n = d.shape[0]
    j = np.eye(n) - np.full((n, n), 1.0 / n)
    b = -0.5 * j @ (d * d) @ j
    return np.sort(np.linalg.eigvalsh(b))[::-1]
