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
``P`` then divides by ``(1 - w)^2`` exactly -- the design runs in exact rational
arithmetic (``alpha`` and ``N_T`` are binary floats, hence rationals), so the
zero is exactly triple before the coefficients are rounded once -- and the
predictor is implemented with the quotient: no integrator inside.

Realization. The direct forms of these filters are ill-conditioned:
``D_f(1) = (1 - alpha)^m`` is ~1e-7, so ``y / D_f`` carries states of 1e6 y, and
``n / a`` cancels 1 part in 6e4. The controllers run instead the de-integrated
model on the stable single-track states (:class:`DeintegratedModel`), ``1 / D_f``
as unity-gain lags (:class:`~hil.control.lti.NormalizedLag`) and ``N / D_f`` as
weights of ``(1 - w)^j`` on those (:func:`lag_weights`), all exact for the same
transfer functions. (Designed in floating point, ``P~`` and the weights disagree
by 1e-12 relative and the nominal cancellation in ``S`` by 7e-13 m; exact: 3e-14 m.)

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
from fractions import Fraction
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.polynomial import polynomial as npoly

from hil.control.pid import PidController
from hil.errors import ConfigError
from hil.model import DiscreteModel

__all__ = [
    "RobustFilterSpec",
    "deintegrated_model",
    "DeintegratedModel",
    "DeintegratedCoefficients",
    "PredictorCoefficients",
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
        lies within -22 %/+8 % of its midhinge (0.109-0.150 s around 0.139 s).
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


class DeintegratedCoefficients(NamedTuple):
    """What :class:`DeintegratedModel` multiplies: ``g = z . c_g + e_1 u[k-2] + e_0 u[k-1]``, ``z' = z @ a2_t + u[k-2] b_z``."""

    a2_t: np.ndarray  # A2d^T (2 x 2)
    b_z: np.ndarray
    c_g: np.ndarray
    e_1: float
    e_0: float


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
        if np.max(np.abs(np.linalg.eigvals(a_d[:2, :2]))) >= 1.0:
            c = model.continuous
            raise ConfigError(f"the single-track model is unstable at {c.speed_mps:g} m/s (critical speed "
                              f"{c.params.critical_speed_mps():.2f} m/s): the predictor controllers need a stable "
                              "de-integrated model")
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

    @property
    def coefficients(self) -> DeintegratedCoefficients:
        """The coefficients :meth:`output` and :meth:`push` use (copies)."""
        return DeintegratedCoefficients(self._a2.copy(), self._bz.copy(), self._cg.copy(), self._e1, self._e0)

    def output(self) -> np.ndarray:
        return self._z @ self._cg + self._e1 * self._u2 + self._e0 * self._u1

    def push(self, u: np.ndarray | float) -> None:
        self._z = self._z @ self._a2 + self._u2[..., None] * self._bz
        self._u2, self._u1 = self._u1, np.asarray(u, dtype=float)


class PredictorCoefficients:
    """Read-only views of the delay-dependent coefficients a predictor (``fsp_pid``, ``rcdob_pid``) applies.

    For another implementation of the same step (the compiled simulator kernel,
    :mod:`hil.sim.kernel_pack`): the weights ``T`` of ``F`` on the normalized lags and the
    FIR numerator ``p_bar`` of each run's current delay, as :meth:`set_delay_steps` set them.
    """

    @property
    def weights(self) -> np.ndarray:
        """``T_0, T_1, T_2`` (:func:`lag_weights`) of each run's delay, shape ``batch_shape + (3,)``."""
        return np.stack((self._w0, self._w1, self._w2), axis=-1)

    @property
    def p_bar(self) -> np.ndarray:
        """``p_bar = P~ / (1 - alpha)^m`` of each run's delay, ``batch_shape + (taps,)``, zero-padded (a copy)."""
        return self._p.copy()


def _fractions(coeffs) -> list[Fraction]:
    return [Fraction(float(c)) for c in np.ravel(coeffs)]


def _taylor_at_1(base: list[Fraction], delay_steps: int, n_match: int) -> list[Fraction]:
    """``t_j`` with ``base(w) w^-d = sum_j t_j (w - 1)^j + O((w - 1)^n_match)``, exactly."""
    t = [sum(c * math.comb(i, j) for i, c in enumerate(base) if i >= j) for j in range(n_match)]
    s = [Fraction((-1) ** j * math.comb(delay_steps + j - 1, j)) if delay_steps else Fraction(int(j == 0))
         for j in range(n_match)]
    return [sum(t[i] * s[j - i] for i in range(j + 1)) for j in range(n_match)]


def _in_w(taylor: list[Fraction]) -> list[Fraction]:
    """``sum_j t_j (w - 1)^j`` as coefficients ascending in ``w``."""
    out = [Fraction(0)] * len(taylor)
    for j, t in enumerate(taylor):
        for i in range(j + 1):
            out[i] += t * math.comb(j, i) * (-1) ** (j - i)
    return out


def _exact_filter(delay_steps: int, alpha: float, order: int, n_t) -> tuple[list[Fraction], ...]:
    """``D_f``, ``base = N_T D_f`` and the Taylor coefficients of Eq. (R3), in exact rational arithmetic.

    ``alpha`` and ``N_T`` are binary floats, hence exact rationals: the design has no rounding
    until its coefficients are returned as floats (the direct forms are ill-conditioned:
    ``D_f(1) = (1 - alpha)^m`` ~ 1e-7 is the difference of coefficients ~1).
    """
    a = Fraction(alpha)
    d_f = [math.comb(order, j) * (-a) ** j for j in range(order + 1)]
    n_t = _fractions(n_t)
    base = [Fraction(0)] * (len(n_t) + order)
    for i, x in enumerate(n_t):
        for j, y in enumerate(d_f):
            base[i + j] += x * y
    return d_f, base, _taylor_at_1(base, delay_steps, MATCH_ORDER)


def matching_numerator(base: np.ndarray, delay_steps: int, n_match: int = MATCH_ORDER) -> np.ndarray:
    """``N(w) = base(w) w^-d mod (w - 1)^n_match`` (Eq. R3), ascending in ``w``, degree ``n_match - 1``."""
    return np.array([float(c) for c in _in_w(_taylor_at_1(_fractions(base), delay_steps, n_match))])


def _filter_numerator(delay_steps: int, alpha: float, order: int, n_t: np.ndarray) -> tuple[np.ndarray, ...]:
    d_f, base, taylor = _exact_filter(delay_steps, alpha, order, n_t)
    return tuple(np.array([float(c) for c in x]) for x in (d_f, base, _in_w(taylor)))


def lag_weights(n_t: np.ndarray, alpha: float, order: int, delay_steps: int) -> np.ndarray:
    """``T`` with ``N / (1 - alpha)^m = sum_j T_j (1 - w)^j`` (Eq. R3), for :class:`~hil.control.lti.NormalizedLag`.

    ``T_j = (-1)^j t_j / (1 - alpha)^m`` from the exact Taylor coefficients ``t_j``.
    """
    _, _, taylor = _exact_filter(delay_steps, alpha, order, n_t)
    scale = (1 - Fraction(alpha)) ** order
    return np.array([float((-1) ** j * t / scale) for j, t in enumerate(taylor)])


class PredictorDesign(NamedTuple):
    """One delay's robust filter (Eqs. R2-R3).

    ``d_f`` and ``n`` are ``F``'s direct-form denominator and numerator (for the
    frequency-domain rule: evaluated near ``w = 1`` they lose digits, ``D_f(1) =
    (1 - alpha)^m`` ~ 1e-7); the controllers run the well-conditioned form
    ``F = (sum_j weights_j (1 - w)^j) H^m / D_T``, ``H = (1 - alpha) / (1 - alpha w)``,
    and the FIR numerator ``p_bar = P~ / (1 - alpha)^m`` on an ``H^m``-filtered history.
    """

    alpha: float
    d_f: np.ndarray
    n: np.ndarray
    weights: np.ndarray
    p_bar: np.ndarray


@lru_cache(maxsize=256)
def _design(delay_steps: int, alpha: float, order: int, n_t: tuple) -> PredictorDesign:
    d_f, base, taylor = _exact_filter(delay_steps, alpha, order, n_t)
    n = _in_w(taylor)
    p = base + [Fraction(0)] * max(0, delay_steps + len(n) - len(base))
    for i, c in enumerate(n):
        p[delay_steps + i] -= c
    for _ in range(2):  # P / (1 - w), twice: running sums; the triple zero leaves no remainder
        acc, q = Fraction(0), []
        for c in p[:-1]:
            acc += c
            q.append(acc)
        if acc + p[-1] != 0:
            raise ArithmeticError("robust filter: P has no double zero at w = 1")
        p = q
    scale = (1 - Fraction(alpha)) ** order
    weights = np.array([float((-1) ** j * t / scale) for j, t in enumerate(taylor)])
    return PredictorDesign(alpha, np.array([float(c) for c in d_f]), np.array([float(c) for c in n]), weights,
                           np.array([float(c / scale) for c in p]))


def predictor_polynomials(
    delay_steps: int,
    time_constant_s: float,
    order: int,
    dt_s: float,
    target: tuple[np.ndarray, np.ndarray] = (np.ones(1), np.ones(1)),
) -> PredictorDesign:
    """The :class:`PredictorDesign` of Eqs. (R2)-(R3) for one delay (cached); ``P~ = P / (1 - w)^2``."""
    alpha = math.exp(-dt_s / time_constant_s)
    n_t = tuple(float(v) for v in np.ravel(target[0]))
    return _design(int(delay_steps), alpha, int(order), n_t)


def stacked_polynomials(
    delay_steps: np.ndarray,
    time_constant_s: float,
    order: int,
    dt_s: float,
    target: tuple[np.ndarray, np.ndarray] = (np.ones(1), np.ones(1)),
) -> tuple[np.ndarray, np.ndarray]:
    """``weights`` and ``p_bar`` of every run's delay, stacked on the last axis (``p_bar`` zero-padded)."""
    d = np.asarray(delay_steps, dtype=np.int64)
    designs = {int(v): predictor_polynomials(int(v), time_constant_s, order, dt_s, target) for v in np.unique(d)}
    width = max(len(p.p_bar) for p in designs.values())
    w_out = np.zeros(d.shape + (MATCH_ORDER,))
    p_out = np.zeros(d.shape + (width,))
    for v, des in designs.items():
        rows = d == v
        w_out[rows] = des.weights
        p_out[rows, : len(des.p_bar)] = des.p_bar
    return w_out, p_out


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
