"""Unknown disturbances acting on the plant only, as time profiles (the controller never sees them).

Three inputs of the plant (:class:`hil.model.DiscretePlant`), each a
:class:`Profile` of run time ``t`` (s since the run start), evaluated at the
plant's step times ``t_k = k dt`` and held over the ZOH step:

``steering_offset_rad``
    Added to the applied road-wheel angle (a steering bias, a misaligned
    wheel): the ``b_u`` column of Eq. (5).
``yaw_moment_n_m``
    ``M_zd``, the yaw-moment disturbance of Eqs. (1) and (5): the ``b_mz`` column.
``lateral_force_n``
    ``F_y`` at the centre of gravity (a crosswind): ``M V (beta' + r) = sum F_y``
    gives the column ``[1 / (M V), 0, 0, 0]`` (``b_fy``).
``bank_angle_rad``
    A convenience for a banked road: the lateral component of gravity,
    ``F_y = M g sin(phi)`` with the plant's mass, added to ``lateral_force_n``.
    ``phi > 0`` tilts the road down to the left, so gravity pulls the vehicle
    to the left (towards positive ``e_y``).

Profiles (``kind``): ``constant`` (``value``); ``step`` (``t_s``, ``value``,
optional ``before`` = 0: ``before`` for ``t < t_s``, ``value`` from ``t_s`` on);
``sine`` (``amplitude``, ``frequency_hz``, optional ``phase_rad``, ``offset``,
``start_s``: ``offset + amplitude sin(2 pi f (t - start) + phase)`` from
``start_s`` on, 0 before); ``trace`` (``file``: CSV with header ``t_s,value``,
strictly increasing times; optional ``interpolation`` = ``"linear"`` |
``"hold"``; the first value before the first row, the last after the last).
"""

from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path as FsPath

import numpy as np

from hil.errors import ConfigError

__all__ = ["Profile", "Constant", "Step", "Sine", "Trace", "Disturbance", "load_trace", "profile_from_table",
           "STANDARD_GRAVITY_M_S2", "DISTURBANCE_INPUTS"]

STANDARD_GRAVITY_M_S2 = 9.80665
#: The disturbance inputs, in the order of :meth:`Disturbance.inputs` after the bank angle is folded in.
DISTURBANCE_INPUTS = ("steering_offset_rad", "yaw_moment_n_m", "lateral_force_n")


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{what} must be a finite number, got {value!r}")
    return float(value)


class Profile(ABC):
    """A disturbance as a function of run time."""

    kind: str = ""

    @abstractmethod
    def values_at(self, t_s: np.ndarray) -> np.ndarray:
        """The disturbance at the times ``t_s`` (s)."""


@dataclass(frozen=True)
class Constant(Profile):
    value: float
    kind = "constant"

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _number(self.value, "constant profile value"))

    def values_at(self, t_s: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t_s), self.value)


@dataclass(frozen=True)
class Step(Profile):
    t_s: float
    value: float
    before: float = 0.0
    kind = "step"

    def __post_init__(self) -> None:
        for name in ("t_s", "value", "before"):
            object.__setattr__(self, name, _number(getattr(self, name), f"step profile {name}"))

    def values_at(self, t_s: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(t_s) >= self.t_s, self.value, self.before)


@dataclass(frozen=True)
class Sine(Profile):
    amplitude: float
    frequency_hz: float
    phase_rad: float = 0.0
    offset: float = 0.0
    start_s: float = 0.0
    kind = "sine"

    def __post_init__(self) -> None:
        for name in ("amplitude", "frequency_hz", "phase_rad", "offset", "start_s"):
            object.__setattr__(self, name, _number(getattr(self, name), f"sine profile {name}"))
        if self.frequency_hz < 0:
            raise ConfigError(f"sine profile frequency_hz must not be negative, got {self.frequency_hz!r}")

    def values_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        v = self.offset + self.amplitude * np.sin(2 * math.pi * self.frequency_hz * (t - self.start_s) + self.phase_rad)
        return np.where(t >= self.start_s, v, 0.0)


