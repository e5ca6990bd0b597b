"""Online estimate of the loop delay from measured round trips (no clock, no bus).

What it is fed. The predictor controllers need the round trip ``D`` in
controller steps such that the measurement used at step ``k`` reflects the
commands up to ``u[k - 1 - D]`` (``D = 0`` without delay: the ZOH alone):
``D_k = k - 1 - j`` when the ECU, at its step ``k``, uses a state whose
command in force it computed at its step ``j``. In the simulator
(:func:`hil.sim.closed_loop.simulate`) that is ``D_k = b_k + f_(k - b_k - 1)``
with ``b_k`` the plant->ECU delay of the measurement and ``f_m`` the ECU->plant
delay of the command in force at plant step ``m``. On the rig the plant's
``TRACKING_AUX.CMD_AGE`` is the applied command's own round trip
``f + b_cmd`` (``b_cmd``: the age of the e_y it was computed from), so
``D_k = CMD_AGE + b_k - b_cmd``: ``CMD_AGE`` itself while the plant->ECU delay
is constant. Before the first echo there is no sample (pass a negative value).

The statistic. The midhinge of the last ``window_steps`` samples,
``(Q1 + Q3) / 2`` rounded half up, with ``Q1``, ``Q3`` the order statistics
``x_(ceil(n/4))``, ``x_(ceil(3n/4))`` of the ``n`` samples in the window: it
ignores up to a quarter of outliers on each side (a burst of late frames, a
lost echo), is exact for a constant delay, and gives the centre of a delay that
switches between two values (0.08 <-> 0.12 s: 0.1 s) where a median would jump
between them. It is recomputed every ``update_every_steps`` once
``min_samples`` samples are in, and the estimate moves only when it differs
from the current one by at least ``hysteresis_steps`` (a redesign of the
predictor is then seamless, see :mod:`hil.control.fsp`, but pointless for one
step of jitter).

Bounds. Samples outside ``[0, max_steps]`` are not counted (a forged or
wrapped counter cannot move the estimate) but are tallied in
:attr:`DelayEstimator.rejected`; the estimate lies in ``[0, max_steps]``;
memory is ``window_steps`` integers per run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.errors import ConfigError

__all__ = ["DelayEstimatorSpec", "DelayEstimator"]


@dataclass(frozen=True)
class DelayEstimatorSpec:
    """Parameters of :class:`DelayEstimator` (all in controller steps).

    Defaults at 1 kHz: a 1 s window, an update every 0.1 s, the first estimate after
    50 ms of samples, delays up to 0.5 s, and a 2 ms dead band.
    """

    window_steps: int = 1000
    update_every_steps: int = 100
    min_samples: int = 50
    max_steps: int = 500
    hysteresis_steps: int = 2

    def __post_init__(self) -> None:
        for name in ("window_steps", "update_every_steps", "min_samples", "max_steps", "hysteresis_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "hysteresis_steps" else 1):
                raise ConfigError(f"delay estimator {name} must be a positive integer, got {v!r}")
        if self.min_samples > self.window_steps:
            raise ConfigError("delay estimator min_samples must not exceed window_steps")


class DelayEstimator:
    """Midhinge of a sliding window of round-trip delays, one per run (batch-aware).

    Parameters
    ----------
    spec
        Window, update rate, bounds.
    initial_steps
        The configured delay: the estimate until the first update (scalar or per run).
    batch_shape
        ``()`` or ``(B,)``.
    """

    def __init__(self, spec: DelayEstimatorSpec, initial_steps: int | np.ndarray, batch_shape: tuple[int, ...] = ()):
        self.spec = spec
        self.batch_shape = tuple(batch_shape)
        init = np.broadcast_to(np.asarray(initial_steps, dtype=np.int64), self.batch_shape)
        if np.any(init < 0) or np.any(init > spec.max_steps):
            raise ConfigError(f"configured delay {initial_steps!r} steps lies outside the estimator's "
                              f"bound [0, {spec.max_steps}]")
        self.initial = init.copy()
        self.reset()

    def reset(self) -> None:
        self.estimate = self.initial.copy()
        self.rejected = np.zeros(self.batch_shape, dtype=np.int64)
        self._ring = np.full(self.batch_shape + (self.spec.window_steps,), -1, dtype=np.int64)
        self._k = 0

    @property
    def samples(self) -> np.ndarray:
        """Samples in the window per run."""
        return np.count_nonzero(self._ring >= 0, axis=-1)

    def observe(self, steps: np.ndarray | int) -> bool:
        """Add one measured round trip per run (negative: none this step); True if the estimate changed."""
        s = np.asarray(steps, dtype=np.int64)
        high = s > self.spec.max_steps
        if np.any(high):
            self.rejected = self.rejected + high
            s = np.where(high, -1, s)
        self._ring[..., self._k % self.spec.window_steps] = s
        self._k += 1
        if self._k % self.spec.update_every_steps:
            return False
        return self._update()

    def _update(self) -> bool:
        ring = self._ring.reshape(-1, self.spec.window_steps)
        ordered = np.sort(np.maximum(ring, -1), axis=1)  # the negatives (no sample) first
        n = np.count_nonzero(ordered >= 0, axis=1)
        ready = n >= self.spec.min_samples
        if not ready.any():
            return False
        first = self.spec.window_steps - n  # index of the smallest sample
        rows = np.arange(ring.shape[0])
        q1 = ordered[rows, np.minimum(first + (n + 3) // 4 - 1, self.spec.window_steps - 1)]
        q3 = ordered[rows, np.minimum(first + (3 * n + 3) // 4 - 1, self.spec.window_steps - 1)]
        mid = (q1 + q3 + 1) // 2
        cur = self.estimate.reshape(-1)
        move = ready & (np.abs(mid - cur) >= max(self.spec.hysteresis_steps, 1))
        if not move.any():
            return False
        self.estimate = np.where(move, mid, cur).reshape(self.batch_shape)
        return True
