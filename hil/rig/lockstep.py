"""Lockstep: plant, gateway and ECU stepped in simulated time through real encoded CAN frames.

The plant advances one step only when the ECU's answer for that step has
been through the gateway, and the gateway delays by whole simulated steps
(:class:`~hil.rig.gateway.Gateway` with ``step_s = dt``). The run is
deterministic, and with constant delays its ``e_y`` trace equals the offline
simulator's (:func:`hil.sim.closed_loop.simulate`) run with the DBC's
quantizers (:func:`dbc_quantizer`) to the last bits: the same objects do the
same arithmetic in the same order, and only the bus's quantization of ``E_Y``
and ``DELTA_F`` stands between them and the unquantized simulation
(bounded by :func:`hil.rig.quantization.quantization_bound_m`).

Per-step protocol (step ``k``, time ``t_k = k dt``; docs/rig.md has the
multi-process version)::

    plant    step(k): integrate [k-1, k] with the command held, publish x[k]:
             ... periodic frames, TRACKING_STATE(k), TRACKING_AUX(k)      (TRACKING_AUX ends the plant's step)
    gateway  schedule them (back, receive step k); release back frames due at k
             on the ECU segment, then RIG_SYNC(STEP=k, FRAMES=n)
    ECU      consume frames until RIG_SYNC(k); step(k): control, publish
             ... ECU_STATUS, STEERING_CMD                                  (STEERING_CMD ends the ECU's step)
    gateway  schedule them (fwd, receive step k); release fwd frames due at k
             on the plant segment, then RIG_SYNC(STEP=k, FRAMES=n)
    plant    consume frames until RIG_SYNC(k); then step(k+1)

A frame received at step ``k`` with a delay of ``d`` steps is released at
step ``k + d``: the ECU's step ``k`` sees ``e_y[k - d_back]`` and the plant
integrates ``[k, k+1]`` with ``u[k - d_fwd]``, exactly the simulator's delay
lines (zero before the first sample).
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from dataclasses import dataclass, field, replace

import can
import numpy as np
from cantools.database.can import Database

from hil.can.codec import dbc_quantizer, load_dbc
from hil.errors import SimulationError
from hil.rig.ecu import EcuNode, EcuStats
from hil.rig.gateway import Gateway, GatewayStats
from hil.rig.plant import PlantNode, PlantStats
from hil.scenario import EcuConfig, GatewayConfig, PlantConfig, RunPlan, plan_run

__all__ = [
    "dbc_quantizer",
    "LockstepGateway",
    "LockstepResult",
    "run_lockstep",
    "PLANT_END_OF_STEP",
    "ECU_END_OF_STEP",
]

#: The frame that ends the plant's transmissions of a step.
PLANT_END_OF_STEP = "TRACKING_AUX"
#: The frame that ends the ECU's transmissions of a step.
ECU_END_OF_STEP = "STEERING_CMD"


class LockstepGateway:
    """The gateway's half of the lockstep protocol, over a simulated-time :class:`Gateway`.

    Used by :func:`run_lockstep` in-process and by a gateway process shell
    over a real bus: feed it every frame from the plant segment with
    :meth:`from_plant` until it returns True, send :meth:`to_ecu` on the ECU
    segment, feed it the ECU segment's frames with :meth:`from_ecu` until it
    returns True, send :meth:`to_plant` on the plant segment; next step.
    """

    def __init__(self, gateway: Gateway) -> None:
        if gateway.step_s is None:
            raise SimulationError("lockstep needs a gateway in simulated time (Gateway(step_s=dt))")
        self.gateway = gateway
        self.dt_s = gateway.step_s
        db = gateway.db
        self._plant_end = db.get_message_by_name(PLANT_END_OF_STEP).frame_id
        self._ecu_end = db.get_message_by_name(ECU_END_OF_STEP).frame_id

    def from_plant(self, msg: can.Message, k: int) -> bool:
        """Schedule a plant-segment frame of step ``k``; True if it ends the plant's step."""
        self.gateway.on_frame(msg, "back", k * self.dt_s)
        return msg.arbitration_id == self._plant_end

    def to_ecu(self, k: int) -> list[can.Message]:
        """The back frames due at step ``k``, then ``RIG_SYNC(k)``: send them on the ECU segment."""
        out = [m for _, m in self.gateway.due(k * self.dt_s, "back")]
        out.append(self.gateway.sync_frame("back", k))
        return out

    def from_ecu(self, msg: can.Message, k: int) -> bool:
        """Schedule an ECU-segment frame of step ``k``; True if it ends the ECU's step."""
        self.gateway.on_frame(msg, "fwd", k * self.dt_s)
        return msg.arbitration_id == self._ecu_end

    def to_plant(self, k: int) -> list[can.Message]:
        """The fwd frames due at step ``k``, then ``RIG_SYNC(k)``: send them on the plant segment."""
        out = [m for _, m in self.gateway.due(k * self.dt_s, "fwd")]
        out.append(self.gateway.sync_frame("fwd", k))
        return out


