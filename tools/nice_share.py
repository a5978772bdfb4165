"""How much CPU a niced process gets, with and without a session of its own.

Usage: ``python tools/nice_share.py [NICE]`` (default 10). Runs three 3 s busy loops at
once, three times: all in one session with the first niced; each in its own session
(as the launcher starts every role) with the first niced; and the same with the first
one's session niced too (``/proc/self/autogroup``, what ``lower_priority`` does). Prints
the niced loop's iterations over the mean of the two plain ones. With autogroup
scheduling on (``/proc/sys/kernel/sched_autogroup_enabled``) the second ratio is ~1:
niceness alone counts only within a session.
"""

from __future__ import annotations

import os
import subprocess
import sys

LOOP = "import time\nend = time.monotonic() + 3.0\nn = 0\nwhile time.monotonic() < end: n += 1\nprint(n)"


def _run(own_sessions: bool, nice: int, session_nice: bool) -> float:
    def lower() -> None:
        os.nice(nice)
        if session_nice:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(nice))

    procs = [
        subprocess.Popen(
            [sys.executable, "-c", LOOP],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=own_sessions,
            preexec_fn=lower if k == 0 else None,
        )
        for k in range(3)
    ]
    niced, *plain = (int(p.communicate()[0]) for p in procs)
    return niced / (sum(plain) / len(plain))


def main(argv: list[str]) -> int:
    nice = int(argv[0]) if argv else 10
    with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
        print(f"autogroup scheduling: {'on' if f.read().strip() == '1' else 'off'}")
    print(f"one session, niced by {nice}: {_run(False, nice, False):.2f} of a plain loop")
    print(f"own sessions, niced by {nice}: {_run(True, nice, False):.2f} of a plain loop")
    print(f"own sessions, process and session niced: {_run(True, nice, True):.2f} of a plain loop")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
