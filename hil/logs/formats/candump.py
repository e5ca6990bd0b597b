"""can-utils ``candump -L`` files: a vectorized, exact reader and the writer.

Grammar (one frame per line, as can-utils' ``lib.c`` prints it)::

    (SECONDS.FRACTION) CHANNEL ID#DATA          classic data frame, DATA 0..8 whole bytes in hex
    (SECONDS.FRACTION) CHANNEL ID#R[DLC]         remote frame, DLC one hex digit 0..8 (optional)
    (SECONDS.FRACTION) CHANNEL ID##FDATA         CAN FD: F the flags digit (1 BRS, 2 ESI), DATA 0..64 bytes

``ID`` is 3 hex digits (standard, <= 0x7FF) or 8 (extended); an 8-digit ID with
bit ``0x20000000`` (``CAN_ERR_FLAG``) is an error frame. A trailing `` R`` or
`` T`` (the direction python-can's and asc2log's writers append) is accepted.
Empty lines are skipped silently; any other line is damaged and counted.

Reading is done a block of about 1.5 MB at a time, with numpy on the block's
bytes: the common line (a classic data or error frame, no direction suffix) is
located by the positions of ``( ) . space #``, its digits and hex digits
converted column-wise; every line that does not fit that exact layout goes
through the full grammar above, one by one. Timestamps are exactly Python's
``float(text)``: with ``N`` the digits as an integer and ``k`` decimals,
``N / 10**k`` is one correctly rounded IEEE division of two exact values
(``N < 2**53``; longer timestamps take the line-by-line path).
"""

from __future__ import annotations

import gzip
import re
import zlib
from collections.abc import Iterable, Iterator

import can
import numpy as np

from hil.errors import LogError
from hil.logs.damage import frame_damage
from hil.logs.formats.base import CHUNK_ROWS, LogFrame, LogReader, as_set, select_rows
from hil.logs.frames import FrameTable, time_ns_array

__all__ = ["CandumpLogReader", "CandumpWriter", "candump_line", "CAN_ERR_FLAG", "CAN_ERR_BUSERROR"]

CAN_ERR_FLAG = 0x20000000
CAN_ERR_BUSERROR = 0x00000080
#: Bytes read per block (about 11,000 rig lines).
BLOCK_BYTES = 1 << 19
#: A line longer than this is damaged without being parsed [bytes] (a 64-byte CAN FD line is ~170).
MAX_LINE = 1024

_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i
_POW10 = 10 ** np.arange(19, dtype=np.int64)  # 10**0 .. 10**18

_LINE = re.compile(rb"^\((\d+)(?:\.(\d+))?\)[ \t]+(\S+)[ \t]+([0-9A-Fa-f]+)#(\S*?)(?:[ \t]+([RTrt]))?$")
_BYTES = re.compile(rb"^(?:[0-9A-Fa-f]{2})*$")


class _Codes:
    """Segment and channel names -> codes, shared by every chunk of one read."""

    def __init__(self, segment_of) -> None:
        self.segment_of = segment_of
        self.channels: dict[bytes, int] = {}
        self.channel_names: list[str] = []
        self.segments: dict[str, int] = {}
        self.segment_names: list[str] = []
        self.seg_of_chan: list[int] = []

    def channel(self, raw: bytes) -> int:
        code = self.channels.get(raw)
        if code is None:
            name = raw.decode("utf-8", "replace")
            code = self.channels[raw] = len(self.channel_names)
            self.channel_names.append(name)
            seg = self.segment_of(name)
            if seg not in self.segments:
                self.segments[seg] = len(self.segment_names)
                self.segment_names.append(seg)
            self.seg_of_chan.append(self.segments[seg])
        return code


#: Distinct line layouts tried vectorized per block (the rest go through the full grammar one by one).
MAX_SHAPES = 16
#: Lines gathered into one byte matrix at a time.
SHAPE_ROWS = 4096


