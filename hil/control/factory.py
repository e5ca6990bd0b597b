"""Build a lateral controller by name: the one place the simulator and the ECU process get them from."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.control.base import LateralController
from hil.control.delay_estimator import DelayEstimator, DelayEstimatorSpec
from hil.control.limits import SteeringLimits
from hil.control.pid import PidController
from hil.control.q_filter import TABLE2, ButterworthSpec, QFilter
from hil.control.registry import (
    CONTROLLER_LABELS,
    CONTROLLER_NAMES,
    DELAY_CONTROLLERS,
    check_controller_name,
    controller_info,
)
from hil.control.robust_filter import RobustFilterSpec
from hil.errors import ConfigError
from hil.model import TABLE1, PathTrackingModel, VehicleParams

__all__ = ["CONTROLLER_NAMES", "CONTROLLER_LABELS", "DELAY_CONTROLLERS", "ControllerConfig", "make_controller",
           "check_controller_name"]


@dataclass(frozen=True)
class ControllerConfig:
    """Everything besides the name and speed that shapes a controller.

    Parameters
    ----------
    dt_s
        Controller step (s); the default 1 ms is the rig's 1 kHz rate.
    params
        Vehicle parameters of the nominal model ``G_n`` (Table 1).
    limits
        Steering angle and rate limits.
    q_spec
        Q-filter specification (Table 2).
    derivative_filter_rad_s
        PID derivative low-pass corner (rad/s).
    gains
        A gain schedule with ``gains_at(speed_mps)``; ``None`` uses the default
        parameter-space design (:func:`hil.control.gains.default_schedule`).
    robust
        Robustness filter of ``fsp_pid`` and ``rcdob_pid`` (:mod:`hil.control.robust_filter`).
    delay_estimator
        Online delay estimator used with ``estimate_delay`` (:mod:`hil.control.delay_estimator`).
    """

    dt_s: float = 1e-3
    params: VehicleParams = TABLE1
    limits: SteeringLimits = field(default_factory=SteeringLimits)
    q_spec: ButterworthSpec = TABLE2
    derivative_filter_rad_s: float = 1000.0
    gains: object | None = None
    robust: RobustFilterSpec = RobustFilterSpec()
    delay_estimator: DelayEstimatorSpec = DelayEstimatorSpec()

    def __post_init__(self) -> None:
        if not (isinstance(self.dt_s, (int, float)) and math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ConfigError(f"controller step dt_s must be a finite positive number, got {self.dt_s!r}")

    def schedule(self):
        if self.gains is not None:
            return self.gains
        from hil.control.gains import default_schedule

        return default_schedule()


def make_controller(
    name: str,
    *,
    speed_mps: float,
    config: ControllerConfig = ControllerConfig(),
    known_delay_steps: int | np.ndarray = 0,
    batch_shape: tuple[int, ...] = (),
    estimate_delay: bool = False,
    curvature_delay_steps: int = 0,
) -> LateralController:
    """Build controller ``name`` for one speed.

    Parameters
    ----------
    name
        One of :data:`hil.control.registry.CONTROLLER_NAMES`.
    speed_mps
        Vehicle speed (m/s) for the gain schedule and the nominal model.
    config
        Shared controller configuration.
    known_delay_steps
        Round-trip delay a predictor (:data:`DELAY_CONTROLLERS`) is told (steps); ignored by
        the others. With ``estimate_delay`` it is the initial estimate.
    batch_shape
        ``()`` for one run (the ECU), ``(B,)`` for a batch (the simulator).
    estimate_delay
        Attach a :class:`~hil.control.delay_estimator.DelayEstimator` fed through
        :meth:`~hil.control.base.LateralController.observe_loop_delay`; only for
        :data:`DELAY_CONTROLLERS`.
    curvature_delay_steps
        ``rcdob_pid`` only: steps from the known curvature to its effect in the
        measurement (the plant->ECU delay with ``curvature_source = "path"``).
    """
    info = controller_info(name)
    if estimate_delay and not info.uses_delay:
        raise ConfigError(f"controller {name!r} has no delay parameter to estimate; "
                          f"estimate_delay needs one of {', '.join(DELAY_CONTROLLERS)}")
    gains = config.schedule().gains_at(speed_mps)
    pid = PidController(
        kp=gains.kp,
        ki=gains.ki,
        kd=gains.kd,
        dt_s=config.dt_s,
        limits=config.limits,
        derivative_filter_rad_s=config.derivative_filter_rad_s,
        batch_shape=batch_shape,
    )
    model = PathTrackingModel.at_speed(speed_mps, config.params).discretize(config.dt_s) if info.needs_model else None
    q = QFilter(config.dt_s, config.q_spec, batch_shape=batch_shape) if info.needs_q else None
    options = {}
    if info.uses_delay:
        options = {"spec": config.robust.with_estimator() if estimate_delay else config.robust,
                   "max_delay_steps": config.delay_estimator.max_steps if estimate_delay else None,
                   "curvature_delay_steps": curvature_delay_steps}
    ctrl = info.build(pid, model, q, known_delay_steps, **options)
    if estimate_delay:
        ctrl.delay_estimator = DelayEstimator(config.delay_estimator, known_delay_steps, batch_shape)
    return ctrl
