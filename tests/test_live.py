"""``hil live``: the logger's live feed served through the foxglove-sdk WebSocket server, read by a WebSocket client.

Claims: a client that speaks Foxglove's WebSocket protocol (subprotocol
``foxglove.sdk.v1``; the SDK 0.30 refuses the older ``foxglove.websocket.v1``
name alone) is advertised exactly the log's channels but the raw frames, with
the log's schemas, and receives the very message bytes the MCAP holds, in
order; a client that connects after the path was written still gets it; the
feed never blocks or raises when nothing listens; the server stays on loopback.
The ``rig``-marked test does the same against ``hil run --live``.
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import mcap.reader
import pytest

from hil.errors import ConfigError
from hil.mcaplog import foxglove as F
from hil.mcaplog.live import MAGIC, FeedReceiver, LiveFeed, parse_datagram
from hil.mcaplog.writer import RunLogWriter

pytest.importorskip("foxglove", reason="foxglove-sdk is in the test extra (hil[live])")
websockets = pytest.importorskip("websockets", reason="websockets is in the test extra")

from hil.run.live import LiveServer, parse_listen  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "rig" / "scenarios" / "smoke.toml"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)")


class WsClient:
    """A Foxglove WebSocket client in a thread: subscribes to every advertised channel, keeps what it receives."""

    def __init__(self, url: str, topics: set[str] | None = None) -> None:
        self.url, self.topics = url, topics
        self.advertised: dict[int, dict] = {}
        self.received: dict[str, list[tuple[int, bytes]]] = {}
        self.subprotocol = None
        self.server_info = None
        self.closed = False  # the server closed the connection cleanly (hil live at the end of a run)
        self.resubscribed = 0  # subscriptions the server refused as an unknown channel and that were sent again
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self) -> "WsClient":
        self._thread.start()
        assert self._connected.wait(30), f"no connection to {self.url}: {self.error}"
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(30)

    async def _main(self) -> None:
        try:
            async with websockets.connect(self.url, subprotocols=SUBPROTOCOLS, proxy=None, max_size=None) as ws:
                self.subprotocol = ws.subprotocol
                self._connected.set()
                subs: dict[int, str] = {}
                while not self._stop.is_set():
                    try:
                        m = await asyncio.wait_for(ws.recv(), 0.2)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d["op"] == "serverInfo":
                            self.server_info = d
                        elif d["op"] == "advertise":
                            new = []
                            for c in d["channels"]:
                                self.advertised[c["id"]] = c
                                if self.topics is None or c["topic"] in self.topics:
                                    sid = len(subs) + 1
                                    subs[sid] = c["topic"]
                                    new.append({"id": sid, "channelId": c["id"]})
                            if new:
                                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        elif d["op"] == "status" and (m_id := UNKNOWN_CHANNEL.search(d.get("message", ""))):
                            # foxglove-sdk 0.30 can refuse a subscription to a channel it advertised a moment
                            # before (it is not yet in the client's channel map); as Foxglove does when you
                            # toggle a topic, subscribe again.
                            cid = int(m_id.group(1))
                            if cid in self.advertised and self.resubscribed < 10:
                                self.resubscribed += 1
                                await asyncio.sleep(0.05)
                                sid = len(subs) + 1
                                subs[sid] = self.advertised[cid]["topic"]
                                await ws.send(json.dumps({"op": "subscribe",
                                                          "subscriptions": [{"id": sid, "channelId": cid}]}))
                    elif m[0] == 1:  # message data: opcode, subscription id, log time, payload
                        sid, t_ns = struct.unpack_from("<IQ", m, 1)
                        self.received.setdefault(subs[sid], []).append((t_ns, bytes(m[13:])))
        except websockets.exceptions.ConnectionClosedOK:
            self.closed = True
            self._connected.set()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
            self._connected.set()

    def count(self, topic: str) -> int:
        return len(self.received.get(topic, []))

    def wait_for(self, cond, timeout_s: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if cond():
                return True
            time.sleep(0.05)
        return False


@pytest.fixture()
def server():
    feed = FeedReceiver()
    srv = LiveServer(feed, "127.0.0.1:0")
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, args=(stop,), daemon=True)
    th.start()
    yield srv
    stop.set()
    th.join(10)
    srv.close()


def _synth_frames(scenario: Path, n_steps: int):
    """The rig's plant/ECU/gateway in simulated time: ``(segment, can.Message)`` in receive order."""
    from hil.logs.synth import simulate_realtime_run

    out = scenario.parent / "synth.mcap"
    simulate_realtime_run(scenario, out, n_steps=n_steps, seed=2)
    from hil.mcaplog.reader import read_run

    with read_run(out) as log:
        return [(r.segment, r.message) for r in log.frame_records(order="time")]


