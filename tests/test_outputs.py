"""Output paths: checked before anything starts, one clear message and exit code 2, no
overwriting without --force, default log names that never collide, and no work folder
left behind unless it holds something useful."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import types
from pathlib import Path

import pytest
import tomli_w
from typer.testing import CliRunner

from delayfleet.errors import OutputError
from delayfleet.launch import fleet
from delayfleet.launch.cli import app
from delayfleet.launch.fleet import FleetOptions, run_fleet, sweep_work_folders
from delayfleet.outputs import (
    prepare_dir,
    release,
    release_if_empty,
    reserve_default_log,
    reserve_file,
)
from delayfleet.scenario import load_scenario
from tests.conftest import triangle_data

runner = CliRunner()
SHORT = ["--set", "run.duration_s=0.5", "-q"]


def _fails_cleanly(*args: str) -> str:
    res = runner.invoke(app, list(args))
    assert res.exit_code == 2, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    assert "Traceback" not in res.output
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


def test_sim_out_a_folder_is_one_message(tmp_path: Path) -> None:
    msg = _fails_cleanly("sim", *SHORT, "--out", str(tmp_path))
    assert (
        msg
        == f"error: --out {tmp_path} is a folder; give a file name, e.g. {tmp_path / 'run.mcap'}"
    )


def test_sim_out_under_a_file_or_where_nothing_can_be_made(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    msg = _fails_cleanly("sim", *SHORT, "--out", str(tmp_path / "f" / "run.mcap"))
    assert f"{tmp_path / 'f'} is a file, not a folder" in msg
    msg = _fails_cleanly("sim", *SHORT, "--out", "/proc/delayfleet-no/run.mcap")
    assert "cannot create the folder /proc/delayfleet-no" in msg


def test_out_refuses_an_existing_file_unless_force(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    log.write_bytes(b"precious")
    msg = _fails_cleanly("sim", *SHORT, "--out", str(log))
    assert msg == f"error: --out {log} exists; pass --force to overwrite it, or choose another name"
    assert log.read_bytes() == b"precious"
    res = runner.invoke(app, ["sim", *SHORT, "--out", str(log), "--force"])
    assert res.exit_code == 0, res.output
    assert log.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_run_out_a_folder_or_existing_fails_before_any_process(tmp_path: Path) -> None:
    before = set(Path(tempfile.gettempdir()).glob("delayfleet-*"))
    msg = _fails_cleanly("run", *SHORT, "--out", str(tmp_path))
    assert "is a folder" in msg
    (tmp_path / "x.mcap").write_bytes(b"x")
    assert "exists; pass --force" in _fails_cleanly(
        "run", *SHORT, "--out", str(tmp_path / "x.mcap")
    )
    assert set(Path(tempfile.gettempdir()).glob("delayfleet-*")) <= before  # no work folder


def test_a_refused_option_combination_leaves_no_log_and_starts_nothing(tmp_path: Path) -> None:
    """Refused before the log is reserved (one line, nothing printed before it): an empty
    log once stayed behind, and the same command then failed on its --out."""
    out = tmp_path / "x.mcap"
    for args, why in (
        (("--agent-nice", "5", "--realtime"), "--agent-nice orders nothing"),
        (("--tls", str(tmp_path / "certs"), "--listen", "tcp/127.0.0.1:7448"), "tls/ endpoint"),
        (("--listen", "tls/127.0.0.1:7448"), "--listen tls/127.0.0.1:7448 needs --tls DIR"),
        (("--shards", "7"), "--shards 7 exceeds the 6 robots"),  # SHORT: the hexagon
    ):
        assert why in _fails_cleanly("run", *SHORT, *args, "--out", str(out))
        assert not out.exists()


def test_run_fleet_never_starts_children_that_cannot_write_their_log(tmp_path: Path) -> None:
    sc = load_scenario(None, ["run.duration_s=0.5"])
    before = set(Path(tempfile.gettempdir()).glob("delayfleet-*"))
    with pytest.raises(OutputError, match="is a folder"):
        run_fleet(sc, FleetOptions(out=tmp_path, run_id="outcheck"))
    assert fleet.run_processes("outcheck") == {}
    assert set(Path(tempfile.gettempdir()).glob("delayfleet-*")) <= before


def test_world_out_is_checked_too(tmp_path: Path) -> None:
    (tmp_path / "w.mcap").write_bytes(b"x")
    msg = _fails_cleanly("world", "--out", str(tmp_path / "w.mcap"), "--run-id", "nope")
    assert "exists; pass --force" in msg


def test_plots_into_an_existing_file_is_one_message_before_the_analysis(tmp_path: Path) -> None:
    f = tmp_path / "figs"
    f.write_text("not a folder")
    # the log does not even exist: the folder is checked first
    msg = _fails_cleanly("analyze", str(tmp_path / "missing.mcap"), "--plots", str(f))
    assert msg == f"error: --plots {f} is a file; give a folder (it is created if missing)"


def test_every_other_output_path_is_one_message_before_any_work(tmp_path: Path) -> None:
    """layout, --movie, sweep --out and sweep-report --plots under a file, into a folder or
    over an existing file: one line and exit code 2 before anything is computed or
    replaced (each once raised a traceback, some after the work; layout overwrote files)."""
    afile = tmp_path / "a.toml"
    afile.write_text("keep me")
    assert _fails_cleanly("layout", "hexagon", "--out", str(afile)) == (
        f"error: --out {afile} exists; pass --force to overwrite it, or choose another name"
    )
    assert afile.read_text() == "keep me"
    assert "is a file, not a folder" in _fails_cleanly(
        "layout", "hexagon", "--out", str(afile / "l.json")
    )
    assert "is a folder" in _fails_cleanly("layout", "hexagon", "--out", str(tmp_path))
    forced = runner.invoke(app, ["layout", "hexagon", "--out", str(afile), "--force"])
    assert forced.exit_code == 0 and afile.read_text().startswith("{")
    log = tmp_path / "missing.mcap"  # the movie's path is judged before the log is read
    assert "is a file, not a folder" in _fails_cleanly(
        "analyze", str(log), "--movie", str(afile / "m.gif")
    )
    tri = tmp_path / "tri.toml"
    tri.write_text(tomli_w.dumps(triangle_data()))
    assert "is a file, not a folder" in _fails_cleanly(
        "sweep", str(tri), "--seeds", "1", "--out", str(afile / "sub")
    )
    bad = runner.invoke(  # announced, then refused on connecting: no traceback
        app, ["sweep", str(tri), "--seeds", "1", "--scheduler", "foo", "--out", str(tmp_path / "s")]
    )
    assert bad.exit_code == 2 and "Traceback" not in bad.output
    assert bad.stderr.strip().splitlines()[-1].startswith("error: --scheduler foo: ")
    assert not (tmp_path / "s").exists()
    assert "is a file" in _fails_cleanly("sweep-report", str(tmp_path), "--plots", str(afile))


def test_an_empty_log_says_so(tmp_path: Path) -> None:
    empty = tmp_path / "e.mcap"
    empty.touch()
    msg = _fails_cleanly("analyze", str(empty))
    assert "empty file (0 bytes)" in msg


def test_default_log_names_never_collide(tmp_path: Path) -> None:
    barrier = threading.Barrier(8)
    got: list[Path] = []
    lock = threading.Lock()

    def one() -> None:
        barrier.wait()
        p = reserve_default_log("same-second", tmp_path)
        with lock:
            got.append(p)

    threads = [threading.Thread(target=one) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    names = sorted(p.name for p in got)
    assert names == sorted(["same-second.mcap", *(f"same-second-{k}.mcap" for k in range(1, 8))])
    assert all(p.stat().st_size == 0 for p in got)


def test_two_sims_in_the_same_second_write_two_logs(tmp_path: Path) -> None:
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "delayfleet.launch", "sim", "--set", "run.duration_s=0.3", "-q"]
    procs = [
        subprocess.Popen(
            cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        for _ in range(2)
    ]
    errs = [p.communicate(timeout=120)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 2
    assert {e.split("log: ")[1].split()[0] for e in errs} == {
        str(p.relative_to(tmp_path)) for p in logs
    }


def test_reserve_and_release(tmp_path: Path) -> None:
    p = reserve_file(tmp_path / "a" / "b" / "log.mcap")
    assert p.exists() and p.stat().st_size == 0
    with pytest.raises(OutputError, match="exists"):
        reserve_file(p)
    release_if_empty(p)
    assert not p.exists()
    # the folders made for it go with it, every level (a failed start left an empty
    # logs/, and a/ of a/b/); one that was there before stays
    assert not (tmp_path / "a").exists()
    (tmp_path / "a").mkdir()
    p = reserve_file(tmp_path / "a" / "b" / "c" / "log.mcap")
    release(p)
    assert not (tmp_path / "a" / "b").exists() and (tmp_path / "a").is_dir()
    kept = reserve_file(tmp_path / "a" / "log.mcap")
    release_if_empty(kept)
    assert not kept.exists() and (tmp_path / "a").is_dir()
    p = reserve_file(tmp_path / "a" / "b" / "log.mcap")
    p.write_bytes(b"data")
    release_if_empty(p)
    assert p.read_bytes() == b"data"
    assert prepare_dir(tmp_path / "new" / "figs", what="--plots").is_dir()


def test_a_failed_start_keeps_its_work_folder_only_with_something_in_it(tmp_path: Path) -> None:
    quiet = tmp_path / "quiet"
    quiet.mkdir()
    (quiet / "agent-0.stderr").write_text("")
    (quiet / "scenario.toml").write_text("x")
    assert fleet._tidy_work_folder(quiet, keep=True) is None
    assert not quiet.exists()
    told = tmp_path / "told"
    told.mkdir()
    (told / "world.stderr").write_text("Traceback ...\n")
    (told / "agent-0.stderr").write_text("")
    (told / "agent-0.credentials").write_text("{}")
    (told / "users.txt").write_text("a:b")
    (told / "scenario.toml").write_text("x")
    assert fleet._tidy_work_folder(told, keep=True) == told
    assert sorted(p.name for p in told.iterdir()) == ["scenario.toml", "world.stderr"]
    assert fleet._tidy_work_folder(told, keep=False) is None
    assert not told.exists()


def test_a_work_folder_of_echoes_of_the_launchers_own_error_is_not_kept(tmp_path: Path) -> None:
    """A failed remote start (roles not ready): every local agent's stderr only repeats
    the launcher's error; such a folder was kept, with nothing in it to read."""
    echo = tmp_path / "echo"
    echo.mkdir()
    (echo / "scenario.toml").write_text("x")
    for i in range(3):
        (echo / f"agent-{i}.stderr").write_text(
            f"agent/{i}: the run did not start: stop requested: not started: roles not "
            "ready after 60 s: agent/4\n"
        )
    assert fleet._tidy_work_folder(echo, keep=True) is None and not echo.exists()
    said = tmp_path / "said"
    said.mkdir()
    (said / "agent-0.stderr").write_text(
        "agent/0: the run did not start: stop requested: not started: x\nTraceback ...\n"
    )
    assert fleet._tidy_work_folder(said, keep=True) == said


