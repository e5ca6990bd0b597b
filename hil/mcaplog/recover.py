"""``hil recover``'s library: a crashed or truncated MCAP -> a valid, indexed MCAP with every complete record.

What a crash leaves (docs/mcap.md): a file with no summary and no footer,
possibly ending inside a record (a chunk, a message index, an attachment) or
inside the summary. :func:`recover` walks the data section from the start,
keeps every complete record — schemas, channels, attachments and metadata
(CRCs checked), the messages of every chunk whose CRC holds, and, from a
chunk cut short, every message that decompresses whole from its prefix
(zstd, lz4 and uncompressed chunks are all read as streams) — and writes them
again with :class:`~hil.mcaplog.mcapfile.McapWriter`: new chunks with message
indexes, the summary (schemas, channels, statistics, chunk, attachment and
metadata indexes) and the footer, so any MCAP reader opens the result through
its index. Message indexes, chunk indexes and the old summary are not copied
(they are rebuilt). A ``hil.recovery`` metadata record says what was kept and
what was not. Like ``mcap recover`` (the MCAP project's CLI), but with the
rig's checks and the salvage of a partial chunk.
"""

from __future__ import annotations

import mmap
import os
from dataclasses import dataclass, field
from pathlib import Path

import hil
from hil.errors import LogError
from hil.mcaplog import _scan as S
from hil.mcaplog.mcapfile import McapWriter, open_unbuffered

__all__ = ["RECOVERY_METADATA", "RecoveryReport", "recover"]

#: Name of the metadata record :func:`recover` adds.
RECOVERY_METADATA = "hil.recovery"


@dataclass
class RecoveryReport:
    """What :func:`recover` kept and left out.

    Attributes
    ----------
    source, output
        The files.
    was_complete
        The source had a valid summary and footer (nothing to recover; rewritten anyway).
    messages, chunks, partial_chunk_messages
        Messages written; whole chunks they came from; messages taken from a chunk cut short.
    schemas, channels, attachments, metadata
        Records kept.
    skipped_chunks
        Damaged chunks left out (CRC or decompression failure).
    orphan_messages
        Messages of a channel never defined (left out).
    bytes_read, bytes_left
        Bytes of the source walked, and those after the last complete record (left out).
    problems
        What was left out, one line each.
    """

    source: str
    output: str
    was_complete: bool = False
    messages: int = 0
    chunks: int = 0
    partial_chunk_messages: int = 0
    schemas: int = 0
    channels: int = 0
    attachments: int = 0
    metadata: int = 0
    skipped_chunks: int = 0
    orphan_messages: int = 0
    bytes_read: int = 0
    bytes_left: int = 0
    problems: list = field(default_factory=list)

    def to_metadata(self) -> dict[str, str]:
        out = {k: str(getattr(self, k)) for k in ("was_complete", "messages", "chunks", "partial_chunk_messages",
                                                  "schemas", "channels", "attachments", "metadata",
                                                  "skipped_chunks", "orphan_messages", "bytes_read", "bytes_left")}
        out["source"] = Path(self.source).name
        out["recovered_by"] = f"hil {hil.__version__}"
        out["problems"] = " | ".join(self.problems)[:4000]
        return out

    def summary_line(self) -> str:
        text = (f"{self.source} -> {self.output}: {self.messages} messages in {self.chunks} whole chunks"
                f"{f' + {self.partial_chunk_messages} from a chunk cut short' if self.partial_chunk_messages else ''}, "
                f"{self.channels} channels, {self.attachments} attachments, {self.metadata} metadata")
        if self.was_complete:
            return text + " (the file was complete)"
        left = []
        if self.bytes_left:
            left.append(f"the last {self.bytes_left} bytes (a record cut short)")
        if self.skipped_chunks:
            left.append(f"{self.skipped_chunks} damaged chunks")
        if self.orphan_messages:
            left.append(f"{self.orphan_messages} messages without a channel")
        return text + ("; left out: " + ", ".join(left) if left else "")


