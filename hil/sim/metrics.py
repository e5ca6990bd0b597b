"""Per-run tracking and steering metrics (the columns of ``results.csv``) and the run's verdict.

The verdict (:func:`verdict`) is decided on the end of the run -- the straight
run-out, where a stable loop has nothing left to do but decay:

``unstable``
    a non-finite sample, ``|e_y|`` beyond the divergence bound anywhere (the runs
    that lose stability leave the path by metres), or, over the last
    ``window_s``, an envelope that grows (second half over first half,
    ``ratio > GROWTH_RATIO``) or a drift that hardly shrinks (no oscillation,
    ``ratio >= DRIFT_RATIO``: a ramp has ratio 1);
``limit_cycle``
    an oscillation (at least :data:`MIN_EXTREMA` extrema in the window) whose
    amplitude neither decays nor grows: ``DECAY_RATIO <= ratio <= GROWTH_RATIO``;
``stable``
    otherwise: the envelope is below :data:`FLOOR_M` (rounding, quantization),
    shrinks (``ratio < DECAY_RATIO``), or the end converges without oscillating
    (``ratio < DRIFT_RATIO``: a time constant under 9.5 s).

The envelope of each half is its peak-to-peak ``e_y`` (an oscillation about a
constant offset counts as an oscillation, a settled offset as settled; the
offset is reported as ``e_y_end_m``). With halves of 1 s, ``DECAY_RATIO = 0.5``
calls a response stable when it shrinks by half within a second (a dominant
time constant under 1.44 s; the PID's design region Re s <= -2.5 rad/s shrinks
by e^-2.5 = 0.08). A rate-limited limit cycle (PID past its delay margin, a
2.3 mm cycle of ~75 ms period on the double lane change at 0.01 s on both
paths) keeps its amplitude: ratio ~ 1, dozens of extrema. The window bounds
what can be told apart: an oscillation slower than ~1 Hz shows fewer than
:data:`MIN_EXTREMA` extrema and is judged as a drift or a convergence, and an
envelope changing by less than a factor 2 per second (``|growth rate| < 0.69 /s``)
as a limit cycle.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["RunMetrics", "run_metrics", "verdict", "METRIC_COLUMNS", "VERDICTS"]

VERDICTS = ("stable", "limit_cycle", "unstable")
#: Run-out window the verdict looks at (s), split in two halves.
WINDOW_S = 2.0
#: Second-half over first-half envelope below which the response is decaying.
DECAY_RATIO = 0.5
#: ... and above which it is growing.
GROWTH_RATIO = 2.0
#: A non-oscillating end whose envelope shrinks by less than this per half is a drift.
DRIFT_RATIO = 0.9
#: Extrema in the window that make a non-decaying response an oscillation.
MIN_EXTREMA = 4
#: Peak-to-peak envelope (m) below which the end of a run counts as settled.
FLOOR_M = 1e-5

METRIC_COLUMNS = ("max_abs_ey_m", "rms_ey_m", "e_y_end_m", "max_abs_steer_rad", "max_steer_rate_rad_s",
                  "verdict", "stable")


@dataclass(frozen=True)
class RunMetrics:
    """Summary of one run; ``stable`` is ``verdict == "stable"``."""

    max_abs_ey_m: float
    rms_ey_m: float
    e_y_end_m: float
    max_abs_steer_rad: float
    max_steer_rate_rad_s: float
    verdict: str

    @property
    def stable(self) -> bool:
        return self.verdict == "stable"

    def as_dict(self) -> dict:
        return asdict(self) | {"stable": self.stable}


def _extrema(x: np.ndarray) -> int:
    """Number of strict local extrema (sign changes of the first difference, flat steps skipped)."""
    d = np.diff(x)
    s = np.sign(d[d != 0])
    return int(np.count_nonzero(s[1:] != s[:-1]))


def verdict(e_y_m: np.ndarray, dt_s: float, *, divergence_bound_m: float, window_s: float = WINDOW_S) -> str:
    """``stable``, ``limit_cycle`` or ``unstable`` for one run's ``e_y`` (see the module docstring)."""
    e = np.asarray(e_y_m, dtype=float)
    if e.size == 0:
        return "stable"
    if not np.all(np.isfinite(e)) or np.max(np.abs(e)) > divergence_bound_m:
        return "unstable"
    n = max(2, min(e.size, round(window_s / dt_s)))
    tail = e[-n:]
    first, second = tail[: n // 2], tail[n // 2:]
    a1, a2 = float(np.ptp(first)), float(np.ptp(second))
    if a2 <= FLOOR_M:
        return "stable"
    ratio = a2 / a1 if a1 > 0 else np.inf
    if ratio < DECAY_RATIO:
        return "stable"
    if ratio > GROWTH_RATIO:
        return "unstable"
    if _extrema(tail) >= MIN_EXTREMA:
        return "limit_cycle"
    return "stable" if ratio < DRIFT_RATIO else "unstable"


def run_metrics(e_y_m: np.ndarray, steer_rad: np.ndarray, dt_s: float, *, divergence_bound_m: float,
                window_s: float = WINDOW_S) -> RunMetrics:
    """Metrics of one run's ``e_y`` (m) and steering command (rad) sampled every ``dt_s``."""
    max_ey = float(np.max(np.abs(e_y_m))) if e_y_m.size else 0.0
    rms = float(np.sqrt(np.mean(np.square(e_y_m)))) if e_y_m.size else 0.0
    max_u = float(np.max(np.abs(steer_rad))) if steer_rad.size else 0.0
    rate = float(np.max(np.abs(np.diff(steer_rad))) / dt_s) if steer_rad.size > 1 else 0.0
    v = verdict(e_y_m, dt_s, divergence_bound_m=divergence_bound_m, window_s=window_s)
    if not np.all(np.isfinite(steer_rad)):
        v = "unstable"
    return RunMetrics(
        max_abs_ey_m=max_ey,
        rms_ey_m=rms,
        e_y_end_m=float(e_y_m[-1]) if e_y_m.size else 0.0,
        max_abs_steer_rad=max_u,
        max_steer_rate_rad_s=rate,
        verdict=v,
    )
