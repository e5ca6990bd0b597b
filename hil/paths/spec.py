"""Paths from a scenario file's ``[path]`` table, validated once here.

Exactly one of three forms (TOML shown)::

    [path]                              # a named maneuver, optional parameters
    maneuver = "double_lane_change"     # single_lane_change | double_lane_change | elastic_band
    lane_offset_m = 3.5

    [path]                              # your own sample waypoints (m)
    name = "my_s_bend"
    waypoints = [[0, 0], [30, 0], [60, 4], [100, 4]]
    transition_m = 10.0                 # optional fit parameters: dense_step_m,
                                        # transition_m, max_segment_m, smoothing_m

    [path.elastic_band]                 # an Elastic Band around your obstacles
    length_m = 100.0
    margin_m = 1.0
    obstacles = [{x_m = 35.0, y_m = 0.0, radius_m = 0.5}]

``maneuver = "elastic_band"`` with ``obstacles = [...]`` in ``[path]`` is the same
as the third form. Any unknown key, wrong type, non-finite number or bad
geometry raises :class:`hil.errors.PathError` naming the key.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from hil.errors import PathError
from hil.paths.elastic_band import Obstacle, elastic_band_path
from hil.paths.maneuvers import MANEUVERS, PATH_NAMES, get_path, maneuver_parameters
from hil.paths.path import Path
from hil.paths.pipeline import build_path
from hil.toml_table import Table

__all__ = ["path_from_spec", "FIT_KEYS"]

#: Fit parameters a ``waypoints`` path may set (see :func:`hil.paths.pipeline.build_path`).
FIT_KEYS = ("dense_step_m", "transition_m", "max_segment_m", "smoothing_m")
_FORMS = ("maneuver", "waypoints", "elastic_band")
_OBSTACLE_KEYS = ("x_m", "y_m", "radius_m")


def _numbers(table: dict, keys: tuple[str, ...], where: str) -> dict[str, float | int]:
    """The keys of ``table`` (each one of ``keys``): numbers, ``max_iterations`` an integer."""
    t = Table(table, where, error=PathError)
    out: dict[str, float | int] = {}
    for key in keys:
        if t.has(key):
            out[key] = t.integer(key) if key == "max_iterations" else t.number(key)
    t.done()
    return out


def _obstacles(value: Any, where: str) -> tuple[Obstacle, ...]:
    if not isinstance(value, list) or not value:
        raise PathError(f"{where} must be a non-empty list of tables {{x_m, y_m, radius_m}}, got {value!r}")
    out = []
    for i, item in enumerate(value):
        here = f"{where}[{i}]"
        if not isinstance(item, dict):
            raise PathError(f"{here} must be a table {{x_m, y_m, radius_m}}, got {item!r}")
        missing = [k for k in _OBSTACLE_KEYS if k not in item]
        if missing:
            raise PathError(f"{here} is missing {', '.join(missing)}")
        vals = _numbers(item, _OBSTACLE_KEYS, here)
        out.append(Obstacle(**vals))
    return tuple(out)


def _elastic_band(table: Any, where: str, name: str | None) -> Path:
    if not isinstance(table, dict):
        raise PathError(f"{where} must be a table, got {table!r}")
    table = dict(table)
    kw: dict[str, Any] = {}
    if "obstacles" in table:
        kw["obstacles"] = _obstacles(table.pop("obstacles"), f"{where}.obstacles")
    keys = tuple(k for k in maneuver_parameters("elastic_band") if k != "obstacles")
    kw.update(_numbers(table, keys, where))
    if name is not None:
        kw["name"] = name
    return elastic_band_path(**kw)


def path_from_spec(spec: dict) -> Path:
    """Build a :class:`Path` from a parsed ``[path]`` table (see the module docstring).

    Raises
    ------
    PathError
        The table is malformed: not exactly one of ``maneuver``, ``waypoints``,
        ``elastic_band``; an unknown key or maneuver; a wrong type or a
        non-finite number; too few, repeated or reversing waypoints; a bad
        obstacle; or a geometry the elastic band cannot clear.
    """
    if not isinstance(spec, dict):
        raise PathError(f"[path] must be a table, got {type(spec).__name__}")
    spec = dict(spec)
    forms = [k for k in _FORMS if k in spec]
    if len(forms) != 1:
        raise PathError(f"[path] needs exactly one of {', '.join(_FORMS)}; got {', '.join(forms) or 'none'}")
    name = spec.pop("name", None)
    if name is not None and (not isinstance(name, str) or not name):
        raise PathError(f"path.name must be a non-empty string, got {name!r}")
    form = forms[0]
    if form == "maneuver":
        maneuver = spec.pop("maneuver")
        if not isinstance(maneuver, str) or maneuver not in MANEUVERS:
            raise PathError(f"unknown path.maneuver {maneuver!r}; valid names: {', '.join(PATH_NAMES)}")
        if maneuver == "elastic_band":
            return _elastic_band(spec, "path", name)
        path = get_path(maneuver, **_numbers(spec, maneuver_parameters(maneuver), "path"))
        return dataclasses.replace(path, name=name) if name else path
    if form == "elastic_band":
        table = spec.pop("elastic_band")
        if spec:
            raise PathError(f"[path] with elastic_band has no key {sorted(spec)[0]!r} (put it in [path.elastic_band])")
        return _elastic_band(table, "path.elastic_band", name)
    waypoints = spec.pop("waypoints")
    if not isinstance(waypoints, list) or not all(isinstance(p, list) and len(p) == 2 for p in waypoints):
        raise PathError(f"path.waypoints must be a list of [x_m, y_m] pairs, got {waypoints!r}")
    for i, p in enumerate(waypoints):
        _numbers({"x_m": p[0], "y_m": p[1]}, ("x_m", "y_m"), f"path.waypoints[{i}]")
    fit_kw = _numbers(spec, FIT_KEYS, "path")
    return build_path(waypoints, name=name or "waypoints", **fit_kw)
