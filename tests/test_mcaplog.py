"""The rig's MCAP logs: layout, exact recording, decoding, durability, and a reader that never crashes.

No test here asserts a duration: processes are waited for by conditions
(a line on stdout, frames visible in the file) with generous timeouts.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import jsonschema
import mcap.reader
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can.codec import E2EEncoder, e2e_layout, load_dbc
from hil.can.embedded import EmbeddedBus, EmbeddedBusServer
from hil.cli.log import parse_buses
from hil.errors import ConfigError, LogError
from hil.mcaplog import foxglove as F
from hil.mcaplog import layout as L
from hil.mcaplog.reader import read_run
from hil.mcaplog.timing import TimingBatch, TimingReceiver, TimingSink
from hil.mcaplog.recorder import FrameLogger
from hil.mcaplog.writer import RunLogWriter
from hil.rt import PeriodicLoop, SimulatedClock

ROOT = Path(__file__).resolve().parents[1]
DB = load_dbc()
SCENARIO_TEXT = 'name = "mcap_test"\n[path]\nmaneuver = "single_lane_change"\n'


class FakeClock:
    """Monotonic time [s] that only moves when told (drives the time-based flush)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _frames(n: int, seed: int, t0: float = 1.7e9):
    """n frames: DBC messages with E2E (various), plus unknown IDs, a wrong DLC and a remote frame."""
    rng = random.Random(seed)
    enc = E2EEncoder(DB)
    out = []
    for i in range(n):
        t = t0 + i * 1e-4
        r = rng.random()
        if r < 0.45:
            m = enc.encode("TRACKING_STATE", {"E_Y": rng.uniform(-8, 8), "DPSI_P": rng.uniform(-0.8, 0.8),
                                              "STEP": i % 65536}, timestamp_s=t)
        elif r < 0.9:
            m = enc.encode("STEERING_CMD", {"MODE": rng.choice([0, 1, 2, 14]), "DELTA_F": rng.uniform(-0.6, 0.6),
                                            "DELTA_F_RATE": 0.0, "STEP": i % 65536}, timestamp_s=t)
        elif r < 0.95:
            m = can.Message(arbitration_id=0x555, data=bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8))),
                            is_extended_id=False, timestamp=t)
        elif r < 0.98:
            m = can.Message(arbitration_id=0x100, data=b"\x01\x02\x03", is_extended_id=False, timestamp=t)
        else:
            m = can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False, timestamp=t)
        out.append(m)
    return out


def _expected_kind(m: can.Message) -> str:
    if m.is_remote_frame or m.is_error_frame:
        return "not_data"
    try:
        dbm = DB.get_message_by_frame_id(m.arbitration_id)
    except KeyError:
        return "unknown"
    return "decoded" if not m.is_extended_id and len(m.data) == dbm.length else "undecodable"


def _virtual_pair():
    name = f"mcaptest-{uuid.uuid4().hex[:8]}"
    return (can.Bus(interface="virtual", channel=name), can.Bus(interface="virtual", channel=name))


def _log_on_virtual_buses(path: Path, sent: dict[str, list[can.Message]], **writer_kw):
    """Record ``sent[segment]`` through real virtual buses with a FrameLogger; returns stats."""
    pairs = {seg: _virtual_pair() for seg in sent}
    stop = threading.Event()
    ready = threading.Event()
    with RunLogWriter(path, segments={s: f"virtual:{s}" for s in sent}, **writer_kw) as w:
        flog = FrameLogger(w, {s: p[1] for s, p in pairs.items()})
        th = threading.Thread(target=lambda: flog.run(stop_event=stop, on_ready=ready.set))
        th.start()
        assert ready.wait(10)
        for seg, msgs in sent.items():
            for m in msgs:
                pairs[seg][0].send(m)
        # The virtual bus enqueues synchronously at send; the logger drains its
        # buses on stop, so every frame sent is logged however fast we stop.
        stop.set()
        th.join(30)
        assert not th.is_alive()
        stats = w.finish()
    for tx, rx in pairs.values():
        tx.shutdown()
        rx.shutdown()
    return stats


