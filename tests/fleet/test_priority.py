"""``--agent-nice`` for an ordinary user: the session niceness survives the kernel's rate
limit (one autogroup change per 100 ms machine-wide without CAP_SYS_ADMIN), which a
fleet test run as root never meets. Six processes in sessions of their own, stripped of
every capability, each lower their priority by 7 at once, as six agents of a fleet do: every session ends
at its process's niceness."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fleet.conftest import autogroups_on

CHILD = """
import os, time
from delayfleet.launch.cli_fleet import lower_priority
lower_priority(7)
want = min(19, os.getpriority(os.PRIO_PROCESS, 0))  # this test's niceness + 7
deadline = time.monotonic() + 20.0
while True:
    with open("/proc/self/autogroup") as f:
        nice = int(f.read().split()[-1])
    if nice == want or time.monotonic() > deadline:
        break
    time.sleep(0.05)
print(nice, want)
"""


def test_six_agents_without_privileges_all_get_their_session_niced() -> None:
    setpriv = shutil.which("setpriv")
    if not autogroups_on() or setpriv is None or os.geteuid() != 0:
        pytest.skip("needs autogroup scheduling, setpriv and root (to drop every capability)")
    strip = [setpriv, "--inh-caps=-all", "--bounding-set=-all", "--"]
    procs = [
        subprocess.Popen(
            [*strip, sys.executable, "-c", CHILD],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            cwd=Path(__file__).parents[2],
        )
        for _ in range(6)
    ]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err
        got, want = map(int, out.split())
        results.append((got, want))
    assert [got for got, _ in results] == [want for _, want in results], results