def _partial_payload(buf, start: int, end: int) -> tuple[bytes, str]:
    """The records a chunk cut short still yields: decompress the prefix of its data as a stream."""
    c = S.Cursor(buf, start, end)
    try:
        c.u64(), c.u64(), c.u64(), c.u32()
        compression = c.string()
        c.u64()  # the records' length (past the end of the file)
    except S.Corrupt:  # cut inside the chunk's own header: nothing to take
        return b"", ""
    data = bytes(buf[c.pos : end])
    try:
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data), compression
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(data), compression
        if compression == "":
            return data, compression
    except Exception:  # a stream broken inside: nothing complete to take
        return b"", compression
    return b"", compression


class _Out:
    """The recovered file being written: keeps ids and counts."""

    def __init__(self, path: Path, compression: str, chunk_size: int, report: RecoveryReport) -> None:
        self.path = path
        self.fh = open_unbuffered(path)
        self.compression = compression
        self.chunk_size = chunk_size
        self.report = report
        self.writer: McapWriter | None = None
        self.schemas: set[int] = set()
        self.channels: set[int] = set()

    def start(self, profile: str, library: str) -> None:
        if self.writer is None:
            lib = f"{library}; recovered by hil {hil.__version__}" if library else f"recovered by hil {hil.__version__}"
            self.writer = McapWriter(self.fh, compression=self.compression, chunk_size=self.chunk_size,
                                     profile=profile, library=lib)

    def schema(self, rec: S.SchemaRec) -> None:
        self.start("", "")
        if rec.id not in self.schemas and rec.id != 0:
            self.schemas.add(rec.id)
            self.writer.register_schema(rec.name, rec.encoding, rec.data, schema_id=rec.id)
            self.report.schemas += 1

    def channel(self, rec: S.ChannelRec) -> None:
        self.start("", "")
        if rec.schema_id != 0 and rec.schema_id not in self.schemas:
            # A schema precedes its channels; one not recovered (its record damaged: a flipped id, or cut off)
            # leaves the channel undecodable by any reader, so it is left out and its messages are orphans.
            self.report.problems.append(f"channel {rec.topic} left out: its schema {rec.schema_id} was not recovered")
            return
        if rec.id not in self.channels:
            self.channels.add(rec.id)
            self.writer.register_channel(rec.topic, rec.encoding, rec.schema_id, rec.metadata, channel_id=rec.id)
            self.report.channels += 1

    def records(self, data: bytes, *, partial: bool) -> int:
        """Write the schemas, channels and messages of decompressed chunk records; returns the messages."""
        pos, end, n = 0, len(data), 0
        unpack_rec, unpack_msg = S._REC.unpack_from, S._MSG.unpack_from
        while pos + 9 <= end:
            op, size = unpack_rec(data, pos)
            start = pos + 9
            if size > end - start:
                break  # the cut: this record is not complete
            pos = start + size
            try:
                if op == S.OP_MESSAGE:
                    if size < 22:
                        raise S.Corrupt("message record too short")
                    cid, seq, log_time, pub = unpack_msg(data, start)
                    if cid not in self.channels:
                        self.report.orphan_messages += 1
                        continue
                    self.writer.add_message(cid, log_time, data[start + 22 : pos], pub, seq)
                    n += 1
                elif op == S.OP_SCHEMA:
                    self.schema(S.parse_schema(S.Cursor(data, start, pos)))
                elif op == S.OP_CHANNEL:
                    self.channel(S.parse_channel(S.Cursor(data, start, pos)))
            except S.Corrupt as exc:
                self.report.problems.append(f"damaged record in a {'partial ' if partial else ''}chunk: {exc}")
        return n


