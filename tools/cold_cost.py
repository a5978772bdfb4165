"""What a filter call costs when it runs once per control period instead of back to back.

    python tools/cold_cost.py

One process, nothing else of delayfleet running: the qp2 filter (on PIQP and in closed
form) on random problems, called back to back, once every 20 ms (sleeping in between, as
an agent does between ticks), once every 20 ms with the 20 ms spent spinning (so the core
never idles), and once every 1 ms. The four ways alternate in blocks of 50 calls, three
rounds (so a drift of the machine's speed hits them alike). Each line gives the wall time
and the calling thread's CPU time in the filter, as the diagnostics log them
(``solve_time_us``, ``solve_cpu_us``), p50 and p99 over its 150 calls, after 200 calls to
warm up; then the share of the machine's CPU time its hypervisor took meanwhile
(``/proc/stat``) and the load average.

On this project's machine (a 2-core virtual machine) the same call costs several times
more CPU when it runs once every 20 ms than back to back. The CPU time leaves out time off
the CPU, so that is not preemption; how much spinning instead of sleeping helps varied
from run to run. Figures: README, "Issue 9's figures, met or not", and docs/facts.md.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from delayfleet.agent.filters import solve_passivity
from delayfleet.agent.qp import PiqpSolver

PERIOD_S = 0.02  # the bundled scenarios' control period [s]


def _call(solver: PiqpSolver | None, rng: np.random.Generator) -> tuple[float, float]:
    """One qp2 filter call on a random problem: (wall, CPU) time in it [us]."""
    u_hat = rng.normal(size=2) * 2.0  # [m/s^2]
    x = rng.normal(size=2) * 0.2  # [m/s]
    out = solve_passivity(
        "qp2",
        u_hat,
        x,
        0.01,
        damping=0.5,
        alpha=1.0,
        kappa=1.0,
        period_s=PERIOD_S,
        energy_max=0.05,
        speed_limit=0.2,
        solver=solver,
    )
    return out.solve_time_ns * 1e-3, out.solve_cpu_ns * 1e-3


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of the machine so far (/proc/stat's cpu line)."""
    with open("/proc/stat") as f:
        fields = [int(v) for v in f.readline().split()[1:]]
    return fields[7], sum(fields[:8])


def _line(what: str, times: list[tuple[float, float]]) -> str:
    v = np.asarray(times)
    w50, w99 = np.percentile(v[:, 0], [50, 99])
    c50, c99 = np.percentile(v[:, 1], [50, 99])
    return (
        f"  {what:28s} wall p50 {w50:6.0f} p99 {w99:6.0f} us | CPU p50 {c50:6.0f} p99 {c99:6.0f} us"
    )


def main() -> None:
    rng = np.random.default_rng(0)
    pauses: list[tuple[str, Callable[[], None] | None]] = [
        ("back to back", None),
        ("every 20 ms, sleeping", lambda: time.sleep(PERIOD_S)),
        ("every 20 ms, spinning", lambda: _spin(PERIOD_S)),
        ("every 1 ms, sleeping", lambda: time.sleep(0.001)),
    ]
    steal0, total0 = _cpu_ticks()
    for name, solver in (("qp2 on PIQP", PiqpSolver()), ("qp2 in closed form", None)):
        print(f"{name} (time in the filter per call)")
        for _ in range(200):
            _call(solver, rng)
        times: dict[str, list[tuple[float, float]]] = {what: [] for what, _ in pauses}
        for _ in range(3):  # rounds
            for what, pause in pauses:
                for _ in range(50):
                    if pause is not None:
                        pause()
                    times[what].append(_call(solver, rng))
        for what, _ in pauses:
            print(_line(what, times[what]))
    steal1, total1 = _cpu_ticks()
    stolen = 100 * (steal1 - steal0) / max(1, total1 - total0)
    print(f"CPU stolen by the hypervisor meanwhile {stolen:.2f} %; load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
