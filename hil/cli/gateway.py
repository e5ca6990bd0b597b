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
import os

from hil.cli.plant import DEFAULT_BUS, add_node_arguments, load, realtime_options


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gateway", help="the delay gateway between the ECU and plant segments",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_node_arguments(p, "gateway", phase=0.0, priority=85)
    p.add_argument("--bus-plant", default=DEFAULT_BUS["plant"], metavar="SPEC",
                   help=f"the plant segment (default {DEFAULT_BUS['plant']}); --bus is the ECU segment")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.can.bus import open_bus
    from hil.run import process, process_lockstep
    from hil.rig.gateway import Gateway
    from hil.rig.lockstep import LockstepGateway

    process.die_with_parent()
    stop = process.install_stop_handlers()
    plan = load(args)
    clock, n_steps = plan.clock, plan.n_steps
    options = realtime_options(args)
    lockstep = clock == "lockstep"
    gateway = Gateway(plan.gateway, step_s=plan.dt_s if lockstep else None)
    ecu_bus = open_bus(args.bus)
    result = {"node": "gateway", "exit_reason": "error"}
    try:
        plant_bus = open_bus(args.bus_plant)
    except BaseException:
        ecu_bus.shutdown()
        raise
    try:
        def ready() -> None:
            process.announce_ready(node="gateway", pid=os.getpid(), clock=clock, bus=args.bus,
                                   bus_plant=args.bus_plant)

        if lockstep:
            result = process_lockstep.run_gateway_lockstep(LockstepGateway(gateway), ecu_bus, plant_bus, n_steps=n_steps,
                                                  stall_timeout_s=plan.rig.stall_timeout_s, stop=stop,
                                                  on_ready=ready)
            if result.get("exit_reason") == "done":
                process.announce_done(node="gateway", steps=result.get("steps"))
        else:
            result = process.run_gateway_realtime(gateway, ecu_bus, plant_bus, options=options, stop=stop,
                                                  tick_s=plan.dt_s, timing_to=args.timing_to, on_ready=ready)
    except BaseException as exc:
        result.update(error=str(exc) or type(exc).__name__, gateway=gateway.stats.summary(),
                      frames_lost=gateway.stats.frames_lost)
        raise
    finally:
        process.write_stats(args.stats_out, result)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return 0
