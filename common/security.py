"""Who may do what on a run's router: per-run credentials, the access-control list, TLS.

Every run is closed by default. The launcher makes one Zenoh user per role
(``launcher``, ``world``, ``netem-<k>``, ``agent-<i>``) with a random password, writes
each role's credentials to its own file in the run's work folder (a ``mkdtemp`` folder,
mode 0700; every file 0600), and the router it hosts accepts only those users
(``transport/auth/usrpwd``, a ``user:password`` dictionary file, also 0600) and lets each
one put and subscribe only its own keys (``access_control``, default deny). A child gets
the *path* of its credentials file (``--credentials FILE``; the CLI hands it to
:class:`~delayfleet.role.Role` through :data:`CREDENTIALS_ENV`); the password itself is
only ever the file's content, never an argument or an environment variable.

What the ACL allows (every key under ``delayfleet/<run-id>/``; see :func:`role_permissions`):

==========  ====================================================  ==========================================
role        puts                                                  subscribes to
==========  ====================================================  ==========================================
agent i     cmd/i, state/i, diag/i, stats/agent/i, alive/agent/i,  odom, odom/i, link/*/i, inbox/i,
            clock/agent/i                                         ctl/*, alive/launcher
world       odom, odom/*, progress, live, stats/world, ctl/stop,   cmd/*, diag/*, netem/events/*, stats/**,
            alive/world, clock/world                              ctl/*, alive/launcher
netem k     link/*/j, inbox/j (j of its shard), netem/events/k,    state/*, ctl/*, alive/launcher
            stats/netem/k, alive/netem/k, clock/netem/k
launcher    ctl/*, alive/launcher                                  progress, live, ctl/stop, stats/**, clock/**,
                                                                  alive/**
==========  ====================================================  ==========================================

(alive/... entries are liveliness tokens and liveliness subscriptions.) The world may put
``ctl/stop`` as well as the launcher: it stops the run when the formation diverges
(``world/process.py``). The launcher normally hosts the router, whose own session is
local and not filtered; its user is for a launcher that connects as a client.

TLS (:func:`make_certs`, ``delayfleet certs DIR``): a CA, a router certificate (names
localhost, 127.0.0.1 and every ``--host``) and a client certificate, made with the
``openssl`` command; with ``--tls DIR`` the router listens on ``tls/`` and asks every
client for a certificate signed by the CA (mutual TLS), on top of the passwords.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import secrets
import shutil
import stat
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from delayfleet.errors import FleetError
from delayfleet.keys import Keys

__all__ = [
    "CREDENTIALS_ENV",
    "TLS_ENV",
    "Credentials",
    "RunSecurity",
    "TlsFiles",
    "acl_config",
    "credentials_from_env",
    "make_certs",
    "make_run_security",
    "role_permissions",
    "roles_of",
    "tls_from_env",
    "user_of",
]

CREDENTIALS_ENV = "DELAYFLEET_CREDENTIALS"  # the path of a role's credentials file
TLS_ENV = "DELAYFLEET_TLS"  # the folder of `delayfleet certs`


def user_of(role: str) -> str:
    """The Zenoh user name of a role (``agent/3`` -> ``agent-3``)."""
    return role.replace("/", "-")


def roles_of(robots: int, shards: int) -> list[str]:
    """Every role of a run, launcher first."""
    return [
        "launcher",
        "world",
        *(f"netem/{k}" for k in range(shards)),
        *(f"agent/{i}" for i in range(robots)),
    ]


def _write_private(path: Path, text: str) -> None:
    """Create ``path`` readable and writable by its owner only (fails if it exists)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


@dataclass(frozen=True)
class Credentials:
    """One role's Zenoh user and password (the content of its credentials file)."""

    user: str
    password: str

    def write(self, path: Path) -> None:
        _write_private(path, json.dumps({"user": self.user, "password": self.password}) + "\n")

    @classmethod
    def read(cls, path: Path) -> Credentials:
        """Read a credentials file; refuses one that others may read."""
        try:
            mode = path.stat().st_mode
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise FleetError(f"cannot read the credentials file {path}: {exc}") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise FleetError(
                f"credentials file {path} is readable by others (mode {stat.S_IMODE(mode):o}): "
                f"chmod 600 {path}"
            )
        if not (
            isinstance(data, dict)
            and isinstance(data.get("user"), str)
            and isinstance(data.get("password"), str)
            and data["user"]
            and data["password"]
        ):
            raise FleetError(f"credentials file {path}: expected {{'user': ..., 'password': ...}}")
        return cls(data["user"], data["password"])


