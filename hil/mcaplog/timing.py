"""Per-cycle timing of the rig's real-time nodes, from their loops to the log.

How timing reaches the MCAP
---------------------------
A node (plant, ECU, gateway) owns a :class:`~hil.rt.loop.PeriodicLoop`,
whose :class:`~hil.rt.stats.CycleRecorder` keeps each cycle's slot, wake
latency and compute time. Every ~100 ms the node calls
:meth:`TimingSink.publish_loop`, which sends the cycles recorded since the
last call as one :class:`TimingBatch` JSON datagram to the logger's
:class:`TimingReceiver` (UDP on 127.0.0.1, or a Unix datagram socket). The
logger writes each batch to ``/timing/<node>``
(:meth:`hil.mcaplog.writer.RunLogWriter.write_timing`).

Why datagrams on loopback: a send never blocks the node's real-time loop
(the socket is non-blocking; a full buffer or a missing logger is counted,
never raised), a datagram arrives whole or not at all, no connection state
survives a crash of either side, and every process of the rig, in this host
or in the SocketCAN VM, has loopback. Lost datagrams show as gaps in the
batch sequence number ``seq`` (counted by the receiver).

In one process (lockstep, tests) call ``RunLogWriter.write_timing`` directly.

Usage in a node::

    sink = TimingSink("plant", address)      # address from hil log's "ready" line
    for k, t_s in loop.cycles(stop_event=stop):
        step(k, t_s)
        if k % 100 == 0:
            sink.publish_loop(loop)
    sink.publish_loop(loop)                  # the rest
    sink.close()
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError
from hil.mcaplog.dgram import bind_dgram, close_dgram

__all__ = ["TIMING_ADDRESS_ENV", "MAX_BATCH_CYCLES", "TimingBatch", "TimingSink", "TimingReceiver"]

#: Environment variable a :class:`TimingSink` reads when given no address.
TIMING_ADDRESS_ENV = "HIL_TIMING_ADDRESS"
#: Most cycles one datagram carries (about 25 kB of JSON, below the 64 kB UDP limit).
MAX_BATCH_CYCLES = 1024

_NS_PER_S = 1e9


@dataclass(frozen=True)
class TimingBatch:
    """Consecutive cycles of one node's loop (the ``hil.TimingBatch`` record).

    Attributes
    ----------
    node : str
        Node name.
    t_ns : int
        Release time of the first cycle [ns since the Unix epoch].
    period_ns : int
        Scheduled period [ns].
    slot, wake_latency_ns, compute_ns : list of int
        Per cycle: schedule slot ``k``, wake latency [ns], compute time [ns].
    dropped_cycles : int
        Cycles before this batch that the sender could no longer deliver.
    seq : int
        Batch number of this sender (0, 1, ...); a gap means lost datagrams.
    """

    node: str
    t_ns: int
    period_ns: int
    slot: list
    wake_latency_ns: list
    compute_ns: list
    dropped_cycles: int = 0
    seq: int = 0

    @property
    def cycles(self) -> int:
        """Number of cycles in the batch."""
        return len(self.slot)

    @property
    def deadline_misses(self) -> int:
        """Cycles that ended after the next release (latency + compute > period)."""
        p = self.period_ns
        return sum(1 for a, b in zip(self.wake_latency_ns, self.compute_ns) if a + b > p)

    def release_ns(self, i: int) -> int:
        """Release time of cycle ``i`` [ns since the epoch]."""
        return self.t_ns + (self.slot[i] - self.slot[0]) * self.period_ns

    def to_dict(self) -> dict[str, Any]:
        """The JSON record (see :func:`hil.mcaplog.layout.timing_schema`)."""
        lat, comp = self.wake_latency_ns, self.compute_ns
        d = {
            "node": self.node,
            "t_ns": self.t_ns,
            "period_ns": self.period_ns,
            "seq": self.seq,
            "slot": list(self.slot),
            "wake_latency_ns": list(lat),
            "compute_ns": list(comp),
            "cycles": self.cycles,
            "deadline_misses": self.deadline_misses,
            "dropped_cycles": self.dropped_cycles,
        }
        if lat:
            d["wake_latency_max_s"] = max(lat) / _NS_PER_S
            d["compute_max_s"] = max(comp) / _NS_PER_S
        return d

    def to_json(self) -> bytes:
        """Compact UTF-8 JSON of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), separators=(",", ":")).encode()

    @classmethod
    def from_dict(cls, d: Any) -> "TimingBatch":
        """Build from a decoded record; raises ``ValueError`` if it is malformed."""
        if not isinstance(d, dict):
            raise ValueError("timing record is not a JSON object")
        node = d.get("node")
        if not isinstance(node, str) or not node:
            raise ValueError("timing record has no node name")
        ints = {}
        for key in ("t_ns", "period_ns"):
            v = d.get(key)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"timing record {key} is not an integer")
            ints[key] = v
        if ints["period_ns"] < 1:
            raise ValueError("timing record period_ns < 1")
        cols = []
        for key in ("slot", "wake_latency_ns", "compute_ns"):
            v = d.get(key)
            if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise ValueError(f"timing record {key} is not a list of integers")
            cols.append(v)
        if not len(cols[0]) == len(cols[1]) == len(cols[2]):
            raise ValueError("timing record columns differ in length")
        extra = {}
        for key in ("dropped_cycles", "seq"):
            v = d.get(key, 0)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"timing record {key} is not an integer >= 0")
            extra[key] = v
        return cls(node, ints["t_ns"], ints["period_ns"], cols[0], cols[1], cols[2], **extra)

    @classmethod
    def from_json(cls, data: bytes) -> "TimingBatch":
        """Parse :meth:`to_json` output; raises ``ValueError`` if malformed."""
        try:
            d = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"timing record is not JSON: {exc}") from None
        return cls.from_dict(d)


