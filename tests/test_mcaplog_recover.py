"""``hil recover``: every truncation of a run log becomes a valid indexed MCAP with every complete record;
and the logger's bounded queue drops only counted frames, reported in the file and its status."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import mcap.reader
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can.codec import E2EEncoder, load_dbc
from hil.errors import LogError
from hil.mcaplog import _scan as S
from hil.mcaplog import layout as L
from hil.mcaplog.reader import read_run
from hil.mcaplog.recorder import FrameLogger
from hil.mcaplog.recover import RECOVERY_METADATA, recover
from hil.mcaplog.timing import TimingBatch
from hil.mcaplog.writer import RunLogWriter

ROOT = Path(__file__).resolve().parents[1]
DB = load_dbc()


def _frames(n: int, seed: int = 1):
    rng = random.Random(seed)
    enc = E2EEncoder(DB)
    out = []
    for i in range(n):
        if i % 7 == 6:
            out.append(can.Message(arbitration_id=0x555, data=bytes(rng.getrandbits(8) for _ in range(5)),
                                   is_extended_id=False, timestamp=1.7e9 + i * 1e-4))
        else:
            out.append(enc.encode("TRACKING_STATE", {"E_Y": rng.uniform(-1, 1), "DPSI_P": 0.0, "STEP": i % 65536},
                                  timestamp_s=1.7e9 + i * 1e-4))
    return out


def _write_log(path: Path, compression: str, chunk_size: int, n: int = 600) -> None:
    with RunLogWriter(path, segments=["ecu", "plant"], chunk_size=chunk_size, compression=compression) as w:
        for i, m in enumerate(_frames(n)):
            w.write_frame("ecu" if i % 3 else "plant", m)
            if i == n // 2:
                w.write_timing("plant", TimingBatch("plant", 1, 1000, [0, 1], [1, 2], [3, 4]))
                w.add_attachment("trace.csv", b"t_s,delay_s\n0,0.1\n", "text/csv")


def _record_spans(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of every top-level record, magic and footer magic included (opcode -1)."""
    spans = [(-1, 0, 8)]
    pos = 8
    while pos + 9 <= len(data) - 8:
        op, n = S._REC.unpack_from(data, pos)
        spans.append((op, pos, pos + 9 + n))
        pos += 9 + n
    spans.append((-1, len(data) - 8, len(data)))
    return spans


def _stock_read(path: Path) -> tuple[int, dict]:
    """Messages read through the summary by the mcap library (CRCs checked), per topic."""
    with open(path, "rb") as f:
        reader = mcap.reader.make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count
        topics: dict = {}
        for _, channel, _ in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    assert sum(topics.values()) == summary.statistics.message_count
    return summary.statistics.message_count, topics


def _raw_payloads(path: Path) -> dict[str, list[bytes]]:
    with read_run(path) as log:
        return {seg: [bytes(m.data) for m in log.frames(seg, order="file")] for seg in log.segments}


