"""Log readers: every format behind one interface, garbage counted not fatal, damage a one-line LogError.

Claims checked here are exact (counts, order, payloads); no timing.
"""

from __future__ import annotations

import os
import random

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can.codec import E2EEncoder, load_dbc
from hil.errors import ConfigError, LogError
from hil.logs.frames import time_ns_of
from hil.logs.readers import detect_format, open_log, parse_channel_map, parse_ids
from hil.mcaplog.writer import RunLogWriter

DB = load_dbc()
T0 = 1699999999.0


def _frames(n: int, seed: int = 0) -> list[tuple[str, can.Message]]:
    """``n`` rig frames alternating segments, 1 ms apart, with an extended ID and a remote frame mixed in."""
    rng = random.Random(seed)
    enc = E2EEncoder(DB)
    out = []
    for i in range(n):
        t = T0 + i * 1e-3
        seg = ("ecu", "plant")[i % 2]
        if i % 17 == 5:
            m = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes([i % 256, 1, 2]), timestamp=t)
        elif i % 23 == 7:
            m = can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=4, timestamp=t)
        else:
            m = enc.encode("TRACKING_STATE", {"E_Y": rng.uniform(-1, 1), "DPSI_P": 0.01, "STEP": i}, timestamp_s=t)
        m.channel = {"ecu": "vcan0", "plant": "vcan1"}[seg]
        out.append((seg, m))
    return out


def _write_with(writer_cls, path, frames):
    with writer_cls(str(path)) as w:
        for _, m in frames:
            w.on_message_received(m)


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and a.is_extended_id == b.is_extended_id
            and a.is_remote_frame == b.is_remote_frame and bytes(a.data or b"") == bytes(b.data or b""))


@pytest.mark.parametrize("fmt,writer", [("candump", can.CanutilsLogWriter), ("asc", can.ASCWriter),
                                        ("blf", can.BLFWriter)])
def test_python_can_files_read_back_frame_for_frame_with_segments(tmp_path, fmt, writer):
    # Claim: what python-can's writer wrote, our reader gives back -- same frames, same
    # order, vcan0/vcan1 mapped to ecu/plant (the channel numbering of each format).
    frames = _frames(120)
    p = tmp_path / f"x.{ {'candump': 'log'}.get(fmt, fmt)}"
    _write_with(writer, p, frames)
    with open_log(p) as r:
        assert r.format == fmt
        got = list(r)
        assert r.stats.skipped_lines == 0
    assert len(got) == len(frames)
    for (seg, m), (seg2, m2) in zip(frames, got):
        assert seg2 == seg
        assert _same_frame(m, m2)


def test_trc_reads_back_data_frames(tmp_path):
    # python-can's TRC writer drops remote frames ("not implemented"); every data frame comes back.
    frames = [(s, m) for s, m in _frames(60) if not m.is_remote_frame]
    p = tmp_path / "x.trc"
    _write_with(can.TRCWriter, p, frames)
    with open_log(p) as r:
        got = list(r)
    assert [(s, m.arbitration_id, bytes(m.data)) for s, m in frames] == \
           [(s, m.arbitration_id, bytes(m.data)) for s, m in got]


def test_hand_made_candump_with_garbage_lines_counts_and_skips_them(tmp_path):
    # Claim: garbage lines are counted (exactly) and skipped; every valid line is a frame.
    good = ["(1699999999.123456) vcan0 123#DEADBEEF", "(1699999999.124456) vcan1 110#00", "(1699999999.2) can0 1ABCDEF0#",
            "(1699999999.3) vcan0 123#R", "(1699999999.4) vcan0 123#R4", "(1699999999.5) vcan0 321#0011 R",
            "(1699999999.6) vcan0 321##1AABB"]
    garbage = ["hello world", "(1699999999.7) vcan0 12G#00", "(abc) vcan0 123#00", "(1.0) vcan0 123#ABC",
               "(1.0) vcan0 1234#00", "\x00\x01\x02 binary", "(1.0) vcan0 123#" + "00" * 9, "123#00"]
    lines = [good[0], garbage[0], good[1], garbage[1], "", good[2], garbage[2], garbage[3], good[3], garbage[4],
             good[4], garbage[5], good[5], garbage[6], garbage[7], "   ", good[6]]
    p = tmp_path / "g.log"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with open_log(p) as r:
        got = list(r)
        stats = r.stats
    assert len(got) == len(good)
    assert stats.skipped_lines == len(garbage)
    assert stats.skipped[0][0] == 2  # line numbers are 1-based, the first garbage is line 2
    m = got[0].message
    assert (m.arbitration_id, bytes(m.data), m.channel, got[0].segment) == (0x123, bytes.fromhex("DEADBEEF"), "vcan0", "ecu")
    assert got[2].message.is_extended_id and got[2].segment == "can0"
    assert got[3].message.is_remote_frame and got[4].message.dlc == 4
    assert got[6].message.is_fd and bytes(got[6].message.data) == b"\xaa\xbb"
    assert any("skipped 8" in n for n in stats.notes(p))


