"""The real-time driving loop of the plant and ECU processes: buses in and out, the clock, timing, a clean stop.

The node objects (:class:`~hil.rig.plant.PlantNode`, :class:`~hil.rig.ecu.EcuNode`,
:class:`~hil.rig.gateway.Gateway`) are pure and time-injected; this module is
what turns one of them into an OS process (``hil plant``, ``hil ecu``,
``hil gateway``). It owns everything the objects do not: the buses, the
clock, the scheduler, signals, the ``ready`` line and the exit statistics.

Real time (``clock = "realtime"``)
----------------------------------
**Plant and ECU** (:func:`run_node_realtime`): a
:class:`~hil.rt.loop.PeriodicLoop` (``catch_up``: simulated time keeps up
with the clock) on a :class:`~hil.rt.clock.MonotonicClock` with a short spin.
Each cycle ``k`` at deadline ``t_k``: drain the bus (``recv(timeout=0)``)
into ``node.on_frame(msg, now)``, report the loop's figures
(``report_loop``), send ``node.step(k, t_k)`` in order, and every 100 cycles
send the recorded cycles to the logger (:class:`~hil.mcaplog.timing.TimingSink`).
The loop ends when the node is STOPPED (``RIG_CONTROL`` STOP; the step that
sees it still sends the STOPPED heartbeat), after its run's steps, or on a stop signal.

*Phase.* Every node's slots lie on one grid of ``CLOCK_MONOTONIC`` (shared
by all processes of the host): slot ``k`` is released at ``(m + k) P + φ P``
for an integer ``m``, with the phase ``φ`` in periods (plant 0, ECU
:data:`hil.run.hygiene.ECU_PHASE`). So the ECU wakes ``φ P`` after the plant has published
``x[n]``, long enough for the frame to cross the gateway, and its command
reaches the plant before the plant's next step: plant -> ECU -> plant within
one period, the case in which the rig reproduces the simulator's timing
(docs/rig.md). With unaligned loops the ECU would wait a uniformly
distributed fraction of a period on top.

The gateway's loop is :mod:`hil.run.process_gateway`, the lockstep loops
(the per-step protocol of docs/rig.md over the real bus) are
:mod:`hil.run.process_lockstep`, and what every node process does around its
loop (stop signals, dying with the orchestrator, ready lines, statistics) is
:mod:`hil.run.hygiene`.
"""

from __future__ import annotations


import can

from hil.can.enums import NodeState
from hil.rt.clock import MonotonicClock
from hil.rt.loop import PeriodicLoop, StopEvent
from hil.run.bus_io import batch_sender, receiver
from hil.run.hygiene import RealtimeOptions, aligned_start_s, setup_realtime

__all__ = ["run_node_realtime", "MAX_DRAIN", "TIMING_EVERY"]

#: Most frames one drain takes from a bus in one cycle (a flood cannot starve the step).
MAX_DRAIN = 2000
#: Cycles between two timing datagrams (100 ms at 1 kHz).
TIMING_EVERY = 100

_NS = 1_000_000_000


def run_node_realtime(
    node,
    bus: can.BusABC,
    *,
    name: str,
    options: RealtimeOptions,
    stop: StopEvent,
    n_steps: int | None = None,
    timing_to: str | None = None,
    on_ready=None,
) -> dict:
    """Drive a :class:`~hil.rig.node.RigNode` on its real-time loop until STOPPED, ``n_steps`` run steps or ``stop``.

    Parameters
    ----------
    node
        The plant or ECU object.
    bus
        Its segment.
    name
        Node name (``plant``, ``ecu``): timing topic and messages.
    options
        Real-time setup, spin and phase.
    stop
        Set by the stop signals (:func:`hil.rt.stop.install_stop_handlers`).
    n_steps
        Run steps after which the node stops by itself (the next slot sends its STOPPED
        heartbeat); ``None``: until ``RIG_CONTROL`` STOP.
    timing_to
        The logger's timing address (``hil log``'s ``ready`` line); ``None`` sends none.
    on_ready
        Called once the loop is about to start.

    Returns
    -------
    dict
        Exit statistics: the node's counters, the loop's figures, the real-time report;
        ``exit_reason`` is ``done`` (``n_steps`` run), ``stopped`` (STOP) or ``signal``.
    """
    from hil.mcaplog.timing import TimingSink

    rt = setup_realtime(options, name)
    clock = MonotonicClock(spin_s=options.spin_s)
    loop = PeriodicLoop(node.dt_s, clock, name=name, on_overrun="catch_up")
    sink = TimingSink(name, timing_to)
    recv, send_all = receiver(bus, name), batch_sender(bus, name)
    on_frame, step, report = node.on_frame, node.step, node.report_loop
    now_s = clock.now_s
    start_s = aligned_start_s(node.dt_s, options.phase)
    if on_ready is not None:
        on_ready()
    reason = "signal"
    try:
        for k, t_s in loop.cycles(stop_event=stop, start_s=start_s):
            now = now_s()
            for _ in range(MAX_DRAIN):
                msg = recv(0)
                if msg is None:
                    break
                on_frame(msg, now)
            report(deadline_misses=loop.deadline_misses, wake_latency_max_s=loop.last_latency_ns / _NS)
            send_all(step(k, t_s))
            if k % TIMING_EVERY == 0:
                sink.publish_loop(loop)
            if node.state == NodeState.STOPPED:
                if reason != "done":
                    reason = "stopped"
                break
            if n_steps is not None and node.running and node.run_step >= n_steps - 1:
                node.stop()  # the next slot sends the STOPPED heartbeat, then the loop ends
                reason = "done"
    finally:
        sink.publish_loop(loop)
        sink.close()
    return {
        "node": name,
        "clock": "realtime",
        "exit_reason": reason,
        "steps": node.run_step + 1,
        "n_steps": n_steps,
        "stats": node.stats,
        "loop": loop.stats().to_dict(),
        "phase": options.phase,
        "spin_s": options.spin_s,
        "realtime": rt,
        "timing": {"batches_sent": sink.batches_sent, "send_errors": sink.send_errors,
                   "cycles_dropped": sink.cycles_dropped},
    }
