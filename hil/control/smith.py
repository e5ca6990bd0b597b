"""Smith predictor: a baseline that needs the delay to be known (not in the paper).

With the round-trip delay ``T = T_fwd + T_back`` known, the feedback is

    Y_fb = Y + G_n U - G_n e^{-sT} U,

the measured output plus the model's prediction of what the delay has not yet
shown. With ``G = G_n`` and the whole delay on the command path this equals the
delay-free ``G_n U + d``; a delay on the measurement path delays the curvature
disturbance ``d`` in the feedback, which the Smith predictor cannot undo. Unlike
the CDOB it relies on knowing ``T``: a wrong ``T`` leaves a delayed copy in the loop.
"""

from __future__ import annotations

import numpy as np

from hil.control.base import LateralController
from hil.control.pid import PidController
from hil.delay import DelayLine
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = ["SmithPredictor"]


class SmithPredictor(LateralController):
    """Smith predictor around a feedback controller.

    Parameters
    ----------
    feedback
        The feedback controller (a :class:`PidController`).
    model
        Nominal plant ``G_n`` discretized at the controller step.
    delay_steps
        Known round-trip delay in controller steps, one per run or a scalar.
    max_delay_steps
        Longest delay :meth:`set_delay_steps` will be given (sizes the history);
        default: the initial delay.
    """

    name = "smith"

    def __init__(self, *, feedback: PidController, model: DiscreteModel, delay_steps: int | np.ndarray,
                 max_delay_steps: int | None = None) -> None:
        if abs(model.dt_s - feedback.dt_s) > 1e-12:
            raise ValueError("Smith predictor model and feedback controller must share one step")
        self.feedback = feedback
        self.model = model
        self.dt_s = feedback.dt_s
        self.batch_shape = feedback.batch_shape
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape)
        self.max_delay_steps = max(int(d.max(initial=0)), int(max_delay_steps or 0))
        self.set_delay_steps(d)
        self.reset()

    def set_delay_steps(self, delay_steps: int | np.ndarray) -> None:
        """Assume a new round-trip delay from the next step on (steps, within ``max_delay_steps``).

        The history keeps ``max_delay_steps`` past nominal outputs, so the new delay
        reads the sample it would have read had it been known from the start.
        """
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape).copy()
        if np.any(d < 0) or np.any(d > self.max_delay_steps):
            raise ConfigError(f"Smith delay must lie in [0, {self.max_delay_steps}] steps, got {delay_steps!r}")
        self.delay_steps = d

    def reset(self) -> None:
        self.feedback.reset()
        self.x_nominal = np.zeros(self.batch_shape + (4,))
        self._history = DelayLine(self.batch_shape, self.max_delay_steps)
        self.y_feedback = np.zeros(self.batch_shape)
        self._reset_delay_estimate()

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        y_nominal = self.x_nominal[..., 3]
        y_nominal_delayed = self._history.push_and_read(y_nominal, self.delay_steps)
        self.y_feedback = np.asarray(e_y_m, dtype=float) + y_nominal - y_nominal_delayed
        u = self.feedback.update(self.y_feedback)
        self.x_nominal = self.model.step(self.x_nominal, u, 0.0)
        return u
