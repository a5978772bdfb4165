"""SIGTERM ends a long command as Ctrl-C does.

``timeout(1)``, batch schedulers (Slurm, systemd) and a plain ``kill`` send SIGTERM, whose
default action ends the process at once: a simulation's log without its stop event, a
sweep's worker processes left running. Inside :func:`sigterm_as_interrupt` SIGTERM raises
:class:`KeyboardInterrupt` in the main thread instead (carrying the signal's name), so
the code that finishes a log or stops the workers on Ctrl-C runs for it too.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["interrupt_name", "sigterm_as_interrupt"]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM raises ``KeyboardInterrupt("SIGTERM")`` (only in the
    main thread, where Python runs signal handlers; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        del frame
        raise KeyboardInterrupt(signal.Signals(signum).name)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:  # None: a handler not installed from Python; the default is the nearest
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def interrupt_name(exc: KeyboardInterrupt) -> str:
    """The signal behind an interrupt: "SIGTERM" from :func:`sigterm_as_interrupt`, else
    "SIGINT" (Ctrl-C)."""
    first = exc.args[0] if exc.args else None
    return first if isinstance(first, str) and first.startswith("SIG") else "SIGINT"