def test_the_work_folders_of_killed_launchers_are_swept(tmp_path: Path) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    gone = tmp_path / "delayfleet-r1-abc"
    gone.mkdir()
    (gone / fleet.LAUNCHER_FILE).write_text(fleet._launcher_stamp(dead.pid).replace("?", "1"))
    mine = tmp_path / "delayfleet-r2-abc"
    mine.mkdir()
    (mine / fleet.LAUNCHER_FILE).write_text(fleet._launcher_stamp(os.getpid()))
    starting = tmp_path / "delayfleet-r3-abc"  # no launcher file yet: never touched
    starting.mkdir()
    other = tmp_path / "delayfleet-notes"
    other.write_text("a file of that name")
    assert sweep_work_folders(tmp_path) == [gone]
    assert not gone.exists() and mine.exists() and starting.exists() and other.exists()


def test_a_child_not_ready_at_a_stop_is_terminated_at_once_and_is_no_failure(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stop during start-up (Ctrl-C): a child whose token was never seen was not
    subscribed to ctl/stop and never hears it, so it gets SIGTERM after NOT_READY_GRACE_S
    and is marked as stopped while starting (its exit is no failure), instead of waiting
    out STOP_GRACE_S twice (a trial's Ctrl-C took 8.5 s to end the command). A ready
    child that does not stop still gets the full grace first. Real processes (sleep),
    a router that only records its puts."""
    import signal

    from delayfleet.keys import Keys

    monkeypatch.setattr(fleet, "STOP_GRACE_S", 0.3)
    puts: list[str] = []
    router = types.SimpleNamespace(put=lambda key, payload: puts.append(str(key)))

    def child(role: str) -> fleet._Child:
        proc = subprocess.Popen(["sleep", "30"])
        return fleet._Child(role, proc, tmp_path / f"{role.replace('/', '_')}.err")

    kids = [child("world"), child("agent/0"), child("agent/1")]
    try:
        fleet._shutdown(kids, router, Keys("r1"), "interrupted (SIGINT)", {"world", "agent/0"})
    finally:
        for c in kids:
            if c.proc.poll() is None:
                c.proc.kill()
                c.proc.wait()
    assert puts == [Keys("r1").stop]  # the stop, for those that hear it
    assert [c.stopped_starting for c in kids] == [False, False, True]
    assert [c.proc.returncode for c in kids] == [-signal.SIGTERM] * 3


def test_a_role_that_cannot_reach_its_router_says_why_it_may_be_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without credentials, a refused connection reads as an address nobody listens on
    (Zenoh says the same for both): the message names --credentials and --tls (a trial
    followed the README's first remote example, which has none, and got no hint)."""
    from delayfleet.bus import free_port
    from delayfleet.errors import FleetError
    from delayfleet.keys import Keys
    from delayfleet.role import Role
    from delayfleet.security import CREDENTIALS_ENV

    monkeypatch.delenv(CREDENTIALS_ENV, raising=False)
    role = Role("agent/4", Keys("r1"), f"tcp/127.0.0.1:{free_port()}", 6, handle_signals=False)
    with pytest.raises(FleetError, match="cannot connect to the router") as info:
        role.__enter__()
    assert "--credentials" in str(info.value) and "--tls" in str(info.value)


def test_a_refused_connection_names_what_to_check_for_each_setting() -> None:
    """Zenoh says the same for a wrong password, a stale run's credentials, another CA's
    certificates and an address nobody listens on (a trial got the bare error for each,
    ending in a Rust source path): the hint names the scheme's mismatch with --tls when
    there is one, else every other cause."""
    from delayfleet.bus import zenoh_error_text
    from delayfleet.role import connect_hint

    assert "needs --tls" in connect_hint("tls/h:7447", credentials=True, tls=False)
    assert "endpoint is tcp/" in connect_hint("tcp/h:7447", credentials=True, tls=True)
    both = connect_hint("tls/h:7447", credentials=True, tls=True)
    assert "listens at tls/h:7447" in both and "this run's" in both and "certs --host" in both
    assert "placeholder" in connect_hint("tls/HOST:7447", credentials=True, tls=True)
    bare = connect_hint("tcp/h:7447", credentials=False, tls=False)
    assert "give the --credentials file" in bare and "--tls" in bare
    raw = (
        "Unable to connect to any of [Single(tls/198.51.100.1:7447)]!  at /root/.cargo/git/"
        "checkouts/zenoh-cc237f2570fab813/3b6d773/io/zenoh-transport/src/orchestrator.rs:447."
    )
    assert zenoh_error_text(Exception(raw)) == (
        "Unable to connect to any of [Single(tls/198.51.100.1:7447)]!"
    )
    # the router's: the location inside brackets (a review found it left there)
    bound = (
        "Can not create a new TCP listener bound to 127.0.0.1:47275: [127.0.0.1:47275: "
        "Address already in use (os error 98) at /root/.cargo/git/checkouts/zenoh-cc237f25"
        "70fab813/3b6d773/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:61.]"
    )
    assert zenoh_error_text(Exception(bound)) == (
        "Can not create a new TCP listener bound to 127.0.0.1:47275: [127.0.0.1:47275: "
        "Address already in use (os error 98)]"
    )


def test_run_help_states_the_launchers_wait_for_ready_roles() -> None:
    """`run --help` says how long the launcher waits for every role (remote ones too): the
    figure is FleetOptions' own (a trial's remote robot waited 60 s unexplained)."""
    res = CliRunner().invoke(app, ["run", "--help"])
    wait = FleetOptions(Path("x")).ready_timeout_s
    text = " ".join(res.output.replace("│", " ").split())  # rich's box, wrapped lines
    assert f"waits up to {wait:g} s for every role" in text


def test_the_end_hold_is_checked_before_anything_and_inf_never_expires() -> None:
    """FleetOptions.end_hold_s: NaN or negative is refused at once (inf crashed with an
    OverflowError after the log was reserved and the router opened); inf holds signals
    until the world is done."""
    import math

    from delayfleet.errors import FleetError

    for bad in (math.nan, -1.0):
        with pytest.raises(FleetError, match=r"end_hold_s must be >= 0"):
            FleetOptions(Path("x.mcap"), end_hold_s=bad)
    for no_limit in (math.inf, 1e300):  # (1e300 s in ns overflowed after the start)
        hold = fleet._Hold(no_limit)
        hold.since_ns = 0
        assert not hold.expired(2**62)
    finite = fleet._Hold(1.0)
    finite.since_ns = 0
    assert not finite.expired(999_999_999) and finite.expired(1_000_000_000)
