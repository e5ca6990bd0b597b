"""Exact round trips through every export format, checked with python-can's readers and can-utils' converters.

Claims: ``hil export`` writes exactly the frames its summary says (``wrote N,
left out M (reason)`` equals what python-can reads back from the file); every
frame keeps its ID, ID type, flags and payload; timestamps come back within
the format's resolution -- 0.5 us for the text formats (six decimals of a
second / three of a millisecond; the start time on a whole second, exact),
1 ns for BLF (integer ns from a millisecond start) -- plus one float rounding
(2**-22 s at today's epoch), also when the first frame's millisecond is < 100
(python-can's ASC writer shifted such files by +0.414 s).
"""

from __future__ import annotations

import re
import shutil
import subprocess

import can
import numpy as np
import pytest

from hil.cli.main import main
from hil.logs.export import export_log
from hil.logs.readers import open_log

ULP = 2.0 ** -22
TOL = {"candump": 0.5e-6 + ULP, "asc": 0.5e-6 + ULP, "trc": 0.5e-6 + ULP, "blf": 1e-9 + ULP}
_CANDUMP_L = re.compile(r"^\(\d+\.\d{6}\) \S+ (?:[0-9A-F]{3}|[0-9A-F]{8})#(?:(?:[0-9A-F]{2})*|R[0-8]?|#[0-9A-F](?:[0-9A-F]{2})*)$")


def _frames(t0: float) -> list[str]:
    """A candump -L log with every frame kind on three channels."""
    kinds = ["110#D800000000000000", "1ABCDEF0#0102", "123#R4", "321##1" + "AB" * 12, "20000080#0000000000000000",
             "7FF#", "00000001#DEADBEEF", "456#R", "655##3" + "01" * 64, "100#00112233445566"]
    lines = []
    for i in range(60):
        t = t0 + i * 0.0137 + (i % 7) * 1.3e-6
        chan = ("vcan0", "vcan1", "can7")[i % 3]
        lines.append(f"({t:.6f}) {chan} {kinds[i % len(kinds)]}")
    return lines


@pytest.fixture(params=[1699999999.012345, 1700000000.987654, 1700000005.000001], ids=["ms012", "ms987", "ms000"])
def source(request, tmp_path):
    p = tmp_path / "src.log"
    p.write_text("\n".join(_frames(request.param)) + "\n")
    return p


def _key(m: can.Message):
    data = b"" if m.is_remote_frame or m.is_error_frame else bytes(m.data or b"")
    return (m.is_error_frame, m.arbitration_id if not m.is_error_frame else 0, m.is_extended_id and not m.is_error_frame,
            m.is_remote_frame, m.is_fd, bool(m.bitrate_switch) if m.is_fd else False, data)


_PYCAN = {"candump": lambda p: can.CanutilsLogReader(str(p)), "asc": lambda p: can.ASCReader(str(p), relative_timestamp=False),
          "blf": lambda p: can.BLFReader(str(p)), "trc": lambda p: can.TRCReader(str(p))}


@pytest.mark.parametrize("fmt", ["candump", "asc", "blf", "trc"])
def test_export_holds_exactly_what_it_says_read_by_python_can(tmp_path, source, fmt):
    out = tmp_path / f"x.{ {'candump': 'log'}.get(fmt, fmt)}"
    summary = export_log(source, fmt, out)
    with open_log(source) as r:
        src = [m for _, m in r]
    back = list(_PYCAN[fmt](out))
    assert summary.frames == len(back)
    assert summary.frames + summary.skipped == len(src)
    if fmt == "trc":  # TRC 2.1 as python-can reads it has no error frames: left out, and said so
        assert summary.left_out == {"error frames (python-can's TRC reader does not read TRC error frames)":
                                    sum(m.is_error_frame for m in src)}
        src = [m for m in src if not m.is_error_frame]
    else:
        assert summary.skipped == 0 and summary.left_out == {}
    assert len(back) == len(src)
    for a, b in zip(src, back):
        if fmt == "asc" and a.is_error_frame:  # an ASC error frame holds no ID or data
            assert b.is_error_frame
        elif fmt == "candump" and a.is_error_frame:  # python-can reads the error class into nothing
            assert b.is_error_frame
        else:
            assert _key(a) == _key(b), (fmt, a, b)
        if a.is_remote_frame and fmt != "candump" or (fmt == "candump" and a.is_remote_frame and a.dlc):
            assert b.dlc == a.dlc
        assert abs(b.timestamp - a.timestamp) <= TOL[fmt], (fmt, a.timestamp, b.timestamp)


@pytest.mark.parametrize("fmt", ["candump", "asc", "blf", "trc"])
def test_export_then_our_reader_gives_the_same_segments_and_frames(tmp_path, source, fmt):
    out = tmp_path / f"y.{ {'candump': 'log'}.get(fmt, fmt)}"
    summary = export_log(source, fmt, out)
    with open_log(source) as r:
        a = r.table()
    with open_log(out) as r:
        b = r.table()
        assert r.stats.skipped_lines == 0 and not r.stats.problems
    keep = ~a.is_error_frame if fmt == "trc" else np.ones(len(a), dtype=bool)
    a = a.take(keep)
    assert len(b) == len(a) == summary.frames
    assert b.segment_names()[: len(a)] == [{"can7": "7" if fmt in ("asc", "blf") else ("8" if fmt == "trc" else "can7")}.get(s, s)
                                           for s in a.segment_names()]
    assert np.max(np.abs(b.timestamp_s - a.timestamp_s)) <= TOL[fmt]
    same = ~a.is_error_frame
    for col in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_fd", "bitrate_switch", "length", "payload"):
        assert np.array_equal(getattr(a, col)[same], getattr(b, col)[same]), (fmt, col)


