"""Real-time support shared by the rig's processes.

- :mod:`hil.rt.clock` -- injected clocks (:class:`MonotonicClock`, :class:`SimulatedClock`).
- :mod:`hil.rt.loop` -- :class:`PeriodicLoop`, absolute-deadline scheduling.
- :mod:`hil.rt.stats` -- per-cycle timing rings and :class:`LoopStats`.
- :mod:`hil.rt.setup` -- :func:`configure_realtime` (SCHED_FIFO, affinity, mlockall, GC).
- :mod:`hil.rt.probe` -- host timing probe and a ``cyclictest`` wrapper.
- :mod:`hil.rt.stop` -- :class:`StopFlag`, the lock-free stop flag signal handlers set.
- :mod:`hil.rt.hostprobe` -- how a run records the probe (MCAP ``hil.host_probe``, ``summary.json``) and reads it back.

See ``docs/realtime.md``.
"""

import importlib

#: Re-exported name -> submodule. Imported on first use (PEP 562), so that a process needing only
#: :mod:`hil.rt.clock` (``hil --help`` builds every parser) does not import numpy with :mod:`hil.rt.stats`.
_EXPORTS = {
    **dict.fromkeys(("MAX_SPIN_S", "RECOMMENDED_SPIN_S", "Clock", "MonotonicClock", "SimulatedClock",
                     "seconds_to_ns"), "clock"),
    "PeriodicLoop": "loop",
    **dict.fromkeys(("CyclictestReport", "HostTimingReport", "probe_host", "run_cyclictest"), "probe"),
    **dict.fromkeys(("RealtimeReport", "configure_realtime"), "setup"),
    **dict.fromkeys(("CycleRecorder", "Distribution", "LoopStats"), "stats"),
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"hil.rt.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'hil.rt' has no attribute {name!r}")


__all__ = [
    "MAX_SPIN_S", "RECOMMENDED_SPIN_S", "Clock", "MonotonicClock", "SimulatedClock", "seconds_to_ns",
    "PeriodicLoop", "CycleRecorder", "Distribution", "LoopStats",
    "RealtimeReport", "configure_realtime",
    "CyclictestReport", "HostTimingReport", "probe_host", "run_cyclictest",
]
