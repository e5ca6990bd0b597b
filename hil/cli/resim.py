"""``hil resim``: feed a run's recorded tracking inputs into a controller and diff its commands against the recorded ones.

    hil resim runs/slc/run.mcap                              # the run's own controller: expect no divergence
    hil resim runs/slc/run.mcap --gain kp=0.9 --out diff.csv # does a retuned PID keep the old behaviour?
    hil resim capture.log --controller pid --scenario rig/scenarios/slc_pid.toml

Prints max/RMS difference and the first divergence (step and time); exit 0
when no command differs by more than the tolerance (default half a DELTA_F
step, 5e-6 rad), 1 when one does. Matching rule (which recorded command
answers which tracking input, by the STEP fields): docs/logs.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.control.registry import CONTROLLER_NAMES


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("resim", help="re-simulate a run's controller on its recorded inputs and diff the commands",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="the run's run.mcap (or a log of the ECU segment)")
    p.add_argument("--controller", default=None, metavar="NAME",
                   help=f"controller (default: the scenario's): {', '.join(CONTROLLER_NAMES)}")
    p.add_argument("--gain", default=None, metavar="kp=..,ki=..,kd=..", help="PID gains replacing the schedule's")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML (default: the one attached to the MCAP)")
    p.add_argument("--segment", default="ecu", help="the ECU's segment (default ecu)")
    p.add_argument("--dbc", type=Path, default=None)
    p.add_argument("--known-delay-steps", type=int, default=None, help="Smith predictor's round trip [steps]")
    p.add_argument("--tolerance", type=float, default=None, metavar="RAD", help="divergence threshold [rad]")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.csv", help="write the per-step comparison")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.logs.resim import parse_gains, resimulate

    result = resimulate(args.log, controller=args.controller, gains=parse_gains(args.gain),
                        scenario_file=args.scenario, segment=args.segment, dbc=args.dbc,
                        known_delay_steps=args.known_delay_steps, tolerance_rad=args.tolerance)
    print(result.summary_line())
    if args.out is not None:
        result.write_csv(args.out)
    return 1 if result.diverged else 0