@dataclass(frozen=True)
class Trace(Profile):
    t_s: tuple[float, ...]
    values: tuple[float, ...]
    interpolation: str = "linear"
    kind = "trace"

    def __post_init__(self) -> None:
        t = tuple(_number(v, "trace time") for v in self.t_s)
        v = tuple(_number(x, "trace value") for x in self.values)
        if not t or len(t) != len(v):
            raise ConfigError(f"a trace needs equally many times and values (>= 1), got {len(t)} and {len(v)}")
        bad = next((i for i in range(1, len(t)) if t[i] <= t[i - 1]), None)
        if bad is not None:
            raise ConfigError(f"trace times must be strictly increasing: row {bad + 1} has t_s = {t[bad]:g} "
                              f"after {t[bad - 1]:g}")
        if self.interpolation not in ("linear", "hold"):
            raise ConfigError(f"trace interpolation must be 'linear' or 'hold', got {self.interpolation!r}")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "values", v)

    def values_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        if self.interpolation == "linear":
            return np.interp(t, self.t_s, self.values)
        idx = np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, len(self.t_s) - 1)
        return np.asarray(self.values)[idx]


def load_trace(file: str | FsPath, interpolation: str = "linear") -> Trace:
    """A :class:`Trace` from a CSV file with header ``t_s,value`` (one-line errors)."""
    path = FsPath(file)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise ConfigError(f"disturbance trace {path}: cannot read ({exc.strerror or exc})") from None
    if not rows or [c.strip() for c in rows[0]] != ["t_s", "value"]:
        raise ConfigError(f"disturbance trace {path}: the first line must be the header 't_s,value'")
    t, v = [], []
    for i, row in enumerate(rows[1:], start=2):
        if not row or not "".join(row).strip():
            continue
        try:
            a, b = (float(c) for c in row)
        except ValueError:
            raise ConfigError(f"disturbance trace {path}, line {i}: expected two numbers, got {','.join(row)!r}") from None
        t.append(a)
        v.append(b)
    try:
        return Trace(tuple(t), tuple(v), interpolation)
    except ConfigError as exc:
        raise ConfigError(f"disturbance trace {path}: {exc}") from None


#: Profile kinds: (class, required keys, optional keys).
_KINDS = {"constant": (Constant, ("value",), ()),
          "step": (Step, ("t_s", "value"), ("before",)),
          "sine": (Sine, ("amplitude", "frequency_hz"), ("phase_rad", "offset", "start_s")),
          "trace": (None, ("file",), ())}


def profile_from_table(table: Mapping, where: str, base_dir: FsPath | None = None) -> Profile:
    """A profile from a table such as ``{kind = "step", t_s = 12.0, value = 500.0}`` (one-line errors).

    Validated with :class:`hil.toml_table.Table`; a trace's ``file`` is relative to ``base_dir``
    (the scenario's folder).
    """
    from hil.toml_table import MISSING, Table

    t = Table(table, where)
    if not t.has("kind"):
        raise ConfigError(f"{where} needs kind = one of {', '.join(_KINDS)}")
    kind = t.string("kind", choices=tuple(_KINDS))
    cls, required, optional = _KINDS[kind]
    if kind == "trace":
        f = FsPath(t.string("file"))
        interpolation = t.string("interpolation", "linear", choices=("linear", "hold"))
        t.done()
        try:
            return load_trace(f if f.is_absolute() or base_dir is None else FsPath(base_dir) / f, interpolation)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    args = {k: t.number(k, MISSING) for k in required}
    args.update({k: t.number(k) for k in optional if t.has(k)})
    t.done()
    try:
        return cls(**args)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Disturbance:
    """The unknown disturbances of one run; ``None`` for an input that is not disturbed."""

    steering_offset_rad: Profile | None = None
    yaw_moment_n_m: Profile | None = None
    lateral_force_n: Profile | None = None
    bank_angle_rad: Profile | None = None

    def __post_init__(self) -> None:
        for name in ("steering_offset_rad", "yaw_moment_n_m", "lateral_force_n", "bank_angle_rad"):
            p = getattr(self, name)
            if p is not None and not isinstance(p, Profile):
                raise ConfigError(f"disturbance {name} must be a profile, got {type(p).__name__}")

    @property
    def active(self) -> bool:
        return any(getattr(self, n) is not None for n in DISTURBANCE_INPUTS + ("bank_angle_rad",))

    def inputs(self, t_s: np.ndarray, mass_kg: float) -> np.ndarray:
        """``[delta_off, M_zd, F_y]`` at the times ``t_s``, shape ``t_s.shape + (3,)``; the bank folded into F_y."""
        t = np.asarray(t_s, dtype=float)
        out = np.zeros(t.shape + (3,))
        for j, name in enumerate(DISTURBANCE_INPUTS):
            p = getattr(self, name)
            if p is not None:
                out[..., j] = p.values_at(t)
        if self.bank_angle_rad is not None:
            out[..., 2] += mass_kg * STANDARD_GRAVITY_M_S2 * np.sin(self.bank_angle_rad.values_at(t))
        return out