def _file_messages(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        for _, ch, m in mcap.reader.make_reader(fh).iter_messages(log_time_order=False):
            out.setdefault(ch.topic, []).append((m.log_time, bytes(m.data)))
    return out


def test_a_client_is_advertised_the_log_s_channels_and_receives_its_messages(server, tmp_path, scenario_toml):
    (tmp_path / "s.toml").write_text(scenario_toml("live_feed"))
    frames = _synth_frames(tmp_path / "s.toml", 300)
    wanted = {F.TF_TOPIC, F.PATH_TOPIC, "/can/plant/decoded/TRACKING_STATE", "/can/ecu/decoded/STEERING_CMD"}
    path = tmp_path / "run.mcap"
    with WsClient(server.url, wanted) as client:
        assert client.subprotocol == "foxglove.sdk.v1"
        with RunLogWriter(path, segments=["ecu", "plant"], scenario=tmp_path / "s.toml",
                          live=LiveFeed(server.feed.address)) as w:
            assert client.wait_for(lambda: len(client.advertised) >= 30), client.advertised
            for i, (seg, m) in enumerate(frames):
                w.write_frame(seg, m)
                if i % 20 == 19:  # the logger's tick: one datagram per ~20 frames, a few ms apart
                    w.live_flush()
                    time.sleep(0.002)
        file = _file_messages(path)
        assert client.wait_for(lambda: all(client.count(t) >= len(file[t]) for t in wanted)), \
            {t: (client.count(t), len(file[t])) for t in wanted}
    assert client.error is None
    with open(path, "rb") as fh:
        summary = mcap.reader.make_reader(fh).get_summary()
    log_channels = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data)
                    for c in summary.channels.values()}
    live = {c["topic"]: (c["schemaName"], c["schema"].encode()) for c in client.advertised.values()}
    assert set(live) == {t for t in log_channels if not t.endswith("/raw")}
    assert all(live[t] == log_channels[t] for t in live)  # the same schemas, byte for byte
    assert {c["encoding"] for c in client.advertised.values()} == {"json"}
    for t in wanted - set(F.LATCHED):  # the file's bytes, in its order, at its log times
        assert client.received[t] == file[t], t
    # a latched message may come twice (logged again for a subscription that raced it), never otherwise
    assert set(client.received[F.PATH_TOPIC]) == set(file[F.PATH_TOPIC]) and len(file[F.PATH_TOPIC]) == 1


def test_a_client_that_connects_late_still_gets_the_path(server, tmp_path):
    w = RunLogWriter(tmp_path / "run.mcap", segments=["ecu", "plant"], scenario=SMOKE,
                     live=LiveFeed(server.feed.address))
    try:
        time.sleep(0.5)  # the path went out before anyone listened
        with WsClient(server.url, {F.PATH_TOPIC, F.VEHICLE_TOPIC}) as client:
            assert client.wait_for(lambda: client.count(F.PATH_TOPIC) >= 1 and client.count(F.VEHICLE_TOPIC) >= 1)
        scene = json.loads(client.received[F.PATH_TOPIC][0][1])
        assert scene["entities"][0]["id"] == "reference_path" and len(scene["entities"][0]["lines"][0]["points"]) > 10
    finally:
        w.finish()


def test_the_feed_never_blocks_or_raises_when_nobody_listens(tmp_path):
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens there now
    for address in (f"127.0.0.1:{port}", f"unix:{tmp_path / 'nobody.sock'}"):
        feed = LiveFeed(address)
        with RunLogWriter(tmp_path / "run.mcap", segments=["plant"], live=feed) as w:
            from hil.can.codec import E2EEncoder, load_dbc

            enc = E2EEncoder(load_dbc())
            t = time.monotonic()
            for k in range(2000):
                w.write_frame("plant", enc.encode("VEHICLE_POSE", {"X": k * 0.01, "Y": 0.0}, timestamp_s=1e9 + k))
                if k % 10 == 0:
                    w.live_flush()
            assert time.monotonic() - t < 60  # not a timing claim: a blocking send would hang here
        st = feed.stats()
        assert st["datagrams_sent"] + st["send_errors"] >= 200
        assert w.stats.frames["plant"] == 2000  # the log has every frame regardless


