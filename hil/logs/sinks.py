"""Decoded frames out: CSV, JSON lines and Parquet, one row per decoded frame in log order.

Columns (CSV and Parquet alike): ``timestamp_s`` (the recorded timestamp;
CSV writes it as Python's ``repr``, which reads back to the same double),
``segment``, ``channel``, ``id`` (``0x110``, or 8 digits for an extended
ID), ``message``, then one column per signal of the chosen messages in DBC
order (:func:`~hil.logs.decode.column_names`: ``E_Y [m]``, a shared name
qualified ``TRACKING_STATE.STEP``). A row fills its own message's cells; the
others are empty (CSV) or null (Parquet), as are multiplexed signals a frame
does not carry. Integer signals are integer columns (``int64``, ``uint64``
for unsigned 64-bit raw values), the others ``float64``; Parquet fields keep
their unit as field metadata (``unit``).

JSON lines: ``{"timestamp_s", "segment", "channel", "id", "is_extended_id",
"message", "signals": {...}, "units": {...}}`` per frame, ``signals`` holding
exactly the signals the frame carries (integers as integers; a non-finite
float is ``null``). :class:`JsonlSink` can end the output with one line
``{"metadata": {...}}`` (what was read, decoded and skipped).

The text is made column-wise (:mod:`hil.logs.textcols`); Parquet through
pyarrow, imported only for it.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from hil.logs import textcols as T
from hil.logs.decode import DecodedLog, MessageDecoder, column_names, format_id

__all__ = ["BASE_COLUMNS", "Column", "Group", "Chunk", "chunk_of", "plan_columns", "CsvSink", "ParquetSink",
           "JsonlSink", "write_csv", "write_jsonl"]

#: The columns before the signals.
BASE_COLUMNS = ("timestamp_s", "segment", "channel", "id", "message")
_NP_KIND = {"int": np.int64, "uint": np.uint64, "float": np.float64}


@dataclass(frozen=True)
class Column:
    """One signal column: message, signal, header (with unit), unit, kind (``int``, ``uint``, ``float``), decimals."""

    message: str
    signal: str
    header: str
    unit: str
    kind: str
    decimals: int = 0


def plan_columns(decoders: Iterable[MessageDecoder]) -> list[Column]:
    """The signal columns of ``decoders`` (DBC order, :func:`~hil.logs.decode.column_names`)."""
    decoders = list(decoders)
    by_name = {d.name: d for d in decoders}
    out = []
    for m, s, h in column_names(decoders):
        d = by_name[m]
        out.append(Column(m, s, h, d.units[d.signal_names.index(s)], d.kinds[s], d.decimals[s]))
    return out


@dataclass
class Group:
    """One message's decoded frames of a chunk: output rows, times, segment/channel codes, values."""

    message: str
    frame_id: int
    is_extended: bool
    signals: list
    units: list
    rows: np.ndarray
    timestamp_s: np.ndarray
    segment: np.ndarray
    channel: np.ndarray
    values: dict
    present: dict | None
    decimals: dict


@dataclass
class Chunk:
    """Decoded frames of a part of the log, ready to write (no reference to the DBC: it pickles small)."""

    n: int
    segments: tuple
    channels: tuple
    groups: list


def chunk_of(decoded: DecodedLog) -> Chunk:
    """The decoded frames of ``decoded`` with their output rows in log (table) order."""
    table = decoded.table
    mcs = list(decoded.messages.values())
    if not mcs:
        return Chunk(0, table.segments if table is not None else (), table.channels if table is not None else (), [])
    all_rows = np.concatenate([mc.rows for mc in mcs])
    pos = np.empty(all_rows.size, dtype=np.int64)
    pos[np.argsort(all_rows, kind="stable")] = np.arange(all_rows.size)
    groups, a = [], 0
    for mc in mcs:
        d, r = mc.decoder, mc.rows
        groups.append(Group(d.name, d.frame_id, d.is_extended, list(d.signal_names), list(d.units),
                            pos[a: a + r.size], table.timestamp_s[r], table.segment[r], table.channel[r],
                            mc.values, mc.present, d.decimals))
        a += r.size
    return Chunk(int(all_rows.size), table.segments, table.channels, groups)


