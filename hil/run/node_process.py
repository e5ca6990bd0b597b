"""The body of a node process (``hil plant``, ``hil ecu``, ``hil gateway``): plan, build, open the buses, drive.

The command-line shells (:mod:`hil.cli.plant`, :mod:`hil.cli.ecu`,
:mod:`hil.cli.gateway`) turn their arguments into a :class:`NodeProcessOptions`
and call :func:`run_node_process` or :func:`run_gateway_process`; everything
else happens here: the run planned once from the scenario (:func:`hil.scenario.plan_run`),
the node built from the plan, the loop chosen by the clock (real time:
:mod:`hil.run.process` / :mod:`hil.run.process_gateway`; lockstep:
:mod:`hil.run.process_lockstep`), the ``ready``/``done`` lines, and the exit
statistics written whatever happens (``--stats-out``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from hil.errors import ConfigError
from hil.run import hygiene

__all__ = ["NodeProcessOptions", "plan_for", "run_node_process", "run_gateway_process"]


@dataclass(frozen=True)
class NodeProcessOptions:
    """What a node process is asked to do (the shells' options, typed).

    Attributes
    ----------
    scenario_file
        The scenario TOML.
    bus
        The node's segment (the gateway: the ECU segment).
    bus_plant
        The gateway's plant segment (``None`` for the plant and the ECU).
    clock, duration_s
        ``None``: the scenario's.
    run_id
        Obey only ``RIG_CONTROL`` of this run: a MAC keyed by the run's secret (``$HIL_BUS_KEY_FILE`` /
        ``$HIL_BUS_KEY_FD``) or, without one, by the id alone (binding, not security); ``None``: any.
    timing_to
        The logger's timing address.
    stats_out
        Where to write the exit statistics.
    realtime
        Real-time setup, spin and phase of the loop.
    """

    scenario_file: Path
    bus: str
    bus_plant: str | None = None
    clock: str | None = None
    duration_s: float | None = None
    run_id: int | None = None
    timing_to: str | None = None
    stats_out: Path | None = None
    realtime: hygiene.RealtimeOptions = hygiene.RealtimeOptions()

    @staticmethod
    def realtime_options(*, rt: bool, priority: int, cpu: int | None, spin_s: float | None,
                         phase: float) -> hygiene.RealtimeOptions:
        """:class:`~hil.run.hygiene.RealtimeOptions` from the shells' flags (the spin defaults by ``rt``)."""
        from hil.rt.clock import RECOMMENDED_SPIN_S

        spin = spin_s if spin_s is not None else (RECOMMENDED_SPIN_S if rt else 0.0)
        if cpu is not None and not 0 <= cpu < (os.cpu_count() or 1):
            raise ConfigError(f"--cpu {cpu}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
        return hygiene.RealtimeOptions(enabled=bool(rt), priority=priority, cpu=cpu, spin_s=spin, phase=phase)


def plan_for(options: NodeProcessOptions):
    """The :class:`hil.scenario.RunPlan` of the options' scenario, clock and duration."""
    from hil.scenario import load_scenario, plan_run

    return plan_run(load_scenario(options.scenario_file), clock=options.clock, duration_s=options.duration_s)


def run_node_process(options: NodeProcessOptions, name: str) -> int:
    """``hil plant`` (``name="plant"``) or ``hil ecu`` (``"ecu"``): build the node, open its bus, drive it."""
    from hil.can.bus import open_bus
    from hil.run import process, process_lockstep

    hygiene.die_with_parent()
    stop = hygiene.install_stop_handlers()
    plan = plan_for(options)
    from hil.can.auth import load_secret
    from hil.can.secoc import control_key

    key = control_key(load_secret(), options.run_id, segment=name)  # the plant on the plant segment, the ECU on its own
    if name == "plant":
        from hil.rig.plant import PlantNode

        node = PlantNode.from_plan(plan, control_key=key)
    else:
        from hil.rig.ecu import EcuNode

        node = EcuNode.from_plan(plan, control_key=key)
    bus = open_bus(options.bus)
    result = {"node": name, "exit_reason": "error"}
    try:
        def ready() -> None:
            hygiene.announce_ready(node=name, pid=os.getpid(), clock=plan.clock, bus=options.bus)

        if plan.clock == "lockstep":
            result = process_lockstep.run_node_lockstep(node, bus, name=name, n_steps=plan.n_steps,
                                                        stall_timeout_s=plan.rig.stall_timeout_s, stop=stop,
                                                        on_ready=ready)
        else:
            result = process.run_node_realtime(node, bus, name=name, options=options.realtime, stop=stop,
                                               n_steps=plan.n_steps, timing_to=options.timing_to, on_ready=ready)
        if result.get("exit_reason") == "done":
            hygiene.announce_done(node=name, steps=result.get("steps"))
    except BaseException as exc:
        result.update(error=str(exc) or type(exc).__name__, stats=node.stats)
        raise
    finally:
        hygiene.write_stats(options.stats_out, result)
        bus.shutdown()
    return 0


def run_gateway_process(options: NodeProcessOptions) -> int:
    """``hil gateway``: the delay gateway between ``options.bus`` (ECU segment) and ``options.bus_plant``."""
    from hil.can.bus import open_bus
    from hil.rig.gateway import Gateway
    from hil.rig.lockstep import LockstepGateway
    from hil.run import process_gateway, process_lockstep

    hygiene.die_with_parent()
    stop = hygiene.install_stop_handlers()
    plan = plan_for(options)
    lockstep = plan.clock == "lockstep"
    gateway = Gateway(plan.gateway, step_s=plan.dt_s if lockstep else None)
    ecu_bus = open_bus(options.bus)
    result = {"node": "gateway", "exit_reason": "error"}
    try:
        plant_bus = open_bus(options.bus_plant)
    except BaseException:
        ecu_bus.shutdown()
        raise
    try:
        def ready() -> None:
            hygiene.announce_ready(node="gateway", pid=os.getpid(), clock=plan.clock, bus=options.bus,
                                   bus_plant=options.bus_plant)

        if lockstep:
            result = process_lockstep.run_gateway_lockstep(LockstepGateway(gateway), ecu_bus, plant_bus,
                                                           n_steps=plan.n_steps,
                                                           stall_timeout_s=plan.rig.stall_timeout_s, stop=stop,
                                                           on_ready=ready)
            if result.get("exit_reason") == "done":
                hygiene.announce_done(node="gateway", steps=result.get("steps"))
        else:
            result = process_gateway.run_gateway_realtime(gateway, ecu_bus, plant_bus, options=options.realtime,
                                                          stop=stop, tick_s=plan.dt_s, timing_to=options.timing_to,
                                                          on_ready=ready)
    except BaseException as exc:
        result.update(error=str(exc) or type(exc).__name__, gateway=gateway.stats.summary(),
                      frames_lost=gateway.stats.frames_lost,
                      **process_gateway.held_at_exit(gateway, None if gateway.step_s is None else 0.0))
        raise
    finally:
        hygiene.write_stats(options.stats_out, result)
        ecu_bus.shutdown()
        plant_bus.shutdown()
    return 0
