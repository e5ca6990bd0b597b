"""Absolute-deadline periodic loop shared by the plant, ECU and gateway.

Schedule
--------
Cycle slot ``k`` is released at

    d_k = t0 + k * P                                   (integer nanoseconds)

never at ``t_prev + P``: a late wake or a long step shifts no later deadline,
so the schedule has zero drift for any number of cycles (``P`` is the period
rounded to whole nanoseconds, :attr:`PeriodicLoop.period_ns`).

Each cycle sleeps until ``d_k``, records its **wake latency** (wake - d_k),
runs the step, and records its **compute time** (end - wake). A cycle whose
step ends after the next release ``d_{k+1}`` is a **deadline miss**; if its
compute time alone exceeded ``P`` it is also an **overrun**. What follows a
miss depends on ``on_overrun``:

``"catch_up"`` (default; plant integrators, whose simulated time must keep up
with real time)
    Every slot runs, in order. Slots whose release has passed run at once,
    back to back, without sleeping, until the loop is on schedule again.
    Example: a step at ``k = 0`` that takes 3.5 P ends at ``t0 + 3.5 P``;
    slots 1, 2, 3 run immediately with wake latencies 2.5 P, 1.5 P, 0.5 P
    (1 and 2 are misses too, 3 ends before ``d_4``) and slot 4 sleeps until
    ``t0 + 4 P``: 1 overrun, 3 deadline misses, 0 slots skipped.

``"skip"`` (cyclictest's rule; the host timing probe, and nodes that must
never burst)
    After a miss the loop resumes at the first slot not yet released,
    ``k' = ceil((end - t0) / P)``; the slots in between never run and are
    counted in ``slots_skipped``. The same 3.5 P step: slot 4 runs at
    ``t0 + 4 P``; 1 overrun, 1 deadline miss, 3 slots skipped.

Hot path
--------
Per cycle: two clock reads, one sleep, three stores into preallocated
``array('q')`` rings (:class:`~hil.rt.stats.CycleRecorder`) and integer
arithmetic; the only allocations are the ``(k, t_deadline_s)`` tuple and its
float handed to the step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Protocol

from hil.errors import ConfigError
from hil.rt.clock import Clock, MonotonicClock, seconds_to_ns
from hil.rt.stats import CycleRecorder, LoopStats

_NS_PER_S = 1_000_000_000
ON_OVERRUN = ("catch_up", "skip")


class StopEvent(Protocol):
    """Anything with ``is_set()``: a :class:`hil.rt.stop.StopFlag` (what signal handlers set), a :class:`threading.Event`."""

    def is_set(self) -> bool: ...


class PeriodicLoop:
    """Run a step on absolute deadlines ``t0 + k * period``.

    Parameters
    ----------
    period_s : float
        Period [s], > 0; rounded to whole nanoseconds.
    clock : Clock, optional
        Time source; default a new :class:`~hil.rt.clock.MonotonicClock`.
    name : str, optional
        Node name in stats and logs.
    on_overrun : {"catch_up", "skip"}, optional
        What follows a deadline miss (see the module docstring).
    capacity : int, optional
        Cycles of per-cycle timing kept for percentiles (ring buffer,
        default 2**18 = 4.4 min at 1 kHz; the max is exact over all cycles).

    Raises
    ------
    ConfigError
        Non-positive or non-finite period, unknown ``on_overrun``, or a clock
        whose busy-wait (``spin_s``) exceeds half the period, which under
        SCHED_FIFO would keep the core busy more than half the time.

    Examples
    --------
    >>> from hil.rt import PeriodicLoop, SimulatedClock
    >>> loop = PeriodicLoop(1e-3, SimulatedClock(), name="plant")
    >>> stats = loop.run(lambda k, t_s: None, n_cycles=10)
    >>> stats.cycles, stats.deadline_misses
    (10, 0)
    """

    def __init__(
        self,
        period_s: float,
        clock: Clock | None = None,
        *,
        name: str = "loop",
        on_overrun: str = "catch_up",
        capacity: int = 1 << 18,
    ) -> None:
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"{name}: period_s must be a finite number > 0, got {period_s!r}")
        period_ns = seconds_to_ns(period_s)
        if period_ns < 1:
            raise ConfigError(f"{name}: period {period_s!r} s is below 1 ns")
        if on_overrun not in ON_OVERRUN:
            raise ConfigError(f"{name}: on_overrun must be one of {ON_OVERRUN}, got {on_overrun!r}")
        self.clock: Clock = MonotonicClock() if clock is None else clock
        spin_s = getattr(self.clock, "spin_s", 0.0)
        if spin_s > 0.5 * period_ns / _NS_PER_S:
            raise ConfigError(
                f"{name}: clock spin {spin_s * 1e6:.0f} us exceeds half the period "
                f"{period_ns / 1e3:.0f} us; lower spin_s"
            )
        self.name = name
        self.on_overrun = on_overrun
        self.period_ns = period_ns
        self.recorder = CycleRecorder(capacity)
        #: First release time [ns] of the current/last run; None before a run.
        self.t0_ns: int | None = None
        #: Wake latency of the cycle being executed [ns] (readable from a step).
        self.last_latency_ns = 0
        self._reset_counters()

    @property
    def period_s(self) -> float:
        """The scheduled period [s] (``period_ns / 1e9``)."""
        return self.period_ns / _NS_PER_S

    def _reset_counters(self) -> None:
        self.cycles_run = 0
        self.deadline_misses = 0
        self.overruns = 0
        self.slots_skipped = 0

    def deadline_ns(self, k: int) -> int:
        """Release time of slot ``k``: ``t0 + k * period`` [ns] (exact)."""
        if self.t0_ns is None:
            raise ConfigError(f"{self.name}: the loop has not started; no deadlines yet")
        return self.t0_ns + k * self.period_ns

    def cycles(
        self,
        n_cycles: int | None = None,
        stop_event: StopEvent | None = None,
        *,
        start_s: float | None = None,
    ) -> Iterator[tuple[int, float]]:
        """Iterate over cycles: yields ``(k, t_deadline_s)`` at each release.

        The body of the ``for`` loop is the step; its duration is the cycle's
        compute time. Breaking out of the loop ends the run (the cycle being
        executed is recorded when the generator closes).

        Parameters
        ----------
        n_cycles : int, optional
            Steps to execute (slots skipped do not count); None = until stopped.
        stop_event : StopEvent, optional
            Checked before each sleep; the loop ends once it is set.
        start_s : float, optional
            Absolute clock time of slot 0 [s]; default one period from now.
            Processes that share a clock (lockstep) align phases with it.

        Yields
        ------
        k : int
            Schedule slot (consecutive under catch-up, may jump under skip).
        t_deadline_s : float
            Its release time ``(t0 + k * period) / 1e9`` [s].
        """
        if n_cycles is not None and (
            not isinstance(n_cycles, (int, float)) or int(n_cycles) != n_cycles or n_cycles < 0
        ):
            raise ConfigError(f"{self.name}: n_cycles must be an integer >= 0, got {n_cycles!r}")
        t0_ns = None if start_s is None else seconds_to_ns(start_s)
        return self._cycles(-1 if n_cycles is None else int(n_cycles), stop_event, t0_ns)

    def _cycles(self, limit: int, stop_event: StopEvent | None, t0_ns: int | None) -> Iterator[tuple[int, float]]:
        """The loop itself (generator); see :meth:`cycles`."""
        clock = self.clock
        now = clock.now_ns
        sleep_until_ns = clock.sleep_until_ns
        period = self.period_ns
        t0 = now() + period if t0_ns is None else t0_ns
        self.t0_ns = t0
        self._reset_counters()
        rec = self.recorder
        rec.reset()
        slot_a, lat_a, comp_a, mask = rec.slot, rec.latency, rec.compute, rec.mask
        skip = self.on_overrun == "skip"
        is_set = None if stop_event is None else stop_event.is_set
        i = 0
        k = 0
        closing = False
        while i != limit:
            if is_set is not None and is_set():
                break
            d = t0 + k * period
            sleep_until_ns(d)
            wake = now()
            lat = wake - d
            self.last_latency_ns = lat
            try:
                yield k, d / _NS_PER_S
            except GeneratorExit:  # the caller broke out: record this cycle, then end
                closing = True
            end = now()
            comp = end - wake
            j = i & mask
            slot_a[j] = k
            lat_a[j] = lat
            comp_a[j] = comp
            if lat > rec.max_latency_ns:
                rec.max_latency_ns = lat
            if comp > rec.max_compute_ns:
                rec.max_compute_ns = comp
            i += 1
            rec.count = i
            self.cycles_run = i
            if end > d + period:
                self.deadline_misses += 1
                if comp > period:
                    self.overruns += 1
                if skip:
                    k_next = -((t0 - end) // period)  # ceil((end - t0) / P) >= k + 2
                    self.slots_skipped += k_next - k - 1
                    k = k_next
                    if closing:
                        return
                    continue
            if closing:
                return
            k += 1

    def run(
        self,
        step_fn: Callable[[int, float], object],
        n_cycles: int | None = None,
        stop_event: StopEvent | None = None,
        *,
        start_s: float | None = None,
    ) -> LoopStats:
        """Call ``step_fn(k, t_deadline_s)`` once per cycle; return the stats.

        Parameters
        ----------
        step_fn : callable
            The cycle's work; ``k`` is the slot, ``t_deadline_s`` its release
            time [s]. Returning ``False`` (exactly) ends the run after it.
        n_cycles, stop_event, start_s
            As for :meth:`cycles`.

        Returns
        -------
        LoopStats
            Counters and timing distributions of this run.
        """
        gen = self.cycles(n_cycles, stop_event, start_s=start_s)
        try:
            for k, t_s in gen:
                if step_fn(k, t_s) is False:
                    break
        finally:
            gen.close()
        return self.stats()

    def stats(self) -> LoopStats:
        """Snapshot of the current/last run (safe to call from a step)."""
        rec = self.recorder
        return LoopStats(
            name=self.name,
            period_s=self.period_s,
            on_overrun=self.on_overrun,
            cycles=self.cycles_run,
            deadline_misses=self.deadline_misses,
            overruns=self.overruns,
            slots_skipped=self.slots_skipped,
            wake_latency=rec.latency_distribution(),
            compute=rec.compute_distribution(),
        )
