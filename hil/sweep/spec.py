"""Sweep files (TOML): a base scenario plus axes over any of its keys, expanded into validated runs.

Example (``rig/sweeps/*.toml``)::

    name = "slc_delays"
    mode = "grid"               # grid: every combination; random: `samples` draws, seeded
    chunk_runs = 200            # runs per chunk: one worker batch, the unit a resumed sweep skips

    [base]                      # a whole scenario (the keys of a scenario file) ...
    path = { maneuver = "single_lane_change" }
    # base_file = "../scenarios/slc_cdob_pid_0p1.toml"   # ... or one read from a file (then [base] overrides it)

    [[axes]]
    key = "delay.fwd_s"         # a dotted key into the scenario's TOML
    start = 0.0                 # grid: linspace(start, stop, num); random: uniform in [start, stop]
    stop = 0.3
    num = 31                    # (log = true: geomspace / log-uniform)

    [[axes]]
    key = "controller.name"
    values = ["cdob_pid", "pid"]    # grid: each value; random: a uniform choice

    [[axes]]
    key = "plant.sensor.seed"
    range = [0, 10]             # the integers 0..9 (random: uniform among them)

    [figures]                   # heatmaps of metrics over two axes, one panel per value of `panels`
    x = "delay.fwd_s"
    y = "controller.rate_hz"
    metrics = ["stable", "max_abs_ey_m"]
    panels = "controller.name"

Every run's scenario is built by setting the axis values into a copy of the
base and validated by the scenario validator (:func:`hil.scenario.parse_scenario`)
and the simulator's own checks (:func:`check_runnable`) before anything runs;
the first failure is one :class:`~hil.errors.ConfigError` naming the run.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from hil.errors import ConfigError, HilError

__all__ = ["Axis", "FigureSpec", "SweepSpec", "load_sweep", "parse_sweep", "set_dotted", "check_runnable"]

MODES = ("grid", "random")
#: Largest sweep accepted (runs); a typo in `num` should not allocate a billion rows.
MAX_RUNS = 10_000_000


@dataclass(frozen=True)
class Axis:
    """One swept key and its values (grid) or distribution (random)."""

    key: str
    values: tuple | None = None
    start: float | None = None
    stop: float | None = None
    num: int | None = None
    log: bool = False
    int_range: tuple[int, int] | None = None

    def grid(self) -> list:
        if self.values is not None:
            return list(self.values)
        if self.int_range is not None:
            return list(range(*self.int_range))
        space = np.geomspace if self.log else np.linspace
        return [float(v) for v in space(self.start, self.stop, self.num)]

    def sample(self, rng: np.random.Generator, n: int) -> list:
        if self.values is not None:
            return [self.values[i] for i in rng.integers(0, len(self.values), n)]
        if self.int_range is not None:
            return [int(v) for v in rng.integers(self.int_range[0], self.int_range[1], n)]
        if self.log:
            return [float(v) for v in np.exp(rng.uniform(math.log(self.start), math.log(self.stop), n))]
        return [float(v) for v in rng.uniform(self.start, self.stop, n)]


@dataclass(frozen=True)
class FigureSpec:
    x: str
    y: str
    metrics: tuple[str, ...] = ("stable", "max_abs_ey_m")
    panels: str | None = "controller.name"


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: its runs are :meth:`runs`, each ``(values, scenario_dict)``."""

    name: str
    base: dict
    axes: tuple[Axis, ...]
    mode: str = "grid"
    samples: int | None = None
    seed: int = 0
    chunk_runs: int = 200
    engine: str = "auto"
    figures: tuple[FigureSpec, ...] = ()
    description: str = ""
    digest: str = ""  # SHA-256 of what decides the rows (base, axes, mode, samples, seed, engine)
    source: str | None = field(default=None, compare=False)

    @property
    def axis_keys(self) -> tuple[str, ...]:
        return tuple(a.key for a in self.axes)

    @property
    def n_runs(self) -> int:
        if self.mode == "random":
            return int(self.samples)
        return math.prod(len(a.grid()) for a in self.axes)

    def values(self) -> list[tuple]:
        """The axis values of every run, in run order (grid: last axis fastest)."""
        if self.mode == "grid":
            return list(itertools.product(*(a.grid() for a in self.axes)))
        rng = np.random.default_rng(self.seed)
        cols = [a.sample(rng, self.samples) for a in self.axes]
        return list(zip(*cols))

    def scenario_dict(self, values: tuple) -> dict:
        """The base with one run's axis values set."""
        d = copy.deepcopy(self.base)
        for key, v in zip(self.axis_keys, values):
            set_dotted(d, key, v)
        return d


