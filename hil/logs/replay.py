"""Put a recorded log back on a bus with its original timing: :class:`Replayer`.

Absolute-deadline pacing
------------------------
Frame ``i`` (receive time ``t_i`` in the log, integer ns) of loop pass ``L``
is sent at

    D_{L,i} = T0 + L P + (t_i - t_0) / rate,       P = (t_last - t_0 + g) / rate,

with ``T0`` the replay's start on the injected clock, ``g`` the log's median
inter-frame gap (so that a loop's first frame does not follow its last one
at once) and ``rate`` the speed factor. Deadlines are never derived from the
previous send time: a late wake (this host stalls 20-60 ms every few
seconds) delays the frames whose deadlines have passed, which are then sent
back to back, and no later deadline moves (zero drift over any length of
replay). The clock sleeps with ``clock_nanosleep(TIMER_ABSTIME)`` and spins
the last ``spin_s`` (:class:`hil.rt.clock.MonotonicClock`).

Timing error
------------
For every frame the replayer records ``e = t_send - D`` (the clock read right
before ``bus.send``; never negative) and the duration of the send itself, in
a :class:`hil.rt.stats.CycleRecorder`; :class:`ReplayReport` gives their
p50/p90/p99/p99.9/max.

What is sent
------------
Each frame exactly as recorded -- ID, ID type, remote/error/FD flags, DLC,
payload -- with the channel cleared (a python-can SocketCAN bus would
otherwise send to the *recorded* interface) and the timestamp left to the bus.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import can
import numpy as np

from hil.errors import BusError, ConfigError
from hil.rt.clock import Clock, MonotonicClock
from hil.rt.loop import StopEvent
from hil.rt.stats import CycleRecorder, Distribution

__all__ = ["REPLAY_SPIN_S", "ReplayFrame", "ReplayReport", "Replayer", "frames_for_replay"]

#: Default busy-wait before each deadline [s]: this VM's kernel wakes a sleeper 50-90 us
#: late (docs/realtime.md); a 100 us spin absorbs that for about 10 % of a core per
#: 1000 frames/s (docs/logs.md has the measurement).
REPLAY_SPIN_S = 100e-6

#: Time between the start of :meth:`Replayer.run` and the first deadline [s].
LEAD_S = 0.01
#: Consecutive failed sends after which a replay stops with :class:`BusError`.
MAX_SEND_FAILURES = 100


@dataclass(frozen=True)
class ReplayFrame:
    """A frame to replay: where it goes (a key of the buses), when (log time, ns), its segment in the log."""

    bus: str
    time_ns: int
    message: can.Message
    segment: str = ""


def frames_for_replay(reader, *, segments=None, ids=None, bus_of: Callable[[str], str | None] = lambda s: "") \
        -> list[ReplayFrame]:
    """The frames of an open log (:func:`hil.logs.readers.open_log`) to replay, in log order.

    Parameters
    ----------
    reader : LogReader
    segments : iterable of str, optional
        Keep only these segments.
    ids : iterable of int, optional
        Keep only these arbitration IDs.
    bus_of : callable
        Segment -> bus key; a frame whose segment maps to None is left out.
    """
    from hil.logs.frames import time_ns_of

    segs = None if segments is None else set(segments)
    keep = None if ids is None else set(ids)
    out = []
    for seg, msg in reader:
        if (segs is not None and seg not in segs) or (keep is not None and msg.arbitration_id not in keep):
            continue
        key = bus_of(seg)
        if key is None:
            continue
        sent = can.Message(
            arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
            dlc=msg.dlc, data=None if msg.is_remote_frame else bytes(msg.data or b""), channel=None,
            is_rx=False, check=False,
        )
        out.append(ReplayFrame(key, time_ns_of(msg.timestamp), sent, seg))
    # Kept in file order, as canplayer does: a frame stamped before its predecessor
    # has a deadline already passed and goes out right after it.
    return out


@dataclass(frozen=True)
class ReplayReport:
    """What a replay achieved.

    Attributes
    ----------
    frames_sent : int
        Frames handed to the bus successfully.
    send_failures : int
        Sends the bus refused (``can.CanError``), not retried.
    loops : int
        Complete passes over the log.
    rate : float
        Speed factor.
    duration_s : float
        From the first deadline to the last send [s].
    error : Distribution
        Actual send time - deadline [s].
    send : Distribution
        Duration of ``bus.send`` [s].
    late_frames : int
        Frames sent more than ``late_threshold_s`` after their deadline.
    late_threshold_s : float
    """

    frames_sent: int
    send_failures: int
    loops: int
    rate: float
    duration_s: float
    error: Distribution
    send: Distribution
    late_frames: int
    late_threshold_s: float

    def to_dict(self) -> dict:
        return {"frames_sent": self.frames_sent, "send_failures": self.send_failures, "loops": self.loops,
                "rate": self.rate, "duration_s": self.duration_s, "error_s": self.error.to_dict(),
                "send_s": self.send.to_dict(), "late_frames": self.late_frames,
                "late_threshold_s": self.late_threshold_s}

    def summary_line(self) -> str:
        e = self.error
        us = 1e6
        text = (f"sent {self.frames_sent} frames in {self.duration_s:.3f} s ({self.loops} pass"
                f"{'es' if self.loops != 1 else ''}, rate {self.rate:g}); timing error p50 {e.p50_s * us:.1f} us, "
                f"p99 {e.p99_s * us:.1f} us, max {e.max_s * us:.1f} us; {self.late_frames} frame(s) later than "
                f"{self.late_threshold_s * 1e3:g} ms")
        if self.send_failures:
            text += f"; {self.send_failures} send(s) refused by the bus"
        return text


class Replayer:
    """Sends frames on absolute deadlines (see the module docstring).

    Parameters
    ----------
    frames : sequence of ReplayFrame
        In send order (:func:`frames_for_replay`).
    buses : mapping of str to can.BusABC, or one bus
        Bus key -> open bus (one bus serves every key).
    rate : float
        Speed factor (2 = twice as fast), > 0.
    clock : Clock, optional
        Default a :class:`~hil.rt.clock.MonotonicClock` with ``spin_s``.
    spin_s : float
        Busy-wait window before each deadline [s] (default :data:`REPLAY_SPIN_S`); ignored with ``clock``.
    late_threshold_s : float
        A frame later than this counts in :attr:`ReplayReport.late_frames` [s].
    capacity : int
        Frames whose timing is kept for the percentiles (the max is exact over all).
    """

    def __init__(self, frames: Sequence[ReplayFrame], buses: Mapping[str, can.BusABC] | can.BusABC, *,
                 rate: float = 1.0, clock: Clock | None = None, spin_s: float = REPLAY_SPIN_S,
                 late_threshold_s: float = 1e-3, capacity: int = 1 << 20) -> None:
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ConfigError(f"replay rate must be a finite number > 0, got {rate!r}")
        self.frames = list(frames)
        self.buses = buses
        self.rate = float(rate)
        self.clock = clock if clock is not None else MonotonicClock(spin_s=spin_s)
        self.late_threshold_s = float(late_threshold_s)
        self.recorder = CycleRecorder(capacity=max(1, min(capacity, max(1, len(self.frames)) * 4)))
        t = np.array([f.time_ns for f in self.frames], dtype=np.int64)
        rel = (t - t[0]) if t.size else t
        self.offsets_ns = np.round(rel / self.rate).astype(np.int64) if t.size else rel
        gaps = np.diff(t)
        gap = int(np.median(gaps)) if gaps.size else 0
        span = int(rel.max()) if t.size else 0
        self.loop_period_ns = max(1, round((span + max(gap, 0)) / self.rate))

    def _bus(self, key: str) -> can.BusABC:
        if isinstance(self.buses, can.BusABC):
            return self.buses
        try:
            return self.buses[key]
        except KeyError:
            raise ConfigError(f"no bus for segment {key!r}") from None

    def run(self, *, loops: int = 1, stop_event: StopEvent | None = None,
            progress: Callable[[int, int], None] | None = None) -> ReplayReport:
        """Replay ``loops`` passes (0: until ``stop_event`` is set).

        Parameters
        ----------
        loops : int
            Passes over the frames; 0 repeats until ``stop_event``.
        stop_event : StopEvent, optional
            Anything with ``is_set()`` (:class:`hil.rt.stop.StopFlag`); ends the replay between two frames.
        progress : callable, optional
            Called as ``progress(frames_sent, total)`` every 1000 frames (``total`` 0 if endless).

        Raises
        ------
        BusError
            If the bus refused :data:`MAX_SEND_FAILURES` sends in a row.
        """
        if loops < 0:
            raise ConfigError(f"loops must be >= 0 (0 = endless), got {loops}")
        n = len(self.frames)
        rec = self.recorder
        rec.reset()
        clock = self.clock
        now, sleep_until = clock.now_ns, clock.sleep_until_ns
        buses = [self._bus(f.bus) for f in self.frames]
        msgs = [f.message for f in self.frames]
        offs = self.offsets_ns.tolist()
        late_ns = round(self.late_threshold_s * 1e9)
        sent = failures = streak = late = passes = 0
        total = n * loops
        every = 1000
        t0 = now() + round(LEAD_S * 1e9)
        last = t0
        stopped = False
        j = 0
        while (loops == 0 or passes < loops) and n and not stopped:
            base = t0 + passes * self.loop_period_ns
            for i in range(n):
                if stop_event is not None and stop_event.is_set():
                    stopped = True
                    break
                d = base + offs[i]
                sleep_until(d)
                t = now()
                try:
                    buses[i].send(msgs[i])
                    sent += 1
                    streak = 0
                except can.CanError as exc:
                    failures += 1
                    streak += 1
                    if streak >= MAX_SEND_FAILURES:
                        raise BusError(f"the bus refused {streak} sends in a row: {exc}") from None
                last = now()
                err = t - d
                if err > late_ns:
                    late += 1
                rec.record(j, err, last - t)
                j += 1
                if progress is not None and j % every == 0:
                    progress(sent, total)
            else:
                passes += 1
        return ReplayReport(
            frames_sent=sent, send_failures=failures, loops=passes, rate=self.rate,
            duration_s=max(0, last - t0) / 1e9, error=rec.latency_distribution(),
            send=rec.compute_distribution(), late_frames=late, late_threshold_s=self.late_threshold_s,
        )

    def errors_ns(self) -> np.ndarray:
        """Timing error [ns] of the frames of the last run (the last ``capacity``), in send order."""
        return self.recorder.latencies_ns()
