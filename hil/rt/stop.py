"""A stop request that signal handlers may set: no lock, so no deadlock however many signals arrive.

Every process of the rig stops on SIGINT, SIGTERM, SIGHUP and SIGQUIT
(:data:`STOP_SIGNALS`) by setting a flag its loop reads. The flag must not be
a :class:`threading.Event`: ``Event.set()`` takes the event's (non-reentrant)
lock, and CPython runs a Python signal handler between any two bytecodes of
the main thread -- including inside a first handler's ``Event.set()``, or
inside ``Event.wait()`` while the lock is held. The nested ``set()`` then
waits for a lock its own thread holds, forever (``futex_wait`` in the
kernel). Bursts of stop signals are ordinary here: when a multithreaded
orchestrator is killed, the kernel hands its children from one exiting
thread to the next and sends ``PR_SET_PDEATHSIG`` at every hand-over
(``kernel/exit.c``, ``forget_original_parent``), so a node gets one SIGTERM
per orchestrator thread; an operator's double Ctrl-C is another.

:class:`StopFlag` is a plain attribute store: ``set()`` is one assignment
(atomic under the GIL, safe to nest), ``is_set()`` one read, and
``wait(timeout_s)`` sleeps in slices of :data:`WAIT_SLICE_S` (so a loop
that waits on it notices a stop within one slice; a sleep interrupted by a
signal resumes, PEP 475, and is bounded by the slice).
"""

from __future__ import annotations

import signal
import time

__all__ = ["STOP_SIGNALS", "WAIT_SLICE_S", "StopFlag", "install_stop_handlers"]

#: Signals that end a rig process cleanly (it finishes its cycle and writes its statistics).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
#: Longest sleep of :meth:`StopFlag.wait` between two looks at the flag [s].
WAIT_SLICE_S = 0.01


class StopFlag:
    """A stop request: :meth:`set` from a signal handler or any thread, :meth:`is_set` / :meth:`wait` in the loop.

    Has the part of :class:`threading.Event`'s interface the rig's loops use
    (:class:`hil.rt.loop.StopEvent`), without its lock.
    """

    __slots__ = ("_set", "signum")

    def __init__(self) -> None:
        self._set = False
        #: The first signal that set the flag (None: not set by a signal).
        self.signum: int | None = None

    def set(self) -> None:
        """Request the stop (idempotent, re-entrant)."""
        self._set = True

    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self._set

    def wait(self, timeout_s: float | None = None) -> bool:
        """Sleep until the flag is set or ``timeout_s`` [s] passed (None: no limit); the flag."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._set:
            left = WAIT_SLICE_S if deadline is None else min(WAIT_SLICE_S, deadline - time.monotonic())
            if left <= 0.0:
                break
            time.sleep(left)
        return self._set

    def on_signal(self, signum: int, frame) -> None:
        """A signal handler (``signal.signal(sig, flag.on_signal)``): set the flag, note the first signal."""
        if self.signum is None:
            self.signum = signum
        self._set = True


def install_stop_handlers(signals=STOP_SIGNALS) -> StopFlag:
    """Make each of ``signals`` set one new :class:`StopFlag` (the process's loop then ends after its cycle)."""
    flag = StopFlag()
    for sig in signals:
        signal.signal(sig, flag.on_signal)
    return flag