def credentials_from_env() -> Credentials | None:
    """The credentials whose file :data:`CREDENTIALS_ENV` names (None if unset)."""
    raw = os.environ.get(CREDENTIALS_ENV, "")
    return Credentials.read(Path(raw)) if raw else None


@dataclass(frozen=True)
class Permissions:
    """What one user may do (key expressions under the run's prefix)."""

    put: tuple[str, ...]
    subscribe: tuple[str, ...]
    token: tuple[str, ...]
    watch: tuple[str, ...]  # liveliness subscriptions (and queries)


def role_permissions(role: str, keys: Keys, robots: int, shards: int) -> Permissions:
    """The keys ``role`` may put, subscribe to, declare a token on and watch."""
    ctl = f"{keys.prefix}/ctl/*"
    launcher = keys.alive("launcher")
    if role == "launcher":
        return Permissions(
            put=(ctl,),
            subscribe=(keys.progress, keys.stop, keys.stats_all, keys.clock_all, keys.live),
            token=(launcher,),
            watch=(keys.alive_all,),
        )
    if role == "world":
        return Permissions(
            put=(
                keys.odom,
                keys.odom_all,
                keys.progress,
                keys.live,
                keys.stats("world"),
                keys.stop,
                keys.clock("world"),
            ),
            subscribe=(keys.cmd_all, keys.diag_all, keys.netem_events_all, keys.stats_all, ctl),
            token=(keys.alive("world"),),
            watch=(launcher,),
        )
    kind, _, index = role.partition("/")
    if kind == "netem" and index.isdigit() and int(index) < shards:
        k = int(index)
        return Permissions(
            put=(
                *(keys.link_to(j) for j in range(robots) if j % shards == k),
                *(keys.inbox(j) for j in range(robots) if j % shards == k),
                keys.netem_events(k),
                keys.stats(role),
                keys.clock(role),
            ),
            subscribe=(keys.state_all, ctl),
            token=(keys.alive(role),),
            watch=(launcher,),
        )
    if kind == "agent" and index.isdigit() and int(index) < robots:
        i = int(index)
        return Permissions(
            put=(keys.cmd(i), keys.state(i), keys.diag(i), keys.stats(role), keys.clock(role)),
            subscribe=(keys.odom, keys.odom_of(i), keys.link_to(i), keys.inbox(i), ctl),
            token=(keys.alive(role),),
            watch=(launcher,),
        )
    raise ValueError(f"no such role: {role!r}")


