"""The rig's MCAP raw frames parsed in bulk into :class:`~hil.logs.frames.FrameTable` columns.

The fast path of :meth:`hil.logs.readers.McapLogReader.table`. Per message the
work is what :meth:`hil.mcaplog.reader.RunLog.messages` costs to hand over
the record, plus a share of one regular-expression pass over a batch of
records joined by newlines (the ``hil.CanFrame`` JSON as
:class:`hil.mcaplog.layout.FrameEncoder` writes it; a record in any other
form -- CAN FD flags, another writer -- is parsed as JSON, one by one).

Two cores
---------
For runs of more than :data:`PARALLEL_MIN_FRAMES` frames the log is split in
time at a chunk boundary near the middle and the second half is parsed by a
forked worker process while this one parses the first (each reads only the
chunks of its half); the worker's columns come back through a pipe. Any
failure of the worker falls back to reading its half here. A process with
other threads running reads in one process (forking it could leave a lock
held in the child).
"""

from __future__ import annotations

import json
import os
import re
import threading
from itertools import islice
from operator import itemgetter
from pathlib import Path

import numpy as np

from hil.errors import LogError
from hil.logs.frames import FrameTable

__all__ = ["MCAP_BATCH", "PARALLEL_MIN_FRAMES", "read_table", "iter_tables"]

# The hil.CanFrame record exactly as hil.mcaplog.layout.FrameEncoder writes it.
_FRAME_RE = re.compile(
    rb'\{"timestamp":(-?[0-9.eE+-]+),"arbitration_id":(\d+),"is_extended_id":(true|false),'
    rb'"is_remote_frame":(true|false),"is_error_frame":(true|false),"dlc":(\d+),"data":"([0-9a-f]*)",'
    rb'"channel":"([^"\\\n]*)","direction":"(?:rx|tx)"\}\n'
)
# The same with every flag false and the timestamp captured or not: the common case, fewer
# groups to build (a batch without the word "true" anywhere has every flag false).
_LEAN_TS_RE = re.compile(
    rb'\{"timestamp":(-?[0-9.eE+-]+),"arbitration_id":(\d+),"is_extended_id":false,"is_remote_frame":false,'
    rb'"is_error_frame":false,"dlc":(\d+),"data":"([0-9a-f]*)","channel":"([^"\\\n]*)","direction":"(?:rx|tx)"\}\n'
)
_LEAN_RE = re.compile(
    rb'\{"timestamp":-?[0-9.eE+-]+,"arbitration_id":(\d+),"is_extended_id":false,"is_remote_frame":false,'
    rb'"is_error_frame":false,"dlc":(\d+),"data":"([0-9a-f]*)","channel":"([^"\\\n]*)","direction":"(?:rx|tx)"\}\n'
)
#: Messages converted to columns at a time (bounds the memory of a 4 M-frame run).
MCAP_BATCH = 200_000
#: Runs with more raw frames than this are parsed by two processes.
PARALLEL_MIN_FRAMES = 600_000
_COLS = FrameTable._COLUMNS


def _parse_record(item, run, path) -> tuple[tuple, tuple]:
    """One record as the regular expression's groups, and its CAN FD flags ``(is_fd, brs, esi)``."""
    log_time, cid, seq, payload = item
    m = _FRAME_RE.match(payload + b"\n")
    if m:
        return m.groups(), (False, False, False)
    try:
        d = json.loads(payload)
        tf = (b"false", b"true")
        row = (repr(float(d["timestamp"])).encode(), str(int(d["arbitration_id"])).encode(),
               tf[bool(d["is_extended_id"])], tf[bool(d["is_remote_frame"])], tf[bool(d["is_error_frame"])],
               str(int(d["dlc"])).encode(), bytes.fromhex(d["data"]).hex().encode(), str(d["channel"]).encode())
        return row, (bool(d.get("is_fd", False)), bool(d.get("bitrate_switch", False)),
                     bool(d.get("error_state_indicator", False)))
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        topic = run.channels[cid].topic
        raise LogError(f"{path}: {topic} message {seq} is not a CanFrame record ({exc})") from None