@pytest.fixture(scope="module")
def two_segment_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    sent = {"ecu": _frames(1500, 1), "plant": _frames(1200, 2)}
    stats = _log_on_virtual_buses(path, sent, chunk_size=16 * 1024)
    return path, sent, stats


# --------------------------------------------------------------------------- layout and exactness


def test_two_virtual_buses_channels_counts_and_order_exact(two_segment_log):
    path, sent, stats = two_segment_log
    with read_run(path) as log:
        assert log.complete and log.problems == []
        expected = {L.raw_topic(s) for s in sent} | {L.decoded_topic(s, m.name) for s in sent for m in DB.messages}
        # the logger's status (v2), the foxglove scene from the plant segment (v3)
        assert {c.topic for c in log.channels.values()} == expected | {L.STATUS_TOPIC} | set(F.TOPICS)
        assert log.frame_counts() == {s: len(m) for s, m in sent.items()}
        for seg, msgs in sent.items():
            got = list(log.frame_records(seg, order="file"))
            # Same frames, same order, same payload and flags; sequence numbers 0..n-1.
            assert [(r.message.arbitration_id, bytes(r.message.data), r.message.is_remote_frame) for r in got] == \
                [(m.arbitration_id, bytes(m.data), m.is_remote_frame) for m in msgs]
            assert [r.sequence for r in got] == list(range(len(msgs)))
            assert all(r.message.channel == r.segment or r.message.channel for r in got)
            # log_time is the recorded timestamp in ns (rounded: float64 s -> int ns).
            assert all(r.log_time_ns == round(r.message.timestamp * 1e9) for r in got)
            kinds = [_expected_kind(m) for m in msgs]
            assert stats.unknown_id[seg] == kinds.count("unknown")
            assert stats.undecodable[seg] == kinds.count("undecodable")
            assert stats.not_data[seg] == kinds.count("not_data")
            n_decoded = sum(1 for _ in log.decoded(seg))
            assert n_decoded == kinds.count("decoded")
        summary = log.run_summary
        assert summary is not None and int(summary["frames_total"]) == sum(len(m) for m in sent.values())
        assert log.run_info["layout_version"] == str(L.LAYOUT_VERSION)
        assert log.run_info["segments"] == "ecu,plant"


def test_time_order_merges_segments_and_file_order_keeps_receive_order(two_segment_log):
    path, sent, _ = two_segment_log
    with read_run(path) as log:
        merged = list(log.frame_records(order="time"))
        assert len(merged) == sum(len(m) for m in sent.values())
        times = [r.log_time_ns for r in merged]
        assert times == sorted(times)
        by_file = list(log.frame_records(order="file"))
        assert sorted((r.segment, r.sequence) for r in by_file) == sorted((r.segment, r.sequence) for r in merged)


def test_decoded_values_equal_cantools_decoding_and_e2e_fields(two_segment_log):
    path, _, _ = two_segment_log
    with read_run(path) as log:
        raws = {seg: [r for r in log.frame_records(seg, order="file")] for seg in log.segments}
        for seg in log.segments:
            decoded = list(log.decoded(seg, order="file"))
            known = [r for r in raws[seg] if _expected_kind(r.message) == "decoded"]
            last_counter: dict[str, int] = {}
            assert len(decoded) == len(known)
            # Interleaved channels in file order: per message, same frames in the same order.
            for name in {d.message_name for d in decoded}:
                ds = [d for d in decoded if d.message_name == name]
                dbm = DB.get_message_by_name(name)
                fs = [r for r in known if r.message.arbitration_id == dbm.frame_id]
                assert len(ds) == len(fs)
                lay = e2e_layout(dbm)
                for d, f in zip(ds, fs):
                    data = bytes(f.message.data)
                    # Exact equality: JSON repr of a float64 round-trips exactly.
                    assert d.signals == dbm.decode(data, decode_choices=False, scaling=True)
                    assert d.log_time_ns == f.log_time_ns
                    assert d.crc_ok == lay.check(data)
                    ctr = lay.counter(data)
                    prev = last_counter.get(name)
                    assert d.counter_delta == (None if prev is None else (ctr - prev) % 15)
                    last_counter[name] = ctr


