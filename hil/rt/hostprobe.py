"""How a run records the host timing probe, and how ``hil check`` / ``hil report`` read it back.

In the core (:mod:`hil.rt`) because both sides use it: the run side writes the
record, the logs side reads it.

``hil run`` probes the host right before a real-time run
(:func:`hil.rt.probe.probe_host`, a short cyclictest-style measurement) and
records the result twice:

* in the MCAP, as the metadata record :data:`HOST_PROBE_METADATA`
  (``hil.host_probe``), string to string, keys as :func:`probe_metadata`
  writes them::

      wake_latency_p50_s, wake_latency_p90_s, wake_latency_p99_s,
      wake_latency_p99_9_s, wake_latency_max_s, wake_latency_mean_s,
      rate_hz, duration_s, cycles, slots_skipped, stall_count,
      stall_threshold_s, cpu_fraction, spin_s

  e.g. ``writer.add_metadata(HOST_PROBE_METADATA, probe_metadata(report))``;
* in ``summary.json`` under the key :data:`SUMMARY_KEY` (``host_probe``),
  either that flat dict (numbers) or :meth:`HostTimingReport.to_dict`
  (``{"wake_latency_s": {"p99": ...}, ...}``).

:func:`read_host_probe` accepts all three and returns a :class:`HostProbe`;
the MCAP record wins over ``summary.json``. The figure a budget's
``max_host_noise_p99_s`` is compared with is :attr:`HostProbe.wake_latency_p99_s`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["HOST_PROBE_METADATA", "SUMMARY_KEY", "HostProbe", "probe_metadata", "read_host_probe"]

#: Name of the MCAP metadata record holding the probe.
HOST_PROBE_METADATA = "hil.host_probe"
#: Key of the probe in ``summary.json``.
SUMMARY_KEY = "host_probe"

_PCTS = ("p50", "p90", "p99", "p99_9", "max", "mean")


@dataclass(frozen=True)
class HostProbe:
    """The probe as read back.

    Attributes
    ----------
    wake_latency_p50_s, wake_latency_p99_s, wake_latency_p99_9_s, wake_latency_max_s : float
        Wake latency of the probe's empty loop [s] (NaN if not recorded).
    rate_hz, duration_s : float
    stall_count : int
        Wakes later than ``stall_threshold_s``.
    source : str
        ``"mcap"`` or ``"summary.json"``.
    """

    wake_latency_p50_s: float
    wake_latency_p99_s: float
    wake_latency_p99_9_s: float
    wake_latency_max_s: float
    rate_hz: float
    duration_s: float
    stall_count: int
    source: str

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def probe_metadata(report) -> dict[str, str]:
    """The ``hil.host_probe`` record of a :class:`hil.rt.probe.HostTimingReport` (strings, ``repr`` of floats)."""
    wl = report.wake_latency
    out = {f"wake_latency_{k}_s": repr(float(getattr(wl, f"{k}_s"))) for k in _PCTS}
    for k in ("rate_hz", "duration_s", "stall_threshold_s", "cpu_fraction", "spin_s"):
        out[k] = repr(float(getattr(report, k)))
    for k in ("cycles", "slots_skipped", "stall_count"):
        out[k] = str(int(getattr(report, k)))
    return out


def _num(d: Mapping, key: str, default=math.nan) -> float:
    try:
        v = float(d.get(key, default))
    except (TypeError, ValueError):
        return math.nan
    return v


def _from_flat(d: Mapping, source: str) -> HostProbe | None:
    if "wake_latency_p99_s" not in d:
        nested = d.get("wake_latency_s")
        if not isinstance(nested, Mapping):
            return None
        d = dict(d)
        for k in _PCTS:
            d[f"wake_latency_{k}_s"] = nested.get(k)
    p99 = _num(d, "wake_latency_p99_s")
    if not math.isfinite(p99):
        return None
    stalls = _num(d, "stall_count", 0)
    return HostProbe(
        wake_latency_p50_s=_num(d, "wake_latency_p50_s"), wake_latency_p99_s=p99,
        wake_latency_p99_9_s=_num(d, "wake_latency_p99_9_s"), wake_latency_max_s=_num(d, "wake_latency_max_s"),
        rate_hz=_num(d, "rate_hz"), duration_s=_num(d, "duration_s"),
        stall_count=int(stalls) if math.isfinite(stalls) else 0, source=source,
    )


def read_host_probe(metadata: Mapping | None = None, summary: Mapping | None = None) -> HostProbe | None:
    """The run's host probe from MCAP metadata records (by name) or a parsed ``summary.json``; None if absent."""
    if metadata:
        rec = metadata.get(HOST_PROBE_METADATA)
        if isinstance(rec, Mapping):
            probe = _from_flat(rec, "mcap")
            if probe is not None:
                return probe
    if summary:
        rec = summary.get(SUMMARY_KEY)
        if isinstance(rec, Mapping):
            return _from_flat(rec, "summary.json")
    return None
