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
*known* curvature alone, so no feedback signal can make it drift; it is
implemented as a running sum of ``rho`` (the path's heading change, bounded)
through stable filters. This term is what keeps the modified CDOB's behaviour
in (C1) -- including its limitation: on a path with a net heading change
under input delay it leaves the modified CDOB's offset, since there ``E = 0``.

Implementation of (C2), all filters stable (``a``: the de-integrated model's
denominator, Eq. R1; ``D = D_f D_q``; ``n_u``, ``n_rho``: de-integrated numerators):

    Y_fb = Y - Q Y + N_c [Y / D] + P~_c [n_u / (a D) U] + R~ [n_rho / (a D) sum(rho)]

with ``P_c = (1 - w)^2 P~_c``, ``R = (1 - w) R~``; ``Q Y`` by the paper's ZOH Q
filter (:class:`~hil.control.q_filter.QFilter`). The FIR numerators come last,
so a new delay (:meth:`set_delay_steps`) is seamless as in :mod:`hil.control.fsp`.
"""

from __future__ import annotations

import numpy as np
from numpy.polynomial import polynomial as npoly

from hil.control.base import LateralController
from hil.control.lti import AllPole, History
from hil.control.pid import PidController
from hil.control.q_filter import QFilter
from hil.control.robust_filter import (
    RobustFilterSpec,
    deintegrated_model,
    predictor_polynomials,
    robust_time_constant_s,
    stacked_polynomials,
)
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = ["RobustModifiedCdob"]


class RobustModifiedCdob(LateralController):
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
    has_delay_parameter = True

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
        self.num_u, self.den = deintegrated_model(model, "u")
        self.num_rho, _ = deintegrated_model(model, "rho")
        d_f = predictor_polynomials(ref, self.time_constant_s, spec.order, self.dt_s, self.target)[0]
        self._den_c = npoly.polymul(d_f, self.target[1])
        self.set_delay_steps(d0)
        self.reset()

    def set_delay_steps(self, delay_steps: int | np.ndarray) -> None:
        """Assume a new round-trip delay ``d`` from the next step on (``b <= d <= max_delay_steps``)."""
        d = np.broadcast_to(np.asarray(delay_steps, dtype=np.int64), self.batch_shape).copy()
        if np.any(d < self.curvature_delay_steps) or np.any(d > self.max_delay_steps):
            raise ConfigError(f"robust CDOB delay must lie in [{self.curvature_delay_steps}, "
                              f"{self.max_delay_steps}] steps, got {delay_steps!r}")
        self.delay_steps = d
        self._n, self._p, self._r = stacked_polynomials(d, self.time_constant_s, self.spec.order, self.dt_s,
                                                         self.target, self.curvature_delay_steps)

    def reset(self) -> None:
        self.feedback.reset()
        shape, den_c = self.batch_shape, self._den_c
        self._qy = QFilter(self.dt_s, self.q_spec, batch_shape=shape)
        self._y = AllPole(den_c, shape)
        self._y_hist = History(3, shape)
        self._u_a, self._rho_a = AllPole(self.den, shape), AllPole(self.den, shape)
        self._u_a_hist, self._rho_a_hist = History(4, shape), History(4, shape)
        self._u_d, self._rho_d = AllPole(den_c, shape), AllPole(den_c, shape)
        self._u_d_hist = History(self.max_delay_steps + len(den_c), shape)
        self._rho_d_hist = History(self._r.shape[-1], shape)
        self._rho_sum = np.zeros(shape)
        self.y_feedback = np.zeros(shape)
        self._reset_delay_estimate()

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float) -> np.ndarray:
        y = np.asarray(e_y_m, dtype=float)
        self._y_hist.push(self._y.update(y))
        self._u_d_hist.push(self._u_d.update(self._u_a_hist.dot(self.num_u[1:])))
        self._rho_d_hist.push(self._rho_d.update(self._rho_a_hist.dot(self.num_rho[1:])))
        correction = self._y_hist.dot(self._n) + self._u_d_hist.dot(self._p) + self._rho_d_hist.dot(self._r)
        self.y_feedback = y - self._qy.update(y) + correction
        u = self.feedback.update(self.y_feedback)
        self._u_a_hist.push(self._u_a.update(u))
        self._rho_sum = self._rho_sum + np.asarray(rho_ref_1pm, dtype=float)
        self._rho_a_hist.push(self._rho_a.update(self._rho_sum))
        return u
