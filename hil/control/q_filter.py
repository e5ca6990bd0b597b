"""The CDOB's unity-gain low-pass Q filter, designed by the Butterworth approach (Eqs. 6-8, Table 2).

The order and cut-off are *computed* from the specification of Table 2 rather
than typed in::

    N >= log((10^(a_s/10) - 1) / (10^(a_p/10) - 1)) / (2 log(w_s / w_p))     (6)
    W_c = w_p / (10^(a_p/10) - 1)^(1 / (2 N))                                (7)
    Q(s) = 1 / ((s/W_c)^2 + 1.4142 s/W_c + 1)           (N = 2)              (8)

The paper evaluates Eq. (7) with the unrounded bound N = 1.5008 of Eq. (6),
which gives W_c = 1001.6 rad/s; with the rounded order N = 2 it would give
1001.2 rad/s (0.04 % lower). :class:`ButterworthSpec` follows the paper by
default (``cutoff_from_unrounded_order=True``).

The filter is discretized by zero-order hold at the controller rate, which keeps
its DC gain exactly 1 (the CDOB's low-frequency cancellation depends on that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.errors import ConfigError

__all__ = ["ButterworthSpec", "QFilter", "TABLE2", "discretize_q"]

#: Largest accepted ``W_c dt`` (rad): the cut-off must lie at or below half the Nyquist frequency.
MAX_CUTOFF_FRACTION_OF_NYQUIST = 0.5


@dataclass(frozen=True)
class ButterworthSpec:
    """Low-pass specification of Table 2.

    Parameters
    ----------
    passband_rad_s, stopband_rad_s
        Passband and stopband edge frequencies w_p, w_s (rad/s).
    passband_atten_db, stopband_atten_db
        Maximum passband attenuation a_p and minimum stopband attenuation a_s (dB).
    cutoff_from_unrounded_order
        Evaluate Eq. (7) with the real-valued bound of Eq. (6), as the paper does.
    """

    passband_rad_s: float = 1000.0
    stopband_rad_s: float = 10000.0
    passband_atten_db: float = 3.0
    stopband_atten_db: float = 30.0
    cutoff_from_unrounded_order: bool = True

    def __post_init__(self) -> None:
        vals = (self.passband_rad_s, self.stopband_rad_s, self.passband_atten_db, self.stopband_atten_db)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vals):
            raise ConfigError(f"Q-filter specification values must be finite and positive, got {vals}")
        if self.stopband_rad_s <= self.passband_rad_s:
            raise ConfigError("Q-filter stopband frequency must exceed the passband frequency")
        if self.stopband_atten_db <= self.passband_atten_db:
            raise ConfigError("Q-filter stopband attenuation must exceed the passband attenuation")

    def order_bound(self) -> float:
        """Right-hand side of Eq. (6): the real-valued lower bound on the order."""
        ratio = (10 ** (self.stopband_atten_db / 10) - 1) / (10 ** (self.passband_atten_db / 10) - 1)
        return math.log10(ratio) / (2 * math.log10(self.stopband_rad_s / self.passband_rad_s))

    def order(self) -> int:
        """Minimum integer order N satisfying Eq. (6)."""
        return max(1, math.ceil(self.order_bound() - 1e-12))

    def cutoff_rad_s(self) -> float:
        """Cut-off frequency W_c of Eq. (7) (rad/s)."""
        n = self.order_bound() if self.cutoff_from_unrounded_order else self.order()
        return self.passband_rad_s / (10 ** (self.passband_atten_db / 10) - 1) ** (1 / (2 * n))

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalized Butterworth ``Q(s)`` of order N at W_c as ``(num, den)`` (Eq. 8 for N = 2)."""
        from scipy import signal

        z, p, k = signal.buttap(self.order())
        wc = self.cutoff_rad_s()
        num, den = signal.zpk2tf(z, p * wc, k * wc ** len(p))
        return np.atleast_1d(num), den


TABLE2 = ButterworthSpec()
"""The specification of the paper's Table 2."""


def discretize_q(spec: ButterworthSpec, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, a)`` of the ZOH discretization of ``spec``'s ``Q(s)`` at ``dt_s``, DC gain exactly 1 (computed live)."""
    from scipy import signal

    num, den = spec.continuous()
    numd, dend, _ = signal.cont2discrete((num, den), dt_s, method="zoh")
    numd = np.ravel(numd)
    b = numd / dend[0]
    a = dend / dend[0]
    order = len(a) - 1
    b = np.concatenate([np.zeros(order + 1 - len(b)), b])
    b = b * (a.sum() / b.sum())  # exact unity DC gain, removing rounding in cont2discrete
    return b, a


def _coefficients(spec: ButterworthSpec, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`discretize_q`, from :mod:`hil.control.design_cache` where it holds this exact case."""
    from hil.control.design_cache import Q_FILTERS, q_filter_key

    cached = Q_FILTERS.get(q_filter_key(spec, dt_s))
    if cached is not None:
        return np.array(cached[0]), np.array(cached[1])
    return discretize_q(spec, dt_s)


class QFilter:
    """Discrete unity-gain low-pass ``Q`` (ZOH of Eq. 8), batch-aware.

    A transposed direct-form-II recursion of order N; its state has shape
    ``batch_shape + (N,)`` so one object filters one run or a batch of runs.

    Parameters
    ----------
    dt_s
        Controller step (s).
    spec
        Butterworth specification (Table 2 by default).
    batch_shape
        Shape of the signals filtered per call (``()`` for one run).
    """

    def __init__(self, dt_s: float, spec: ButterworthSpec = TABLE2, batch_shape: tuple[int, ...] = ()) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"controller step must be a finite positive number of seconds, got {dt_s!r}")
        wc = spec.cutoff_rad_s()
        nyquist = math.pi / dt_s
        if wc > MAX_CUTOFF_FRACTION_OF_NYQUIST * nyquist:
            raise ConfigError(
                f"Q-filter cut-off {wc:.1f} rad/s is not well below the Nyquist frequency {nyquist:.1f} rad/s "
                f"at a {1 / dt_s:g} Hz controller rate (it must be at most {MAX_CUTOFF_FRACTION_OF_NYQUIST:g}x); "
                f"raise the controller rate or lower the filter's passband"
            )
        self.spec = spec
        self.dt_s = float(dt_s)
        self.cutoff_rad_s = wc
        b, a = _coefficients(spec, dt_s)
        self.order = len(a) - 1
        self.b = b
        self.a = a
        self.batch_shape = tuple(batch_shape)
        self.reset()

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        """Set the filter to the steady state of a constant input ``value``."""
        value = np.broadcast_to(np.asarray(value, dtype=float), self.batch_shape)
        # Steady state of transposed DF-II with y = u: z_i = sum_{j > i} (b_j - a_j) u.
        coeff = np.cumsum((self.b[1:] - self.a[1:])[::-1])[::-1]
        # One contiguous array per state (not one strided (..., N) array): cheaper per step.
        self._z = [value * c for c in coeff]

    def update(self, u: np.ndarray | float) -> np.ndarray:
        """Filter one sample per run; returns the output sample(s)."""
        b, a, z = self.b, self.a, self._z
        y = z[0] + b[0] * u if b[0] else z[0] + 0.0  # ZOH of a strictly proper Q has b_0 = 0
        last = self.order - 1
        for i in range(last):
            z[i] = b[i + 1] * u - a[i + 1] * y + z[i + 1]
        z[last] = b[last + 1] * u - a[last + 1] * y
        return y
