"""Reading a run's MCAP: :func:`read_run` and :class:`RunLog`.

The base of the replay, decode, export and report tools: raw frames per
segment as :class:`can.Message` (with their receive timestamps), decoded
records, timing batches, the attached DBC and scenario, and the run metadata.

A complete file is read through its summary (chunk index, channels,
attachment and metadata indexes). A file without a valid summary -- cut short
by a crash or a kill -- is scanned from the start and everything up to the
last complete chunk is recovered (:attr:`RunLog.complete` is then False and
:attr:`RunLog.problems` says what was skipped). A damaged chunk in the middle
is skipped with a note, or raises with ``strict=True``. Every failure is a
:class:`hil.errors.LogError` with a one-line message.

Order: ``order="time"`` (default) yields messages by ``log_time`` (receive
time), ties in file order; ``order="file"`` yields them as written, which for
one segment is its exact receive order.
"""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import NamedTuple

import can

from hil.errors import LogError
from hil.mcaplog import _scan as S
from hil.mcaplog import layout as L
from hil.mcaplog.timing import TimingBatch

__all__ = ["ChannelInfo", "FrameRecord", "DecodedRecord", "Attachment", "RunLog", "read_run"]


@dataclass(frozen=True)
class ChannelInfo:
    """One MCAP channel of the run.

    Attributes
    ----------
    id, topic, schema_name, metadata
        As in the file.
    kind : str
        ``"raw"``, ``"decoded"``, ``"timing"`` or ``"other"`` (see :func:`hil.mcaplog.layout.parse_topic`).
    segment : str
        Segment (raw/decoded) or node (timing) name; ``""`` for other topics.
    message : str or None
        DBC message name of a decoded channel.
    """

    id: int
    topic: str
    kind: str
    segment: str
    message: str | None
    schema_name: str
    metadata: dict


class FrameRecord(NamedTuple):
    """A raw frame with its place in the log.

    Attributes
    ----------
    segment : str
        Segment it was received on.
    sequence : int
        Its index among the segment's frames (0, 1, ...; 32-bit wrap).
    log_time_ns : int
        Receive time [ns since the Unix epoch].
    message : can.Message
        The frame; ``timestamp`` [s] as recorded, ``channel`` the bus channel.
    """

    segment: str
    sequence: int
    log_time_ns: int
    message: can.Message


class DecodedRecord(NamedTuple):
    """Physical values of one frame (a ``/can/<segment>/decoded/<MESSAGE>`` message).

    Attributes
    ----------
    segment, message_name : str
        Where and what.
    log_time_ns : int
        Receive time [ns since the epoch]; ``timestamp`` the same in s (float).
    signals : dict
        Signal name -> physical value (DBC units; enums as integers).
    crc_ok : bool or None
        E2E CRC matched (None: message not protected).
    counter_delta : int or None
        Alive-counter step from the previous frame of this message on this
        segment (None: first frame, invalid counter, or not protected).
    """

    segment: str
    message_name: str
    log_time_ns: int
    timestamp: float
    signals: dict
    crc_ok: bool | None
    counter_delta: int | None


