"""The frames of a log as numpy columns: :class:`FrameTable`.

Every analysis (decoding, jitter, delay matching, tracking statistics) works
on whole columns at once instead of one :class:`can.Message` at a time: a
10-minute 1 kHz run holds about 4 million frames, and a Python call per frame
per statistic would take minutes.

Times
-----
``time_ns`` is the receive time in integer nanoseconds since the Unix epoch:
the MCAP ``log_time`` for the rig's logs, the file's float timestamp split
into whole seconds and a fraction for the other formats (so the conversion
adds no error of its own; the float itself resolves about 0.24 us at today's
epoch, finer than the 1 us of candump and ASC). ``timestamp_s`` is the
timestamp exactly as the file holds it (float seconds).

Payloads
--------
``payload`` holds the first eight data bytes as a little-endian ``uint64``
(byte ``i`` is bits ``8 i .. 8 i + 7``; shorter payloads are zero-padded,
``length`` says how many bytes are real); CAN FD payloads longer than eight
bytes are kept whole in ``long_data``.

Chunks
------
Readers hand long logs over as a stream of tables (:meth:`LogReader.chunks
<hil.logs.formats.base.LogReader.chunks>`) that share one code space: a
segment or channel keeps its index in every later chunk (new names are
appended), so :meth:`FrameTable.concat` of the chunks is the whole log.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import can
import numpy as np

__all__ = ["FrameTable", "FrameTableBuilder", "time_ns_of", "time_ns_array"]

#: |timestamp| [s] beyond which integer nanoseconds overflow int64 (2**63 ns is 9.22e9 s).
_INT64_LIMIT_S = 9.2e9


def time_ns_of(timestamp_s: float) -> int:
    """Integer nanoseconds of a float timestamp [s], without the rounding of ``ts * 1e9``.

    ``ts * 1e9`` at today's epoch (1.7e18 ns) is a double with a spacing of
    256 ns; splitting off the whole seconds first keeps the float's own
    precision.
    """
    if timestamp_s is None or not math.isfinite(timestamp_s):
        return 0
    whole = math.floor(timestamp_s)
    return int(whole) * 1_000_000_000 + round((timestamp_s - whole) * 1e9)


def time_ns_array(timestamp_s: np.ndarray) -> np.ndarray:
    """:func:`time_ns_of` of every element (the same float operations, so the same integers).

    The timestamps must be finite and below 9.2e9 s in magnitude (the readers' sanity check).
    """
    ts = np.asarray(timestamp_s, dtype=np.float64)
    whole = np.floor(ts)
    return whole.astype(np.int64) * 1_000_000_000 + np.rint((ts - whole) * 1e9).astype(np.int64)


@dataclass
class FrameTable:
    """Frames of a log, one row per frame, in log order.

    Attributes
    ----------
    time_ns : ndarray of int64
        Receive time [ns since the Unix epoch].
    timestamp_s : ndarray of float64
        Timestamp as recorded [s].
    segment : ndarray of int16
        Index into :attr:`segments` (``ecu``, ``plant``, or a file's channel name).
    segments : tuple of str
    channel : ndarray of int16
        Index into :attr:`channels` (the bus channel as recorded, as text).
    channels : tuple of str
    arbitration_id : ndarray of uint32
    is_extended_id, is_remote_frame, is_error_frame, is_fd : ndarray of bool
    bitrate_switch, error_state_indicator : ndarray of bool
        CAN FD flags (all False when the format or the frame has none).
    dlc : ndarray of int16
        Data length code (CAN FD: the length in bytes, as python-can).
    length : ndarray of int16
        Payload bytes actually present.
    payload : ndarray of uint64
        First eight payload bytes, little-endian, zero-padded.
    long_data : dict of int to bytes
        Row -> whole payload, for payloads longer than eight bytes.
    """

    time_ns: np.ndarray
    timestamp_s: np.ndarray
    segment: np.ndarray
    segments: tuple
    channel: np.ndarray
    channels: tuple
    arbitration_id: np.ndarray
    is_extended_id: np.ndarray
    is_remote_frame: np.ndarray
    is_error_frame: np.ndarray
    is_fd: np.ndarray
    dlc: np.ndarray
    length: np.ndarray
    payload: np.ndarray
    long_data: dict = field(default_factory=dict)
    bitrate_switch: np.ndarray = None
    error_state_indicator: np.ndarray = None

    _COLUMNS = ("time_ns", "timestamp_s", "segment", "channel", "arbitration_id", "is_extended_id",
                "is_remote_frame", "is_error_frame", "is_fd", "dlc", "length", "payload", "bitrate_switch",
                "error_state_indicator")

    def __post_init__(self) -> None:
        for name in ("bitrate_switch", "error_state_indicator"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(len(self), dtype=bool))

    def __len__(self) -> int:
        return int(self.time_ns.shape[0])

    @classmethod
    def empty(cls) -> "FrameTable":
        """A table without frames."""
        return FrameTableBuilder().build()

    @classmethod
    def concat(cls, tables: Sequence["FrameTable"]) -> "FrameTable":
        """Chunks of one reader (one code space, see the module docstring) as one table, in order."""
        tables = [t for t in tables if t is not None]
        if not tables:
            return cls.empty()
        segments = max((t.segments for t in tables), key=len)
        channels = max((t.channels for t in tables), key=len)
        cols = {c: np.concatenate([getattr(t, c) for t in tables]) for c in cls._COLUMNS}
        long, base = {}, 0
        for t in tables:
            long.update({base + i: d for i, d in t.long_data.items()})
            base += len(t)
        return cls(segments=segments, channels=channels, long_data=long, **cols)

    # ------------------------------------------------------------------ selection
    def take(self, rows) -> "FrameTable":
        """The rows ``rows`` (a boolean mask or an index array), in that order."""
        rows = np.asarray(rows)
        idx = np.flatnonzero(rows) if rows.dtype == bool else rows.astype(np.int64)
        cols = {c: getattr(self, c)[idx] for c in self._COLUMNS}
        long = {}
        if self.long_data:
            where = {int(old): new for new, old in enumerate(idx.tolist()) if int(old) in self.long_data}
            long = {new: self.long_data[old] for old, new in where.items()}
        return FrameTable(segments=self.segments, channels=self.channels, long_data=long, **cols)

    def segment_code(self, name: str) -> int | None:
        """Index of segment ``name`` in :attr:`segments`, or None."""
        try:
            return self.segments.index(name)
        except ValueError:
            return None

    def on_segment(self, name: str) -> np.ndarray:
        """Boolean mask of the frames of segment ``name`` (all False if absent)."""
        code = self.segment_code(name)
        if code is None:
            return np.zeros(len(self), dtype=bool)
        return self.segment == code

    def data_frames(self) -> np.ndarray:
        """Boolean mask of data frames (not remote, not error)."""
        return ~(self.is_remote_frame | self.is_error_frame)

    # ------------------------------------------------------------------ rows
    def data(self, i: int) -> bytes:
        """Payload of row ``i`` as bytes."""
        i = int(i)
        if i in self.long_data:
            return self.long_data[i]
        n = int(self.length[i])
        return int(self.payload[i]).to_bytes(8, "little")[:n]

    def message(self, i: int) -> can.Message:
        """Row ``i`` as a :class:`can.Message` (channel as recorded)."""
        i = int(i)
        remote = bool(self.is_remote_frame[i])
        return can.Message(
            timestamp=float(self.timestamp_s[i]), arbitration_id=int(self.arbitration_id[i]),
            is_extended_id=bool(self.is_extended_id[i]), is_remote_frame=remote,
            is_error_frame=bool(self.is_error_frame[i]), is_fd=bool(self.is_fd[i]), dlc=int(self.dlc[i]),
            data=None if remote else self.data(i), channel=self.channels[int(self.channel[i])], check=False,
            bitrate_switch=bool(self.bitrate_switch[i]), error_state_indicator=bool(self.error_state_indicator[i]),
        )

    def segment_names(self) -> list[str]:
        """Segment name of every row (a Python list)."""
        names = self.segments
        return [names[c] for c in self.segment.tolist()]

    def __repr__(self) -> str:
        return f"FrameTable({len(self)} frames, segments={list(self.segments)})"


class FrameTableBuilder:
    """Accumulates frames (segment + :class:`can.Message`) into a :class:`FrameTable`."""

    def __init__(self) -> None:
        self._seg: dict[str, int] = {}
        self._chan: dict[str, int] = {}
        self.t_ns: list[int] = []
        self.ts: list[float] = []
        self.seg: list[int] = []
        self.ch: list[int] = []
        self.ids: list[int] = []
        self.ext: list[bool] = []
        self.rtr: list[bool] = []
        self.err: list[bool] = []
        self.fd: list[bool] = []
        self.dlc: list[int] = []
        self.length: list[int] = []
        self.payload: list[int] = []
        self.brs: list[bool] = []
        self.esi: list[bool] = []
        self.long: dict[int, bytes] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def segment_code(self, name: str) -> int:
        code = self._seg.get(name)
        if code is None:
            code = self._seg[name] = len(self._seg)
        return code

    def channel_code(self, name) -> int:
        key = "" if name is None else str(name)
        code = self._chan.get(key)
        if code is None:
            code = self._chan[key] = len(self._chan)
        return code

    def add(self, segment: str, msg: can.Message) -> None:
        """Append one frame.

        Raises
        ------
        ValueError
            A timestamp whose nanoseconds do not fit int64 (the readers count such records as damaged).
        """
        ts = msg.timestamp
        ts = float(ts) if ts is not None and math.isfinite(ts) else 0.0
        if not -_INT64_LIMIT_S < ts < _INT64_LIMIT_S:
            raise ValueError(f"timestamp {ts!r} s is out of range")
        data = bytes(msg.data or b"")
        n = len(self.ids)
        self.t_ns.append(time_ns_of(ts))
        self.ts.append(ts)
        self.seg.append(self.segment_code(segment))
        self.ch.append(self.channel_code(msg.channel))
        self.ids.append(int(msg.arbitration_id) & 0x1FFFFFFF)
        self.ext.append(bool(msg.is_extended_id))
        self.rtr.append(bool(msg.is_remote_frame))
        self.err.append(bool(msg.is_error_frame))
        self.fd.append(bool(msg.is_fd))
        self.dlc.append(int(msg.dlc or 0))
        self.length.append(len(data))
        self.payload.append(int.from_bytes(data[:8], "little"))
        self.brs.append(bool(msg.bitrate_switch))
        self.esi.append(bool(msg.error_state_indicator))
        if len(data) > 8:
            self.long[n] = data

    def flush(self) -> FrameTable:
        """The frames added since the last flush as a table, and forget them (not the codes).

        Segment and channel codes stay as assigned, so consecutive flushes are chunks of
        one code space (:meth:`FrameTable.concat`).
        """
        table = self.build(list(self._seg))
        for name in ("t_ns", "ts", "seg", "ch", "ids", "ext", "rtr", "err", "fd", "dlc", "length", "payload", "brs",
                     "esi"):
            getattr(self, name).clear()
        self.long = {}
        return table

    def extend(self, frames: Iterable[tuple[str, can.Message]]) -> "FrameTableBuilder":
        for seg, msg in frames:
            self.add(seg, msg)
        return self

    def build(self, segments: Sequence[str] = ()) -> FrameTable:
        """The table; ``segments`` are listed first (in that order) even without frames."""
        names = list(segments) + [s for s in self._seg if s not in segments]
        remap = np.array([names.index(s) for s in self._seg] or [0], dtype=np.int16)
        seg = np.asarray(self.seg, dtype=np.int16)
        return FrameTable(
            time_ns=np.asarray(self.t_ns, dtype=np.int64),
            timestamp_s=np.asarray(self.ts, dtype=np.float64),
            segment=remap[seg] if seg.size else seg,
            segments=tuple(names),
            channel=np.asarray(self.ch, dtype=np.int16),
            channels=tuple(self._chan),
            arbitration_id=np.asarray(self.ids, dtype=np.uint32),
            is_extended_id=np.asarray(self.ext, dtype=bool),
            is_remote_frame=np.asarray(self.rtr, dtype=bool),
            is_error_frame=np.asarray(self.err, dtype=bool),
            is_fd=np.asarray(self.fd, dtype=bool),
            dlc=np.asarray(self.dlc, dtype=np.int16),
            length=np.asarray(self.length, dtype=np.int16),
            payload=np.asarray(self.payload, dtype=np.uint64),
            long_data=dict(self.long),
            bitrate_switch=np.asarray(self.brs, dtype=bool),
            error_state_indicator=np.asarray(self.esi, dtype=bool),
        )