def acl_config(keys: Keys, robots: int, shards: int) -> dict[str, Any]:
    """The router's ``access_control`` section: deny everything but each role's own keys.

    Seen from the router, a client's put or declaration is ``ingress``; a sample (or a
    liveliness token) the router forwards to a client is ``egress``. Each user gets: put
    on its own keys (ingress); declare a subscriber on, and be sent samples of, the keys
    it reads (ingress declare_subscriber, egress put); declare its own liveliness token;
    watch the tokens it needs (ingress declare_liveliness_subscriber and liveliness_query,
    egress liveliness_token); and learn of the subscriptions its puts may reach (egress
    declare_subscriber: a client's publisher sends nothing without it). Nothing else (no
    delete, no queries, no queryables)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], exprs: tuple[str, ...]) -> str:
        rules.append(
            {
                "id": rid,
                "permission": "allow",
                "flows": [flow],
                "messages": messages,
                "key_exprs": list(exprs),
            }
        )
        return rid

    perms = {
        role: role_permissions(role, keys, robots, shards) for role in roles_of(robots, shards)
    }
    # every subscription of the run (the launcher's, in the router, declares the same keys)
    subscriptions = sorted({e for p in perms.values() for e in p.subscribe})
    for role, p in perms.items():
        user = user_of(role)
        # a client publisher sends only where it knows of a matching subscriber (measured:
        # with the subscribers' declarations filtered out, no put left the client), so
        # each user is told of the subscriptions its own puts may reach, and only those
        audience = tuple(
            e
            for e in subscriptions
            if any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(k)) for k in p.put)
        )
        ids = [
            rule(f"{user}:put", "ingress", ["put"], p.put),
            rule(f"{user}:audience", "egress", ["declare_subscriber"], audience),
            rule(f"{user}:subscribe", "ingress", ["declare_subscriber"], p.subscribe),
            rule(f"{user}:receive", "egress", ["put"], p.subscribe),
            rule(f"{user}:token", "ingress", ["liveliness_token"], p.token),
            rule(
                f"{user}:watch",
                "ingress",
                ["declare_liveliness_subscriber", "liveliness_query"],
                p.watch,
            ),
            rule(f"{user}:watched", "egress", ["liveliness_token"], p.watch),
        ]
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class RunSecurity:
    """A run's secrets on disk: the router's user dictionary and one file per role."""

    dictionary: Path
    files: dict[str, Path]  # role -> its credentials file
    acl: dict[str, Any]


def make_run_security(workdir: Path, keys: Keys, robots: int, shards: int) -> RunSecurity:
    """Fresh random credentials for every role of a run, written under ``workdir``.

    ``workdir`` must be private to its owner (``tempfile.mkdtemp`` makes it 0700); every
    file is created 0600. The passwords use ``[A-Za-z0-9_-]`` only (the dictionary file
    is ``user:password`` lines)."""
    if stat.S_IMODE(workdir.stat().st_mode) & (stat.S_IRWXG | stat.S_IRWXO):
        raise FleetError(f"{workdir} is accessible to others: credentials would leak")
    lines: list[str] = []
    files: dict[str, Path] = {}
    for role in roles_of(robots, shards):
        cred = Credentials(user_of(role), secrets.token_urlsafe(24))
        path = workdir / f"{cred.user}.credentials"
        cred.write(path)
        files[role] = path
        lines.append(f"{cred.user}:{cred.password}")
    dictionary = workdir / "users.txt"
    _write_private(dictionary, "\n".join(lines) + "\n")
    return RunSecurity(dictionary, files, acl_config(keys, robots, shards))


# -- TLS


@dataclass(frozen=True)
class TlsFiles:
    """The files of ``delayfleet certs DIR``."""

    ca: Path
    router_cert: Path
    router_key: Path
    client_cert: Path
    client_key: Path

    @classmethod
    def of(cls, folder: Path, *, router: bool = True) -> TlsFiles:
        """The files in ``folder`` (FleetError if one is missing; with ``router`` False only
        the CA certificate and the client's files are needed: a remote host's copy)."""
        folder = folder.resolve()
        if not folder.is_dir():
            what = "is a file, not" if folder.exists() else "does not exist: it must be"
            made = (
                f"a folder made by `delayfleet certs {folder}`"
                if router
                else "a folder made by `delayfleet certs` on the launcher's host, or, on a "
                "robot's own host, one holding copies of its ca.pem, client.pem and client.key "
                "(not one made there: certificates of another CA are refused)"
            )
            raise FleetError(f"TLS folder {folder} {what} {made}")
        files = cls(
            folder / "ca.pem",
            folder / "router.pem",
            folder / "router.key",
            folder / "client.pem",
            folder / "client.key",
        )
        needed = [files.ca, files.client_cert, files.client_key]
        if router:
            needed += [files.router_cert, files.router_key]
        missing = [str(p) for p in needed if not p.is_file()]
        if missing:
            raise FleetError(
                f"TLS folder {folder} lacks {', '.join(missing)} (on the launcher's host make "
                f"it with `delayfleet certs {folder}`; on a remote robot's host copy ca.pem, "
                "client.pem and client.key from the launcher's folder: certificates of "
                "another CA are refused)"
            )
        return files


def tls_from_env() -> TlsFiles | None:
    """The TLS files of the folder :data:`TLS_ENV` names (None if unset)."""
    raw = os.environ.get(TLS_ENV, "")
    return TlsFiles.of(Path(raw), router=False) if raw else None


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise FleetError("`delayfleet certs` needs the openssl command, which is not installed")
    done = subprocess.run([exe, *args], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise FleetError(f"openssl {args[0]} failed: {done.stderr.strip()}")


def _san(hosts: list[str]) -> str:
    names = []
    for h in dict.fromkeys(["localhost", "127.0.0.1", *hosts]):
        try:
            ipaddress.ip_address(h)
            names.append(f"IP:{h}")
        except ValueError:
            names.append(f"DNS:{h}")
    return ",".join(names)


CERT_FILES = ("ca.key", "ca.pem", "ca.srl", "router.key", "router.pem", "client.key", "client.pem")
"""The files ``delayfleet certs`` writes into its folder."""
_DNS_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def host_problem(host: str) -> str | None:
    """Why ``host`` cannot be a name in a certificate (None: an IP address or a DNS name
    of letters, digits and '-' in dot-separated labels)."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        pass
    else:
        if isinstance(ip, ipaddress.IPv6Address) and ip.scope_id is not None:
            return f"--host {host!r}: a scoped IPv6 address (%zone) cannot be in a certificate"
        return None
    labels = host.split(".")
    if labels[0] == "*" and len(labels) > 2:  # a wildcard name: *.lab.example
        labels = labels[1:]
    if len(host) > 253 or not all(_DNS_LABEL.fullmatch(label) for label in labels):
        return (
            f"--host {host!r} is neither an IP address nor a DNS name (letters, digits and "
            "'-' in labels separated by dots, no trailing dot; *.NAME for a wildcard)"
        )
    if all(label.isdigit() for label in labels):
        return f"--host {host!r} looks like a mistyped IP address (all its labels are numbers)"
    return None