@dataclass(frozen=True)
class Attachment:
    """A file attached to the run (DBC, scenario, ...)."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int

    @property
    def text(self) -> str:
        """The data as UTF-8 text (undecodable bytes replaced)."""
        return self.data.decode("utf-8", "replace")


class RunLog:
    """An opened run log; iterate it with :meth:`frames`, :meth:`decoded`, :meth:`timing`.

    Use :func:`read_run` to open one. The file is memory-mapped while the
    object lives (:meth:`close`, or use it as a context manager).

    Attributes
    ----------
    path : Path
    complete : bool
        The file has a valid summary and footer (a clean finish).
    problems : list of str
        What recovery skipped or could not read (empty for a clean file).
    channels : dict of int to ChannelInfo
    metadata : dict of str to dict
        Metadata records by name (``hil.run``, ``hil.summary``, ...).
    attachments : list of Attachment
    library : str
        The writing library (MCAP header).
    """

    def __init__(self, path: Path, fh, buf, size: int, scan: S.Scan, strict: bool) -> None:
        self.path = path
        self._fh, self._buf, self._size = fh, buf, size
        self._strict = strict
        self.complete = scan.complete
        self.problems = list(scan.problems)
        self.library = scan.header_library
        self._schemas = scan.schemas
        self.channels: dict[int, ChannelInfo] = {}
        for ch in scan.channels.values():
            parsed = L.parse_topic(ch.topic)
            kind, seg, msg = parsed if parsed else ("other", "", None)
            sch = scan.schemas.get(ch.schema_id)
            self.channels[ch.id] = ChannelInfo(ch.id, ch.topic, kind, seg, msg, sch.name if sch else "", ch.metadata)
        self._chunks = sorted(scan.chunks, key=lambda c: (c.start_ns, c.offset))
        self._file_chunks = sorted(scan.chunks, key=lambda c: c.offset)
        self._counts = scan.message_counts or {}
        self.metadata: dict[str, dict] = {}
        for name, data in scan.metadata:
            self.metadata.setdefault(name, data)
        self.attachments = [Attachment(a.name, a.media_type, a.data, a.log_time_ns) for a in scan.attachments]

    # ------------------------------------------------------------------ facts
    @property
    def run_info(self) -> dict:
        """The ``hil.run`` metadata (empty dict if missing)."""
        return dict(self.metadata.get(L.RUN_METADATA, {}))

    @property
    def run_summary(self) -> dict | None:
        """The ``hil.summary`` metadata a clean finish writes, else None."""
        s = self.metadata.get(L.SUMMARY_METADATA)
        return dict(s) if s is not None else None

    def logger_status(self) -> dict | None:
        """The logger's last ``/hil/logger`` status (its counters at its last flush), ``None`` if it has none.

        ``{"status", "frames", "dropped", "backlog", "max_backlog", "flushes", "timestamp"}``: in a
        crashed file, what the logger had logged and dropped up to the last chunk it wrote (the
        frames of the last flush interval, which it did not write, are not counted there).
        """
        ids = [c.id for c in self.channels.values() if c.kind == "status"]
        last = None
        if ids:
            for _, _, _, payload in self.messages(ids, order="file"):
                last = payload
        if last is None:
            return None
        try:
            return json.loads(bytes(last))
        except ValueError:
            return None

    @property
    def segments(self) -> list[str]:
        """Segments with a raw channel, in channel order."""
        return [c.segment for c in self._sorted_channels() if c.kind == "raw"]

    @property
    def nodes(self) -> list[str]:
        """Nodes with a timing channel."""
        return [c.segment for c in self._sorted_channels() if c.kind == "timing"]

    def decoded_messages(self, segment: str) -> list[str]:
        """DBC message names with a decoded channel on ``segment``."""
        return [c.message for c in self._sorted_channels() if c.kind == "decoded" and c.segment == segment]

    def topic_counts(self) -> dict[str, int]:
        """Messages per topic (from the statistics, or counted by the recovery scan)."""
        return {c.topic: int(self._counts.get(c.id, 0)) for c in self._sorted_channels()}

    def frame_counts(self) -> dict[str, int]:
        """Raw frames per segment."""
        counts = self.topic_counts()
        return {seg: counts.get(L.raw_topic(seg), 0) for seg in self.segments}

    def attachment(self, media_type: str) -> Attachment | None:
        """The first attachment of a media type (e.g. :data:`~hil.mcaplog.layout.DBC_MEDIA_TYPE`)."""
        return next((a for a in self.attachments if a.media_type == media_type), None)

    @property
    def dbc_text(self) -> str | None:
        """The attached DBC, or None."""
        a = self.attachment(L.DBC_MEDIA_TYPE)
        return a.text if a else None

    @property
    def scenario_text(self) -> str | None:
        """The attached scenario TOML, or None."""
        a = self.attachment(L.SCENARIO_MEDIA_TYPE)
        return a.text if a else None

    def load_dbc(self):
        """The attached DBC as a cantools Database (the one the run was decoded with).

        Raises
        ------
        LogError
            No DBC attached, or it does not load.
        """
        text = self.dbc_text
        if text is None:
            raise LogError(f"{self.path}: no DBC attached")
        import cantools

        from hil.can.codec import e2e_layout

        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=True)
            for m in db.messages:
                e2e_layout(m)
        except Exception as exc:
            raise LogError(f"{self.path}: the attached DBC does not load: {_one_line(exc)}") from None
        return db

    # ------------------------------------------------------------------ iteration
    def _sorted_channels(self) -> list[ChannelInfo]:
        return [self.channels[k] for k in sorted(self.channels)]

    def _channel_ids(self, kind: str, segments: str | Iterable[str] | None,
                     messages: str | Iterable[str] | None = None) -> dict[int, ChannelInfo]:
        segs = {segments} if isinstance(segments, str) else (None if segments is None else set(segments))
        msgs = {messages} if isinstance(messages, str) else (None if messages is None else set(messages))
        known = {c.segment for c in self.channels.values() if c.kind == kind}
        if segs is not None and segs - known:
            what = "node" if kind == "timing" else "segment"
            raise LogError(f"{self.path}: no {what} {', '.join(sorted(segs - known))} in the log "
                           f"(has {', '.join(sorted(known)) or 'none'})")
        return {c.id: c for c in self.channels.values()
                if c.kind == kind and (segs is None or c.segment in segs)
                and (msgs is None or c.message in msgs)}

    def messages(self, channel_ids: Iterable[int] | None = None, *, order: str = "time",
                 start_ns: int | None = None, end_ns: int | None = None) -> Iterator[tuple[int, int, int, bytes]]:
        """Low level: ``(log_time_ns, channel_id, sequence, payload)`` of the chosen channels.

        Parameters
        ----------
        channel_ids : iterable of int, optional
            Channels to read (all if None).
        order : {"time", "file"}
            By log time (stable) or as written.
        start_ns, end_ns : int, optional
            Keep ``start_ns <= log_time < end_ns``.
        """
        if order not in ("time", "file"):
            raise LogError(f"order must be 'time' or 'file', got {order!r}")
        wanted = None if channel_ids is None else set(channel_ids)
        chunks = [c for c in (self._chunks if order == "time" else self._file_chunks)
                  if (wanted is None or c.channels is None or c.channels & wanted)
                  and (start_ns is None or c.end_ns >= start_ns) and (end_ns is None or c.start_ns < end_ns)]
        if order == "file":
            for ref in chunks:
                items = self._chunk(ref, wanted)
                if start_ns is not None or end_ns is not None:
                    items = [m for m in items if (start_ns is None or m[0] >= start_ns)
                             and (end_ns is None or m[0] < end_ns)]
                yield from items
            return
        # Time order over overlapping chunks: chunks by start time; after loading
        # chunk i everything earlier than chunk i+1's start is final.
        key = itemgetter(0)
        pending: list = []
        for i, ref in enumerate(chunks):
            items = list(self._chunk(ref, wanted))
            if start_ns is not None or end_ns is not None:
                items = [m for m in items if (start_ns is None or m[0] >= start_ns) and (end_ns is None or m[0] < end_ns)]
            pending.extend(items)
            pending.sort(key=key)  # stable: ties stay in file order
            limit = chunks[i + 1].start_ns if i + 1 < len(chunks) else None
            if limit is None:
                yield from pending
                pending = []
            else:
                cut = _bisect_left(pending, limit)
                yield from pending[:cut]
                del pending[:cut]
        yield from pending

    def _chunk(self, ref: S.ChunkRef, wanted) -> list:
        try:
            op, cs, ce = S.record_at(self._buf, ref.offset, self._size)
            if op != S.OP_CHUNK:
                raise S.Corrupt("chunk index points at another record")
            _, _, data = S.chunk_payload(self._buf, cs, ce)
            return list(S.chunk_messages(data, wanted))
        except S.Corrupt as exc:
            msg = f"{self.path}: chunk at byte {ref.offset} is damaged ({exc})"
            if self._strict:
                raise LogError(msg) from None
            self.problems.append(msg + "; skipped")
            return []

    def frame_records(self, segment: str | Iterable[str] | None = None, *, order: str = "time",
                      ids: Iterable[int] | None = None) -> Iterator[FrameRecord]:
        """Raw frames with segment, sequence and log time (see :class:`FrameRecord`).

        Parameters
        ----------
        segment : str or iterable of str, optional
            Segments to read (all if None).
        order : {"time", "file"}
        ids : iterable of int, optional
            Keep only these arbitration IDs.
        """
        return self._frames(segment, order, ids, True)

    def frames(self, segment: str | Iterable[str] | None = None, *, order: str = "time",
               ids: Iterable[int] | None = None) -> Iterator[can.Message]:
        """Raw frames as :class:`can.Message` (``timestamp`` = receive time [s], ``channel`` = bus channel).

        Arguments as :meth:`frame_records`.
        """
        return self._frames(segment, order, ids, False)

    def _frames(self, segment, order, ids, records: bool):
        chans = self._channel_ids("raw", segment)
        seg_of = {cid: c.segment for cid, c in chans.items()}
        keep = None if ids is None else set(ids)
        loads, fromhex, Message, Record = _loads, bytes.fromhex, can.Message, FrameRecord
        for log_time, cid, seq, payload in self.messages(chans, order=order):
            try:
                d = loads(payload)
                if keep is not None and d["arbitration_id"] not in keep:
                    continue
                if len(d) == 9:  # classic CAN: the FD flags are absent (positional args: faster)
                    msg = Message(d["timestamp"], d["arbitration_id"], d["is_extended_id"], d["is_remote_frame"],
                                  d["is_error_frame"], d["channel"], d["dlc"], fromhex(d["data"]), False,
                                  d["direction"] == "rx")
                else:
                    msg = Message(
                        timestamp=d["timestamp"], arbitration_id=d["arbitration_id"],
                        is_extended_id=d["is_extended_id"], is_remote_frame=d["is_remote_frame"],
                        is_error_frame=d["is_error_frame"], dlc=d["dlc"], data=fromhex(d["data"]),
                        channel=d["channel"], is_rx=d["direction"] == "rx", is_fd=d.get("is_fd", False),
                        bitrate_switch=d.get("bitrate_switch", False),
                        error_state_indicator=d.get("error_state_indicator", False), check=False,
                    )
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise LogError(f"{self.path}: {chans[cid].topic} message {seq} is not a CanFrame record "
                               f"({_one_line(exc)})") from None
            yield Record(seg_of[cid], seq, log_time, msg) if records else msg

    def decoded(self, segment: str | Iterable[str] | None = None, message: str | Iterable[str] | None = None,
                *, order: str = "time") -> Iterator[DecodedRecord]:
        """Decoded records of the chosen segments and DBC messages (all if None)."""
        chans = self._channel_ids("decoded", segment, message)
        for log_time, cid, seq, payload in self.messages(chans, order=order):
            try:
                d = _loads(payload)
                rec = DecodedRecord(chans[cid].segment, chans[cid].message, log_time, float(d["timestamp"]),
                                    dict(d["signals"]), d.get("crc_ok"), d.get("counter_delta"))
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise LogError(f"{self.path}: {chans[cid].topic} message {seq} is not a decoded record "
                               f"({_one_line(exc)})") from None
            yield rec

    def timing(self, node: str | Iterable[str] | None = None, *, order: str = "time") -> Iterator[TimingBatch]:
        """Timing batches of the chosen nodes (all if None)."""
        chans = self._channel_ids("timing", node)
        for _, cid, seq, payload in self.messages(chans, order=order):
            try:
                yield TimingBatch.from_json(payload)
            except ValueError as exc:
                raise LogError(f"{self.path}: {chans[cid].topic} message {seq}: {_one_line(exc)}") from None

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Release the file (idempotent)."""
        if self._buf is not None:
            try:
                self._buf.close()
            except (BufferError, ValueError):
                pass  # a consumer still holds a view; the GC frees it later
            self._fh.close()
            self._buf = None

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "complete" if self.complete else "recovered"
        return f"RunLog({str(self.path)!r}, {state}, segments={self.segments})"


