"""Decoding: the vectorized decoder equals cantools, CSV/JSONL carry exact values, and format round trips keep them.

Values are compared exactly (the decoder does cantools' own float operations);
timestamps within each format's stated resolution (derivations at each use).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re

import can
import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.can.codec import E2EEncoder, load_dbc
from hil.cli.main import main
from hil.logs.decode import Decoder, MessageDecoder, column_names
from hil.logs.sinks import write_csv, write_jsonl
from hil.logs.stream import decode_log
from hil.logs.export import export_log
from hil.logs.frames import FrameTableBuilder
from hil.logs.readers import open_log
from hil.logs.synth import lockstep_run_mcap

DB = load_dbc()

MIXED_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 100 MIX: 8 A
 SG_ le_u12 : 0|12@1+ (1,0) [0|4095] "" A
 SG_ le_s9 : 12|9@1- (0.5,-3) [-131|125] "m" A
 SG_ be_u10 : 31|10@0+ (2,1) [1|2047] "" A
 SG_ be_s7 : 45|7@0- (0.01,0) [-0.64|0.63] "rad" A
 SG_ bit : 63|1@1+ (1,0) [0|1] "" A
BO_ 101 FLT: 8 A
 SG_ f32 : 0|32@1- (1,0) [0|0] "" A
 SG_ f32b : 32|32@1- (2,0.5) [0|0] "" A
BO_ 102 DBL: 8 A
 SG_ f64 : 0|64@1- (1,0) [0|0] "" A
BO_ 103 WIDE: 8 A
 SG_ u64 : 0|64@1+ (1,0) [0|0] "" A
BO_ 104 S63: 8 A
 SG_ s63 : 0|63@1- (1,0) [0|0] "" A
 SG_ top : 63|1@1+ (1,0) [0|1] "" A
BO_ 105 SHORT: 3 A
 SG_ x : 0|20@1- (0.001,0) [-524.288|524.287] "V" A
 SG_ y : 20|4@1+ (1,0) [0|15] "" A
BO_ 106 MUX: 8 A
 SG_ sel M : 0|8@1+ (1,0) [0|255] "" A
 SG_ a m0 : 8|16@1+ (1,0) [0|65535] "" A
 SG_ b m1 : 8|16@1- (0.1,0) [-3276.8|3276.7] "" A
BO_ 2147483748 EXT: 8 A
 SG_ z : 7|16@0+ (3,-7) [0|0] "" A
SIG_VALTYPE_ 101 f32 : 1;
SIG_VALTYPE_ 101 f32b : 1;
SIG_VALTYPE_ 102 f64 : 2;
"""
MIXED = cantools.database.load_string(MIXED_DBC, database_format="dbc", strict=True)


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b and type(a) is type(b)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=8, max_size=8), which=st.integers(0, 100))
def test_vectorized_decoder_equals_cantools_on_any_payload(data, which):
    # Claim: identical values and types to cantools' decode(decode_choices=False) for every
    # layout (Intel/Motorola, signed, IEEE float32/64, 1..64 bits, short frames, integer scale).
    for db in (DB, MIXED):
        msgs = [m for m in db.messages if not m.is_multiplexed()]
        m = msgs[which % len(msgs)]
        payload = data[: m.length]
        ref = m.decode(payload, decode_choices=False, scaling=True)
        got = MessageDecoder(m).decode(payload)
        assert set(ref) == set(got)
        for k in ref:
            assert _same(ref[k], got[k]), (m.name, k, ref[k], got[k])


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([100, 101, 102, 103, 104, 105, 106, 0x555]), st.binary(max_size=8)),
                max_size=40))
