"""The MCAP logger and reader: sustained frames/s with zero loss, read frames/s.

Measured side by side in one run:

``writer``
    :meth:`RunLogWriter.write_frame` alone on prebuilt frames (no bus): raw +
    decoded, raw only (a DBC-less baseline: all IDs unknown), and the cost of
    the JSON encodings (template vs :func:`json.dumps`).
``virtual``
    :class:`FrameLogger` on two python-can ``virtual`` buses in one process:
    a sender thread blasts N frames (split over both segments) while the
    logger records; throughput = N / (last frame written - first sent), loss
    and per-segment order checked in the file.
``embedded``
    The rig's real setup: embedded-bus broker process, ``hil log`` process,
    a sender process on both channels; paced at 4,000 and 8,000 frames/s for
    a few seconds, then a blast; loss and order checked in the file.
``reader``
    :func:`read_run` on a file of N frames: ``frames()``, ``frame_records()``,
    ``decoded()``, recovery of the same file without its summary, next to the
    mcap library's ``iter_messages`` + ``json.loads`` as a baseline.

``kills`` (``--only kills``)
    The rig's line rate (6,700 frames/s over both segments, its frame mix)
    through the broker to ``hil log`` while ``--load`` node stand-ins (1 kHz
    loops busy ``--duty`` of each period at SCHED_FIFO 80) share the CPUs;
    ``hil log`` is SIGKILLed at a random time 1-8 s into each of ``--kills``
    runs; per kill: the data lost (kill time - the last frame in the file) and
    the frames lost.
``line-rate`` (``--only line-rate``)
    The same load for ``--line-seconds``: frames logged vs sent, drops,
    backlog, CPU, and the logger's RSS once a second.

Usage::

    python benchmarks/bench_logger.py [--frames 50000] [--seconds 3] [--json out.json]
    python benchmarks/bench_logger.py --only kills [--kills 20] [--load 3 --duty 0.25]
    python benchmarks/bench_logger.py --only line-rate [--line-seconds 150]

Figures go to docs/mcap.md; timings are never asserted in tests.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from hil.can.codec import E2EEncoder, load_dbc  # noqa: E402
from hil.mcaplog.reader import read_run  # noqa: E402
from hil.mcaplog.recorder import FrameLogger  # noqa: E402
from hil.mcaplog.writer import RunLogWriter  # noqa: E402


def make_frames(n: int, t0: float = 1.7e9) -> list[can.Message]:
    """The rig's traffic mix: TRACKING_STATE/TRACKING_AUX/STEERING_CMD at 1 kHz, 10 ms and 100 ms frames."""
    enc = E2EEncoder(load_dbc())
    kinds = [
        ("TRACKING_STATE", lambda i: {"E_Y": 1e-4 * (i % 1000), "DPSI_P": 1e-4 * (i % 300), "STEP": i % 65536}),
        ("TRACKING_AUX", lambda i: {"RHO_REF": 1e-5 * (i % 500), "CMD_SEQ": i % 128, "CMD_AGE": 100,
                                    "STEP": i % 65536}),
        ("STEERING_CMD", lambda i: {"MODE": 2, "DELTA_F": 1e-5 * (i % 2000), "DELTA_F_RATE": 0.0, "STEP": i % 65536}),
        ("VEHICLE_STATE", lambda i: {"BETA": 0.001, "R": 0.01, "PSI": 0.5}),
    ]
    out = []
    for i in range(n):
        name, fn = kinds[i % 4] if i % 40 else ("PLANT_STATUS", None)
        if fn is None:
            m = enc.encode(name, {"NODE_STATE": 2, "FAILSAFE_REASON": 0, "DEADLINE_MISSES": 0, "FRAMES_REJECTED": 0,
                                  "WAKE_LATENCY_MAX": 0.001}, timestamp_s=t0 + i * 2.5e-4)
        else:
            m = enc.encode(name, fn(i), timestamp_s=t0 + i * 2.5e-4)
        out.append(m)
    return out