def test_every_schema_is_valid_json_schema_and_every_record_validates(tmp_path):
    path = tmp_path / "run.mcap"
    db = DB
    rng = random.Random(7)
    fd = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, is_fd=True, bitrate_switch=True,
                     data=bytes(range(64)), timestamp=1.7e9)
    err = can.Message(is_error_frame=True, arbitration_id=0x20000000 - 1, is_extended_id=True, timestamp=1.7e9 + 1)
    with RunLogWriter(path, segments=["a"], chunk_size=4096) as w:
        # Random payloads of the right length: every bit pattern, including
        # values outside the DBC ranges, must still fit its schema.
        for i, m in enumerate(db.messages * 30):
            w.write_frame("a", can.Message(arbitration_id=m.frame_id, is_extended_id=False, timestamp=1.7e9 + i,
                                           data=bytes(rng.getrandbits(8) for _ in range(m.length))))
        w.write_frame("a", fd)
        w.write_frame("a", err)
        w.write_timing("plant", TimingBatch("plant", 1_700_000_000_000_000_000, 1_000_000, [0, 1, 3],
                                            [10, 20, 1_500_000], [5, 5, 5], dropped_cycles=2, seq=0))
    reader = mcap.reader.make_reader(open(path, "rb"))
    summary = reader.get_summary()
    validators = {}
    for sid, schema in summary.schemas.items():
        assert schema.encoding == L.SCHEMA_ENCODING
        s = json.loads(schema.data)
        jsonschema.Draft202012Validator.check_schema(s)
        validators[sid] = jsonschema.Draft202012Validator(s)
    n = 0
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        assert channel.message_encoding == L.MESSAGE_ENCODING
        validators[schema.id].validate(json.loads(message.data))
        n += 1
    # raw + decoded, FD and error raw only, 1 timing batch, 1 logger status (at finish); the only segment's
    # VEHICLE_POSE frames as /tf and /vehicle/pose, and the vehicle entity (no scenario: no path)
    assert n == len(db.messages) * 30 * 2 + 2 + 1 + 1 + 30 * 2 + 1


FLOAT_DBC = """VERSION ""

NS_ :

BS_:

BU_: A

BO_ 100 FLOATY: 8 A
 SG_ F : 0|32@1- (1,0) [0|0] "m/s" A
 SG_ N : 32|8@1+ (0.5,0) [0|100] "" A

SIG_VALTYPE_ 100 F : 1;
"""


def test_unprotected_message_and_non_finite_float_signal_fit_their_schema(tmp_path):
    # A DBC the rig does not ship: no E2E, an IEEE float signal. NaN/inf are
    # not JSON numbers, so such a value is left out; the record still validates.
    dbc = tmp_path / "f.dbc"
    dbc.write_text(FLOAT_DBC)
    path = tmp_path / "run.mcap"
    values = [1.25, float("nan"), float("inf"), -3.5e-7]
    with RunLogWriter(path, dbc=dbc, segments=["a"]) as w:
        for i, f in enumerate(values):
            w.write_frame("a", can.Message(arbitration_id=100, is_extended_id=False, timestamp=1.7e9 + i,
                                           data=struct.pack("<fB3x", f, 7)))
        schema = L.decoded_schema(w.db.get_message_by_name("FLOATY"))
    jsonschema.Draft202012Validator.check_schema(schema)
    v = jsonschema.Draft202012Validator(schema)
    with read_run(path) as log:
        recs = list(log.decoded("a", order="file"))
        assert log.dbc_text == FLOAT_DBC
    assert [r.crc_ok for r in recs] == [None] * 4 and [r.counter_delta for r in recs] == [None] * 4
    # float32 values round-trip exactly through float64 repr; non-finite ones are absent.
    assert [r.signals.get("F") for r in recs] == [1.25, None, None, struct.unpack("<f", struct.pack("<f", -3.5e-7))[0]]
    assert all(r.signals["N"] == 3.5 for r in recs)
    with open(path, "rb") as f:  # the bytes in the file, as any MCAP tool sees them
        stored = [json.loads(m.data) for _, _, m in
                  mcap.reader.make_reader(f).iter_messages(topics=[L.decoded_topic("a", "FLOATY")])]
    assert len(stored) == 4
    for d in stored:
        v.validate(d)


