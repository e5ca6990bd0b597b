"""The scenario's rig tables ``[rig]``, ``[plant]`` and ``[ecu]``: run clock and length, receive checks, fail-safe rules.

TOML (every key optional; defaults shown)::

    [rig]
    clock = "realtime"            # realtime | lockstep
    duration_s = 14.0             # default: path length / speed + settle_s
    stall_timeout_s = 5.0         # lockstep: wall-clock wait for a peer before giving up

    [plant]
    command_timeout_s = 0.02      # no valid STEERING_CMD for this long -> fail-safe (N = 20 periods at 1 kHz)
    startup_timeout_s = 1.0       # ... or none at all within this long after the start
    max_consecutive_rejects = 3   # this many rejected STEERING_CMD frames in a row -> fail-safe
    max_delta_counter = 2         # largest accepted alive-counter step (1 lost frame tolerated)
    tracking_limit_m = 8.0        # |e_y| beyond this -> fail-safe TRACKING_LIMIT

    [ecu]
    input_timeout_s = 0.02        # no valid TRACKING_STATE for this long -> fail-safe
    startup_timeout_s = 1.0
    max_consecutive_rejects = 3
    max_delta_counter = 2
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError
from hil.toml_table import Table

__all__ = [
    "CLOCKS",
    "MAX_DURATION_S",
    "PlantConfig",
    "EcuConfig",
    "RigConfig",
    "parse_plant_table",
    "parse_ecu_table",
    "parse_rig_table",
]

#: ``[rig].clock`` values.
CLOCKS = ("realtime", "lockstep")
#: Longest run the rig accepts (s): one hour. Bounds what a typo can ask the processes to allocate.
MAX_DURATION_S = 3_600.0


@dataclass(frozen=True)
class PlantConfig:
    """Receive checks and fail-safe rules of the plant (see :class:`hil.rig.plant.PlantNode`).

    Attributes
    ----------
    command_timeout_s
        Fail-safe when the newest accepted ``STEERING_CMD`` is older than this
        at a step (s); 20 ms = N = 20 periods at 1 kHz.
    startup_timeout_s
        Fail-safe when no command was accepted this long after the start (s);
        must cover the fwd delay (the first command needs that long).
    max_consecutive_rejects
        Fail-safe after this many rejected ``STEERING_CMD`` frames in a row.
    max_delta_counter
        Largest alive-counter step accepted (:class:`hil.can.parser.CanParser`).
    tracking_limit_m
        Fail-safe ``TRACKING_LIMIT`` when ``|e_y|`` exceeds this (m); the
        default is the ``E_Y`` signal's range.
    """

    command_timeout_s: float = 0.02
    startup_timeout_s: float = 1.0
    max_consecutive_rejects: int = 3
    max_delta_counter: int = 2
    tracking_limit_m: float = 8.0

    def __post_init__(self) -> None:
        _check_node(self, "command_timeout_s")


@dataclass(frozen=True)
class EcuConfig:
    """Receive checks and fail-safe rules of the ECU (see :class:`hil.rig.ecu.EcuNode`).

    Attributes
    ----------
    input_timeout_s
        Fail-safe when the newest accepted ``TRACKING_STATE`` (and, with
        ``curvature_source = "measured"``, ``TRACKING_AUX``) is older than this (s).
    startup_timeout_s
        Fail-safe when none was accepted this long after the start (s); must
        cover the back delay. Until the first frame the controller runs on
        ``e_y = 0`` (the vehicle starts on the path), as the simulator does.
    max_consecutive_rejects, max_delta_counter
        As for :class:`PlantConfig`, for ``TRACKING_STATE``.
    """

    input_timeout_s: float = 0.02
    startup_timeout_s: float = 1.0
    max_consecutive_rejects: int = 3
    max_delta_counter: int = 2

    def __post_init__(self) -> None:
        _check_node(self, "input_timeout_s")


def _check_node(cfg: Any, timeout_name: str) -> None:
    name = type(cfg).__name__
    timeout = getattr(cfg, timeout_name)
    for key in (timeout_name, "startup_timeout_s"):
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ConfigError(f"{name}.{key} must be a finite positive number of seconds, got {v!r}")
    if cfg.startup_timeout_s < timeout:
        raise ConfigError(
            f"{name}: startup_timeout_s ({cfg.startup_timeout_s:g}) must not be shorter than {timeout_name} ({timeout:g})"
        )
    if not isinstance(cfg.max_consecutive_rejects, int) or not 1 <= cfg.max_consecutive_rejects <= 1000:
        raise ConfigError(
            f"{name}.max_consecutive_rejects must be an integer 1..1000, got {cfg.max_consecutive_rejects!r}"
        )
    if not isinstance(cfg.max_delta_counter, int) or not 1 <= cfg.max_delta_counter <= 14:
        raise ConfigError(f"{name}.max_delta_counter must be an integer 1..14, got {cfg.max_delta_counter!r}")
    limit = getattr(cfg, "tracking_limit_m", 1.0)
    if not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit > 0):
        raise ConfigError(f"{name}.tracking_limit_m must be a finite positive number of metres, got {limit!r}")


def _node_kw(t: Table, timeout_key: str, defaults) -> dict:
    kw = {
        timeout_key: t.number(timeout_key, getattr(defaults, timeout_key), above=0.0, max=MAX_DURATION_S),
        "startup_timeout_s": t.number("startup_timeout_s", defaults.startup_timeout_s, above=0.0,
                                      max=MAX_DURATION_S),
        "max_consecutive_rejects": t.integer("max_consecutive_rejects", defaults.max_consecutive_rejects,
                                             min=1, max=1000),
        "max_delta_counter": t.integer("max_delta_counter", defaults.max_delta_counter, min=1, max=14),
    }
    if kw["startup_timeout_s"] < kw[timeout_key]:
        raise t.fail(f"startup_timeout_s must not be shorter than {timeout_key}")
    return kw


def parse_plant_table(data: Any, where: str = "[plant]", *, table: Table | None = None) -> PlantConfig:
    """Validate the ``[plant]`` table's node keys (``table``: a :class:`Table` the caller finishes)."""
    t = table if table is not None else Table(data, where)
    d = PlantConfig()
    kw = _node_kw(t, "command_timeout_s", d)
    kw["tracking_limit_m"] = t.number("tracking_limit_m", d.tracking_limit_m, above=0.0)
    if table is None:
        t.done()
    return PlantConfig(**kw)