def _shape_of(line: bytes):
    """Offsets ``(length, close, dot, space, hash)`` of a common-layout line, or None."""
    close = line.find(b")")
    dot = line.find(b".", 0, close)
    space = line.find(b" ", close + 2)
    hash_ = line.find(b"#", space + 1)
    if (line[:1] != b"(" or close < 3 or dot < 2 or line[close + 1: close + 2] != b" " or space < 0 or hash_ < 0
            or not 1 <= space - close - 2 <= 64 or hash_ - space - 1 not in (3, 8) or dot - 1 > 10
            or not 1 <= close - dot - 1 <= 9):
        return None
    data = len(line) - hash_ - 1
    if data > 16 or data % 2:
        return None
    return len(line), close, dot, space, hash_


def _fast_lines(a: np.ndarray, s: np.ndarray, e: np.ndarray, buf: bytes, codes: _Codes):
    """Parse the lines ``a[s:e]`` of the common layout, one vectorized pass per layout.

    Returns the mask of the lines parsed and their columns (in line order).
    """
    n = s.size
    length = e - s
    done = np.zeros(n, dtype=bool)
    tried = np.zeros(n, dtype=bool)
    parts = []
    for _ in range(MAX_SHAPES):
        todo = np.flatnonzero(~tried)
        if todo.size == 0:
            break
        i0 = int(todo[0])
        shape = _shape_of(buf[s[i0]: e[i0]])
        if shape is None:
            tried[i0] = True
            continue
        rows = todo[length[todo] == shape[0]]
        tried[rows] = True
        tried[i0] = True
        for b in range(0, rows.size, SHAPE_ROWS):  # bounded gathers: rows x width bytes at a time
            part = rows[b: b + SHAPE_ROWS]
            ok, cols = _parse_shape(a, s[part], shape, codes)
            if cols is not None:
                done[part[ok]] = True
                parts.append((part[ok], cols))
    if not parts:
        return done, None
    if len(parts) == 1:
        return done, parts[0][1]
    order = np.argsort(np.concatenate([r for r, _ in parts]), kind="stable")
    cols = {k: np.concatenate([c[k] for _, c in parts])[order] for k in parts[0][1]}
    return done, cols


def _parse_shape(a: np.ndarray, s: np.ndarray, shape, codes: _Codes):
    """Lines starting at ``s`` that all have ``shape``: validity per line, and the columns of the valid ones."""
    L, close, dot, space, hash_ = shape
    m = a[s[:, None].astype(np.int32) + np.arange(L, dtype=np.int32)] if a.size < (1 << 31) else a[s[:, None] + np.arange(L)]
    d = m.astype(np.int16) - 48
    ok = (m[:, 0] == 40) & (m[:, close] == 41) & (m[:, close + 1] == 32) & (m[:, space] == 32) & (m[:, hash_] == 35)
    sec_d, frac_d = d[:, 1:dot], d[:, dot + 1: close]
    ok &= (m[:, dot] == 46) & ((sec_d >= 0) & (sec_d <= 9)).all(axis=1) & ((frac_d >= 0) & (frac_d <= 9)).all(axis=1)
    chan = m[:, close + 2: space]
    ok &= ((chan > 32) & (chan < 127)).all(axis=1)
    nib_id = _HEX[m[:, space + 1: hash_]]
    nib_d = _HEX[m[:, hash_ + 1:]]
    ok &= (nib_id < 16).all(axis=1) & (nib_d < 16).all(axis=1)
    k = close - dot - 1
    sec = sec_d.astype(np.int64) @ _POW10[dot - 2:: -1] if dot > 1 else np.zeros(len(s), dtype=np.int64)
    frac = frac_d.astype(np.int64) @ _POW10[k - 1:: -1]
    whole = sec * _POW10[k] + frac
    ok &= whole < (1 << 53)
    if not ok.any():
        return ok, None
    r = np.flatnonzero(ok)
    ts = whole[r].astype(np.float64) / float(_POW10[k])
    id_len = hash_ - space - 1
    ident = nib_id[r].astype(np.int64) @ (np.int64(16) ** np.arange(id_len - 1, -1, -1, dtype=np.int64))
    nd = nib_d[r]
    nbytes = nd.shape[1] // 2
    word = np.zeros((r.size, 8), dtype=np.uint8)
    word[:, :nbytes] = (nd[:, 0::2] << 4) | nd[:, 1::2]
    payload = word.view("<u8").ravel().astype(np.uint64)
    ext = np.full(r.size, id_len == 8)
    err = ext & ((ident & CAN_ERR_FLAG) != 0)
    length = np.full(r.size, nbytes, dtype=np.int16)
    cols = dict(timestamp_s=ts, arbitration_id=(ident & 0x1FFFFFFF).astype(np.uint32), is_extended_id=ext & ~err,
                is_error_frame=err, is_remote_frame=np.zeros(r.size, dtype=bool), is_fd=np.zeros(r.size, dtype=bool),
                dlc=length.copy(), length=length, payload=payload,
                channel=_channel_codes(np.ascontiguousarray(chan[r]), codes))
    return ok, cols


