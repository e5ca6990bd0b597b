"""PID path-tracking controller of Eq. (9), as implemented on the ECU.

``C(s) = k_p + k_i / s + k_d s`` acts on the error ``e = 0 - y`` where ``y`` is
the feedback signal (the measured ``e_y`` for PID alone, the CDOB's delay-free
estimate otherwise), so ``delta_f = -C(s) y``. Implementation details the
design (Section 2.3.3) leaves open:

* the derivative is low-pass filtered, ``k_d s / (s / w_f + 1)``, discretized by
  backward Euler (its pole maps to ``z = 1 / (1 + w_f dt)``, always stable);
* the integral is backward Euler, with conditional-integration anti-windup: it is
  frozen while the output is limited and the error pushes further into the limit;
* the command is rate- and then angle-limited (:class:`~hil.control.limits.SteeringLimits`).
"""

from __future__ import annotations

import math

import numpy as np

from hil.control.base import LateralController
from hil.control.limits import SteeringLimits
from hil.errors import ConfigError

__all__ = ["PidController"]


class PidController(LateralController):
    """Discrete PID with filtered derivative, anti-windup and steering limits.

    Parameters
    ----------
    kp, ki, kd
        Gains in rad/m, rad/(m s) and rad s/m; scalars or arrays broadcastable to ``batch_shape``.
    dt_s
        Controller step (s).
    limits
        Steering angle and rate limits.
    derivative_filter_rad_s
        Derivative low-pass corner w_f (rad/s); ``inf`` for a pure backward difference.
    batch_shape
        Shape of one step's signals (``()`` for one run).
    """

    name = "pid"

    def __init__(
        self,
        *,
        kp: float | np.ndarray,
        ki: float | np.ndarray,
        kd: float | np.ndarray,
        dt_s: float,
        limits: SteeringLimits = SteeringLimits(),
        derivative_filter_rad_s: float = 1000.0,
        batch_shape: tuple[int, ...] = (),
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"controller step must be a finite positive number of seconds, got {dt_s!r}")
        if not derivative_filter_rad_s > 0:
            raise ConfigError(f"derivative filter corner must be positive, got {derivative_filter_rad_s!r}")
        self.dt_s = float(dt_s)
        self.limits = limits
        self.batch_shape = tuple(batch_shape)
        self.derivative_filter_rad_s = float(derivative_filter_rad_s)
        tau = 0.0 if math.isinf(derivative_filter_rad_s) else 1.0 / derivative_filter_rad_s
        self._d_pole = tau / (tau + self.dt_s)
        self._d_gain = 1.0 / (tau + self.dt_s)
        self.set_gains(kp=kp, ki=ki, kd=kd)
        self.reset()

    def set_gains(self, *, kp: float | np.ndarray, ki: float | np.ndarray, kd: float | np.ndarray) -> None:
        """Change the gains (speed scheduling); the integrator state is kept."""
        for name, g in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not np.all(np.isfinite(g)) or np.any(np.asarray(g) < 0):
                raise ConfigError(f"PID gain {name} must be finite and non-negative, got {g!r}")
        self.kp = np.broadcast_to(np.asarray(kp, dtype=float), self.batch_shape)
        self.ki = np.broadcast_to(np.asarray(ki, dtype=float), self.batch_shape)
        self.kd = np.broadcast_to(np.asarray(kd, dtype=float), self.batch_shape)
        self._ki_dt = self.ki * self.dt_s
        self._kd_gain = self.kd * self._d_gain

    @property
    def ki_dt(self) -> np.ndarray:
        """``k_i dt``: the backward-Euler integral's gain per step (rad/m)."""
        return self._ki_dt

    @property
    def kd_gain(self) -> np.ndarray:
        """``k_d / (tau + dt)``: the filtered derivative's gain on the error's increment (rad/m)."""
        return self._kd_gain

    @property
    def d_pole(self) -> float:
        """``tau / (tau + dt)``: the derivative filter's discrete pole."""
        return self._d_pole

    def frequency_response(self, omega_rad_s: np.ndarray) -> np.ndarray:
        """Frequency response ``u / e`` of the linear part (no limits), one gain set.

        ``C(w) = k_p + k_i dt / (1 - w) + k_d / (tau + dt) (1 - w) / (1 - p w)``,
        ``w = e^{-j omega dt}``: the backward-Euler integral and filtered derivative of
        :meth:`update`. Batched gains must be equal across the batch.
        """
        gains = []
        for name, g in (("kp", self.kp), ("ki", self.ki), ("kd", self.kd)):
            flat = np.ravel(g)
            if flat.size and np.any(flat != flat[0]):
                raise ConfigError(f"frequency_response needs one PID {name} for the whole batch")
            gains.append(float(flat[0]) if flat.size else 0.0)
        kp, ki, kd = gains
        w = np.exp(-1j * np.asarray(omega_rad_s, dtype=float) * self.dt_s)
        return kp + ki * self.dt_s / (1 - w) + kd * self._d_gain * (1 - w) / (1 - self._d_pole * w)

    def reset(self) -> None:
        self.integral = np.zeros(self.batch_shape)
        self.derivative = np.zeros(self.batch_shape)
        self.output = np.zeros(self.batch_shape)
        self._e_prev: np.ndarray | None = None

    def update(self, e_y_m: np.ndarray | float, rho_ref_1pm: np.ndarray | float = 0.0) -> np.ndarray:
        """One step on the feedback ``e_y_m`` (m); ``rho_ref_1pm`` is not used by PID alone."""
        e = -np.asarray(e_y_m, dtype=float)
        e_prev = e if self._e_prev is None else self._e_prev
        self.derivative = self._d_pole * self.derivative + self._kd_gain * (e - e_prev)
        integral = self.integral + self._ki_dt * e
        raw = self.kp * e + integral + self.derivative
        out = self.limits.apply(raw, self.output, self.dt_s)
        # Conditional integration: keep the new integral unless the limit clipped the
        # output and the error drives it further into the limit ((raw - out) e > 0
        # implies raw != out).
        windup = (raw - out) * e > 0
        if np.ndim(integral):
            np.copyto(integral, self.integral, where=windup)  # in place: cheaper than np.where per step
        elif windup:
            integral = self.integral
        self.integral = integral
        self.output = out
        self._e_prev = e
        return out
