"""The session niceness of the roles and of ``--agent-nice`` (launch/cli_fleet.py): raised
to the process's, capped, never lowered, retried while the kernel's rate limit refuses
it, harmless without autogroups. (The fleet test test_agent_nice_reaches_the_agents_only reads the result in
running agents; tests/fleet/test_priority.py starts agents as an ordinary user would.)"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from delayfleet.launch.cli_fleet import inherit_niceness, raise_session_niceness


class _Autogroup:
    """A /proc/self/autogroup that refuses the first ``refusals`` writes with EAGAIN."""

    def __init__(self, nice: int, refusals: int = 0) -> None:
        self.nice = nice
        self.refusals = refusals
        self.writes: list[str] = []

    def read_text(self) -> str:
        return f"/autogroup-42 nice {self.nice}\n"

    def write_text(self, text: str) -> int:
        self.writes.append(text)
        if self.refusals < 0:
            raise PermissionError(13, "Permission denied")
        if self.refusals > 0:
            self.refusals -= 1
            raise BlockingIOError(11, "Resource temporarily unavailable")
        self.nice = int(text)
        return len(text)


def test_the_session_niceness_is_raised_to_the_target_capped_and_never_lowered() -> None:
    group = _Autogroup(3)
    assert raise_session_niceness(7, group) is None  # type: ignore[arg-type]
    assert group.nice == 7
    assert raise_session_niceness(25, group) is None  # type: ignore[arg-type]
    assert group.nice == 19
    assert raise_session_niceness(5, group) is None  # type: ignore[arg-type]
    assert group.nice == 19 and group.writes == ["7", "19"]  # lowering it: not attempted


def test_a_change_the_rate_limit_refuses_is_retried_until_it_goes_through() -> None:
    group = _Autogroup(0, refusals=3)
    thread = raise_session_niceness(7, group, retry_s=(0.001, 0.002), give_up_s=5.0)  # type: ignore[arg-type]
    assert thread is not None  # refused at once: a thread retries
    thread.join(5.0)
    assert not thread.is_alive()
    assert group.nice == 7 and group.writes == ["7"] * 4


def test_the_retries_end_when_it_gives_up() -> None:
    group = _Autogroup(0, refusals=10**9)
    thread = raise_session_niceness(7, group, retry_s=(0.001, 0.002), give_up_s=0.05)  # type: ignore[arg-type]
    assert thread is not None
    thread.join(5.0)
    assert not thread.is_alive() and group.nice == 0


def test_without_autogroups_nothing_happens(tmp_path: Path) -> None:
    assert raise_session_niceness(7, tmp_path / "absent") is None
    empty = tmp_path / "empty"
    empty.write_text("")
    assert raise_session_niceness(7, empty) is None
    assert empty.read_text() == ""


def test_a_refusal_other_than_the_rate_limit_is_said_once(
    capsys: pytest.CaptureFixture[str],
) -> None:
    group = _Autogroup(0, refusals=-1)
    assert raise_session_niceness(7, group) is None  # type: ignore[arg-type]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot set this session's niceness to 7" in err


def test_a_session_leader_gives_its_session_its_own_niceness(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    own = os.getpriority(os.PRIO_PROCESS, 0)
    group = _Autogroup(own - 1)  # below the process's: raised to it
    monkeypatch.setattr(os, "getsid", lambda pid: os.getpid())
    assert inherit_niceness(group) is None  # type: ignore[arg-type]
    assert group.nice == min(19, own)
    monkeypatch.setattr(os, "getsid", lambda pid: os.getpid() + 1)  # not a leader
    other = _Autogroup(own - 1)
    assert inherit_niceness(other) is None  # type: ignore[arg-type]
    assert other.writes == []