def test_unknown_wrong_dlc_remote_and_error_frames_are_counted_never_raised(tmp_path):
    path = tmp_path / "run.mcap"
    msgs = [
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),          # unknown
        can.Message(arbitration_id=0x100, data=b"\x00" * 8, is_extended_id=True),  # 29-bit: not the DBC's 0x100
        can.Message(arbitration_id=0x100, data=b"\x00" * 7, is_extended_id=False), # wrong DLC
        can.Message(arbitration_id=0x100, data=b"\x00" * 9 + b"", is_extended_id=False, is_fd=True),  # too long
        can.Message(arbitration_id=0x100, is_remote_frame=True, is_extended_id=False),
        can.Message(is_error_frame=True),
    ]
    with RunLogWriter(path, segments=["x"]) as w:
        for m in msgs:
            w.write_frame("x", m)
        st = w.stats
    assert (st.unknown_id["x"], st.undecodable["x"], st.not_data["x"]) == (2, 2, 2)
    with read_run(path) as log:
        assert len(list(log.frames("x"))) == len(msgs)
        assert list(log.decoded("x")) == []
        got = list(log.frames("x", order="file"))
        assert got[3].is_fd and bytes(got[3].data) == bytes(9)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressions_round_trip(tmp_path, compression):
    path = tmp_path / "run.mcap"
    msgs = _frames(300, 3)
    with RunLogWriter(path, segments=["s"], compression=compression, chunk_size=2048) as w:
        for m in msgs:
            w.write_frame("s", m)
    with read_run(path, strict=True) as log:
        assert [bytes(m.data) for m in log.frames("s", order="file")] == [bytes(m.data) for m in msgs]


# --------------------------------------------------------------------------- timing


def test_timing_from_a_loop_reaches_the_log_column_for_column(tmp_path):
    clock = SimulatedClock()
    loop = PeriodicLoop(1e-3, clock, name="plant", capacity=64)
    path = tmp_path / "run.mcap"
    with TimingReceiver() as rx, RunLogWriter(path, segments=["ecu"]) as w:
        sink = TimingSink("plant", rx.address, clock_offset_ns=1_000_000_000_000, max_batch_cycles=50)
        stats = loop.run(lambda k, t: None, n_cycles=40)
        assert sink.publish_loop(loop) == 40
        loop.run(lambda k, t: None, n_cycles=100)  # a new run: more cycles than the ring (64) holds
        sink.publish_loop(loop)
        assert sink.cycles_dropped == 100 - 64
        deadline = time.monotonic() + 10
        batches = []
        while len(batches) < 3 and time.monotonic() < deadline:  # 40 -> 1 batch, 64 -> 50 + 14
            batches += rx.drain()
            time.sleep(0.01)
        assert rx.lost == 0 and rx.malformed == 0
        for b in batches:
            w.write_timing(b.node, b)
        sink.close()
    with read_run(path) as log:
        assert log.nodes == ["plant"]
        got = list(log.timing("plant", order="file"))
    assert [b.seq for b in got] == [0, 1, 2] and [b.cycles for b in got] == [40, 50, 14]
    assert sum(b.cycles for b in got[:1]) == stats.cycles == 40
    assert got[1].dropped_cycles == 36 and got[2].dropped_cycles == 0
    # Column for column what the recorder held for the second run (its last 64 cycles).
    rec = loop.recorder
    slots = got[1].slot + got[2].slot
    assert slots == [int(x) for x in rec.slots()]
    assert got[1].wake_latency_ns + got[2].wake_latency_ns == [int(x) for x in rec.latencies_ns()]
    assert got[1].t_ns == loop.t0_ns + slots[0] * loop.period_ns + 1_000_000_000_000


