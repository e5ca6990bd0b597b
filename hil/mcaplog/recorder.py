"""Recording buses into a run log: :class:`FrameLogger` (used by ``hil log``).

One receive thread per python-can bus puts ``(segment, frame)`` into a
**bounded** queue; the calling thread wakes on a 5 ms tick, writes everything
queued through a :class:`~hil.mcaplog.writer.RunLogWriter`, drains the timing
socket and lets the writer flush on time.

Overload is never silent. When ``max_backlog`` frames wait, a receive thread
drops the frame it just received and counts it per segment
(:attr:`LogStats.dropped <hil.mcaplog.log_stats.LogStats>`), except the rig's
control and heartbeat frames (``RIG_CONTROL``, ``RIG_SYNC``, ``*_STATUS``: a
few per second, what a reader needs to tell what happened), which have
``PRIORITY_HEADROOM`` more places. The counts reach every ``/hil/logger``
status message (at each flush), the ``hil.summary`` metadata, ``hil log``'s
last line and its exit status. On a stop every frame the buses had already
delivered, and those still in flight until the bus has been quiet for
``DRAIN_QUIET_S``, is still written (:meth:`FrameLogger.run`), also if that
takes longer than the queue holds.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping

import can

from hil.errors import ConfigError
from hil.mcaplog.timing import TimingReceiver
from hil.mcaplog.writer import LogStats, RunLogWriter
from hil.rt.stop import StopFlag

__all__ = ["FrameLogger", "DEFAULT_MAX_BACKLOG", "PRIORITY_MESSAGES"]

logger = logging.getLogger(__name__)

#: Frames that may wait to be written before new ones are dropped: about 30 s of the rig's
#: ~6,700 frames/s over both segments, ~60 MB while full (289 bytes per queued frame, measured).
#: The queue is empty in steady state (the writer keeps up at 30 % of a core); it only holds a
#: stall of the writer -- a disk that stops taking writes for seconds on a shared machine, the
#: logger starved below the rig's real-time nodes. 3 s (the first default) was not enough: one
#: CI run on a loaded shared VM dropped 2,977 frames of a 3.7 s run.
DEFAULT_MAX_BACKLOG = 200_000
#: Messages kept beyond ``max_backlog`` (up to ``PRIORITY_HEADROOM`` more) when the queue is full.
PRIORITY_MESSAGES = ("RIG_CONTROL", "RIG_SYNC", "ECU_STATUS", "PLANT_STATUS", "GATEWAY_STATUS", "LOGGER_STATUS")


class FrameLogger:
    """Records python-can buses (one per segment) and timing datagrams into a :class:`RunLogWriter`.

    Parameters
    ----------
    writer : RunLogWriter
        The log; its segments must include every key of ``buses``.
    buses : mapping of str to can.BusABC
        Segment name -> open bus. The logger does not close them.
    timing : TimingReceiver, optional
        Where nodes send their timing batches.
    recv_timeout_s : float
        Receive timeout of the bus threads [s] (how fast they notice a stop).
    max_backlog : int
        Frames that may wait to be written; beyond, new frames are dropped and counted.

    Examples
    --------
    >>> with RunLogWriter("run.mcap", segments=["ecu", "plant"]) as w:     # doctest: +SKIP
    ...     FrameLogger(w, {"ecu": bus0, "plant": bus1}).run(stop_event=stop)
    """

    #: Period of the writing loop [s]: it sleeps this long, then writes every queued frame.
    TICK_S = 0.005
    #: Longest stretch of writing between checks of the stop condition, timing socket and flush [s].
    POLL_S = 0.02
    #: Extra places for :data:`PRIORITY_MESSAGES` frames in a full queue.
    PRIORITY_HEADROOM = 2000

    def __init__(self, writer: RunLogWriter, buses: Mapping[str, can.BusABC], *,
                 timing: TimingReceiver | None = None, recv_timeout_s: float = 0.05,
                 max_backlog: int = DEFAULT_MAX_BACKLOG) -> None:
        unknown = set(buses) - set(writer.segments)
        if unknown:
            raise ConfigError(f"buses for segments the log does not have: {sorted(unknown)}")
        if not (isinstance(max_backlog, int) and max_backlog >= 1):
            raise ConfigError(f"max_backlog must be an integer >= 1 frame, got {max_backlog!r}")
        self.writer = writer
        self.buses = dict(buses)
        self.timing = timing
        self.recv_timeout_s = float(recv_timeout_s)
        self.max_backlog = max_backlog
        self._priority = set()
        for name in PRIORITY_MESSAGES:
            try:
                self._priority.add(writer.db.get_message_by_name(name).frame_id)
            except KeyError:
                pass
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._alive: set[str] = set()
        #: Frames dropped per segment (each written only by its receive thread).
        self._dropped = {seg: 0 for seg in self.buses}

    def start(self) -> None:
        """Start one receive thread per bus (idempotent)."""
        if self._threads:
            return
        for seg, bus in self.buses.items():
            t = threading.Thread(target=self._receive, args=(seg, bus), name=f"hil-log-{seg}", daemon=True)
            self._alive.add(seg)
            self._threads.append(t)
            t.start()

    #: Most frames a receive thread still takes from its bus after the stop.
    DRAIN_MAX_FRAMES = 1_000_000
    #: After the stop, a receive thread ends once its bus has been quiet this long [s] ...
    DRAIN_QUIET_S = 0.25
    #: ... or this long after the stop at most [s] (a bus that never goes quiet).
    DRAIN_MAX_S = 5.0

    def _receive(self, segment: str, bus: can.BusABC) -> None:
        put, qsize, recv, timeout = self._q.put, self._q.qsize, bus.recv, self.recv_timeout_s
        stopping, limit = self._stopping.is_set, self.max_backlog
        limit_priority, priority = limit + self.PRIORITY_HEADROOM, self._priority
        dropped = self._dropped
        try:
            while not stopping():
                msg = recv(timeout)
                if msg is None:
                    continue
                n = qsize()
                if n >= limit and (n >= limit_priority or msg.arbitration_id not in priority):
                    dropped[segment] += 1
                    continue
                put((segment, msg))
            # Stop: take what the bus has delivered and what is still in flight (a loaded broker
            # delivers the last frames of the nodes some time after they sent them), until the bus
            # has been quiet for DRAIN_QUIET_S (at most DRAIN_MAX_S); the writer keeps writing meanwhile.
            now = time.monotonic
            quiet_until, give_up = now() + self.DRAIN_QUIET_S, now() + self.DRAIN_MAX_S
            for _ in range(self.DRAIN_MAX_FRAMES):
                msg = recv(self.DRAIN_QUIET_S / 5)
                if msg is None:
                    if now() >= quiet_until or now() >= give_up:
                        break
                    continue
                quiet_until = now() + self.DRAIN_QUIET_S
                while qsize() >= limit:
                    time.sleep(0.001)
                put((segment, msg))
                if now() >= give_up:
                    break
        except Exception as exc:  # the bus died (broker gone, interface down)
            put((segment, exc))

    def run(self, stop_event: StopFlag | threading.Event | None = None, duration_s: float | None = None,
            on_ready: Callable[[], None] | None = None) -> LogStats:
        """Log until ``stop_event`` is set, ``duration_s`` passed, or every bus failed.

        Frames received before the stop are all written; the receive threads
        are joined. Does not :meth:`~RunLogWriter.finish` the writer.

        Parameters
        ----------
        stop_event : StopFlag or threading.Event, optional
            Ends the run when set; waited on between ticks. What a signal handler sets must be a
            :class:`~hil.rt.stop.StopFlag` (an ``Event`` set in a handler can deadlock its ``wait``).
        duration_s : float, optional
            Ends the run after this long [s].
        on_ready : callable, optional
            Called once the receive threads are running (``hil log`` prints ``ready``).

        Returns
        -------
        LogStats
            The writer's stats (``stop_reason``, ``dropped`` set).
        """
        self.start()
        if on_ready is not None:
            on_ready()
        waiter = stop_event if stop_event is not None else self._stopping
        t_end = None if duration_s is None else time.monotonic() + float(duration_s)
        reason = ""
        drained = True
        while True:
            if self._stopping.is_set() or (stop_event is not None and stop_event.is_set()):
                reason = "stopped"
                break
            if t_end is not None and time.monotonic() >= t_end:
                reason = "duration"
                break
            if not self._alive:
                reason = "buses closed"
                break
            # Wake on a fixed tick and write everything queued, instead of
            # waking per frame: at 4,000 frames/s that is 200 wake-ups a
            # second instead of 4,000 (the logger shares 2 cores with the rig).
            # (Under load, when the last pass left frames queued, no sleep.)
            if drained:
                waiter.wait(self.TICK_S)
            drained = self._write_queued(time.monotonic() + self.POLL_S)
            self.writer.live_flush()  # one datagram a tick to hil live, if it runs
            self._poll_timing()
            self._update_stats()
            # A frame waited at most a tick plus a writing pass in the queue: flush that much earlier.
            self.writer.maybe_flush(lead_s=self.TICK_S + self.POLL_S)
        self._stopping.set()
        while any(t.is_alive() for t in self._threads):  # write while the threads drain their buses
            self._write_queued(time.monotonic() + self.POLL_S)
            time.sleep(self.TICK_S)
            self._update_stats()
            self.writer.maybe_flush()
        for t in self._threads:
            t.join(max(1.0, 10 * self.recv_timeout_s))
        self._write_queued(None)  # what was received before the threads stopped
        self._poll_timing()
        self._update_stats()
        stats = self.writer.stats
        stats.stop_reason = stats.stop_reason or reason
        if stats.dropped_total:
            logger.warning("hil log: dropped %d frames the writer could not keep up with (%s)", stats.dropped_total,
                           ", ".join(f"{s} {n}" for s, n in stats.dropped.items()))
        return stats

    def _write_queued(self, t_until: float | None) -> bool:
        """Write queued frames until the queue is empty (True) or ``t_until`` passed (False)."""
        q, write, stats = self._q, self.writer.write_frame, self.writer.stats
        backlog = q.qsize()
        if backlog > stats.max_backlog:
            stats.max_backlog = backlog
        get_nowait = q.get_nowait
        while True:
            try:
                seg, msg = get_nowait()
            except queue.Empty:
                return True
            if isinstance(msg, BaseException):
                self._alive.discard(seg)
                stats.bus_errors[seg] = str(msg) or type(msg).__name__
                logger.warning("hil log: bus of segment %s failed: %s", seg, msg)
            else:
                write(seg, msg)
            if t_until is not None and time.monotonic() >= t_until:  # keep checking stop, timing, flush
                return False

    def _update_stats(self) -> None:
        st = self.writer.stats
        st.dropped.update(self._dropped)
        st.backlog = self._q.qsize()

    def _poll_timing(self) -> None:
        if self.timing is None:
            return
        batches = self.timing.drain()
        for b in batches:
            try:
                self.writer.write_timing(b.node, b)
            except ConfigError:
                self.timing.malformed += 1
        st = self.writer.stats
        st.timing_lost, st.timing_malformed = self.timing.lost, self.timing.malformed

    def stop(self) -> None:
        """Ask the receive threads to end (``run`` returns after its next poll if given the same event)."""
        self._stopping.set()