def make_rig_frames(n_ms: int, t0: float = 1.7e9) -> list[tuple[str, can.Message]]:
    """``(segment, frame)`` of the rig's real traffic for ``n_ms`` plant steps (6.86 frames/ms over both segments).

    Per 1 ms step: TRACKING_STATE, TRACKING_AUX (plant) and STEERING_CMD (ECU), each on both segments (the
    gateway forwards it); per 10 ms: VEHICLE_STATE, VEHICLE_POSE, PATH_PROGRESS, ACTUATOR_STATE, one step
    apart, on both; per 100 ms: the three heartbeats on each segment. The mix ``hil log`` sees in a run,
    VEHICLE_POSE included (it drives the foxglove scene channels).
    """
    enc = E2EEncoder(load_dbc())
    hb = {"NODE_STATE": 2, "FAILSAFE_REASON": 0, "DEADLINE_MISSES": 0, "FRAMES_REJECTED": 0, "WAKE_LATENCY_MAX": 0.001}
    out = []
    for k in range(n_ms):
        t = t0 + k * 1e-3
        step = k % 65536
        batch = [("TRACKING_STATE", {"E_Y": 1e-4 * (k % 1000), "DPSI_P": 1e-4 * (k % 300), "STEP": step}),
                 ("TRACKING_AUX", {"RHO_REF": 1e-5 * (k % 500), "CMD_SEQ": k % 128, "CMD_AGE": 100, "STEP": step}),
                 ("STEERING_CMD", {"MODE": 2, "DELTA_F": 1e-5 * (k % 2000), "DELTA_F_RATE": 0.0, "STEP": step})]
        tel = {0: ("VEHICLE_STATE", {"BETA": 0.001, "R": 0.01, "PSI": 1e-3 * (k % 1000)}),
               1: ("VEHICLE_POSE", {"X": 0.01 * k, "Y": 1e-3 * (k % 2000)}),
               2: ("PATH_PROGRESS", {"PATH_DONE": 0, "S": 0.01 * k, "STEP": step}),
               3: ("ACTUATOR_STATE", {"DELTA_APPLIED": 1e-5 * (k % 2000), "V": 10.0, "STEP": step})}.get(k % 10)
        if tel is not None:
            batch.append(tel)
        if k % 100 == 0:
            batch += [(n, hb) for n in ("PLANT_STATUS", "ECU_STATUS", "GATEWAY_STATUS")]
        for i, (name, values) in enumerate(batch):
            m = enc.encode(name, values, timestamp_s=t + i * 1e-5)
            for j, seg in enumerate(("plant", "ecu")):
                out.append((seg, can.Message(timestamp=m.timestamp + j * 5e-5, arbitration_id=m.arbitration_id,
                                             is_extended_id=False, data=bytes(m.data))))
    return out


