"""SIGTERM ends a long command as Ctrl-C does.

``timeout(1)``, batch schedulers (Slurm, systemd) and a plain ``kill`` send SIGTERM, whose
default action ends the process at once: a simulation's log without its stop event, a
sweep's worker processes left running. Inside :func:`sigterm_as_interrupt` SIGTERM raises
:class:`KeyboardInterrupt` in the main thread instead (carrying the signal's name), so
the code that finishes a log or stops the workers on Ctrl-C runs for it too.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

__all__ = [
    "DeferredInterrupt",
    "SignalsOnce",
    "interrupt_name",
    "signals_raise",
    "sigterm_as_interrupt",
]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM raises ``KeyboardInterrupt("SIGTERM")`` (only in the
    main thread, where Python runs signal handlers; elsewhere a no-op)."""
    with signals_raise(KeyboardInterrupt, (signal.SIGTERM,)):
        yield


@contextlib.contextmanager
def _handled(
    sigs: tuple[signal.Signals, ...],
    on_signal: Callable[[str], None],
    *,
    keep_ignored: bool,
) -> Iterator[None]:
    """While the block runs, each of ``sigs`` calls ``on_signal(name)`` in the main thread,
    where Python runs signal handlers (elsewhere a no-op); the old handlers come back
    after it. A signal ignored when the block starts stays ignored if ``keep_ignored``."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        del frame
        on_signal(signal.Signals(signum).name)

    old: dict[signal.Signals, Any] = {}
    for sig in sigs:
        if keep_ignored and signal.getsignal(sig) is signal.SIG_IGN:
            continue  # ignored on purpose: stays so
        old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, prev in old.items():
            signal.signal(sig, _restorable(sig, prev))


@contextlib.contextmanager
def signals_raise(
    make: Callable[[str], BaseException],
    sigs: tuple[signal.Signals, ...],
    *,
    keep_ignored: bool = True,
) -> Iterator[None]:
    """While the block runs, each of ``sigs`` raises ``make(name)`` (e.g.
    ``KeyboardInterrupt("SIGTERM")``) in the main thread (elsewhere a no-op); the old
    handlers come back after it. A signal ignored when the block starts stays ignored if
    ``keep_ignored`` (as Python leaves an ignored SIGINT ignored)."""

    def raise_it(name: str) -> None:
        raise make(name)

    with _handled(sigs, raise_it, keep_ignored=keep_ignored):
        yield


class SignalsOnce:
    """While active (entered in the main thread; elsewhere a no-op), the first of ``sigs``
    acts: it raises ``make(name)``, or without ``make`` does what its handler did before
    (Ctrl-C raises KeyboardInterrupt, a SIGTERM at its default ends the process). Every
    later one until the block ends is only noted (``noted``, by name), and so is every one
    once ``stopping`` is set. For a stop that must not be cut by a second signal anywhere
    between the first and its end: timeout(1) signals a process and then its group about
    100 us apart, and when the holding began only in the handler of the first, a sweep
    lost its whole cleanup to that gap about once in seven tries (a workers' pool left
    running, a half-written log). A signal ignored when the block starts stays ignored if
    ``keep_ignored``.

    Set ``stopping = True`` as the very first statement of a stop that no signal began
    (an ``except`` or ``finally``): a plain store, where Python runs no pending handler,
    unlike the start of any function call (a context manager's ``__enter__`` included).
    While ``passing`` is set (a plain store too), a signal acts as its old handler would,
    and nothing is noted: a generator sets it around each ``yield``, where the consumer's
    code runs, which may catch a first KeyboardInterrupt and go on (an interactive prompt
    does). With ``redeliver``, the first signal noted during a stop that no signal began
    is sent again once the old handlers are back, so that it acts then (held, not lost).
    """

    def __init__(
        self,
        make: Callable[[str], BaseException] | None = None,
        sigs: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM),
        *,
        keep_ignored: bool = True,
        redeliver: bool = False,
    ) -> None:
        self.noted: list[str] = []
        self.fired = False  # the first one raised: every later one is noted
        self._redeliver = redeliver
        self.stopping = False  # set by the stop itself: every one is noted (see above)
        self.passing = False  # set around a yield: every one acts as it did before
        self._make = make
        self._sigs = sigs
        self._keep_ignored = keep_ignored
        self._old: dict[signal.Signals, Any] = {}
        self._done = False  # exited: every signal goes to the handler it replaced

    def __enter__(self) -> SignalsOnce:
        if threading.current_thread() is threading.main_thread():
            for sig in self._sigs:
                if self._keep_ignored and signal.getsignal(sig) is signal.SIG_IGN:
                    continue  # ignored on purpose: stays so
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        self._done = True  # from now on every signal acts as its old handler would
        if threading.current_thread() is not threading.main_thread():
            return  # (a generator closed elsewhere): the handlers stay, passing them on
        sigs = set(self._old)
        # blocked while they are restored: one arriving between two restores is taken by
        # its restored handler afterwards, not noted and dropped
        signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        try:
            for sig, old in self._old.items():
                if signal.getsignal(sig) == self._handle:  # not if another block has since
                    signal.signal(sig, _restorable(sig, old))  # put back its own (LIFO)
        finally:  # (_old is kept: a block that saved _handle may put it back, to pass on)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, sigs)
        if self._redeliver and self.noted and not self.fired:
            signal.raise_signal(signal.Signals[self.noted[0]])  # to the handler now in place

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        sig = signal.Signals(signum)
        acting = not self._done and not self.passing  # else: only as the old handler would
        if not self._done and (self.fired or self.stopping):
            self.noted.append(sig.name)
            return
        if self._make is not None and acting:
            self.fired = True
            raise self._make(sig.name)
        before = _restorable(sig, self._old.get(sig))
        if callable(before):
            try:
                before(signum, frame)  # Python's own SIGINT handler raises KeyboardInterrupt
            except BaseException:
                self.fired = acting
                raise
            return
        if before is signal.SIG_DFL:  # its default action (SIGTERM: the process ends)
            signal.signal(sig, signal.SIG_DFL)
            os.kill(os.getpid(), signum)


def _restorable(sig: int, old: Any) -> Any:
    """``old`` as signal.signal takes it back: None (a handler installed outside Python)
    becomes Python's own default (KeyboardInterrupt for SIGINT, the default action else)."""
    if old is not None:
        return old
    return signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL


def interrupt_name(exc: KeyboardInterrupt) -> str:
    """The signal behind an interrupt: "SIGTERM" from :func:`sigterm_as_interrupt`, else
    "SIGINT" (Ctrl-C)."""
    first = exc.args[0] if exc.args else None
    return first if isinstance(first, str) and first.startswith("SIG") else "SIGINT"


class DeferredInterrupt:
    """While active (in the main thread; elsewhere a no-op), SIGINT and SIGTERM are noted
    instead of raised, and :meth:`check` raises ``KeyboardInterrupt(name)`` where the
    caller calls it: at a point where its state is whole. Python raises KeyboardInterrupt
    between any two bytecodes, so a Ctrl-C could land inside the MCAP writer's write of a
    record and leave "a message record of 0 bytes" that no reader gets past (a SIGTERM
    test caught it). A second signal before the check raises at once: a run that never
    reaches a check can still be stopped."""

    def __init__(self, *, enabled: bool = True) -> None:
        self.signal: str | None = None  # the first one noted, by name
        self.pending: str | None = None  # noted and not yet raised by check()
        self.enabled = enabled
        self._old: dict[int, Any] = {}
        self._exiting = False

    def __enter__(self) -> DeferredInterrupt:
        if self.enabled and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(sig) is not signal.SIG_IGN:  # an ignored one stays so
                    self._old[sig] = signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc: object) -> None:
        self._exiting = True  # a signal between the two restores is only noted
        for sig, old in self._old.items():
            signal.signal(sig, _restorable(sig, old))
        self._old.clear()

    def _note(self, signum: int, frame: FrameType | None) -> None:
        del frame
        name = signal.Signals(signum).name
        if self.pending is not None and not self._exiting:  # a second before any check
            raise KeyboardInterrupt(name)
        self.pending = name
        self.signal = self.signal or name

    def check(self) -> None:
        """Raise the noted interrupt, if one is pending (a signal after that is noted
        again: a double Ctrl-C does not cut the writes that finish the log)."""
        if self.pending is not None:
            name, self.pending = self.pending, None
            raise KeyboardInterrupt(name)
