"""One round of the simulator's CPU-time benchmark: simulated seconds per CPU second of a
20 s hexagon simulation (no recorder) for every (passivity, solver), printed as one JSON
object. CPU time (``time.process_time``) rather than wall time, so that another process on
the machine costs this one less than it would on the wall clock; alternate rounds of two
installs to compare them (README, "Benchmarks")."""

from __future__ import annotations

import json
import time

from delayfleet.launch.bench import SIM_VARIANTS
from delayfleet.launch.sim import simulate
from delayfleet.scenario import load_scenario

if __name__ == "__main__":
    out = {}
    for passivity, solver in SIM_VARIANTS:
        sc = load_scenario(
            "hexagon",
            [f"control.passivity={passivity}", f"control.solver={solver}", "run.duration_s=20"],
        )
        t = time.process_time()
        r = simulate(sc, None, t0_ns=1_000_000_000)
        out[f"{passivity}/{solver}"] = r.end_s / (time.process_time() - t)
    print(json.dumps(out))
