"""Deterministic synthetic runs: the rig's nodes driven in simulated real time, logged to MCAP.

:func:`simulate_realtime_run` is what a real-time ``hil run`` would record,
without a real clock: the plant, ECU and delay-gateway objects of
:mod:`hil.rig` (the ones the processes run) exchange their real encoded
frames in a discrete-event simulation on integer nanoseconds, and a
:class:`~hil.mcaplog.writer.RunLogWriter` records both segments and the nodes'
timing batches. Everything random (the gateway's delay and loss, the nodes'
wake latencies) comes from one seed, so a test knows the truth exactly:
the delays the gateway applied (:attr:`SyntheticRun.gateway`), the wake
latencies it injected, the send times. Used by the tests of ``hil report`` /
``hil check`` / ``hil resim`` and by the benchmarks.

Timeline (run time ``t``, logged as ``t0_s + t``):

* plant step ``k`` wakes at ``k dt + w_p[k]`` and sends its frames on the
  plant segment (the gateway receives them at that instant);
* ECU step ``k`` wakes at ``k dt + ecu_phase_s + w_e[k]`` and sends on the ECU segment;
* the gateway releases each frame at exactly its scheduled time (so the
  applied delay is the model's draw, after the per-ID order rule) on the
  other segment, where the node receives it at that instant.

At equal times: releases first, then the plant, then the ECU.
"""

from __future__ import annotations

import heapq
import os
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from hil.errors import ConfigError

__all__ = ["SyntheticRun", "simulate_realtime_run", "lockstep_run_mcap"]

_REL, _PLANT, _ECU, _INJECT = 0, 1, 2, 3


@dataclass
class SyntheticRun:
    """What :func:`simulate_realtime_run` recorded, and the truth behind it.

    Attributes
    ----------
    path : Path
        The MCAP.
    n_steps : int
    dt_s, t0_s : float
    gateway : hil.rig.gateway.GatewayStats
        Per direction, the delays actually applied (``applied_s``).
    plant_wake_ns, ecu_wake_ns : ndarray
        The injected wake latencies per step [ns].
    plant_send_ns, ecu_send_ns : ndarray
        Step wake times [ns of run time].
    frames : dict
        Frames written per segment.
    e_y_m : ndarray
        The plant's true ``e_y`` per step.
    omitted : dict
        Frames not written per segment (``omit_from_log``).
    plant, ecu : NodeStats
        The nodes' counters at the end.
    held_at_end : int
        Frames the gateway still held at the end (a dead gateway's included).
    """

    path: Path
    n_steps: int
    dt_s: float
    t0_s: float
    gateway: object
    plant_wake_ns: np.ndarray
    ecu_wake_ns: np.ndarray
    plant_send_ns: np.ndarray
    ecu_send_ns: np.ndarray
    frames: dict = field(default_factory=dict)
    e_y_m: np.ndarray | None = None
    omitted: dict = field(default_factory=dict)
    plant: object = None
    ecu: object = None
    held_at_end: int = 0


def _copy(msg: can.Message, t_s: float) -> can.Message:
    return can.Message(timestamp=t_s, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       dlc=msg.dlc, data=msg.data, is_rx=True, check=False)


