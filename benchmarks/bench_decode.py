"""Benchmark: streaming ``hil decode`` of a 1 M-frame candump to CSV and Parquet, against python-can + cantools.

    python3 benchmarks/bench_decode.py [--frames 1000000] [--cache out/bench] [--rounds 3] [--json FILE]
    python3 benchmarks/bench_decode.py --mcap-minutes 10 [--cache out/bench]   # the rig's MCAP: decode, report

The log is the rig's own traffic: :func:`hil.logs.synth.simulate_realtime_run`
drives the plant, ECU and gateway objects in simulated time (0.1 s +- 5 ms
forward delay, wake jitter on both nodes), ``hil export --to candump`` writes
it as ``candump -L`` and the first ``--frames`` lines are kept (~47 MB for
1 M frames). It is cached under ``--cache``.

Each round runs, one after the other in fresh processes (so each peak RSS is
its own, read with ``wait4``), on the same machine under the same load:

``baseline``
    ``can.LogReader`` + cantools ``Message.decode(decode_choices=False)`` per
    frame + ``csv.writer``: the loop a user writes without hil.
``csv`` / ``parquet``
    ``hil decode LOG --out FILE`` (``--to parquet``), the command as shipped.

``csv (pipeline)``
    The same decode as a function in a bare process: the pipeline's own peak
    RSS, without what ``hil``'s command-line parser imports for every command.

Reported per variant: best and median frames/s over the rounds (wall time),
frames per CPU second (user + system, which the other jobs on a shared host
disturb less than the wall time), peak RSS, and the ratio of each hil
variant to the baseline *of the same round* (medians, wall and CPU). Goals (issue 11): >= 300,000 frames/s, i.e. >= 3x the baseline
measured in the same run, and <= 100 MB peak RSS.

``--mcap-minutes N`` instead times, on a synthetic N-minute 1 kHz run of the
rig (MCAP, ~6,700 frames per second of run, cached), the streaming decode of
the MCAP to CSV and ``hil report`` (analysis, offline simulation, plots,
report.html), each in a fresh process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

SCENARIO = """name = "bench_decode"
description = "Single lane change at 10 m/s, modified CDOB + PID, 0.1 s +- 5 ms forward delay"
[path]
maneuver = "single_lane_change"
[controller]
name = "cdob_pid"
[gateway]
seed = 1
fwd = { kind = "uniform", min_s = 0.095, max_s = 0.105 }
back = { kind = "constant", delay_s = 0.0005 }
"""

BASELINE = r"""
import can, csv, sys
from hil.can.codec import load_dbc
by = {(m.frame_id, m.is_extended_frame): m for m in load_dbc().messages}
with open(sys.argv[2], "w", newline="") as fh:
    w = csv.writer(fh)
    w.writerow(["timestamp_s", "channel", "message", "signals..."])
    for msg in can.LogReader(sys.argv[1]):
        m = by.get((msg.arbitration_id, msg.is_extended_id))
        if m is None or len(msg.data) != m.length:
            continue
        w.writerow([msg.timestamp, msg.channel, m.name, *m.decode(msg.data, decode_choices=False).values()])
