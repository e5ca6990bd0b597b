"""``hil live``: a run while it runs, in Foxglove — the logger's live feed served by the ``foxglove-sdk`` WebSocket server.

The process (``hil run --live`` starts it before the logger, or by hand beside
``hil log --live-to``) binds the feed's datagram socket
(:class:`hil.mcaplog.live.FeedReceiver`) and a WebSocket server on a loopback
address (``foxglove.start_server``, subprotocol ``foxglove.sdk.v1``, which
Foxglove's "Open connection → Foxglove WebSocket" speaks), and re-advertises
every channel the logger announces — the same topics, schemas (JSON Schema)
and JSON messages as the MCAP file — logging each message with the frame's
receive time. The SDK sends a client only the channels it subscribed to and
drops messages for a client that cannot keep up; nothing here can slow the
logger down (it never waits for this process).

Why a process of its own, at normal priority (and ``nice`` 10 by default):
the nodes run at SCHED_FIFO 80-85, the broker at 70, the logger at 60; a
WebSocket server and its client's appetite must never take a cycle from
them, nor a frame from the log (a crash of the server here costs the log
nothing). ``docs/benchmarks.md`` ("Foxglove live") has the measurement with and without ``--live``.

Channels the logger writes once (the reference path and the vehicle entity:
channel metadata ``latched = true``) are logged again whenever a client
subscribes to them, so a viewer that connects late still sees the path.
"""

from __future__ import annotations

import ipaddress
import logging
import queue
from collections.abc import Callable

from hil.errors import ConfigError
from hil.rt.loop import StopEvent
from hil.mcaplog.live import FeedChannel, FeedMessage, FeedReceiver, FeedSchema

__all__ = ["DEFAULT_LISTEN", "parse_listen", "LiveServer"]

log = logging.getLogger("hil.live")

#: Where ``hil run --live`` serves by default (Foxglove's default WebSocket port).
DEFAULT_LISTEN = "127.0.0.1:8765"


def parse_listen(address: str) -> tuple[str, int]:
    """``"HOST:PORT"`` with a loopback host -> ``(host, port)``; port 0 picks a free one.

    Raises
    ------
    ConfigError
        Malformed, or a host that is not a loopback address (the server stays on this machine).
    """
    host, sep, port = str(address).rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"live address {address!r} is not HOST:PORT (e.g. {DEFAULT_LISTEN})")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"live address host {host!r} is not an IP address") from None
    if not ip.is_loopback:
        raise ConfigError(f"live address {address}: {host} is not a loopback address; the live server stays on "
                          "this machine (tunnel it, e.g. ssh -L 8765:127.0.0.1:8765, to watch from elsewhere)")
    return host, int(port)


class _Listener:
    """The SDK's server listener: subscriptions go to a queue the serving thread reads (no work in its threads)."""

    def __init__(self, subscribed: queue.SimpleQueue) -> None:
        self._subscribed = subscribed

    def on_subscribe(self, client, channel) -> None:
        self._subscribed.put(channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        pass


class LiveServer:
    """The feed re-advertised through a Foxglove WebSocket server.

    Parameters
    ----------
    feed : FeedReceiver
        Bound feed socket (its address goes to ``hil log --live-to``).
    listen : str
        WebSocket address, loopback only (``127.0.0.1:8765``; port 0: a free one).
    name : str
        Server name shown by Foxglove.

    Raises
    ------
    ConfigError
        Bad address, the port is taken, or ``foxglove-sdk`` is not installed (``pip install hil[live]``).
    """

    def __init__(self, feed: FeedReceiver, listen: str = DEFAULT_LISTEN, *, name: str = "hil rig") -> None:
        host, port = parse_listen(listen)
        try:
            import foxglove
        except ImportError:
            raise ConfigError("hil live needs the foxglove-sdk package: pip install 'hil[live]'") from None
        self._fx = foxglove
        self.feed = feed
        self._subscribed: queue.SimpleQueue = queue.SimpleQueue()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                server_listener=_Listener(self._subscribed),
                                                supported_encodings=["json"])
        except Exception as exc:  # the SDK raises its own errors for a port in use, a bad host
            raise ConfigError(f"cannot serve on {listen}: {exc}") from None
        self.url = f"ws://{host}:{self.server.port}"
        self.schemas: dict[int, FeedSchema] = {}
        self.defined: dict[int, FeedChannel] = {}
        self.channels: dict[int, object] = {}  # feed channel id -> foxglove.Channel
        self._by_sdk_id: dict[int, int] = {}
        self._latched: dict[int, FeedMessage] = {}
        self.messages = 0
        self.unknown_channel = 0
        self.ended = False

    # ------------------------------------------------------------------ feed -> server
    def _define(self, records: list) -> None:
        for r in records:
            if isinstance(r, FeedSchema):
                self.schemas[r.id] = r
        for r in records:
            if not isinstance(r, FeedChannel) or self.defined.get(r.id) == r:
                continue
            schema = self.schemas.get(r.schema_id)
            if schema is None:
                continue
            old = self.channels.pop(r.id, None)
            if old is not None:  # a new logger reused the id for another channel
                old.close()
            ch = self._fx.Channel(r.topic, message_encoding=r.message_encoding, metadata=dict(r.metadata),
                                  schema=self._fx.Schema(name=schema.name, encoding=schema.encoding, data=schema.data))
            self.channels[r.id] = ch
            self.defined[r.id] = r
            self._by_sdk_id[ch.id()] = r.id

    def _log(self, messages: list[FeedMessage]) -> None:
        chans = self.channels
        for m in messages:
            ch = chans.get(m.channel_id)
            if ch is None:
                self.unknown_channel += 1
                continue
            ch.log(m.data, log_time=m.log_time)
            self.messages += 1
            if self.defined[m.channel_id].metadata.get("latched") == "true":
                self._latched[m.channel_id] = m

    def _relog_latched(self) -> None:
        """A client subscribed: log the channels written once again (every client gets them then)."""
        while True:
            try:
                sdk_id = self._subscribed.get_nowait()
            except queue.Empty:
                return
            cid = self._by_sdk_id.get(sdk_id)
            m = self._latched.get(cid) if cid is not None else None
            if m is not None:
                self.channels[cid].log(m.data, log_time=m.log_time)

    def poll(self, timeout_s: float = 0.1) -> None:
        """Serve what the feed delivers within ``timeout_s``.

        Subscriptions are answered first: a latched message already logged goes again to the new
        subscriber; one that arrives in this batch reaches it the ordinary way.
        """
        self._relog_latched()
        for kind, records in self.feed.receive(timeout_s):
            if kind == "D":
                self._define(records)
            elif kind == "M":
                self._log(records)
            else:
                self.ended = True

    def serve(self, stop: StopEvent, on_ready: Callable[[], None] | None = None) -> None:
        """Serve until ``stop`` is set."""
        if on_ready is not None:
            on_ready()
        while not stop.is_set():
            self.poll(0.1)

    def close(self) -> None:
        """Stop the WebSocket server and close the feed (idempotent)."""
        if self.server is not None:
            self.server.stop()
            self.server = None
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()
        self.feed.close()

    def stats(self) -> dict:
        return {"messages": self.messages, "channels": len(self.channels), "unknown_channel": self.unknown_channel,
                "feed_datagrams": self.feed.datagrams, "feed_malformed": self.feed.malformed, "ended": self.ended}
