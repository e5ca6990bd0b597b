"""The process side of the rig: what turns the pure nodes of :mod:`hil.rig` into a run of OS processes.

Nothing here is imported at package import (``hil --help`` stays fast); import the modules.

Modules
-------
orchestrator
    What ``hil run`` does: broker, processes, readiness, START/STOP, supervision, shutdown.
process
    The real-time driving loops of a node process (plant, ECU, gateway), stop handling, ready lines.
process_lockstep
    The lockstep driving loops of the node and gateway processes.
bus_io
    Bus senders and receivers of the node processes (bus errors as one-line :class:`~hil.errors.BusError`).
progress
    :class:`Progress`: a dependency-free progress display on stderr for long commands.

See docs/running.md and docs/architecture.md.
"""
