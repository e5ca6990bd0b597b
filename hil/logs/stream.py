"""Streaming decode of a whole log (``hil decode``): constant memory in the log's size.

The log is read a chunk at a time (:meth:`LogReader.chunks
<hil.logs.formats.base.LogReader.chunks>`, :data:`DECODE_ROWS` frames), each
chunk decoded column-wise (:meth:`Decoder.decode_table
<hil.logs.decode.Decoder.decode_table>`) and written (:mod:`hil.logs.sinks`).
The CSV and Parquet columns are those of the messages the log holds, which
is known only at its end: with ``messages`` given they are known at once and
every chunk is written as it is decoded; otherwise the decoded chunks are
spooled to temporary files beside the output (one chunk in memory at a
time; :class:`~hil.logs.sinks.Chunk` pickles to its numpy buffers) and
written out, with the final columns, at the end. JSON lines need no columns
and always stream.
"""

from __future__ import annotations

import pickle
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import DbcError
from hil.logs.decode import Decoder, DecodedLog, dbc_for, format_id
from hil.logs.sinks import CsvSink, JsonlSink, ParquetSink, chunk_of, plan_columns

__all__ = ["DECODE_ROWS", "OUTPUTS", "DecodeSummary", "decode_log"]

#: Frames decoded per chunk (bounds the memory of the decoded columns).
DECODE_ROWS = 32768
#: The same for Parquet (one row group per chunk): its chunk is a table of every column, so a
#: smaller one; the writer keeps each row group's metadata until it closes, so not too small.
PARQUET_ROWS = 16384
#: Output formats of :func:`decode_log`.
OUTPUTS = ("csv", "jsonl", "parquet")


@dataclass
class DecodeSummary:
    """What :func:`decode_log` did: frames read and written, what was skipped, and the notes for stderr."""

    frames: int
    rows: int
    messages: dict
    notes: list
    damaged: dict = field(default_factory=dict)
    undecoded: dict = field(default_factory=dict)

    def line(self, path, out) -> str:
        per = ", ".join(f"{k} {v}" for k, v in sorted(self.messages.items()))
        return f"{path}: decoded {self.rows} of {self.frames} frames to {out} ({per or 'none'})"

    def metadata(self, path) -> dict:
        """The ``--jsonl`` metadata record."""
        return {"source": str(path), "frames": self.frames, "decoded": self.rows, "messages": dict(self.messages),
                "damaged": dict(self.damaged), "undecoded": dict(self.undecoded)}


class _Tally:
    """Counts over every decoded chunk."""

    def __init__(self) -> None:
        self.frames = 0
        self.messages: Counter = Counter()
        self.unknown: Counter = Counter()
        self.wrong_length: Counter = Counter()
        self.undecodable: Counter = Counter()
        self.not_data = 0

    def add(self, decoded: DecodedLog) -> None:
        self.frames += len(decoded.table)
        for name, mc in decoded.messages.items():
            self.messages[name] += int(mc.rows.size)
        self.unknown.update(decoded.unknown_ids)
        self.wrong_length.update(decoded.wrong_length)
        self.undecodable.update(decoded.undecodable)
        self.not_data += decoded.not_data

    def as_decoded(self) -> DecodedLog:
        d = DecodedLog(table=None)
        d.unknown_ids, d.wrong_length, d.undecodable, d.not_data = (self.unknown, self.wrong_length, self.undecodable,
                                                                    self.not_data)
        return d

    def undecoded(self) -> dict:
        out = {f"unknown id {format_id(f, e)}": n for (f, e), n in sorted(self.unknown.items())}
        out.update({f"{m}: wrong length": n for m, n in sorted(self.wrong_length.items())})
        out.update({f"{m}: not decodable": n for m, n in sorted(self.undecodable.items())})
        if self.not_data:
            out["remote/error frames"] = self.not_data
        return out


class _Spool:
    """Decoded chunks kept on disk until the columns are known."""

    def __init__(self, near: Path | None) -> None:
        self.file = tempfile.TemporaryFile(prefix=".hil-decode-", dir=str(near) if near else None)
        self.count = 0

    def add(self, chunk) -> None:
        pickle.dump(chunk, self.file, protocol=pickle.HIGHEST_PROTOCOL)
        self.count += 1

    def drain(self, sink) -> None:
        self.file.seek(0)
        for _ in range(self.count):
            sink.write(pickle.load(self.file))

    def close(self) -> None:
        self.file.close()