def set_dotted(d: dict, key: str, value: Any) -> None:
    """``d["a"]["b"]["c"] = value`` for ``key = "a.b.c"``, creating tables on the way."""
    parts = key.split(".")
    node = d
    for i, p in enumerate(parts[:-1]):
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"axis key {key!r}: {'.'.join(parts[: i + 1])} is a value, not a table")
        node = nxt
    node[parts[-1]] = value


def _take(t: dict, key: str, kind, default, where: str):
    if key not in t:
        return default
    v = t.pop(key)
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ConfigError(f"{where}: {key} must be {name}, got {v!r}")
    return v


def _done(t: dict, where: str) -> None:
    if t:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(t))}")


def _parse_axis(data: Any, where: str) -> Axis:
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table with key and values (or start/stop/num, or range)")
    t = dict(data)
    key = _take(t, "key", str, None, where)
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"{where}: key must be a dotted scenario key such as 'delay.fwd_s', got {key!r}")
    where = f"{where} ({key})"
    values = _take(t, "values", list, None, where)
    start, stop = _take(t, "start", float, None, where), _take(t, "stop", float, None, where)
    num = _take(t, "num", int, None, where)
    log = _take(t, "log", bool, False, where)
    rng = _take(t, "range", list, None, where)
    _done(t, where)
    given = [values is not None, start is not None or stop is not None or num is not None, rng is not None]
    if sum(given) != 1:
        raise ConfigError(f"{where}: give exactly one of values, start/stop(/num), range")
    if values is not None:
        if not values or any(isinstance(v, (dict, list)) for v in values):
            raise ConfigError(f"{where}: values must be a non-empty list of numbers, strings or booleans")
        return Axis(key, values=tuple(values))
    if rng is not None:
        if len(rng) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in rng) or rng[1] <= rng[0]:
            raise ConfigError(f"{where}: range must be [low, high) integers with high > low, got {rng!r}")
        return Axis(key, int_range=(rng[0], rng[1]))
    if start is None or stop is None or not (math.isfinite(start) and math.isfinite(stop)) or stop < start:
        raise ConfigError(f"{where}: start and stop must be finite numbers with stop >= start")
    if log and start <= 0:
        raise ConfigError(f"{where}: log = true needs start > 0")
    return Axis(key, start=start, stop=stop, num=num, log=log)


def _parse_figures(data: Any, where: str, keys: tuple[str, ...]) -> tuple[FigureSpec, ...]:
    tables = [data] if isinstance(data, dict) else data
    if not isinstance(tables, list):
        raise ConfigError(f"{where}: [figures] must be a table or an array of tables")
    out = []
    for i, f in enumerate(tables):
        w = f"{where}: figures[{i}]"
        if not isinstance(f, dict):
            raise ConfigError(f"{w} must be a table")
        t = dict(f)
        x, y = _take(t, "x", str, None, w), _take(t, "y", str, None, w)
        metrics = _take(t, "metrics", list, ["stable", "max_abs_ey_m"], w)
        panels = _take(t, "panels", str, "controller.name" if "controller.name" in keys else None, w)
        _done(t, w)
        for name, k in (("x", x), ("y", y), ("panels", panels)):
            if (k is not None or name != "panels") and k not in keys:
                raise ConfigError(f"{w}: {name} = {k!r} is not one of the axes ({', '.join(keys)})")
        if x == y:
            raise ConfigError(f"{w}: x and y must be two different axes")
        if not metrics or not all(isinstance(m, str) for m in metrics):
            raise ConfigError(f"{w}: metrics must be a non-empty list of metric names")
        out.append(FigureSpec(x, y, tuple(metrics), panels))
    return tuple(out)


