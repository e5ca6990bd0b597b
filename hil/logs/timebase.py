"""Run time: the one time axis of every plot of a run, seconds since START as the plant took it.

A run's log holds two kinds of time: receive times of frames (integer ns
since the epoch, the MCAP log time) and step numbers (``TRACKING_STATE.STEP``,
the offline simulation's and the replay's index ``k``). Both go on one axis:

* the origin is the receive time of the plant's ``TRACKING_STATE`` of step 0
  on the plant segment: the step the plant ran at its first slot after
  START (``RIG_CONTROL``); without it (a log that starts later, another DBC)
  the first START frame's receive time, else the log's first frame;
* a frame received at ``t_ns`` is at ``(t_ns - origin_ns) / 1e9``;
* plant step ``k`` is at ``k dt``: its release time on the plant's own
  schedule (the plant's loop keeps its grid, catching up after a pause), so
  the rig, the offline simulation and the replay of the applied inputs are
  compared at equal steps on the same axis as the frames. A frame of step
  ``k`` arrives ``k dt`` plus its bus latency (< 1 ms here) later, and after
  a host pause later still until the plant has caught up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.can.enums import RigCommand

__all__ = ["RunClock", "run_clock", "unwrap_step"]


def unwrap_step(step: np.ndarray, bits: int = 16) -> np.ndarray:
    """Undo the ``2**bits`` wrap of a ``STEP`` signal (a step back by more than half the range is a wrap)."""
    s = np.asarray(step, dtype=np.int64)
    if s.size == 0:
        return s
    half = 1 << (bits - 1)
    d = np.diff(s)
    wraps = np.concatenate(([0], np.cumsum(d < -half) - np.cumsum(d > half)))
    return s + wraps * (1 << bits)


@dataclass(frozen=True)
class RunClock:
    """The run's time axis (see the module docstring).

    Attributes
    ----------
    origin_ns : int
        Run time 0 [ns since the epoch].
    dt_s : float
        The plant's step [s].
    source : str
        Which frame defines the origin (for the plots' axis labels and notes).
    """

    origin_ns: int
    dt_s: float
    source: str

    def of_ns(self, t_ns) -> np.ndarray:
        """Run time [s] of receive times [ns since the epoch]."""
        return (np.asarray(t_ns, dtype=np.int64) - self.origin_ns) / 1e9

    def of_step(self, k) -> np.ndarray:
        """Run time [s] of plant steps ``k`` (``k dt``)."""
        return np.asarray(k, dtype=float) * self.dt_s

    @property
    def label(self) -> str:
        """Axis label of a plot on this axis."""
        return "run time since START [s]"


def run_clock(decoded, dt_s: float) -> RunClock:
    """The :class:`RunClock` of a decoded log (:class:`hil.logs.decode.DecodedLog`) with plant step ``dt_s``."""
    table = decoded.table
    plant = "plant" if "plant" in table.segments else None
    t, step = decoded.signal("TRACKING_STATE", "STEP", plant)
    if t.size:
        zero = np.flatnonzero(unwrap_step(step) == 0)
        if zero.size:
            return RunClock(int(t[zero[0]]), float(dt_s), "TRACKING_STATE of plant step 0")
    t, cmd = decoded.signal("RIG_CONTROL", "COMMAND", plant)
    start = np.flatnonzero(np.asarray(cmd) == int(RigCommand.START))
    if start.size:
        return RunClock(int(t[start[0]]), float(dt_s), "the first RIG_CONTROL START")
    return RunClock(int(table.time_ns.min()) if len(table) else 0, float(dt_s), "the log's first frame")
