"""DBC decoding of whole logs, vectorized per message, and the CSV / JSON-lines writers of ``hil decode``.

:class:`MessageDecoder` compiles one DBC message once: for every signal the
bit position, width, sign and byte order, and cantools' own conversion
(``raw * scale + offset``, integer for integer scale and offset, choices not
applied: ``decode_choices=False``). A message's frames are then decoded as
numpy columns: with the first eight payload bytes as a little-endian
``uint64`` ``w`` (:class:`~hil.logs.frames.FrameTable`), an Intel signal of
``n`` bits starting at bit ``s`` is ``(w >> s) & (2**n - 1)``; a Motorola
signal is the same on the byte-swapped word ``W`` with ``s`` replaced by
the position of its least significant bit, ``8 (7 - s // 8) + s % 8 - n + 1``
(DBC numbering: ``s`` is the most significant bit); a signed value is then
sign-extended from bit ``n - 1``, an IEEE float reinterpreted from its bits.
The float arithmetic is exactly cantools' (one multiplication, one addition,
in double precision), so the values are identical to
:meth:`cantools.database.can.Message.decode`, which the tests check on
random payloads. Multiplexed messages and payloads longer than eight bytes
fall back to cantools frame by frame.

A frame is decoded when it is a data frame, its ID (and ID type) is in the
DBC and its length equals the DBC's (as the logger does); the others are
counted: :attr:`DecodedLog.unknown_ids` (per ID), ``wrong_length`` (per
message) and ``not_data``.

Types: a signal whose conversion is integer (integer raw value, scale and
offset, not IEEE float) is an integer column (``int64``; ``uint64`` for an
unsigned 64-bit raw value) in every frame, multiplexed or not
(:func:`signal_kind`); a multiplexed signal absent from a frame (another
multiplexer value) is marked absent (:attr:`MessageColumns.present`), never
a number.

The writers (CSV, Parquet, JSON lines: ``write_csv``, ``write_jsonl``) are
:mod:`hil.logs.sinks`, the streaming decode of whole files (``decode_log``)
:mod:`hil.logs.stream`; both import this module, not the other way round.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from cantools.database.can import Database, Message

from hil.errors import DbcError, HilError
from hil.logs.frames import FrameTable
from hil.logs.signalspec import SignalSpec, signal_kind, signal_spec
from hil.logs.textcols import decimals_of

__all__ = ["SignalSpec", "MessageDecoder", "MessageColumns", "DecodedLog", "Decoder", "column_names",
           "format_id", "signal_kind", "dbc_for"]

class MessageDecoder:
    """One DBC message compiled for decoding whole columns.

    Parameters
    ----------
    message : cantools Message

    Attributes
    ----------
    name : str
    frame_id : int
    is_extended : bool
    length : int
        DBC length [bytes]; only frames of exactly this length are decoded.
    signal_names, units : list of str
    vectorized : bool
        False for multiplexed messages or payloads longer than 8 bytes (cantools per frame).
    """

    def __init__(self, message: Message) -> None:
        self.message = message
        self.name = message.name
        self.frame_id = int(message.frame_id)
        self.is_extended = bool(message.is_extended_frame)
        self.length = int(message.length)
        self.signal_names = [s.name for s in message.signals]
        self.units = [s.unit or "" for s in message.signals]
        self.kinds = {s.name: signal_kind(s) for s in message.signals}
        #: Decimal places of each signal's scale/offset grid (the text writers' fast path, :mod:`hil.logs.textcols`).
        self.decimals = {s.name: max(decimals_of(s.conversion.scale), decimals_of(s.conversion.offset))
                         for s in message.signals}
        specs = [signal_spec(s) for s in message.signals]
        self.vectorized = (self.length <= 8 and not message.is_multiplexed() and all(s is not None for s in specs))
        self.specs = specs if self.vectorized else []
        self._any_big = any(s.big_endian for s in self.specs)

    def decode_words(self, payload: np.ndarray) -> dict[str, np.ndarray]:
        """Physical values of frames given their payload words (``uint64``, little-endian)."""
        word = np.ascontiguousarray(payload, dtype=np.uint64)
        swapped = word.byteswap() if self._any_big else None
        return {s.name: s.scaled(s.raw(swapped if s.big_endian else word)) for s in self.specs}

    def decode_frames(self, datas: list[bytes]) -> dict[str, np.ndarray]:
        """Physical values of frames given their payloads (cantools, frame by frame); see :meth:`decode_frames_present`."""
        return self.decode_frames_present(datas)[0]

    def decode_frames_present(self, datas: list[bytes]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """``(values, present)`` of frames given their payloads (cantools, frame by frame).

        ``values[name]`` has the signal's type (:func:`signal_kind`); where the signal is absent
        (a multiplexed signal of another multiplexer value) ``present[name]`` is False and the
        value is 0 (integers) or NaN (floats).
        """
        cols: dict[str, list] = {n: [] for n in self.signal_names}
        for d in datas:
            values = self.message.decode(d, decode_choices=False, scaling=True)
            for n, col in cols.items():
                col.append(values.get(n))
        out, present = {}, {}
        for n, col in cols.items():
            here = np.fromiter((v is not None for v in col), dtype=bool, count=len(col))
            kind = self.kinds[n]
            if kind != "float" and all(isinstance(v, int) for v in col if v is not None):
                dtype = np.uint64 if kind == "uint" else np.int64
                try:
                    out[n] = np.array([0 if v is None else v for v in col], dtype=dtype)
                except OverflowError:  # a scaled 64-bit value beyond the integer type
                    out[n] = np.array([np.nan if v is None else float(v) for v in col], dtype=np.float64)
            else:
                out[n] = np.array([np.nan if v is None else float(v) for v in col], dtype=np.float64)
            present[n] = here
        return out, present

    def decode(self, data: bytes) -> dict:
        """Physical values of one payload (Python numbers), the same as cantools'."""
        if not self.vectorized:
            return dict(self.message.decode(bytes(data), decode_choices=False, scaling=True))
        word = np.array([int.from_bytes(bytes(data)[:8].ljust(8, b"\0"), "little")], dtype=np.uint64)
        return {k: v[0].item() for k, v in self.decode_words(word).items()}