def test_decode_table_equals_cantools_frame_by_frame_and_counts_the_rest(frames):
    # Claim: decode_table decodes exactly the frames cantools decodes with the right length,
    # in table order, multiplexed ones too (absent signals NaN), and counts the rest.
    b = FrameTableBuilder()
    for i, (fid, data) in enumerate(frames):
        b.add("s", can.Message(timestamp=1.0 + i, arbitration_id=fid, data=data, is_extended_id=False))
    table = b.build()
    dl = Decoder(MIXED).decode_table(table)
    expect_rows: dict[str, list] = {}
    unknown = wrong = bad = 0
    for i, (fid, data) in enumerate(frames):
        try:
            m = MIXED.get_message_by_frame_id(fid)
        except KeyError:
            unknown += 1
            continue
        if len(data) != m.length:
            wrong += 1
            continue
        try:
            ref = m.decode(data, decode_choices=False, scaling=True)
        except cantools.database.errors.DecodeError:  # e.g. a multiplexer value the DBC does not define
            bad += 1
            continue
        expect_rows.setdefault(m.name, []).append((i, ref))
    assert sum(dl.unknown_ids.values()) == unknown
    assert sum(dl.wrong_length.values()) == wrong
    assert sum(dl.undecodable.values()) == bad
    for name, rows in expect_rows.items():
        cols = dl.messages[name]
        assert cols.rows.tolist() == [i for i, _ in rows]
        for k, (_, ref) in enumerate(rows):
            for sig in cols.values:
                got = cols.values[sig][k].item()
                if sig not in ref:  # a multiplexed signal of another multiplexer value
                    assert math.isnan(got)
                else:
                    assert _same(float(ref[sig]) if isinstance(got, float) else ref[sig], got)


def test_csv_header_has_units_and_qualifies_shared_names():
    decs = [MessageDecoder(DB.get_message_by_name(n)) for n in ("STEERING_CMD", "TRACKING_STATE")]
    heads = [h for _, _, h in column_names(decs)]
    assert "E_Y [m]" in heads and "DELTA_F [rad]" in heads and "DELTA_F_RATE [rad/s]" in heads
    assert "TRACKING_STATE.STEP" in heads and "STEERING_CMD.STEP" in heads and "MODE" in heads


def test_hand_made_candump_decodes_to_the_values_encoded_with_cantools(tmp_path):
    # Claim: a candump -L file (as can-utils writes it) decodes to exactly what cantools
    # decodes from each payload, and to the encoded physical value within half a DBC step.
    enc = E2EEncoder(DB)
    rows = []
    values = [(0.123456, -0.5, 7), (-3.21, 0.0, 8), (5.0, 0.7, 9)]
    for k, (ey, dpsi, step) in enumerate(values):
        m = enc.encode("TRACKING_STATE", {"E_Y": ey, "DPSI_P": dpsi, "STEP": step})
        rows.append(f"(1699999999.{123456 + k * 1000:06d}) vcan1 {m.arbitration_id:03X}#{bytes(m.data).hex().upper()}")
    cmd = enc.encode("STEERING_CMD", {"MODE": "MCDOB_PID", "DELTA_F": -0.01234, "DELTA_F_RATE": 0.5, "STEP": 9})
    rows.append(f"(1699999999.200000) vcan0 100#{bytes(cmd.data).hex().upper()}")
    rows.append("(1699999999.300000) vcan0 555#0011")  # not in the DBC
    p = tmp_path / "capture.log"
    p.write_text("\n".join(rows) + "\n")
    out = io.StringIO()
    summary = decode_log(p, out)
    assert summary.rows == 4 and summary.frames == 5
    assert any("unknown id 0x555: 1 frame" in n for n in summary.notes)
    got = list(csv.DictReader(io.StringIO(out.getvalue())))
    msg = DB.get_message_by_name("TRACKING_STATE")
    q = msg.get_signal_by_name("E_Y").scale
    for row, (ey, _, step), line in zip(got, values, rows):
        ref = msg.decode(bytes.fromhex(line.split("#")[1]), decode_choices=False)
        assert float(row["E_Y [m]"]) == ref["E_Y"]
        assert abs(float(row["E_Y [m]"]) - ey) <= q / 2 + 1e-12
        assert int(row["TRACKING_STATE.STEP"]) == step and row["segment"] == "plant" and row["message"] == "TRACKING_STATE"
        assert row["timestamp_s"] == repr(float(line[1:18]))
    assert float(got[3]["DELTA_F [rad]"]) == DB.get_message_by_name("STEERING_CMD").decode(bytes(cmd.data))["DELTA_F"]
    assert got[3]["id"] == "0x100" and got[3]["MODE"] == "2"


