"""What a run log holds and what its writer dropped: :class:`LogStats` (the ``hil.summary`` metadata, ``/hil/logger``).

:class:`~hil.mcaplog.writer.RunLogWriter` keeps one and updates it as it
writes; ``hil log`` prints its :meth:`~LogStats.summary_line` and exits 3 when
frames were dropped (docs/mcap.md, docs/reliability.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

__all__ = ["LogStats"]


@dataclass
class LogStats:
    """What a log holds, per segment (also written as the ``hil.summary`` metadata).

    Attributes
    ----------
    frames, unknown_id, undecodable, not_data : dict of str to int
        Per segment: frames logged raw, frames whose ID is not in the DBC,
        frames with a DBC ID that cantools could not decode (e.g. wrong
        DLC), remote/error frames (raw only).
    timing_batches : int
        Timing batches written.
    timing_lost, timing_malformed : int
        Timing datagrams missing from their senders' sequence / not valid.
    bus_errors : dict of str to str
        Segments whose bus failed, with the error.
    bytes : int
        File size [bytes] (after :meth:`RunLogWriter.finish`; before, the bytes flushed).
    duration_s : float
        Wall time from opening the file to finishing it [s].
    flushes : int
        Chunks closed by the time-based flush or by the size limit's flushes.
    max_backlog : int
        Largest number of received frames waiting to be written.
    dropped : dict of str to int
        Per segment: frames received but not logged because the backlog was
        full (the logger could not keep up); never silent: counted here, in
        every ``/hil/logger`` status message, the ``hil.summary`` metadata,
        ``hil log``'s last line and exit status.
    backlog : int
        Frames waiting to be written at the last status.
    stop_reason : str
        Why the logger stopped (``signal``, ``duration``, ``buses closed``, ...).
    """

    frames: dict[str, int] = field(default_factory=dict)
    unknown_id: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)
    not_data: dict[str, int] = field(default_factory=dict)
    timing_batches: int = 0
    timing_lost: int = 0
    timing_malformed: int = 0
    bus_errors: dict[str, str] = field(default_factory=dict)
    bytes: int = 0
    duration_s: float = 0.0
    flushes: int = 0
    max_backlog: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    backlog: int = 0
    stop_reason: str = ""

    @property
    def frames_total(self) -> int:
        """Frames logged on all segments."""
        return sum(self.frames.values())

    @property
    def dropped_total(self) -> int:
        """Frames dropped on all segments."""
        return sum(self.dropped.values())

    @property
    def status(self) -> str:
        """``"ok"`` (everything received is logged), ``"dropped"`` (frames dropped, counted) or ``"bus_error"``."""
        if self.bus_errors:
            return "bus_error"
        return "dropped" if self.dropped_total else "ok"

    def to_dict(self) -> dict:
        """JSON-ready counters (the ``/hil/logger`` status message and ``hil log --stats-out``)."""
        return {"status": self.status, "frames": dict(self.frames), "frames_total": self.frames_total,
                "dropped": dict(self.dropped), "dropped_total": self.dropped_total, "backlog": self.backlog,
                "max_backlog": self.max_backlog, "unknown_id": dict(self.unknown_id),
                "undecodable": dict(self.undecodable), "not_data": dict(self.not_data),
                "timing_batches": self.timing_batches, "timing_lost": self.timing_lost,
                "timing_malformed": self.timing_malformed, "bus_errors": dict(self.bus_errors),
                "flushes": self.flushes, "bytes": self.bytes, "duration_s": self.duration_s,
                "stop_reason": self.stop_reason}

    def to_metadata(self) -> dict[str, str]:
        """Flat string map for the MCAP ``hil.summary`` metadata record."""
        out = {"frames_total": str(self.frames_total), "dropped_total": str(self.dropped_total),
               "status": self.status}
        for name in ("frames", "unknown_id", "undecodable", "not_data", "dropped"):
            for seg, n in getattr(self, name).items():
                out[f"{name}.{seg}"] = str(n)
        for seg, err in self.bus_errors.items():
            out[f"bus_error.{seg}"] = err
        for name in ("timing_batches", "timing_lost", "timing_malformed", "flushes", "max_backlog"):
            out[name] = str(getattr(self, name))
        out["duration_s"] = repr(self.duration_s)
        out["stop_reason"] = self.stop_reason
        return out

    def summary_line(self, path: str | os.PathLike = "") -> str:
        """One line for humans, e.g. ``run.mcap: ecu 1000 frames, plant 1000 frames; ...``."""
        segs = ", ".join(f"{s} {n} frames" for s, n in self.frames.items()) or "no segments"
        unknown, bad = sum(self.unknown_id.values()), sum(self.undecodable.values())
        where = f"{os.fspath(path)}: " if path else ""
        drops = ", ".join(f"{s} {n}" for s, n in self.dropped.items() if n)
        text = (f"{where}{segs}; dropped {self.dropped_total}{f' ({drops})' if drops else ''}; "
                f"unknown id {unknown}, undecodable {bad}; {self.timing_batches} timing batches; "
                f"{self.bytes} bytes in {self.duration_s:.1f} s; status {self.status}")
        if self.bus_errors:
            text += "; bus errors: " + ", ".join(f"{s}: {e}" for s, e in self.bus_errors.items())
        return text
