"""The embedded bus: a CAN-bus emulation across processes for machines without SocketCAN.

A small broker (:mod:`hil.can.broker`, started with
:class:`~hil.can.server.EmbeddedBusServer`) listens on a loopback address
(TCP on 127.0.0.1 by default, or a Unix-domain socket). Each node connects
with :class:`EmbeddedBus`, a python-can :class:`can.BusABC`, naming a
*channel* (``vcan0``, ``vcan1``, ...): every channel is an independent
segment. Like a CAN bus, every frame a node sends on a channel goes to every
other node on that channel (to the sender too with
``receive_own_messages=True``), in one global order that all receivers see
alike; the broker stamps each frame with its receive time
(``time.time()``, s), which becomes the :attr:`can.Message.timestamp`.

Modules by job: :mod:`hil.can.wire` (record format, validity rule, hello
lines, addresses), :mod:`hil.can.auth` (the run's secret, the handshake),
:mod:`hil.can.broker` (the broker's loop), :mod:`hil.can.server`
(:class:`EmbeddedBusServer`), :mod:`hil.can.broker_cli` (the broker process),
and this module, the client. ``EmbeddedBusServer``, ``parse_address`` and
``serve`` stay importable from here.

Loss: none. TCP (or the Unix socket) is reliable and the broker queues what
a slow receiver has not read yet; a receiver whose queue exceeds
``max_queue_bytes`` is disconnected and counted. Invalid records never reach
a client (the broker drops and counts them; this client drops and counts any
it would receive, :attr:`EmbeddedBus.rx_invalid`). When the broker goes away,
every call raises one :class:`EmbeddedBusError` (a :class:`hil.errors.BusError`
and a :class:`can.CanOperationError`) with a one-line message.

Run a broker by hand with ``python -m hil.can.embedded --address 127.0.0.1:54701``.
"""

from __future__ import annotations

import os
import secrets
import select
import socket
import sys
import threading
import time
from collections import Counter

import can

from hil.can import auth
from hil.can import wire as W
from hil.can.broker import serve
from hil.can.server import EmbeddedBusServer
from hil.can.wire import parse_address
from hil.errors import BusError, ConfigError

__all__ = ["EmbeddedBusServer", "EmbeddedBus", "EmbeddedBusError", "parse_address", "serve"]

_HEADER = W.HEADER
_CHANNEL_RE = W.CHANNEL_RE


class EmbeddedBusError(BusError, can.CanOperationError):
    """The embedded bus cannot be used: broker gone, connection lost, an invalid frame to send."""