@pytest.mark.parametrize("compression, chunk_size", [("none", 4096), ("zstd", 4096), ("lz4", 1 << 20)])
def test_every_offset_class_recovers_to_a_valid_indexed_file(tmp_path, compression, chunk_size):
    full = tmp_path / "full.mcap"
    _write_log(full, compression, chunk_size)
    data = full.read_bytes()
    whole = _raw_payloads(full)
    spans = _record_spans(data)
    kinds = {op for op, _, _ in spans}
    assert {S.OP_HEADER, S.OP_SCHEMA, S.OP_CHANNEL, S.OP_CHUNK, S.OP_MESSAGE_INDEX, S.OP_ATTACHMENT,
            S.OP_METADATA, S.OP_DATA_END, S.OP_CHUNK_INDEX, S.OP_STATISTICS, S.OP_FOOTER} <= kinds
    # every record kind (first and last of each): at its start, one byte in, its middle, one byte short
    sample = {}
    for op, a, b in spans:
        sample.setdefault(op, []).append((a, b))
    picked = [r for rs in sample.values() for r in {rs[0], rs[-1]}]
    cuts = sorted({c for a, b in picked for c in (a, a + 1, (a + b) // 2, b - 1) if 0 <= c < len(data)})
    out = tmp_path / "out.mcap"
    for cut in cuts:  # inside the magic, the header, every schema/channel/chunk/index/summary record, the footer
        src = tmp_path / "cut.mcap"
        src.write_bytes(data[:cut])
        report = recover(src, out)
        n, topics = _stock_read(out)
        assert n == report.messages, cut
        with read_run(out) as log:
            assert log.complete and RECOVERY_METADATA in log.metadata
            got = {seg: [bytes(m.data) for m in log.frames(seg, order="file")] for seg in log.segments}
        for seg, frames in got.items():
            assert frames == whole[seg][: len(frames)], cut  # a prefix: nothing invented, nothing reordered
        # at least everything the crash-tolerant reader finds in the cut file
        try:
            crashed = _raw_payloads(src)
        except LogError:
            crashed = {}
        for seg, frames in crashed.items():
            assert len(got.get(seg, [])) >= len(frames), cut
    assert recover(full, out).was_complete and _raw_payloads(out) == whole


def test_a_chunk_cut_short_yields_its_complete_messages(tmp_path):
    full = tmp_path / "full.mcap"
    _write_log(full, "none", 1 << 20, n=2000)  # one big chunk, then the summary
    data = full.read_bytes()
    chunk = next((a, b) for op, a, b in _record_spans(data) if op == S.OP_CHUNK)
    src, out = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    src.write_bytes(data[: (chunk[0] + chunk[1]) // 2])
    report = recover(src, out)
    assert report.partial_chunk_messages > 500 and report.chunks == 0
    with read_run(src) as log:  # the reader alone cannot use a partial chunk
        assert sum(log.frame_counts().values()) == 0
    got = _raw_payloads(out)
    whole = _raw_payloads(full)
    assert sum(map(len, got.values())) > 250
    assert all(frames == whole[seg][: len(frames)] for seg, frames in got.items())


_FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def zstd_log(tmp_path_factory):
    p = tmp_path_factory.mktemp("rec") / "z.mcap"
    _write_log(p, "zstd", 2048)
    return p.read_bytes()


@_FUZZ
@given(frac=st.floats(0, 1), flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)),
                                              max_size=3))
def test_fuzz_truncated_or_damaged_files_recover_or_fail_in_one_line(tmp_path, zstd_log, frac, flips):
    buf = bytearray(zstd_log[: int(len(zstd_log) * frac)])
    for f, x in flips:
        if buf:
            buf[int(f * len(buf))] ^= x
    src, out = tmp_path / "f.mcap", tmp_path / "o.mcap"
    src.write_bytes(bytes(buf))
    try:
        report = recover(src, out)
    except LogError as exc:
        assert "\n" not in str(exc) and bytes(buf[:8]) != S.MAGIC[: min(8, len(buf))]
        return
    assert _stock_read(out)[0] == report.messages


def test_a_damaged_schema_record_never_leaves_a_channel_without_its_schema(tmp_path, zstd_log):
    """A flipped byte in a schema record's id registers the schema under another id: the channels naming the
    original id must be left out (their messages are orphans, reported), never written into a file the mcap
    library refuses ("no schema record found"). Every schema record of a crashed log (no summary repeats the
    schemas), in turn; the fuzz found it."""
    crashed = zstd_log[: len(zstd_log) * 2 // 3]
    schemas = [a for op, a, _ in _record_spans(crashed) if op == S.OP_SCHEMA]
    assert len(schemas) >= 10
    src, out = tmp_path / "f.mcap", tmp_path / "o.mcap"
    for a in schemas:
        buf = bytearray(crashed)
        buf[a + 9] ^= 0x55  # the low byte of the schema id (after opcode and record length)
        src.write_bytes(bytes(buf))
        report = recover(src, out)
        assert _stock_read(out)[0] == report.messages
        assert any("left out: its schema" in p for p in report.problems), report.problems


def test_hil_recover_cli(tmp_path):
    full = tmp_path / "run.mcap"
    _write_log(full, "zstd", 4096)
    data = full.read_bytes()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(data[: len(data) * 2 // 3])
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "hil.cli.main", "recover", str(crashed)]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "crashed.recovered.mcap"
    assert r.stdout.startswith("hil recover: ") and len(r.stdout.strip().splitlines()) == 1 and out.exists()
    _stock_read(out)
    again = subprocess.run(cmd, capture_output=True, text=True, env=env)  # never overwrites
    assert again.returncode == 2 and "exists" in again.stderr and len(again.stderr.strip().splitlines()) == 1
    (tmp_path / "text.mcap").write_text("not an mcap\n")
    bad = subprocess.run([*cmd[:-1], str(tmp_path / "text.mcap")], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "not an MCAP" in bad.stderr and "Traceback" not in bad.stderr


# -- the logger: bounded, counted, honest -------------------------------------------------------------


def test_a_full_queue_drops_counted_frames_and_the_file_says_so(tmp_path):
    name = f"drop-{uuid.uuid4().hex[:6]}"
    tx, rx = can.Bus(interface="virtual", channel=name), can.Bus(interface="virtual", channel=name)
    path = tmp_path / "run.mcap"
    w = RunLogWriter(path, segments={"ecu": f"virtual:{name}"}, flush_interval_s=0.05)
    write = w.write_frame
    gate = threading.Event()

    def slow_write(seg, msg):  # a writer that cannot keep up until the gate opens
        gate.wait()
        write(seg, msg)

    w.write_frame = slow_write
    flog = FrameLogger(w, {"ecu": rx}, max_backlog=100)
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=lambda: flog.run(stop_event=stop, on_ready=ready.set))
    th.start()
    assert ready.wait(10)
    frames = _frames(3000)
    for m in frames:
        tx.send(m)
    deadline = time.monotonic() + 20
    while rx.queue.qsize() if hasattr(rx, "queue") else False:  # the receive thread took every frame
        if time.monotonic() > deadline:
            break
        time.sleep(0.01)
    time.sleep(0.3)
    gate.set()
    stop.set()
    th.join(30)
    stats = w.finish()
    tx.shutdown()
    rx.shutdown()
    assert stats.dropped["ecu"] > 0 and stats.status == "dropped"
    assert stats.frames["ecu"] + stats.dropped["ecu"] == len(frames)  # every frame logged or counted
    assert stats.max_backlog <= 100 + flog.PRIORITY_HEADROOM
    with read_run(path) as log:
        assert log.run_summary["status"] == "dropped"
        assert int(log.run_summary["dropped.ecu"]) == stats.dropped["ecu"]
        status = log.logger_status()
        assert status["dropped"] == {"ecu": stats.dropped["ecu"]} and status["status"] == "dropped"
        assert sum(log.frame_counts().values()) == stats.frames["ecu"]


def test_status_messages_at_each_flush_survive_a_crash(tmp_path):
    path = tmp_path / "run.mcap"
    w = RunLogWriter(path, segments=["ecu"], flush_interval_s=1e-6, chunk_size=1 << 24)
    for m in _frames(50):
        w.write_frame("ecu", m)
    w.stats.dropped["ecu"] = 7  # as the FrameLogger reports them
    w.flush()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(path.read_bytes())
    w.finish()
    with read_run(crashed) as log:
        assert not log.complete
        status = log.logger_status()
        assert status["frames"] == {"ecu": 50} and status["dropped"] == {"ecu": 7}
        assert status["status"] == "dropped" and status["flushes"] >= 1
    with read_run(path) as log:
        assert log.run_summary["dropped_total"] == "7"
        records = [json.loads(p) for *_, p in log.messages([c.id for c in log.channels.values()
                                                             if c.topic == L.STATUS_TOPIC], order="file")]
        assert [r["flushes"] for r in records] == sorted(r["flushes"] for r in records)
