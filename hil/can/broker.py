"""The embedded bus's broker: one :mod:`selectors` loop that admits clients and fans frames out per channel.

What it guarantees (docs/can.md, docs/reliability.md):

* **Admission.** A client joins a channel with a hello (:mod:`hil.can.wire`).
  With a key (the run's secret, :mod:`hil.can.auth`) only a client that
  answers the HMAC challenge joins; without one the broker is open, as
  before, and its ready line says ``auth=open``. A connection that has not
  joined within ``hello_timeout_s`` is closed; at most
  :data:`MAX_PENDING` connections wait for their hello at once.
* **Validation.** Every record is checked (:func:`hil.can.wire.check_record`)
  before it is forwarded; an invalid one is dropped and counted per client and
  reason, and a client with ``max_rejects`` invalid records is cut off. The
  others are unaffected. Any byte stream from a client is read as records, so
  nothing a client sends can stop the broker.
* **CAN semantics.** A frame goes to every *other* client of its channel (the
  sender too only if it asked, ``receive_own``), in one global order.
* **No silent loss.** A client that does not read is disconnected once its
  queue passes ``max_queue_bytes``, and counted.

Counters: :class:`BrokerStats` (``stats()`` of
:class:`~hil.can.server.EmbeddedBusServer`, and the last line the broker
process writes).
"""

from __future__ import annotations

import logging
import os
import secrets
import selectors
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from hil.can import auth
from hil.can import wire as W
from hil.errors import BusError

__all__ = ["BrokerStats", "serve", "DEFAULT_MAX_QUEUE_BYTES", "DEFAULT_MAX_REJECTS", "DEFAULT_HELLO_TIMEOUT_S",
           "MAX_PENDING"]

logger = logging.getLogger(__name__)

DEFAULT_MAX_QUEUE_BYTES = 64 * 1024 * 1024
#: Invalid records after which a client is cut off.
DEFAULT_MAX_REJECTS = 1000
#: Time a connection has to complete its hello [s].
DEFAULT_HELLO_TIMEOUT_S = 5.0
#: Connections waiting for their hello at once; beyond, new ones are closed at once.
MAX_PENDING = 64
#: Clients whose counters :class:`BrokerStats` keeps one by one (the totals count all).
MAX_CLIENT_RECORDS = 256


@dataclass
class BrokerStats:
    """What the broker saw.

    Attributes
    ----------
    frames_in
        Valid records received (and forwarded).
    rejected
        Invalid records by reason (:data:`hil.can.wire.REJECT_REASONS`).
    clients_joined
        Connections that joined a channel.
    auth_failures
        Handshakes refused: wrong or missing proof, or an open hello to a broker with a key.
    hello_failures
        Connections closed before joining: malformed hello, hello timeout, too many pending.
    clients_cut_off
        Clients disconnected after ``max_rejects`` invalid records.
    slow_clients_dropped
        Clients disconnected because they did not read (queue above ``max_queue_bytes``).
    clients
        Per client that sent an invalid record or was refused (at most 256):
        ``{"client", "channel", "frames_in", "rejected": {reason: n}, "why"}``.
    authenticated
        Whether the broker had a key.
    """

    frames_in: int = 0
    rejected: dict = field(default_factory=dict)
    clients_joined: int = 0
    auth_failures: int = 0
    hello_failures: int = 0
    clients_cut_off: int = 0
    slow_clients_dropped: int = 0
    clients: list = field(default_factory=list)
    authenticated: bool = False

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def to_dict(self) -> dict:
        return {"frames_in": self.frames_in, "rejected": dict(self.rejected), "rejected_total": self.rejected_total,
                "clients_joined": self.clients_joined, "auth_failures": self.auth_failures,
                "hello_failures": self.hello_failures, "clients_cut_off": self.clients_cut_off,
                "slow_clients_dropped": self.slow_clients_dropped, "clients": [dict(c) for c in self.clients],
                "authenticated": self.authenticated}


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    name: str
    deadline: float
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    channel: str | None = None
    receive_own: bool = False
    writing: bool = False
    joined: bool = False
    want: str | None = None  # the channel asked for, before the proof
    nonces: tuple = ()
    frames_in: int = 0
    rejected: Counter = field(default_factory=Counter)