# ------------------------------------------------------------------ round trips through the export formats



@pytest.fixture(scope="module")
def rig_mcap(tmp_path_factory, scenario_toml):
    d = tmp_path_factory.mktemp("decode")
    (d / "s.toml").write_text(scenario_toml("logs_decode", tables="[delay]\nfwd_s = 0.01\n"))
    _, path = lockstep_run_mcap(d / "s.toml", d / "run.mcap", n_steps=600, t0_s=1.7e9)
    return path


def _decoded(path):
    with open_log(path) as r:
        t = r.table()
    return t, Decoder(DB).decode_table(t)


# Timestamp error of each format, absolute and relative to the first frame. The run is
# stamped at a real epoch (1.7e9 s: BLF takes earlier times for relative ones), where a float
# timestamp resolves ULP = 2**-22 s = 0.24 us, so every parse adds up to ULP/2.
#   candump: "%f" rounds to 0.5 us                      -> abs 0.5 us + ULP/2, rel twice that
#   ASC:     offsets "%9.6f" (0.5 us) from a header start in whole ms -> rel 0.5 us + ULP, abs 1 ms + that
#   BLF:     integer-ns offsets from a ms start           -> abs 1 ns + ULP, rel twice that
#   TRC:     ms offsets with 3 decimals (0.5 us), start a float day count (ulp 0.3 us) -> abs 0.5 + 0.3 us + ULP
ULP = 2.0 ** -22
TOL = {"candump": (2 * (0.5e-6 + ULP / 2), 0.5e-6 + ULP / 2), "asc": (0.5e-6 + ULP, 1e-3 + 0.5e-6 + ULP),
       "blf": (2 * (1e-9 + ULP), 1e-9 + ULP), "trc": (2 * (0.5e-6 + ULP), 0.5e-6 + 0.3e-6 + ULP)}


@pytest.mark.parametrize("fmt", ["candump", "asc", "blf", "trc"])
def test_export_then_decode_gives_the_mcap_values(tmp_path, rig_mcap, fmt):
    # Claim: rig MCAP -> export -> decode: the same frames on the same segments with the same
    # physical values (exactly), times within the format's resolution (TOL).
    out = tmp_path / f"run.{ {'candump': 'log'}.get(fmt, fmt)}"
    summary = export_log(rig_mcap, fmt, out)
    t0, d0 = _decoded(rig_mcap)
    t1, d1 = _decoded(out)
    assert summary.frames == len(t0) == len(t1)
    assert t1.segment_names() == t0.segment_names()
    assert set(d1.messages) == set(d0.messages)
    for name, c0 in d0.messages.items():
        c1 = d1.messages[name]
        assert c1.rows.tolist() == c0.rows.tolist()
        for sig, v in c0.values.items():
            assert np.array_equal(c1.values[sig], v), (name, sig)
    rel_tol, abs_tol = TOL[fmt]
    rel0 = (t0.time_ns - t0.time_ns[0]) / 1e9
    rel1 = (t1.time_ns - t1.time_ns[0]) / 1e9
    assert np.max(np.abs(rel1 - rel0)) <= rel_tol
    assert np.max(np.abs(t1.timestamp_s - t0.timestamp_s)) <= abs_tol


def test_jsonl_lines_are_json_with_units_and_exact_values(rig_mcap):
    t, d = _decoded(rig_mcap)
    out = io.StringIO()
    n = write_jsonl(d, out)
    lines = out.getvalue().splitlines()
    assert n == len(lines) == d.decoded_frames
    first = json.loads(lines[0])
    assert set(first) == {"timestamp_s", "segment", "channel", "id", "is_extended_id", "message", "signals", "units"}
    ts = d.messages["TRACKING_STATE"]
    k = int(np.flatnonzero(np.sort(np.concatenate([c.rows for c in d.messages.values()])) == ts.rows[5])[0])
    rec = json.loads(lines[k])
    assert rec["message"] == "TRACKING_STATE" and rec["units"]["E_Y"] == "m"
    assert rec["signals"]["E_Y"] == ts.values["E_Y"][5] and rec["timestamp_s"] == t.timestamp_s[ts.rows[5]]


