"""The options every node shell takes (``hil plant``, ``hil ecu``, ``hil gateway``), as a ``NodeProcessOptions``.

The shells are argparse only; what a node process does is
:mod:`hil.run.node_process`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["DEFAULT_BUS", "add_node_arguments", "node_options"]

#: Default bus of each shell (the rig's topology: ECU on vcan0, plant on vcan1).
DEFAULT_BUS = {"plant": "auto:vcan1", "ecu": "auto:vcan0", "gateway": "auto:vcan0"}


def add_node_arguments(p: argparse.ArgumentParser, node: str, *, phase: float, priority: int) -> None:
    """Add the options every node shell takes to ``p``."""
    from hil.rt.clock import RECOMMENDED_SPIN_S

    p.add_argument("scenario", type=Path, help="scenario TOML file")
    seg = "the ECU segment" if node in ("ecu", "gateway") else "the plant segment"
    p.add_argument("--bus", default=DEFAULT_BUS[node], metavar="SPEC",
                   help=f"{seg}: socketcan:vcan0, embedded:vcan0[@HOST:PORT], virtual:NAME, auto:vcan0 "
                        f"(default {DEFAULT_BUS[node]})")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None,
                   help="real time on the host clock, or lockstep in simulated time (default: [rig].clock)")
    p.add_argument("--rt", action=argparse.BooleanOptionalAction, default=True,
                   help="SCHED_FIFO, mlockall, frozen GC, PM QoS where permitted (a warning where not; default on)")
    p.add_argument("--cpu", type=int, default=None, metavar="N", help="pin the loop to CPU N")
    p.add_argument("--priority", type=int, default=priority, metavar="P",
                   help=f"SCHED_FIFO priority with --rt (default {priority})")
    p.add_argument("--spin-s", type=float, default=None, metavar="S",
                   help=f"busy-wait before each deadline (default {RECOMMENDED_SPIN_S:g} s with --rt, else 0)")
    p.add_argument("--phase", type=float, default=phase, metavar="F",
                   help=f"offset of the loop on the host's period grid, in periods (default {phase:g})")
    p.add_argument("--timing-to", default=None, metavar="ADDR",
                   help="send loop timing to the logger at ADDR (hil log's ready line; default $HIL_TIMING_ADDRESS)")
    p.add_argument("--run-id", type=int, default=None, metavar="N",
                   help="obey only RIG_CONTROL of this run (a MAC keyed by the id; binding, not security); the "
                        "run's secret in $HIL_BUS_KEY_FILE/$HIL_BUS_KEY_FD, if set, keys the MAC instead "
                        "(default: obey any)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run length: the node stops after ceil(S/dt) run steps (default [rig].duration_s, else "
                        "path length / speed + settle_s, as the simulator)")
    p.add_argument("--stats-out", type=Path, default=None, metavar="FILE",
                   help="write the exit statistics (counters, loop timing, applied delays) as JSON")


def node_options(args: argparse.Namespace):
    """The parsed options as a :class:`hil.run.node_process.NodeProcessOptions`."""
    from hil.run.node_process import NodeProcessOptions

    rt = NodeProcessOptions.realtime_options(rt=args.rt, priority=args.priority, cpu=args.cpu, spin_s=args.spin_s,
                                             phase=args.phase)
    return NodeProcessOptions(scenario_file=args.scenario, bus=args.bus, bus_plant=getattr(args, "bus_plant", None),
                              clock=args.clock, duration_s=args.duration, run_id=args.run_id,
                              timing_to=args.timing_to, stats_out=args.stats_out, realtime=rt)
