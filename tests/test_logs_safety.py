"""The crashes and hangs issue 11 found, each a regression test: damaged records counted, never a traceback or a hang.

Every claim is exact (counts, reasons, one-line messages). The hang cases run
under a SIGALRM watchdog whose bound is far above what the read takes, so a
regression fails instead of blocking the suite.
"""

from __future__ import annotations

import io
import signal
import struct
import subprocess
import sys
import zlib

import can
import pytest

from hil.can.codec import E2EEncoder, load_dbc
from hil.cli.main import main
from hil.errors import DbcError, LogError
from hil.logs.readers import open_log
from hil.logs.stream import decode_log

DB = load_dbc()


@pytest.fixture
def watchdog():
    def boom(*_):
        raise TimeoutError("the reader did not finish")

    signal.signal(signal.SIGALRM, boom)
    signal.setitimer(signal.ITIMER_REAL, 20.0)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0)


def _tracking(i: int) -> bytes:
    return bytes(E2EEncoder(DB).encode("TRACKING_STATE", {"E_Y": 0.1, "DPSI_P": 0.0, "STEP": i}).data)


def test_a_timestamp_beyond_int64_ns_is_a_counted_damaged_record(tmp_path, capsys):
    p = tmp_path / "big.log"
    p.write_text(f"(1700000000.000000) vcan1 110#{_tracking(1).hex()}\n(99999999999.000000) vcan0 110#D800000000000000\n"
                 f"(1700000000.001000) vcan1 110#{_tracking(2).hex()}\n")
    with open_log(p) as r:
        t = r.table()
        assert len(t) == 2 and r.stats.damaged == {"timestamp out of range": 1}
    assert main(["decode", str(p), "--out", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "timestamp out of range 1" in err and "Traceback" not in err


def test_a_blf_timestamp_beyond_int64_ns_is_a_counted_damaged_record(tmp_path):
    p = tmp_path / "big.blf"
    with can.BLFWriter(str(p)) as w:
        w.on_message_received(can.Message(timestamp=1700000000.0, arbitration_id=0x110, data=_tracking(1)))
        w.on_message_received(can.Message(timestamp=9_300_000_000.0, arbitration_id=0x110, data=_tracking(2)))
    with open_log(p) as r:
        t = r.table()
        assert len(t) == 1 and r.stats.damaged == {"timestamp out of range": 1}


def _blf_with_inner(tmp_path, objects: bytes) -> bytes:
    """A minimal BLF: python-can's header, one uncompressed container holding ``objects``."""
    with can.BLFWriter(str(tmp_path / "h.blf")) as w:
        w.on_message_received(can.Message(timestamp=1700000000.0, arbitration_id=0x110, data=_tracking(1)))
    header = (tmp_path / "h.blf").read_bytes()[:144]
    body = struct.pack("<H6xL4x", 0, len(objects)) + objects
    container = struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(body), 10) + body
    return header + container + bytes(len(container) % 4)


def test_a_blf_object_of_size_zero_with_an_unknown_header_version_does_not_hang(tmp_path, watchdog):
    # python-can's reader never advances past such an object (100 % CPU for ever); the stream drops it.
    msg = struct.pack("<4sHHLL", b"LOBJ", 32, 1, 48, 1) + struct.pack("<LHHQ", 2, 0, 0, 5_000) + \
        struct.pack("<HBBL8s", 1, 0, 8, 0x110, _tracking(3))
    stall = struct.pack("<4sHHLL", b"LOBJ", 16, 7, 0, 1)
    p = tmp_path / "stall.blf"
    p.write_bytes(_blf_with_inner(tmp_path, msg + stall + msg))
    with open_log(p) as r:
        frames = list(r)
        stats = r.stats
    assert len(frames) == 2 and stats.damaged["bad BLF object"] >= 1
    assert main(["decode", str(p), "--out", str(tmp_path / "o.csv")]) == 0


def test_a_blf_container_that_does_not_decompress_ends_the_read_with_a_note(tmp_path, watchdog):
    p = tmp_path / "z.blf"
    with can.BLFWriter(str(p)) as w:
        for i in range(50):
            w.on_message_received(can.Message(timestamp=1700000000.0 + i, arbitration_id=0x110, data=_tracking(i)))
    data = bytearray(p.read_bytes())
    data[144 + 40: 144 + 60] = bytes(20)
    p.write_bytes(bytes(data))
    try:
        with open_log(p) as r:
            list(r)
            assert r.stats.problems
    except LogError as exc:
        assert "\n" not in str(exc)


def test_decode_into_a_closed_pipe_exits_quietly(tmp_path):
    # The reader takes 1,000 bytes and goes away (as `head` does when it does not drain its input):
    # hil decode stops as coreutils' tools do, exit 141 (128 + SIGPIPE), nothing on stderr.
    p = tmp_path / "many.log"
    p.write_text("".join(f"(1700000000.{i:06d}) vcan1 110#{_tracking(i % 60000).hex()}\n" for i in range(60_000)))
    reader = f"{sys.executable} -c 'import os, sys; sys.stdin.buffer.read(1000); os._exit(0)'"
    res = subprocess.run(f"{sys.executable} -m hil.cli.main decode {p} 2>{tmp_path / 'err'} | {reader}; "
                         "echo ${PIPESTATUS[0]}", shell=True, executable="/bin/bash", capture_output=True, text=True,
                         timeout=300)
    assert res.stdout.strip() == "141" and (tmp_path / "err").read_text() == ""


def test_a_bad_dbc_error_is_one_short_escaped_line(tmp_path, capsys):
    dbc = tmp_path / "bad.dbc"
    dbc.write_bytes(b"BO_ 1 X: 8 A\n SG_ \x1b[2J\x07 garbage " + b"\x01\x02 nonsense " * 400_000)
    log = tmp_path / "c.log"
    log.write_text(f"(1700000000.0) vcan1 110#{_tracking(1).hex()}\n")
    assert main(["decode", str(log), "--dbc", str(dbc)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and len(err) < 600 and "\x1b" not in err and "\x07" not in err
    with pytest.raises(DbcError):
        decode_log(log, io.StringIO(), dbc=dbc)


def test_error_lines_about_damaged_records_are_escaped_and_short(tmp_path, capsys):
    p = tmp_path / "ctl.log"
    p.write_bytes(b"(1700000000.0) vcan1 110#" + _tracking(1).hex().encode() + b"\n\x1b[31mred\x07" + b"A" * 5000 + b"\n")
    assert main(["decode", str(p), "--out", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "\x1b" not in err and "\x07" not in err and max(map(len, err.splitlines())) < 1000
    assert "\\x1b[31mred\\x07" in err


@pytest.mark.parametrize("suffix", [".log", ".asc", ".trc", ".blf", ".mcap"])
def test_empty_and_garbage_files_are_one_line_errors(tmp_path, suffix, capsys):
    for i, content in enumerate((b"", b"\x00" * 100, zlib.compress(b"x" * 1000), b"LOGG" + bytes(300))):
        p = tmp_path / f"g{i}{suffix}"
        p.write_bytes(content)
        assert main(["decode", str(p), "--out", str(tmp_path / "o.csv")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in err[0] and err[0].startswith("hil decode: error:")