def parse_sweep(data: dict, *, source: str | None = None, base_dir: FsPath | None = None) -> SweepSpec:
    """Validate a parsed sweep TOML document (not yet its runs: :func:`check_runnable` does those)."""
    where = source or "sweep"
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table")
    t = copy.deepcopy(data)
    name = _take(t, "name", str, FsPath(source).stem if source else "sweep", where)
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ConfigError(f"{where}: name must be a non-empty file-name-safe string, got {name!r}")
    description = _take(t, "description", str, "", where)
    mode = _take(t, "mode", str, "grid", where)
    if mode not in MODES:
        raise ConfigError(f"{where}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    samples = _take(t, "samples", int, None, where)
    seed = _take(t, "seed", int, 0, where)
    chunk_runs = _take(t, "chunk_runs", int, 200, where)
    engine = _take(t, "engine", str, "auto", where)
    if engine not in ("auto", "kernel", "objects"):
        raise ConfigError(f"{where}: engine must be auto, kernel or objects, got {engine!r}")
    if chunk_runs < 1:
        raise ConfigError(f"{where}: chunk_runs must be at least 1")
    base = _take(t, "base", dict, {}, where)
    base_file = _take(t, "base_file", str, None, where)
    if base_file is not None:
        import tomllib

        p = (base_dir or FsPath(".")) / base_file
        try:
            loaded = tomllib.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{where}: base_file {p}: {exc}") from None
        base = _merge(loaded, base)
    axes_data = _take(t, "axes", list, None, where)
    figures = t.pop("figures", None)
    _done(t, where)
    if not axes_data:
        raise ConfigError(f"{where}: no [[axes]]: a sweep needs at least one axis")
    axes = tuple(_parse_axis(a, f"{where}: axes[{i}]") for i, a in enumerate(axes_data))
    keys = tuple(a.key for a in axes)
    if len(set(keys)) != len(keys):
        raise ConfigError(f"{where}: an axis key appears twice ({', '.join(keys)})")
    if mode == "grid":
        for a in axes:
            if a.values is None and a.int_range is None and (a.num is None or a.num < 1):
                raise ConfigError(f"{where}: axis {a.key}: a grid axis with start/stop needs num >= 1")
        if samples is not None:
            raise ConfigError(f"{where}: samples is for mode = \"random\"")
    elif samples is None or samples < 1:
        raise ConfigError(f"{where}: mode = \"random\" needs samples >= 1")
    spec = SweepSpec(name=name, base=base, axes=axes, mode=mode, samples=samples, seed=seed, chunk_runs=chunk_runs,
                     engine=engine, description=description, source=source)
    if spec.n_runs > MAX_RUNS:
        raise ConfigError(f"{where}: {spec.n_runs} runs is more than {MAX_RUNS}")
    figs = _parse_figures(figures, where, keys) if figures is not None else _default_figures(axes)
    ident = json.dumps({"base": base, "axes": [a.__dict__ for a in axes], "mode": mode, "samples": samples,
                        "seed": seed, "engine": engine, "chunk_runs": chunk_runs}, sort_keys=True, default=str)
    return SweepSpec(**{**spec.__dict__, "figures": figs, "digest": hashlib.sha256(ident.encode()).hexdigest()})


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _default_figures(axes: tuple[Axis, ...]) -> tuple[FigureSpec, ...]:
    keys = [a.key for a in axes]
    numeric = [a.key for a in axes if a.values is None or all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                               for v in a.values)]
    numeric = [k for k in numeric if k != "controller.name"]
    if len(numeric) < 2:
        return ()
    return (FigureSpec(numeric[0], numeric[1], panels="controller.name" if "controller.name" in keys else None),)


def load_sweep(file: str | FsPath) -> SweepSpec:
    """Read and validate a sweep file; every problem is a one-line :class:`ConfigError`."""
    import tomllib

    p = FsPath(file)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"sweep file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read sweep file {p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: malformed TOML: {exc}") from None
    return parse_sweep(data, source=str(p), base_dir=p.parent)


def _label(keys: tuple[str, ...], values: tuple) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in zip(keys, values))


def check_runnable(spec: SweepSpec, values: list[tuple] | None = None) -> list:
    """Validate every run's scenario with the scenario validator and the simulator's checks.

    Returns ``[(axis values, Scenario), ...]`` in run order. Raises one
    :class:`ConfigError` naming the first run that fails and why.
    """
    from hil.sweep.execute import validate_scenario

    values = spec.values() if values is None else values
    where = spec.source or spec.name
    out = []
    for i, v in enumerate(values):
        try:
            out.append((v, validate_scenario(spec.scenario_dict(v))))
        except HilError as exc:
            raise ConfigError(f"{where}: run {i} ({_label(spec.axis_keys, v)}): {exc}") from None
    return out
