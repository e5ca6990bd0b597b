"""Robust modified CDOB: the paper's structure plus a low-frequency correction from the real plant.

The gap. The modified CDOB (:mod:`hil.control.modified_cdob`) feeds back
``Y_fb = Q Yh + (1 - Q) Y`` with ``Yh = G_n U + G_rho rho`` its nominal,
delay-free output. ``Q = 1`` up to 1000 rad/s, so in the loop's band the PID
sees ``Yh`` only: a steering bias, a model error or a varying delay changes
``Y`` but never reaches the PID (the run-away of docs/robustness.md).

The correction. Let ``Ym`` be the nominal model's prediction of the
*measurement*: the command reaches the plant ``d - b`` steps late and the
measurement comes back ``b`` late, the curvature the controller knows acts at
once and reaches the measurement ``b`` late (``b = 0`` when the controller
takes the curvature from the measurement),

    Ym = z^-d G_n U + z^-b G_rho rho.

``E = Y - Ym`` is exactly zero when the plant is the model, the delay is ``d``
and there is no disturbance, and otherwise it is what the model got wrong.
Feed it back through a unity-gain filter ``F_c``:

    Y_fb = Q Yh + (1 - Q) Y + F_c E.                                               (C1)

*Reduction.* With ``G = G_n``, the delay ``d`` and no disturbance, ``E = 0``
identically, so (C1) *is* the modified CDOB, step for step (tested).

*Low frequency.* Collecting terms,

    Y_fb = (1 - Q + F_c) Y + G_n (Q - F_c z^-d) U + G_rho (Q - F_c z^-b) rho.      (C2)

The weight on the real ``Y`` is ``F_c(1) = 1`` at DC: the real plant is fed
back again. In steady state the PID's integrator drives ``Y_fb`` to zero; with a
constant input disturbance ``q`` (``u_ss = -q``) on a straight road,
``Y_ss = G_n (Q - F_c z^-d)|_1 q``, which is finite and zero iff
``Q - F_c z^-d`` has a triple zero at ``z = 1`` -- the filtered Smith
predictor's condition with the target ``Q`` in place of 1:
``F_c = N_c / (D_f D_q)``, ``N_c = N_q D_f w^-d mod (w - 1)^3`` (Eq. R3 of
:mod:`hil.control.robust_filter`, ``Q = N_q / D_q``), and ``T_f`` by the
small-gain rule (R5) with the factor ``1 - Q + F_c`` that multiplies a plant
error in (C2). Nothing is tuned.

The curvature term ``G_rho (Q - F_c z^-b)`` keeps one integrator: its
``R = N_q D_f - w^b N_c`` has only the single zero ``R(1) = 0``, because the
curvature reaches the measurement after ``b``, not ``d``, steps. It acts on the
*known* curvature alone, so no feedback signal can make it drift, and it is
run as four copies of the nominal model driven by curvature-only inputs (they
carry the path's own lateral response, as the modified CDOB's model does).
This term is what keeps the modified CDOB's behaviour in (C1) -- including
its limitation: after a path with a net heading change under input delay it
leaves the modified CDOB's offset, since there ``E = 0``.

Implementation of (C2) (``G_de = (1 - w)^2 G_n`` the de-integrated model of
:class:`~hil.control.robust_filter.DeintegratedModel`, Eq. R1; ``1 / D_f`` as the unity-gain lags ``H^m / (1 - alpha)^m``
of :class:`~hil.control.lti.NormalizedLag`, as in :mod:`hil.control.fsp`;
``L(x) = (s_m, D1, D2)`` its outputs and ``T`` the weights of ``N_c / (1 - alpha)^m``
in powers of ``(1 - w)``, so ``F_c x = T . L(x / D_q)``):

    Y_fb = Y - Q Y + T . L(Y / D_q) + p_bar . [H^m G_de U / D_q]
           + G_rho Q rho - T . G_rho z^-b L(rho / D_q)

with ``p_bar = P~_c / (1 - alpha)^m`` (``P_c = (1 - w)^2 P~_c``) an FIR numerator
over a history, ``Q Y`` and ``Q rho`` by the paper's ZOH Q filter
(:class:`~hil.control.q_filter.QFilter`), and ``G_rho`` the nominal model's
curvature response, one model per input (``Q rho`` and the three components of
``z^-b L``), weighted by ``T`` only at the output. Everything that depends on
the delay (``T``, ``p_bar``) is applied last, so a new delay
(:meth:`set_delay_steps`) is seamless as in :mod:`hil.control.fsp`. (An FIR
form of the curvature term, ``R~ / (1 - alpha)^m`` over a running sum of
``rho``, needs coefficients of ~1e6 and loses five digits: 2e-11 m against the
modified CDOB where this form agrees to 5e-14 m.)
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as npoly

from hil.control.base import LateralController
from hil.control.lti import AllPole, History, NormalizedLag
from hil.control.pid import PidController
from hil.control.q_filter import QFilter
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

__all__ = ["RobustModifiedCdob"]


class RobustModifiedCdob(PredictorCoefficients, LateralController):
    """Modified CDOB with the low-frequency correction (C1), batch-aware.

    Parameters
    ----------
    feedback, model, q_filter
        PID, nominal model and Q filter, as for :class:`~hil.control.modified_cdob.ModifiedCdob`.
    delay_steps
        Round-trip delay ``d`` of the prediction ``Ym`` (steps), scalar or per run.
    curvature_delay_steps
        ``b``: steps from the curvature the controller knows to its effect in the
        measurement (the plant->ECU delay with ``curvature_source = "path"``, else 0).
    spec, max_delay_steps
        As for :class:`~hil.control.fsp.FilteredSmithPredictor`.
    """

    name = "rcdob_pid"

    def __init__(self, *, feedback: PidController, model: DiscreteModel, q_filter: QFilter,
                 delay_steps: int | np.ndarray, curvature_delay_steps: int = 0,
                 spec: RobustFilterSpec = RobustFilterSpec(), max_delay_steps: int | None = None) -> None:
        if abs(model.dt_s - feedback.dt_s) > 1e-12 or abs(q_filter.dt_s - feedback.dt_s) > 1e-12:
            raise ValueError("robust CDOB model, Q filter and feedback controller must share one step")
        self.feedback, self.model, self.spec = feedback, model, spec
        self.q_spec = q_filter.spec
        self.dt_s, self.batch_shape = feedback.dt_s, feedback.batch_shape
        self.target = (np.asarray(q_filter.b, dtype=float), np.asarray(q_filter.a, dtype=float))
        self.curvature_delay_steps = int(curvature_delay_steps)
        d0 = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape)
        if np.any(d0 < 0) or self.curvature_delay_steps < 0 or np.any(d0 < self.curvature_delay_steps):
            raise ConfigError(f"robust CDOB needs 0 <= curvature delay ({curvature_delay_steps}) <= delay "
                              f"({delay_steps!r}) steps")
        ref = int(np.max(d0, initial=0))

        def one_minus_q(w):
            return 1 - npoly.polyval(w, self.target[0]) / npoly.polyval(w, self.target[1])

        self.time_constant_s = robust_time_constant_s(pid=feedback, model=model, delay_steps=ref, spec=spec,
                                                      target=self.target, extra=one_minus_q)
        self.max_delay_steps = max(ref, int(max_delay_steps or 0))
        self.alpha = predictor_polynomials(ref, self.time_constant_s, spec.order, self.dt_s, self.target).alpha
        self.set_delay_steps(d0)
        self.reset()

    def set_delay_steps(self, delay_steps: int | np.ndarray) -> None:
        """Assume a new round-trip delay ``d`` from the next step on (``b <= d <= max_delay_steps``)."""
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape).copy()
        if np.any(d < self.curvature_delay_steps) or np.any(d > self.max_delay_steps):
            raise ConfigError(f"robust CDOB delay must lie in [{self.curvature_delay_steps}, "
                              f"{self.max_delay_steps}] steps, got {delay_steps!r}")
        self.delay_steps = d
        weights, self._p = stacked_polynomials(d, self.time_constant_s, self.spec.order, self.dt_s, self.target)
        self._w0, self._w1, self._w2 = (np.array(weights[..., j]) for j in range(3))

    def reset(self) -> None:
        self.feedback.reset()
        shape, d_q, m = self.batch_shape, self.target[1], self.spec.order
        self._q_y, self._q_rho = (QFilter(self.dt_s, self.q_spec, batch_shape=shape) for _ in range(2))
        self._y_q, self._y_lag = AllPole(d_q, shape), NormalizedLag(self.alpha, m, shape)
        self._u_g = DeintegratedModel(self.model, shape)
        self._u_q, self._u_lag = AllPole(d_q, shape), NormalizedLag(self.alpha, m, shape)
        self._u_hist = History(self.max_delay_steps + len(d_q) + m, shape)
        self._rho_q, self._rho_lag = AllPole(d_q, shape), NormalizedLag(self.alpha, m, shape)
        self._rho_hist = History(self.curvature_delay_steps + 1, shape + (3,))
        self._x_rho = np.zeros(shape + (4, 4))  # G_rho models driven by Q rho, z^-b (s_m, D1, D2)
        self.y_feedback = np.zeros(shape)
        self._reset_delay_estimate()

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        y = np.asarray(e_y_m, dtype=float)
        w0, w1, w2 = self._w0, self._w1, self._w2
        s_m, d1, d2 = self._y_lag.update(self._y_q.update(y))
        f_y = w0 * s_m + w1 * d1 + w2 * d2
        self._u_hist.push(self._u_lag.update(self._u_q.update(self._u_g.output()))[0])
        g = self._x_rho[..., 3]  # e_y of each curvature model (ZOH: inputs up to k-1)
        b_rho = g[..., 0] - (w0 * g[..., 1] + w1 * g[..., 2] + w2 * g[..., 3])
        self.y_feedback = y - self._q_y.update(y) + (f_y + self._u_hist.dot(self._p) + b_rho)
        u = self.feedback.update(self.y_feedback)
        self._u_g.push(u)
        rho = np.asarray(rho_ref_1pm, dtype=float)
        self._rho_hist.push(np.stack(self._rho_lag.update(self._rho_q.update(rho)), axis=-1))
        inputs = np.empty(self.batch_shape + (4,))
        inputs[..., 0] = self._q_rho.update(rho)
        inputs[..., 1:] = self._rho_hist.window(self.curvature_delay_steps + 1)[..., -1]
        self._x_rho = self.model.step(self._x_rho, 0.0, inputs)
        return u