def test_time_ns_keeps_the_float_timestamp_without_the_ts_times_1e9_rounding():
    # 1699999999.123456 * 1e9 as a double has a spacing of 256 ns; splitting the seconds off does not.
    ts = 1699999999.123456
    assert abs(time_ns_of(ts) - 1699999999123456000) <= 120  # the float itself is within 0.12 us
    assert time_ns_of(1000.000001) == 1000000001000


def _small_mcap(path, n=50):
    with RunLogWriter(path, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}) as w:
        for seg, m in _frames(n):
            w.write_frame(seg, m)


@pytest.mark.parametrize("kind", ["flags", "plain", "fd"])
def test_mcap_table_fast_path_equals_frame_iteration(tmp_path, kind):
    # Claim: the bulk-parsed table and the per-frame reader agree frame for frame (time order),
    # whichever parser the records take: all flags false (lean), some true, or a CAN FD record
    # (not the writer's common form: parsed as JSON).
    p = tmp_path / "run.mcap"
    frames_in = _frames(200)
    if kind == "plain":
        frames_in = [(s, m) for s, m in frames_in if not (m.is_extended_id or m.is_remote_frame)]
    with RunLogWriter(p, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}) as w:
        for seg, m in frames_in:
            w.write_frame(seg, m)
        if kind == "fd":
            w.write_frame("ecu", can.Message(timestamp=T0 + 0.5, arbitration_id=0x321, is_fd=True,
                                             data=bytes(range(12)), is_extended_id=False))
    n = len(frames_in) + (kind == "fd")
    with open_log(p) as r:
        frames = list(r)
        t = r.table()
    assert len(t) == len(frames) == n
    if kind == "fd":
        (i,) = np.flatnonzero(t.is_fd)
        assert t.data(int(i)) == bytes(range(12)) and t.length[i] == 12
    for i, (seg, m) in enumerate(frames):
        assert t.segment_names()[i] == seg
        assert t.data(i) == bytes(m.data or b"")
        assert int(t.arbitration_id[i]) == m.arbitration_id
        assert bool(t.is_remote_frame[i]) == m.is_remote_frame
        assert t.timestamp_s[i] == m.timestamp
    assert bool(np.all(np.diff(t.time_ns) >= 0))


def test_mcap_truncated_or_corrupt_is_a_log_error_or_a_recovered_prefix(tmp_path):
    p = tmp_path / "run.mcap"
    _small_mcap(p, 400)
    data = p.read_bytes()
    for cut in (4, 40, len(data) // 3, len(data) - 30):
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        try:
            with open_log(q) as r:
                n = len(r.table())
        except LogError as exc:
            assert "\n" not in str(exc)
        else:
            assert n <= 400
    q = tmp_path / "garbage.mcap"
    q.write_bytes(b"not an mcap at all" * 10)
    with pytest.raises(LogError, match="not an MCAP"):
        open_log(q)


def test_truncated_blf_yields_a_prefix_and_notes_the_damage(tmp_path):
    frames = _frames(300)
    p = tmp_path / "x.blf"
    _write_with(can.BLFWriter, p, frames)
    data = p.read_bytes()
    q = tmp_path / "cut.blf"
    q.write_bytes(data[: len(data) // 2])
    # Claim: the frames before the cut come back unchanged, and the cut is noted
    # (the header's file size says how long the file should be).
    with open_log(q) as r:
        got = list(r)
        problems = r.stats.problems
    assert 0 < len(got) < len(frames)
    for (_, a), (_, b) in zip(frames, got):
        assert _same_frame(a, b)
    assert len(problems) == 1 and "cut short" in problems[0]
    q.write_bytes(b"LOGG" + bytes(range(200)))
    with pytest.raises(LogError):
        list(open_log(q))


def test_empty_and_missing_files(tmp_path):
    p = tmp_path / "empty.log"
    p.write_text("")
    with open_log(p) as r:
        assert list(r) == [] and r.stats.skipped_lines == 0
    with pytest.raises(LogError, match="no such file"):
        open_log(tmp_path / "nope.log")
    with pytest.raises(LogError, match="unknown log format"):
        q = tmp_path / "x.bin"
        q.write_bytes(b"\x07\x08 stuff")
        detect_format(q)


def test_format_detected_from_content_without_suffix(tmp_path):
    p = tmp_path / "capture"
    p.write_text("(1.5) vcan0 123#00\n")
    assert detect_format(p) == "candump"
    q = tmp_path / "run"
    _small_mcap(q.with_suffix(".mcap"), 5)
    q.write_bytes(q.with_suffix(".mcap").read_bytes())
    assert detect_format(q) == "mcap"


def test_channel_map_and_id_parsing_check_their_input():
    assert parse_channel_map("vcan0=ecu, can1=plant") == {"vcan0": "ecu", "can1": "plant"}
    assert parse_ids("0x110, 272,0x1ABCDEF0") == [0x110, 272, 0x1ABCDEF0]
    for bad in ("vcan0", "=ecu", "a="):
        with pytest.raises(ConfigError):
            parse_channel_map(bad)
    for bad in ("0x2FFFFFFF", "zz", "-1"):
        with pytest.raises(ConfigError):
            parse_ids(bad)


# ------------------------------------------------------------------ fuzz: no reader raises anything but LogError

_line = st.one_of(
    st.text(max_size=60),
    st.builds(lambda t, c, i, d: f"({t}) {c} {i}#{d}", st.floats(allow_nan=True, allow_infinity=True).map(str),
              st.sampled_from(["vcan0", "can1", "x", ""]), st.text("0123456789ABCDEFG", max_size=9),
              st.text("0123456789abcdefR#", max_size=20)),
    st.sampled_from(["date Mon Jan 01 00:00:00.000 2024", "base hex  timestamps absolute",
                     "internal events logged", "Begin Triggerblock", " 0.001 1  110  Rx   d 8 00 11 22 33 44 55 66 77",
                     " 0.002 1  110  Rx   d 2 ZZ", ";$FILEVERSION=2.1", ";$STARTTIME=45244.9",
                     ";$COLUMNS=N,O,T,B,I,d,R,L,D", "      1         1.000 DT  1     0110 Rx -  2    00 01",
                     "End TriggerBlock"]),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_line, max_size=25), fmt=st.sampled_from(["candump", "asc", "trc"]))
def test_fuzz_text_readers_only_frames_skips_or_log_error(tmp_path, lines, fmt):
    p = tmp_path / f"f.{ {'candump': 'log'}.get(fmt, fmt)}"
    p.write_text("\n".join(lines), encoding="utf-8", errors="replace")
    try:
        with open_log(p) as r:
            frames = list(r)
            t = open_log(p).table()
    except LogError as exc:
        assert "\n" not in str(exc)
        return
    assert len(t) == len(frames)
    for seg, m in frames:
        assert 0 <= m.arbitration_id <= 0x1FFFFFFF and isinstance(seg, str)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=600), magic=st.sampled_from([b"", b"LOGG", b"\x89MCAP0\r\n"]),
       suffix=st.sampled_from([".blf", ".mcap"]))