class _Broker:
    """The broker's single-threaded event loop."""

    def __init__(self, listener: socket.socket, stop_fd: int, *, key: bytes | None, max_queue_bytes: int,
                 max_rejects: int, hello_timeout_s: float, on_stats: Callable[[dict], None] | None) -> None:
        self.listener = listener
        self.stop_fd = stop_fd
        self.key = auth.derive_key(key, "bus-auth") if key else None
        self.max_queue_bytes = max_queue_bytes
        self.max_rejects = max_rejects
        self.hello_timeout_s = hello_timeout_s
        self.on_stats = on_stats
        self.sel = selectors.DefaultSelector()
        self.channels: dict[str, list[_Client]] = {}
        self.pending: list[_Client] = []
        self.stats = BrokerStats(authenticated=self.key is not None)

    # -- loop -----------------------------------------------------------------------------
    def run(self) -> None:
        self.listener.setblocking(False)
        self.sel.register(self.listener, selectors.EVENT_READ, "accept")
        self.sel.register(self.stop_fd, selectors.EVENT_READ, "stop")
        try:
            while True:
                timeout = None
                if self.pending:
                    timeout = max(0.0, min(c.deadline for c in self.pending) - time.monotonic())
                for key, events in self.sel.select(timeout):
                    what = key.data
                    if what == "accept":
                        self._accept()
                    elif what == "stop":
                        if not self._control():
                            return
                    else:
                        if events & selectors.EVENT_READ:
                            self._read(what)
                        if events & selectors.EVENT_WRITE and what.sock.fileno() >= 0:
                            self._flush(what)
                if self.pending:
                    now = time.monotonic()
                    for c in [c for c in self.pending if c.deadline <= now]:
                        self.stats.hello_failures += 1
                        self._drop(c, "no hello in time")
        finally:
            for key in list(self.sel.get_map().values()):
                if isinstance(key.data, _Client):
                    key.data.sock.close()
            self.sel.close()
            logger.info("embedded bus broker stopped: %s", self.stats.to_dict())
            if self.on_stats is not None:
                self.on_stats(self.stats.to_dict())

    def _control(self) -> bool:
        """Read the stop descriptor: EOF stops; a ``stats`` line reports the counters."""
        try:
            data = os.read(self.stop_fd, 4096)
        except OSError:
            return False
        if not data:
            return False
        if b"stats" in data and self.on_stats is not None:
            self.on_stats(self.stats.to_dict())
        return True

    def _accept(self) -> None:
        try:
            sock, peer = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # e.g. out of descriptors: keep serving the others
            logger.warning("embedded bus broker: accept failed: %s", exc)
            return
        if len(self.pending) >= MAX_PENDING:
            self.stats.hello_failures += 1
            sock.close()
            return
        sock.setblocking(False)
        if sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = _Client(sock=sock, name=str(peer) if peer else f"fd{sock.fileno()}",
                    deadline=time.monotonic() + self.hello_timeout_s)
        self.pending.append(c)
        self.sel.register(sock, selectors.EVENT_READ, c)

    def _note(self, c: _Client, why: str) -> None:
        if len(self.stats.clients) < MAX_CLIENT_RECORDS:
            self.stats.clients.append({"client": c.name, "channel": c.channel or c.want, "frames_in": c.frames_in,
                                       "rejected": dict(c.rejected), "why": why})

    def _drop(self, c: _Client, why: str) -> None:
        logger.info("embedded bus client %s on %s disconnected: %s", c.name, c.channel, why)
        if c.rejected or not c.joined:
            self._note(c, why)
        try:
            self.sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        if c in self.pending:
            self.pending.remove(c)
        if c.channel is not None and c in self.channels.get(c.channel, ()):
            self.channels[c.channel].remove(c)
        c.sock.close()
        c.inbuf.clear()
        c.outbuf.clear()

    def _read(self, c: _Client) -> None:
        try:
            chunk = c.sock.recv(262144)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, str(exc))
            return
        if not chunk:
            if not c.joined:  # gone before joining: after our challenge, it had no (valid) key
                if c.want is not None:
                    self.stats.auth_failures += 1
                else:
                    self.stats.hello_failures += 1
            self._drop(c, "closed by peer" if c.joined else "closed by peer before joining")
            return
        c.inbuf += chunk
        while not c.joined:
            if not self._hello(c):
                return
        self._forward(c)

    # -- admission ------------------------------------------------------------------------
    def _refuse(self, c: _Client, why: str, *, auth_failure: bool) -> bool:
        if auth_failure:  # say why (a client with the wrong key should know); a malformed hello gets no answer
            self.stats.auth_failures += 1
            try:
                c.sock.send(b"DENIED " + why.encode()[:100] + b"\n")
            except OSError:
                pass
        else:
            self.stats.hello_failures += 1
        self._drop(c, why)
        return False

    def _hello(self, c: _Client) -> bool:
        """Handle one handshake line; True when the client has joined or a line is left to read."""
        end = c.inbuf.find(b"\n")
        if end < 0:
            if len(c.inbuf) > 256:
                return self._refuse(c, "no hello", auth_failure=False)
            return False
        parts = bytes(c.inbuf[:end]).decode("ascii", "replace").split()
        del c.inbuf[: end + 1]
        if c.want is not None:  # the answer to our challenge
            nc, nb = c.nonces
            ok = (len(parts) == 2 and parts[0] == "PROOF"
                  and auth.verify(auth.client_proof(self.key, nc, nb, c.want, c.receive_own), parts[1]))
            if not ok:
                return self._refuse(c, "wrong proof", auth_failure=True)
            self._join(c, c.want, b"OK\n")
            return True
        if len(parts) >= 3 and parts[0] in (W.HELLO_V1, W.HELLO_V2) and W.CHANNEL_RE.match(parts[1]):
            channel, own = parts[1], parts[2] == "1"
            if parts[0] == W.HELLO_V1 and len(parts) == 3:
                if self.key is not None:
                    return self._refuse(c, "authentication required (HILCAN2 and the run's key)", auth_failure=True)
                self._join(c, channel, b"OK\n", receive_own=own)
                return True
            if parts[0] == W.HELLO_V2 and len(parts) == 4:
                try:
                    nc = bytes.fromhex(parts[3])
                except ValueError:
                    nc = b""
                if len(nc) == auth.NONCE_BYTES:
                    if self.key is None:
                        self._join(c, channel, b"OPEN\n", receive_own=own)
                        return True
                    nb = secrets.token_bytes(auth.NONCE_BYTES)
                    c.want, c.receive_own, c.nonces = channel, own, (nc, nb)
                    proof = auth.broker_proof(self.key, nc, nb, channel)
                    self._send(c, b"AUTH %s %s\n" % (nb.hex().encode(), proof.hex().encode()))
                    return c.sock.fileno() >= 0
        return self._refuse(c, f"bad hello {parts[:4]!r}"[:100], auth_failure=False)

    def _join(self, c: _Client, channel: str, answer: bytes, *, receive_own: bool | None = None) -> None:
        c.joined = True
        c.channel = channel
        if receive_own is not None:
            c.receive_own = receive_own
        if c in self.pending:
            self.pending.remove(c)
        self.stats.clients_joined += 1
        self.channels.setdefault(channel, []).append(c)
        self._send(c, answer)

    # -- frames ---------------------------------------------------------------------------
    def _forward(self, sender: _Client) -> None:
        buf = sender.inbuf
        n_buf = len(buf)
        hsize = W.HEADER_SIZE
        unpack = W.HEADER.unpack_from
        pos = 0
        pieces: list[tuple[int, int]] = []  # valid (start, end) runs
        run_start = 0
        bad = 0
        cut = False
        while pos + hsize <= n_buf:
            _, arb, flags, dlc, n = unpack(buf, pos)
            size = hsize + n
            if pos + size > n_buf:
                break
            if not (flags == 0 and dlc == n <= 8 and arb <= 0x7FF):
                why = W.check_record(arb, flags, dlc, n)
                if why is not None:
                    if pos > run_start:
                        pieces.append((run_start, pos))
                    run_start = pos + size
                    sender.rejected[why] += 1
                    self.stats.rejected[why] = self.stats.rejected.get(why, 0) + 1
                    bad += 1
                    if sum(sender.rejected.values()) >= self.max_rejects:
                        pos += size
                        cut = True
                        break
            pos += size
        if not cut and pos > run_start:
            pieces.append((run_start, pos))
        if pieces:
            if len(pieces) == 1:
                a, b = pieces[0]
                batch = bytearray(buf[a:b])
            else:
                batch = bytearray().join(buf[a:b] for a, b in pieces)
            del buf[:pos]
            self._stamp_and_send(sender, batch)
        else:
            del buf[:pos]
        if cut:
            self.stats.clients_cut_off += 1
            self._drop(sender, f"cut off after {self.max_rejects} invalid records")

    def _stamp_and_send(self, sender: _Client, batch: bytearray) -> None:
        # Stamp every frame of this read with the broker's receive time.
        now_s = time.time()
        hsize = W.HEADER_SIZE
        pack_ts = W.TIMESTAMP.pack_into
        off, end, k = 0, len(batch), 0
        while off < end:
            pack_ts(batch, off, now_s)
            off += hsize + batch[off + hsize - 1]
            k += 1
        sender.frames_in += k
        self.stats.frames_in += k
        for c in list(self.channels.get(sender.channel, ())):
            if c is sender and not c.receive_own:
                continue
            self._send(c, batch)

    def _send(self, c: _Client, data: bytes | bytearray) -> None:
        if c.outbuf:
            c.outbuf += data
        else:
            try:
                sent = c.sock.send(data)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._drop(c, str(exc))
                return
            if sent < len(data):
                c.outbuf += memoryview(data)[sent:]
        if c.outbuf:
            if len(c.outbuf) > self.max_queue_bytes:
                self.stats.slow_clients_dropped += 1
                self._drop(c, f"receive queue above {self.max_queue_bytes} bytes (not reading)")
                return
            if not c.writing:
                c.writing = True
                self.sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)

    def _flush(self, c: _Client) -> None:
        try:
            sent = c.sock.send(c.outbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, str(exc))
            return
        del c.outbuf[:sent]
        if not c.outbuf and c.writing:
            c.writing = False
            self.sel.modify(c.sock, selectors.EVENT_READ, c)


