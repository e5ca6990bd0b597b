"""The interface every log reader has: :class:`LogReader` (frames, chunks, table), and its progress guard.

A reader is iterated as :class:`LogFrame` ``(segment, can.Message)`` in file
order; :meth:`LogReader.chunks` hands the same frames over as a stream of
:class:`~hil.logs.frames.FrameTable` chunks of at most ``rows`` frames each
(constant memory in the log's size; the streaming decode and export use it),
and :meth:`LogReader.table` is their concatenation. What a reader skipped is
in :attr:`LogReader.stats` (:class:`~hil.logs.damage.ReadStats`).

Progress guard
--------------
A reader built on another library's parser (python-can's) cannot be trusted
to advance on a damaged file: :class:`ProgressGuard` counts the records the
reader was handed (lines, BLF objects) and stops it, with a problem noted, as
soon as it yields more frames than it was handed records.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, NamedTuple

import can
import numpy as np

from hil.errors import ConfigError, LogError
from hil.logs.damage import ReadStats, frame_damage, table_damage
from hil.logs.frames import FrameTable, FrameTableBuilder

__all__ = ["CHUNK_ROWS", "DEFAULT_CHANNEL_SEGMENTS", "LogFrame", "LogReader", "ProgressGuard", "parse_channel_map",
           "select_rows", "as_set", "quiet_logger"]

#: Frames per chunk of :meth:`LogReader.chunks` (about 3 MB of columns).
CHUNK_ROWS = 32768
#: Per format: channel (as python-can reads it, as text) -> segment.
DEFAULT_CHANNEL_SEGMENTS = {
    "mcap": {},
    "candump": {"vcan0": "ecu", "vcan1": "plant"},
    "asc": {"0": "ecu", "1": "plant"},
    "blf": {"0": "ecu", "1": "plant"},
    "trc": {"1": "ecu", "2": "plant"},
}


class LogFrame(NamedTuple):
    """One frame of a log: the segment it belongs to and the frame."""

    segment: str
    message: can.Message


def parse_channel_map(text: str | Mapping[str, str] | None) -> dict[str, str]:
    """``"vcan0=ecu,can1=plant"`` -> ``{"vcan0": "ecu", "can1": "plant"}`` (also accepts a mapping).

    Raises
    ------
    ConfigError
        On an item without ``=`` or an empty side.
    """
    if text is None:
        return {}
    if isinstance(text, Mapping):
        return {str(k): str(v) for k, v in text.items()}
    out = {}
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ConfigError(f"channel map item {item!r} must be CHANNEL=SEGMENT (e.g. vcan0=ecu)")
        out[key.strip()] = value.strip()
    return out


def as_set(x) -> set | None:
    """None, one name, or names -> None or a set."""
    if x is None:
        return None
    return {x} if isinstance(x, str) else set(x)


def select_rows(table: FrameTable, segments: set | None, ids: set | None) -> FrameTable:
    """The rows of ``table`` on ``segments`` with arbitration IDs in ``ids`` (None: all)."""
    if segments is None and ids is None:
        return table
    keep = np.ones(len(table), dtype=bool)
    if segments is not None:
        codes = [i for i, s in enumerate(table.segments) if s in segments]
        keep &= np.isin(table.segment, np.asarray(codes, dtype=np.int16))
    if ids is not None:
        keep &= np.isin(table.arbitration_id, np.fromiter(ids, dtype=np.uint32, count=len(ids)))
    return table if keep.all() else table.take(keep)


@contextmanager
def quiet_logger(name: str):
    """Drop the log records of logger ``name`` while reading (python-can warns per damaged record, with its
    raw text; the reader counts and shows them itself, escaped)."""
    log = logging.getLogger(name)
    drop = logging.Filter(name="\0")  # matches no logger name: filters every record
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


class ProgressGuard:
    """Stops a parser that yields frames without being handed new records.

    Parameters
    ----------
    handed : callable
        Records handed to the parser so far (lines read, BLF objects passed on).
    what : str
        The parser, for the message.
    """

    def __init__(self, handed: Callable[[], int], what: str) -> None:
        self.handed = handed
        self.what = what
        self.yielded = 0

    def advanced(self) -> bool:
        """Count one yielded frame; False if the parser yielded more frames than it was handed records."""
        self.yielded += 1
        return self.yielded <= self.handed()

    def message(self, path) -> str:
        return (f"{path}: {self.what} stopped advancing after {self.yielded - 1} frames "
                f"({self.handed()} records read); read up to there")


class LogReader:
    """A log file, iterated as :class:`LogFrame` in file order.

    Parameters
    ----------
    path : str or Path
    channel_map : mapping of str to str, optional
        Channel (text) -> segment, on top of :data:`DEFAULT_CHANNEL_SEGMENTS`.

    Attributes
    ----------
    path : Path
    stats : ReadStats
    format : str
    """

    format = ""

    def __init__(self, path: str | os.PathLike, *, channel_map: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
        self.stats = ReadStats()
        self.channel_map = dict(DEFAULT_CHANNEL_SEGMENTS.get(self.format, {}))
        self.channel_map.update(parse_channel_map(channel_map))
        if not self.path.exists():
            raise LogError(f"cannot open {self.path}: no such file")
        if self.path.is_dir():
            raise LogError(f"cannot open {self.path}: it is a directory")

    # -- facts the MCAP has and the others do not
    @property
    def dbc_text(self) -> str | None:
        """The DBC attached to the log (MCAP only), else None."""
        return None

    @property
    def scenario_text(self) -> str | None:
        """The scenario TOML attached to the log (MCAP only), else None."""
        return None

    @property
    def metadata(self) -> dict:
        """Metadata records by name (MCAP only)."""
        return {}

    def segment_of(self, channel) -> str:
        """Segment of a bus channel (mapped, else the channel's own name)."""
        key = "" if channel is None else str(channel)
        return self.channel_map.get(key, key or "default")

    # -- reading
    def messages_of_file(self) -> Iterator[can.Message]:  # pragma: no cover - per format
        """The format's parser: every record it made a frame of, in file order (sanity not yet checked)."""
        raise NotImplementedError

    def frames(self) -> Iterator[LogFrame]:
        """Every frame that passes the sanity checks (:func:`~hil.logs.damage.frame_damage`), in file order."""
        stats = self.stats
        for msg in self.messages_of_file():
            data = msg.data or b""
            reason = frame_damage(msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_fd,
                                  msg.is_remote_frame, msg.is_error_frame, msg.dlc, len(data))
            if reason is not None:
                stats.damage(f"frame {stats.frames + stats.skipped_lines + 1}", _describe(msg), reason)
                continue
            stats.frames += 1
            yield LogFrame(self.segment_of(msg.channel), msg)

    def sane(self, table: FrameTable) -> FrameTable:
        """The rows of ``table`` that pass the sanity checks (the others counted per reason), counted as read."""
        good, counts = table_damage(table)
        if counts:
            self.stats.merge(counts)
            table = table.take(good)
        self.stats.frames += len(table)
        return table

    def __iter__(self) -> Iterator[LogFrame]:
        return self.frames()

    def messages(self) -> Iterator[can.Message]:
        """The frames as :class:`can.Message` only (python-can's reader interface)."""
        for f in self.frames():
            yield f.message

    def chunks(self, *, segments: Iterable[str] | str | None = None, ids: Iterable[int] | None = None,
               rows: int = CHUNK_ROWS) -> Iterator[FrameTable]:
        """The frames (of the chosen segments and IDs) as consecutive tables of at most ``rows`` frames."""
        segs, keep = as_set(segments), None if ids is None else set(ids)
        b = FrameTableBuilder()
        sent = 0
        for seg, msg in self.frames():
            if (segs is None or seg in segs) and (keep is None or msg.arbitration_id in keep):
                b.add(seg, msg)
                if len(b) >= rows:
                    sent += 1
                    yield b.flush()
        if len(b) or not sent:
            yield b.flush()

    def table(self, *, segments: Iterable[str] | str | None = None,
              ids: Iterable[int] | None = None) -> FrameTable:
        """All frames (of the chosen segments and IDs) as one :class:`FrameTable`."""
        return FrameTable.concat(list(self.chunks(segments=segments, ids=ids)))

    def close(self) -> None:
        """Release the file (idempotent)."""

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


def _describe(msg: can.Message) -> str:
    data = bytes(msg.data or b"")
    return (f"t={msg.timestamp!r} id={int(msg.arbitration_id or 0):#x} dlc={msg.dlc} "
            f"data={data[:16].hex()}{'...' if len(data) > 16 else ''} ({len(data)} bytes)")