def _columns(batch: list, seg_of_cid: np.ndarray, chan_codes: dict, run, path, exact_ts: bool = True) -> dict:
    n = len(batch)
    time_ns = np.fromiter(map(itemgetter(0), batch), dtype=np.int64, count=n)
    cid = np.fromiter(map(itemgetter(1), batch), dtype=np.int64, count=n)
    blob = b"\n".join(map(itemgetter(3), batch)) + b"\n" if n else b""
    zeros = np.zeros(n, dtype=bool)
    ext = rtr = err = fd = brs = esi = zeros
    rows = None
    if n and b"true" not in blob:
        rows = (_LEAN_TS_RE if exact_ts else _LEAN_RE).findall(blob)
        if len(rows) == n:
            k = 1 if exact_ts else 0
            ts = (np.fromiter(map(float, map(itemgetter(0), rows)), dtype=np.float64, count=n) if exact_ts
                  else time_ns / 1e9)
            ids = np.fromiter(map(int, map(itemgetter(k), rows)), dtype=np.uint32, count=n)
            dlc = np.fromiter(map(int, map(itemgetter(k + 1), rows)), dtype=np.int16, count=n)
            hexes = list(map(itemgetter(k + 2), rows))
            chans = map(itemgetter(k + 3), rows)
        else:
            rows = None
    if rows is None:
        rows = _FRAME_RE.findall(blob) if n else []
        fd, brs, esi = (np.zeros(n, dtype=bool) for _ in range(3))
        if len(rows) != n:  # some record is not in the writer's exact form: parse each one
            rows = []
            for k, it in enumerate(batch):
                row, (fd[k], brs[k], esi[k]) = _parse_record(it, run, path)
                rows.append(row)
        ts = np.fromiter(map(float, (r[0] for r in rows)), dtype=np.float64, count=n)
        ids = np.fromiter(map(int, (r[1] for r in rows)), dtype=np.uint32, count=n)
        ext = np.array([r[2] == b"true" for r in rows], dtype=bool)
        rtr = np.array([r[3] == b"true" for r in rows], dtype=bool)
        err = np.array([r[4] == b"true" for r in rows], dtype=bool)
        dlc = np.fromiter(map(int, (r[5] for r in rows)), dtype=np.int16, count=n)
        hexes = [r[6] for r in rows]
        chans = (r[7] for r in rows)
    length = np.fromiter(map(len, hexes), dtype=np.int16, count=n) // 2
    long = {}
    if n and int(length.min()) == 8 and int(length.max()) == 8:
        payload = np.frombuffer(bytes.fromhex(b"".join(hexes).decode()), dtype="<u8").astype(np.uint64)
    else:
        padded = []
        for k, h in enumerate(hexes):
            if len(h) > 16:
                long[k] = bytes.fromhex(h.decode())
            padded.append(h[:16].ljust(16, b"0"))
        payload = (np.frombuffer(bytes.fromhex(b"".join(padded).decode()), dtype="<u8").astype(np.uint64)
                   if n else np.zeros(0, dtype=np.uint64))
    chan = np.fromiter((chan_codes.setdefault(c, len(chan_codes)) for c in chans), dtype=np.int16, count=n)
    return {"time_ns": time_ns, "timestamp_s": ts, "segment": seg_of_cid[cid], "channel": chan,
            "arbitration_id": ids, "is_extended_id": ext, "is_remote_frame": rtr, "is_error_frame": err,
            "is_fd": fd, "dlc": dlc, "length": length, "payload": payload, "bitrate_switch": brs,
            "error_state_indicator": esi, "long": long}


def _read_range(run, path, chan_ids, seg_of_cid, start_ns=None, end_ns=None, exact_ts=True) -> tuple[list, list]:
    """Columns of the raw frames with ``start_ns <= log_time < end_ns``, in file order."""
    parts: list[dict] = []
    chan_codes: dict[bytes, int] = {}
    it = run.messages(chan_ids, order="file", start_ns=start_ns, end_ns=end_ns)
    while True:
        batch = list(islice(it, MCAP_BATCH))
        if batch or not parts:
            parts.append(_columns(batch, seg_of_cid, chan_codes, run, path, exact_ts))
        if len(batch) < MCAP_BATCH:
            break
    return parts, list(chan_codes)


def _worker(conn, path, chan_ids, seg_of_cid, start_ns, exact_ts) -> None:  # pragma: no cover - runs in a child
    try:
        from hil.mcaplog.reader import read_run

        with read_run(path) as run:
            parts, chans = _read_range(run, path, chan_ids, seg_of_cid, start_ns=start_ns, exact_ts=exact_ts)
            conn.send(("ok", parts, chans, list(run.problems)))
    except BaseException as exc:
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except Exception:
            pass
    finally:
        conn.close()