def recover(source: str | os.PathLike, output: str | os.PathLike, *, compression: str | None = None,
            chunk_size: int = 1 << 20) -> RecoveryReport:
    """Rewrite ``source`` (crashed, truncated or whole) as a valid indexed MCAP at ``output``.

    Parameters
    ----------
    source, output
        Input and output files (must differ; ``output`` is created or truncated).
    compression
        Chunk compression of the output; ``None``: that of the source's first chunk (else zstd).
    chunk_size
        Uncompressed chunk size of the output [bytes].

    Raises
    ------
    LogError
        Missing or unreadable source, not an MCAP file, output not writable (one line).
    """
    src, dst = Path(source), Path(output)
    try:
        if dst.exists() and os.path.samefile(src, dst):
            raise LogError(f"{dst}: the output must not be the input")
        fh = open(src, "rb")
    except OSError as exc:
        raise LogError(f"{src}: {exc.strerror or exc}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            head = bytes(buf[:8])
            if head != S.MAGIC[: len(head)] or (size < 8 and not S.MAGIC.startswith(head)):
                raise LogError(f"{src}: not an MCAP file (no MCAP magic)")
            report = RecoveryReport(source=str(src), output=str(dst))
            probe = S.Scan()
            try:
                report.was_complete = S.read_summary(buf, size, probe)
            except S.Corrupt:
                report.was_complete = False
            comp = compression if compression is not None else _first_compression(buf, size)
            try:
                out = _Out(dst, comp, chunk_size, report)
            except OSError as exc:
                raise LogError(f"{dst}: {exc.strerror or exc}") from None
            try:
                _walk(buf, size, out, report)
                out.start("", "")
                out.writer.add_metadata(RECOVERY_METADATA, report.to_metadata())
                out.writer.finish()
            finally:
                out.fh.close()
        finally:
            if size:
                buf.close()
    return report


def _first_compression(buf, size: int) -> str:
    pos = 8
    while pos + 9 <= size:
        op, n = S._REC.unpack_from(buf, pos)
        if op == S.OP_CHUNK and pos + 9 + 32 <= size:
            c = S.Cursor(buf, pos + 9 + 28, min(size, pos + 9 + n))
            try:
                name = c.string()
            except S.Corrupt:
                break
            return {"": "none", "zstd": "zstd", "lz4": "lz4"}.get(name, "zstd")
        if n > size:
            break
        pos += 9 + n
    return "zstd"


def _walk(buf, size: int, out: _Out, report: RecoveryReport) -> None:
    pos = 8 if size >= 8 else size
    if size < 8:
        report.problems.append(f"the file ends inside the magic ({size} bytes)")
    while pos < size:
        if pos + 9 > size:
            report.problems.append(f"the file ends inside a record header at byte {pos}")
            break
        op, n = S._REC.unpack_from(buf, pos)
        cs, ce = pos + 9, pos + 9 + n
        if n > size - cs:  # the record is cut short
            if op == S.OP_CHUNK and out.writer is not None:
                data, _ = _partial_payload(buf, cs, size)
                k = out.records(data, partial=True)
                report.partial_chunk_messages += k
                report.messages += k
            report.problems.append(f"the file ends inside a record (opcode 0x{op:02x}) at byte {pos}; "
                                   f"{size - pos} bytes left out")
            report.bytes_left = size - pos
            break
        try:
            if op == S.OP_HEADER:
                c = S.Cursor(buf, cs, ce)
                out.start(c.string(), c.string())
            elif op == S.OP_CHUNK:
                out.start("", "")
                _, _, data = S.chunk_payload(buf, cs, ce)
                report.messages += out.records(data, partial=False)
                report.chunks += 1
            elif op == S.OP_SCHEMA:
                out.schema(S.parse_schema(S.Cursor(buf, cs, ce)))
            elif op == S.OP_CHANNEL:
                out.channel(S.parse_channel(S.Cursor(buf, cs, ce)))
            elif op == S.OP_MESSAGE:  # a message outside chunks (other writers)
                out.start("", "")
                report.messages += out.records(bytes(buf[pos:ce]), partial=False)
            elif op == S.OP_ATTACHMENT:
                a = S.parse_attachment(S.Cursor(buf, cs, ce))
                out.start("", "")
                out.writer.add_attachment(a.log_time_ns, a.create_time_ns, a.name, a.media_type, a.data)
                report.attachments += 1
            elif op == S.OP_METADATA:
                name, data = S.parse_metadata(S.Cursor(buf, cs, ce))
                out.start("", "")
                out.writer.add_metadata(name, data)
                report.metadata += 1
            elif op in (S.OP_DATA_END, S.OP_FOOTER):
                pos = ce
                break  # the summary (if any) is rebuilt, not copied
        except S.Corrupt as exc:
            if op == S.OP_CHUNK:
                report.skipped_chunks += 1
            report.problems.append(f"damaged record (opcode 0x{op:02x}) at byte {pos}: {exc}; left out")
        pos = ce
    report.bytes_read = min(pos, size)

