"""Speed-scheduled PID gains (Section 2.3.3: the tunable set is ``(V, k_p, k_i, k_d)``).

The parameter-space design (:mod:`hil.control.param_space`) is run at each
scheduling speed; between the nodes the gains are interpolated linearly and
clamped at the ends, like openpilot's ``interp`` tables. The table is data: it
round-trips through a plain dict (a TOML table).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from hil.control.d_region import DesignSpec, PidGains
from hil.errors import ConfigError
from hil.model import TABLE1, PathTrackingModel, VehicleParams

__all__ = ["PidGains", "GainSchedule", "design_schedule", "default_schedule"]

_KEYS = ("speeds_mps", "kp", "ki", "kd", "sigma_scale")


def _floats(name: str, values: Sequence[float] | np.ndarray) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in np.atleast_1d(np.asarray(values, dtype=float)))
    except (TypeError, ValueError):
        raise ConfigError(f"gain schedule {name} must be a list of numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"gain schedule {name} must be finite, got {list(out)}")
    return out


@dataclass(frozen=True)
class GainSchedule:
    """Gain table over speed, interpolated by :meth:`gains_at`.

    Attributes
    ----------
    speeds_mps : scheduling speeds V (m/s), strictly increasing.
    kp : k_p at each speed (rad/m).
    ki : k_i at each speed (rad/(m s)).
    kd : k_d at each speed (rad s/m).
    sigma_scale : factor on the D-stability bound sigma used at each speed
        (1.0 where the design region was not relaxed; see
        :func:`hil.control.param_space.choose_gains_relaxed`).
    """

    speeds_mps: tuple[float, ...]
    kp: tuple[float, ...]
    ki: tuple[float, ...]
    kd: tuple[float, ...]
    sigma_scale: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        cols = {k: _floats(k, getattr(self, k)) for k in _KEYS[:4]}
        n = len(cols["speeds_mps"])
        scale = cols["sigma_scale"] = _floats("sigma_scale", [1.0] * n if self.sigma_scale is None else self.sigma_scale)
        lengths = {k: len(v) for k, v in cols.items()}
        if any(m != n for m in lengths.values()):
            raise ConfigError(f"gain schedule columns must have equal lengths, got {lengths}")
        speeds = cols["speeds_mps"]
        if speeds[0] <= 0 or any(b <= a for a, b in zip(speeds, speeds[1:])):
            raise ConfigError(f"gain schedule speeds_mps must be positive and strictly increasing, got {list(speeds)}")
        for k in ("kp", "ki", "kd"):
            if any(v <= 0 for v in cols[k]):
                raise ConfigError(f"gain schedule {k} must be positive, got {list(cols[k])}")
        if any(not 0 < v <= 1 for v in scale):
            raise ConfigError(f"gain schedule sigma_scale must lie in (0, 1], got {list(scale)}")
        for k, v in cols.items():
            object.__setattr__(self, k, v)

    def gains_at(self, speed_mps: float | np.ndarray) -> PidGains:
        """Gains at ``speed_mps`` (m/s; scalar or array) by linear interpolation, clamped at the ends."""
        v = np.asarray(speed_mps, dtype=float)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ConfigError(f"speed must be finite and non-negative in m/s, got {speed_mps!r}")
        interp = [np.interp(v, self.speeds_mps, col) for col in (self.kp, self.ki, self.kd)]
        if v.ndim == 0:
            return PidGains(*(float(x) for x in interp))
        return PidGains(*interp)

    def to_dict(self) -> dict[str, list[float]]:
        """Plain dict of lists (a TOML table); inverse of :meth:`from_dict`."""
        return {k: list(getattr(self, k)) for k in _KEYS}

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> "GainSchedule":
        """Validate and build from a dict such as a parsed TOML table (``sigma_scale`` optional)."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"gain schedule must be a table, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_KEYS))
        missing = [k for k in _KEYS[:4] if k not in data]
        if unknown or missing:
            raise ConfigError(f"gain schedule: unknown keys {unknown}, missing keys {missing} (expected {list(_KEYS)})")
        return cls(**{k: data[k] for k in _KEYS if k in data})  # type: ignore[arg-type]


def design_schedule(params: VehicleParams = TABLE1, spec: DesignSpec | None = None) -> GainSchedule:
    """Run the parameter-space design (:func:`choose_gains_relaxed`) at each of ``spec.speeds_mps``."""
    from hil.control.param_space import choose_gains_relaxed

    spec = DesignSpec() if spec is None else spec
    choices = [choose_gains_relaxed(PathTrackingModel.at_speed(v, params), spec) for v in spec.speeds_mps]
    return GainSchedule(
        speeds_mps=spec.speeds_mps,
        kp=[c.gains.kp for c in choices],
        ki=[c.gains.ki for c in choices],
        kd=[c.gains.kd for c in choices],
        sigma_scale=[c.sigma_scale for c in choices],
    )


@functools.lru_cache(maxsize=1)
def default_schedule() -> GainSchedule:
    """The schedule for Table 1 and the default :class:`DesignSpec`.

    Read from :mod:`hil.control.design_cache` (checked against the live design by a test),
    else computed once (~0.15 s plus scipy.optimize's import).
    """
    from hil.control.design_cache import GAIN_SCHEDULES, schedule_key

    cached = GAIN_SCHEDULES.get(schedule_key(TABLE1, DesignSpec()))
    if cached is not None:
        return GainSchedule.from_dict(cached)
    return design_schedule(TABLE1, DesignSpec())
