"""Every reader is safe on any file: a seeded mutation fuzz over valid files of every format.

Claim, for each mutated file: reading it (``open_log`` + every chunk) and
decoding it (``decode_log``, CSV or JSON lines) either ends in a
:class:`~hil.errors.HilError` whose message is one short, printable line, or
returns frames that all pass the sanity checks; it never raises anything
else and never runs longer than a bound derived from the file's size (a
SIGALRM watchdog turns a hang into a failure). And no silent shift: every
frame that comes back with the ID and payload of a seed frame whose bytes the
mutation did not touch (and with the header, which holds the start time,
untouched) has exactly the timestamp it has in the unmutated file; for the
line formats every such frame comes back.

The default tier runs :data:`DEFAULT_CASES` cases (seconds); ``-m fuzz`` runs
:data:`LONG_CASES` (``HIL_FUZZ_CASES`` overrides), the figure in docs/logs.md.
"""

from __future__ import annotations

import io
import os
import random
import re
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest

from hil.can.codec import E2EEncoder, load_dbc
from hil.errors import HilError
from hil.logs.damage import table_damage
from hil.logs.formats.asc import AscWriter
from hil.logs.formats.candump import CandumpWriter
from hil.logs.formats.trc import TrcWriter
from hil.logs.readers import open_log
from hil.logs.stream import decode_log
from hil.mcaplog.writer import RunLogWriter

DB = load_dbc()
T0 = 1_700_000_123.004_321  # a first millisecond < 100: the ASC export shifted such logs by +0.414 s
DEFAULT_CASES = 2000
LONG_CASES = int(os.environ.get("HIL_FUZZ_CASES", "10000"))
FORMATS = ("candump", "asc", "trc", "blf", "blfz", "mcap", "pycan_candump", "pycan_asc")
SUFFIX = {"candump": ".log", "pycan_candump": ".log", "asc": ".asc", "pycan_asc": ".asc", "trc": ".trc",
          "blf": ".blf", "blfz": ".blf", "mcap": ".mcap"}
TEXT = {"candump", "pycan_candump", "asc", "pycan_asc", "trc"}


def seed_frames(n: int = 100, seed: int = 0) -> list[tuple[str, can.Message]]:
    """Rig frames on three channels, with extended, remote, error and CAN FD frames; every payload unique."""
    rng = random.Random(seed)
    enc = E2EEncoder(DB)
    out = []
    for i in range(n):
        t = T0 + i * 0.0013 + rng.random() * 1e-4
        seg, chan = (("ecu", "vcan0"), ("plant", "vcan1"), ("aux", "vcan2"))[i % 3]
        k = i % 11
        if k == 3:
            m = can.Message(arbitration_id=0x1ABCDE0 + i, is_extended_id=True, data=bytes([i, 7, 9]))
        elif k == 5:
            m = can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4)
        elif k == 7:
            m = can.Message(is_error_frame=True, arbitration_id=0x80, data=bytes(8))
        elif k == 9:
            m = can.Message(arbitration_id=0x123, is_fd=True, bitrate_switch=bool(i % 2), data=bytes([i]) * 12)
        else:
            m = enc.encode("TRACKING_STATE", {"E_Y": rng.uniform(-1, 1), "DPSI_P": 0.01, "STEP": i})
        m.timestamp, m.channel = t, chan
        out.append((seg, m))
    return out


def write_seed(fmt: str, path: Path, frames) -> None:
    """The frames in ``fmt``: hil's own writers, python-can's (``pycan_*``, BLF), the rig's MCAP writer."""
    if fmt == "mcap":
        with RunLogWriter(path, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1", "aux": "virtual:vcan2"},
                          compression="none", chunk_size=2048) as w:
            for seg, m in frames:
                w.write_frame(seg, m)
    elif fmt in ("pycan_candump", "pycan_asc", "blf", "blfz"):
        cls = {"pycan_candump": can.CanutilsLogWriter, "pycan_asc": can.ASCWriter}.get(fmt, can.BLFWriter)
        with cls(str(path), **({"compression_level": 0} if fmt == "blf" else {})) as w:
            for _, m in frames:
                w.on_message_received(m)
    elif fmt == "candump":
        w = CandumpWriter(path)
        for _, m in frames:
            w.write(m, m.channel)
        w.close()
    elif fmt == "asc":
        w = AscWriter(path, frames[0][1].timestamp)
        for _, m in frames:
            w.write(m, int(m.channel[-1]) + 1)
        w.close()
    else:
        with TrcWriter(str(path)) as w:
            for _, m in frames:
                w.on_message_received(m)


@dataclass
class Seed:
    fmt: str
    data: bytes
    header_end: int  # bytes before the first frame record: the start time lives there
    regions: dict = field(default_factory=dict)  # (id, payload) -> (start, end) in the file
    times: dict = field(default_factory=dict)  # (id, payload) -> timestamp read from the seed


