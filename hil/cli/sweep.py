"""``hil sweep``: many closed-loop runs over axes of a base scenario, into one table and robustness maps.

    hil sweep rig/sweeps/slc_10k.toml --out out/slc_10k          # local cores
    hil sweep SWEEP.toml --out DIR --workers 1                   # in this process
    hil sweep SWEEP.toml --out DIR --scheduler tcp://host:8786   # a Dask cluster (pip install 'hil[sweep]')

Writes DIR/results.parquet (pyarrow) or DIR/results.csv, one row per run, and
one PNG per metric over the two figure axes. Interrupted, the same command
resumes: finished chunks are on disk (DIR/chunks/) and are not run again.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from hil.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="many runs over axes of a scenario: a results table and robustness maps",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", type=Path, help="sweep TOML file (rig/sweeps/*.toml)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/sweep/<name>)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: every core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="send the chunks to this Dask distributed scheduler instead of local processes")
    p.add_argument("--format", choices=("parquet", "csv"), default=None,
                   help="results format (default parquet if pyarrow is installed, else csv)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.run.progress import CountProgress
    from hil.sweep.run import run_sweep
    from hil.sweep.spec import load_sweep

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise ConfigError(f"--scheduler must be an address such as tcp://host:8786, got {args.scheduler!r}")
    spec = load_sweep(args.sweep)
    out = args.out or Path("out/sweep") / spec.name
    t0 = time.perf_counter()
    outcome = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler, fmt=args.format,
                        progress=CountProgress(f"sweep {spec.name}"))
    sim_s = time.perf_counter() - t0
    files = [outcome.results_file]
    if not args.no_plots and spec.figures:
        from hil.sweep.figures import plot_sweep

        files += plot_sweep(outcome.rows, spec.figures, out, title=spec.name)
    resumed = f", {outcome.chunks_resumed} of {outcome.chunks_total} chunks found done" if outcome.chunks_resumed else ""
    print(f"{len(outcome.rows)} runs in {sim_s:.1f} s{resumed}; wrote:")
    for f in files:
        print(f"  {f}")
    return 0
