"""The ECU node: the lateral controller on its own clock, as the rig's ``hil ecu`` runs it.

The controller is the one :func:`hil.control.factory.make_controller` builds
(``batch_shape=()``), the very object the offline simulator steps with a
batch dimension. Per run step ``n`` (:meth:`EcuNode.step`, period ``dt``):

1. **Checks.** The input is fresh if the newest accepted ``TRACKING_STATE``
   (and, with ``curvature_source = "measured"``, ``TRACKING_AUX``) is at most
   ``input_timeout_s`` old; before the first one the ECU waits up to
   ``startup_timeout_s`` from its start. Otherwise the fail-safe latches with
   ``INPUT_TIMEOUT`` (rejected frames in a row: see :mod:`hil.rig.node`).
2. **Control.** ``delta_f = controller.update(e_y, rho)`` with ``e_y`` the
   newest accepted ``E_Y`` (held when none new came; ``0`` before the first
   one, the simulator's value of the signal before the run: the vehicle
   starts on the path) and ``rho`` the curvature the ECU *knows*:
   ``curvature_source = "path"``: the path's at its own time,
   ``rho(s = V n dt)`` (Sec. 2.3.2, the known disturbance);
   ``"measured"``: the newest accepted ``RHO_REF`` (0 before the first).
3. **Publish** ``STEERING_CMD``: ``DELTA_F``, ``DELTA_F_RATE = (delta_f[n] -
   delta_f[n-1]) / dt``, ``MODE`` (the controller, or ``FAILSAFE``) and
   ``STEP`` = the ``TRACKING_STATE.STEP`` of the ``e_y`` used (the DBC's
   definition; 0 before the first input), as the last frame; the
   ``ECU_STATUS`` heartbeat every 100 ms and at once on a fail-safe, first.
   Exactly one ``STEERING_CMD`` per step in RUNNING and FAILSAFE (the
   lockstep protocol counts on it).

Fail-safe (latched for the life of the node): the controller is no longer stepped; the
command ramps from the last one to zero at the steering rate limit and
holds zero, ``MODE = FAILSAFE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np
from cantools.database.can import Database

from hil.can.enums import CMD_AGE_NONE, ControllerMode, NodeState
from hil.control.factory import ControllerConfig, make_controller
from hil.control.registry import controller_info
from hil.errors import ConfigError
from hil.rig.node import NodeStats, RigNode
from hil.scenario.nodes import EcuConfig
from hil.scenario.plan import natural_duration_s, run_steps

__all__ = ["EcuNode", "EcuStats"]


@dataclass
class EcuStats(NodeStats):
    """:class:`~hil.rig.node.NodeStats` plus the ECU's own counters.

    Attributes
    ----------
    inputs_accepted
        ``TRACKING_STATE`` frames accepted.
    input_holds
        Controller steps, after the first input, without a new ``TRACKING_STATE``.
    """

    inputs_accepted: int = 0
    input_holds: int = 0


class EcuNode(RigNode):
    """A lateral controller as a rig node.

    Parameters
    ----------
    controller
        Controller name (:data:`hil.control.registry.CONTROLLER_NAMES`).
    path
        Reference path the ECU knows (for ``curvature_source = "path"``).
    speed_mps
        Vehicle speed (m/s) for the gain schedule, the nominal model and ``s = V t``.
    controller_config
        Shared controller configuration; its ``dt_s`` is the ECU period.
    curvature_source
        ``"path"`` or ``"measured"`` (see the module docstring).
    known_delay_steps
        Round-trip delay a predictor is told (steps; with ``estimate_delay`` its first estimate);
        ignored by the others.
    estimate_delay
        A predictor estimates the loop delay online from the ``CMD_AGE`` the plant reports in
        ``TRACKING_AUX``: at every step the newest one, once, if a newer one arrived (else
        nothing, -1), as :func:`hil.sim.closed_loop.simulate` does.
    curvature_delay_steps
        The robust CDOB's delay of the known curvature in its model (steps; the nominal
        plant -> ECU delay with ``curvature_source = "path"``).
    config
        Receive checks and fail-safe rules.
    settle_s
        Run-out after the path (s): sizes the precomputed curvature table when ``n_steps`` is not given.
    n_steps
        Steps of the run (:attr:`hil.scenario.RunPlan.n_steps`): sizes the precomputed curvature table.
    db, control_key
        See :class:`~hil.rig.node.RigNode`.
    """

    NODE = "ECU"
    STATUS_MESSAGE = "ECU_STATUS"

    def __init__(
        self,
        *,
        controller: str = "cdob_pid",
        path,
        speed_mps: float,
        controller_config: ControllerConfig = ControllerConfig(),
        curvature_source: str = "path",
        known_delay_steps: int = 0,
        estimate_delay: bool = False,
        curvature_delay_steps: int = 0,
        config: EcuConfig = EcuConfig(),
        settle_s: float = 3.0,
        n_steps: int | None = None,
        db: Database | None = None,
        control_key: bytes | None = None,
    ) -> None:
        info = controller_info(controller)
        self.controller_name = info.name
        if curvature_source not in ("path", "measured"):
            raise ConfigError(f"curvature_source must be 'path' or 'measured', got {curvature_source!r}")
        self.curvature_source = curvature_source
        self.path = path
        self.speed_mps = float(speed_mps)
        self.controller_config = controller_config
        self.config = config
        self.mode = ControllerMode[info.mode]
        self.controller = make_controller(
            controller,
            speed_mps=speed_mps,
            config=controller_config,
            known_delay_steps=int(known_delay_steps),
            batch_shape=(),
            estimate_delay=estimate_delay,
            curvature_delay_steps=int(curvature_delay_steps),
        )
        self.estimate_delay = bool(estimate_delay)
        dt = controller_config.dt_s
        if n_steps is None:
            n = run_steps(natural_duration_s(path.length_m, self.speed_mps, settle_s), dt)
        else:
            n = int(n_steps)
        # The curvature table exactly as the simulator computes it: rho(V * (k * dt)).
        self._rho_list = np.asarray(path.curvature_at(self.speed_mps * (np.arange(n + 1) * dt))).tolist()
        measured = curvature_source == "measured"
        super().__init__(
            dt_s=dt,
            inputs=("TRACKING_STATE", "TRACKING_AUX") if measured or estimate_delay else ("TRACKING_STATE",),
            guarded=("TRACKING_STATE", "TRACKING_AUX") if measured else ("TRACKING_STATE",),
            input_timeout_s=config.input_timeout_s,
            startup_timeout_s=config.startup_timeout_s,
            max_consecutive_rejects=config.max_consecutive_rejects,
            max_delta_counter=config.max_delta_counter,
            db=db,
            control_key=control_key,
        )
        self._inputs_accepted = 0
        self._input_holds = 0

    @classmethod
    def from_plan(cls, plan, *, config: EcuConfig | None = None, known_delay_steps: int | None = None,
                  db: Database | None = None, control_key: bytes | None = None) -> EcuNode:
        """The ECU of a :class:`hil.scenario.RunPlan`.

        ``config`` defaults to the ``[ecu]`` table; ``known_delay_steps`` (predictors only) to the
        plan's nominal round trip, :attr:`hil.scenario.RunPlan.round_trip_delay_steps`.
        """
        sc = plan.scenario
        curvature_delay = plan.back_delay_steps if sc.controller == "rcdob_pid" and sc.curvature_source == "path" else 0
        return cls(
            controller=sc.controller,
            path=plan.path,
            speed_mps=sc.speed_mps,
            controller_config=sc.controller_config(),
            curvature_source=sc.curvature_source,
            known_delay_steps=plan.round_trip_delay_steps if known_delay_steps is None else known_delay_steps,
            estimate_delay=sc.estimate_delay,
            curvature_delay_steps=curvature_delay,
            config=plan.ecu if config is None else config,
            n_steps=plan.n_steps,
            db=db,
            control_key=control_key,
        )

    def _reset_node(self) -> None:
        self.controller.reset()
        self.e_y_m = 0.0
        self.rho_measured_1pm = 0.0
        self.input_step: int | None = None
        self.command_rad = 0.0
        self._fresh = False
        self._aux: tuple[int, int] | None = None  # (STEP, CMD_AGE) of the newest TRACKING_AUX
        self._aux_observed: int | None = None

    def _accept(self, name: str, values: dict, now_s: float) -> None:
        if name == "TRACKING_STATE":
            self._inputs_accepted += 1
            self.e_y_m = float(values["E_Y"])
            self.input_step = int(values["STEP"])
            self._fresh = True
        else:  # TRACKING_AUX: measured curvature, the loop delay the plant saw
            self.rho_measured_1pm = float(values["RHO_REF"])
            ok = int(values["CMD_AGE"]) < CMD_AGE_NONE
            self._aux = (int(values["STEP"]), int(values["CMD_AGE"]) if ok else -1)

    def curvature_at_step(self, n: int) -> float:
        """The path's curvature at the ECU's station of run step ``n``, ``s = V n dt`` (1/m)."""
        if 0 <= n < len(self._rho_list):
            return self._rho_list[n]
        return float(self.path.curvature_at(self.speed_mps * (n * self.dt_s)))

    def _run_step(self, n: int, now_s: float) -> list[can.Message]:
        self._check_freshness(now_s)
        previous = self.command_rad
        if self.state == NodeState.RUNNING:
            if not self._fresh and self.input_step is not None:
                self._input_holds += 1
            self._fresh = False
            rho = self.curvature_at_step(n) if self.curvature_source == "path" else self.rho_measured_1pm
            if self.estimate_delay:  # every step, as the estimator counts steps: -1 when nothing new came
                new = self._aux is not None and self._aux[0] != self._aux_observed
                self._aux_observed = self._aux[0] if new else self._aux_observed
                self.controller.observe_loop_delay(self._aux[1] if new else -1)
            u = float(self.controller.update(self.e_y_m, rho))
            mode = self.mode
        else:
            step = self.controller_config.limits.max_rate_rad_s * self.dt_s
            u = math.copysign(max(abs(previous) - step, 0.0), previous)
            mode = ControllerMode.FAILSAFE
        self.command_rad = u
        frame = self.encoder.encode(
            "STEERING_CMD",
            {
                "MODE": int(mode),
                "DELTA_F": u,
                "DELTA_F_RATE": (u - previous) / self.dt_s,
                "STEP": 0 if self.input_step is None else self.input_step,
            },
        )
        return [frame]

    @property
    def stats(self) -> EcuStats:
        """Counters so far (a snapshot)."""
        return self._base_stats(EcuStats, inputs_accepted=self._inputs_accepted, input_holds=self._input_holds)