def _bisect_left(items: list, limit: int) -> int:
    lo, hi = 0, len(items)
    while lo < hi:
        mid = (lo + hi) // 2
        if items[mid][0] < limit:
            lo = mid + 1
        else:
            hi = mid
    return lo


_scan_json = json.JSONDecoder().scan_once


def _loads(payload: bytes):
    """:func:`json.loads` of one record, via the C scanner directly (about 2x faster)."""
    text = payload.decode("utf-8")
    try:
        obj, end = _scan_json(text, 0)
    except StopIteration:
        return json.loads(text)  # leading whitespace, or not JSON: json.loads says why
    if end != len(text):
        return json.loads(text)  # trailing whitespace is fine, trailing garbage raises
    return obj


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]


def read_run(path: str | os.PathLike, *, strict: bool = False) -> RunLog:
    """Open a run log written by ``hil log`` (or any MCAP file).

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.
    strict : bool
        Raise on a damaged chunk or a missing summary instead of recovering.

    Returns
    -------
    RunLog

    Raises
    ------
    LogError
        Missing or unreadable file, not MCAP, damaged header, or (strict) any damage.
    """
    p = Path(path)
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise LogError(f"cannot open {p}: {exc.strerror or exc}") from None
    try:
        size = os.fstat(fh.fileno()).st_size
        if size < 8:
            raise LogError(f"{p}: not an MCAP file ({size} bytes)")
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except LogError:
        fh.close()
        raise
    except (OSError, ValueError) as exc:
        fh.close()
        raise LogError(f"cannot read {p}: {_one_line(exc)}") from None
    try:
        return RunLog(p, fh, buf, size, _scan_file(p, buf, size, strict), strict)
    except BaseException:
        buf.close()
        fh.close()
        raise


def _scan_file(p: Path, buf, size: int, strict: bool) -> S.Scan:
    if bytes(buf[:8]) != S.MAGIC:
        raise LogError(f"{p}: not an MCAP file (bad magic)")
    try:
        op, cs, ce = S.record_at(buf, 8, size)
        if op != S.OP_HEADER:
            raise S.Corrupt("first record is not a header")
        c = S.Cursor(buf, cs, ce)
        profile, library = c.string(), c.string()
    except S.Corrupt as exc:
        raise LogError(f"{p}: MCAP header damaged ({exc})") from None
    scan = S.Scan(header_profile=profile, header_library=library)
    try:
        if S.read_summary(buf, size, scan):
            return scan
        reason = "no summary (the writer did not finish: crash or kill)"
    except S.Corrupt as exc:
        reason = f"summary unreadable ({exc})"
    if strict:
        raise LogError(f"{p}: {reason}")
    scan = S.Scan(header_profile=profile, header_library=library, problems=[reason + "; recovered by a linear scan"])
    S.scan_linear(buf, size, scan)
    if not scan.chunks and not scan.channels and not scan.metadata:
        raise LogError(f"{p}: {reason} and no complete record to recover")
    return scan
