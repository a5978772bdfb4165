"""Metrics of a run: arrays in, numbers out (no I/O, no clocks, nothing at import).

Shapes: T records, N robots, E formation edges, K samples. Units in every name or
docstring: metres, seconds, J/kg, microseconds (``_us``), milliseconds (``_ms``).
Non-finite samples (NaN, the log's null) never count as "within tolerance".
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from delayfleet import records
from delayfleet.unicycle import arena_outside

__all__ = [
    "BOUND_TOLERANCE",
    "CHANGE_EPS",
    "CONVERGED_TOLERANCE_M",
    "FAILURE_STATUSES",
    "RECOVERY_TOLERANCE_M",
    "SETTLE_FRACTION",
    "TAIL_FRACTION",
    "Distribution",
    "EnergyMetrics",
    "EventWindow",
    "FormationMetrics",
    "ProximityMetrics",
    "QpMetrics",
    "UnicycleMetrics",
    "arena_metrics",
    "changed_fraction",
    "distribution",
    "edge_errors",
    "edge_lengths",
    "energy_excess",
    "energy_metrics",
    "event_window",
    "event_windows",
    "formation_metrics",
    "intervention",
    "max_abs_edge_error",
    "proximity_metrics",
    "qp_metrics",
    "tail_start",
    "time_to_converge",
    "unicycle_metrics",
    "virtual_energy_metrics",
]

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

TAIL_FRACTION = 0.2
"""The tail of a run: its last 20 % of records."""
CONVERGED_TOLERANCE_M = 0.01
"""Converged: every |e_ij| <= 1 cm over the tail (and not diverged)."""
SETTLE_FRACTION = 0.05
"""time_to_converge: from when every |e_ij| <= 5 % of d_ij holds to the end (at least over
the tail: a formation that swings in and out of the band until its last moments has not
settled, and its last entry into the band, which lands at the run's end, is no such time)."""
BOUND_TOLERANCE = 1e-12
"""Energy bound held: H_i(t) - H_i(t0) - h0 <= this [J/kg] (float rounding only)."""
REVERSING_MIN_SPEED = 1e-3
"""reversing_fraction: a tick backs up when its commanded v < -this [m/s] (the speed below
which the heading error has no direction either)."""
FAILURE_STATUSES = records.FAILURE_STATUSES
"""Filter statuses that count as a failure (:data:`delayfleet.records.FAILURE_STATUSES`)."""
CHANGE_EPS = 1e-6
"""A tick changed the input if |u_t - u_hat| > this [m/s^2] or sigma > this [1/s]: above
the interior-point residue of PIQP (~1e-9), which the filter status counts as active."""


def _finite(values: ArrayLike) -> F64:
    arr = np.asarray(values, dtype=np.float64).ravel()
    return arr[np.isfinite(arr)]


def _nanmax(values: ArrayLike) -> float | None:
    """Max over the finite entries, or None if there are none."""
    arr = _finite(values)
    return float(arr.max()) if arr.size else None


# --------------------------------------------------------------------------- formation


def edge_lengths(z: F64, i: I64, j: I64) -> F64:
    """|z_i - z_j| of every edge at every record.

    Parameters
    ----------
    z: (T, N, 2) positions [m].
    i, j: (E,) edge end points (robot ids).

    Returns
    -------
    (T, E) lengths [m].
    """
    diff = z[:, i, :] - z[:, j, :]
    return np.asarray(np.hypot(diff[..., 0], diff[..., 1]), dtype=np.float64)


def edge_errors(z: F64, i: I64, j: I64, d: F64) -> F64:
    """e_ij = |z_i - z_j| - d_ij, (T, E) [m]; see :func:`edge_lengths`, d: (E,) [m]."""
    return edge_lengths(z, i, j) - d[np.newaxis, :]


def max_abs_edge_error(z: F64, i: I64, j: I64, d: F64) -> F64:
    """max_ij |e_ij| per record, (T,) [m] (NaN where a position is; zeros without edges):
    what the scripted events' windows are judged on."""
    err = edge_errors(z, i, j, d)
    if not err.size:
        return np.zeros(z.shape[0])
    with np.errstate(invalid="ignore"):
        return np.asarray(np.max(np.abs(err), axis=1), dtype=np.float64)


def tail_start(records: int, fraction: float = TAIL_FRACTION) -> int:
    """Index of the first record of the tail (the last ``fraction`` of ``records``, >= 1)."""
    if records <= 0:
        return 0
    k = max(1, math.ceil(fraction * records - 1e-9))
    return max(0, records - k)


def time_to_converge(
    t: F64, err: F64, d: F64, fraction: float = SETTLE_FRACTION, *, hold_from: int | None = None
) -> float | None:
    """First time after which every |e_ij| <= ``fraction`` d_ij holds to the end.

    Parameters
    ----------
    t: (T,) record times [s].
    err: (T, E) edge errors [m].
    d: (E,) desired lengths [m].
    hold_from: the record index from which the tolerance must hold at the latest (the
        tail's first record, :func:`formation_metrics`); None: only the last record.

    Returns
    -------
    The time [s] of the first record of the final run of in-tolerance records, or None
    if that run starts after ``hold_from`` (the last record is out of tolerance, or the
    formation was still leaving the band within the tail), or there are no records.
    """
    if t.shape[0] == 0:
        return None
    with np.errstate(invalid="ignore"):
        ok = np.all(np.abs(err) <= fraction * np.abs(d)[np.newaxis, :], axis=1)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    k = 0 if bad.size == 0 else int(bad[-1]) + 1
    if hold_from is not None and k > hold_from:
        return None
    return float(t[k])


@dataclass(frozen=True)
class FormationMetrics:
    """How well the team reached the target shape.

    Attributes
    ----------
    final_rms_error_m: RMS of e_ij over the edges at the last record [m].
    final_max_abs_error_m: max |e_ij| at the last record [m].
    tail_max_abs_error_m: max |e_ij| over the tail (last 20 % of records) [m].
    converged: tail_max_abs_error_m <= 1 cm and not diverged.
    time_to_converge_s: see :func:`time_to_converge` (the band held over the tail at
        least); None if never, not over the whole tail, or diverged [s].
    diverged: the run was stopped because it diverged.
    """

    final_rms_error_m: float | None
    final_max_abs_error_m: float | None
    tail_max_abs_error_m: float | None
    converged: bool
    time_to_converge_s: float | None
    diverged: bool


def formation_metrics(
    t: F64,
    z: F64,
    i: I64,
    j: I64,
    d: F64,
    diverged: bool,
    *,
    tail_fraction: float = TAIL_FRACTION,
    tolerance_m: float = CONVERGED_TOLERANCE_M,
    settle_fraction: float = SETTLE_FRACTION,
) -> FormationMetrics:
    """Formation metrics from ground truth.

    Parameters
    ----------
    t: (T,) record times [s].
    z: (T, N, 2) positions [m].
    i, j, d: (E,) edges and desired lengths [m].
    diverged: whether the run diverged (a ``diverged`` event exists).

    A value is None when it cannot be computed (no records, no edges, or only
    non-finite samples); a non-finite tail is never converged.
    """
    if t.shape[0] == 0 or d.shape[0] == 0:
        return FormationMetrics(None, None, None, False, None, diverged)
    err = edge_errors(z, i, j, d)
    last = err[-1]
    final_rms = float(np.sqrt(np.mean(last**2))) if np.all(np.isfinite(last)) else None
    final_max = float(np.max(np.abs(last))) if np.all(np.isfinite(last)) else None
    first_tail = tail_start(t.shape[0], tail_fraction)
    tail = err[first_tail:]
    tail_finite = bool(np.all(np.isfinite(tail)))
    tail_max = float(np.max(np.abs(tail))) if tail_finite else None
    converged = (not diverged) and tail_max is not None and tail_max <= tolerance_m
    ttc = None if diverged else time_to_converge(t, err, d, settle_fraction, hold_from=first_tail)
    return FormationMetrics(final_rms, final_max, tail_max, converged, ttc, diverged)


# --------------------------------------------------------------------------- proximity


@dataclass(frozen=True)
class ProximityMetrics:
    """How close any two robots came, over the ground-truth records.

    Attributes
    ----------
    min_distance_m: least |z_i - z_j| over every pair i < j and every record [m]; None
        without two robots and a finite record.
    min_distance_t_s: the record time of that minimum [s] (the first, if it repeats).
    min_distance_pair: [i, j] of that minimum.
    radius_m: the robots' radius [m], None when the scenario gives none.
    collisions: contact episodes: for each pair, the number of runs of consecutive
        records with |z_i - z_j| < 2 r (a pair in contact at the first record counts
        once; a record where the distance is not finite neither starts nor ends one);
        None without a radius.
    collision_pairs: the pairs [i, j] with at least one episode, in order.
    first_collision_s: the record time at which the first episode begins [s], or None.
    """

    min_distance_m: float | None
    min_distance_t_s: float | None
    min_distance_pair: list[int] | None
    radius_m: float | None
    collisions: int | None
    collision_pairs: list[list[int]] | None
    first_collision_s: float | None


def _pair_distances(z: F64, ii: I64, jj: I64) -> F64:
    """|z_i - z_j| of the pairs (ii, jj) (P,) at every record of z (t, N, 2), (t, P) [m]:
    one component at a time, the sum of squares in the order ``np.linalg.norm`` over the
    last axis adds them (the same floats, in half the time)."""
    dx = z[:, ii, 0] - z[:, jj, 0]
    dy = z[:, ii, 1] - z[:, jj, 1]
    return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=np.float64)


