"""Process hygiene of a rig node process: real-time setup, stop signals, dying with the orchestrator, status lines.

What every node process (``hil plant``, ``hil ecu``, ``hil gateway``) does
around its loop, whatever the loop (:mod:`hil.run.process`,
:mod:`hil.run.process_gateway`, :mod:`hil.run.process_lockstep`):

:func:`~hil.rt.stop.install_stop_handlers` turns SIGINT, SIGTERM, SIGHUP and
SIGQUIT into a lock-free stop flag (the loop finishes its cycle, sends the rest
of its timing, writes its statistics; :mod:`hil.rt.stop` says why not a
:class:`threading.Event`). :func:`die_with_parent` asks the kernel to send SIGTERM when
the orchestrator dies (``PR_SET_PDEATHSIG``), so a killed ``hil run`` leaves
no node behind. :func:`announce_ready` prints the one ``ready`` line an
orchestrator waits for, :func:`announce_done` the ``done`` line after the
run's steps. :func:`write_stats` writes the exit statistics
(``nodes/<node>.json``). :func:`aligned_start_s` puts every loop on one grid
of ``CLOCK_MONOTONIC`` (the plant at phase 0, the ECU :data:`ECU_PHASE`
behind it; docs/running.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hil.errors import ConfigError
from hil.rt.clock import RECOMMENDED_SPIN_S, seconds_to_ns
from hil.rt.setup import configure_realtime
from hil.rt.stop import STOP_SIGNALS, install_stop_handlers
from hil.run.children import PARENT_PID_ENV

if TYPE_CHECKING:  # python-can costs ~0.1-0.2 s to import; `hil --help` and `hil sim` reach this module
    import can

__all__ = ["ECU_PHASE", "PARENT_PID_ENV", "STOP_SIGNALS", "RealtimeOptions", "install_stop_handlers",
           "die_with_parent", "announce_ready", "announce_done", "setup_realtime", "aligned_start_s", "write_stats",
           "wait_fd"]

log = logging.getLogger("hil.rig")

#: Phase of the ECU's loop behind the plant's, in periods (plant -> ECU -> plant within one period).
ECU_PHASE = 0.5

_NS = 1_000_000_000
_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class RealtimeOptions:
    """How a node process asks for real-time scheduling.

    Attributes
    ----------
    enabled
        Call :func:`~hil.rt.setup.configure_realtime` (SCHED_FIFO, mlockall,
        frozen GC, timer slack, PM QoS); refusals are logged warnings.
    priority
        SCHED_FIFO priority (1..99).
    cpu
        CPU to pin the loop's thread to; ``None`` leaves the affinity.
    spin_s
        Busy-wait before each deadline [s] (:class:`~hil.rt.clock.MonotonicClock`).
    phase
        Offset of the loop's grid in periods, ``0 <= phase < 1``.
    """

    enabled: bool = True
    priority: int = 80
    cpu: int | None = None
    spin_s: float = RECOMMENDED_SPIN_S
    phase: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.phase < 1.0:
            raise ConfigError(f"phase must be within [0, 1) periods, got {self.phase!r}")


def die_with_parent() -> None:
    """Get SIGTERM when the orchestrator dies (Linux ``PR_SET_PDEATHSIG``).

    Only when :data:`PARENT_PID_ENV` names the parent; if the parent is
    already gone (the race between fork and this call) the process exits.
    Best effort: does nothing where ``prctl`` is missing.
    """
    parent = os.environ.get(PARENT_PID_ENV)
    if not parent:
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:
        raise SystemExit("hil: the orchestrator is gone; not starting")


def announce_ready(**info) -> None:
    """Print the one ``ready [key=value ...]`` line an orchestrator waits for."""
    _status_line("ready", info)


def announce_done(**info) -> None:
    """Print ``done [key=value ...]`` once a node ran its steps (an orchestrator then knows the exit is the end)."""
    _status_line("done", info)


def _status_line(word: str, info: dict) -> None:
    words = " ".join(f"{k}={v}" for k, v in info.items())
    try:
        sys.stdout.write(f"{word} {words}\n" if words else f"{word}\n")
        sys.stdout.flush()
    except (BrokenPipeError, ValueError):
        pass


def setup_realtime(options: RealtimeOptions, name: str) -> dict:
    """Apply ``options`` to the calling thread; the report as a dict (``{}`` when disabled)."""
    if not options.enabled:
        return {}
    report = configure_realtime(priority=options.priority, cpu=options.cpu)
    for w in report.warnings:
        log.warning("%s: real-time setup: %s", name, w)
    return report.to_dict()


def aligned_start_s(period_s: float, phase: float, *, lead_periods: int = 2, now_ns: int | None = None) -> float:
    """Release time of slot 0 on the host-wide grid: ``(m + phase) P`` at least ``lead_periods`` ahead [s].

    ``m`` is an integer, ``P`` the period in whole ns, the time
    ``CLOCK_MONOTONIC`` (the clock every process of the host shares).
    """
    p = seconds_to_ns(period_s)
    now = time.monotonic_ns() if now_ns is None else now_ns
    t0 = (now // p + lead_periods) * p + round(phase * p)
    return t0 / _NS


def write_stats(path: str | os.PathLike | None, data: dict) -> None:
    """Write a node's exit statistics as JSON (atomically: ``path.tmp`` then rename)."""
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, p)


def _jsonable(x):
    if is_dataclass(x) and not isinstance(x, type):
        x = asdict(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and x != x:
        return None
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        return _jsonable(x.item())
    return x


def wait_fd(bus: can.BusABC) -> int | None:
    """A file descriptor to ``select`` on once ``recv(0)`` returned None, or None (poll instead)."""
    fn = getattr(bus, "wait_fileno", None)  # hil.can.embedded.EmbeddedBus
    try:
        return int(fn()) if fn is not None else int(bus.fileno())
    except (NotImplementedError, AttributeError, OSError, ValueError, TypeError):
        return None
