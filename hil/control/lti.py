"""Batch-aware discrete-time building blocks of the predictor controllers.

Polynomials are in the delay operator ``w = z^-1`` with coefficients in
*ascending* powers (``c[0] + c[1] w + c[2] w^2 + ...``, numpy.polynomial's
convention), so a transfer function ``b(w) / a(w)`` reads as the difference
equation ``sum_i a_i y[k-i] = sum_i b_i x[k-i]``.

Two blocks, each with its arithmetic spelled out so that another
implementation (the compiled simulation kernel) can repeat it operation for
operation:

* :class:`AllPole` -- ``q = x / a(w)`` with ``a[0] = 1``, direct form:
  ``q[k] = x[k] - a[1] q[k-1] - a[2] q[k-2] - ...`` (subtractions left to
  right). Its state depends on ``a`` only, so a numerator applied afterwards
  can change between steps without a transient: the output is then exactly
  what a filter designed with the new numerator would have given had it run
  from the start (the property the online delay estimate relies on).
* :class:`History` -- the last ``length`` samples of a signal and their dot
  product with a numerator, ``y[k] = sum_i b_i q[k-i]`` (numpy's ``matmul`` /
  ``einsum`` over the last axis; any summation order agrees to rounding, which
  the tests bound against ``scipy.signal.lfilter``).

``b(w) / a(w) x`` is then ``History.dot(b)`` after pushing ``AllPole(a)``'s output.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["AllPole", "History", "NormalizedLag"]


class AllPole:
    """``q = x / a(w)``, ``a[0] = 1``, one run or a batch (``a`` shared by every run).

    ``q[k] = x[k] - sum_(i >= 1) a_i q[k-i]``, the sum by :meth:`History.dot`.

    Parameters
    ----------
    a
        Denominator coefficients, ascending in ``w``, ``a[0] == 1``.
    batch_shape
        Shape of one sample.
    """

    def __init__(self, a: Sequence[float], batch_shape: tuple[int, ...] = ()) -> None:
        a = np.asarray(a, dtype=float)
        if a.ndim != 1 or a.size < 1 or a[0] != 1.0:
            raise ValueError(f"all-pole denominator must be 1-D with a[0] = 1, got {a!r}")
        self.a = a
        self.batch_shape = tuple(batch_shape)
        self._tail = np.ascontiguousarray(a[1:])
        self._past = History(max(1, a.size - 1), self.batch_shape)

    def reset(self) -> None:
        self._past.reset()

    def update(self, x: np.ndarray | float) -> np.ndarray:
        q = np.asarray(x, dtype=float) - self._past.dot(self._tail) if self._tail.size else np.asarray(x, float)
        self._past.push(q)
        return q


class History:
    """The last ``length`` samples of a signal (newest first in :meth:`window`), batch-aware.

    A doubled ring buffer: each sample is written twice, so the newest ``n`` samples are
    always one contiguous slice.

    Parameters
    ----------
    length
        Samples kept (the longest numerator :meth:`dot` accepts).
    batch_shape
        Shape of one sample.
    """

    def __init__(self, length: int, batch_shape: tuple[int, ...] = ()) -> None:
        if length < 1:
            raise ValueError(f"history length must be at least 1, got {length}")
        self.length = int(length)
        self.batch_shape = tuple(batch_shape)
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros(self.batch_shape + (2 * self.length,))
        self._p = 0  # the newest sample sits at _p and _p + length

    def push(self, x: np.ndarray | float) -> None:
        p = self._p = (self._p - 1) % self.length
        self._buf[..., p] = x
        self._buf[..., p + self.length] = x

    def window(self, n: int) -> np.ndarray:
        """The newest ``n`` samples, newest first: ``[q[k], q[k-1], ..., q[k-n+1]]``."""
        return self._buf[..., self._p:self._p + n]

    def dot(self, b: np.ndarray) -> np.ndarray:
        """``sum_i b[..., i] q[k-i]`` for a numerator of shape ``(n,)`` or ``batch_shape + (n,)``."""
        n = b.shape[-1]
        if n > self.length:
            raise ValueError(f"numerator of {n} taps exceeds the history of {self.length}")
        # einsum for one run and a batch alike: the same sum of products in the same order, so the
        # ECU's scalar controller and the simulator's batched one agree bit for bit (``@`` would
        # take BLAS's blocked dot for one run only).
        return np.einsum("...i,...i->...", self.window(n), b)


class NormalizedLag:
    """``H^m x`` with ``H = (1 - alpha) / (1 - alpha w)`` and its first two differences, well-conditioned.

    ``m`` cascaded first-order lags of unity DC gain, each updated in increment form
    ``s_j[k] = s_j[k-1] + (1 - alpha) (s_(j-1)[k] - s_j[k-1])`` (``s_0 = x``), so every
    state has the magnitude of ``x``. The differences of the last one are formed
    from the increments, never by subtracting nearly equal states:

        D1[k] = (1 - w) s_m = (1 - alpha) (s_(m-1)[k] - s_m[k-1])
        D2[k] = (1 - w)^2 s_m = (1 - alpha) (D1_(m-1)[k] - D1[k-1])

    with ``D1_(m-1) = (1 - alpha) (s_(m-2)[k] - s_(m-1)[k-1])``. A weighted sum
    ``T0 s_m + T1 D1 + T2 D2`` is then the filter ``(T0 + T1 (1 - w) + T2 (1 - w)^2) H^m``
    with an error of a few ulps of ``x`` where the direct form ``N(w) / (1 - alpha w)^m``
    would carry states of ``x / (1 - alpha)^m``.
    """

    def __init__(self, alpha: float, order: int, batch_shape: tuple[int, ...] = ()) -> None:
        if not 0 <= alpha < 1 or order < 2:
            raise ValueError(f"normalized lag needs 0 <= alpha < 1 and order >= 2, got {alpha!r}, {order!r}")
        self.alpha, self.order = float(alpha), int(order)
        self.gain = 1.0 - self.alpha
        self.batch_shape = tuple(batch_shape)
        self.reset()

    def reset(self) -> None:
        self._s = [np.zeros(self.batch_shape) for _ in range(self.order)]  # s_1 .. s_m at k-1
        self._d1 = np.zeros(self.batch_shape)  # D1[k-1]

    def update(self, x: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(s_m, D1, D2)`` at this step."""
        g, s = self.gain, self._s
        prev = np.asarray(x, dtype=float)
        inc = None
        for j in range(self.order):
            inc_prev = inc
            inc = g * (prev - s[j])
            s[j] = s[j] + inc
            prev = s[j]
        d2 = g * (inc_prev - self._d1)
        self._d1 = inc
        return prev, inc, d2