@dataclass
class LockstepResult:
    """Traces and counters of a lockstep run.

    Attributes
    ----------
    t_s, e_y_m, steer_rad, applied_rad, states
        Per step ``k``: time, the plant's true ``e_y[k]`` (m), the ECU's
        command ``delta_f[k]`` as computed (rad, before the bus), the command
        the plant integrated over ``[k-1, k]`` (rad, after the bus), and the
        state ``[beta, r, dpsi, e_y]`` — the simulator's ``e_y_m``,
        ``steer_rad`` and ``states``.
    plant, ecu, gateway
        Final statistics of the three nodes.
    frame_counts
        Frames per segment (``"ecu"``, ``"plant"``) and message name as they
        appeared on the segment (both senders).
    frames
        With ``keep_frames``: every frame as ``(k, segment, can.Message)`` in bus order.
    wall_s
        Wall-clock time of the run (s).
    """

    dt_s: float
    t_s: np.ndarray
    e_y_m: np.ndarray
    steer_rad: np.ndarray
    applied_rad: np.ndarray
    states: np.ndarray
    plant: PlantStats
    ecu: EcuStats
    gateway: GatewayStats
    frame_counts: dict = field(default_factory=dict)
    frames: list | None = None
    wall_s: float = 0.0

    @property
    def n_steps(self) -> int:
        return len(self.t_s)

    @property
    def steps_per_s(self) -> float:
        """Simulated steps per wall-clock second."""
        return self.n_steps / self.wall_s if self.wall_s > 0 else float("inf")


class _Segment:
    """One segment in-process: direct hand-over, or a python-can virtual bus pair."""

    def __init__(self, name: str, use_bus: bool, names: dict, counts: Counter, log: list | None, timeout_s: float):
        self.name = name
        self.names = names
        self.counts = counts
        self.log = log
        self.timeout_s = timeout_s
        self.use_bus = use_bus
        if use_bus:
            channel = f"hil-lockstep-{name}-{uuid.uuid4().hex}"
            self.node_bus = can.Bus(interface="virtual", channel=channel)
            self.gw_bus = can.Bus(interface="virtual", channel=channel)

    def _record(self, k: int, msg: can.Message) -> None:
        self.counts[self.names.get(msg.arbitration_id, hex(msg.arbitration_id))] += 1
        if self.log is not None:
            self.log.append((k, self.name, msg))

    def send_from_node(self, k: int, frames: list) -> list:
        """Node -> gateway; returns what the gateway receives."""
        for m in frames:
            self._record(k, m)
        if not self.use_bus:
            return frames
        for m in frames:
            self.node_bus.send(m)
        return self._drain(self.gw_bus, len(frames))

    def send_from_gateway(self, k: int, frames: list) -> list:
        """Gateway -> node; returns what the node receives."""
        for m in frames:
            self._record(k, m)
        if not self.use_bus:
            return frames
        for m in frames:
            self.gw_bus.send(m)
        return self._drain(self.node_bus, len(frames))

    def _drain(self, bus, n: int) -> list:
        out = []
        while len(out) < n:
            m = bus.recv(timeout=self.timeout_s)
            if m is None:
                raise SimulationError(f"lockstep stalled: segment {self.name} delivered {len(out)} of {n} frames")
            out.append(m)
        return out

    def close(self) -> None:
        if self.use_bus:
            self.node_bus.shutdown()
            self.gw_bus.shutdown()


def as_plan(scenario_or_plan, *, clock: str = "lockstep", duration_s: float | None = None, path=None) -> RunPlan:
    """``scenario_or_plan`` as a :class:`~hil.scenario.RunPlan` (a scenario is planned with the arguments)."""
    if isinstance(scenario_or_plan, RunPlan):
        return scenario_or_plan
    return plan_run(scenario_or_plan, clock=clock, duration_s=duration_s, path=path)


