"""Filtered Smith predictor for the integrating Eq. (5) plant (Normey-Rico & Camacho); not in the paper.

Structure. With the round-trip delay ``d`` (steps) the feedback is

    Y_fb = F_r Y + S U,    S = G_n (1 - F_r z^-d),                                   (F1)

so with ``G = G_n`` and ``Y = z^-d G_n U + D`` it is ``G_n U + F_r D``: the
delay is out of the loop for the command, and a disturbance ``D`` (the
curvature response, a steering bias, a model error) reaches the PID through
``F_r``, which is ``~ z^d`` at low frequency -- the loop sees the disturbance's
effect ``d`` steps ahead, in time for the delayed command to meet it. The
Smith predictor (:mod:`hil.control.smith`) is ``F_r = 1``.

Why ``F_r`` is needed here. ``G_n`` has the double pole at ``z = 1`` of the
kinematics (Eq. R1 of :mod:`hil.control.robust_filter`), so with ``F_r = 1``
``S = G_n (1 - z^-d)`` keeps one integrator: a constant steering bias ``q``
needs ``u = -q`` in steady state and ``S u`` then ramps, leaving the Smith
predictor with an offset (or a drift). In steady state the PID's integrator
drives ``Y_fb`` to zero, so ``Y_ss = -S(1) u_ss = S(1) q``: zero iff
``1 - F_r z^-d`` has a *triple* zero at ``z = 1`` -- ``F_r(1) = 1`` (S finite),
``F_r'(1) = d`` (no pole in S), and the second-derivative condition (``S(1) = 0``).
:func:`~hil.control.robust_filter.predictor_polynomials` solves the three for
the quadratic numerator of ``F_r = N / (1 - alpha z^-1)^m`` (Eq. R3); the time
constant of ``alpha = e^{-dt/T_f}`` comes from the small-gain rule (R5):
robust stability for a delay error of ``+-kappa d``.

Stable implementation. ``1 - F_r w^d = P(w) / D_f(w)`` and ``P = (1 - w)^2 P~``
exactly, so with the de-integrated model ``(1 - w)^2 G_n`` (R1)

    S U = P~(w) [ (1 - w)^2 G_n(w) / D_f(w) U ]                                     (F2)

-- stable filters only: the de-integrated model runs on the single-track states
alone (:class:`~hil.control.robust_filter.DeintegratedModel`, stable below the
critical speed), no copy of the plant's integrators, so the internal model
cannot drift. ``1 / D_f`` runs as
``H^m / (1 - alpha)^m`` with the unity-gain lags ``H`` of
:class:`~hil.control.lti.NormalizedLag`, and ``F_r`` as
``(T_0 + T_1 (1 - w) + T_2 (1 - w)^2) H^m`` (``T`` = :func:`~hil.control.robust_filter.lag_weights`):
the direct forms would carry states of ``y / (1 - alpha)^m`` (~1e6 y) and lose
six digits. Per step ``k``:

1. ``s[k] = (1 - w)^2 G_n U`` from the de-integrated model (inputs up to
   ``u[k-1]``, the ZOH's one-step delay), ``t[k] = H^m s[k]``;
2. ``S U = p_bar . [t[k], t[k-1], ...]`` with ``p_bar = P~ / (1 - alpha)^m``;
   ``(s_m, D1, D2) = NormalizedLag(Y)``, ``F_r Y = (T_0 s_m + T_1 D1) + T_2 D2``;
   ``Y_fb = F_r Y + S U``;
3. ``u[k] = PID(Y_fb)``, pushed into the de-integrated model.

A new delay (:meth:`set_delay_steps`) changes only the weights ``T`` and the
numerator ``p_bar``; the states depend on ``a`` and ``alpha`` alone, so the output
is exactly that of the filter designed for the new delay had it run from the start.
"""

from __future__ import annotations

import numpy as np

from hil.control.base import LateralController
from hil.control.lti import History, NormalizedLag
from hil.control.pid import PidController
from hil.control.robust_filter import (
    DeintegratedModel,
    PredictorCoefficients,
    RobustFilterSpec,
    predictor_polynomials,
    robust_time_constant_s,
    stacked_polynomials,
)
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = ["FilteredSmithPredictor"]


class FilteredSmithPredictor(PredictorCoefficients, LateralController):
    """Filtered Smith predictor (F1)-(F2) around the PID.

    Parameters
    ----------
    feedback
        The PID, stepped on ``Y_fb``.
    model
        Nominal plant ``G_n`` at the controller step (below the critical speed).
    delay_steps
        Round-trip delay the predictor assumes (steps), scalar or one per run.
    spec
        Robust filter order, delay uncertainty or time constant; one ``T_f`` for the
        whole batch, by the rule (R5) for its largest delay.
    max_delay_steps
        Longest delay :meth:`set_delay_steps` will be given (sizes the history);
        default: the initial delay.
    """

    name = "fsp_pid"

    def __init__(self, *, feedback: PidController, model: DiscreteModel, delay_steps: int | np.ndarray,
                 spec: RobustFilterSpec = RobustFilterSpec(), max_delay_steps: int | None = None) -> None:
        if abs(model.dt_s - feedback.dt_s) > 1e-12:
            raise ValueError("predictor model and feedback controller must share one step")
        self.feedback, self.model, self.spec = feedback, model, spec
        self.dt_s, self.batch_shape = feedback.dt_s, feedback.batch_shape
        d0 = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape)
        if np.any(d0 < 0):
            raise ConfigError(f"predictor delay must be non-negative steps, got {delay_steps!r}")
        ref = int(np.max(d0, initial=0))
        self.time_constant_s = robust_time_constant_s(pid=feedback, model=model, delay_steps=ref, spec=spec)
        self.max_delay_steps = max(ref, int(max_delay_steps or 0))
        self.alpha = predictor_polynomials(ref, self.time_constant_s, spec.order, self.dt_s).alpha
        self.set_delay_steps(d0)
        self.reset()

    def set_delay_steps(self, delay_steps: int | np.ndarray) -> None:
        """Assume a new round-trip delay from the next step on (steps; scalar or one per run)."""
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape).copy()
        if np.any(d < 0) or np.any(d > self.max_delay_steps):
            raise ConfigError(f"predictor delay must lie in [0, {self.max_delay_steps}] steps, got {delay_steps!r}")
        self.delay_steps = d
        weights, self._p = stacked_polynomials(d, self.time_constant_s, self.spec.order, self.dt_s)
        self._w0, self._w1, self._w2 = (np.array(weights[..., j]) for j in range(3))

    def reset(self) -> None:
        self.feedback.reset()
        shape = self.batch_shape
        self._g = DeintegratedModel(self.model, shape)
        self._t = NormalizedLag(self.alpha, self.spec.order, shape)
        self._t_hist = History(self.max_delay_steps + self.spec.order + 1, shape)
        self._y = NormalizedLag(self.alpha, self.spec.order, shape)
        self.y_feedback = np.zeros(shape)
        self._reset_delay_estimate()

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        self._t_hist.push(self._t.update(self._g.output())[0])
        s_m, d1, d2 = self._y.update(e_y_m)
        f_y = self._w0 * s_m + self._w1 * d1 + self._w2 * d2
        self.y_feedback = f_y + self._t_hist.dot(self._p)
        u = self.feedback.update(self.y_feedback)
        self._g.push(u)
        return u