def _signature(fmt: str, payload: bytes) -> bytes:
    if fmt in ("candump", "pycan_candump"):
        return b"#" + payload.hex().upper().encode()
    if fmt in ("asc", "pycan_asc", "trc"):
        return b" " + " ".join(f"{b:02X}" for b in payload).encode()
    if fmt == "mcap":
        return f'"data":"{payload.hex()}"'.encode()
    return payload


def make_seed(fmt: str, tmp: Path) -> Seed:
    p = tmp / f"seed_{fmt}{SUFFIX[fmt]}"
    write_seed(fmt, p, seed_frames())
    data = p.read_bytes()
    with open_log(p) as r:
        table = r.table()
        assert r.stats.skipped_lines == 0 and not r.stats.problems, (fmt, r.stats)
    seed = Seed(fmt, data, 0)
    first = len(data)
    for i in range(len(table)):
        if table.is_remote_frame[i] or table.is_error_frame[i] or table.length[i] < 3:
            continue
        payload = table.data(i)
        sig = _signature(fmt, payload)
        at = 144 if fmt == "blfz" else data.find(sig)  # compressed: every frame is in "the body"
        if at < 0 or (fmt != "blfz" and data.find(sig, at + 1) >= 0):
            continue
        if fmt == "blfz":
            start, end = 144, len(data)
        elif fmt in TEXT:
            start, end = data.rfind(b"\n", 0, at) + 1, data.find(b"\n", at)
        else:
            start, end = max(at - 160, 0), at + len(sig) + 160
        key = (int(table.arbitration_id[i]), payload)
        seed.regions[key] = (start, end)
        seed.times[key] = float(table.timestamp_s[i])
        first = min(first, start)
    seed.header_end = first if fmt in TEXT else (144 if fmt.startswith("blf") else 64)
    assert len(seed.times) > 30, fmt
    return seed


# ------------------------------------------------------------------ mutations (seeded)

_HUGE = {"candump": b"(99999999999.000000) vcan0 110#D800000000000000\n",
         "asc": b"99999999999.000000 1  110             Rx   d 8 D8 00 00 00 00 00 00 00\n",
         "trc": b"   999 99999999999999.123 DT  1     0110 Rx -  8    D8 00 00 00 00 00 00 00\n"}


def mutate(seed: Seed, rng: random.Random) -> tuple[bytes, list[tuple[int, int]]]:
    """A mutated copy of the seed and the byte ranges (in seed coordinates) it touched."""
    data = bytearray(seed.data)
    touched: list[tuple[int, int]] = []
    edits = []  # (position in seed coordinates, delete count, insert bytes), applied back to front
    n = len(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        a = rng.randrange(n)
        if op < 0.25:  # flip a few bytes
            k = rng.randint(1, 8)
            edits.append((a, k, bytes(rng.randrange(256) for _ in range(min(k, n - a)))))
        elif op < 0.4:  # insert random bytes, control characters, a NUL, invalid UTF-8
            edits.append((a, 0, rng.choice([bytes(rng.randrange(256) for _ in range(rng.randint(1, 40))),
                                            b"\x00\x1b[2J\x07", b"\xff\xfe\xc3", b"\n\n\r\n"])))
        elif op < 0.5:  # delete a range
            edits.append((a, rng.randint(1, 64), b""))
        elif op < 0.58:  # duplicate a range
            k = rng.randint(1, 200)
            edits.append((a, 0, bytes(data[a: a + k])))
        elif op < 0.64:  # a huge timestamp, or a very long line
            fmtkey = "candump" if "candump" in seed.fmt else ("asc" if "asc" in seed.fmt else "trc")
            line = rng.choice([_HUGE.get(fmtkey, b"(9e99)\n"), b"x" * rng.choice([3000, 200_000]) + b"\n"])
            at = data.find(b"\n", a) + 1 if data.find(b"\n", a) >= 0 else n
            edits.append((at, 0, line))
        elif op < 0.72 and seed.fmt.startswith("blf"):  # an inner object of size 0 / unknown header version
            at = data.find(b"LOBJ", a)
            if at >= 0 and at + 16 <= n:
                field_ = rng.choice([(8, b"\0\0\0\0"), (6, bytes([rng.randrange(3, 255), 0])),
                                     (8, bytes([rng.randrange(1, 40), 0, 0, 0]))])
                edits.append((at + field_[0], len(field_[1]), field_[1]))
        elif op < 0.8:  # truncate
            edits.append((a, n - a, b""))
        else:  # replace a whole line / region with garbage
            s = data.rfind(b"\n", 0, a) + 1
            e = data.find(b"\n", a)
            e = n if e < 0 else e
            edits.append((s, e - s, bytes(rng.choice(b"0123456789ABCDEF #.()xRdr\t ") for _ in range(rng.randint(0, 60)))))
    kept, end = [], -1
    for pos, dele, ins in sorted(edits):  # edits may not overlap: their ranges stay in seed coordinates
        if pos > end:
            kept.append((pos, dele, ins))
            end = pos + dele
    for pos, dele, ins in reversed(kept):
        data[pos: pos + dele] = ins
        touched.append((pos, pos + max(dele, 1)))
    return bytes(data), touched


# ------------------------------------------------------------------ the oracle

class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def _check_error(exc: HilError) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text, text[:300]
    assert len(text) <= 800, len(text)
    assert all(c.isprintable() for c in text), repr(text[:300])


def run_case(seed: Seed, rng: random.Random, tmp: Path, case: int) -> str:
    data, touched = mutate(seed, rng)
    p = tmp / f"case{SUFFIX[seed.fmt]}"
    p.write_bytes(data)
    bound = 10.0 + len(data) / 100e3  # s: generous for a loaded host; a spin never ends
    signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, bound)
    outcome = "frames"
    try:
        try:
            with open_log(p) as r:
                table = r.table()
            good, counts = table_damage(table)
            assert good.all() and not counts, counts
            _no_silent_shift(seed, data, touched, table)
        except HilError as exc:
            _check_error(exc)
            outcome = "error"
        if case % 2:  # every other file also through the streaming decode (CSV or JSON lines)
            try:
                decode_log(p, io.StringIO() if case % 4 == 1 else io.BytesIO(), jsonl=case % 4 == 1, dbc=DB)
            except HilError as exc:
                _check_error(exc)
    except Hang:
        pytest.fail(f"{seed.fmt} case {case}: no result within {bound:.0f} s ({len(data)} bytes)")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    return outcome


