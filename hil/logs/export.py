"""Export a log (the rig's MCAP, or any format :func:`~hil.logs.readers.open_log` reads), streaming, counts exact.

=============  ==========================================  ===================================================
``--to``       writer                                      what the file keeps
=============  ==========================================  ===================================================
``candump``    :class:`~hil.logs.formats.candump.CandumpWriter`  ``candump -L`` exactly as can-utils prints it
                                                           (no `` R``); times to 0.5 us; everything
``asc``        :class:`~hil.logs.formats.asc.AscWriter`    start on a whole second, offsets to 0.5 us; error
                                                           frames as ``ErrorFrame`` (no ID, no data)
``blf``        python-can's ``BLFWriter``                  ns offsets from a ms start; everything
``trc``        :class:`~hil.logs.formats.trc.TrcWriter`    TRC 2.1, start on a whole second, offsets to 0.5
                                                           us; CAN FD and remote frames; no error frames
=============  ==========================================  ===================================================

Frames are written in the reader's order (the MCAP's segments merged by
receive time; other logs in file order) and nothing is changed silently: a
frame the format cannot hold is *left out and counted per reason*
(:attr:`ExportSummary.left_out`) -- error frames in TRC, and in the formats
with a start time (ASC, BLF, TRC) a frame stamped before the start (an
out-of-order log). ``wrote N`` is exactly what the file holds
(``tests/test_logs_export.py`` reads every file back with python-can).

Segments become bus channels: ``ecu`` -> ``vcan0`` and ``plant`` -> ``vcan1``
(:data:`~hil.logs.readers.DEFAULT_SEGMENT_CHANNELS`, the rig's topology),
other segments keep the channel recorded with each frame. The numbered
formats number them as python-can does (``vcan0`` is ASC/BLF channel 1 and
TRC bus 1, ``vcan1`` channel/bus 2), which is what the readers map back to
``ecu``/``plant``, so an exported file decodes to the same segments; a
channel name without a number gets the next free number (noted).
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import can

from hil.errors import ConfigError, LogError
from hil.logs.damage import clean
from hil.logs.formats.asc import AscWriter, channel_number
from hil.logs.formats.candump import CandumpWriter
from hil.logs.formats.trc import CANNOT_WRITE, TrcWriter
from hil.logs.readers import DEFAULT_SEGMENT_CHANNELS, no_frames_error, open_log

__all__ = ["EXPORT_FORMATS", "ExportSummary", "export_log", "default_output"]

#: Export format -> file suffix.
EXPORT_FORMATS = {"candump": ".log", "asc": ".asc", "blf": ".blf", "trc": ".trc"}
_BEFORE_START = "stamped before the file's start time"


@dataclass
class ExportSummary:
    """What :func:`export_log` wrote, and what it left out (per reason)."""

    out: Path
    frames: int
    per_segment: dict
    skipped: int
    notes: list
    left_out: dict = field(default_factory=dict)

    def line(self) -> str:
        per = ", ".join(f"{s} {n}" for s, n in self.per_segment.items())
        text = f"wrote {self.frames} frames to {self.out} ({per})"
        if self.left_out:
            why = ", ".join(f"{n} {reason}" for reason, n in self.left_out.items())
            text += f"; left out {self.skipped} ({why})"
        return text


def default_output(path: str | os.PathLike, to: str) -> Path:
    """``runs/x/run.mcap`` -> ``runs/x/run.log`` (the format's suffix beside the input)."""
    p = Path(path)
    suffix = EXPORT_FORMATS[to]
    return p.with_suffix(suffix) if p.suffix.lower() != suffix else p.with_name(p.stem + "_export" + suffix)


class _Channels:
    """Segment -> the channel written (name, and number for ASC/BLF/TRC)."""

    def __init__(self, segment_channels: Mapping[str, str] | None) -> None:
        self.names = dict(DEFAULT_SEGMENT_CHANNELS)
        self.names.update(segment_channels or {})
        self.numbers: dict[str, int] = {}
        self.notes: list[str] = []

    def name(self, segment: str, recorded) -> str:
        if segment in self.names:
            return self.names[segment]
        return str(recorded) if recorded not in (None, "") else segment

    def number(self, name: str) -> int:
        n = self.numbers.get(name)
        if n is None:
            n = channel_number(name)
            if n is None or n < 1:
                n = max([*self.numbers.values(), 0]) + 1
                self.notes.append(f"channel {clean(name, 40)!r} has no number; written as channel {n}")
            self.numbers[name] = n
        return n


class _Writer:
    """One output file: its format's writer, the start time, what it left out."""

    def __init__(self, to: str, path: Path, channels: _Channels) -> None:
        self.to, self.path, self.channels = to, path, channels
        self.left_out: Counter = Counter()
        self.start: float | None = None
        self.w = None

    def _open(self, first_ts: float) -> None:
        if self.to == "candump":
            self.w = CandumpWriter(self.path)
        elif self.to == "asc":
            self.w = AscWriter(self.path, first_ts)
            self.start = float(self.w.start)
        else:
            try:
                self.w = can.BLFWriter(str(self.path)) if self.to == "blf" else TrcWriter(str(self.path))
            except OSError as exc:
                raise LogError(f"cannot create {self.path}: {exc.strerror or exc}") from None
            if self.to == "blf":  # offsets in ns from the first frame's millisecond (SYSTEMTIME holds ms)
                self.start = self.w.start_timestamp = math.floor(first_ts * 1000) / 1000
            else:  # TRC: from its whole second (TrcWriter)
                self.start = float(math.floor(first_ts))

    def write(self, msg: can.Message, segment: str) -> bool:
        """Write one frame; False if the format cannot hold it (counted)."""
        if self.w is None:
            self._open(msg.timestamp)
        if self.to == "trc" and msg.is_error_frame:
            self.left_out[CANNOT_WRITE] += 1
            return False
        if self.start is not None and msg.timestamp < self.start:
            self.left_out[_BEFORE_START] += 1
            return False
        name = self.channels.name(segment, msg.channel)
        if self.to == "candump":
            self.w.write(msg, name)
        elif self.to == "asc":
            self.w.write(msg, self.channels.number(name))
        else:
            msg.channel = self.channels.number(name) - 1  # python-can's writers add one
            self.w.on_message_received(msg)
        return True

    def close(self) -> None:
        if self.w is not None:
            (self.w.close if self.to in ("candump", "asc") else self.w.stop)()


def _check_segments(path, reader, segs) -> None:
    if segs is not None and hasattr(reader, "segments"):
        missing = segs - set(reader.segments)
        if missing:
            raise LogError(f"{path}: no segment {', '.join(sorted(missing))} in the log "
                           f"(has {', '.join(reader.segments) or 'none'})")


def export_log(path: str | os.PathLike, to: str, out: str | os.PathLike | None = None, *,
               segments: Iterable[str] | None = None, ids: Iterable[int] | None = None,
               segment_channels: Mapping[str, str] | None = None, format: str | None = None,
               channel_map=None) -> ExportSummary:
    """Write the frames of ``path`` in format ``to``, a chunk at a time.

    Parameters
    ----------
    path : str or Path
        Input log.
    to : {"candump", "asc", "blf", "trc"}
    out : str or Path, optional
        Output file (default :func:`default_output`); written via a ``.part`` file.
    segments : iterable of str, optional
        Only these segments.
    ids : iterable of int, optional
        Only these arbitration IDs.
    segment_channels : mapping of str to str, optional
        Segment -> channel, on top of :data:`DEFAULT_SEGMENT_CHANNELS`.
    format, channel_map
        How to read the input (see :func:`~hil.logs.readers.open_log`).

    Raises
    ------
    ConfigError
        Unknown format, or an output that is the input.
    LogError
        Unreadable input, or no frames to write.
    """
    if to not in EXPORT_FORMATS:
        raise ConfigError(f"unknown export format {to!r}; choose one of {', '.join(EXPORT_FORMATS)}")
    out = Path(out) if out is not None else default_output(path, to)
    if out.resolve() == Path(path).resolve():
        raise ConfigError(f"the output {out} would overwrite the input")
    segs = None if segments is None else set(segments)
    tmp = out.with_name(out.name + ".part")
    per: Counter = Counter()
    channels = _Channels(segment_channels)
    with open_log(path, format=format, channel_map=channel_map) as reader:
        _check_segments(path, reader, segs)
        writer = _Writer(to, tmp, channels)
        try:
            try:
                for table in reader.chunks(segments=segs, ids=ids):
                    names = table.segments
                    for i, code in enumerate(table.segment.tolist()):
                        seg = names[code]
                        if writer.write(table.message(i), seg):
                            per[seg] += 1
            finally:
                writer.close()
            if not per and not writer.left_out:
                raise no_frames_error(path, reader.stats, filtered=bool(segs or ids))
            notes = reader.stats.notes(path) + channels.notes
            tmp.replace(out)
        finally:
            tmp.unlink(missing_ok=True)
    left = dict(writer.left_out)
    return ExportSummary(out=out, frames=sum(per.values()), per_segment=dict(per), skipped=sum(left.values()),
                         notes=notes, left_out=left)
