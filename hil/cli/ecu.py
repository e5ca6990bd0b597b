"""``hil ecu``: the lateral controller as a real-time (or lockstep) process on the ECU segment.

    hil ecu rig/scenarios/slc_cdob_pid_0p1.toml --bus embedded:vcan0@127.0.0.1:PORT

Runs the scenario's controller (modified CDOB + PID, PID, CDOB, Smith) on its
own clock with the newest tracking state and publishes one steering command
per period; a stale or invalid input latches the fail-safe (the command ramps
to zero). Its loop runs half a period behind the plant's on the host's period
grid (``--phase``), so the plant's sample has crossed the gateway when the
ECU wakes. Prints one ``ready`` line once its bus is open; stops after the
run's steps (printing ``done``), on ``RIG_CONTROL`` STOP or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse

from hil.cli.node_args import add_node_arguments, node_options
from hil.run.hygiene import ECU_PHASE


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ecu", help="the lateral controller as a real-time process on the ECU segment",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p, "ecu", phase=ECU_PHASE, priority=80)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.run.node_process import run_node_process

    return run_node_process(node_options(args), "ecu")
