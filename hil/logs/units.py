"""A metric's value for humans, in its unit: the one formatter of ``hil check``, JUnit and the report.

The unit is the one :class:`hil.logs.metrics.RunMetrics` gives the metric (its
one definition); a name it does not have is read by the suffix it ends in:

==============  =====================  =============================
name ends in    unit                   shown as
==============  =====================  =============================
``_rad_s``      rad/s                  ``1.0000 rad/s``
``_m_s``        m/s                    ``10.000 m/s``
``_hz``         Hz                     ``1000.0 Hz``
``_s``          s                      ``1.200 s``, ``3.400 ms``, ``56.0 µs``
``_rad``        rad                    ``12.345 mrad``
``_m``          m                      ``153.700 mm``
(none)          count / ratio          ``3``, ``0.25``
==============  =====================  =============================

The longest suffix is tested first (``max_steer_rate_rad_s`` is a rate in
rad/s, not a time). A qualified name (``period_jitter_p99_s.TRACKING_STATE@plant``)
is formatted by its base; counts (frames, cycles, events) as integers.
"""

from __future__ import annotations

import math
from functools import lru_cache

__all__ = ["SUFFIXES", "unit_of", "format_value"]

_SI = frozenset(("s", "m", "rad", "rad/s", "m/s", "Hz"))

#: (suffix, unit), longest first: the order the suffixes are tried in.
SUFFIXES = (("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_hz", "Hz"), ("_rad", "rad"), ("_s", "s"), ("_m", "m"))


@lru_cache(maxsize=1)
def _metric_units() -> dict[str, str]:
    from dataclasses import fields

    from hil.logs.metrics import RunMetrics

    return {f.name: f.metadata.get("unit", "") for f in fields(RunMetrics) if f.name != "items"}


def unit_of(name: str) -> str:
    """The SI unit of a metric (``""`` for counts): RunMetrics', else by the name's suffix."""
    base = name.split(".", 1)[0]
    known = _metric_units().get(base)
    if known is not None:
        return known if known in _SI else ""
    for suffix, unit in sorted(SUFFIXES, key=lambda su: -len(su[0])):
        if base.endswith(suffix):
            return unit
    return ""


def format_value(name: str, v) -> str:
    """``v`` in the unit of metric ``name`` (see the module table); ``—`` for a missing value."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    unit = unit_of(name)
    if unit == "s":
        a = abs(v)
        if a >= 1:
            return f"{v:.3f} s"
        if a >= 1e-3:
            return f"{v * 1e3:.3f} ms"
        return f"{v * 1e6:.1f} µs"
    if unit == "m":
        return f"{v * 1e3:.3f} mm"
    if unit == "rad":
        return f"{v * 1e3:.3f} mrad"
    if unit == "rad/s":
        return f"{v:.4f} rad/s"
    if unit == "m/s":
        return f"{v:.3f} m/s"
    if unit == "Hz":
        return f"{v:.1f} Hz"
    if float(v).is_integer():
        return f"{int(v)}"
    return f"{v:.6g}"
