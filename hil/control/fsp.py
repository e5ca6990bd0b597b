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
exactly, so with the de-integrated model ``n / a = (1 - w)^2 G_n`` (R1)

    S U = P~(w) [ n(w) / (a(w) D_f(w)) U ]                                          (F2)

-- stable filters only (``a`` below the critical speed, ``D_f``), no copy of the
plant's integrators, so the internal model cannot drift. Per step ``k``:

1. ``s[k] = n(w) r`` over the history of ``r = U / a`` (up to ``r[k-1]``:
   ``n_0 = 0``, the ZOH's one-step delay), ``t[k] = s[k] / D_f``;
2. ``S U = P~ . [t[k], t[k-1], ...]`` and ``F_r Y = N . [q[k], q[k-1], q[k-2]]``
   with ``q = Y / D_f``; ``Y_fb = F_r Y + S U``;
3. ``u[k] = PID(Y_fb)``; push ``r[k] = u[k] / a``.

A new delay (:meth:`set_delay_steps`) changes only the numerators ``N`` and
``P~``; the states depend on ``a`` and ``D_f`` alone, so the output is exactly
that of the filter designed for the new delay had it run from the start.
"""

from __future__ import annotations

import numpy as np

from hil.control.base import LateralController
from hil.control.lti import AllPole, History
from hil.control.pid import PidController
from hil.control.robust_filter import (
    RobustFilterSpec,
    deintegrated_model,
    predictor_polynomials,
    robust_time_constant_s,
    stacked_polynomials,
)
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = ["FilteredSmithPredictor"]


class FilteredSmithPredictor(LateralController):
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
        Robust filter order, delay uncertainty or time constant.
    max_delay_steps
        Longest delay :meth:`set_delay_steps` will be given (sizes the history);
        default: the initial delay.
    """

    name = "fsp_pid"
    has_delay_parameter = True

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
        self.num, self.den = deintegrated_model(model)
        self._d_f = predictor_polynomials(ref, self.time_constant_s, spec.order, self.dt_s)[0]
        self.set_delay_steps(d0)
        self.reset()

    def set_delay_steps(self, delay_steps: int | np.ndarray) -> None:
        """Assume a new round-trip delay from the next step on (steps; scalar or one per run)."""
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape).copy()
        if np.any(d < 0) or np.any(d > self.max_delay_steps):
            raise ConfigError(f"predictor delay must lie in [0, {self.max_delay_steps}] steps, got {delay_steps!r}")
        self.delay_steps = d
        self._n, self._p, _ = stacked_polynomials(d, self.time_constant_s, self.spec.order, self.dt_s)

    def reset(self) -> None:
        self.feedback.reset()
        shape = self.batch_shape
        self._r = AllPole(self.den, shape)
        self._r_hist = History(len(self.num) - 1, shape)
        self._t = AllPole(self._d_f, shape)
        self._t_hist = History(self.max_delay_steps + len(self._d_f), shape)
        self._q = AllPole(self._d_f, shape)
        self._q_hist = History(3, shape)
        self.y_feedback = np.zeros(shape)
        self._reset_delay_estimate()

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        t = self._t.update(self._r_hist.dot(self.num[1:]))
        self._t_hist.push(t)
        self._q_hist.push(self._q.update(e_y_m))
        self.y_feedback = self._q_hist.dot(self._n) + self._t_hist.dot(self._p)
        u = self.feedback.update(self.y_feedback)
        self._r_hist.push(self._r.update(u))
        return u