def _channel_codes(chan: np.ndarray, codes: _Codes) -> np.ndarray:
    """Codes of the channel names, rows of equal-length names (a log has few: one vectorized pass per name)."""
    keys = chan.view(f"V{chan.shape[1]}").ravel()
    out = np.full(keys.size, -1, dtype=np.int16)
    for _ in range(8):
        todo = np.flatnonzero(out < 0)
        if todo.size == 0:
            return out
        out[keys == keys[todo[0]]] = codes.channel(bytes(chan[todo[0]]))
    for i in np.flatnonzero(out < 0).tolist():
        out[i] = codes.channel(bytes(chan[i]))
    return out


def candump_line(line: bytes):
    """One line through the full grammar: ``(fields, None)`` or ``(None, reason)``; ``(None, None)`` if blank."""
    text = line.rstrip(b"\r\n").strip(b" \t")
    if not text:
        return None, None
    if len(text) > MAX_LINE:
        return None, "line too long"
    m = _LINE.match(text)
    if m is None:
        return None, "not a frame line"
    sec, frac, chan, ident, data, _direction = m.groups()
    if len(ident) not in (3, 8):
        return None, "bad id"
    ts = float(sec + b"." + (frac or b"0"))
    value = int(ident, 16)
    fd = brs = esi = remote = False
    dlc = None
    if data[:1] == b"#":
        flags = _HEX[data[1]] if len(data) > 1 else 255
        if flags > 15 or not _BYTES.match(data[2:]) or len(data) - 2 > 128:
            return None, "bad payload"
        fd, brs, esi, payload = True, bool(flags & 1), bool(flags & 2), bytes.fromhex(data[2:].decode())
    elif data[:1] in (b"R", b"r"):
        if len(data) > 2 or (len(data) == 2 and _HEX[data[1]] > 8):
            return None, "bad payload"
        remote, payload = True, b""
        dlc = int(data[1:2] or b"0", 16)
    elif _BYTES.match(data) and len(data) <= 16:
        payload = bytes.fromhex(data.decode())
    else:
        return None, "bad payload"
    err = len(ident) == 8 and bool(value & CAN_ERR_FLAG)
    return (ts, chan, value & 0x1FFFFFFF, len(ident) == 8 and not err, remote, err, fd, brs, esi,
            len(payload) if dlc is None else dlc, payload), None


