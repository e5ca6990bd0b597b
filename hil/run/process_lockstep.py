"""Lockstep driving loops of the node and gateway processes (protocol: docs/rig.md).

The real-time loops are :mod:`hil.run.process` (plant, ECU) and
:mod:`hil.run.process_gateway`; all of them use :mod:`hil.run.bus_io`.
"""

from __future__ import annotations

import time

import can

from hil.errors import SimulationError
from hil.rt.loop import StopEvent
from hil.run.bus_io import batch_sender as _batch_sender, receiver as _receiver
from hil.run.process_gateway import held_at_exit

__all__ = ["Stopped", "run_node_lockstep", "run_gateway_lockstep"]

class Stopped(Exception):
    """The stop event was set while waiting for a peer (SIGINT/SIGTERM: not an error)."""


def _recv_until(recv, accept, *, stop: StopEvent, timeout_s: float | None, what: str) -> None:
    """Receive frames, handing each to ``accept``, until it returns True.

    Raises
    ------
    Stopped
        ``stop`` was set.
    SimulationError
        No accepted frame within ``timeout_s`` of wall-clock time (``None``: wait for ever).
    """
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        if stop.is_set():
            raise Stopped()
        slice_s = 0.1 if t_end is None else max(0.0, min(0.1, t_end - time.monotonic()))
        msg = recv(slice_s)
        if msg is not None:
            if accept(msg):
                return
            continue
        if t_end is not None and time.monotonic() >= t_end:
            raise SimulationError(f"lockstep stalled: {what} within {timeout_s:g} s")


def run_node_lockstep(
    node,
    bus: can.BusABC,
    *,
    name: str,
    n_steps: int,
    stall_timeout_s: float,
    stop: StopEvent,
    on_ready=None,
) -> dict:
    """Drive the plant or the ECU through the lockstep protocol for ``n_steps`` steps.

    The plant steps first and then waits for the gateway's ``RIG_SYNC`` of its
    step; the ECU waits for ``RIG_SYNC(k)`` and then steps. All node times are
    simulated, ``t_k = k dt``; frames are stamped with the time of the step
    they belong to (docs/rig.md).

    Raises
    ------
    SimulationError
        A peer did not answer within ``stall_timeout_s`` (the message names it).
    """
    recv, send_all = _receiver(bus, name), _batch_sender(bus, name)
    dt = node.dt_s
    plant_first = name == "plant"
    state = {"k": 0}

    def feed(msg) -> bool:  # until START
        node.on_frame(msg, state["k"] * dt)
        return node.running

    def synced(k: int):
        def accept(msg) -> bool:  # until the gateway closes step k (or a STOP)
            node.on_frame(msg, k * dt)
            return node.synced_step == k or not node.running

        return accept

    if on_ready is not None:
        on_ready()
    reason = "done"
    try:
        _recv_until(recv, feed, stop=stop, timeout_s=None, what="START")  # RIG_CONTROL START
        while state["k"] < n_steps and node.running:
            k = state["k"]
            if plant_first:
                send_all(node.step(k, k * dt))
                _recv_until(recv, synced(k), stop=stop, timeout_s=stall_timeout_s,
                            what=f"no RIG_SYNC({k}) from the gateway")
            else:
                if node.synced_step != k:
                    _recv_until(recv, synced(k), stop=stop, timeout_s=None if k == 0 else stall_timeout_s,
                                what=f"no RIG_SYNC({k}) from the gateway (the plant's step {k} via the gateway)")
                if not node.running:
                    break
                send_all(node.step(k, k * dt))
            state["k"] = k + 1
        if not node.running:
            reason = "stopped"
    except Stopped:
        reason = "signal"
    return {"node": name, "clock": "lockstep", "exit_reason": reason, "steps": state["k"], "n_steps": n_steps,
            "stats": node.stats}


def run_gateway_lockstep(
    bridge,
    ecu_bus: can.BusABC,
    plant_bus: can.BusABC,
    *,
    n_steps: int,
    stall_timeout_s: float,
    stop: StopEvent,
    on_ready=None,
) -> dict:
    """The gateway's half of the lockstep protocol (:class:`~hil.rig.lockstep.LockstepGateway`) over two buses.

    Raises
    ------
    SimulationError
        The plant or the ECU did not end its step within ``stall_timeout_s``.
    """
    recv_plant, recv_ecu = _receiver(plant_bus, "gateway"), _receiver(ecu_bus, "gateway")
    send_plant, send_ecu = _batch_sender(plant_bus, "gateway"), _batch_sender(ecu_bus, "gateway")
    gw = bridge.gateway
    if on_ready is not None:
        on_ready()
    k = 0
    reason = "done"
    try:
        for k in range(n_steps):
            _recv_until(recv_plant, lambda m: bridge.from_plant(m, k), stop=stop,
                        timeout_s=None if k == 0 else stall_timeout_s,
                        what=f"the plant did not end its step {k}")
            if k % 100 == 0:
                status = gw.status_frames()
                send_ecu([status["ecu"]])
                send_plant([status["plant"]])
            send_ecu(bridge.to_ecu(k))
            _recv_until(recv_ecu, lambda m: bridge.from_ecu(m, k), stop=stop, timeout_s=stall_timeout_s,
                        what=f"the ECU did not answer step {k}")
            send_plant(bridge.to_plant(k))
        k = n_steps
    except Stopped:
        reason = "signal"
    stats = gw.stats
    return {"node": "gateway", "clock": "lockstep", "exit_reason": reason, "steps": k, "n_steps": n_steps,
            "gateway": stats.summary(), "frames_lost": stats.frames_lost,
            **held_at_exit(gw, max(0, k - 1) * bridge.dt_s)}
