"""Zenoh key expressions of one run, defined once. Every key sits under
``delayfleet/<run_id>/`` so two runs on one router never hear each other.

========================  ===========  ==========================================
key                        from -> to   payload (delayfleet.wire)
========================  ===========  ==========================================
odom                       world ->     OdomMsg: every robot's true state, per sample
                           agents       (with world.odom_rate_hz > 0)
odom/<i>                   world ->     OdomMsg: robot i's true state, once per tick of
                           agent i      robot i (world.odom_rate_hz = 0, the default)
state/<i>                  agent i ->   StateMsg: robot i's position, sender stamp
                           netem
link/<src>/<dst>           netem ->     StateMsg of src, released after the link
                           agent dst    delay
inbox/<dst>                netem ->     InboxMsg: the states agent dst uses at one tick,
                           agent dst    with their delivery instants (netem.delivery
                                        = "tick", the default)
cmd/<i>                    agent i ->   CmdMsg: held input u, extra damping
                           world
diag/<i>                   agent i ->   DiagMsg: one tick's diagnostics + deliveries
                           world
netem/events/<shard>       netem ->     LinkEventsMsg: sent/scheduled/released/lost
                           world
stats/<role>               any ->       StatsMsg: invalid-message counters
                           world
ctl/start                  launcher ->  StartMsg: t0 and end of the run (repeated)
                           all
ctl/stop                   any -> all   StopMsg: stop now, with the reason
ctl/child                  launcher ->  ChildExitMsg: a child process ended badly
                           world
progress                   world ->     ProgressMsg: for the launcher's display
                           launcher
live                       world ->     LiveBatchMsg: the records just written, for
                           launcher     the live view (``run --live``)
alive/<role>/<digest>      liveliness   a role is subscribed and ready, running the
                                        scenario with this digest
========================  ===========  ==========================================

Roles: ``launcher``, ``world``, ``netem/<shard>``, ``agent/<i>``.
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass

__all__ = ["Keys", "new_run_id"]

ROOT = "delayfleet"
_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def new_run_id() -> str:
    """A fresh random run id (12 hex digits)."""
    return secrets.token_hex(6)


def valid_run_id(run_id: str) -> bool:
    return bool(_RUN_ID.fullmatch(run_id))


@dataclass(frozen=True)
class Keys:
    run_id: str

    def __post_init__(self) -> None:
        if not valid_run_id(self.run_id):
            raise ValueError(f"run id must match {_RUN_ID.pattern}, got {self.run_id!r}")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    @property
    def odom(self) -> str:
        return f"{self.prefix}/odom"

    def odom_of(self, i: int) -> str:
        return f"{self.prefix}/odom/{i}"

    @property
    def odom_all(self) -> str:
        return f"{self.prefix}/odom/*"

    def state(self, i: int) -> str:
        return f"{self.prefix}/state/{i}"

    @property
    def state_all(self) -> str:
        return f"{self.prefix}/state/*"

    def link(self, src: int, dst: int) -> str:
        return f"{self.prefix}/link/{src}/{dst}"

    def link_to(self, dst: int) -> str:
        return f"{self.prefix}/link/*/{dst}"

    def inbox(self, dst: int) -> str:
        return f"{self.prefix}/inbox/{dst}"

    def cmd(self, i: int) -> str:
        return f"{self.prefix}/cmd/{i}"

    @property
    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/*"

    def diag(self, i: int) -> str:
        return f"{self.prefix}/diag/{i}"

    @property
    def diag_all(self) -> str:
        return f"{self.prefix}/diag/*"

    def netem_events(self, shard: int) -> str:
        return f"{self.prefix}/netem/events/{shard}"

    @property
    def netem_events_all(self) -> str:
        return f"{self.prefix}/netem/events/*"

    def stats(self, role: str) -> str:
        return f"{self.prefix}/stats/{role}"

    @property
    def stats_all(self) -> str:
        return f"{self.prefix}/stats/**"

    @property
    def start(self) -> str:
        return f"{self.prefix}/ctl/start"

    @property
    def stop(self) -> str:
        return f"{self.prefix}/ctl/stop"

    @property
    def child_exit(self) -> str:
        return f"{self.prefix}/ctl/child"

    @property
    def clock_ping(self) -> str:
        """The launcher's clock probe (ClockPing), answered by every role on :meth:`clock`."""
        return f"{self.prefix}/ctl/clock"

    @property
    def clock_report(self) -> str:
        """The measured clock offsets (ClockReport), launcher -> world (recorded)."""
        return f"{self.prefix}/ctl/clocks"

    def clock(self, role: str) -> str:
        """A role's answer to a clock probe (ClockPong)."""
        return f"{self.prefix}/clock/{role}"

    @property
    def clock_all(self) -> str:
        return f"{self.prefix}/clock/**"

    @property
    def progress(self) -> str:
        return f"{self.prefix}/progress"

    @property
    def live(self) -> str:
        return f"{self.prefix}/live"

    def alive(self, role: str, digest: str = "*") -> str:
        """A role's liveliness token: ``alive/<role>/<scenario digest>`` (``*``: any)."""
        return f"{self.prefix}/alive/{role}/{digest}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def role_of_alive(self, key: str) -> str | None:
        """The role of a liveliness token's key (None if it is not one of this run)."""
        head = f"{self.prefix}/alive/"
        if not key.startswith(head) or "/" not in key[len(head) :]:
            return None
        return key[len(head) :].rsplit("/", 1)[0]

    def digest_of_alive(self, key: str) -> str | None:
        """The scenario digest a liveliness token's key carries."""
        return key.rsplit("/", 1)[1] if self.role_of_alive(key) is not None else None

    def index(self, key: str, position: int) -> int | None:
        """The integer at ``position`` after the prefix (``state/3`` -> 3 at position 1)."""
        parts = key[len(self.prefix) + 1 :].split("/")
        if position < len(parts) and parts[position].isdigit():
            return int(parts[position])
        return None