def test_candump_export_is_what_candump_prints(tmp_path, source):
    out = tmp_path / "c.log"
    export_log(source, "candump", out)
    lines = out.read_text().splitlines()
    assert all(_CANDUMP_L.match(line) for line in lines), [x for x in lines if not _CANDUMP_L.match(x)][:3]
    assert not any(line.endswith((" R", " T")) for line in lines)
    assert out.read_text() == source.read_text()  # what candump wrote, candump -> candump keeps byte for byte


def test_asc_export_of_a_first_millisecond_below_100_is_not_shifted(tmp_path):
    # The case: python-can's ASCWriter writes 46 ms as ".46" and every time moves +0.414 s.
    src = tmp_path / "s.log"
    src.write_text("(1700000000.046000) vcan0 110#00\n(1700000000.050123) vcan1 111#01\n")
    export_log(src, "asc", tmp_path / "s.asc")
    assert "Begin Triggerblock" in (tmp_path / "s.asc").read_text()
    with open_log(tmp_path / "s.asc") as r:
        ts = [m.timestamp for _, m in r]
    assert np.max(np.abs(np.array(ts) - [1700000000.046, 1700000000.050123])) <= TOL["asc"]


def test_out_of_order_frames_before_the_start_are_left_out_and_counted(tmp_path):
    src = tmp_path / "o.log"
    src.write_text("(1700000001.500000) vcan0 110#00\n(1700000000.200000) vcan0 110#01\n(1700000001.600000) vcan0 110#02\n")
    for fmt in ("asc", "trc", "blf"):
        s = export_log(src, fmt, tmp_path / f"o.{fmt}")
        assert (s.frames, s.skipped) == (2, 1) and "left out 1 (1 stamped before the file's start time)" in s.line()
        assert len(list(_PYCAN[fmt](tmp_path / f"o.{fmt}"))) == 2
    c = export_log(src, "candump", tmp_path / "o2.log")  # candump keeps every time as it is, in file order
    assert c.frames == 3 and (tmp_path / "o2.log").read_text() == src.read_text()


def test_cli_export_line_says_what_was_left_out(tmp_path, source, capsys):
    assert main(["export", str(source), "--to", "trc", "--out", str(tmp_path / "z.trc")]) == 0
    out = capsys.readouterr().out
    n_err = sum("#20000080" in line or line.split()[2].startswith("20000080") for line in source.read_text().splitlines())
    assert f"left out {n_err} ({n_err} error frames" in out


# ------------------------------------------------------------------ can-utils (Debian can-utils, installed by rig/setup)

needs_can_utils = pytest.mark.skipif(shutil.which("log2asc") is None or shutil.which("asc2log") is None,
                                     reason="can-utils' log2asc/asc2log not installed (rig/setup installs them)")


def _rel(ts):
    ts = np.asarray(ts, dtype=float)
    return ts - ts[0]


@needs_can_utils
def test_can_utils_log2asc_reads_our_candump_frame_for_frame(tmp_path, source):
    ours = tmp_path / "e.log"
    export_log(source, "candump", ours)
    asc = tmp_path / "e.asc"
    subprocess.run(["log2asc", "-I", str(ours), "-O", str(asc), "vcan0", "vcan1", "can7"], check=True)
    with open_log(ours) as r:
        a = [m for _, m in r]
    with open_log(asc) as r:
        b = [m for _, m in r]
        assert r.stats.skipped_lines == 0
    assert len(a) == len(b)
    # log2asc dates the file to the first frame's whole second and counts offsets from the frame: compare offsets
    assert np.max(np.abs(_rel([m.timestamp for m in a]) - _rel([m.timestamp for m in b]))) <= 2 * TOL["asc"]
    for x, y in zip(a, b):
        if not x.is_error_frame:
            assert _key(x) == _key(y)
        assert x.is_error_frame == y.is_error_frame


@needs_can_utils
def test_can_utils_asc2log_reads_our_asc_frame_for_frame(tmp_path, source):
    asc = tmp_path / "f.asc"
    export_log(source, "asc", asc)
    res = subprocess.run(["asc2log", "-I", str(asc)], check=True, capture_output=True, text=True)
    log = tmp_path / "f.log"
    log.write_text(res.stdout)
    with open_log(source) as r:
        a = [m for _, m in r]
    with open_log(log) as r:
        b = [m for _, m in r]
        assert r.stats.skipped_lines == 0
    assert len(b) == len(a) and sum(m.is_fd for m in b) == sum(m.is_fd for m in a) > 0
    # its absolute time needs the German locale for the date line: compare offsets
    assert np.max(np.abs(_rel([m.timestamp for m in a]) - _rel([m.timestamp for m in b]))) <= 2 * TOL["asc"]
    for x, y in zip(a, b):
        assert x.is_error_frame == y.is_error_frame
        if not x.is_error_frame:
            assert _key(x) == _key(y)