def _open_dgram(address: str) -> tuple[socket.socket, Any]:
    # Same address syntax and loopback-only rule as the embedded bus.
    from hil.can.embedded import parse_address

    family, sockaddr = parse_address(address)
    return socket.socket(family, socket.SOCK_DGRAM), sockaddr


class TimingSink:
    """Sends one node's loop timing to the logger; never blocks, never raises on I/O.

    Parameters
    ----------
    node : str
        Node name; the logger writes its batches to ``/timing/<node>``.
    address : str, optional
        Logger's timing address (``127.0.0.1:PORT`` or ``unix:PATH``, printed
        by ``hil log`` on its ``ready`` line); default the environment
        variable ``HIL_TIMING_ADDRESS``. With neither, the sink is disabled
        (:attr:`enabled` is False) and every call is a no-op.
    clock_offset_ns : int, optional
        Wall-clock minus loop-clock time [ns] to date the batches; default
        ``time.time_ns() - time.monotonic_ns()`` now (right for
        :class:`~hil.rt.clock.MonotonicClock`).
    max_batch_cycles : int, optional
        Cycles per datagram (1..:data:`MAX_BATCH_CYCLES`); more are split.

    Raises
    ------
    ConfigError
        On a bad node name, address or batch size.
    """

    def __init__(self, node: str, address: str | None = None, *, clock_offset_ns: int | None = None,
                 max_batch_cycles: int = 256) -> None:
        from hil.mcaplog.layout import check_name

        self.node = check_name(node, "node")
        if not 1 <= int(max_batch_cycles) <= MAX_BATCH_CYCLES:
            raise ConfigError(f"max_batch_cycles must be 1..{MAX_BATCH_CYCLES}, got {max_batch_cycles!r}")
        self.max_batch_cycles = int(max_batch_cycles)
        self.clock_offset_ns = (time.time_ns() - time.monotonic_ns()) if clock_offset_ns is None else int(clock_offset_ns)
        self.address = address or os.environ.get(TIMING_ADDRESS_ENV) or None
        self._sock: socket.socket | None = None
        if self.address:
            sock, sockaddr = _open_dgram(self.address)
            sock.setblocking(False)
            try:
                sock.connect(sockaddr)
            except OSError:
                pass  # a Unix socket not there yet: sends fail and are counted
            self._sock, self._sockaddr = sock, sockaddr
        self._seq = 0
        self._sent_count = 0  # recorder.count already published
        self._loop_t0_ns: int | None = None  # t0 of the loop run being published
        #: Batches sent, batches that could not be sent, cycles dropped (ring overwritten).
        self.batches_sent = 0
        self.send_errors = 0
        self.cycles_dropped = 0

    @property
    def enabled(self) -> bool:
        """Whether the sink has an address to send to."""
        return self._sock is not None

    def send(self, batch: TimingBatch) -> bool:
        """Send one batch now; ``False`` if it could not be sent (counted)."""
        if self._sock is None:
            return False
        data = batch.to_json()
        try:
            self._sock.send(data)
        except OSError as exc:
            if exc.errno in (errno.ENOTCONN, errno.EDESTADDRREQ):
                try:
                    self._sock.sendto(data, self._sockaddr)
                    self.batches_sent += 1
                    return True
                except OSError:
                    pass
            self.send_errors += 1
            return False
        self.batches_sent += 1
        return True

    def publish(self, *, t0_ns: int, period_ns: int, slot, wake_latency_ns, compute_ns, dropped_cycles: int = 0) -> int:
        """Send cycles given as columns (on the loop's clock); returns the number sent.

        Parameters
        ----------
        t0_ns : int
            Loop-clock release time of slot 0 [ns]; cycle ``i`` was released
            at ``t0_ns + slot[i] * period_ns``.
        period_ns : int
            Period [ns].
        slot, wake_latency_ns, compute_ns : sequence of int
            Per-cycle columns of equal length.
        dropped_cycles : int
            Cycles lost before these (reported in the first batch).
        """
        n = len(slot)
        sent = 0
        for a in range(0, n, self.max_batch_cycles):
            b = min(n, a + self.max_batch_cycles)
            s = [int(x) for x in slot[a:b]]
            batch = TimingBatch(
                node=self.node,
                t_ns=int(t0_ns) + s[0] * int(period_ns) + self.clock_offset_ns,
                period_ns=int(period_ns),
                slot=s,
                wake_latency_ns=[int(x) for x in wake_latency_ns[a:b]],
                compute_ns=[int(x) for x in compute_ns[a:b]],
                dropped_cycles=dropped_cycles if a == 0 else 0,
                seq=self._seq,
            )
            self._seq += 1
            if self.send(batch):
                sent += b - a
        return sent

    def publish_loop(self, loop) -> int:
        """Send the cycles ``loop`` recorded since the last call; returns how many.

        Parameters
        ----------
        loop : hil.rt.loop.PeriodicLoop
            The node's loop (reads its recorder ring, ``t0_ns`` and ``period_ns``).

        Notes
        -----
        Call it from the loop's own thread (e.g. every 100 cycles, in the
        step); cycles overwritten in the ring before a call are counted in
        ``dropped_cycles``. A new run of the loop (a new ``t0_ns``) restarts
        the sink's bookkeeping.
        """
        rec = loop.recorder
        count = rec.count
        if count < self._sent_count or loop.t0_ns != self._loop_t0_ns:  # a new run of the loop
            self._sent_count = 0
            self._loop_t0_ns = loop.t0_ns
        start = self._sent_count
        if count == start or self._sock is None or loop.t0_ns is None:
            self._sent_count = count
            return 0
        dropped = 0
        if count - start > rec.capacity:
            dropped = count - start - rec.capacity
            start = count - rec.capacity
        self.cycles_dropped += dropped
        idx = [i & rec.mask for i in range(start, count)]
        self._sent_count = count
        return self.publish(
            t0_ns=loop.t0_ns, period_ns=loop.period_ns,
            slot=[rec.slot[j] for j in idx], wake_latency_ns=[rec.latency[j] for j in idx],
            compute_ns=[rec.compute[j] for j in idx], dropped_cycles=dropped,
        )

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "TimingSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TimingReceiver:
    """The logger's end: a non-blocking datagram socket collecting :class:`TimingBatch` es.

    Parameters
    ----------
    address : str
        Bind address: ``127.0.0.1:0`` (default, a free port), ``127.0.0.1:PORT``
        or ``unix:PATH``. Only loopback.
    rcvbuf_bytes : int
        Receive buffer asked of the kernel (the logger drains it every ~20 ms).

    Attributes
    ----------
    address : str
        The bound address, to give to the nodes (``127.0.0.1:PORT``).
    received, malformed, lost : int
        Batches received, datagrams that were not a valid batch, and batches
        missing from the senders' ``seq`` sequences.
    """

    def __init__(self, address: str = "127.0.0.1:0", *, rcvbuf_bytes: int = 4 << 20) -> None:
        sock, sockaddr = _open_dgram(address)
        self._unix_path, self.address = bind_dgram(sock, sockaddr, rcvbuf_bytes=rcvbuf_bytes, what="timing socket",
                                                   address=address)
        sock.setblocking(False)
        self._sock = sock
        self.received = 0
        self.malformed = 0
        self.lost = 0
        self._next_seq: dict[str, int] = {}

    def fileno(self) -> int:
        """The socket's file descriptor (for :mod:`select`)."""
        return self._sock.fileno()

    def drain(self, max_batches: int = 10_000) -> list[TimingBatch]:
        """Every batch waiting now (never blocks; malformed datagrams are counted)."""
        out: list[TimingBatch] = []
        sock = self._sock
        if sock is None:
            return out
        for _ in range(max_batches):
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            try:
                batch = TimingBatch.from_json(data)
            except ValueError:
                self.malformed += 1
                continue
            expected = self._next_seq.get(batch.node, 0)  # senders number from 0
            if batch.seq > expected:
                self.lost += batch.seq - expected
            self._next_seq[batch.node] = batch.seq + 1
            self.received += 1
            out.append(batch)
        return out

    def close(self) -> None:
        """Close (and for a Unix socket, remove) the socket. Idempotent."""
        close_dgram(self._sock, self._unix_path)
        self._sock = None

    def __enter__(self) -> "TimingReceiver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