def make_certs(folder: Path, hosts: list[str] | None = None, days: int = 365) -> TlsFiles:
    """A CA, a router certificate for localhost, 127.0.0.1 and ``hosts``, and a client
    certificate, all signed by the CA (EC P-256), in ``folder`` (created 0700; keys 0600).

    Refuses to overwrite an existing CA, a ``folder`` that is a file, and a host that is
    neither an IP address nor a DNS name. A failure leaves nothing behind that it made.
    The CA's private key stays in the folder (``ca.key``): keep it, or delete it once the
    certificates are made."""
    for h in hosts or []:
        if (problem := host_problem(h)) is not None:
            raise FleetError(problem)
    if folder.exists() and not folder.is_dir():
        raise FleetError(f"{folder} is a file: give `delayfleet certs` a folder to create")
    existing = [name for name in CERT_FILES if (folder / name).exists()]
    if existing:
        raise FleetError(
            f"{folder} already holds {', '.join(existing)}: use another folder or remove them"
        )
    # the topmost folder this call makes (None: ``folder`` exists), to remove on failure
    top = next((p for p in reversed((folder, *folder.parents)) if not p.exists()), None)
    mode = None if top is not None else stat.S_IMODE(folder.stat().st_mode)
    ours = [folder / name for name in CERT_FILES]
    existed = {p for p in ours if p.exists()}
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
        _write_certs(folder, hosts or [], days)
    except BaseException:
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        else:  # only what it wrote; the folder's own mode back
            for p in ours:
                if p not in existed:
                    with contextlib.suppress(OSError):
                        p.unlink()
            with contextlib.suppress(OSError):
                os.chmod(folder, mode or 0o700)
        raise
    for p in ours:  # its own files only: keys private, certificates readable
        if p.is_file():
            os.chmod(p, 0o600 if p.suffix == ".key" else 0o644)
    return TlsFiles.of(folder)


def _write_certs(folder: Path, hosts: list[str], days: int) -> None:
    key = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    old_umask = os.umask(0o077)  # every file openssl writes: owner only
    try:
        _openssl(
            "req", "-x509", *key, "-keyout", str(folder / "ca.key"), "-out", str(folder / "ca.pem"),
            "-days", str(days), "-subj", "/CN=delayfleet CA",
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign",
        )  # fmt: skip
        leaves = {
            "router": ("delayfleet router", _san(hosts or []), "serverAuth"),
            "client": ("delayfleet client", "DNS:delayfleet-client", "clientAuth"),
        }
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            for name, (cn, san, usage) in leaves.items():
                csr, ext = Path(tmp) / f"{name}.csr", Path(tmp) / f"{name}.ext"
                ext.write_text(
                    f"subjectAltName={san}\nbasicConstraints=critical,CA:FALSE\n"
                    f"keyUsage=critical,digitalSignature\nextendedKeyUsage={usage}\n"
                )
                _openssl(
                    "req", *key, "-keyout", str(folder / f"{name}.key"), "-out", str(csr),
                    "-subj", f"/CN={cn}",
                )  # fmt: skip
                _openssl(
                    "x509", "-req", "-in", str(csr), "-CA", str(folder / "ca.pem"),
                    "-CAkey", str(folder / "ca.key"), "-CAcreateserial",
                    "-out", str(folder / f"{name}.pem"), "-days", str(days),
                    "-extfile", str(ext),
                )  # fmt: skip
    finally:
        os.umask(old_umask)