def bench_writer_rig(n_ms: int, rounds: int, tmp: Path) -> dict:
    """``RunLogWriter.write_frame`` on the rig's mix (:func:`make_rig_frames`), in the variants this tree has.

    ``default`` is the writer as ``hil log`` runs it; with the foxglove scene (layout 3) also ``no scene``
    and ``scene + live feed`` (to a bound feed socket). Variants alternate round by round; per variant the
    best round and the median, in µs of the writing thread's CPU time per frame (``time.thread_time``: the
    shared host's preemptions do not count, its cache and frequency effects still do).
    """
    import inspect

    frames = make_rig_frames(n_ms)
    scenario = ROOT / "rig" / "scenarios" / "slc_cdob_pid_0p1.toml"
    params = inspect.signature(RunLogWriter).parameters
    variants = {"default": {}}
    feed = None
    if "scene" in params:
        from hil.mcaplog.live import FeedReceiver, LiveFeed

        feed = FeedReceiver()
        variants = {"no scene": {"scene": False}, "default": {}, "scene + live feed": {"live": "feed"}}
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(rounds):
        for label, kw in variants.items():
            kw = dict(kw)
            if kw.get("live") == "feed":
                kw["live"] = LiveFeed(feed.address)
            w = RunLogWriter(tmp / "w.mcap", segments=["ecu", "plant"], scenario=scenario, **kw)
            write = w.write_frame
            t = time.thread_time()  # CPU time of this thread: a shared host's preemptions do not count
            for seg, m in frames:
                write(seg, m)
            w.finish()
            times[label].append((time.thread_time() - t) / len(frames) * 1e6)
            if feed is not None:
                for _ in feed.receive(0.0):  # empty the socket between rounds
                    pass
    if feed is not None:
        feed.close()
    return {"frames": len(frames), "rounds": rounds,
            "us_per_frame": {k: {"best": min(v), "median": sorted(v)[len(v) // 2], "all": v} for k, v in times.items()}}


# ----------------------------------------------------------------- writer alone


def bench_writer(frames: list[can.Message], tmp: Path) -> dict:
    res = {}
    for label, dbc_kw in (("raw+decoded", {}), ("raw only (no ID in DBC)", {"empty": True})):
        path = tmp / "w.mcap"
        if dbc_kw:
            import cantools

            db = cantools.database.can.Database()
            w = RunLogWriter(path, dbc=db, segments=["ecu", "plant"])
        else:
            w = RunLogWriter(path, segments=["ecu", "plant"])
        t = time.perf_counter()
        for i, m in enumerate(frames):
            w.write_frame("ecu" if i & 1 else "plant", m)
        st = w.finish()
        dt = time.perf_counter() - t
        res[label] = {"frames_per_s": len(frames) / dt, "bytes_per_frame": st.bytes / len(frames)}
    # The encodings the writer avoids / uses.
    from hil.mcaplog.layout import DecodedEncoder, FrameEncoder

    db = load_dbc()
    m = frames[0]
    msg = db.get_message_by_frame_id(m.arbitration_id)
    values = msg.decode(bytes(m.data), decode_choices=False)
    fe, de = FrameEncoder(), DecodedEncoder(msg)
    n = 50_000

    def per_call(fn) -> float:
        t = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t) / n * 1e6

    res["encode_us"] = {
        "frame template": per_call(lambda: fe.encode(m, m.timestamp, "vcan0")),
        "frame json.dumps": per_call(lambda: json.dumps({
            "timestamp": m.timestamp, "arbitration_id": m.arbitration_id, "is_extended_id": m.is_extended_id,
            "is_remote_frame": False, "is_error_frame": False, "dlc": m.dlc, "data": m.data.hex(),
            "channel": "vcan0", "direction": "rx"}, separators=(",", ":")).encode()),
        "decoded template": per_call(lambda: de.encode(m.timestamp, values, True, 1)),
        "decoded json.dumps": per_call(lambda: json.dumps({"timestamp": m.timestamp, "signals": values,
                                                           "crc_ok": True, "counter_delta": 1},
                                                          separators=(",", ":")).encode()),
        "cantools decode": per_call(lambda: msg.decode(bytes(m.data), decode_choices=False, scaling=True)),
    }
    return res


# ----------------------------------------------------------------- virtual buses, one process


def bench_virtual(frames: list[can.Message], tmp: Path) -> dict:
    name = [f"bench-{uuid.uuid4().hex[:6]}-{k}" for k in (0, 1)]
    tx = [can.Bus(interface="virtual", channel=c) for c in name]
    rx = [can.Bus(interface="virtual", channel=c) for c in name]
    path = tmp / "virtual.mcap"
    stop, ready = threading.Event(), threading.Event()
    w = RunLogWriter(path, segments={"ecu": f"virtual:{name[0]}", "plant": f"virtual:{name[1]}"})
    flog = FrameLogger(w, {"ecu": rx[0], "plant": rx[1]})
    th = threading.Thread(target=lambda: flog.run(stop_event=stop, on_ready=ready.set))
    th.start()
    ready.wait(10)
    n = len(frames)
    t0 = time.perf_counter()
    for i, m in enumerate(frames):
        tx[i & 1].send(m)
    t_sent = time.perf_counter()
    while w.stats.frames_total < n and time.perf_counter() - t0 < 120:
        time.sleep(0.001)
    t_done = time.perf_counter()
    stop.set()
    th.join()
    st = w.finish()
    for b in tx + rx:
        b.shutdown()
    with read_run(path) as log:
        counts = log.frame_counts()
        order_ok = all(
            [bytes(m.data) for m in log.frames(seg, order="file")] == [bytes(m.data) for m in frames[k::2]]
            for k, seg in ((0, "ecu"), (1, "plant")))
    return {"frames": n, "send_frames_per_s": n / (t_sent - t0), "logged_frames_per_s": n / (t_done - t0),
            "lost": n - sum(counts.values()), "order_exact": order_ok, "max_backlog": st.max_backlog}


# ----------------------------------------------------------------- embedded bus, three processes


def _sender(address: str, frames: list[can.Message], rate_hz: float | None, go, done_q) -> None:
    from hil.can.embedded import EmbeddedBus

    buses = [EmbeddedBus("vcan0", address=address), EmbeddedBus("vcan1", address=address)]
    go.wait(30)
    t0 = time.perf_counter()
    if rate_hz is None:
        for i, m in enumerate(frames):
            buses[i & 1].send(m)
    else:
        # Absolute-deadline pacing: frame i is due at t0 + i / rate (sent in 1 ms bursts).
        for i, m in enumerate(frames):
            due = t0 + i / rate_hz
            wait = due - time.perf_counter()
            if wait > 5e-4:
                time.sleep(wait)
            buses[i & 1].send(m)
    dt = time.perf_counter() - t0
    time.sleep(0.2)
    for b in buses:
        b.shutdown()
    done_q.put(dt)


def bench_embedded(frames: list[can.Message], rate_hz: float | None, tmp: Path) -> dict:
    from hil.can.embedded import EmbeddedBusServer

    path = tmp / f"embedded-{rate_hz or 'blast'}.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ctx = mp.get_context("fork")
    with EmbeddedBusServer() as srv:
        proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli.main", "log", "--bus", f"ecu=embedded:vcan0@{srv.address}",
             "--bus", f"plant=embedded:vcan1@{srv.address}", "--out", str(path), "--flush-interval", "0.2"],
            stdout=subprocess.PIPE, text=True, env=env)
        assert proc.stdout.readline().startswith("ready")
        go, q = ctx.Event(), ctx.Queue()
        sender = ctx.Process(target=_sender, args=(srv.address, frames, rate_hz, go, q))
        sender.start()
        time.sleep(0.5)
        cpu0 = _cpu_s(proc.pid)
        t0 = time.perf_counter()
        go.set()
        send_s = q.get(timeout=300)
        t_sent = t0 + send_s
        sender.join()
        n = len(frames)
        # Wait until the logger has everything on disk (or gives up growing).
        last, t_last = -1, time.perf_counter()
        while True:
            with read_run(path) as log:
                got = sum(log.frame_counts().values())
            if got >= n:
                break
            if got != last:
                last, t_last = got, time.perf_counter()
            elif time.perf_counter() - t_last > 5:
                break
            time.sleep(0.05)
        t_done = time.perf_counter()
        cpu1 = _cpu_s(proc.pid)
        proc.send_signal(signal.SIGTERM)
        summary = proc.communicate(timeout=60)[0].strip()
    with read_run(path) as log:
        counts = log.frame_counts()
        order_ok = all(
            [bytes(m.data) for m in log.frames(seg, order="file")] == [bytes(m.data) for m in frames[k::2]]
            for k, seg in ((0, "ecu"), (1, "plant")))
        max_backlog = int(log.run_summary.get("max_backlog", -1)) if log.run_summary else -1
    # t_done includes up to one flush interval (0.2 s) and the 50 ms file poll,
    # so n / (t_done - t0) is a lower bound of what the logger sustains.
    return {"rate_hz": rate_hz or "blast", "frames": n, "send_frames_per_s": n / send_s,
            "logged_frames_per_s_lower_bound": n / (t_done - t0), "lag_after_last_send_s": t_done - t_sent,
            "logger_cpu_fraction_of_one_core": (cpu1 - cpu0) / (t_done - t0),
            "lost": n - sum(counts.values()), "order_exact": order_ok, "max_backlog": max_backlog,
            "summary": summary}


def _cpu_s(pid: int) -> float:
    """User + system CPU time [s] of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------- reader


def bench_reader(frames: list[can.Message], tmp: Path, repeat: int) -> dict:
    import mcap.reader

    path = tmp / "read.mcap"
    big = frames * repeat
    with RunLogWriter(path, segments=["ecu", "plant"]) as w:
        for i, m in enumerate(big):
            w.write_frame("ecu" if i & 1 else "plant", m)
    n = len(big)
    res = {"frames": n, "file_bytes": path.stat().st_size}

    def timed(label, fn, count):
        t = time.perf_counter()
        k = fn()
        dt = time.perf_counter() - t
        assert k == count, (label, k, count)
        res[label] = count / dt

    def frames_():
        with read_run(path) as log:
            return sum(1 for _ in log.frames())

    def frames_file():
        with read_run(path) as log:
            return sum(1 for _ in log.frames(order="file"))

    def records():
        with read_run(path) as log:
            return sum(1 for _ in log.frame_records("ecu", order="file"))

    def decoded():
        with read_run(path) as log:
            return sum(1 for _ in log.decoded())

    def mcap_lib():
        k = 0
        with open(path, "rb") as f:
            for _, ch, msg in mcap.reader.make_reader(f).iter_messages(topics=["/can/ecu/raw", "/can/plant/raw"]):
                json.loads(msg.data)
                k += 1
        return k

    timed("frames_per_s (time order)", frames_, n)
    timed("frames_per_s (file order)", frames_file, n)
    timed("frame_records_per_s (one segment)", records, n // 2)
    timed("decoded_per_s", decoded, n)
    timed("mcap SeekingReader iter_messages + json.loads per_s", mcap_lib, n)
    cut = tmp / "cut.mcap"
    data = path.read_bytes()
    with read_run(path) as log:
        last_chunk = max(c.offset for c in log._file_chunks)
    cut.write_bytes(data[:last_chunk])  # no summary: the recovery scan
    with read_run(cut) as log:
        m = sum(log.frame_counts().values())
    t = time.perf_counter()
    with read_run(cut) as log:
        k = sum(1 for _ in log.frames(order="file"))
    res["recovered frames_per_s (file without summary, incl. scan)"] = k / (time.perf_counter() - t)
    assert k == m
    return res


# ----------------------------------------------------------------- run-like load: kills, RSS, line rate

#: The rig's line rate: ~3,350 frames/s per segment (docs/can.md), both segments logged.
RIG_RATE_HZ = 6700.0


def _rt_load(period_s: float, busy_s: float, stop) -> None:
    """One stand-in for a rig node: a 1 kHz loop that computes ``busy_s`` of every period, SCHED_FIFO 80 if allowed."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
    except (OSError, AttributeError):
        pass
    t = time.monotonic()
    while not stop.is_set():
        t += period_s
        end = time.monotonic() + busy_s
        while time.monotonic() < end:
            pass
        wait = t - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        else:
            t = time.monotonic()


def _paced_sender(address: str, rate_hz: float, seconds: float, go, t0_q) -> None:
    """The rig's frame mix at ``rate_hz`` over both channels for ``seconds`` (1 ms bursts); reports its start time."""
    from hil.can.embedded import EmbeddedBus

    frames = make_frames(int(rate_hz * 0.2))
    buses = [EmbeddedBus("vcan0", address=address), EmbeddedBus("vcan1", address=address)]
    go.wait(30)
    t0_wall, t0 = time.time(), time.perf_counter()
    t0_q.put(t0_wall)
    i, n = 0, int(rate_hz * seconds)
    try:
        while i < n:
            due = t0 + i / rate_hz
            wait = due - time.perf_counter()
            if wait > 5e-4:
                time.sleep(wait)
            buses[i & 1].send(frames[i % len(frames)])
            i += 1
    except Exception:  # noqa: BLE001 - the benchmark tore the bus down
        pass
    for b in buses:
        b.shutdown()


def _start_logger(address: str, path: Path, extra: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli.main", "log", "--bus", f"ecu=embedded:vcan0@{address}",
         "--bus", f"plant=embedded:vcan1@{address}", "--out", str(path), "--no-timing", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    assert line.startswith("ready"), (line, proc.stderr.read())
    return proc


class _Load:
    """``n`` node stand-ins, each busy ``duty`` of every 1 ms."""

    def __init__(self, n: int, duty: float) -> None:
        ctx = mp.get_context("fork")
        self.stop = ctx.Event()
        self.procs = [ctx.Process(target=_rt_load, args=(1e-3, duty * 1e-3, self.stop), daemon=True) for _ in range(n)]

    def __enter__(self):
        for p in self.procs:
            p.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for p in self.procs:
            p.join(5)


def bench_kills(n_kills: int, rate_hz: float, tmp: Path, *, load: int, duty: float, flush_s: float, seed: int) -> dict:
    """``n_kills`` runs at the rig's line rate; each ``hil log`` is SIGKILLed at a random time; what the file lost."""
    import random

    from hil.can.embedded import EmbeddedBusServer

    rng = random.Random(seed)
    ctx = mp.get_context("fork")
    rows = []
    with _Load(load, duty), EmbeddedBusServer() as srv:
        for k in range(n_kills):
            path = tmp / f"kill-{k}.mcap"
            t_kill_after = rng.uniform(1.0, 8.0)
            proc = _start_logger(srv.address, path, ["--flush-interval", repr(flush_s)])
            go, q = ctx.Event(), ctx.Queue()
            sender = ctx.Process(target=_paced_sender, args=(srv.address, rate_hz, t_kill_after + 1.0, go, q))
            sender.start()
            go.set()
            t0_wall = q.get(timeout=60)
            time.sleep(max(0.0, t0_wall + t_kill_after - time.time()))
            t_kill = time.time()
            proc.kill()
            proc.wait()
            sender.join(30)
            with read_run(path) as log:
                last = max((m.timestamp for m in log.frames(order="file")), default=t0_wall)
                logged = sum(log.frame_counts().values())
                status = log.logger_status()
            sent_before_kill = int((t_kill - t0_wall) * rate_hz)
            rows.append({"kill_after_s": t_kill - t0_wall, "lost_s": t_kill - last,
                         "frames_sent_before_kill": sent_before_kill, "frames_in_file": logged,
                         "frames_lost": sent_before_kill - logged,
                         "dropped_counted": (status or {}).get("dropped", {}),
                         "max_backlog_seen": (status or {}).get("max_backlog")})
            print(f"kill {k + 1}/{n_kills}: after {rows[-1]['kill_after_s']:.2f} s, lost {rows[-1]['lost_s']:.3f} s "
                  f"({rows[-1]['frames_lost']} frames)", flush=True)
    lost = sorted(r["lost_s"] for r in rows)
    return {"rate_hz": rate_hz, "flush_interval_s": flush_s, "load_processes": load, "load_duty": duty,
            "kills": rows, "lost_s_min": lost[0], "lost_s_median": lost[len(lost) // 2], "lost_s_max": lost[-1],
            "within_flush_interval": sum(x <= flush_s for x in lost)}


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bench_line_rate(seconds: float, rate_hz: float, tmp: Path, *, load: int, duty: float) -> dict:
    """``hil log`` at the rig's line rate for ``seconds`` under the load: loss, drops, backlog, CPU and RSS over time."""
    from hil.can.embedded import EmbeddedBusServer

    ctx = mp.get_context("fork")
    path = tmp / "line-rate.mcap"
    samples = []
    with _Load(load, duty), EmbeddedBusServer() as srv:
        proc = _start_logger(srv.address, path, [])
        go, q = ctx.Event(), ctx.Queue()
        sender = ctx.Process(target=_paced_sender, args=(srv.address, rate_hz, seconds, go, q))
        sender.start()
        cpu0 = _cpu_s(proc.pid)
        go.set()
        t0_wall = q.get(timeout=60)
        while sender.is_alive():
            samples.append((time.time() - t0_wall, _rss_mb(proc.pid)))
            sender.join(1.0)
        cpu1 = _cpu_s(proc.pid)
        time.sleep(1.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    with read_run(path) as log:
        logged = sum(log.frame_counts().values())
        summary = log.run_summary or {}
    sent = int(rate_hz * seconds)
    warm = [r for t, r in samples if t >= 5.0] or [r for _, r in samples]
    half = len(warm) // 2
    return {"rate_hz": rate_hz, "seconds": seconds, "load_processes": load, "load_duty": duty, "frames_sent": sent,
            "frames_logged": logged, "dropped": summary.get("dropped_total"), "max_backlog": summary.get("max_backlog"),
            "status": summary.get("status"), "exit_code": proc.returncode, "summary_line": out.strip(),
            "logger_cpu_fraction_of_one_core": (cpu1 - cpu0) / seconds,
            "rss_mb_at_5s": warm[0], "rss_mb_end": warm[-1], "rss_mb_max": max(warm),
            "rss_mb_median_first_half": sorted(warm[:half] or warm)[len(warm[:half] or warm) // 2],
            "rss_mb_median_second_half": sorted(warm[half:])[len(warm[half:]) // 2],
            "rss_samples": samples}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50_000)
    ap.add_argument("--seconds", type=float, default=3.0, help="length of the paced embedded runs")
    ap.add_argument("--read-repeat", type=int, default=4, help="reader file = frames x this")
    ap.add_argument("--only", choices=("throughput", "kills", "line-rate", "writer"), default=None,
                    help="run one part (default: throughput, i.e. writer/virtual/embedded/reader)")
    ap.add_argument("--kills", type=int, default=20, help="SIGKILLs of hil log (--only kills)")
    ap.add_argument("--line-seconds", type=float, default=150.0, help="length of the line-rate run (--only line-rate)")
    ap.add_argument("--load", type=int, default=3, help="node stand-ins (1 kHz loops, SCHED_FIFO 80 if allowed)")
    ap.add_argument("--duty", type=float, default=0.25, help="busy fraction of each stand-in's 1 ms period")
    ap.add_argument("--rig-ms", type=int, default=8000, help="plant steps of the rig mix (--only writer)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds per variant (--only writer)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-logger-"))
    out: dict = {"host": os.uname().nodename, "cpus": os.cpu_count(), "python": sys.version.split()[0],
                 "loadavg_1min_at_start": os.getloadavg()[0]}
    try:
        if args.only == "kills":
            out["kills"] = bench_kills(args.kills, RIG_RATE_HZ, tmp, load=args.load, duty=args.duty, flush_s=1.0,
                                       seed=args.seed)
            print("kills:", json.dumps({k: v for k, v in out["kills"].items() if k != "kills"}, indent=1))
            return _done(out, args, tmp)
        if args.only == "writer":
            out["writer_rig"] = bench_writer_rig(args.rig_ms, args.rounds, tmp)
            print("writer, rig mix:", json.dumps(out["writer_rig"], indent=1))
            return _done(out, args, tmp)
        if args.only == "line-rate":
            out["line_rate"] = bench_line_rate(args.line_seconds, RIG_RATE_HZ, tmp, load=args.load, duty=args.duty)
            print("line rate:", json.dumps({k: v for k, v in out["line_rate"].items() if k != "rss_samples"},
                                           indent=1))
            return _done(out, args, tmp)
        frames = make_frames(args.frames)
        out["writer"] = bench_writer(frames, tmp)
        print("writer:", json.dumps(out["writer"], indent=1))
        out["virtual"] = bench_virtual(frames, tmp)
        print("virtual:", json.dumps(out["virtual"], indent=1))
        out["embedded"] = []
        for rate in (4000.0, 8000.0):
            r = bench_embedded(make_frames(int(rate * args.seconds)), rate, tmp)
            out["embedded"].append(r)
            print("embedded:", json.dumps(r, indent=1))
        r = bench_embedded(frames, None, tmp)
        out["embedded"].append(r)
        print("embedded:", json.dumps(r, indent=1))
        out["reader"] = bench_reader(frames, tmp, args.read_repeat)
        print("reader:", json.dumps(out["reader"], indent=1))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return _done(out, args, tmp)


def _done(out: dict, args, tmp: Path) -> int:
    shutil.rmtree(tmp, ignore_errors=True)
    out["loadavg_1min_at_end"] = os.getloadavg()[0]
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