def test_timing_receiver_counts_lost_and_malformed_datagrams():
    with TimingReceiver() as rx:
        sink = TimingSink("ecu", rx.address)
        b = dict(t0_ns=0, period_ns=1000, slot=[0], wake_latency_ns=[1], compute_ns=[1])
        sink.publish(**b)
        sink._seq += 3  # as if three datagrams never arrived
        sink.publish(**b)
        sink._sock.send(b"not json")
        deadline = time.monotonic() + 10
        got = []
        while (len(got) < 2 or rx.malformed < 1) and time.monotonic() < deadline:
            got += rx.drain()
            time.sleep(0.01)
        sink.close()
    assert len(got) == 2 and rx.lost == 3 and rx.malformed == 1


def test_sink_without_address_is_a_no_op(monkeypatch):
    monkeypatch.delenv("HIL_TIMING_ADDRESS", raising=False)
    sink = TimingSink("plant")
    assert not sink.enabled
    assert sink.publish(t0_ns=0, period_ns=1, slot=[0], wake_latency_ns=[0], compute_ns=[0]) == 0


# --------------------------------------------------------------------------- durability


def test_time_based_flush_closes_chunks_and_a_copy_before_finish_recovers_them(tmp_path):
    clock = FakeClock()
    path, scen = tmp_path / "run.mcap", tmp_path / "s.toml"
    scen.write_text(SCENARIO_TEXT)
    msgs = _frames(900, 4)
    w = RunLogWriter(path, segments=["ecu"], flush_interval_s=1.0, chunk_size=1 << 24, clock=clock, scenario=scen)
    for m in msgs[:400]:
        w.write_frame("ecu", m)
    assert w.frames_flushed == 0 and not w.maybe_flush()
    clock.t = 1.0  # one flush interval later: the next write closes the chunk
    w.write_frame("ecu", msgs[400])
    assert w.frames_flushed == 401
    for m in msgs[401:]:
        w.write_frame("ecu", m)  # not flushed: the chunk is far below 16 MiB
    crashed = tmp_path / "crashed.mcap"
    shutil.copy(path, crashed)  # what a crash (SIGKILL) leaves on disk
    flushed = w.frames_flushed
    w.finish()

    with read_run(crashed) as log:
        assert not log.complete and log.problems
        got = [bytes(m.data) for m in log.frames("ecu", order="file")]
        # At least everything flushed, in order; the last 499 frames were only in memory.
        assert len(got) >= flushed == 401
        assert len(got) == 401  # no size-based chunk closed either (16 MiB chunks)
        assert got == [bytes(m.data) for m in msgs[:401]]
        assert log.dbc_text == (ROOT / "hil" / "data" / "hil.dbc").read_text()
        assert log.scenario_text == SCENARIO_TEXT
        assert log.run_info["scenario"] == "mcap_test"
        assert log.run_summary is None

    # The mcap library's own non-indexed reader also reads it up to the last complete chunk.
    n_raw = 0
    with open(crashed, "rb") as f:
        try:
            for _, channel, _ in mcap.reader.NonSeekingReader(f).iter_messages(log_time_order=False):
                n_raw += channel.topic == L.raw_topic("ecu")
        except (mcap.exceptions.McapError, struct.error):
            pass  # the file simply ends
    assert n_raw == 401

    # Cut inside the first chunk's successor (the partial data of a torn write): same frames.
    torn = tmp_path / "torn.mcap"
    data = crashed.read_bytes()
    torn.write_bytes(data + b"\x06" + struct.pack("<Q", 10_000) + b"\x00" * 100)
    with read_run(torn) as log:
        assert len(list(log.frames("ecu"))) == 401