def decode_log(path, out, *, dbc=None, jsonl: bool = False, to: str | None = None, segments=None, messages=None,
               format: str | None = None, channel_map=None, rows: int | None = None) -> DecodeSummary:
    """Decode a log of any format to CSV, JSON lines or Parquet, a chunk at a time.

    Parameters
    ----------
    path : path
        The log.
    out : file or path
        A file object (text or binary) for CSV and JSON lines, a path for Parquet.
    to : {"csv", "jsonl", "parquet"}, optional
        Output format (default CSV; ``jsonl=True`` is ``to="jsonl"``).
    segments, messages : iterable of str, optional
        Only these segments / DBC messages (``messages`` also fixes the columns: no spooling).
    dbc, format, channel_map
        As :func:`~hil.logs.decode.dbc_for` and :func:`~hil.logs.readers.open_log`.

    Raises
    ------
    LogError
        Unreadable log, or a log without frames (after the segment filter).
    DbcError
        No frame has an ID of the DBC (the wrong DBC?), or a bad ``messages`` name.
    """
    from hil.logs.readers import open_log

    to = "jsonl" if jsonl else (to or "csv")
    if to not in OUTPUTS:
        raise DbcError(f"unknown output {to!r}; choose one of {', '.join(OUTPUTS)}")
    rows = rows or (PARQUET_ROWS if to == "parquet" else DECODE_ROWS)
    with open_log(path, format=format, channel_map=channel_map) as reader:
        decoder = Decoder(dbc_for(reader, dbc))
        wanted = [decoder.by_name(m).name for m in messages] if messages else None
        output = _Output(to, out, plan_columns([decoder.by_name(m) for m in dict.fromkeys(wanted)]) if wanted else None)
        try:
            tally = _Tally()
            for chunk in reader.chunks(segments=segments, rows=rows):
                decoded = decoder.decode_table(chunk, messages=wanted)
                tally.add(decoded)
                if decoded.messages:
                    output.write(chunk_of(decoded))
            _check_decoded(path, tally, reader.stats, bool(segments))
            output.finish([d for d in decoder.decoders if d.name in tally.messages])
            stats = reader.stats
            summary = DecodeSummary(frames=tally.frames, rows=sum(tally.messages.values()),
                                    messages=dict(tally.messages),
                                    notes=stats.notes(path) + tally.as_decoded().skipped_lines(),
                                    damaged=dict(stats.damaged), undecoded=tally.undecoded())
            output.metadata(summary.metadata(path) | {"problems": list(stats.problems)})
        finally:
            output.close()
    return summary


def _check_decoded(path, tally: _Tally, stats, filtered: bool) -> None:
    """A log without frames, or without one frame of the DBC, is an error (one line)."""
    from hil.logs.readers import no_frames_error

    if tally.frames == 0:
        raise no_frames_error(path, stats, filtered=filtered)
    if not tally.messages:
        ids = ", ".join(format_id(f, e) for (f, e), _ in tally.unknown.most_common(5))
        why = "; ".join(tally.as_decoded().skipped_lines()[:3])
        raise DbcError(f"{path}: none of its {tally.frames} frames is a message of the DBC ({why})"
                       + ("; is it the right DBC?" if ids else ""))


class _Output:
    """Where decoded chunks go: the sink at once (JSON lines, or known columns), else the spool first."""

    def __init__(self, to: str, out, columns) -> None:
        self.to, self.out, self.columns = to, out, columns
        self.sink = None
        self.spool = None

    def _open(self, columns):
        if self.to == "jsonl":
            return JsonlSink(self.out)
        return ParquetSink(self.out, columns) if self.to == "parquet" else CsvSink(self.out, columns)

    def write(self, chunk) -> None:
        if self.to == "jsonl" or self.columns is not None:
            self.sink = self.sink or self._open(self.columns)
            self.sink.write(chunk)
        else:
            self.spool = self.spool or _Spool(Path(self.out).parent if self.to == "parquet" else None)
            self.spool.add(chunk)

    def finish(self, present) -> None:
        """Write the spooled chunks with the columns of the messages ``present`` (DBC order)."""
        if self.spool is not None:
            self.sink = self._open(plan_columns(present))
            self.spool.drain(self.sink)

    def metadata(self, meta: dict) -> None:
        if isinstance(self.sink, JsonlSink):
            self.sink.metadata = meta

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()
        if self.spool is not None:
            self.spool.close()