def _no_silent_shift(seed: Seed, data: bytes, touched, table) -> None:
    if any(a < seed.header_end for a, _ in touched):
        return  # the start time itself changed: every time may move with it
    if seed.fmt in ("asc", "pycan_asc", "trc"):
        for pat in (rb"(?im)^\s*(date|base|begin\s+triggerblock)", rb"\$STARTTIME"):
            if len(re.findall(pat, data)) != len(re.findall(pat, seed.data)):
                return  # a new start-time line in the body is the file's own statement
    clean = {k for k, (s, e) in seed.regions.items() if not any(a < e + 2 and b > s - 2 for a, b in touched)}
    seen = set()
    for i in range(len(table)):
        if table.is_remote_frame[i] or table.is_error_frame[i]:
            continue
        key = (int(table.arbitration_id[i]), table.data(i))
        if key in clean:
            assert float(table.timestamp_s[i]) == seed.times[key], (seed.fmt, key, table.timestamp_s[i], seed.times[key])
            seen.add(key)
    if seed.fmt in TEXT:
        missing = clean - seen
        assert not missing, (seed.fmt, len(missing), sorted(missing)[:2])


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzzseeds")
    return [make_seed(f, tmp) for f in FORMATS]


def _fuzz(seeds, tmp_path, cases: int, seed: int) -> dict:
    rng = random.Random(seed)
    tally: dict = {}
    t = time.perf_counter()
    for case in range(cases):
        s = seeds[case % len(seeds)]
        outcome = run_case(s, rng, tmp_path, case)
        tally[(s.fmt, outcome)] = tally.get((s.fmt, outcome), 0) + 1
    tally["seconds"] = round(time.perf_counter() - t, 1)
    return tally


def test_seeds_read_back_exactly(seeds):
    # The oracle's ground truth: each seed reads without damage (make_seed asserts it) and the
    # formats that hold every frame kind agree with the candump seed on every data frame's time.
    ref = next(s for s in seeds if s.fmt == "candump")
    for s in seeds:
        common = set(s.times) & set(ref.times)
        assert len(common) > 30
        tol = 2 ** -22 + (0.5e-6 if s.fmt != "mcap" else 0) + (1e-9 if s.fmt.startswith("blf") else 0)
        if s.fmt == "pycan_asc":
            continue  # python-can's own ASC writer: the start-time bug this project works around
        assert max(abs(s.times[k] - ref.times[k]) for k in common) <= 2 * tol + 1e-6, s.fmt


def test_fuzz_every_reader_default_tier(seeds, tmp_path):
    tally = _fuzz(seeds, tmp_path, DEFAULT_CASES, seed=11)
    assert sum(v for k, v in tally.items() if k != "seconds") == DEFAULT_CASES
    # both outcomes occur for the formats with structure (the fuzz reaches the error paths)
    assert any(k[1] == "error" for k in tally if k != "seconds")


@pytest.mark.fuzz
def test_fuzz_every_reader_long(seeds, tmp_path):
    tally = _fuzz(seeds, tmp_path, LONG_CASES, seed=12345)
    print(f"\nfuzz: {LONG_CASES} files in {tally['seconds']} s: "
          + ", ".join(f"{f} {o} {n}" for (f, o), n in sorted((k, v) for k, v in tally.items() if k != "seconds")))
    assert sum(v for k, v in tally.items() if k != "seconds") == LONG_CASES
