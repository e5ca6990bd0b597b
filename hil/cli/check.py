"""``hil check``: judge a run against a budget; exit 0 pass, 1 fail, 2 bad input, 3 host too noisy to judge.

    hil check runs/slc_cdob_pid_0p1 --budget rig/budgets/nightly.toml --junit out/hil-check.xml

One check per metric in the budget's [limits] table (measured <= limit, or a
{min, max} range), printed as a table and written as JUnit XML (one testcase
per metric, the failure message says measured vs limit). With
max_host_noise_p99_s in the budget, a run whose host probe (hil.host_probe in
the MCAP, or host_probe in summary.json) was noisier is not judged: exit 3 and
every testcase skipped. Budget format: docs/logs.md; the metrics, one table:
docs/running.md. --metrics-out writes every metric of the run as JSON (the
offline comparison included), the same figures as summary.json's "metrics".
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="pass/fail a run against a budget TOML (exit 0/1; 3 = host too noisy)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path, help="runs/<name>/ folder or a run.mcap")
    p.add_argument("--budget", type=Path, required=True, help="budget TOML ([limits] table)")
    p.add_argument("--junit", type=Path, default=None, metavar="FILE.xml", help="also write JUnit XML")
    p.add_argument("--dbc", type=Path, default=None, help="decode with this DBC (default: the attached one)")
    p.add_argument("--metrics-out", type=Path, default=None, metavar="FILE.json",
                   help="also write every metric of the run as JSON (null: not measured)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.errors import HilError
    from hil.logs.analysis import analyse_run
    from hil.logs.budget import check_budget, format_table, junit_error_xml, junit_xml, load_budget, write_junit

    t0 = time.perf_counter()
    try:
        budget = load_budget(args.budget)
        needs_sim = args.metrics_out is not None or any("sim" in k.split(".", 1)[0] for k in budget.limits)
        a = analyse_run(args.run, simulate=needs_sim, dbc=args.dbc)
    except HilError as exc:
        if args.junit is not None:  # CI still finds a report, with the reason as an <error>
            write_junit(args.junit, junit_error_xml(str(exc), run=str(args.run), budget=str(args.budget)))
        raise
    result = check_budget(a.metrics(), budget, host_probe=a.host_probe, run=str(a.path))
    if args.metrics_out is not None:
        _write(args.metrics_out, json.dumps(a.run_metrics().to_json(), indent=1) + "\n")
    result.time_s = time.perf_counter() - t0
    print(format_table(result))
    if args.junit is not None:
        write_junit(args.junit, junit_xml(result))
    return result.exit_code


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