def test_crash_inside_a_chunk_keeps_the_earlier_chunks(tmp_path):
    path = tmp_path / "run.mcap"
    msgs = _frames(2000, 5)
    with RunLogWriter(path, segments=["ecu"], chunk_size=8 * 1024) as w:
        for m in msgs:
            w.write_frame("ecu", m)
    full = path.read_bytes()
    with read_run(path) as log:
        chunk_offsets = [c.offset for c in log._file_chunks]
    assert len(chunk_offsets) > 5
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full[: chunk_offsets[4] + 100])  # in the middle of the 5th chunk
    with read_run(cut) as log:
        got = [bytes(m.data) for m in log.frames("ecu", order="file")]
    assert 0 < len(got) < len(msgs) and got == [bytes(m.data) for m in msgs[: len(got)]]


def _hil_log(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "hil.cli.main", "log", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)


def _wait_for_frames(path: Path, n: dict[str, int], timeout_s: float = 60.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    counts: dict[str, int] = {}
    while time.monotonic() < deadline:
        try:
            with read_run(path) as log:
                counts = log.frame_counts()
        except LogError:
            counts = {}
        if all(counts.get(s, 0) >= k for s, k in n.items()):
            return counts
        time.sleep(0.1)
    return counts


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_hil_log_process_stop_leaves_a_readable_file(tmp_path, sig):
    n = 800
    out = tmp_path / "run.mcap"
    scen = tmp_path / "scen.toml"
    scen.write_text(SCENARIO_TEXT)
    enc = E2EEncoder(DB)
    with EmbeddedBusServer(in_process=True) as srv:
        proc = _hil_log(["--bus", f"ecu=embedded:vcan0@{srv.address}", "--bus", f"plant=embedded:vcan1@{srv.address}",
                         "--out", str(out), "--flush-interval", "0.1", "--scenario", str(scen)])
        try:
            line = proc.stdout.readline()
            assert line.startswith("ready"), (line, proc.stderr.read() if proc.poll() is not None else "")
            timing_addr = line.split("timing=", 1)[1].strip()
            b0, b1 = EmbeddedBus("vcan0", address=srv.address), EmbeddedBus("vcan1", address=srv.address)
            for i in range(n):
                b0.send(enc.encode("STEERING_CMD", {"MODE": 2, "DELTA_F": 1e-3 * (i % 100), "DELTA_F_RATE": 0.0,
                                                    "STEP": i}))
                b1.send(enc.encode("TRACKING_STATE", {"E_Y": 1e-3 * (i % 100), "DPSI_P": 0.0, "STEP": i}))
            with TimingSink("plant", timing_addr) as sink:
                sink.publish(t0_ns=time.monotonic_ns(), period_ns=1_000_000, slot=list(range(10)),
                             wake_latency_ns=[1000] * 10, compute_ns=[2000] * 10)
            # Wait (by condition) until the logger flushed everything, then stop it.
            assert _wait_for_frames(out, {"ecu": n, "plant": n}) == {"ecu": n, "plant": n}
            proc.send_signal(sig)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        b0.shutdown()
        b1.shutdown()
    with read_run(out) as log:
        assert log.frame_counts() == {"ecu": n, "plant": n}
        steps = [d.signals["STEP"] for d in log.decoded("plant", "TRACKING_STATE", order="file")]
        assert steps == list(range(n))
        assert log.scenario_text == SCENARIO_TEXT and log.dbc_text
        if sig == signal.SIGKILL:
            assert not log.complete and log.run_summary is None
        else:
            assert proc.returncode == 0, stderr
            assert log.complete and log.problems == []
            assert log.run_summary["stop_reason"] == "signal"
            assert int(log.run_summary["frames.ecu"]) == n
            assert log.nodes == ["plant"] and sum(b.cycles for b in log.timing()) == 10
            lines = stdout.strip().splitlines()  # the "ready" line was read above
            assert len(lines) == 1 and lines[0].startswith("hil log: ") and f"ecu {n} frames" in lines[0]


def test_hil_log_bad_bus_spec_is_a_one_line_error():
    proc = _hil_log(["--bus", "ecu=bogus:vcan0", "--out", "/nonexistent/x.mcap"])
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "unknown kind" in err


def test_parse_buses_checks_its_input():
    assert parse_buses(["ecu=virtual:a", "plant=embedded:vcan1@127.0.0.1:5"]) == {
        "ecu": "virtual:a", "plant": "embedded:vcan1@127.0.0.1:5"}
    for bad in (["ecu"], ["ecu=virtual:a", "ecu=virtual:b"], ["e/cu=virtual:a"], ["ecu=virtual:"]):
        with pytest.raises(ConfigError):
            parse_buses(bad)


# --------------------------------------------------------------------------- reader robustness


def _one_line_log_error(path: Path) -> LogError:
    with pytest.raises(LogError) as info:
        with read_run(path) as log:
            list(log.frames())
    assert "\n" not in str(info.value) and str(info.value)
    return info.value


def test_reader_errors_on_garbage_are_one_line_log_errors(tmp_path):
    cases = {"missing.mcap": None, "empty.mcap": b"", "text.mcap": b"hello world, not an mcap\n" * 10,
             "magic_only.mcap": b"\x89MCAP0\r\n", "magic_garbage.mcap": b"\x89MCAP0\r\n" + bytes(range(256))}
    for name, data in cases.items():
        p = tmp_path / name
        if data is not None:
            p.write_bytes(data)
        _one_line_log_error(p)
    _one_line_log_error(tmp_path)  # a directory


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "small.mcap"
    with RunLogWriter(path, segments=["ecu", "plant"], chunk_size=1024) as w:
        for m in _frames(120, 6):
            w.write_frame("ecu", m)
            w.write_frame("plant", m)
        w.write_timing("plant", TimingBatch("plant", 1, 1000, [0, 1], [1, 2], [3, 4]))
    return path.read_bytes()


def _read_everything(path: Path) -> None:
    try:
        with read_run(path) as log:
            for _ in log.frames():
                pass
            for _ in log.decoded():
                pass
            for _ in log.timing():
                pass
            log.run_info, log.topic_counts(), log.dbc_text
    except LogError as exc:
        assert "\n" not in str(exc)


_FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_FUZZ
@given(data=st.binary(max_size=4096), magic=st.booleans())
def test_fuzz_random_bytes_only_log_error(tmp_path, data, magic):
    p = tmp_path / "f.mcap"
    p.write_bytes((b"\x89MCAP0\r\n" if magic else b"") + data)
    _read_everything(p)


@_FUZZ
@given(frac=st.floats(0, 1))
def test_fuzz_truncations_only_log_error_and_a_prefix(tmp_path, small_log, frac):
    full, p = tmp_path / "full.mcap", tmp_path / "t.mcap"
    full.write_bytes(small_log)
    p.write_bytes(small_log[: int(len(small_log) * frac)])
    _read_everything(p)
    try:
        with read_run(p) as log:
            got = {s: [bytes(m.data) for m in log.frames(s, order="file")] for s in log.segments}
    except LogError:
        return
    with read_run(full) as log:
        for seg, frames in got.items():
            whole = [bytes(m.data) for m in log.frames(seg, order="file")]
            assert frames == whole[: len(frames)]  # a cut file yields a prefix, never other frames


@_FUZZ
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=8))
def test_fuzz_corrupted_bytes_only_log_error(tmp_path, small_log, flips):
    buf = bytearray(small_log)
    for frac, x in flips:
        buf[int(frac * len(buf))] ^= x
    p = tmp_path / "c.mcap"
    p.write_bytes(bytes(buf))
    _read_everything(p)