def test_csv_one_row_per_decoded_frame_in_log_order(rig_mcap):
    t, d = _decoded(rig_mcap)
    out = io.StringIO()
    assert write_csv(d, out) == d.decoded_frames
    rows = list(csv.reader(io.StringIO(out.getvalue())))
    times = [float(r[0]) for r in rows[1:]]
    assert times == sorted(times) and len(rows) - 1 == d.decoded_frames


# ------------------------------------------------------------------ the command line


def test_cli_decode_reports_unknown_ids_on_stderr_and_exits_0(tmp_path, capsys):
    p = tmp_path / "c.log"
    enc = E2EEncoder(DB)
    m = enc.encode("TRACKING_STATE", {"E_Y": 0.5, "DPSI_P": 0.0, "STEP": 1})
    p.write_text(f"(1.000000) vcan1 110#{bytes(m.data).hex()}\n(1.001) vcan0 555#00\n(1.002) vcan0 555#01\n"
                 "garbage line\n")
    assert main(["decode", str(p), "--out", str(tmp_path / "o.csv")]) == 0
    err = capsys.readouterr().err
    assert "unknown id 0x555: 2 frames" in err and "skipped 1 damaged record(s) (not a frame line 1)" in err
    assert (tmp_path / "o.csv").read_text().count("\n") == 2


def test_cli_decode_with_the_wrong_dbc_is_a_one_line_error(tmp_path, capsys):
    p = tmp_path / "c.log"
    p.write_text("(1.0) vcan0 7FF#0011223344556677\n(1.1) vcan0 7FE#00\n")
    assert main(["decode", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none of its 2 frames is a message of the DBC" in err[0] and "Traceback" not in err[0]
    dbc = tmp_path / "other.dbc"
    dbc.write_text(MIXED_DBC)
    q = tmp_path / "r.log"
    enc = E2EEncoder(DB)
    q.write_text(f"(1.0) vcan1 110#{bytes(enc.encode('TRACKING_STATE', {'E_Y': 0, 'DPSI_P': 0, 'STEP': 0}).data).hex()}\n")
    assert main(["decode", str(q), "--dbc", str(dbc)]) == 2


def test_cli_decode_empty_and_garbage_only_logs_fail_clearly(tmp_path, capsys):
    p = tmp_path / "empty.log"
    p.write_text("")
    assert main(["decode", str(p)]) == 2
    assert "no CAN frames" in capsys.readouterr().err
    q = tmp_path / "junk.log"
    q.write_text("nothing\nto\nsee\n")
    assert main(["decode", str(q)]) == 2
    err = capsys.readouterr().err
    assert "skipped 3 damaged record(s): not a frame line 3" in err and "no CAN frames" in err


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=3000))
def test_fuzz_cli_decode_on_random_bytes_never_tracebacks(tmp_path, capsys, data):
    for suffix in (".log", ".mcap", ".blf"):
        p = tmp_path / f"x{suffix}"
        p.write_bytes(data)
        rc = main(["decode", str(p), "--out", str(tmp_path / "o.csv")])
        err = capsys.readouterr().err
        assert rc in (0, 2) and "Traceback" not in err


# ------------------------------------------------------------------ typed, streamed, every output alike

def _mux_log(tmp_path):
    """A candump log of the MIXED DBC: multiplexed MUX frames of both multiplexer values, EXT, FLT."""
    rows = []
    for i in range(40):
        sel = i % 2
        payload = MIXED.get_message_by_name("MUX").encode({"sel": sel, "a" if sel == 0 else "b": (i * 37) % 300})
        rows.append(f"(1700000000.{i * 1000:06d}) vcan0 06A#{payload.hex()}")
        rows.append(f"(1700000000.{i * 1000 + 500:06d}) vcan1 80000064#{bytes([i, 2, 3, 4, 5, 6, 7, 8]).hex()}")
    p = tmp_path / "mux.log"
    p.write_text("\n".join(rows) + "\n")
    dbc = tmp_path / "mixed.dbc"
    dbc.write_text(MIXED_DBC)
    return p, dbc