def _split_time(run) -> int | None:
    """A chunk start time near the middle of the log, or None (too few chunks / not known)."""
    chunks = getattr(run, "_chunks", None)  # the reader's chunk index (time ordered)
    if not chunks or len(chunks) < 4:
        return None
    starts = sorted(int(c.start_ns) for c in chunks)
    return starts[len(starts) // 2]


def _remap(parts: list, chans: list, codes: dict) -> None:
    lut = np.array([codes.setdefault(c, len(codes)) for c in chans] or [0], dtype=np.int16)
    for p in parts:
        p["channel"] = lut[p["channel"]] if p["channel"].size else p["channel"]


def read_table(run, path, *, segments=None, ids=None, parallel: bool | None = None,
               exact_timestamps: bool = True) -> tuple[FrameTable, list]:
    """The raw frames of ``run`` (a :class:`hil.mcaplog.reader.RunLog`) as a table, in receive-time order.

    Parameters
    ----------
    run : RunLog
    path : Path
        Its file (the worker opens it again).
    segments : set of str, optional
    ids : iterable of int, optional
    parallel : bool, optional
        Force or forbid the two-process split (default: by size and CPU count).
    exact_timestamps : bool
        Parse each record's float ``timestamp`` (what ``hil decode`` prints); False
        takes ``timestamp_s = log_time / 1e9`` (the same instant rounded to ns,
        within 0.25 us of the float), which is faster and all the analysis needs.

    Returns
    -------
    (FrameTable, list of str)
        The table and the recovery notes of the reader(s).
    """
    chans = {c.id: c for c in run.channels.values() if c.kind == "raw" and (segments is None or c.segment in segments)}
    seg_names = [s for s in run.segments if s in {c.segment for c in chans.values()}]
    seg_of_cid = np.zeros(max(chans, default=0) + 1, dtype=np.int16)
    for cid, c in chans.items():
        seg_of_cid[cid] = seg_names.index(c.segment)
    counts = run.frame_counts()
    expected = sum(counts.get(s, 0) for s in seg_names)
    mid = _split_time(run)
    if parallel is None:
        # fork() only from a single-threaded process: a lock another thread holds
        # (logging, a C library's) would stay locked forever in the child.
        parallel = (expected >= PARALLEL_MIN_FRAMES and (os.cpu_count() or 1) >= 2
                    and threading.active_count() == 1)
    problems: list[str] = []
    codes: dict[bytes, int] = {}
    worker = None
    if parallel and mid is not None:
        import multiprocessing as mp

        try:
            ctx = mp.get_context("fork")
            recv, send = ctx.Pipe(duplex=False)
            worker = ctx.Process(target=_worker, args=(send, str(path), list(chans), seg_of_cid, mid, exact_timestamps), daemon=True)
            worker.start()
            send.close()
        except (OSError, ValueError):
            worker = None
    if worker is None:
        parts, chan_list = _read_range(run, path, list(chans), seg_of_cid, exact_ts=exact_timestamps)
        _remap(parts, chan_list, codes)
    else:
        parts, chan_list = _read_range(run, path, list(chans), seg_of_cid, end_ns=mid, exact_ts=exact_timestamps)
        _remap(parts, chan_list, codes)
        try:
            msg = recv.recv()
        except (EOFError, OSError):
            msg = ("error", "the worker process ended without an answer")
        worker.join(5)
        recv.close()
        if msg[0] == "ok":
            _, more, more_chans, more_problems = msg
            problems += more_problems
        else:
            more, more_chans = _read_range(run, path, list(chans), seg_of_cid, start_ns=mid,
                                           exact_ts=exact_timestamps)
        _remap(more, more_chans, codes)
        parts += more
    problems = list(dict.fromkeys(list(run.problems) + problems))
    cols = {k: np.concatenate([p[k] for p in parts]) for k in _COLS}
    long: dict[int, bytes] = {}
    base = 0
    for p in parts:
        long.update({base + i: d for i, d in p["long"].items()})
        base += len(p["time_ns"])
    table = FrameTable(segments=tuple(seg_names), channels=tuple(c.decode("utf-8", "replace") for c in codes),
                       long_data=long, **cols)
    # File order keeps each segment's exact receive order; one stable sort by receive time
    # merges the segments (the order RunLog.messages(order="time") gives).
    order = np.argsort(table.time_ns, kind="stable")
    if np.any(order[1:] < order[:-1]):
        table = table.take(order)
    if ids is not None:
        table = table.take(np.isin(table.arbitration_id, np.fromiter(set(ids), dtype=np.uint32)))
    return table, problems


def iter_tables(run, path, *, segments=None, ids=None, rows: int = MCAP_BATCH):
    """The raw frames of ``run`` as consecutive tables of at most ``rows`` frames, in receive-time order.

    The streaming counterpart of :func:`read_table` (one process, one batch in memory):
    every table shares the segment and channel codes of the first (new channels are
    appended), so their concatenation equals :func:`read_table`'s table.
    """
    chans = {c.id: c for c in run.channels.values() if c.kind == "raw" and (segments is None or c.segment in segments)}
    seg_names = [s for s in run.segments if s in {c.segment for c in chans.values()}]
    seg_of_cid = np.zeros(max(chans, default=0) + 1, dtype=np.int16)
    for cid, c in chans.items():
        seg_of_cid[cid] = seg_names.index(c.segment)
    keep = None if ids is None else np.fromiter(set(ids), dtype=np.uint32)
    codes: dict[bytes, int] = {}
    it = run.messages(list(chans), order="time")
    sent = 0
    while True:
        batch = list(islice(it, rows))
        if not batch and sent:
            return
        cols = _columns(batch, seg_of_cid, codes, run, path)
        long = cols.pop("long")
        table = FrameTable(segments=tuple(seg_names), channels=tuple(c.decode("utf-8", "replace") for c in codes),
                           long_data=long, **cols)
        if keep is not None:
            table = table.take(np.isin(table.arbitration_id, keep))
        sent += 1
        yield table
        if len(batch) < rows:
            return
