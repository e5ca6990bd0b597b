"""Benchmark: the 10,000-run SLC sweep (rig/sweeps/slc_10k.toml) end to end, wall time and peak memory.

    python3 benchmarks/bench_sweep.py [--sweep rig/sweeps/slc_10k.toml] [--workers 2] [--json out/bench_sweep.json]

Runs ``hil sweep FILE --out TMP`` in a fresh process (start-up, validation of every
run, the chunks on local processes, results.parquet and the figures) and samples
the resident memory of its whole process tree (the command and its workers) every
20 ms. Goal (issue 10): <= 20 s and <= 2 GiB peak on this 2-core machine, with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tree_rss_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and every descendant (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in open(f"/proc/{p}/status"):
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) * 1024
        except OSError:
            pass
        todo.extend(children.get(p, []))
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweep", type=Path, default=ROOT / "rig" / "sweeps" / "slc_10k.toml")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "hil.cli.main", "sweep", str(args.sweep), "--out", out]
        cmd += ["--workers", str(args.workers)] if args.workers else []
        cmd += ["--no-plots"] if args.no_plots else []
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        peak = 0
        while proc.poll() is None:
            peak = max(peak, tree_rss_bytes(proc.pid))
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        stdout = proc.stdout.read()
        if proc.returncode:
            raise SystemExit(f"hil sweep failed ({proc.returncode})")
        n_png = len(list(Path(out).glob("*.png")))
    fig = {"sweep": str(args.sweep), "wall_s": wall, "peak_tree_rss_gib": peak / 2**30, "figures": n_png,
           "load_avg_1m_at_start": load, "summary": stdout.strip().splitlines()[0]}
    print(f"{fig['summary']}\n  wall {wall:.1f} s (start-up, validation, runs, table, {n_png} figures), "
          f"peak RSS of the process tree {fig['peak_tree_rss_gib']:.2f} GiB, load average {load:.1f} at start")
    print(f"  goals: <= 20 s -> {'met' if wall <= 20 else 'MISSED'}, <= 2 GiB -> "
          f"{'met' if peak <= 2 * 2**30 else 'MISSED'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(fig, indent=2) + "\n")


if __name__ == "__main__":
    main()
