"""``hil sim``: the offline simulator — the paper's matrix or one scenario file.

    hil sim --paper --out out/paper          # Figs. 12-17, results.csv, summary
    hil sim rig/scenarios/slc_cdob_pid.toml   # one scenario
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path as FsPath

from hil.cli.progress import Progress
from hil.errors import ConfigError

_ENGINE_LABEL = {"kernel": "compiled kernel", "objects": "controller objects"}

#: Paper figure numbers (trajectory, error) per path.
FIGURES = {"single_lane_change": (12, 13), "double_lane_change": (14, 15), "elastic_band": (16, 17)}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="offline closed-loop simulation (paper matrix or one scenario)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", help="scenario TOML file (omit with --paper)")
    p.add_argument("--paper", action="store_true", help="run the paper's matrix: 3 paths x 5 delays x {CDOB+PID, PID}")
    p.add_argument("--out", type=FsPath, default=None, help="output folder (default out/paper or out/sim/<name>)")
    p.add_argument("--delay-at", choices=("input", "output", "both"), default="input",
                   help="where the matrix's delay sits: ECU->plant input (Fig. 5a, default), plant->ECU, or both")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--engine", choices=("auto", "kernel", "objects"), default="auto",
                   help="auto (default): the compiled kernel, else the controller objects; objects: force the "
                        "objects (the ECU's code path, ~50x slower); kernel: the kernel or an error")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.paper == bool(args.scenario):
        raise ConfigError("give either --paper or one scenario file")
    if args.paper:
        return _run_paper(args)
    return _run_scenario(args)


def _run_paper(args: argparse.Namespace) -> int:
    from hil.sim.paper import run_paper_matrix, summary_table, write_results_csv

    out = args.out or FsPath("out/paper")
    out.mkdir(parents=True, exist_ok=True)
    matrix = run_paper_matrix(delay_at=args.delay_at, progress=Progress("simulating 30 runs"), engine=args.engine)
    rows = matrix.rows()
    write_results_csv(rows, out / "results.csv")
    files = [out / "results.csv"]
    if not args.no_plots:
        from hil.sim.plots import plot_matrix_path

        for name in dict.fromkeys(p for p, _ in matrix.labels):
            files += plot_matrix_path(matrix, name, out, figure_numbers=FIGURES.get(name))
    print(summary_table(rows))
    print(f"\ndelay at the plant {'input' if args.delay_at == 'input' else args.delay_at}; "
          f"stepped by the {_ENGINE_LABEL[matrix.result.engine]}; wrote:")
    for f in files:
        print(f"  {f}")
    return 0


def _run_scenario(args: argparse.Namespace) -> int:
    from hil.scenario import load_scenario, plan_run
    from hil.sim.paper import summary_table, write_results_csv
    from hil.sim.scenario_run import plan_streams, run_spec, simulate_scenario

    scenario = load_scenario(args.scenario)
    plan = plan_run(scenario, clock="lockstep")
    out = args.out or FsPath("out/sim") / scenario.name
    out.mkdir(parents=True, exist_ok=True)
    spec = run_spec(plan)
    streams = plan_streams(plan)
    for note in streams.notes(plan):
        print(f"hil sim: note: {note}", file=sys.stderr)
    result = simulate_scenario(plan, streams=streams, progress=Progress(f"simulating {scenario.name}"),
                               engine=args.engine)
    m = result.metrics[0]
    row = {"path": spec.path.name, "controller": spec.controller,
           "delay_s": scenario.delay_fwd_s + scenario.delay_back_s, **m.as_dict()}
    write_results_csv([row], out / "results.csv")
    t, e_y, steer = result.trace(0)
    with open(out / "trace.csv", "w", encoding="utf-8") as fh:
        fh.write("t_s,e_y_m,steer_rad\n")
        for a, b, c in zip(t, e_y, steer):
            fh.write(f"{a:.6f},{b:.9g},{c:.9g}\n")
    (out / "summary.json").write_text(json.dumps({"scenario": scenario.name, **m.as_dict(),
                                                   "delay_fwd_s": scenario.delay_fwd_s,
                                                   "delay_back_s": scenario.delay_back_s}, indent=2) + "\n")
    print(summary_table([row]))
    print(f"\nstepped by the {_ENGINE_LABEL[result.engine]}; wrote {out / 'results.csv'}, {out / 'trace.csv'}, {out / 'summary.json'}")
    return 0