def _listen(address: str) -> socket.socket:
    family, sockaddr = W.parse_address(address)
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        if family == socket.AF_UNIX:
            if os.path.exists(sockaddr):
                os.unlink(sockaddr)
        else:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(sockaddr)
        if family == socket.AF_UNIX:
            os.chmod(sockaddr, 0o600)
        sock.listen(64)
    except OSError as exc:
        sock.close()
        raise BusError(f"embedded bus broker cannot listen on {address}: {exc}") from exc
    return sock


def bound_address(sock: socket.socket) -> str:
    """The address clients connect to (the port chosen for port 0)."""
    if sock.family == socket.AF_UNIX:
        return "unix:" + sock.getsockname()
    host, port = sock.getsockname()[:2]
    return f"[{host}]:{port}" if sock.family == socket.AF_INET6 else f"{host}:{port}"


def serve(address: str, stop_fd: int, *, key: bytes | None = None, max_queue_bytes: int = DEFAULT_MAX_QUEUE_BYTES,
          max_rejects: int = DEFAULT_MAX_REJECTS, hello_timeout_s: float = DEFAULT_HELLO_TIMEOUT_S,
          on_ready: Callable[[str], None] | None = None, on_stats: Callable[[dict], None] | None = None,
          on_start: Callable[[_Broker], None] | None = None) -> None:
    """Run a broker until ``stop_fd`` reaches EOF (a ``stats`` line on it reports the counters).

    Parameters
    ----------
    address
        Where to listen (see :func:`hil.can.wire.parse_address`); port 0 picks a free port.
    stop_fd
        Descriptor whose EOF stops the broker.
    key
        The run's secret (clients must prove they hold it); ``None``: open.
    max_queue_bytes
        Unread bytes above which a receiving client is disconnected.
    max_rejects
        Invalid records after which a client is cut off.
    hello_timeout_s
        Time a connection has to join [s].
    on_ready
        Called with the bound address once the broker accepts connections.
    on_stats
        Called with :meth:`BrokerStats.to_dict` on a ``stats`` request and when the broker stops.
    """
    listener = _listen(address)
    try:
        broker = _Broker(listener, stop_fd, key=key, max_queue_bytes=max_queue_bytes, max_rejects=max_rejects,
                         hello_timeout_s=hello_timeout_s, on_stats=on_stats)
        if on_start is not None:
            on_start(broker)
        if on_ready is not None:
            on_ready(bound_address(listener))
        broker.run()
    finally:
        listener.close()
        if listener.family == socket.AF_UNIX:
            try:
                os.unlink(W.parse_address(address)[1])
            except OSError:
                pass
