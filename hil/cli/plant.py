"""``hil plant``: the vehicle model of Eq. (5) as a real-time (or lockstep) process on the plant segment.

    hil plant rig/scenarios/slc_cdob_pid_0p1.toml --bus embedded:vcan1@127.0.0.1:PORT

Integrates the scenario's model at its rate (1 kHz default), publishes the
tracking state every step and applies the latest valid steering command
(zero-order hold); a missing or invalid command latches the documented
fail-safe (docs/rig.md). Prints one ``ready`` line once its bus is open, runs
READY until ``RIG_CONTROL`` START, stops after the run's steps (printing
``done``), on STOP or on SIGINT/SIGTERM. ``hil run`` starts it; run it by hand
to put your own ECU on the other segment (docs/running.md).
"""

from __future__ import annotations

import argparse

from hil.cli.node_args import add_node_arguments, node_options


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="the vehicle model as a real-time process on the plant segment",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p, "plant", phase=0.0, priority=80)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.run.node_process import run_node_process

    return run_node_process(node_options(args), "plant")
