"""What a message costs through Zenoh on this machine: receive and put, in CPU time.

    python tools/zenoh_costs.py

A router on a free loopback port (in this process) and two short-lived client processes
per case: one publishes at a steady rate, the other receives; each prints its own CPU
time (getrusage: every thread, Zenoh's included) per message. Cases:

- receive: 300 and 3000 messages/s of 80 B through a Python callback, or through a FIFO
  channel drained every 20 ms (a role's tick), and 1000/s of 2 kB (a fleet's odometry)
  into a keep-newest ring;
- put: a publisher that wakes 50 times a second and puts 1, 3 or 10 messages per wake.

Figures are CPU per message; a shared machine makes them noisy (run it twice).
"""

from __future__ import annotations

import json
import resource
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from typing import Any

import zenoh

SECONDS = 6.0


def _config(mode: str, endpoint: str) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    key = "listen/endpoints" if mode == "router" else "connect/endpoints"
    c.insert_json5(key, json.dumps([endpoint]))
    return c


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _receive(endpoint: str, kind: str) -> None:
    s = zenoh.open(_config("client", endpoint))
    count = [0]
    sub: Any  # zenoh.Subscriber of a callback or of a channel handler
    if kind == "callback":
        lock = threading.Lock()
        q: deque[tuple[bytes, int]] = deque()

        def on_sample(sample: object) -> None:
            at = time.time_ns()
            with lock:
                q.append((sample.payload.to_bytes(), at))  # type: ignore[attr-defined]

        sub = s.declare_subscriber("costs/**", on_sample)

        def drain() -> None:
            with lock:
                count[0] += len(q)
                q.clear()
    else:
        handler: Any = (
            zenoh.handlers.RingChannel(1) if kind == "ring" else zenoh.handlers.FifoChannel(1 << 16)
        )
        sub = s.declare_subscriber("costs/**", handler)

        def drain() -> None:
            while (x := sub.try_recv()) is not None:
                x.payload.to_bytes()
                count[0] += 1

    time.sleep(1.0)
    c0, t0 = _cpu_s(), time.monotonic()
    while time.monotonic() - t0 < SECONDS:
        time.sleep(0.02)
        drain()
    print(json.dumps({"cpu_s": _cpu_s() - c0, "received": count[0]}))
    sub.undeclare()
    s.close()  # type: ignore[no-untyped-call]


def _publish(endpoint: str, rate: float, burst: int, size: int, seconds: float) -> None:
    s = zenoh.open(_config("client", endpoint))
    pubs = [s.declare_publisher(f"costs/x/{k}") for k in range(max(1, burst))]
    data = b"x" * size
    time.sleep(1.0)
    c0, t0 = _cpu_s(), time.monotonic()
    t, n = t0, 0
    while t - t0 < seconds:
        t += 1.0 / rate
        d = t - time.monotonic()
        if d > 0:
            time.sleep(d)
        for p in pubs:
            p.put(data)
            n += 1
    print(json.dumps({"cpu_s": _cpu_s() - c0, "sent": n}))
    s.close()  # type: ignore[no-untyped-call]


def _child(*args: object) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, __file__, *map(str, args)], stdout=subprocess.PIPE, text=True
    )


def main() -> None:
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{so.getsockname()[1]}"
    router = zenoh.open(_config("router", endpoint))
    print("receive [us of CPU per message, receiver process]")
    for rate, size, kinds in (
        (300, 80, ("callback", "fifo")),
        (3000, 80, ("callback", "fifo")),
        (1000, 2000, ("ring",)),
    ):
        for kind in kinds:
            rx = _child("receive", endpoint, kind)
            time.sleep(0.5)
            tx = _child("publish", endpoint, rate, 1, size, SECONDS + 2)
            got = json.loads(rx.communicate()[0])
            tx.communicate()
            # per message published during the window (a ring keeps only the newest)
            per = 1e6 * got["cpu_s"] / (rate * SECONDS)
            print(
                f"  {rate:5d}/s of {size:4d} B, {kind:8s}: {per:6.1f} us ({got['received']} drained)"
            )
    print("put [us of CPU per message, publisher process, 50 wakes/s]")
    sink = router.declare_subscriber("costs/**", zenoh.handlers.RingChannel(1))
    for burst in (1, 3, 10):
        tx = _child("publish", endpoint, 50, burst, 200, SECONDS)
        got = json.loads(tx.communicate()[0])
        print(f"  {burst:2d} per wake: {1e6 * got['cpu_s'] / got['sent']:6.1f} us")
    sink.undeclare()  # type: ignore[no-untyped-call]
    router.close()  # type: ignore[no-untyped-call]


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "receive":
        _receive(sys.argv[2], sys.argv[3])
    elif len(sys.argv) > 1 and sys.argv[1] == "publish":
        _publish(
            sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6])
        )
    else:
        main()
