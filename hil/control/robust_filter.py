"""Design of the robustness filter of the predictor controllers (filtered Smith predictor, robust CDOB).

Polynomials are in ``w = z^-1``, ascending (see :mod:`hil.control.lti`).

The Eq. (5) plant. Its ZOH discretization ``G_n(w) = e_y / delta_f`` has the
kinematic double integrator of ``dpsi_p`` and ``e_y`` (the lower-right block of
``A`` is nilpotent, so ``e^{A dt}`` has the eigenvalue 1 twice):

    G_n(w) = n(w) / ((1 - w)^2 a(w)),    a(w) = 1 - tr(A2d) w + det(A2d) w^2      (R1)

with ``A2d = e^{A2 dt}`` the exponential of the single-track block of Eq. (1).
:func:`deintegrated_model` returns ``n(w) / a(w) = (1 - w)^2 G_n(w)``, the
*de-integrated* model, stable below the critical speed, from the Markov
parameters ``h_k = c A_d^(k-1) b`` of the discrete model: its own are the
second differences ``g_k = h_k - 2 h_(k-1) + h_(k-2)`` and ``n = (g * a)``
truncated to degree 4 (the terms beyond vanish exactly, checked).

The filter. A predictor with delay ``d`` (steps) feeds ``G_n (T - F w^d) u``
back, with ``T`` the target the filtered measurement must reproduce (``T = 1``
for the filtered Smith predictor, ``T = Q`` for the robust CDOB). Write
``F = N / (D_f D_T)`` with a fixed denominator ``D_f(w) = (1 - alpha w)^m``,
``alpha = e^{-dt / T_f}``, and ``T = N_T / D_T``. Then

    T - F w^d = P(w) / (D_f D_T),    P = N_T D_f - w^d N.                          (R2)

``G_n P / (D_f D_T)`` has no pole at ``w = 1`` iff ``P`` has a double zero
there, and its value at ``w = 1`` (the steady-state error a constant input
disturbance leaves, since the PID's integrator drives the feedback to zero)
vanishes iff the zero is triple. Three conditions fix the three coefficients of
a quadratic ``N``: ``P`` has a triple zero at 1 iff

    N(w) = N_T(w) D_f(w) w^-d  mod (w - 1)^3,                                       (R3)

i.e. ``N`` is the second-order Taylor polynomial of ``N_T D_f w^-d`` about
``w = 1`` (:func:`matching_numerator`). For ``T = 1`` this is ``F(1) = 1``,
``F'(1) = d`` and the second-derivative condition, in the variable ``z``.
``P`` then divides by ``(1 - w)^2`` exactly (:func:`hil.control.lti.poly_divide_exact`)
and the predictor is implemented with the quotient: no integrator inside.

The time constant ``T_f`` (:func:`robust_time_constant_s`). With the real plant
``G w^{d'} = G_n w^d (1 + Delta)`` the characteristic equation of the loop is
the nominal one plus ``C G_n F w^d Delta`` (R4; for the robust CDOB the factor
is ``1 - Q + F``, see :mod:`hil.control.rcdob`), so by the small-gain theorem the loop
stays stable for every ``|Delta(jw)| < 1 / |T_n(jw) M(jw)|`` with
``T_n = C G_n / (1 + C G_n)`` the delay-free loop's complementary sensitivity
and ``M`` that factor. A delay error of ``delta`` steps is
``|Delta| = 2 |sin(w delta dt / 2)|``. The rule: ``T_f`` is the smallest time
constant for which the loop provably tolerates a delay error of
``+-kappa d`` steps,

    max_w |T_n(jw) M(jw)| 2 |sin(w kappa d dt / 2)| <= 1,                           (R5)

found by bisection on a log frequency grid up to Nyquist. It depends on the
delay, on the relative delay uncertainty ``kappa`` and, through ``T_n``, on
the PID's crossover; a larger ``T_f`` buys robustness with slower rejection
of disturbances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.polynomial import polynomial as npoly

from hil.control.lti import poly_divide_exact
from hil.control.pid import PidController
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = [
    "RobustFilterSpec",
    "deintegrated_model",
    "DeintegratedModel",
    "matching_numerator",
    "predictor_polynomials",
    "PredictorDesign",
    "lag_weights",
    "stacked_polynomials",
    "robust_time_constant_s",
    "MATCH_ORDER",
]

#: Conditions matched at w = 1 by Eq. (R3): value, first and second derivative.
MATCH_ORDER = 3
#: Frequency grid of the rule (R5): log-spaced from this (rad/s) to Nyquist.
GRID_MIN_RAD_S = 1e-2
GRID_POINTS = 2000
#: Upper end of the search (s): a filter slower than this rejects nothing in a maneuver, and
#: evaluating ``(1 - alpha)^m`` beyond it loses the digits the rule needs.
MAX_TIME_CONSTANT_S = 5.0


@dataclass(frozen=True)
class RobustFilterSpec:
    """How the robustness filter ``F`` of a predictor controller is chosen.

    Parameters
    ----------
    order
        ``m``, the order of ``D_f = (1 - alpha w)^m``; ``F`` rolls off with relative
        degree ``m - 2`` (so at least 3).
    delay_uncertainty
        ``kappa`` of Eq. (R5): the relative error of the configured delay the loop must
        tolerate. 0.5 covers the fault set of :mod:`hil.sim.robustness` (delays
        0.05-0.15 s around a configured 0.1 s).
    estimated_delay_uncertainty
        ``kappa`` when an online delay estimate keeps the predictor's delay centred
        (:meth:`with_estimator`): only the jitter around the estimate is left. 0.2
        covers the fault set's jitter: the alternating delay is +-20 % of its centre,
        and the uniform per-frame delay, held back by the gateway's in-order rule,
        lies within -20 %/+8 % of its midhinge (0.111-0.150 s around 0.139 s).
    time_constant_s
        ``T_f`` (s) given directly instead of by Eq. (R5).
    """

    order: int = 3
    delay_uncertainty: float = 0.5
    estimated_delay_uncertainty: float = 0.2
    time_constant_s: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.order, int) or self.order < 3:
            raise ConfigError(f"robust filter order must be an integer >= 3, got {self.order!r}")
        for name in ("delay_uncertainty", "estimated_delay_uncertainty"):
            k = getattr(self, name)
            if isinstance(k, bool) or not isinstance(k, (int, float)) or not math.isfinite(k) or k <= 0:
                raise ConfigError(f"robust filter {name} must be a positive fraction, got {k!r}")
        t = self.time_constant_s
        if t is not None and (not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0):
            raise ConfigError(f"robust filter time_constant_s must be a positive number of seconds, got {t!r}")


    def with_estimator(self) -> "RobustFilterSpec":
        """The spec a predictor with an online delay estimate is designed with (``kappa`` = the estimated one)."""
        return replace(self, delay_uncertainty=self.estimated_delay_uncertainty)


def deintegrated_model(model: DiscreteModel, column: str = "u") -> tuple[np.ndarray, np.ndarray]:
    """``(n, a)`` with ``n(w) / a(w) = (1 - w)^2 G(w)`` for the ``e_y`` response to one input (Eq. R1).

    ``column`` is ``"u"`` (``delta_f``) or ``"rho"`` (the curvature).
    """
    b = {"u": model.b_u_d, "rho": model.b_rho_d}[column]
    a_d = model.a_d
    a2 = a_d[:2, :2]
    den = np.array([1.0, -np.trace(a2), np.linalg.det(a2)])
    h = np.zeros(12)
    x = np.array(b, dtype=float)
    for k in range(1, h.size):
        h[k] = x[3]
        x = a_d @ x
    g = h.copy()
    g[1:] -= 2.0 * h[:-1]
    g[2:] += h[:-2]
    full = np.convolve(g, den)[: h.size]
    num = full[:5]
    if np.max(np.abs(full[5:])) > 1e-9 * np.max(np.abs(num)):
        raise ConfigError("the nominal model has no kinematic double integrator; cannot de-integrate it")
    return num, den


class DeintegratedModel:
    """``g = (1 - w)^2 G_n(w) u``: the second difference of the nominal ``e_y``, from stable states only.

    With ``z = [beta, r]`` and ``p = [dpsi_p, e_y]`` the ZOH model is
    ``z' = A2d z + b_z u``, ``p' = C z + J p + b_p u`` with ``J = [[1, 0], [V dt, 1]]``
    (the exact exponential of the kinematics). Differencing the ``e_y`` row twice
    removes ``p`` (``(J - I) p = [0, V dt dpsi_p]`` and ``dpsi_p`` differences to
    ``C_0 z + b_p0 u``):

        g[k] = c_g . z[k-2] + e_1 u[k-2] + e_0 u[k-1],
        c_g = C_1 (A2d - I) + V dt C_0,  e_1 = C_1 b_z + V dt b_p0 - b_p1,  e_0 = b_p1

    (``C_0``, ``C_1`` the ``dpsi_p`` and ``e_y`` rows of ``C``). The states are the
    single-track ones, stable below the critical speed and of the size of ``u``: the
    transfer-function form ``n(w) / a(w)`` would cancel 1 part in 6e4 at 10 m/s.
    Batch-aware; at step ``k`` :meth:`output` is ``g[k]`` (inputs up to ``k - 1``),
    then :meth:`push` takes ``u[k]``.
    """

    def __init__(self, model: DiscreteModel, batch_shape: tuple[int, ...] = ()) -> None:
        a_d, b = model.a_d, model.b_u_d
        self._a2 = np.ascontiguousarray(a_d[:2, :2].T)  # z @ A2d^T
        self._bz = np.array(b[:2])
        c0, c1 = a_d[2, :2], a_d[3, :2]
        vdt = a_d[3, 2]
        self._cg = c1 @ (a_d[:2, :2] - np.eye(2)) + vdt * c0
        self._e1 = float(c1 @ b[:2] + vdt * b[2] - b[3])
        self._e0 = float(b[3])
        self.batch_shape = tuple(batch_shape)
        self.reset()

    def reset(self) -> None:
        self._z = np.zeros(self.batch_shape + (2,))  # z[k-2]
        self._u2 = np.zeros(self.batch_shape)  # u[k-2]
        self._u1 = np.zeros(self.batch_shape)  # u[k-1]

    def output(self) -> np.ndarray:
        return self._z @ self._cg + self._e1 * self._u2 + self._e0 * self._u1

    def push(self, u: np.ndarray | float) -> None:
        self._z = self._z @ self._a2 + self._u2[..., None] * self._bz
        self._u2, self._u1 = self._u1, np.asarray(u, dtype=float)


def matching_numerator(base: np.ndarray, delay_steps: int, n_match: int = MATCH_ORDER) -> np.ndarray:
    """``N(w) = base(w) w^-d mod (w - 1)^n_match`` (Eq. R3), ascending in ``w``, degree ``n_match - 1``."""
    base = np.asarray(base, dtype=float)
    # Taylor coefficients about w = 1: base(1 + v) = sum_j t_j v^j, w^-d = sum_j binom(-d, j) v^j.
    t = np.zeros(n_match)
    for i, c in enumerate(base):
        for j in range(min(i, n_match - 1) + 1):
            t[j] += c * math.comb(i, j)
    s = np.array([(-1) ** j * math.comb(delay_steps + j - 1, j) if delay_steps else float(j == 0)
                  for j in range(n_match)], dtype=float)
    taylor = np.convolve(t, s)[:n_match]
    out = np.zeros(n_match)
    for j, c in enumerate(taylor):
        out[: j + 1] += c * npoly.polypow([-1.0, 1.0], j)
    return out


def _filter_numerator(delay_steps: int, alpha: float, order: int, n_t: np.ndarray) -> tuple[np.ndarray, ...]:
    d_f = npoly.polypow([1.0, -alpha], order)
    base = npoly.polymul(n_t, d_f)
    return d_f, base, matching_numerator(base, delay_steps)


def lag_weights(n_t: np.ndarray, alpha: float, order: int, delay_steps: int, n_match: int = MATCH_ORDER) -> np.ndarray:
    """``T`` with ``N / (1 - alpha)^m = sum_j T_j (1 - w)^j`` (Eq. R3), for :class:`~hil.control.lti.NormalizedLag`.

    In ``v = 1 - w``: ``D_f / (1 - alpha)^m = (1 + beta v)^m`` with ``beta = alpha / (1 - alpha)``,
    ``w^-d = (1 - v)^-d = sum_j C(d + j - 1, j) v^j`` and ``N_T(1 - v)``; ``T`` is their product
    truncated after ``v^(n_match - 1)`` -- sums of products of exact binomials, no cancellation.
    """
    beta = alpha / (1.0 - alpha)
    lag = np.array([math.comb(order, j) * beta**j for j in range(n_match)])
    delay = np.array([float(math.comb(delay_steps + j - 1, j)) if delay_steps else float(j == 0)
                      for j in range(n_match)])
    target = np.zeros(n_match)
    for i, c in enumerate(np.ravel(n_t)):
        for j in range(min(i, n_match - 1) + 1):
            target[j] += c * math.comb(i, j) * (-1) ** j
    return np.convolve(np.convolve(lag, delay)[:n_match], target)[:n_match]


class PredictorDesign(NamedTuple):
    """One delay's robust filter (Eqs. R2-R3).

    ``d_f`` and ``n`` are ``F``'s direct-form denominator and numerator; the
    controllers run the well-conditioned form ``F = (sum_j weights_j (1 - w)^j) H^m / D_T``,
    ``H = (1 - alpha) / (1 - alpha w)``, and the FIR numerators ``p_bar = P~ / (1 - alpha)^m``
    (and ``r_bar = R~ / (1 - alpha)^m``) on ``H^m``-filtered histories.
    """

    alpha: float
    d_f: np.ndarray
    n: np.ndarray
    weights: np.ndarray
    p_bar: np.ndarray
    r_bar: np.ndarray | None


@lru_cache(maxsize=256)
def _design(delay_steps: int, alpha: float, order: int, n_t: tuple, lag_steps: int | None) -> PredictorDesign:
    d_f, base, n = _filter_numerator(delay_steps, alpha, order, np.asarray(n_t))
    scale = (1.0 - alpha) ** order
    p = npoly.polysub(base, np.concatenate([np.zeros(delay_steps), n]))
    p_tilde = poly_divide_exact(p, [1.0, -2.0, 1.0], what="robust filter P / (1 - w)^2")
    r_bar = None
    if lag_steps is not None:  # a second delay through the same filter: only a single zero at w = 1
        r = npoly.polysub(base, np.concatenate([np.zeros(lag_steps), n]))
        r_bar = poly_divide_exact(r, [1.0, -1.0], what="robust filter R / (1 - w)") / scale
    weights = lag_weights(np.asarray(n_t), alpha, order, delay_steps)
    return PredictorDesign(alpha, d_f, n, weights, p_tilde / scale, r_bar)


def predictor_polynomials(
    delay_steps: int,
    time_constant_s: float,
    order: int,
    dt_s: float,
    target: tuple[np.ndarray, np.ndarray] = (np.ones(1), np.ones(1)),
    lag_steps: int | None = None,
) -> PredictorDesign:
    """The :class:`PredictorDesign` of Eqs. (R2)-(R3) for one delay (cached).

    ``P~ = P / (1 - w)^2``. With ``lag_steps = b``, also ``R~ = R / (1 - w)`` for
    ``R = N_T D_f - w^b N`` (the robust CDOB's curvature path, which has only the
    single zero ``R(1) = 0``).
    """
    alpha = math.exp(-dt_s / time_constant_s)
    n_t = tuple(float(v) for v in np.ravel(target[0]))
    return _design(int(delay_steps), alpha, int(order), n_t, None if lag_steps is None else int(lag_steps))


def stacked_polynomials(
    delay_steps: np.ndarray,
    time_constant_s: float,
    order: int,
    dt_s: float,
    target: tuple[np.ndarray, np.ndarray] = (np.ones(1), np.ones(1)),
    lag_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``weights``, ``p_bar`` (and ``r_bar``) of every run's delay, stacked on the last axis, zero-padded."""
    d = np.asarray(delay_steps, dtype=np.int64)
    designs = {int(v): predictor_polynomials(int(v), time_constant_s, order, dt_s, target, lag_steps)
               for v in np.unique(d)}
    width = max(len(p.p_bar) for p in designs.values())
    w_out = np.zeros(d.shape + (MATCH_ORDER,))
    p_out = np.zeros(d.shape + (width,))
    r_out = None if lag_steps is None else np.zeros(d.shape + (max(len(p.r_bar) for p in designs.values()),))
    for v, des in designs.items():
        rows = d == v
        w_out[rows] = des.weights
        p_out[rows, : len(des.p_bar)] = des.p_bar
        if r_out is not None:
            r_out[rows, : len(des.r_bar)] = des.r_bar
    return w_out, p_out, r_out


