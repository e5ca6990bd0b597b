"""The plant node: the Eq. (5) vehicle model along the path, as the rig's ``hil plant`` runs it.

Per run step ``n`` (:meth:`PlantNode.step`, period ``dt``; the same arithmetic
as :func:`hil.sim.closed_loop.simulate`):

1. **Checks.** The command feed is fresh if the newest accepted
   ``STEERING_CMD`` is at most ``command_timeout_s`` old (or, before the
   first one, the start is at most ``startup_timeout_s`` ago); otherwise the
   fail-safe latches with ``INPUT_TIMEOUT``.
2. **Integrate** the interval ``[n-1, n]`` with the exact ZOH model
   (:meth:`hil.model.DiscreteModel.step`), the curvature at the station of
   its start, ``rho(s = V (n-1) dt)``, and the command in force: the latest
   valid ``DELTA_F`` received before this step (zero before the first one;
   a zero-order hold when none new came), or in fail-safe the ramp below.
   Step 0 integrates nothing: it publishes the initial state.
3. **Publish** the state ``x[n]``: ``VEHICLE_STATE``, ``VEHICLE_POSE``,
   ``PATH_PROGRESS`` at their DBC cycle times (phase-shifted by one step each
   so they do not bunch), then ``TRACKING_STATE`` and ``TRACKING_AUX`` every
   step, last (``STEP = n mod 2^16``); the ``PLANT_STATUS`` heartbeat every
   100 ms and at once when the fail-safe latches, first. ``TRACKING_AUX``
   also says which command was applied over ``[n-1, n]``: its alive counter
   and its loop delay ``CMD_AGE = (n - 1) - STEERING_CMD.STEP``, how old the
   ``e_y`` it was computed from was when it took effect (the round trip a
   predictor needs, and what lets a real-time run be re-simulated exactly);
   ``ACTUATOR_STATE`` (10 ms) logs the applied angle.

A command that arrives during the interval ``[n-1, n]`` is thus applied over
that whole interval: in lockstep the ECU's answer to ``x[n-1]`` arrives
before step ``n`` exactly as in the simulator; in real time this is exact
whenever plant -> ECU -> plant takes less than one period.

Fail-safe (latched for the life of the node; a reset does not clear it): causes are
a stale command feed (``INPUT_TIMEOUT``), ``max_consecutive_rejects``
rejected ``STEERING_CMD`` frames in a row (``BAD_CRC``, ``STALE_COUNTER``,
``COUNTER_JUMP``, ``WRONG_DLC``), ``|e_y| > tracking_limit_m``
(``TRACKING_LIMIT``) and a lockstep frame-count mismatch (``BUS_ERROR``).
The plant then ignores commands and ramps the steering from the last applied
angle to zero at the steering rate limit (``max_rate_rad_s``), holding zero
after; it keeps integrating and publishing, so the logger sees what the
vehicle does, with ``NODE_STATE = FAILSAFE`` and the reason in its heartbeat.

The received command is applied as is (the ECU enforces the steering
limits; a command beyond ``max_angle_rad`` by more than one DBC step is
counted in :attr:`PlantStats.limit_violations`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np
from cantools.database.can import Database

from hil.can.codec import cycle_time_s, quantization_step
from hil.can.enums import CMD_AGE_NONE, CMD_SEQ_MODULO, FailsafeReason, NodeState
from hil.control.limits import SteeringLimits
from hil.disturbance import Disturbance
from hil.model import TABLE1, DiscretePlant, SensorSpec, VehicleParams
from hil.scenario.nodes import PlantConfig
from hil.rig.node import NodeStats, RigNode
from hil.scenario.plan import natural_duration_s, run_steps

__all__ = ["PlantNode", "PlantStats"]

_U16 = 0x10000
_PERIODIC = ("VEHICLE_STATE", "VEHICLE_POSE", "PATH_PROGRESS", "ACTUATOR_STATE")


@dataclass
class PlantStats(NodeStats):
    """:class:`~hil.rig.node.NodeStats` plus the plant's own counters.

    Attributes
    ----------
    commands_accepted
        ``STEERING_CMD`` frames accepted.
    command_holds
        Integrated intervals in RUNNING, after the first command, without a
        new command since the previous interval (the zero-order hold held).
    limit_violations
        Accepted commands beyond ``max_angle_rad`` by more than one DBC step.
    """

    commands_accepted: int = 0
    command_holds: int = 0
    limit_violations: int = 0


class PlantNode(RigNode):
    """The vehicle model of Eq. (5) as a rig node.

    Parameters
    ----------
    path
        Reference path (:class:`hil.paths.Path`).
    speed_mps
        Constant speed V (m/s).
    dt_s
        Step (s), 1 ms at the 1 kHz default.
    config
        Receive checks and fail-safe rules.
    limits
        Steering limits; the rate limit sets the fail-safe ramp.
    params
        The simulated vehicle's parameters (Table 1 by default; need not be the controller's model).
    lag_s
        First-order steering actuator lag (s; 0: none), part of the exact ZOH (:class:`hil.model.DiscretePlant`).
    disturbance
        Unknown disturbances acting on the plant (:class:`hil.disturbance.Disturbance`), or ``None``.
    sensor
        e_y measurement noise added to the ``E_Y`` the plant sends (:class:`hil.model.SensorSpec`).
    settle_s
        Straight run-out after the path's end (s); sets :attr:`n_steps` when that is not given.
    n_steps
        Steps of the run (:attr:`hil.scenario.RunPlan.n_steps`); sizes the curvature table.
    db
        The DBC (``None`` loads the rig's).
    control_key
        See :class:`~hil.rig.node.RigNode`.
    """

    NODE = "PLANT"
    STATUS_MESSAGE = "PLANT_STATUS"

    def __init__(
        self,
        *,
        path,
        speed_mps: float,
        dt_s: float = 1e-3,
        config: PlantConfig = PlantConfig(),
        limits: SteeringLimits = SteeringLimits(),
        params: VehicleParams = TABLE1,
        lag_s: float = 0.0,
        disturbance: Disturbance | None = None,
        sensor: SensorSpec = SensorSpec(),
        settle_s: float = 3.0,
        n_steps: int | None = None,
        db: Database | None = None,
        control_key: bytes | None = None,
    ) -> None:
        self.path = path
        self.config = config
        self.limits = limits
        self.model = DiscretePlant(params, speed_mps, dt_s, lag_s)
        self.params = params
        self.speed_mps = self.model.model.speed_mps
        self.preview_distance_m = self.model.model.preview_distance_m
        if n_steps is None:
            self.n_steps = run_steps(natural_duration_s(path.length_m, self.speed_mps, settle_s), dt_s)
        else:
            self.n_steps = int(n_steps)
        # The exogenous inputs exactly as the simulator computes them (hil.sim.closed_loop._exogenous):
        # the curvature rho(V * (k * dt)), the disturbance inputs at t_k = k dt, the sensor noise.
        t = np.arange(self.n_steps + 1) * dt_s
        self._rho_table = np.asarray(path.curvature_at(self.speed_mps * t))
        active = disturbance is not None and disturbance.active
        self._w_table = disturbance.inputs(t, params.mass_kg) if active else None
        self._noise = sensor.noise(self.n_steps + 1).tolist() if sensor.e_y_noise_std_m > 0 else None
        self._rho_list = self._rho_table.tolist()
        super().__init__(
            dt_s=dt_s,
            inputs=("STEERING_CMD",),
            guarded=("STEERING_CMD",),
            input_timeout_s=config.command_timeout_s,
            startup_timeout_s=config.startup_timeout_s,
            max_consecutive_rejects=config.max_consecutive_rejects,
            max_delta_counter=config.max_delta_counter,
            db=db,
            control_key=control_key,
        )
        self._periodic = []
        for phase, name in enumerate(_PERIODIC):
            every = max(1, round(cycle_time_s(self.db.get_message_by_name(name)) / self.dt_s))
            self._periodic.append((name, every, phase % every))
        q_u = quantization_step(self.db.get_message_by_name("STEERING_CMD"), "DELTA_F")
        self._angle_violation_rad = limits.max_angle_rad + q_u
        self._commands_accepted = 0
        self._command_holds = 0
        self._limit_violations = 0

    @classmethod
    def from_plan(cls, plan, *, config: PlantConfig | None = None, db: Database | None = None,
                  control_key: bytes | None = None) -> PlantNode:
        """The plant of a :class:`hil.scenario.RunPlan` (its ``[plant]`` table unless ``config`` is given)."""
        sc = plan.scenario
        return cls(path=plan.path, speed_mps=sc.plant_speed_mps, dt_s=plan.dt_s,
                   config=plan.plant if config is None else config, limits=sc.limits, params=sc.plant_params,
                   lag_s=sc.plant_spec.actuator.lag_s, disturbance=sc.disturbance, sensor=sc.plant_spec.sensor,
                   n_steps=plan.n_steps, db=db, control_key=control_key)

    def _reset_node(self) -> None:
        self.x = np.zeros(self.model.n_states)
        self._x_step = 0
        self.delta_applied_rad = 0.0
        self.command_rad = 0.0
        self.command_step: int | None = None
        self.command_mode: int | None = None
        self.command_seq: int | None = None
        self.applied_command: tuple[int, int] | None = None  # (STEP, position) of the command applied over the last step
        self._fresh = False

    # -- inputs ---------------------------------------------------------------------------
    def _accept(self, name: str, values: dict, now_s: float) -> None:
        # name is STEERING_CMD, the only input
        self._commands_accepted += 1
        delta = float(values["DELTA_F"])
        if abs(delta) > self._angle_violation_rad:
            self._limit_violations += 1
        self.command_rad = delta
        self.command_step = int(values["STEP"])
        self.command_mode = int(values["MODE"])
        self.command_seq = self._commands_accepted - 1  # its position among the accepted commands
        self._fresh = True

    # -- the period -----------------------------------------------------------------------
    @property
    def e_y_m(self) -> float:
        """Path-tracking error of the current state (m)."""
        return float(self.x[3])

    def curvature_at_step(self, k: int) -> float:
        """``rho_ref`` at the station of run step ``k``, ``s = V k dt`` (1/m)."""
        if 0 <= k < len(self._rho_list):
            return self._rho_list[k]
        return float(self.path.curvature_at(self.speed_mps * (k * self.dt_s)))

    def disturbance_at(self, k: int) -> np.ndarray | None:
        """The disturbance inputs held over ``[k, k+1]`` (``None``: undisturbed)."""
        if self._w_table is None:
            return None
        return self._w_table[min(k, len(self._w_table) - 1)]

    def sensor_noise_m(self, n: int) -> float:
        """The sensor noise on the ``e_y`` reported at step ``n`` (m; 0 without noise)."""
        if self._noise is not None and 0 <= n < len(self._noise):
            return self._noise[n]
        return 0.0

    def measured_e_y_m(self, n: int) -> float:
        """The ``e_y`` the plant's sensor reports at step ``n``: the state plus the sensor noise (m)."""
        e = float(self.x[3])
        return e + self._noise[n] if self._noise is not None and 0 <= n < len(self._noise) else e

    def _interval_command(self) -> float:
        if self.state == NodeState.RUNNING:
            if not self._fresh and self.command_step is not None:
                self._command_holds += 1
            self._fresh = False
            self.applied_command = None if self.command_step is None else (self.command_step, self.command_seq)
            return self.command_rad
        self.applied_command = None
        step = self.limits.max_rate_rad_s * self.dt_s
        u = self.delta_applied_rad
        return math.copysign(max(abs(u) - step, 0.0), u)

    def _run_step(self, n: int, now_s: float) -> list[can.Message]:
        self._check_freshness(now_s)
        while self._x_step < n:
            u = self._interval_command()
            self.x = self.model.step(self.x, u, self.curvature_at_step(self._x_step), self.disturbance_at(self._x_step))
            self.delta_applied_rad = u
            self._x_step += 1
        x = self.x
        if not abs(x[3]) <= self.config.tracking_limit_m:  # also catches a non-finite state
            self.enter_failsafe(FailsafeReason.TRACKING_LIMIT, now_s)
        enc = self.encoder
        frames = []
        for name, every, phase in self._periodic:
            if n % every == phase:
                frames.append(enc.encode(name, self._periodic_values(name, n)))
        step16 = n % _U16
        frames.append(enc.encode("TRACKING_STATE", {"E_Y": _finite(self.measured_e_y_m(n)), "DPSI_P": _finite(x[2]),
                                                    "STEP": step16}))
        frames.append(enc.encode("TRACKING_AUX", {"RHO_REF": self.curvature_at_step(n), **self._applied_values(n),
                                                  "STEP": step16}))
        return frames

    def _applied_values(self, n: int) -> dict:
        """Which command was applied over ``[n-1, n]``: ``CMD_SEQ`` and ``CMD_AGE`` of ``TRACKING_AUX``."""
        age, seq = CMD_AGE_NONE, 0
        if n >= 1 and self.applied_command is not None:
            echo, seq = self.applied_command
            age = min((n - 1 - echo) % _U16, CMD_AGE_NONE)
        return {"CMD_SEQ": seq % CMD_SEQ_MODULO, "CMD_AGE": age}

    def station_m(self, n: int) -> float:
        """Station of run step ``n``, ``s = V n dt`` (m)."""
        return self.speed_mps * (n * self.dt_s)

    def pose(self, n: int) -> tuple[float, float, float]:
        """Global ``(x_m, y_m, psi_rad)`` of the centre of gravity at run step ``n``.

        From the path pose at the station ``s``, the lateral offset of the CG
        ``y_cg = e_y - l_s dpsi_p`` (``e_y`` is measured ``l_s`` ahead) along
        the path normal, and ``psi = psi_path + dpsi_p`` wrapped to ``[-pi, pi)``.
        """
        xp, yp, hp = (float(v) for v in self.path.pose_at(self.station_m(n)))
        dpsi = float(self.x[2])
        y_cg = float(self.x[3]) - self.preview_distance_m * dpsi
        psi = (hp + dpsi + math.pi) % (2.0 * math.pi) - math.pi
        return xp - y_cg * math.sin(hp), yp + y_cg * math.cos(hp), psi

    def _periodic_values(self, name: str, n: int) -> dict:
        if name == "VEHICLE_STATE":
            return {"BETA": _finite(self.x[0]), "R": _finite(self.x[1]), "PSI": self.pose(n)[2]}
        if name == "VEHICLE_POSE":
            x_m, y_m, _ = self.pose(n)
            return {"X": _finite(x_m), "Y": _finite(y_m)}
        if name == "ACTUATOR_STATE":
            return {"DELTA_APPLIED": self.delta_applied_rad, "V": self.speed_mps, "STEP": n % _U16}
        s = self.station_m(n)
        return {"PATH_DONE": int(s >= self.path.length_m), "S": s, "STEP": n % _U16}

    @property
    def stats(self) -> PlantStats:
        """Counters so far (a snapshot)."""
        return self._base_stats(
            PlantStats,
            commands_accepted=self._commands_accepted,
            command_holds=self._command_holds,
            limit_violations=self._limit_violations,
        )


def _finite(v: float) -> float:
    """A value the encoder can clip: non-finite numbers become the largest float of their sign."""
    v = float(v)
    if math.isfinite(v):
        return v
    return 0.0 if math.isnan(v) else math.copysign(1e300, v)