class EmbeddedBus(can.BusABC):
    """A python-can bus on one channel of an embedded-bus broker.

    Parameters
    ----------
    channel
        Segment name, e.g. ``"vcan0"``.
    address
        Broker address (``EmbeddedBusServer.address``), e.g. ``"127.0.0.1:54701"``.
    receive_own_messages
        Also receive the frames this bus sends (as SocketCAN's option).
    connect_timeout_s
        How long to wait for the broker to accept and acknowledge.
    key, key_file
        The run's secret or a key file with it (:mod:`hil.can.auth`); neither:
        ``HIL_BUS_KEY_FILE`` / ``HIL_BUS_KEY_FD`` if set, else none. With a
        secret the client joins only a broker that proves it holds it too.

    Raises
    ------
    BusError
        If the broker cannot be reached, refuses the client, or fails the
        handshake; ConfigError for a bad channel or key file.
    """

    def __init__(self, channel: str = "vcan0", address: str | None = None, *,
                 receive_own_messages: bool = False, connect_timeout_s: float = 5.0, key: bytes | None = None,
                 key_file: str | os.PathLike | None = None, **kwargs) -> None:
        if address is None:
            raise BusError("embedded bus needs the broker address (EmbeddedBusServer.address)")
        channel = str(channel)
        if not _CHANNEL_RE.match(channel):
            raise ConfigError(f"embedded bus channel {channel!r} must match {_CHANNEL_RE.pattern}")
        secret = key if key is not None else auth.load_secret(key_file)
        family, sockaddr = parse_address(address)
        sock = socket.socket(family, socket.SOCK_STREAM)
        self._rx = bytearray()
        try:
            sock.settimeout(connect_timeout_s)
            sock.connect(sockaddr)
            if family != socket.AF_UNIX:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._handshake(sock, channel, bool(receive_own_messages), secret or None)
            sock.settimeout(None)
        except OSError as exc:
            sock.close()
            raise BusError(f"cannot join embedded bus {channel} at {address}: {exc}") from exc
        except BusError as exc:
            sock.close()
            raise BusError(f"cannot join embedded bus {channel} at {address}: {exc}") from None
        self._sock = sock
        self._send_lock = threading.Lock()
        self.address = address
        self.channel = channel
        self.authenticated = bool(secret)
        self.channel_info = f"embedded bus {channel} at {address}"
        #: Records received that are not valid CAN frames, by reason (dropped, never returned).
        self.rx_invalid: Counter = Counter()
        super().__init__(channel=channel, **kwargs)

    def _line(self, sock: socket.socket) -> str:
        """One handshake line; bytes after it (the first frames) stay in the receive buffer."""
        while b"\n" not in self._rx:
            if len(self._rx) > 512:
                raise BusError("broker sent no handshake line")
            part = sock.recv(4096)
            if not part:
                raise BusError("broker closed the connection during the handshake")
            self._rx += part
        end = self._rx.index(b"\n")
        line = bytes(self._rx[:end]).decode("ascii", "replace")
        del self._rx[: end + 1]
        return line

    def _handshake(self, sock: socket.socket, channel: str, own: bool, secret: bytes | None) -> None:
        nc = secrets.token_bytes(auth.NONCE_BYTES)
        sock.sendall(b"%s %s %d %s\n" % (W.HELLO_V2.encode(), channel.encode(), int(own), nc.hex().encode()))
        parts = self._line(sock).split()
        if parts == ["OPEN"]:
            if secret is not None:
                raise BusError("the broker is open (no key) but this client has the run's key: refusing it "
                               "(another process may be posing as the rig's broker)")
            return
        if len(parts) == 3 and parts[0] == "AUTH":
            if secret is None:
                raise BusError(f"the broker requires the run's key (set {auth.KEY_FILE_ENV} or give key_file=)")
            key = auth.derive_key(secret, "bus-auth")
            try:
                nb = bytes.fromhex(parts[1])
            except ValueError:
                nb = b""
            if len(nb) != auth.NONCE_BYTES or not auth.verify(auth.broker_proof(key, nc, nb, channel), parts[2]):
                raise BusError("the broker failed to prove it holds the run's key")
            sock.sendall(b"PROOF %s\n" % auth.client_proof(key, nc, nb, channel, own).hex().encode())
            answer = self._line(sock)
            if answer != "OK":
                raise BusError(f"broker refused the client: {answer[:100]}")
            return
        raise BusError(f"broker answered {' '.join(parts)[:100]!r}")

    # -- sending --------------------------------------------------------------------------
    def _record(self, msg: can.Message) -> bytes:
        data = bytes(msg.data or b"")
        flags = W.pack_flags(msg)
        dlc = msg.dlc & 0xFF
        why = W.check_record(msg.arbitration_id, flags, dlc, len(data))
        if why is not None:
            raise EmbeddedBusError(f"embedded bus {self.channel}: not a valid CAN frame ({why}): {msg}")
        return _HEADER.pack(0.0, msg.arbitration_id, flags, dlc, len(data)) + data

    def _write(self, data: bytes) -> None:
        try:
            with self._send_lock:
                self._sock.sendall(data)
        except OSError as exc:
            raise EmbeddedBusError(f"embedded bus {self.channel}: broker connection lost: {exc}") from None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame to the other nodes on the channel.

        Blocks while the broker's socket buffer is full (back-pressure
        instead of loss); ``timeout`` is accepted for API compatibility.

        Raises
        ------
        EmbeddedBusError
            If the frame is not a valid CAN frame (:func:`hil.can.wire.check_record`)
            or the connection to the broker is gone.
        """
        self._write(self._record(msg))

    def send_many(self, msgs) -> None:
        """Send several frames with one write (in order; one broker read instead of one per frame).

        A node sending its frames of a step together saves a system call and
        a broker wake-up per frame (about 35 us each here). Same semantics
        and errors as :meth:`send`.
        """
        records = [self._record(m) for m in msgs]
        if records:
            self._write(b"".join(records))

    # -- receiving ------------------------------------------------------------------------
    def _pop(self) -> can.Message | None:
        buf = self._rx
        hsize = _HEADER.size
        while len(buf) >= hsize:
            ts, arb, flags, dlc, n = _HEADER.unpack_from(buf, 0)
            if len(buf) < hsize + n:
                return None
            data = bytes(buf[hsize : hsize + n])
            del buf[: hsize + n]
            why = W.check_record(arb, flags, dlc, n)
            if why is not None:
                self.rx_invalid[why] += 1
                continue
            return can.Message(
                timestamp=ts,
                arbitration_id=arb,
                is_extended_id=bool(flags & W.F_EXT),
                is_remote_frame=bool(flags & W.F_RTR),
                is_error_frame=bool(flags & W.F_ERR),
                is_fd=bool(flags & W.F_FD),
                bitrate_switch=bool(flags & W.F_BRS),
                error_state_indicator=bool(flags & W.F_ESI),
                dlc=dlc,
                data=data,
                channel=self.channel,
                is_rx=True,
                check=False,
            )
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._pop()
        if msg is not None:
            return msg, False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._sock], [], [], wait)
            except (OSError, ValueError):
                raise EmbeddedBusError(f"embedded bus {self.channel} is closed") from None
            if ready:
                try:
                    chunk = self._sock.recv(262144)
                except OSError as exc:
                    raise EmbeddedBusError(f"embedded bus {self.channel}: broker connection lost: {exc}") from None
                if not chunk:
                    raise EmbeddedBusError(f"embedded bus {self.channel}: the broker closed the connection "
                                           "(broker stopped or died)")
                self._rx += chunk
                msg = self._pop()
                if msg is not None:
                    return msg, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def wait_fileno(self) -> int:
        """The connection's descriptor, to ``select`` on once ``recv(timeout=0)`` has returned None.

        Not :meth:`fileno`: frames are buffered here, so a reader that takes
        one frame per readiness (python-can's asyncio ``Notifier``) would miss
        buffered ones. After a drain to None no complete frame is buffered, and
        the next one makes the descriptor readable (the gateway's wait).
        """
        return self._sock.fileno()

    def shutdown(self) -> None:
        """Leave the bus (close the connection to the broker)."""
        if self._is_shutdown:
            return
        try:
            self._sock.close()
        finally:
            super().shutdown()


if __name__ == "__main__":
    from hil.can.broker_cli import main

    sys.exit(main())
