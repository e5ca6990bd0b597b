"""A small, fast MCAP writer (the MCAP format, version 0): the logger's hot path and ``hil recover``'s output.

Why not :class:`mcap.writer.Writer`: it builds a dataclass and serialises it
field by field for every message (two per logged frame), about 10 µs of the
logger's ~30 µs per frame here. This writer appends a message as one packed
header and its bytes to the open chunk (a :class:`bytearray`) and its index
entry to an :class:`array.array`, about 0.5 µs. Records are those of the MCAP
specification (https://mcap.dev/spec): header; schemas and channels written
in the data section as soon as registered (outside chunks, so a file cut
short still has them); chunks (zstd, lz4 or none, with their CRC-32) each
followed by one message index per channel; attachments and metadata between
chunks; at :meth:`McapWriter.finish` the data end, the summary (schemas,
channels, statistics, chunk, attachment and metadata indexes), the summary
offsets and the footer with the summary CRC. The tests read every file with
the ``mcap`` library's indexed and non-indexed readers, CRCs checked.

Each closed chunk goes to the operating system in one ``write`` with its
message indexes, so a process killed between two flushes leaves complete
chunks only.
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from array import array

__all__ = ["MAGIC", "COMPRESSIONS", "McapWriter"]

MAGIC = b"\x89MCAP0\r\n"
#: Chunk compressions.
COMPRESSIONS = ("zstd", "lz4", "none")
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MSG_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATT_INDEX, _OP_STATS = 7, 8, 9, 10, 11
_OP_METADATA, _OP_META_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 12, 13, 14, 15
_MSG = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_REC = struct.Struct("<BQ")
_LITTLE = sys.byteorder == "little"


def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _map(d) -> bytes:
    body = b"".join(_s(str(k)) + _s(str(v)) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _record(op: int, content: bytes) -> bytes:
    return _REC.pack(op, len(content)) + content


class McapWriter:
    """Writes one MCAP file to an open binary file object.

    Parameters
    ----------
    fh
        File opened ``"wb"`` (unbuffered is best: each chunk is one write).
    compression
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    chunk_size
        Uncompressed bytes at which :meth:`add_message` closes the chunk.
    profile, library
        The header's fields.
    """

    def __init__(self, fh, *, compression: str = "zstd", chunk_size: int = 1 << 20, profile: str = "",
                 library: str = "hil") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self._fh = fh
        self.compression = compression
        self.chunk_size = int(chunk_size)
        if compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=3).compress
            self._cname = "zstd"
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
            self._cname = "lz4"
        else:
            self._compress = None
            self._cname = ""
        self._pos = 0
        self._schemas: list[bytes] = []  # summary copies of the records
        #: The Schema and Channel records written, by id (the live feed announces them, :mod:`hil.mcaplog.live`).
        self.schema_records: dict[int, bytes] = {}
        self.channel_records: dict[int, bytes] = {}
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._n_schemas = self._n_channels = 0
        self._n_attachments = self._n_metadata = self._n_chunks = 0
        self._t_min: int | None = None
        self._t_max = 0
        self._new_chunk()
        self.finished = False
        self._write(MAGIC + _record(_OP_HEADER, _s(profile) + _s(library)))

    # -- plumbing -------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = self._fh.write(view)
            if n is None:  # a non-blocking raw file
                n = 0
            view = view[n:]
        self._pos += len(data)

    def _new_chunk(self) -> None:
        self._chunk = bytearray()
        self._index: dict[int, array] = {}
        self._c_min: int | None = None
        self._c_max = 0

    @property
    def tell(self) -> int:
        """Bytes written to the file so far."""
        return self._pos

    @property
    def pending_bytes(self) -> int:
        """Uncompressed bytes of the open chunk."""
        return len(self._chunk)

    # -- records --------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes, schema_id: int | None = None) -> int:
        """Write a schema record now; returns its id (1, 2, ..., or ``schema_id``)."""
        self._n_schemas += 1
        sid = self._n_schemas if schema_id is None else int(schema_id)
        rec = _record(_OP_SCHEMA, struct.pack("<H", sid) + _s(name) + _s(encoding)
                      + struct.pack("<I", len(data)) + bytes(data))
        self._schemas.append(rec)
        self.schema_records[sid] = rec
        self._write(rec)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None,
                         channel_id: int | None = None) -> int:
        """Write a channel record now; returns its id (0, 1, ..., or ``channel_id``)."""
        cid = self._n_channels if channel_id is None else int(channel_id)
        self._n_channels += 1
        rec = _record(_OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _s(topic) + _s(message_encoding)
                      + _map(metadata or {}))
        self._channels.append(rec)
        self.channel_records[cid] = rec
        self._write(rec)
        self._counts[cid] = 0
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """Append a message to the open chunk (closing it at ``chunk_size``)."""
        buf = self._chunk
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = array("Q")
        idx.append(log_time)
        idx.append(len(buf))
        buf += _MSG.pack(_OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        self._counts[channel_id] += 1
        if self._c_min is None or log_time < self._c_min:
            self._c_min = log_time
        if log_time > self._c_max:
            self._c_max = log_time
        if len(buf) >= self.chunk_size:
            self.flush()

    def add_attachment(self, log_time: int, create_time: int, name: str, media_type: str, data: bytes) -> None:
        """Write an attachment record now (between chunks)."""
        body = struct.pack("<QQ", log_time, create_time) + _s(name) + _s(media_type) + struct.pack("<Q", len(data)) \
            + bytes(data)
        rec = _record(_OP_ATTACHMENT, body + struct.pack("<I", zlib.crc32(body)))
        self._attachment_indexes.append(_record(_OP_ATT_INDEX, struct.pack(
            "<QQQQQ", self._pos, len(rec), log_time, create_time, len(data)) + _s(name) + _s(media_type)))
        self._n_attachments += 1
        self._write(rec)

    def add_metadata(self, name: str, data) -> None:
        """Write a metadata record now (between chunks)."""
        rec = _record(_OP_METADATA, _s(name) + _map(data))
        self._metadata_indexes.append(_record(_OP_META_INDEX, struct.pack("<QQ", self._pos, len(rec)) + _s(name)))
        self._n_metadata += 1
        self._write(rec)

    def flush(self) -> bool:
        """Close the open chunk (if it has messages) and write it with its message indexes; returns whether it did."""
        buf = self._chunk
        if not buf:
            return False
        raw = bytes(buf)
        data = self._compress(raw) if self._compress is not None else raw
        t0, t1 = self._c_min, self._c_max
        chunk = _record(_OP_CHUNK, struct.pack("<QQQI", t0, t1, len(raw), zlib.crc32(raw)) + _s(self._cname)
                        + struct.pack("<Q", len(data)) + data)
        chunk_start = self._pos
        offsets, parts = [], [chunk]
        pos = chunk_start + len(chunk)
        for cid in sorted(self._index):
            entries = self._index[cid]
            if not _LITTLE:
                entries = array("Q", entries)
                entries.byteswap()
            body = entries.tobytes()
            rec = _REC.pack(_OP_MSG_INDEX, 2 + 4 + len(body)) + struct.pack("<HI", cid, len(body)) + body
            offsets.append(struct.pack("<HQ", cid, pos))
            parts.append(rec)
            pos += len(rec)
        self._write(b"".join(parts))
        index_map = b"".join(offsets)
        self._chunk_indexes.append(_record(_OP_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, chunk_start, len(chunk))
                                           + struct.pack("<I", len(index_map)) + index_map
                                           + struct.pack("<Q", pos - chunk_start - len(chunk)) + _s(self._cname)
                                           + struct.pack("<QQ", len(data), len(raw))))
        self._n_chunks += 1
        if self._t_min is None or t0 < self._t_min:
            self._t_min = t0
        self._t_max = max(self._t_max, t1)
        self._new_chunk()
        return True

    def finish(self) -> None:
        """Close the last chunk, write the data end, the summary and the footer. Idempotent."""
        if self.finished:
            return
        self.flush()
        self._write(_record(_OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        groups = []
        out = bytearray()

        def group(op: int, records: list[bytes]) -> None:
            if records:
                start = summary_start + len(out)
                for r in records:
                    out.extend(r)
                groups.append(_record(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, start,
                                                                      summary_start + len(out) - start)))

        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(self._counts.items()))
        stats = _record(_OP_STATS, struct.pack(
            "<QHIIIIQQ", sum(self._counts.values()), self._n_schemas, self._n_channels, self._n_attachments,
            self._n_metadata, self._n_chunks, self._t_min or 0, self._t_max) + struct.pack("<I", len(counts)) + counts)
        group(_OP_SCHEMA, self._schemas)
        group(_OP_CHANNEL, self._channels)
        group(_OP_STATS, [stats])
        group(_OP_CHUNK_INDEX, self._chunk_indexes)
        group(_OP_ATT_INDEX, self._attachment_indexes)
        group(_OP_META_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + len(out)
        for g in groups:
            out.extend(g)
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(out))
        self._write(bytes(out) + footer_head + struct.pack("<I", crc) + MAGIC)
        self.finished = True


def open_unbuffered(path: str | os.PathLike):
    """``open(path, "wb", buffering=0)``: every chunk reaches the OS in one write."""
    return open(path, "wb", buffering=0)