def test_jsonl_multiplexed_integers_stay_integers_absent_signals_absent_extended_flagged(tmp_path):
    p, dbc = _mux_log(tmp_path)
    out = io.StringIO()
    decode_log(p, out, jsonl=True, dbc=dbc)
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    meta = lines.pop()
    assert meta["metadata"]["decoded"] == 80 and meta["metadata"]["damaged"] == {}
    mux = [x for x in lines if x["message"] == "MUX"]
    for i, rec in enumerate(mux):
        sel = i % 2
        assert set(rec["signals"]) == ({"sel", "a"} if sel == 0 else {"sel", "b"})  # no null for the absent one
        ref = MIXED.get_message_by_name("MUX").decode(bytes.fromhex(
            p.read_text().splitlines()[2 * i].split("#")[1]), decode_choices=False)
        assert rec["signals"] == ref and all(type(rec["signals"][k]) is type(ref[k]) for k in ref)
        assert rec["is_extended_id"] is False
    ext = [x for x in lines if x["message"] == "EXT"]
    assert ext and all(x["is_extended_id"] is True and x["id"] == 100 for x in ext)


def test_csv_multiplexed_absent_cells_are_empty(tmp_path):
    p, dbc = _mux_log(tmp_path)
    out = io.StringIO()
    decode_log(p, out, dbc=dbc)
    rows = [r for r in csv.DictReader(io.StringIO(out.getvalue())) if r["message"] == "MUX"]
    assert all((r["a"] == "") != (r["b"] == "") for r in rows)
    assert all(r["a"] == "" or re.fullmatch(r"\d+", r["a"]) for r in rows)  # integers, not 12.0


def test_streamed_decode_equals_one_shot_in_every_output(tmp_path, rig_mcap):
    # Claim: chunking (a few hundred rows), spooling (columns found at the end) and a fixed
    # --message plan change nothing: the CSV equals write_csv of the whole table byte for byte.
    t, d = _decoded(rig_mcap)
    whole = io.StringIO()
    write_csv(d, whole)
    for rows in (97, 1000, 10 ** 6):
        out = io.BytesIO()
        decode_log(rig_mcap, out, rows=rows)
        assert out.getvalue().decode() == whole.getvalue(), rows
    names = [m for m in sorted(d.messages, key=lambda m: DB.get_message_by_name(m).frame_id)]
    fixed = io.BytesIO()
    decode_log(rig_mcap, fixed, messages=names, rows=250)
    assert fixed.getvalue().decode() == whole.getvalue()
    jl = io.StringIO()
    decode_log(rig_mcap, jl, jsonl=True, rows=333)
    one = io.StringIO()
    write_jsonl(d, one)
    assert jl.getvalue().splitlines()[:-1] == one.getvalue().splitlines()


def test_parquet_holds_the_csv_values_with_types_and_units(tmp_path, rig_mcap):
    import pyarrow.parquet as pq

    out = tmp_path / "s.parquet"
    assert main(["decode", str(rig_mcap), "--to", "parquet", "--out", str(out)]) == 0
    t = pq.read_table(out)
    csv_out = io.StringIO()
    decode_log(rig_mcap, csv_out)
    rows = list(csv.DictReader(io.StringIO(csv_out.getvalue())))
    assert t.num_rows == len(rows)
    assert t.schema.field("E_Y [m]").metadata == {b"unit": b"m"}
    assert str(t.schema.field("TRACKING_STATE.STEP").type) == "int64"
    ey = t.column("E_Y [m]").to_pylist()
    ts = t.column("timestamp_s").to_pylist()
    msg = t.column("message").to_pylist()
    for i in range(0, len(rows), 37):
        assert repr(ts[i]) == rows[i]["timestamp_s"] and msg[i] == rows[i]["message"]
        assert (ey[i] is None and rows[i]["E_Y [m]"] == "") or repr(ey[i]) == rows[i]["E_Y [m]"]


def test_cli_parquet_needs_an_output_file(tmp_path, rig_mcap, capsys):
    assert main(["decode", str(rig_mcap), "--to", "parquet"]) == 2
    assert "needs --out" in capsys.readouterr().err