class CandumpLogReader(LogReader):
    """can-utils ``candump -L`` files (``(1699999999.123456) vcan0 123#DEADBEEF``), ``.gz`` too."""

    format = "candump"

    def _open(self):
        try:
            if self.path.suffix.lower() == ".gz":
                return gzip.open(self.path, "rb")
            return open(self.path, "rb")
        except OSError as exc:
            raise LogError(f"cannot open {self.path}: {exc.strerror or exc}") from None

    def _blocks(self) -> Iterator[tuple[bytes, int]]:
        """Whole lines, a block at a time, with the number of the block's first line."""
        line_no, rest, skipping = 1, b"", False
        with self._open() as fh:
            while True:
                try:
                    block = fh.read(BLOCK_BYTES)
                except (OSError, EOFError, zlib.error) as exc:
                    self.stats.problem(f"{self.path}: read error near line {line_no}: {exc}; read up to there")
                    block = b""
                if not block:
                    if rest and not skipping:
                        yield rest + b"\n", line_no
                    return
                cut = block.rfind(b"\n")
                if cut < 0:
                    rest += block
                    if len(rest) > MAX_LINE and not skipping:
                        self.stats.skip(line_no, rest[:MAX_LINE], "line too long")
                        skipping = True
                    if skipping:
                        rest = b""
                    continue
                head, rest2 = rest + block[: cut + 1], block[cut + 1:]
                if skipping:
                    first = head.find(b"\n")
                    head, skipping = head[first + 1:], False
                    line_no += 1
                rest = rest2
                yield head, line_no
                line_no += head.count(b"\n")

    def raw_chunks(self) -> Iterator[FrameTable]:
        """Every sane frame of the file, a block at a time (one code space), counting the damaged lines."""
        codes = _Codes(self.segment_of)
        for buf, first_line in self._blocks():
            yield self.sane(self._parse_block(buf, first_line, codes))

    def _parse_block(self, buf: bytes, first_line: int, codes: _Codes) -> FrameTable:
        a = np.frombuffer(buf + b"\0" * 200, dtype=np.uint8)
        ends = np.flatnonzero(a[: len(buf)] == 10)
        if ends.size == 0:
            return _assemble(ends, None, _SlowRows(), codes)
        starts = np.concatenate(([0], ends[:-1] + 1)).astype(np.int64)
        e = ends - (a[np.maximum(ends - 1, 0)] == 13)
        e = np.maximum(e, starts)
        ok, cols = _fast_lines(a, starts, e.astype(np.int64), buf, codes)
        slow = np.flatnonzero(~ok)
        rows = _SlowRows()
        for i in slow.tolist():
            line = buf[starts[i]: e[i]]
            fields, reason = candump_line(line)
            if reason is not None:
                self.stats.skip(first_line + i, line, reason)
            elif fields is not None:
                reason = frame_damage(fields[0], fields[2], fields[3], fields[6], fields[4], fields[5], fields[9],
                                      len(fields[10]))
                if reason is not None:
                    self.stats.skip(first_line + i, line, reason)
                else:
                    rows.add(i, fields, codes)
        return _assemble(np.flatnonzero(ok), cols, rows, codes)

    def chunks(self, *, segments: Iterable[str] | str | None = None, ids: Iterable[int] | None = None,
               rows: int = CHUNK_ROWS) -> Iterator[FrameTable]:
        segs, keep = as_set(segments), None if ids is None else set(ids)
        sent, held, n = 0, [], 0
        for table in self.raw_chunks():  # blocks joined (or cut) into chunks of ``rows`` frames
            table = select_rows(table, segs, keep)
            held.append(table)
            n += len(table)
            while n >= rows:
                whole = FrameTable.concat(held)
                yield whole.take(np.arange(rows)) if n > rows else whole
                sent += 1
                held = [whole.take(np.arange(rows, n))] if n > rows else []
                n -= rows
        if n or not sent:
            yield FrameTable.concat(held)

    def frames(self) -> Iterator[LogFrame]:
        for table in self.raw_chunks():
            names = table.segments
            for i, code in enumerate(table.segment.tolist()):
                yield LogFrame(names[code], table.message(i))


class _SlowRows:
    """Lines parsed one by one, kept with their line index in the block."""

    def __init__(self) -> None:
        self.index: list[int] = []
        self.fields: list[tuple] = []
        self.chan: list[int] = []

    def add(self, i: int, fields: tuple, codes: _Codes) -> None:
        self.index.append(i)
        self.fields.append(fields)
        self.chan.append(codes.channel(fields[1]))


