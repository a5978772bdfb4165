"""Cost of one scene frame in the world node: build + encode the Foxglove scene messages
and the edge-error record, and write them to an in-memory MCAP recorder.

    python tools/scene_cost.py [SCENARIO] [--frames K]

Prints the CPU time per frame and per scene message (thread time: what the world pays,
also on a loaded machine; the fleet's world builds one message per step) and the
wall-clock mean, p50 and p99 per frame [us] over K frames (default 2000) of the
scenario's start positions and full beliefs (every robot believes every neighbour
somewhere).
"""

from __future__ import annotations

import argparse
import io
import time

import numpy as np

from delayfleet.keys import Keys
from delayfleet.scenario import load_scenario
from delayfleet.transport import MemoryBus, VirtualClock
from delayfleet.world.node import WorldNode
from delayfleet.world.recorder import Recorder


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default="hexagon")
    ap.add_argument("--frames", type=int, default=2000)
    args = ap.parse_args()
    sc = load_scenario(args.scenario, [])
    n = sc.robots
    rng = np.random.default_rng(0)
    z = np.array(sc.start.positions, dtype=np.float64)
    x = rng.normal(scale=0.1, size=(n, 2))
    with Recorder(io.BytesIO()) as rec:
        node = WorldNode(sc, MemoryBus(VirtualClock(0)), Keys("cost"), 0, rec)
        for i in range(n):
            node.beliefs[i] = {
                j: (float(z[j, 0]) + 0.01, float(z[j, 1])) for j, _ in sc.formation.neighbours(i)
            }
        costs = []
        cpu0 = time.thread_time_ns()
        for k in range(args.frames):
            t = time.perf_counter_ns()
            node._scene(k * 40_000_000, z, x)
            costs.append(time.perf_counter_ns() - t)
        cpu_us = (time.thread_time_ns() - cpu0) * 1e-3 / args.frames
    us = np.array(costs) * 1e-3
    per_msg = cpu_us * args.frames / max(node.scene_messages, 1)
    print(
        f"CPU time per frame {cpu_us:.0f} us (this thread; at 25 Hz {cpu_us * 25e-4:.2f} % of a "
        f"core), {node.scene_messages // args.frames} scene messages per frame, "
        f"{per_msg:.0f} us per message (the edge-error record shared out)"
    )
    print(
        f"{args.scenario}: {n} robots, {len(sc.formation.edges)} edges: scene frame mean "
        f"{us.mean():.0f} us, p50 {np.percentile(us, 50):.0f} us, p99 {np.percentile(us, 99):.0f} us "
        f"({args.frames} frames); at 25 Hz {us.mean() * 25e-4:.2f} % of a core"
    )


if __name__ == "__main__":
    main()
