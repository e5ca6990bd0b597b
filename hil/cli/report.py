"""``hil report``: a run's timing and tracking as report.html (opens without a server), PNGs and report.json.

    hil report runs/slc_cdob_pid_0p1            # writes runs/slc_cdob_pid_0p1/report.html, *.png, report.json
    hil report capture.mcap --out /tmp/rep --no-sim

From the MCAP alone: per-message period jitter and per-node wake latency
(p50/p90/p99/p99.9/max, deadline misses, histograms), the injected delay per
direction (frames matched across both segments), tracking error and steering,
and the offline simulation of the attached scenario beside them. Definitions:
docs/logs.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="timing and tracking report of a run (HTML, PNG, JSON)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="runs/<name>/ folder or a run.mcap")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: the run folder for a run.mcap, else <name>_report/ beside it)")
    p.add_argument("--dbc", type=Path, default=None, help="decode with this DBC (default: the attached one)")
    p.add_argument("--no-sim", action="store_true", help="skip the offline simulation of the attached scenario")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.logs.analysis import analyse_run
    from hil.logs.report import format_value, write_report

    a = analyse_run(args.run, simulate=not args.no_sim, dbc=args.dbc)
    if args.out is not None:
        out = args.out
    elif a.path.name == "run.mcap":
        out = a.run_dir  # beside run.mcap, the files hil run writes
    else:
        out = a.path.with_name(a.path.stem + "_report")
    page = write_report(a, out)
    m = a.metrics()
    for note in a.notes:
        print(f"hil report: {note}", file=sys.stderr)
    keys = ("period_jitter_p99_s", "heartbeat_jitter_p99_s", "wake_latency_p99_s", "deadline_misses",
            "delay_fwd_p99_s", "delay_back_p99_s", "frames_lost", "max_abs_ey_m")
    print(", ".join(f"{k} {format_value(k, m[k])}" for k in keys))
    print(f"wrote {page}")
    return 0