def _exchange(k: int, now: float, plant: PlantNode, ecu: EcuNode, bridge: LockstepGateway, seg_plant: _Segment,
              seg_ecu: _Segment) -> None:
    """One step of the protocol (module docstring): plant, gateway back, ECU, gateway fwd; checked at every hand-over."""
    ended = False
    for m in seg_plant.send_from_node(k, plant.step(k, now)):
        ended = bridge.from_plant(m, k)
    if not ended:
        raise SimulationError(f"lockstep: the plant's step {k} did not end with {PLANT_END_OF_STEP}")
    for m in seg_ecu.send_from_gateway(k, bridge.to_ecu(k)):
        ecu.on_frame(m, now)
    if ecu.synced_step != k:
        raise SimulationError(f"lockstep: the ECU missed RIG_SYNC({k})")
    ended = False
    for m in seg_ecu.send_from_node(k, ecu.step(k, now)):
        ended = bridge.from_ecu(m, k)
    if not ended:
        raise SimulationError(f"lockstep: the ECU's step {k} did not end with {ECU_END_OF_STEP}")
    for m in seg_plant.send_from_gateway(k, bridge.to_plant(k)):
        plant.on_frame(m, now)
    if plant.synced_step != k:
        raise SimulationError(f"lockstep: the plant missed RIG_SYNC({k})")


def run_lockstep(
    plan,
    *,
    path=None,
    duration_s: float | None = None,
    n_steps: int | None = None,
    gateway_config: GatewayConfig | None = None,
    plant_config: PlantConfig | None = None,
    ecu_config: EcuConfig | None = None,
    bus: bool = False,
    keep_frames: bool = False,
    db: Database | None = None,
) -> LockstepResult:
    """Run a scenario in lockstep, in one process, through encoded CAN frames.

    Parameters
    ----------
    plan
        A :class:`hil.scenario.RunPlan` (or a :class:`hil.scenario.Scenario`, planned here
        with ``path`` and ``duration_s``).
    path, duration_s
        Only with a scenario: its built path, the run length (default: the plan's).
    n_steps
        Run only this many steps (default: the plan's).
    gateway_config, plant_config, ecu_config
        Override one table of the scenario.
    bus
        Pass every frame through python-can ``virtual`` buses (one per
        segment) instead of handing the objects over directly.
    keep_frames
        Keep every frame in :attr:`LockstepResult.frames`.
    db
        The DBC (``None`` loads the rig's).

    Raises
    ------
    SimulationError
        If a node does not follow the protocol (no tick, or a virtual bus
        losing frames).
    """
    db = load_dbc() if db is None else db
    plan = as_plan(plan, duration_s=duration_s, path=path)
    if gateway_config is not None:  # another gateway: planned again (its nominal delays)
        plan = plan_run(replace(plan.scenario, gateway=gateway_config), clock=plan.clock,
                        duration_s=plan.duration_s, path=plan.path)
    dt = plan.dt_s
    plant = PlantNode.from_plan(plan, config=plant_config, db=db)
    ecu = EcuNode.from_plan(plan, config=ecu_config, db=db)
    bridge = LockstepGateway(Gateway(plan.gateway, step_s=dt, db=db))
    n_steps = plan.n_steps if n_steps is None else int(n_steps)
    stall_s = plan.rig.stall_timeout_s
    names = {m.frame_id: m.name for m in db.messages}
    counts = {"ecu": Counter(), "plant": Counter()}
    log: list | None = [] if keep_frames else None
    seg_ecu = _Segment("ecu", bus, names, counts["ecu"], log, stall_s)
    seg_plant = _Segment("plant", bus, names, counts["plant"], log, stall_s)

    t_s = np.arange(n_steps) * dt
    states = np.empty((n_steps, 4))
    steer = np.empty(n_steps)
    applied = np.empty(n_steps)
    plant.start()
    ecu.start()
    wall0 = time.perf_counter()
    try:
        for k in range(n_steps):
            _exchange(k, k * dt, plant, ecu, bridge, seg_plant, seg_ecu)
            states[k] = plant.x[:4]
            applied[k] = plant.delta_applied_rad
            steer[k] = ecu.command_rad
    finally:
        seg_ecu.close()
        seg_plant.close()
    wall = time.perf_counter() - wall0
    return LockstepResult(
        dt_s=dt,
        t_s=t_s,
        e_y_m=states[:, 3].copy(),
        steer_rad=steer,
        applied_rad=applied,
        states=states,
        plant=plant.stats,
        ecu=ecu.stats,
        gateway=bridge.gateway.stats,
        frame_counts={seg: dict(c) for seg, c in counts.items()},
        frames=log,
        wall_s=wall,
    )