def test_fuzz_binary_readers_only_frames_or_log_error(tmp_path, data, magic, suffix):
    p = tmp_path / f"f{suffix}"
    p.write_bytes(magic + data)
    try:
        with open_log(p) as r:
            t = r.table()
        assert len(t) >= 0
    except LogError as exc:
        assert "\n" not in str(exc)


def test_two_process_read_gives_the_same_table(tmp_path):
    # Claim: splitting the read at a chunk boundary between this process and a forked
    # worker changes nothing: same rows, same order, same channels.
    p = tmp_path / "run.mcap"
    frames = _frames(3000)
    with RunLogWriter(p, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}, chunk_size=8192) as w:
        for seg, m in frames:
            w.write_frame(seg, m)
    with open_log(p) as r:
        from hil.logs import mcap_columns

        assert mcap_columns._split_time(r.run) is not None  # enough chunks: the split really happens
        one = r.table(parallel=False)
        two = r.table(parallel=True)
        lean = r.table(parallel=True, exact_timestamps=False)
    assert len(one) == len(two) == 3000
    for c in one._COLUMNS:
        assert np.array_equal(getattr(one, c), getattr(two, c)), c
    assert one.channels == two.channels and one.segments == two.segments
    # Without the float timestamps, the log time stands in: the same instant to 0.25 us.
    assert np.max(np.abs(lean.timestamp_s - one.timestamp_s)) <= 2.0 ** -22


def test_a_damaged_asc_line_that_starts_like_time_channel_is_counted(tmp_path):
    # Issue 11: such a line was dropped without being counted (python-can skips what it cannot split).
    head = ("date Tue Nov 14 22:13:19.000 2023\nbase hex  timestamps absolute\ninternal events logged\n"
            "Begin Triggerblock Tue Nov 14 22:13:19.000 2023\n   0.000000 Start of measurement\n")
    body = ["   0.001000 1  110             Rx   d 8 D8 00 00 00 00 00 00 00",
            "   0.002000 1  110             Rx   d 8 D8 00 00",          # fewer bytes than its DLC
            "   0.003000 1  11G             Rx   d 2 00 01",             # not a hex ID
            "   0.004000 1  garbage that is no frame",                   # "time channel" and then nothing
            "   0.005000 1  Statistic: D 0 R 0 XD 0 XR 0 E 0 O 0 B 0.00%",  # a known event: not damage
            "   0.006000 2  111             Rx   d 1 42"]
    p = tmp_path / "d.asc"
    p.write_text(head + "\n".join(body) + "\nEnd TriggerBlock\n")
    with open_log(p) as r:
        frames = list(r)
        stats = r.stats
    assert [f.message.arbitration_id for f in frames] == [0x110, 0x111]
    assert stats.damaged == {"payload shorter than its dlc": 1, "bad id": 1, "not a frame line": 1}
    assert [n for n, _, _ in stats.skipped] == [7, 8, 9]
