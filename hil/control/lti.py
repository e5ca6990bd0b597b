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
from numpy.polynomial import polynomial as npoly

__all__ = ["AllPole", "History", "poly_divide_exact"]


def poly_divide_exact(num: Sequence[float], den: Sequence[float], *, what: str) -> np.ndarray:
    """``num / den`` for polynomials (ascending) known to divide exactly; returns the quotient.

    The remainder, which is rounding only when ``den`` divides ``num``, is dropped; a
    remainder larger than ``1e-9`` of ``num``'s largest coefficient means the
    division was not exact and raises ``ValueError`` naming ``what``.
    """
    quot, rem = npoly.polydiv(np.asarray(num, dtype=float), np.asarray(den, dtype=float))
    scale = float(np.max(np.abs(num))) or 1.0
    if np.max(np.abs(rem)) > 1e-9 * scale:
        raise ValueError(f"{what}: division is not exact (remainder {np.max(np.abs(rem)):.3g})")
    return quot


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
        window = self.window(n)
        return window @ b if b.ndim == 1 else np.einsum("...i,...i->...", window, b)
