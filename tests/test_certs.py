"""`delayfleet certs`: what it refuses, and that a failure leaves nothing it made behind."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from delayfleet import security
from delayfleet.errors import FleetError
from delayfleet.launch.cli import app
from delayfleet.security import host_problem, make_certs

runner = CliRunner()
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl here")


@pytest.mark.parametrize(
    ("host", "ok"),
    [
        ("robot-1.lab", True),
        ("198.51.100.7", True),
        ("2001:db8::1", True),
        ("*.lab.example", True),
        ("fleet.example.", False),
        ("fe80::1%eth0", False),
        ("300.1.1.1", False),
        ("*.example", False),
        ("", False),
        ("bad host", False),
        ("a,DNS:evil.com", False),
        ("-leading.example", False),
        ("x" * 64 + ".example", False),
    ],
)
def test_a_host_is_an_ip_address_or_a_dns_name(host: str, ok: bool) -> None:
    assert (host_problem(host) is None) == ok


def test_bad_hosts_and_a_file_are_refused_before_anything_is_made(tmp_path: Path) -> None:
    result = runner.invoke(app, ["certs", str(tmp_path / "c"), "--host", "a,DNS:evil.com"])
    assert result.exit_code == 2
    assert "--host 'a,DNS:evil.com' is neither an IP address nor a DNS name" in result.stderr
    assert not (tmp_path / "c").exists()
    (tmp_path / "f").write_text("")
    result = runner.invoke(app, ["certs", str(tmp_path / "f")])
    assert result.exit_code == 2 and "is a file" in result.stderr
    assert "Traceback" not in result.output


@needs_openssl
def test_a_failure_half_way_leaves_nothing_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = security._openssl
    calls: list[str] = []

    def third_fails(*args: str) -> None:
        calls.append(args[0])
        if len(calls) == 3:
            raise FleetError("openssl x509 failed: simulated")
        real(*args)

    monkeypatch.setattr(security, "_openssl", third_fails)
    new = tmp_path / "new"
    with pytest.raises(FleetError, match="simulated"):
        make_certs(new)
    assert not new.exists()  # made by the call: removed whole
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    calls.clear()
    with pytest.raises(FleetError, match="simulated"):
        make_certs(kept)
    assert [p.name for p in kept.iterdir()] == ["notes.txt"]  # only what it made is gone
    deep = tmp_path / "a" / "b" / "c"
    calls.clear()
    with pytest.raises(FleetError, match="simulated"):
        make_certs(deep)
    assert not (tmp_path / "a").exists()  # every folder it made
    monkeypatch.setattr(security, "_openssl", real)
    (kept / "run.sh").write_text("#!/bin/sh\n")
    (kept / "run.sh").chmod(0o755)
    files: Any = make_certs(kept, ["robot-1.lab"])  # and a retry then works
    assert files.ca.exists() and files.router_cert.exists()
    assert (kept / "run.sh").stat().st_mode & 0o777 == 0o755  # not the user's files
    assert files.router_key.stat().st_mode & 0o777 == 0o600


def test_run_refuses_tls_with_insecure_and_a_tls_folder_that_is_not_one(tmp_path: Path) -> None:
    log = tmp_path / "r.mcap"
    result = runner.invoke(app, ["run", "--tls", str(tmp_path), "--insecure", "--out", str(log)])
    assert result.exit_code == 2
    assert "--tls and --insecure contradict each other" in result.stderr
    result = runner.invoke(app, ["run", "--tls", str(tmp_path / "none"), "--out", str(log)])
    assert result.exit_code == 2 and "none does not exist: it must be a folder" in result.stderr
    (tmp_path / "f").write_text("")
    result = runner.invoke(app, ["run", "--tls", str(tmp_path / "f"), "--out", str(log)])
    assert result.exit_code == 2 and "f is a file, not a folder" in result.stderr
    assert not log.exists()
