"""The interface every lateral controller implements.

A controller is stepped once per controller period with the tracking error it
received (possibly delayed) and the path curvature it knows, and returns the
front road-wheel angle to command. State lives in the object; time enters only
through the step ``dt_s`` fixed at construction. All arguments and results may
be scalars (one run) or arrays of shape ``batch_shape`` (a batch of runs).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from hil.errors import ConfigError

__all__ = ["LateralController"]


class LateralController(ABC):
    """Base class of the PID, CDOB, modified CDOB, Smith-predictor, filtered-Smith and robust-CDOB controllers."""

    #: Short name used in scenario files, CSV columns and plots.
    name: str = "controller"

    dt_s: float
    batch_shape: tuple[int, ...]

    #: A :class:`~hil.control.delay_estimator.DelayEstimator` fed by :meth:`observe_loop_delay`, or None.
    delay_estimator = None

    def observe_loop_delay(self, steps: np.ndarray | int) -> None:
        """A measured round-trip delay (steps; negative: none), before this step's :meth:`update`.

        A no-op unless a delay estimator is attached; then a changed estimate is
        passed to :meth:`set_delay_steps` and applies from this step's update on.
        """
        est = self.delay_estimator
        if est is not None and est.observe(steps):
            self.set_delay_steps(est.estimate)

    def set_delay_steps(self, delay_steps: np.ndarray | int) -> None:
        """Assume a new round-trip delay (steps) from the next update on."""
        raise ConfigError(f"controller {self.name!r} has no delay parameter")

    def _reset_delay_estimate(self) -> None:
        """Restart the attached estimator and return to the configured delay (for :meth:`reset`)."""
        if self.delay_estimator is not None:
            self.delay_estimator.reset()
            self.set_delay_steps(self.delay_estimator.initial)

    @abstractmethod
    def reset(self) -> None:
        """Return to the initial state (zero steering, empty filters)."""

    @abstractmethod
    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        """One controller step.

        Parameters
        ----------
        e_y_m
            Path-tracking error at the preview point as received (m).
        rho_ref_1pm
            Reference path curvature known to the controller at this step (1/m).

        Returns
        -------
        numpy.ndarray
            Front road-wheel angle command delta_f (rad), after the actuator limits.
        """