def _csv_cell(text: str) -> str:
    if any(c in text for c in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _out(fh, data: bytes) -> None:
    if isinstance(fh, io.TextIOBase):
        fh.write(data.decode("utf-8"))
    else:
        fh.write(data)


def _number(values: np.ndarray, kind: str, decimals: int, nonfinite) -> T.Piece:
    return T.floats(values, decimals, nonfinite) if kind == "float" or values.dtype.kind == "f" else T.ints(values)


class CsvSink:
    """CSV onto a file (binary, or text): the header at once, then the rows of every chunk written."""

    def __init__(self, fh, columns: list[Column]) -> None:
        self.fh = fh
        self.columns = columns
        self.rows = 0
        self._at = {(c.message, c.signal): i for i, c in enumerate(columns)}
        _out(fh, (",".join(list(BASE_COLUMNS) + [_csv_cell(c.header) for c in columns]) + "\n").encode())

    def write(self, chunk: Chunk) -> None:
        segs = [_csv_cell(s) for s in chunk.segments]
        chans = [_csv_cell(c) for c in chunk.channels]
        parts = []
        for g in chunk.groups:
            n = g.rows.size
            pieces = [T.floats(g.timestamp_s, 6), T.const(","), T.names(g.segment, segs), T.const(","),
                      T.names(g.channel, chans),
                      T.const(f",{format_id(g.frame_id, g.is_extended)},{_csv_cell(g.message)}")]
            cells = [None] * len(self.columns)
            for s in g.signals:
                i = self._at.get((g.message, s))
                if i is not None:
                    c = self.columns[i]
                    here = None if g.present is None else g.present[s]
                    cells[i] = _number(g.values[s], c.kind, c.decimals, ("nan", "inf", "-inf")).when(here)
            empty = 0
            for cell in cells:
                if cell is None:
                    empty += 1
                    continue
                pieces.append(T.const("," * (empty + 1)))
                pieces.append(cell)
                empty = 0
            pieces.append(T.const("," * empty + "\n"))
            parts.append((T.lines(pieces, n), g.rows))
        _out(self.fh, T.interleave(parts, chunk.n))
        self.rows += chunk.n

    def close(self) -> None:
        """Nothing to finish (the caller owns the file)."""


class JsonlSink:
    """JSON lines onto a text (or binary) file; :meth:`close` writes ``metadata``, if set, as the last line."""

    def __init__(self, fh) -> None:
        self.fh = fh
        self.rows = 0
        self.metadata: dict | None = None

    def write(self, chunk: Chunk) -> None:
        segs = [json.dumps(s) for s in chunk.segments]
        chans = [json.dumps(c) for c in chunk.channels]
        parts = []
        for g in chunk.groups:
            pieces = [T.const('{"timestamp_s":'), T.floats(g.timestamp_s, 6, ("null",) * 3), T.const(',"segment":'),
                      T.names(g.segment, segs), T.const(',"channel":'), T.names(g.channel, chans),
                      T.const(f',"id":{g.frame_id},"is_extended_id":{"true" if g.is_extended else "false"},'
                              f'"message":{json.dumps(g.message)},"signals":{{')]
            before = np.zeros(g.rows.size, dtype=bool)
            for i, s in enumerate(g.signals):
                v = g.values[s]
                if g.present is None:
                    here, key = None, T.const(("," if i else "") + json.dumps(s) + ":")
                else:  # a multiplexed message: the comma only after a signal the row has
                    here = g.present[s]
                    key = _comma_key(s, before).when(here)
                    before = before | here
                pieces += [key, _number(v, "float" if v.dtype.kind == "f" else "int", g.decimals.get(s, 15),
                                        ("null",) * 3).when(here)]
            pieces.append(T.const('},"units":' + json.dumps(dict(zip(g.signals, g.units)), separators=(",", ":"))
                                  + "}\n"))
            parts.append((T.lines(pieces, g.rows.size), g.rows))
        _out(self.fh, T.interleave(parts, chunk.n))
        self.rows += chunk.n

    def close(self) -> None:
        if self.metadata is not None:
            text = json.dumps({"metadata": self.metadata}, separators=(",", ":"), sort_keys=True) + "\n"
            _out(self.fh, text.encode())


def _comma_key(signal: str, before: np.ndarray) -> T.Piece:
    """``,"NAME":`` where a signal was written before on the row, else ``"NAME":``."""
    with_comma = T.const("," + json.dumps(signal) + ":")
    w = with_comma.data.shape[1]
    data = np.broadcast_to(with_comma.data, (before.size, w))
    keep = np.ones((before.size, w), dtype=bool)
    keep[:, 0] = before
    return T.Piece(data, keep)


class ParquetSink:
    """A Parquet file (one row group per chunk), units as field metadata (pyarrow)."""

    def __init__(self, path, columns: list[Column]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.pa = pa
        self.columns = columns
        text = pa.dictionary(pa.int16(), pa.string())
        kinds = {"int": pa.int64(), "uint": pa.uint64(), "float": pa.float64()}
        fields = [pa.field("timestamp_s", pa.float64(), metadata={"unit": "s"})]
        fields += [pa.field(c, text) for c in BASE_COLUMNS[1:]]
        fields += [pa.field(c.header, kinds[c.kind], metadata={"unit": c.unit} if c.unit else None) for c in columns]
        self.schema = pa.schema(fields)
        # dictionary pages for the text columns only: a signal's values rarely repeat enough to pay
        # for the encoder's per-column hash table (smaller file, less memory)
        self.writer = pq.ParquetWriter(str(path), self.schema, use_dictionary=list(BASE_COLUMNS[1:]))
        self.rows = 0

    def write(self, chunk: Chunk) -> None:
        pa, n = self.pa, chunk.n
        if n == 0:
            return
        ts = np.empty(n)
        seg = np.empty(n, np.int16)
        chan = np.empty(n, np.int16)
        msg = np.empty(n, np.int16)
        for k, g in enumerate(chunk.groups):
            ts[g.rows], seg[g.rows], chan[g.rows], msg[g.rows] = g.timestamp_s, g.segment, g.channel, k

        def dictionary(codes, names):
            return pa.DictionaryArray.from_arrays(pa.array(codes, pa.int16()), pa.array(list(names), pa.string()))

        arrays = [pa.array(ts), dictionary(seg, chunk.segments), dictionary(chan, chunk.channels),
                  dictionary(msg, [format_id(g.frame_id, g.is_extended) for g in chunk.groups]),
                  dictionary(msg, [g.message for g in chunk.groups])]
        by_msg = {g.message: g for g in chunk.groups}
        for c in self.columns:
            values = np.zeros(n, dtype=_NP_KIND[c.kind])
            valid = np.zeros(n, dtype=bool)
            g = by_msg.get(c.message)
            if g is not None:
                values[g.rows] = g.values[c.signal]
                valid[g.rows] = True if g.present is None else g.present[c.signal]
            arrays.append(pa.array(values, mask=~valid, type=self.schema.field(c.header).type))
        self.writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.rows += n

    def close(self) -> None:
        self.writer.close()


def write_csv(decoded: DecodedLog, fh, *, decoders: Iterable[MessageDecoder] | None = None) -> int:
    """Write one CSV row per decoded frame, in log order; returns the number of rows.

    Columns: the base columns and one per signal of ``decoders`` (default: the messages
    decoded, in DBC order); see the module docstring.
    """
    decs = list(decoders) if decoders is not None else [c.decoder for c in decoded.messages.values()]
    sink = CsvSink(fh, plan_columns(decs))
    sink.write(chunk_of(decoded))
    return sink.rows


def write_jsonl(decoded: DecodedLog, fh) -> int:
    """Write one JSON object per decoded frame, in log order; returns the number of lines."""
    sink = JsonlSink(fh)
    sink.write(chunk_of(decoded))
    return sink.rows
