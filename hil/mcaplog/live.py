"""The logger's live feed: what ``hil log`` writes, mirrored as MCAP records in datagrams to ``hil live``.

``hil run --live`` shows the run in Foxglove while it runs. The logger
already receives and encodes every frame, so it is the source; but a
WebSocket server must never be able to cost the log a frame or the rig a
deadline, so it runs in a process of its own (``hil live``, at normal
priority, :mod:`hil.run.live`), fed by the logger through a loopback datagram
socket, like the nodes' timing (:mod:`hil.mcaplog.timing`): a send never
blocks the logger (non-blocking socket; a full buffer or a missing peer is
counted in :attr:`LiveFeed.send_errors`, never raised), no connection state
survives a crash of either side, and the logger needs neither the Foxglove
SDK nor its threads.

Datagram format (``MAGIC`` + kind byte + body; the body is MCAP records, the
format of the file itself, https://mcap.dev/spec):

``D``
    Definitions: the log's Schema and Channel records (every channel but the
    raw frames). Sent when the feed opens, when a channel is added, and at
    every flush of the log (about once a second), so a server started or
    restarted late learns them.
``M``
    Messages: MCAP Message records (channel id, sequence, log time, publish
    time, data), as written to the file, batched per logger tick (5 ms) and
    at most :data:`MAX_DATAGRAM` bytes each.
``E``
    The log is finished.

What is mirrored: every channel of the file except ``/can/<segment>/raw``
(the decoded signals, the ``foxglove.*`` scene, the logger status and the
nodes' timing): the same topics and schemas as the file, so one Foxglove
layout serves the live run and the recording.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

from hil.errors import ConfigError

__all__ = ["MAGIC", "MAX_DATAGRAM", "LiveFeed", "FeedReceiver", "FeedSchema", "FeedChannel", "FeedMessage"]

MAGIC = b"HLF1"
#: Largest datagram the feed sends [bytes] (below the 64 kB UDP limit; a larger single record goes alone).
MAX_DATAGRAM = 60_000
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<BQHIQQ")  # opcode 5, record length, channel, sequence, log time, publish time
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 3, 4, 5


def _open_dgram(address: str) -> tuple[socket.socket, object]:
    from hil.can.wire import parse_address

    try:
        family, sockaddr = parse_address(address)
    except ConfigError as exc:
        raise ConfigError(f"live feed address {address!r}: {str(exc).replace('embedded bus ', '')}") from None
    return socket.socket(family, socket.SOCK_DGRAM), sockaddr


class LiveFeed:
    """The logger's end: sends definitions and batched message records; never blocks, never raises on I/O.

    Parameters
    ----------
    address : str
        ``hil live``'s feed address (``127.0.0.1:PORT`` or ``unix:PATH``, from its ``ready`` line).

    Attributes
    ----------
    datagrams_sent, send_errors, messages_sent, messages_dropped : int
        Counters (a datagram that could not be sent drops its messages, counted).
    """

    def __init__(self, address: str) -> None:
        self.address = address
        sock, self._sockaddr = _open_dgram(address)
        sock.setblocking(False)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        except OSError:
            pass
        self._sock: socket.socket | None = sock
        self._pending: list[bytes] = []
        self._size = 0
        self._definitions: list[bytes] = []
        self.datagrams_sent = self.send_errors = self.messages_sent = self.messages_dropped = 0

    # ------------------------------------------------------------------ the logger's side
    def define(self, records: list[bytes]) -> None:
        """Set the Schema and Channel records to announce (MCAP records) and announce them now."""
        self._definitions = list(records)
        self.announce()

    def announce(self) -> None:
        """Send the definitions again (called at every flush of the log)."""
        batch, size = [], 0
        for rec in self._definitions:
            if batch and size + len(rec) > MAX_DATAGRAM:
                self._send(b"D", batch, 0)
                batch, size = [], 0
            batch.append(rec)
            size += len(rec)
        if batch:
            self._send(b"D", batch, 0)

    def add(self, channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
        """Queue one message (sent by :meth:`flush`, or now when the batch is full)."""
        rec = _MSG.pack(_OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, log_time) + data
        if self._size + len(rec) > MAX_DATAGRAM and self._pending:
            self.flush()
        self._pending.append(rec)
        self._size += len(rec)

    def flush(self) -> None:
        """Send the queued messages as one datagram."""
        if self._pending:
            pending, self._pending, self._size = self._pending, [], 0
            self._send(b"M", pending, len(pending))

    def end(self) -> None:
        """Send what is queued and the end marker; close the socket."""
        self.flush()
        self._send(b"E", [], 0)
        self.close()

    def _send(self, kind: bytes, records: list[bytes], n_messages: int) -> None:
        if self._sock is None:
            return
        data = MAGIC + kind + b"".join(records)
        try:
            self._sock.sendto(data, self._sockaddr)
        except OSError:  # a full buffer, no server (yet), ...: counted, never raised; the log goes on
            self.send_errors += 1
            self.messages_dropped += n_messages
            return
        self.datagrams_sent += 1
        self.messages_sent += n_messages

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def stats(self) -> dict[str, int]:
        """The counters as a dict (for the logger's ``--stats-out`` and its summary)."""
        return {"datagrams_sent": self.datagrams_sent, "send_errors": self.send_errors,
                "messages_sent": self.messages_sent, "messages_dropped": self.messages_dropped}


# ---------------------------------------------------------------------- the server's side


@dataclass(frozen=True)
class FeedSchema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class FeedChannel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FeedMessage:
    channel_id: int
    sequence: int
    log_time: int
    data: bytes


def parse_datagram(data: bytes) -> tuple[str, list]:
    """``(kind, records)`` of one feed datagram: ``"D"`` -> schemas and channels, ``"M"`` -> messages, ``"E"``.

    Raises
    ------
    ValueError
        Not a feed datagram, or a record runs past its end.
    """
    from hil.mcaplog._scan import Corrupt, Cursor, parse_channel, parse_schema

    if len(data) < len(MAGIC) + 1 or not data.startswith(MAGIC):
        raise ValueError("not a hil live-feed datagram")
    kind = chr(data[len(MAGIC)])
    if kind not in "DME":
        raise ValueError(f"unknown live-feed datagram kind {kind!r}")
    out: list = []
    pos, end = len(MAGIC) + 1, len(data)
    try:
        while pos < end:
            if pos + _REC.size > end:
                raise ValueError("live-feed record header cut short")
            op, length = _REC.unpack_from(data, pos)
            body, pos = pos + _REC.size, pos + _REC.size + length
            if pos > end:
                raise ValueError("live-feed record runs past the datagram")
            if op == _OP_MESSAGE and kind == "M":
                if length < 22:
                    raise ValueError("live-feed message record shorter than its header")
                cid, seq, log_time, _ = struct.unpack_from("<HIQQ", data, body)
                out.append(FeedMessage(cid, seq, log_time, data[body + 22:pos]))
            elif op == _OP_SCHEMA and kind == "D":
                s = parse_schema(Cursor(data, body, pos))
                out.append(FeedSchema(s.id, s.name, s.encoding, bytes(s.data)))
            elif op == _OP_CHANNEL and kind == "D":
                c = parse_channel(Cursor(data, body, pos))
                out.append(FeedChannel(c.id, c.schema_id, c.topic, c.encoding, dict(c.metadata)))
            else:
                raise ValueError(f"record opcode {op} in a {kind!r} datagram")
    except (Corrupt, struct.error) as exc:
        raise ValueError(f"malformed live-feed record: {exc}") from None
    return kind, out


class FeedReceiver:
    """``hil live``'s end: a datagram socket bound on loopback, yielding parsed datagrams.

    Parameters
    ----------
    address : str
        ``127.0.0.1:0`` (a free port, default), ``127.0.0.1:PORT`` or ``unix:PATH``.
    rcvbuf_bytes : int
        Receive buffer asked of the kernel.

    Attributes
    ----------
    address : str
        The bound address (for ``hil log --live-to``).
    malformed : int
        Datagrams that were not valid feed datagrams.
    """

    def __init__(self, address: str = "127.0.0.1:0", *, rcvbuf_bytes: int = 8 << 20) -> None:
        from hil.mcaplog.dgram import bind_dgram

        sock, sockaddr = _open_dgram(address)
        self._unix_path, self.address = bind_dgram(sock, sockaddr, rcvbuf_bytes=rcvbuf_bytes, what="live feed",
                                                   address=address)
        self._sock = sock
        self.malformed = 0
        self.datagrams = 0

    def receive(self, timeout_s: float) -> Iterator[tuple[str, list]]:
        """Every datagram that arrives within ``timeout_s`` (and those already waiting), parsed."""
        sock = self._sock
        sock.settimeout(timeout_s)
        while True:
            try:
                data = sock.recv(1 << 17)
            except (TimeoutError, BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.settimeout(0.0)  # take what else is waiting, then return
            self.datagrams += 1
            try:
                yield parse_datagram(data)
            except ValueError:
                self.malformed += 1

    def close(self) -> None:
        """Close (and for a Unix socket, remove) the socket. Idempotent."""
        from hil.mcaplog.dgram import close_dgram

        close_dgram(self._sock, self._unix_path)
        self._sock = None