def test_datagrams_round_trip_and_garbage_is_refused():
    import random

    from hil.mcaplog.live import FeedMessage

    recv = FeedReceiver()
    try:
        feed = LiveFeed(recv.address)
        msgs = [(i % 7, 1_000 + i, bytes(random.Random(i).getrandbits(8) for _ in range(i % 300)), i) for i in range(2000)]
        for cid, t, data, seq in msgs:
            feed.add(cid, t, data, seq)
        feed.end()
        got, kinds = [], []
        t_end = time.monotonic() + 10
        while "E" not in kinds and time.monotonic() < t_end:
            for kind, recs in recv.receive(0.2):
                kinds.append(kind)
                got += recs
        assert kinds[-1] == "E" and kinds.count("M") >= 2  # split below the datagram limit
        assert got == [FeedMessage(c, s, t, d) for c, t, d, s in msgs]
    finally:
        recv.close()
    rng = random.Random(5)
    good = MAGIC + b"M" + struct.pack("<BQHIQQ", 5, 22 + 3, 1, 0, 1, 1) + b"abc"
    for _ in range(500):
        data = bytearray(good)
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.getrandbits(8)
        data = bytes(data[: rng.randint(0, len(data))])
        try:
            kind, recs = parse_datagram(data)
        except ValueError:
            continue
        assert kind in "DME"


@pytest.mark.parametrize("address", ["0.0.0.0:8765", "192.168.1.2:8765", "example.com:80", "8765", "127.0.0.1:x"])
def test_the_live_server_stays_on_loopback(address):
    with pytest.raises(ConfigError):
        parse_listen(address)
    r = subprocess.run([sys.executable, "-m", "hil.cli.main", "live", "--listen", address], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert parse_listen("localhost:0") == ("127.0.0.1", 0) and parse_listen("[::1]:9") == ("::1", 9)


@pytest.mark.rig
def test_hil_run_live_serves_the_run_while_it_runs(tmp_path):
    """A short real-time run with ``--live``: a client receives the run's channels and messages while it runs."""
    from hil.mcaplog.reader import read_run

    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "hil.cli.main", "run", str(SMOKE), "--out", str(out), "--name", "live",
           "--no-progress", "--no-plots", "--live", "127.0.0.1:0"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    err = []
    url = None
    for line in p.stderr:
        err.append(line)
        m = re.search(r"hil run: live: (ws://127\.0\.0\.1:\d+)", line)
        if m:
            url = m.group(1)
            break
    assert url, "".join(err)
    topics = {F.TF_TOPIC, F.PATH_TOPIC, "/can/plant/decoded/TRACKING_STATE", "/can/ecu/decoded/STEERING_CMD",
              "/can/plant/decoded/PLANT_STATUS", "/timing/plant"}
    with WsClient(url, topics) as client:
        stdout, stderr = p.communicate(timeout=300)  # the run goes on and ends while the client listens
    err.append(stderr)
    assert p.returncode == 0, "".join(err)
    assert client.error is None and client.subprotocol == "foxglove.sdk.v1"
    assert client.closed  # the live server said goodbye when the run ended, it did not just vanish
    advertised = {c["topic"] for c in client.advertised.values()}
    assert topics <= advertised and not any(t.endswith("/raw") for t in advertised)
    file = _file_messages(out / "live" / "run.mcap")
    for t in topics:
        assert client.count(t) > 0, t
        # what the client got is what the log holds, in order (a client that falls behind may miss some)
        it = iter(file[t])
        assert all(any(msg == f for f in it) for msg in client.received[t]), t
    # the tracking state streamed for most of the run (the client connected before START)
    assert client.count("/can/plant/decoded/TRACKING_STATE") >= 0.5 * len(file["/can/plant/decoded/TRACKING_STATE"])
    with read_run(out / "live" / "run.mcap") as log:
        assert log.complete
    summary = json.loads((out / "live" / "summary.json").read_text())
    assert summary["status"] == "ok"
    # Serving live never costs the log silently: any frame missing (a loaded host's logger can fall behind,
    # with or without --live: docs/benchmarks.md compares the two) has a cause in the accounting.
    assert summary["frames_lost_detail"]["unknown"] == {"fwd": 0, "back": 0}
    assert summary["processes"]["live"]["returncode"] is not None
