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
import os
from pathlib import Path

from hil.errors import ConfigError

#: Default bus of each shell (the rig's topology: ECU on vcan0, plant on vcan1).
DEFAULT_BUS = {"plant": "auto:vcan1", "ecu": "auto:vcan0", "gateway": "auto:vcan0"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="the vehicle model as a real-time process on the plant segment",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p, "plant", phase=0.0, priority=80)
    p.set_defaults(func=run)


def add_node_arguments(p: argparse.ArgumentParser, node: str, *, phase: float, priority: int) -> None:
    """The options every node shell takes (``hil plant``, ``hil ecu``, ``hil gateway``)."""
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


def realtime_options(args: argparse.Namespace):
    """:class:`hil.rig.process.RealtimeOptions` from the parsed options."""
    from hil.rig.process import RealtimeOptions
    from hil.rt.clock import RECOMMENDED_SPIN_S

    spin = args.spin_s if args.spin_s is not None else (RECOMMENDED_SPIN_S if args.rt else 0.0)
    if args.cpu is not None and not 0 <= args.cpu < (os.cpu_count() or 1):
        raise ConfigError(f"--cpu {args.cpu}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
    return RealtimeOptions(enabled=bool(args.rt), priority=args.priority, cpu=args.cpu, spin_s=spin,
                           phase=args.phase)


def load(args: argparse.Namespace):
    """The :class:`hil.scenario.RunPlan` of the scenario file and the options (clock, duration)."""
    from hil.scenario import load_scenario, plan_run

    return plan_run(load_scenario(args.scenario), clock=args.clock, duration_s=args.duration)


def run_node(args: argparse.Namespace, name: str) -> int:
    """The body of ``hil plant`` and ``hil ecu``: build the node, open its bus, drive it."""
    from hil.can.bus import open_bus
    from hil.rig import process, process_lockstep

    process.die_with_parent()
    stop = process.install_stop_handlers()
    plan = load(args)
    clock, n_steps = plan.clock, plan.n_steps
    options = realtime_options(args)
    from hil.can.auth import load_secret
    from hil.can.secoc import control_key

    key = control_key(load_secret(), args.run_id, segment=name)  # the plant on the plant segment, the ECU on the ECU's
    if name == "plant":
        from hil.rig.plant import PlantNode

        node = PlantNode.from_plan(plan, control_key=key)
    else:
        from hil.rig.ecu import EcuNode

        node = EcuNode.from_plan(plan, control_key=key)
    bus = open_bus(args.bus)
    result = {"node": name, "exit_reason": "error"}
    try:
        ready = lambda: process.announce_ready(node=name, pid=os.getpid(), clock=clock, bus=args.bus)  # noqa: E731
        if clock == "lockstep":
            result = process_lockstep.run_node_lockstep(node, bus, name=name, n_steps=n_steps,
                                               stall_timeout_s=plan.rig.stall_timeout_s, stop=stop, on_ready=ready)
        else:
            result = process.run_node_realtime(node, bus, name=name, options=options, stop=stop, n_steps=n_steps,
                                               timing_to=args.timing_to, on_ready=ready)
        if result.get("exit_reason") == "done":
            process.announce_done(node=name, steps=result.get("steps"))
    except BaseException as exc:
        result.update(error=str(exc) or type(exc).__name__, stats=node.stats)
        raise
    finally:
        process.write_stats(args.stats_out, result)
        bus.shutdown()
    return 0


def run(args: argparse.Namespace) -> int:
    return run_node(args, "plant")