def _assemble(fast_idx: np.ndarray, cols: dict | None, slow: _SlowRows, codes: _Codes) -> FrameTable:
    """One table of the block's frames in line order: the vectorized lines and the one-by-one lines merged."""
    n_fast, n_slow = fast_idx.size if cols is not None else 0, len(slow.index)
    long: dict[int, bytes] = {}
    if n_slow:
        f = slow.fields
        payloads = [x[10] for x in f]
        scol = dict(
            timestamp_s=np.array([x[0] for x in f], dtype=np.float64),
            arbitration_id=np.array([x[2] for x in f], dtype=np.uint32),
            is_extended_id=np.array([x[3] for x in f], dtype=bool), is_remote_frame=np.array([x[4] for x in f], bool),
            is_error_frame=np.array([x[5] for x in f], dtype=bool), is_fd=np.array([x[6] for x in f], dtype=bool),
            bitrate_switch=np.array([x[7] for x in f], dtype=bool),
            error_state_indicator=np.array([x[8] for x in f], dtype=bool),
            dlc=np.array([x[9] for x in f], dtype=np.int16),
            length=np.array([len(p) for p in payloads], dtype=np.int16),
            payload=np.array([int.from_bytes(p[:8], "little") for p in payloads], dtype=np.uint64),
            channel=np.array(slow.chan, dtype=np.int16))
    if n_fast and n_slow:
        order = np.argsort(np.concatenate((fast_idx, np.asarray(slow.index))), kind="stable")
        merged = {k: np.concatenate((cols.get(k, np.zeros(n_fast, dtype=v.dtype)), v))[order] for k, v in scol.items()}
        pos = np.empty(order.size, dtype=np.int64)
        pos[order] = np.arange(order.size)
        long = {int(pos[n_fast + j]): p for j, p in enumerate(payloads) if len(p) > 8}
    elif n_slow:
        merged = scol
        long = {j: p for j, p in enumerate(payloads) if len(p) > 8}
    elif n_fast:
        merged = dict(cols, bitrate_switch=np.zeros(n_fast, dtype=bool), error_state_indicator=np.zeros(n_fast, bool))
    else:
        return FrameTable(**_empty_columns(), segments=tuple(codes.segment_names), channels=tuple(codes.channel_names))
    seg_lut = np.asarray(codes.seg_of_chan or [0], dtype=np.int16)
    merged["segment"] = seg_lut[merged["channel"]]
    merged["time_ns"] = time_ns_array(merged["timestamp_s"])
    return FrameTable(segments=tuple(codes.segment_names), channels=tuple(codes.channel_names), long_data=long, **merged)


def _empty_columns() -> dict:
    t = FrameTable.empty()
    return {c: getattr(t, c) for c in FrameTable._COLUMNS}


class CandumpWriter:
    """``candump -L`` lines, exactly as can-utils prints them (no direction suffix).

    Timestamps with six decimals (``%f``, within 0.5 us); remote frames as ``ID#R`` and their
    DLC digit when it is not zero; CAN FD as ``ID##F`` + data; error frames as the
    8-digit ID ``0x20000000 | class`` (``CAN_ERR_BUSERROR`` when the class is unknown) and
    eight data bytes.
    """

    def __init__(self, path) -> None:
        try:
            self.fh = open(path, "w", encoding="ascii", newline="\n")
        except OSError as exc:
            raise LogError(f"cannot create {path}: {exc.strerror or exc}") from None

    def write(self, msg: can.Message, channel: str) -> None:
        self.fh.write(format_line(msg, channel))

    def close(self) -> None:
        self.fh.close()


def format_line(msg: can.Message, channel: str) -> str:
    """One ``candump -L`` line (with its newline)."""
    head = f"({msg.timestamp:f}) {channel} "
    data = bytes(msg.data or b"")
    if msg.is_error_frame:
        cls = int(msg.arbitration_id or 0) & 0x1FFFFFFF or CAN_ERR_BUSERROR
        return f"{head}{CAN_ERR_FLAG | cls:08X}#{data[:8].ljust(8, bytes(1)).hex().upper()}\n"
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_remote_frame:
        dlc = int(msg.dlc or 0)
        return f"{head}{ident}#R{dlc:X}\n" if 0 < dlc <= 8 else f"{head}{ident}#R\n"
    if msg.is_fd:
        flags = (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
        return f"{head}{ident}##{flags:X}{data.hex().upper()}\n"
    return f"{head}{ident}#{data.hex().upper()}\n"
