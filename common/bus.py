"""Zenoh connection settings, in one helper (after zenoh-python's examples/common).

Every role is a client of the one router that the launcher hosts in its own process (a
Python session in router mode: no zenohd). Multicast scouting is off everywhere and the
router listens on loopback unless told otherwise, so a run never reaches another host by
accident.
"""

from __future__ import annotations

import json
import socket
from typing import Any

import zenoh

from delayfleet.errors import FleetError

__all__ = ["client_config", "free_port", "open_router", "router_config"]


def _base(mode: str) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    # detect a frozen peer within ~1 s instead of the 10 s default (liveliness, FACTS.md)
    c.insert_json5("transport/link/tx/lease", "1000")
    return c


def client_config(connect: str) -> zenoh.Config:
    """A client that connects to one router endpoint, e.g. ``tcp/127.0.0.1:7447``."""
    c = _base("client")
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    return c


def router_config(listen: str) -> zenoh.Config:
    c = _base("router")
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def open_router(listen: str | None = None, attempts: int = 5) -> tuple[Any, str]:
    """Open the run's router session; returns (session, endpoint clients connect to).

    With ``listen`` None a free loopback port is chosen (retried if another process takes
    it first). Raises FleetError if the endpoint cannot be bound.
    """
    last: Exception | None = None
    for _ in range(attempts if listen is None else 1):
        endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
        try:
            return zenoh.open(router_config(endpoint)), _connectable(endpoint)
        except zenoh.ZError as exc:
            last = exc
    raise FleetError(f"cannot open the Zenoh router on {listen or 'a loopback port'}: {last}")


def _connectable(endpoint: str) -> str:
    """The endpoint local clients should connect to (0.0.0.0 -> 127.0.0.1)."""
    return endpoint.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
