"""Time the fast suite (``python -m pytest -m "not fleet"``) next to the machine's speed.

This machine's speed drifts by up to 1.6x within an hour (zero hypervisor steal), so a
suite time alone says little: each round prints the CPU time of a fixed pure-Python loop
(the calibration, measured just before) with the suite's wall and CPU time (children
included). Usage: ``python tools/suite_time.py [ROUNDS]`` from the repository root.
"""

from __future__ import annotations

import resource
import subprocess
import sys
import time


def calibration_s() -> float:
    """CPU seconds of 3 million integer multiply-adds in the interpreter."""
    t = time.process_time()
    s = 0
    for i in range(3_000_000):
        s += i * i
    return time.process_time() - t


def suite() -> tuple[float, float, int]:
    """(wall [s], CPU of the children [s], exit code) of one fast-suite run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter()
    rc = subprocess.call(
        [sys.executable, "-m", "pytest", "-q", "-m", "not fleet"], stdout=subprocess.DEVNULL
    )
    wall = time.perf_counter() - wall
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, rc


if __name__ == "__main__":
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    for k in range(rounds):
        cal = calibration_s()
        wall, cpu, rc = suite()
        print(
            f"round {k + 1}: calibration {cal:.3f} s, suite {wall:.1f} s wall, {cpu:.0f} s CPU, exit {rc}"
        )