"""


def make_log(cache: Path, frames: int) -> Path:
    """The cached candump of ``frames`` rig frames (written on first use)."""
    from hil.logs.export import export_log
    from hil.logs.synth import simulate_realtime_run

    cache.mkdir(parents=True, exist_ok=True)
    path = cache / f"rig_{frames}.log"
    if path.exists():
        return path
    scen = cache / "bench_decode.toml"
    scen.write_text(SCENARIO)
    mcap = cache / f"rig_{frames}.mcap"
    t = time.perf_counter()
    if not mcap.exists():
        simulate_realtime_run(scen, mcap, n_steps=int(frames / 6.3) + 1000, seed=1, t0_s=1.7e9,
                              plant_wake_max_s=100e-6, ecu_wake_max_s=150e-6)
    full = cache / f"rig_{frames}_full.log"
    export_log(mcap, "candump", full)
    with open(full, "rb") as src, open(path.with_suffix(".part"), "wb") as dst:
        for i, line in enumerate(src):
            if i >= frames:
                break
            dst.write(line)
    path.with_suffix(".part").replace(path)
    full.unlink()
    print(f"wrote {path}: {frames} frames, {path.stat().st_size / 1e6:.1f} MB in {time.perf_counter() - t:.0f} s")
    return path


def timed(cmd: list[str]) -> tuple[float, float, float]:
    """Wall time [s], CPU time (user + system) [s] and peak RSS [MB] of one child process (which must succeed)."""
    t = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t
    err = p.stderr.read().decode(errors="replace")
    p.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{err}")
    return dt, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def mcap_run(args) -> None:
    """Decode and report of a synthetic N-minute run of the rig, each in a fresh process."""
    from hil.logs.synth import simulate_realtime_run

    args.cache.mkdir(parents=True, exist_ok=True)
    path = args.cache / f"run_{args.mcap_minutes:g}min.mcap"
    if not path.exists():
        scen = args.cache / "bench_decode.toml"
        scen.write_text(SCENARIO)
        tmp = path.with_suffix(".part.mcap")
        simulate_realtime_run(scen, tmp, n_steps=round(args.mcap_minutes * 60_000), seed=1, t0_s=1.7e9,
                              plant_wake_max_s=100e-6, ecu_wake_max_s=150e-6)
        tmp.replace(path)
    for name, cmd in (("decode MCAP to CSV", ["decode", str(path), "--out", str(args.cache / "mcap.csv")]),
                      ("report", ["report", str(path), "--out", str(args.cache / "report")])):
        for r in range(args.rounds):
            dt, cpu, rss = timed([sys.executable, "-m", "hil.cli.main", *cmd])
            print(f"{name}: {dt:.2f} s (CPU {cpu:.2f} s), RSS {rss:.0f} MB (round {r + 1}, "
                  f"load {os.getloadavg()[0]:.1f})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--cache", type=Path, default=Path("out/bench"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--mcap-minutes", type=float, default=None)
    args = ap.parse_args()
    if args.mcap_minutes:
        mcap_run(args)
        return

    log = make_log(args.cache, args.frames)
    hil = [sys.executable, "-m", "hil.cli.main", "decode", str(log)]
    pipeline = ("import sys\nfrom hil.logs.stream import decode_log\n"
                "with open(sys.argv[2], 'wb') as fh:\n    decode_log(sys.argv[1], fh)\n")
    variants = {
        "baseline": [sys.executable, "-c", BASELINE, str(log), str(args.cache / "baseline.csv")],
        "csv": hil + ["--out", str(args.cache / "decoded.csv")],
        "parquet": hil + ["--to", "parquet", "--out", str(args.cache / "decoded.parquet")],
        "csv (pipeline)": [sys.executable, "-c", pipeline, str(log), str(args.cache / "decoded2.csv")],
    }
    runs: dict[str, list] = {k: [] for k in variants}
    loads = []
    for r in range(args.rounds):
        loads.append(os.getloadavg()[0])
        for name, cmd in variants.items():
            dt, cpu, rss = timed(cmd)
            runs[name].append((dt, rss, cpu))
            print(f"round {r + 1}: {name:14s} {dt:6.2f} s  {args.frames / dt:10,.0f} frames/s  CPU {cpu:6.2f} s  "
                  f"RSS {rss:5.0f} MB  (load {os.getloadavg()[0]:.1f})", flush=True)
    result = {"frames": args.frames, "log_bytes": log.stat().st_size, "rounds": args.rounds,
              "load_avg_1min": loads, "python": platform.python_version(), "cpus": os.cpu_count()}
    for name, rs in runs.items():
        rates = [args.frames / dt for dt, _, _ in rs]
        result[name] = {"frames_per_s_best": max(rates), "frames_per_s_median": statistics.median(rates),
                        "frames_per_cpu_s_median": statistics.median(args.frames / c for _, _, c in rs),
                        "peak_rss_mb_max": max(rss for _, rss, _ in rs), "wall_s": [dt for dt, _, _ in rs],
                        "cpu_s": [c for _, _, c in rs]}
    for name in ("csv", "parquet", "csv (pipeline)"):
        ratios = [b[0] / h[0] for b, h in zip(runs["baseline"], runs[name])]
        result[name]["ratio_to_baseline_median"] = statistics.median(ratios)
        result[name]["ratio_to_baseline_per_round"] = ratios
        result[name]["cpu_ratio_to_baseline_median"] = statistics.median(
            b[2] / h[2] for b, h in zip(runs["baseline"], runs[name]))
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