def proximity_metrics(
    t: F64, z: F64, radius_m: float | None, *, chunk: int = 1 << 20
) -> ProximityMetrics:
    """Minimum distance between any two robots, and collisions given a radius.

    Parameters
    ----------
    t: (T,) record times [s].
    z: (T, N, 2) positions [m]; non-finite entries are ignored.
    radius_m: every robot's radius [m] (a disc); None or 0: no collisions counted.
    chunk: at most this many pair distances are held at once (memory bound for large N:
        about 50 bytes each, with the temporaries).

    Sampled at the records: a contact shorter than a record period can fall between
    two records and go unseen.
    """
    n = z.shape[1] if z.ndim == 3 else 0
    radius = radius_m if radius_m else None
    ii, jj = np.triu_indices(n, k=1)
    if t.shape[0] == 0 or ii.size == 0:
        return ProximityMetrics(None, None, None, radius, None, None, None)
    best = math.inf
    best_at = (0, 0)
    # contact[k] of pair k at the previous record, episodes per pair, first episode start
    prev = np.zeros(ii.size, dtype=bool)
    episodes = np.zeros(ii.size, dtype=np.int64)
    first: float | None = None
    step = max(1, chunk // ii.size)
    for a in range(0, t.shape[0], step):
        dist = _pair_distances(z[a : a + step], ii, jj)  # (t, P) [m]
        known = np.isfinite(dist)
        every = bool(known.all())
        finite = dist if every else np.where(known, dist, np.inf)
        flat = int(np.argmin(finite))
        row, k = divmod(flat, ii.size)
        if finite[row, k] < best:
            best, best_at = float(finite[row, k]), (a + row, k)
        if radius is not None:
            contact = finite < 2.0 * radius
            if not every:  # an unknown distance keeps the pair's state
                for r in range(contact.shape[0]):
                    before = prev if r == 0 else contact[r - 1]
                    contact[r] = np.where(known[r], contact[r], before)
            starts = contact & ~np.vstack([prev[None, :], contact[:-1]])
            episodes += starts.sum(axis=0)
            if first is None and starts.any():
                first = float(t[a + int(np.flatnonzero(starts.any(axis=1))[0])])
            prev = contact[-1]
    if not math.isfinite(best):
        return ProximityMetrics(None, None, None, radius, None, None, None)
    row, k = best_at
    pairs = [[int(ii[q]), int(jj[q])] for q in np.flatnonzero(episodes)]
    return ProximityMetrics(
        best,
        float(t[row]),
        [int(ii[k]), int(jj[k])],
        radius,
        None if radius is None else int(episodes.sum()),
        None if radius is None else pairs,
        first,
    )


# --------------------------------------------------------------------------- energy


def energy_excess(energy_peak: F64, energy0: F64, h0: float) -> F64:
    """H_i peak - H_i(t0) - h0 per record and robot, (T, N) [J/kg]; <= 0: the bound held.

    Parameters
    ----------
    energy_peak: (T, N) max H_i since the previous record [J/kg].
    energy0: (N,) H_i(t0), the energy at the first record [J/kg].
    h0: the initial budget h(t0) [J/kg].
    """
    return energy_peak - energy0[np.newaxis, :] - h0


@dataclass(frozen=True)
class EnergyMetrics:
    """The passivity bound H_i(t) <= H_i(t0) + h0 and the budget h, as measured.

    Attributes
    ----------
    h_min: min of the budget h over every robot's ticks [J/kg] (None without diag).
    energy_excess_max: max over robots and time of H_i peak - H_i(t0) - h0 [J/kg];
        <= 0 means the bound held (None without finite truth).
    energy_excess_max_per_robot: (N,) the same per robot [J/kg].
    bound_held: energy_excess_max <= :data:`BOUND_TOLERANCE`.
    robots_violating: robots whose excess ever exceeded the tolerance.
    first_violation_s: first record time at which some robot exceeded it [s], or None.
    """

    h_min: float | None
    energy_excess_max: float | None
    energy_excess_max_per_robot: list[float | None]
    bound_held: bool | None
    robots_violating: int
    first_violation_s: float | None


def energy_metrics(
    t: F64, energy_peak: F64, energy0: F64, h0: float, h: Iterable[F64]
) -> EnergyMetrics:
    """Energy-bound metrics from ground truth and the agents' budgets.

    Parameters
    ----------
    t: (T,) record times [s].
    energy_peak: (T, N) [J/kg]; energy0: (N,) [J/kg]; h0: [J/kg].
    h: per robot, (K,) budgets h from the diagnostics [J/kg].

    A robot whose energy excess is never finite gets None, and the bound then held only
    if another robot breached it (False), else it is not known (None).
    """
    excess = energy_excess(energy_peak, energy0, h0)
    per_robot = [_nanmax(excess[:, r]) for r in range(excess.shape[1])]
    finite = [v for v in per_robot if v is not None]
    worst = max(finite) if finite else None
    with np.errstate(invalid="ignore"):
        over = excess > BOUND_TOLERANCE
    violating = int(np.count_nonzero(np.any(over, axis=0)))
    rows = np.flatnonzero(np.any(over, axis=1))
    first = float(t[rows[0]]) if rows.size else None
    h_all = [_finite(v) for v in h]
    h_cat = np.concatenate(h_all) if h_all else np.zeros(0)
    h_min = float(h_cat.min()) if h_cat.size else None
    held = None if worst is None else worst <= BOUND_TOLERANCE
    if held and len(finite) < len(per_robot):
        held = None  # a robot whose energy was never finite: its bound is not known
    return EnergyMetrics(h_min, worst, per_robot, held, violating, first)


def virtual_energy_metrics(
    t: Sequence[F64], energy: Sequence[F64], h0: float, h: Iterable[F64]
) -> EnergyMetrics:
    """The bound H_i(t) <= H_i(t0) + h0 on the agents' virtual double integrators (unicycles),
    from the diagnostics: per robot, its ticks' times t (K,) [s] and virtual energies (K,)
    [J/kg], H_i(t0) being the first tick's. Exact, not sampled: the virtual system is
    integrated exactly from tick to tick with a held input, so its |xi| peaks at a tick.
    A robot without ticks gets None; the bound then held only if another robot breached
    it (False), else it is not known (None)."""
    per_robot: list[float | None] = []
    first: float | None = None
    violating = 0
    for tr, er in zip(t, energy, strict=True):
        if er.size == 0:
            per_robot.append(None)
            continue
        excess = er - er[0] - h0
        per_robot.append(_nanmax(excess))
        with np.errstate(invalid="ignore"):
            over = np.flatnonzero(excess > BOUND_TOLERANCE)
        if over.size:
            violating += 1
            at = float(tr[over[0]])
            first = at if first is None else min(first, at)
    finite = [v for v in per_robot if v is not None]
    worst = max(finite) if finite else None
    h_all = [_finite(v) for v in h]
    h_cat = np.concatenate(h_all) if h_all else np.zeros(0)
    h_min = float(h_cat.min()) if h_cat.size else None
    held = None if worst is None else worst <= BOUND_TOLERANCE
    if held and len(finite) < len(per_robot):
        held = None  # a robot without ticks: its bound is not known (a breach is, though)
    return EnergyMetrics(h_min, worst, per_robot, held, violating, first)


@dataclass(frozen=True)
class UnicycleMetrics:
    """What the unicycles really did (the energy bound is the virtual system's).

    Attributes
    ----------
    projection_distance_m: the controlled point's distance ahead of the axle [m].
    speed_max_m_s, speed_mean_m_s: the robots' real |v| over the truth records [m/s].
    turn_rate_max_rad_s: the largest commanded |omega| [rad/s].
    energy_max: max of the robots' real 1/2 v^2 [J/kg] (at most 1/2 max_speed^2).
    saturated_fraction: ticks whose (v, omega) was clipped to a limit.
    heading_error_mean_rad, heading_error_p90_rad: angle between heading and the wanted
        velocity of the point ahead of the axle, over the ticks that had one [rad]. Above
        pi/2 the robot drives backwards towards it (v < 0): see ``reversing_fraction``.
    reversing_fraction: ticks whose commanded v was below -1 mm/s (the robot backing up;
        a settled robot's v of +-1e-9 m/s is no motion), over the ticks with a command.
    """

    projection_distance_m: float
    speed_max_m_s: float | None
    speed_mean_m_s: float | None
    turn_rate_max_rad_s: float | None
    energy_max: float | None
    saturated_fraction: float | None
    heading_error_mean_rad: float | None
    heading_error_p90_rad: float | None
    reversing_fraction: float | None = None


def unicycle_metrics(
    x: F64,
    energy_peak: F64,
    distance_m: float,
    omega: Sequence[F64],
    saturated: Sequence[I64],
    heading_error: Sequence[F64],
    v: Sequence[F64] = (),
) -> UnicycleMetrics:
    """Real speeds from the truth velocities x (T, N, 2) [m/s] and peaks (T, N) [J/kg]; the
    commands' turn rates, saturation flags (1/0, -1: absent), heading errors and speeds v
    [m/s] per robot."""
    speed = _finite(np.hypot(x[..., 0], x[..., 1]))
    w = _finite(np.abs(np.concatenate(omega))) if omega else np.zeros(0)
    flags = np.concatenate(saturated) if saturated else np.zeros(0, dtype=np.int64)
    flags = flags[flags >= 0]
    err = _finite(np.concatenate(heading_error)) if heading_error else np.zeros(0)
    speeds = _finite(np.concatenate(v)) if v else np.zeros(0)
    return UnicycleMetrics(
        distance_m,
        float(speed.max()) if speed.size else None,
        float(speed.mean()) if speed.size else None,
        float(w.max()) if w.size else None,
        _nanmax(energy_peak),
        float(flags.mean()) if flags.size else None,
        float(err.mean()) if err.size else None,
        float(np.percentile(err, 90)) if err.size else None,
        float(np.mean(speeds < -REVERSING_MIN_SPEED)) if speeds.size else None,
    )


def arena_metrics(
    t: F64, z: F64, arena: tuple[tuple[float, float], tuple[float, float]] | None
) -> dict[str, float | None]:
    """``outside_arena_fraction`` (records with some robot z (T, N, 2) [m] outside the arena
    [[xmin, ymin], [xmax, ymax]] [m]) and ``first_outside_arena_s``; None without an arena."""
    if arena is None or t.size == 0:
        return {"outside_arena_fraction": None, "first_outside_arena_s": None}
    out = np.any(arena_outside(z, arena), axis=1)
    rows = np.flatnonzero(out)
    return {
        "outside_arena_fraction": float(out.mean()),
        "first_outside_arena_s": float(t[rows[0]]) if rows.size else None,
    }


# --------------------------------------------------------------------------- QP / filter


@dataclass(frozen=True)
class Distribution:
    """Summary of a sample (finite values only): count, mean, p50, p99, max; None if empty."""

    count: int
    mean: float | None
    p50: float | None
    p99: float | None
    max: float | None


def distribution(values: ArrayLike) -> Distribution:
    """Count, mean, median, 99th percentile and max of the finite entries of ``values``."""
    arr = _finite(values)
    if arr.size == 0:
        return Distribution(0, None, None, None, None)
    p50, p99 = np.percentile(arr, [50.0, 99.0])
    return Distribution(int(arr.size), float(arr.mean()), float(p50), float(p99), float(arr.max()))


@dataclass(frozen=True)
class QpMetrics:
    """What the passivity filter did over every tick of every robot.

    Attributes
    ----------
    solves: filter calls (diagnostic records).
    failures: ticks with status ``fallback_closed_form``, ``infeasible`` or
        ``numerical_failure`` (:data:`~delayfleet.records.FAILURE_STATUSES`).
    status_counts: ticks per status.
    active_fraction: share of ticks where the filter changed u_hat (status ``active``).
    solve_time_us: distribution of the time spent in the filter [us].
    solve_cpu_us: distribution of the CPU time the agents' threads spent in it [us] (the
        time less any time off the CPU; empty for logs that do not record it).
    """

    solves: int
    failures: int
    status_counts: dict[str, int]
    active_fraction: float | None
    solve_time_us: Distribution
    solve_cpu_us: Distribution


def qp_metrics(
    statuses: Sequence[NDArray[np.str_]],
    solve_time_us: Sequence[F64],
    solve_cpu_us: Sequence[F64] = (),
) -> QpMetrics:
    """Filter metrics from per-robot status (K,), solve-time (K,) [us] and solve CPU time
    (K,) [us] arrays (NaN where not recorded)."""
    counts: Counter[str] = Counter()
    for s in statuses:
        words, n = np.unique(np.asarray(s), return_counts=True)
        counts.update(dict(zip(map(str, words), map(int, n), strict=True)))
    solves = sum(counts.values())
    failures = sum(counts[s] for s in FAILURE_STATUSES)
    active = counts["active"] / solves if solves else None
    times = np.concatenate(list(solve_time_us)) if solve_time_us else np.zeros(0)
    cpu = np.concatenate(list(solve_cpu_us)) if solve_cpu_us else np.zeros(0)
    return QpMetrics(
        solves,
        failures,
        dict(sorted(counts.items())),
        active,
        distribution(times),
        distribution(cpu),
    )


def intervention(u_t: F64, u_hat: F64) -> F64:
    """|u_t - u_hat| per tick, (K,) [m/s^2] from (K, 2) inputs: how much the filter changed."""
    diff = u_t - u_hat
    return np.asarray(np.hypot(diff[:, 0], diff[:, 1]), dtype=np.float64)


def changed_fraction(
    u_t: Sequence[F64], u_hat: Sequence[F64], sigma: Sequence[F64], eps: float = CHANGE_EPS
) -> float | None:
    """Share of ticks where the filter changed the input by more than ``eps``.

    Parameters
    ----------
    u_t, u_hat: per robot, (K, 2) inputs [m/s^2].
    sigma: per robot, (K,) damping injection [1/s].
    eps: threshold for both |u_t - u_hat| [m/s^2] and sigma [1/s].
    """
    changed = 0
    ticks = 0
    for ut, uh, sg in zip(u_t, u_hat, sigma, strict=True):
        with np.errstate(invalid="ignore"):
            changed += int(np.count_nonzero((intervention(ut, uh) > eps) | (sg > eps)))
        ticks += int(ut.shape[0])
    return changed / ticks if ticks else None


# --------------------------------------------------------------------------- network events

RECOVERY_TOLERANCE_M = 1e-3
"""Recovered: max |e_ij| back within this of its envelope before the event [m]."""


@dataclass(frozen=True)
class EventWindow:
    """The formation around one scripted network event (max |e_ij| over the edges).

    Attributes
    ----------
    at_s, end_s: the event's span [s], on the relay's nanosecond grid (``round(at_s *
        1e9)``, ``round((at_s + duration_s) * 1e9)``): a record at the end instant itself is
        after the event, as a message sent then is outside it.
    error_at_start_m: max |e_ij| at the last record at or before the event's start [m]
        (the state is continuous: the record at the start instant is still undisturbed).
    settled_at_start: whether the formation had converged before it: its envelope (below)
        within :data:`CONVERGED_TOLERANCE_M`; None if that is not known.
    before_max_m: max over the span of equal length before it [m] (None: no record there,
        e.g. an event at t0).
    during_max_m: max over the event [m].
    after_max_m: max over the span of equal length after it [m].
    ended: the event ended within the log's records (False: still on at the run's end;
        then nothing is after it, and there is no recovery to measure; also False for an
        event shorter than the relay's 1 ns, which did not happen: nothing but
        ``error_at_start_m`` is measured of it).
    time_to_recover_s: from the event's end until max |e_ij| is back within the envelope
        it had before the event (``before_max_m``, or ``error_at_start_m`` without a span
        before it) + :data:`RECOVERY_TOLERANCE_M`, and stays there up to the next event or
        the last record [s]: against the envelope, not one instant's value, so that a
        formation still swinging or closing in is judged by where it was, not by the phase
        the event happened to catch. 0 when it is within from the last record at or before
        the end on; None when it is not back for good within the run, or nothing was known
        before the event.
    """

    at_s: float
    end_s: float
    error_at_start_m: float | None
    settled_at_start: bool | None
    before_max_m: float | None
    during_max_m: float | None
    after_max_m: float | None
    ended: bool
    time_to_recover_s: float | None


def event_windows(
    t: F64,
    err_max: F64,
    spans: Sequence[tuple[float, float]],
    duration_s: float,
    record_period_s: float,
    stopped_early: bool = False,
) -> list[EventWindow]:
    """:func:`event_window` of every scripted event, spans (at_s, duration_s) in scenario
    order: each one's recovery must hold up to the next event that starts at or after its
    end (on the relay's ns grid: 0.1 + 0.2 s ends where an event at 0.3 s starts), and a
    run that reached its scheduled end (its last record within a record period of
    ``duration_s``) ends at ``duration_s``, unless it ``stopped_early`` (diverged: it
    ends at its last record, however near its end that was). The analysis and the sweep
    both use it."""
    ends = [round((a + d) * 1e9) for a, d in spans]
    # an event shorter than the relay's 1 ns did not happen: it bounds no one's recovery
    starts = [s for s, e in zip((round(a * 1e9) for a, _ in spans), ends, strict=True) if e > s]
    reached = bool(t.size) and float(t[-1]) >= duration_s - record_period_s and not stopped_early
    out = []
    for (a, d), end in zip(spans, ends, strict=True):
        later = [s for s in starts if s >= end]
        out.append(
            event_window(
                t,
                err_max,
                a,
                d,
                until_s=min(later) / 1e9 if later else None,
                run_end_s=duration_s if reached else None,
            )
        )
    return out


def event_window(
    t: F64,
    err_max: F64,
    at_s: float,
    duration_s: float,
    tol_m: float = RECOVERY_TOLERANCE_M,
    until_s: float | None = None,
    run_end_s: float | None = None,
) -> EventWindow:
    """The formation before, during and after an event.

    Parameters
    ----------
    t: (T,) record times [s] (since t0, ns / 1e9); err_max: (T,) max |e_ij| over the
        edges per record [m].
    at_s, duration_s: the event's span [s], as the scenario gives it.
    until_s: where the recovery must have held up to (the next event's start, whose own
        instant is still undisturbed) [s]; None: to the last record.
    run_end_s: the run's end [s], which an event ending there (or before) has ended by
        even when the last record came a little earlier; None: the last record's time.
    """
    # the relay's instants (delayfleet.netem.links), as record times are: ns / 1e9, both
    # correctly rounded, so these comparisons are those of the integer nanoseconds
    at = round(at_s * 1e9) / 1e9
    end = round((at_s + duration_s) * 1e9) / 1e9
    span = end - at

    def peak(lo: float, hi: float) -> float | None:
        return _nanmax(err_max[(t >= lo) & (t < hi)])

    upto = np.flatnonzero(t <= at)
    start = float(err_max[upto[-1]]) if upto.size else None
    if start is not None and not math.isfinite(start):
        start = None
    if end <= at:  # shorter than the relay's 1 ns: it hits no message, it did not happen
        return EventWindow(at, end, start, None, None, None, None, False, None)
    before = peak(at - span, at)
    envelope = before if before is not None and math.isfinite(before) else start
    settled_before = envelope is not None and envelope <= CONVERGED_TOLERANCE_M
    if t.size and at - span < float(t[0]) and not settled_before:
        # its span before reaches back past the run's start, and the formation is not at
        # the shape: the start's transient is no formation to get back to (an event at or
        # just after 0 s read as "back within its envelope 0.00 s after")
        envelope = None
    settled = None if envelope is None else envelope <= CONVERGED_TOLERANCE_M
    last_t = float(t[-1]) if t.size else -math.inf
    ended = bool(t.size) and end <= (last_t if run_end_s is None else max(run_end_s, last_t))
    ttr: float | None = None
    if envelope is not None and ended:
        hold = np.ones(t.size, dtype=bool) if until_s is None else t <= until_s
        with np.errstate(invalid="ignore"):
            out = ~(err_max <= envelope + tol_m) & hold  # out of it (NaN counts as out)
        first = int(np.flatnonzero(t <= end)[-1])  # the record at (or last before) the end
        outs = np.flatnonzero(out[first:])
        k = first if outs.size == 0 else first + int(outs[-1]) + 1
        if k < t.size and (until_s is None or t[k] <= until_s):
            ttr = max(0.0, float(t[k]) - end)
    return EventWindow(
        at,
        end,
        start,
        settled,
        before,
        peak(at, end),
        peak(end, end + span) if ended else None,
        ended,
        ttr,
    )
