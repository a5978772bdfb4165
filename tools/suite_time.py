"""Time the fast suite (``python -m pytest -m "not fleet"``) next to the machine's speed.

This machine's speed drifts by up to 1.8x within an hour (zero hypervisor steal), so a
suite time alone says little: each round prints the CPU time of a fixed pure-Python loop
(the calibration, measured just before) with the suite's wall and CPU time (children
included).

Usage, from the repository root::

    python tools/suite_time.py [ROUNDS] [--one-process] [--against DIR=PYTHON]

``--one-process``: also a run without pytest-xdist, each round. ``--against``: also the
suite of another checkout DIR run by its own interpreter PYTHON, alternating with this
one in every round (an A/B in one session; the two rounds of one variant are its A/A).
The other checkout needs its own install, since the package maps to its checkout::

    git worktree add /tmp/before <commit>
    python -m venv --system-site-packages /tmp/before-env
    /tmp/before-env/bin/pip install --no-deps --no-build-isolation -e /tmp/before
    python tools/suite_time.py 3 --against /tmp/before=/tmp/before-env/bin/python
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time

from delayfleet.launch.bench import machine_speed_s


def suite(*extra: str, python: str = sys.executable, cwd: str = ".") -> tuple[float, float, int]:
    """(wall [s], CPU of the children [s], exit code) of one fast-suite run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter()
    rc = subprocess.call(
        [python, "-m", "pytest", "-q", "-m", "not fleet", *extra],
        stdout=subprocess.DEVNULL,
        cwd=cwd,
    )
    wall = time.perf_counter() - wall
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, rc


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description="the fast suite's wall and CPU time")
    parser.add_argument("rounds", nargs="?", type=int, default=3, help="rounds (default 3)")
    parser.add_argument("--one-process", action="store_true", help="also without xdist")
    parser.add_argument(
        "--against",
        action="append",
        default=[],
        metavar="DIR=PYTHON",
        help="also another checkout, with its interpreter (default this one)",
    )
    args = parser.parse_args(argv)
    rounds = args.rounds
    variants: list[tuple[str, tuple[str, ...], str, str]] = [
        ("on every core", (), sys.executable, ".")
    ]
    if args.one_process:
        variants.append(("in one process", ("-p", "no:xdist"), sys.executable, "."))
    for against in args.against:
        folder, _, python = against.partition("=")
        if not folder:
            parser.error("--against DIR=PYTHON: the other checkout and its interpreter")
        # absolute: the suite runs in DIR (abspath, not resolve: a venv's python is a link)
        python = os.path.abspath(python) if os.sep in python else python or sys.executable
        variants.append((f"of {folder}", (), python, os.path.abspath(folder)))
    for k in range(rounds):
        for what, extra, python, cwd in variants:
            cal, _ = machine_speed_s()
            wall, cpu, rc = suite(*extra, python=python, cwd=cwd)
            print(
                f"round {k + 1}: calibration {cal:.3f} s; suite {what}: {wall:.1f} s wall, "
                f"{cpu:.0f} s CPU, exit {rc}",
                flush=True,
            )


if __name__ == "__main__":
    main(sys.argv[1:])