def simulate_realtime_run(scenario_file: str | os.PathLike, out: str | os.PathLike, *, n_steps: int | None = None,
                          duration_s: float | None = None, gateway=None, seed: int = 0, t0_s: float = 1000.0,
                          plant_wake_max_s: float = 0.0, ecu_wake_max_s: float = 0.0, ecu_phase_s: float = 0.0005,
                          compute_s: float = 20e-6, timing_batch: int = 100, host_probe: dict | None = None,
                          run_info: dict | None = None, inject=(), omit_from_log=None,
                          gateway_dies_at_s: float | None = None, counters: bool = False) -> SyntheticRun:
    """Simulate a real-time run of a scenario and log it (see the module docstring).

    Parameters
    ----------
    scenario_file : str or Path
        Scenario TOML (attached to the MCAP).
    out : str or Path
        MCAP to write.
    n_steps, duration_s : optional
        Run length (default the scenario's: path / speed + settle).
    gateway : hil.scenario.GatewayConfig, optional
        Delay/loss per direction (default: the scenario's ``[gateway]``/``[delay]``).
    seed : int
        Seeds the wake latencies (the gateway has its own seed).
    t0_s : float
        Log time of run time 0 [s]; the default 1000 s keeps float timestamps exact to 1e-13 s.
    plant_wake_max_s, ecu_wake_max_s : float
        Wake latencies drawn from ``U[0, max]`` per step, rounded to whole ns [s].
    ecu_phase_s : float
        ECU release offset after the plant's [s].
    compute_s : float
        Compute time recorded for every cycle [s].
    timing_batch : int
        Cycles per timing batch (0: no timing channels).
    host_probe : dict, optional
        A ``hil.host_probe`` metadata record to write.
    run_info : dict, optional
        Extra ``hil.run`` metadata.
    inject : iterable of (t_s, segment, can.Message)
        Frames a foreign sender puts on a segment at run time ``t_s``: logged there, received by the
        segment's node and by the gateway (which forwards them like any frame).
    omit_from_log : callable, optional
        ``omit_from_log(segment, msg, t_s) -> bool``: frames the logger drops (not written; counted in
        :attr:`SyntheticRun.omitted`).
    gateway_dies_at_s : float, optional
        From this run time on the gateway receives and releases nothing (what it holds is never
        released) and leaves no counters, as a killed process.
    counters : bool
        Write the nodes' exit statistics beside the MCAP (``nodes/<node>.json``), as ``hil run``'s processes do.
    """
    from hil.can.codec import load_dbc
    from hil.rt.hostprobe import HOST_PROBE_METADATA
    from hil.mcaplog.timing import TimingBatch
    from hil.mcaplog.writer import RunLogWriter
    from dataclasses import replace

    from hil.rig.ecu import EcuNode
    from hil.rig.gateway import Gateway
    from hil.rig.plant import PlantNode
    from hil.scenario import load_scenario, plan_run

    scenario = load_scenario(scenario_file)
    if gateway is not None:
        scenario = replace(scenario, gateway=gateway)
    plan = plan_run(scenario, duration_s=duration_s)
    db = load_dbc()
    dt = plan.dt_s
    dt_ns = round(dt * 1e9)
    plant = PlantNode.from_plan(plan, db=db)
    ecu = EcuNode.from_plan(plan, db=db)
    gw = Gateway(plan.gateway, step_s=None, db=db)
    if n_steps is None:
        n_steps = plan.n_steps
    if n_steps < 1:
        raise ConfigError(f"a synthetic run needs at least one step, got {n_steps}")
    rng = np.random.default_rng(seed)
    w_p = np.rint(rng.uniform(0.0, plant_wake_max_s, n_steps) * 1e9).astype(np.int64)
    w_e = np.rint(rng.uniform(0.0, ecu_wake_max_s, n_steps) * 1e9).astype(np.int64)
    phase_ns = round(ecu_phase_s * 1e9)
    plant_t = np.arange(n_steps, dtype=np.int64) * dt_ns + w_p
    ecu_t = np.arange(n_steps, dtype=np.int64) * dt_ns + phase_ns + w_e
    e_y = np.empty(n_steps)
    info = {"clock": "simulated", "synthetic": "hil.logs.synth", "seed": str(seed)}
    info.update(run_info or {})
    writer = RunLogWriter(out, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}, scenario=scenario_file,
                          run_info=info, flush_interval_s=1e9, dbc=db)
    if host_probe is not None:
        writer.add_metadata(HOST_PROBE_METADATA, host_probe)
    seg_of = {"fwd": "plant", "back": "ecu"}
    node_of = {"fwd": plant, "back": ecu}
    counts = {"ecu": 0, "plant": 0}
    heap: list = []
    seq = 0
    for k in range(n_steps):
        heapq.heappush(heap, (int(plant_t[k]), _PLANT, seq, k))
        seq += 1
        heapq.heappush(heap, (int(ecu_t[k]), _ECU, seq, k))
        seq += 1
    for t_inj, segment, msg in sorted(inject, key=lambda x: x[0]):
        heapq.heappush(heap, (round(t_inj * 1e9), _INJECT, seq, (segment, msg)))
        seq += 1
    release_pending = None
    dead_ns = None if gateway_dies_at_s is None else round(gateway_dies_at_s * 1e9)
    omitted = {"ecu": 0, "plant": 0}
    plant.start()
    ecu.start()

    def log(segment: str, msgs, t_ns: int) -> list:
        out_msgs = []
        t_s = t0_s + t_ns / 1e9
        for m in msgs:
            c = _copy(m, t_s)
            if omit_from_log is not None and omit_from_log(segment, c, t_ns / 1e9):
                omitted[segment] += 1
            else:
                writer.write_frame(segment, c)
                counts[segment] += 1
            out_msgs.append(c)
        return out_msgs

    def to_gateway(msgs, direction: str, t_ns: int) -> None:
        if dead_ns is None or t_ns < dead_ns:
            for m in msgs:
                gw.on_frame(m, direction, t_ns / 1e9)

    end_s = 0.0
    try:
        while heap:
            t_ns, kind, _, arg = heapq.heappop(heap)
            end_s = t_ns / 1e9
            now_s = t_ns / 1e9
            if kind == _REL:
                if release_pending != arg or (dead_ns is not None and t_ns >= dead_ns):
                    continue  # superseded by an earlier release, or the gateway is dead
                release_pending = None
                for direction, msg in gw.due(arg):
                    seg = seg_of[direction]
                    (c,) = log(seg, [msg], t_ns)
                    node_of[direction].on_frame(c, now_s)
            elif kind == _PLANT:
                sent = log("plant", plant.step(arg, now_s), t_ns)
                e_y[arg] = plant.x[3]
                to_gateway(sent, "back", t_ns)
            elif kind == _ECU:
                to_gateway(log("ecu", ecu.step(arg, now_s), t_ns), "fwd", t_ns)
            else:
                segment, msg = arg
                (c,) = log(segment, [msg], t_ns)
                {"plant": plant, "ecu": ecu}[segment].on_frame(c, now_s)
                to_gateway([c], "back" if segment == "plant" else "fwd", t_ns)
            nxt = gw.next_release_s()
            if nxt is not None and nxt != release_pending:
                release_pending = nxt
                heapq.heappush(heap, (max(t_ns, round(nxt * 1e9)), _REL, seq, nxt))
                seq += 1
        if timing_batch:
            comp = round(compute_s * 1e9)
            for node, rel_ns, wake in (("plant", np.arange(n_steps) * dt_ns, w_p),
                                       ("ecu", np.arange(n_steps) * dt_ns + phase_ns, w_e)):
                batches = []
                for b, a in enumerate(range(0, n_steps, timing_batch)):
                    z = min(n_steps, a + timing_batch)
                    batches.append(TimingBatch(node=node, t_ns=round(t0_s * 1e9) + int(rel_ns[a]), period_ns=dt_ns,
                                               slot=list(range(a, z)), wake_latency_ns=wake[a:z].tolist(),
                                               compute_ns=[comp] * (z - a), seq=b))
                writer.write_timing(node, batches)
    finally:
        writer.finish()
    if counters:
        _write_counters(Path(out).parent / "nodes", plant, ecu, None if dead_ns is not None else gw, end_s)
    return SyntheticRun(path=Path(out), n_steps=n_steps, dt_s=dt, t0_s=t0_s, gateway=gw.stats, plant_wake_ns=w_p,
                        ecu_wake_ns=w_e, plant_send_ns=plant_t, ecu_send_ns=ecu_t, frames=counts, e_y_m=e_y,
                        omitted=omitted, plant=plant.stats, ecu=ecu.stats, held_at_end=gw.pending())


