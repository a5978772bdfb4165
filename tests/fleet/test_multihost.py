"""Robots on another host: two Linux network namespaces joined by a veth pair.

The launcher (with its router, the world, the relay and robots 0 to 3) runs in namespace
A at 198.51.100.1, robots 4 and 5 in namespace B at 198.51.100.2, each started by hand as
a user would on another machine (``delayfleet agent ... --connect tls/... --credentials
... --tls ...``), over mutual TLS with the run's per-role passwords. The addresses are
from a documentation range (RFC 5737) and exist only inside the two namespaces, which the
test makes and removes; nothing leaves this machine. Root only (skipped, saying why,
elsewhere).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from delayfleet.analysis.reader import read_log
from delayfleet.analysis.report import analyze
from delayfleet.bus import free_port
from delayfleet.keys import new_run_id
from delayfleet.security import make_certs
from tests.fleet.conftest import processes_of

pytestmark = pytest.mark.timeout(240)

HOST_A, HOST_B = "198.51.100.1", "198.51.100.2"
REMOTE = (4, 5)


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str]]:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = new_run_id()[:8]
    a, b = f"dfa-{tag}", f"dfb-{tag}"
    va, vb = f"va{tag[:6]}", f"vb{tag[:6]}"
    made = _ip("netns", "add", a)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
    try:
        steps = [
            ("netns", "add", b),
            ("link", "add", va, "type", "veth", "peer", "name", vb),
            ("link", "set", va, "netns", a),
            ("link", "set", vb, "netns", b),
            ("-n", a, "addr", "add", f"{HOST_A}/24", "dev", va),
            ("-n", b, "addr", "add", f"{HOST_B}/24", "dev", vb),
            ("-n", a, "link", "set", va, "up"),
            ("-n", b, "link", "set", vb, "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = _ip(*step)
            if done.returncode != 0:
                pytest.skip(f"cannot set up the namespaces: ip {' '.join(step)}: {done.stderr}")
        yield a, b
    finally:
        _ip("netns", "del", a)
        _ip("netns", "del", b)


def test_robots_on_another_host_over_mutual_tls(
    tmp_path: Path, two_hosts: tuple[str, str], no_orphans: list[str]
) -> None:
    ns_a, ns_b = two_hosts
    certs = tmp_path / "certs"
    make_certs(certs, [HOST_A])
    run_id = new_run_id()
    no_orphans.append(run_id)
    endpoint = f"tls/{HOST_A}:{free_port()}"
    out = tmp_path / "two-hosts.mcap"
    common = ["--set", "run.duration_s=6", "--set", "control.passivity=qp2"]
    cmd = [sys.executable, "-m", "delayfleet.launch", "run", "hexagon", *common]
    cmd += ["--out", str(out), "--run-id", run_id, "--listen", endpoint, "--tls", str(certs)]
    for i in REMOTE:
        cmd += ["--remote", str(i)]
    launcher = subprocess.Popen(
        ["ip", "netns", "exec", ns_a, *cmd],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    creds: dict[int, str] = {}
    got = threading.Event()
    err_lines: list[str] = []

    def read_stderr() -> None:
        assert launcher.stderr is not None
        for line in launcher.stderr:
            err_lines.append(line)
            head = "credentials of remote robot "
            if line.startswith(head):
                robot, _, path = line[len(head) :].strip().partition(": ")
                creds[int(robot)] = path
                if len(creds) == len(REMOTE):
                    got.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    agents: list[subprocess.Popen[bytes]] = []
    try:
        assert got.wait(90), "".join(err_lines)
        for i in REMOTE:
            agent = [sys.executable, "-m", "delayfleet.launch", "agent", "hexagon", *common]
            agent += ["--id", str(i), "--connect", endpoint, "--run-id", run_id]
            agent += ["--credentials", creds[i], "--tls", str(certs)]
            agents.append(
                subprocess.Popen(
                    ["ip", "netns", "exec", ns_b, *agent],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                )
            )
        launcher.wait(180)
        reader.join(10)
        for p in agents:
            _, agent_err = p.communicate(timeout=30)
            assert p.returncode == 0, agent_err.decode()
    finally:
        procs: list[subprocess.Popen[str] | subprocess.Popen[bytes]] = [launcher, *agents]
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join(10)
        if launcher.stderr is not None:
            launcher.stderr.close()
    assert launcher.returncode == 0, "".join(err_lines)
    log = read_log(out)
    assert sorted(log.diag) == list(range(6))
    assert log.truth.t[-1] == pytest.approx(6.0, abs=0.05)
    report = analyze(log)
    assert report["formation"]["diverged"] is False
    # the remote robots' states crossed the veth pair twice (to the relay in A and back)
    # and arrived with the configured delays: the worst link's measured mean is within
    # 5 ms of its configured mean (about 1 ms of transport on one loaded 2-core host; the
    # relay's own release error is in the same report)
    remote_links = [r for r in report["links"] if r["from"] in REMOTE or r["to"] in REMOTE]
    assert remote_links and all(r["delivered"] for r in remote_links)
    worst = max(abs(r["measured_mean_ms"] - r["configured_mean_ms"]) for r in remote_links)
    release_p99 = (report["netem"]["release_error_ms"] or {}).get("p99") or 0.0
    assert worst <= 5.0 + release_p99, (worst, release_p99)
    # one kernel clock in both namespaces: every measured offset is within the round trip
    clocks = {r["role"]: r for r in report["clocks"]["roles"]}
    for i in REMOTE:
        r = clocks[f"agent/{i}"]
        assert abs(r["offset_ms"]) <= max(1.0, 0.5 * r["rtt_ms"]), r
    assert processes_of(run_id) == []
