"""The process side of the rig: what turns the pure nodes of :mod:`hil.rig` into a run of OS processes.

Nothing here is imported at package import (``hil --help`` stays fast); import the modules.

A run leaves raw artifacts (``run.mcap``, ``nodes/<node>.json``,
``host_probe.json``, ``outcome.json``) and returns a typed
:class:`~hil.run.outcome.RunOutcome`; nothing here imports :mod:`hil.logs`
(the floor above): ``summary.json`` and the report are made there.

Modules
-------
orchestrator
    :func:`run_scenario`: ``hil run`` in four steps (plan, start, supervise, stop).
launch
    :class:`Rig`: the broker, logger, gateway, plant and ECU started and stopped in order.
children, monitor
    One child process and its status lines; the orchestrator's view of the bus (progress, fail-safes, RIG_CONTROL).
options, outcome
    :class:`RunOptions` (and the run folder's name and cleanup); :class:`RunOutcome`, :class:`RunStatus`.
node_process
    The body of ``hil plant``, ``hil ecu`` and ``hil gateway`` behind a typed :class:`NodeProcessOptions`.
process, process_gateway, process_lockstep
    The driving loops: plant/ECU real time, the gateway's event loop, lockstep.
hygiene
    Stop signals, dying with the orchestrator, ready/done lines, exit statistics.
bus_io
    Bus senders and receivers of the node processes (bus errors as one-line :class:`~hil.errors.BusError`).
progress
    :class:`Progress`, :class:`CountProgress`: dependency-free progress displays on stderr for long commands.

See docs/running.md and docs/architecture.md.
"""
