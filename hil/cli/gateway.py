"""``hil gateway``: the delay gateway bridging the ECU segment and the plant segment.

    hil gateway rig/scenarios/slc_cdob_pid_0p1.toml --bus embedded:vcan0@ADDR --bus-plant embedded:vcan1@ADDR

Forwards every frame between the segments with the scenario's delay and loss
model per direction (``[delay]`` / ``[gateway]``: ``fwd`` = ECU -> plant, the
paper's input delay; ``back`` = plant -> ECU), keeping per-ID order. In real
time it sleeps until the earlier of its next tick and the next release (both
absolute deadlines) and wakes on every received frame; in lockstep it delays
by whole simulated steps and closes each step with ``RIG_SYNC``. Prints one
``ready`` line once both buses are open; ends on SIGINT/SIGTERM (lockstep:
after the run's steps) and writes the delays it applied (``--stats-out``).
"""

from __future__ import annotations

import argparse

from hil.cli.node_args import DEFAULT_BUS, add_node_arguments, node_options


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gateway", help="the delay gateway between the ECU and plant segments",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p, "gateway", phase=0.0, priority=85)
    p.add_argument("--bus-plant", default=DEFAULT_BUS["plant"], metavar="SPEC",
                   help=f"the plant segment (default {DEFAULT_BUS['plant']}); --bus is the ECU segment")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.run.node_process import run_gateway_process

    return run_gateway_process(node_options(args))