def robust_time_constant_s(
    *,
    pid: PidController,
    model: DiscreteModel,
    delay_steps: int,
    spec: RobustFilterSpec,
    target: tuple[np.ndarray, np.ndarray] = (np.ones(1), np.ones(1)),
    extra=None,
) -> float:
    """The smallest ``T_f`` meeting Eq. (R5) for ``delta = kappa d`` (s); ``spec.time_constant_s`` if given.

    ``extra(w)``, if given, is added to ``F`` in the factor ``M`` (``1 - Q`` for the robust CDOB).
    """
    if spec.time_constant_s is not None:
        return float(spec.time_constant_s)
    dt = model.dt_s
    omega = np.geomspace(GRID_MIN_RAD_S, math.pi / dt, GRID_POINTS)
    w = np.exp(-1j * omega * dt)
    num, den = deintegrated_model(model)
    g = npoly.polyval(w, num) / (npoly.polyval(w, den) * (1 - w) ** 2)
    loop = pid.frequency_response(omega) * g
    t_n = loop / (1 + loop)
    delta = 2 * np.abs(np.sin(omega * spec.delay_uncertainty * max(delay_steps, 1) * dt / 2))
    add = 0.0 if extra is None else extra(w)

    def index(tf: float) -> float:
        d_f, _, n = _filter_numerator(delay_steps, math.exp(-dt / tf), spec.order, np.asarray(target[0], float))
        f = npoly.polyval(w, n) / (npoly.polyval(w, d_f) * npoly.polyval(w, target[1]))
        return float(np.max(np.abs(t_n * (f + add)) * delta))

    lo, hi = math.log(dt), math.log(MAX_TIME_CONSTANT_S)
    if index(math.exp(hi)) > 1:
        raise ConfigError(f"no robust filter tolerates a delay error of {spec.delay_uncertainty:g} x the delay")
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if index(math.exp(mid)) <= 1 else (mid, hi)
    return math.exp(hi)