def parse_ecu_table(data: Any, where: str = "[ecu]", *, table: Table | None = None) -> EcuConfig:
    """Validate the ``[ecu]`` table (``table``: a :class:`Table` the caller finishes)."""
    t = table if table is not None else Table(data, where)
    cfg = EcuConfig(**_node_kw(t, "input_timeout_s", EcuConfig()))
    if table is None:
        t.done()
    return cfg


@dataclass(frozen=True)
class RigConfig:
    """The ``[rig]`` table.

    Attributes
    ----------
    clock
        ``"realtime"`` (each node on its own clock) or ``"lockstep"``
        (simulated time, see :mod:`hil.rig.lockstep`).
    duration_s
        Run length (s); ``None``: the path's length / speed + ``settle_s``, as
        the offline simulator runs.
    stall_timeout_s
        Lockstep only: how long (wall clock, s) a node waits for its peer's
        step before declaring it lost.
    """

    clock: str = "realtime"
    duration_s: float | None = None
    stall_timeout_s: float = 5.0


def parse_rig_table(data: Any, where: str = "[rig]") -> RigConfig:
    """Validate the ``[rig]`` table."""
    t = Table(data, where)
    cfg = RigConfig(
        clock=t.string("clock", "realtime", choices=CLOCKS),
        duration_s=t.number("duration_s", None, above=0.0, max=MAX_DURATION_S),
        stall_timeout_s=t.number("stall_timeout_s", 5.0, above=0.0, max=MAX_DURATION_S),
    )
    t.done()
    return cfg