@dataclass
class MessageColumns:
    """The decoded frames of one message.

    Attributes
    ----------
    decoder : MessageDecoder
    rows : ndarray of int64
        Their rows in the :class:`~hil.logs.frames.FrameTable`, in table order.
    values : dict of str to ndarray
        Signal name -> physical values, one per row.
    present : dict of str to ndarray of bool, optional
        Signal name -> whether the frame has the signal (multiplexed messages); None: every
        frame has every signal.
    """

    decoder: MessageDecoder
    rows: np.ndarray
    values: dict
    present: dict | None = None

    def has(self, signal: str) -> np.ndarray | None:
        """Mask of the rows that carry ``signal`` (None: all do)."""
        return None if self.present is None else self.present.get(signal)


@dataclass
class DecodedLog:
    """What :meth:`Decoder.decode_table` found.

    Attributes
    ----------
    table : FrameTable
    messages : dict of str to MessageColumns
        By message name (only messages with at least one decoded frame).
    unknown_ids : Counter
        ``(frame id, is_extended)`` -> frames whose ID the DBC does not have.
    wrong_length : Counter
        Message name -> frames of its ID with another payload length.
    undecodable : Counter
        Message name -> frames cantools could not decode (per-frame fallback only).
    not_data : int
        Remote and error frames.
    """

    table: FrameTable
    messages: dict = field(default_factory=dict)
    unknown_ids: Counter = field(default_factory=Counter)
    wrong_length: Counter = field(default_factory=Counter)
    undecodable: Counter = field(default_factory=Counter)
    not_data: int = 0

    @property
    def decoded_frames(self) -> int:
        return sum(len(m.rows) for m in self.messages.values())

    def signal(self, message: str, signal: str, segment: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(time_ns, values)`` of one signal (of one segment), in table order; empty if absent."""
        cols = self.messages.get(message)
        if cols is None or signal not in cols.values:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        rows, vals = cols.rows, cols.values[signal]
        here = cols.has(signal)
        if here is not None:
            rows, vals = rows[here], vals[here]
        if segment is not None:
            code = self.table.segment_code(segment)
            keep = self.table.segment[rows] == (-1 if code is None else code)
            rows, vals = rows[keep], vals[keep]
        return self.table.time_ns[rows], vals

    def rows_of(self, message: str, segment: str | None = None) -> np.ndarray:
        """Table rows of one message's decoded frames (of one segment)."""
        cols = self.messages.get(message)
        if cols is None:
            return np.zeros(0, dtype=np.int64)
        if segment is None:
            return cols.rows
        code = self.table.segment_code(segment)
        return cols.rows[self.table.segment[cols.rows] == (-1 if code is None else code)]

    def skipped_lines(self) -> list[str]:
        """Human-readable lines about frames that were not decoded (empty if none)."""
        out = []
        for (fid, ext), n in sorted(self.unknown_ids.items()):
            out.append(f"unknown id {format_id(fid, ext)}: {n} frame{'s' if n != 1 else ''}")
        for name, n in sorted(self.wrong_length.items()):
            out.append(f"{name}: {n} frame{'s' if n != 1 else ''} with a length other than the DBC's")
        for name, n in sorted(self.undecodable.items()):
            out.append(f"{name}: {n} frame{'s' if n != 1 else ''} cantools could not decode")
        if self.not_data:
            out.append(f"remote/error frames: {self.not_data}")
        return out


def format_id(frame_id: int, is_extended: bool) -> str:
    """``0x110`` (standard, 3 hex digits) or ``0x0CF00400`` (extended, 8), as candump writes them."""
    return f"0x{int(frame_id):08X}" if is_extended else f"0x{int(frame_id):03X}"


class Decoder:
    """Decodes :class:`~hil.logs.frames.FrameTable` columns with a DBC (one compiled decoder per ID).

    Parameters
    ----------
    db : cantools Database
    """

    def __init__(self, db: Database) -> None:
        self.db = db
        self.decoders = [MessageDecoder(m) for m in db.messages]
        self._by_key = {(d.frame_id, d.is_extended): d for d in self.decoders}
        self._by_name = {d.name: d for d in self.decoders}

    def by_name(self, name: str) -> MessageDecoder:
        """The decoder of message ``name``.

        Raises
        ------
        DbcError
            If the DBC has no such message.
        """
        try:
            return self._by_name[name]
        except KeyError:
            raise DbcError(f"no message {name!r} in the DBC (has {', '.join(sorted(self._by_name))})") from None

    def for_id(self, frame_id: int, is_extended: bool = False) -> MessageDecoder | None:
        return self._by_key.get((int(frame_id), bool(is_extended)))

    def decode_table(self, table: FrameTable, *, messages: Iterable[str] | None = None) -> DecodedLog:
        """Decode every frame of ``table`` whose ID is in the DBC.

        Parameters
        ----------
        table : FrameTable
        messages : iterable of str, optional
            Decode only these messages (the others' frames are neither decoded nor counted as unknown).
        """
        wanted = None if messages is None else {self.by_name(m).name for m in messages}
        out = DecodedLog(table=table)
        n = len(table)
        if n == 0:
            return out
        data = table.data_frames()
        out.not_data = int(n - np.count_nonzero(data))
        # One group per (ID, ID type): a composite key, then one stable sort.
        key = table.arbitration_id.astype(np.int64) | (table.is_extended_id.astype(np.int64) << 32)
        rows_all = np.flatnonzero(data)
        keys = key[rows_all]
        order = np.argsort(keys, kind="stable")
        sorted_keys = keys[order]
        bounds = np.flatnonzero(np.diff(sorted_keys)) + 1
        starts = np.concatenate(([0], bounds)) if sorted_keys.size else np.zeros(0, dtype=np.int64)
        ends = np.concatenate((bounds, [sorted_keys.size])) if sorted_keys.size else np.zeros(0, dtype=np.int64)
        for a, b in zip(starts.tolist(), ends.tolist()):
            k = int(sorted_keys[a])
            fid, ext = k & 0xFFFFFFFF, bool(k >> 32)
            rows = rows_all[order[a:b]]
            dec = self._by_key.get((fid, ext))
            if dec is None:
                if wanted is None:
                    out.unknown_ids[(fid, ext)] += int(rows.size)
                continue
            if wanted is not None and dec.name not in wanted:
                continue
            ok = table.length[rows] == dec.length
            if not ok.all():
                out.wrong_length[dec.name] += int(np.count_nonzero(~ok))
                rows = rows[ok]
            if rows.size == 0:
                continue
            present = None
            if dec.vectorized:
                values = dec.decode_words(table.payload[rows])
            else:
                values, present, rows = self._per_frame(dec, table, rows, out)
                if rows.size == 0:
                    continue
            out.messages[dec.name] = MessageColumns(dec, rows, values, present)
        return out

    @staticmethod
    def _per_frame(dec: MessageDecoder, table: FrameTable, rows: np.ndarray, out: DecodedLog):
        good, datas = [], []
        for r in rows.tolist():
            d = table.data(r)
            try:
                dec.message.decode(d, decode_choices=False, scaling=True)
            except Exception:  # cantools raises assorted errors on bad payloads
                out.undecodable[dec.name] += 1
                continue
            good.append(r)
            datas.append(d)
        values, present = dec.decode_frames_present(datas)
        return values, present, np.asarray(good, dtype=np.int64)


def column_names(decoders: Iterable[MessageDecoder]) -> list[tuple[str, str, str]]:
    """Signal columns of a CSV: ``(message, signal, header)``, in DBC order.

    A signal name used by one message only is its own column (``E_Y [m]``);
    a name several messages share is qualified (``TRACKING_STATE.STEP``). The
    unit follows in brackets; unitless signals have none.
    """
    decoders = list(decoders)
    uses = Counter(n for d in decoders for n in d.signal_names)
    out = []
    for d in decoders:
        for n, u in zip(d.signal_names, d.units):
            base = n if uses[n] == 1 else f"{d.name}.{n}"
            out.append((d.name, n, f"{base} [{u}]" if u else base))
    return out


def dbc_for(reader, dbc=None) -> Database:
    """The DBC to decode a log with: ``dbc`` (path or Database) if given, else the one attached
    to the MCAP, else the rig's own (``hil/data/hil.dbc``).

    Raises
    ------
    DbcError
        The DBC file does not load (one line: escaped, cut to a terminal line).
    LogError
        The attached DBC does not load.
    """
    from hil.can.codec import load_dbc
    from hil.logs.damage import clean

    if isinstance(dbc, Database):
        return dbc
    try:
        if dbc is not None:
            return load_dbc(dbc)
        run = getattr(reader, "run", None)
        if run is not None and run.dbc_text is not None:
            return run.load_dbc()
        return load_dbc()
    except HilError as exc:
        raise type(exc)(clean(str(exc).replace("\n", " "), 300)) from None