def _write_counters(folder: Path, plant, ecu, gateway, end_s: float) -> None:
    """``nodes/<node>.json`` as the processes write them (a dead gateway writes none)."""
    from hil.run.hygiene import write_stats
    from hil.run.process_gateway import held_at_exit

    write_stats(folder / "plant.json", {"node": "plant", "exit_reason": "done", "stats": plant.stats})
    write_stats(folder / "ecu.json", {"node": "ecu", "exit_reason": "done", "stats": ecu.stats})
    if gateway is not None:
        write_stats(folder / "gateway.json", {"node": "gateway", "exit_reason": "signal",
                                              "gateway": gateway.stats.summary(),
                                              "frames_lost": gateway.stats.frames_lost,
                                              **held_at_exit(gateway, end_s)})


def lockstep_run_mcap(scenario_file: str | os.PathLike, out: str | os.PathLike, *, n_steps: int | None = None,
                      duration_s: float | None = None, t0_s: float = 1000.0, gateway=None, controller_config=None):
    """Run a scenario in lockstep (:func:`hil.rig.lockstep.run_lockstep`) and log every frame to MCAP.

    Frames of plant step ``k`` are stamped ``t0_s + k dt + j 1 us`` in bus order
    (``j`` their index within the step), so both segments keep the exact
    lockstep order in receive time. Returns ``(LockstepResult, path)``.

    Parameters
    ----------
    scenario_file : str or Path
        Scenario TOML (attached to the MCAP).
    out : str or Path
        MCAP to write.
    n_steps, duration_s : optional
        Run length (default the scenario's).
    t0_s : float
        Log time of step 0 [s].
    gateway : hil.scenario.GatewayConfig, optional
        Override the scenario's gateway table.
    controller_config : unused
        Reserved.
    """
    from hil.mcaplog.writer import RunLogWriter
    from hil.rig.lockstep import run_lockstep
    from hil.scenario import load_scenario

    scenario = load_scenario(scenario_file)
    res = run_lockstep(scenario, n_steps=n_steps, duration_s=duration_s, keep_frames=True, gateway_config=gateway)
    dt = scenario.dt_s
    writer = RunLogWriter(out, segments={"ecu": "virtual:vcan0", "plant": "virtual:vcan1"}, scenario=scenario_file,
                          run_info={"clock": "lockstep", "synthetic": "hil.logs.synth"}, flush_interval_s=1e9)
    try:
        last_k, j = -1, 0
        for k, seg, msg in res.frames:
            j = j + 1 if k == last_k else 0
            last_k = k
            writer.write_frame(seg, _copy(msg, t0_s + k * dt + j * 1e-6))
    finally:
        writer.finish()
    return res, Path(out)
