"""Time the fast suite (``python -m pytest -m "not fleet"``) next to the machine's speed.

This machine's speed drifts by up to 1.6x within an hour (zero hypervisor steal), so a
suite time alone says little: each round prints the CPU time of a fixed pure-Python loop
(the calibration, measured just before) with the suite's wall and CPU time (children
included). Usage: ``python tools/suite_time.py [ROUNDS] [--one-process]`` from the
repository root (``--one-process``: also a run without pytest-xdist, each round).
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


def suite(*extra: str) -> tuple[float, float, int]:
    """(wall [s], CPU of the children [s], exit code) of one fast-suite run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter()
    rc = subprocess.call(
        [sys.executable, "-m", "pytest", "-q", "-m", "not fleet", *extra],
        stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - wall
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, rc


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--one-process"]
    rounds = int(args[0]) if args else 3
    variants: list[tuple[str, tuple[str, ...]]] = [("on every core", ())]
    if "--one-process" in sys.argv:
        variants.append(("in one process", ("-p", "no:xdist")))
    for k in range(rounds):
        for what, extra in variants:
            cal = calibration_s()
            wall, cpu, rc = suite(*extra)
            print(
                f"round {k + 1}: calibration {cal:.3f} s; suite {what}: {wall:.1f} s wall, "
                f"{cpu:.0f} s CPU, exit {rc}"
            )
