"""``hil sim``: the offline simulator — the paper's matrix, the robustness matrix or one scenario file.

    hil sim --paper --out out/paper              # Figs. 12-17, results.csv, summary
    hil sim --robustness --out out/robustness    # every controller x every fault: robustness.csv, figures
    hil sim rig/scenarios/slc_cdob_pid.toml       # one scenario
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path as FsPath

from hil.run.progress import Progress
from hil.errors import ConfigError

_ENGINE_LABEL = {"kernel": "compiled kernel", "objects": "controller objects"}

#: Paper figure numbers (trajectory, error) per path.
FIGURES = {"single_lane_change": (12, 13), "double_lane_change": (14, 15), "elastic_band": (16, 17)}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="offline closed-loop simulation (paper matrix or one scenario)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", help="scenario TOML file (omit with --paper)")
    p.add_argument("--paper", action="store_true", help="run the paper's matrix: 3 paths x 5 delays x {CDOB+PID, PID}")
    p.add_argument("--robustness", action="store_true",
                   help="run every controller x every fault (SLC, 10 m/s, 0.1 s input delay, 20 s; docs/robustness.md)")
    p.add_argument("--controller", action="append", default=None, metavar="NAME",
                   help="with --robustness: only this controller (repeatable; predictors with and without the "
                        "delay estimate)")
    p.add_argument("--fault", action="append", default=None, metavar="NAME",
                   help="with --robustness: only this fault (repeatable)")
    p.add_argument("--out", type=FsPath, default=None, help="output folder (default out/paper or out/sim/<name>)")
    p.add_argument("--delay-at", choices=("input", "output", "both"), default="input",
                   help="where the matrix's delay sits: ECU->plant input (Fig. 5a, default), plant->ECU, or both")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--engine", choices=("auto", "kernel", "objects"), default="auto",
                   help="auto (default): the compiled kernel, else the controller objects; objects: force the "
                        "objects (the ECU's code path, ~50x slower); kernel: the kernel or an error")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.paper + args.robustness + bool(args.scenario) != 1:
        raise ConfigError("give either --paper or one scenario file, or --robustness")
    if (args.controller or args.fault) and not args.robustness:
        raise ConfigError("--controller and --fault select rows and columns of --robustness")
    if args.paper:
        return _run_paper(args)
    if args.robustness:
        return _run_robustness(args)
    return _run_scenario(args)


def _selection(args: argparse.Namespace):
    from hil.control.factory import DELAY_CONTROLLERS, check_controller_name
    from hil.sim.robustness import CONTROLLERS, FAULTS

    rows = CONTROLLERS
    if args.controller:
        names = [check_controller_name(n) for n in dict.fromkeys(args.controller)]
        rows = tuple((n, e) for n in names for e in ((False, True) if n in DELAY_CONTROLLERS else (False,)))
    faults = FAULTS
    if args.fault:
        known = {f.name: f for f in FAULTS}
        bad = [n for n in args.fault if n not in known]
        if bad:
            raise ConfigError(f"unknown fault {bad[0]!r}; choose from {', '.join(known)}")
        faults = tuple(known[n] for n in dict.fromkeys(args.fault))
    return rows, faults


def _run_robustness(args: argparse.Namespace) -> int:
    from hil.sim.robustness import (
        ROBUSTNESS_COLUMNS,
        goal_report,
        run_estimator_study,
        run_robustness,
        table_text,
        write_robustness_csv,
    )

    rows_sel, faults = _selection(args)
    out = args.out or FsPath("out/robustness")
    out.mkdir(parents=True, exist_ok=True)
    matrix = run_robustness(controllers=rows_sel, faults=faults, engine=args.engine,
                            progress=Progress(f"simulating {len(rows_sel) * len(faults)} runs"))
    rows = matrix.rows()
    write_robustness_csv(rows, out / "robustness.csv")
    files = [out / "robustness.csv"]
    if not (args.controller or args.fault):
        study = run_estimator_study(progress=Progress("estimator study (true 0.15 s, 0.1 s configured)"),
                                    engine=args.engine)
        write_robustness_csv(study, out / "estimator.csv", ("controller", "estimate_delay", "delay_uncertainty")
                             + ROBUSTNESS_COLUMNS[2:])
        files.append(out / "estimator.csv")
    if not args.no_plots:
        from hil.sim.robustness_plots import plot_robustness_table, plot_robustness_traces

        files += [plot_robustness_table(matrix, out), plot_robustness_traces(matrix, out)]
    print(table_text(rows))
    if any(r["controller"] == "cdob_pid" and r["fault"] == "none" for r in rows):
        print("\ngoals (max |e_y| <= 0.2 m and |e_y end| <= 5 mm under every fault, stable, "
              "no-fault max |e_y| <= the modified CDOB's):")
        for g in goal_report(rows):
            print(f"  {g['row']:<18} worst max|e_y| {g['worst_max_abs_ey_m']:.3g} m ({g['worst_fault']}), "
                  f"worst |end| {1e3 * g['worst_abs_e_y_end_m']:.3g} mm, no fault {g['none_max_abs_ey_m']:.3g} m: "
                  f"{'MET' if g['meets_goals'] else 'not met'}")
    print("\nwrote:")
    for f in files:
        print(f"  {f}")
    return 0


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
