"""The driving loop of a rig node process: buses in and out, the real-time clock, timing, a clean stop.

The node objects (:class:`~hil.rig.plant.PlantNode`, :class:`~hil.rig.ecu.EcuNode`,
:class:`~hil.rig.gateway.Gateway`) are pure and time-injected; this module is
what turns one of them into an OS process (``hil plant``, ``hil ecu``,
``hil gateway``). It owns everything the objects do not: the buses, the
clock, the scheduler, signals, the ``ready`` line and the exit statistics.

Real time (``clock = "realtime"``)
----------------------------------
**Plant and ECU** (:func:`run_node_realtime`): a
:class:`~hil.rt.loop.PeriodicLoop` (``catch_up``: simulated time keeps up
with the clock) on a :class:`~hil.rt.clock.MonotonicClock` with a short spin.
Each cycle ``k`` at deadline ``t_k``: drain the bus (``recv(timeout=0)``)
into ``node.on_frame(msg, now)``, report the loop's figures
(``report_loop``), send ``node.step(k, t_k)`` in order, and every 100 cycles
send the recorded cycles to the logger (:class:`~hil.mcaplog.timing.TimingSink`).
The loop ends when the node is STOPPED (``RIG_CONTROL`` STOP; the step that
sees it still sends the STOPPED heartbeat) or on SIGINT/SIGTERM.

*Phase.* Every node's slots lie on one grid of ``CLOCK_MONOTONIC`` (shared
by all processes of the host): slot ``k`` is released at ``(m + k) P + φ P``
for an integer ``m``, with the phase ``φ`` in periods (plant 0, ECU
:data:`ECU_PHASE`). So the ECU wakes ``φ P`` after the plant has published
``x[n]``, long enough for the frame to cross the gateway, and its command
reaches the plant before the plant's next step: plant -> ECU -> plant within
one period, the case in which the rig reproduces the simulator's timing
(docs/rig.md). With unaligned loops the ECU would wait a uniformly
distributed fraction of a period on top.

**Gateway** (:func:`run_gateway_realtime`): event driven. It sleeps in
``select`` on both buses until the earlier of the next loop deadline (a
1 kHz housekeeping tick: heartbeat every 100 ms, timing) and
``gateway.next_release_s()``, both absolute times on ``CLOCK_MONOTONIC``;
on a frame it schedules it at once (``on_frame(msg, direction, now)``), on a
due release it sends (``due(now)`` with ``now`` read just before sending, so
the applied delays include the wake-up latency). The tick is a
:class:`~hil.rt.loop.PeriodicLoop` (``skip``) whose clock's *sleep* is this
service loop (:class:`_BridgeClock`), so the tick's wake latency, deadline
misses and timing datagrams are those of any other node.

Lockstep (``clock = "lockstep"``)
---------------------------------
The per-step protocol of docs/rig.md over the real bus, in simulated time
``t_k = k dt`` (:mod:`hil.run.process_lockstep`):
the plant steps, the gateway forwards after the plant's last frame
(``TRACKING_AUX``) and closes the step with ``RIG_SYNC``, the ECU answers
after it, the gateway forwards after the ECU's last frame (``STEERING_CMD``)
and closes with ``RIG_SYNC``, then the plant's next step. Every wait has the
wall-clock timeout ``stall_timeout_s``: a peer that does not answer raises a
:class:`~hil.errors.SimulationError` naming it. The nodes stop after
``n_steps`` by themselves.

Process hygiene
---------------
:func:`install_stop_handlers` turns SIGINT/SIGTERM into a stop event (the
loop finishes its cycle, sends the rest of its timing, writes its
statistics). :func:`die_with_parent` asks the kernel to send SIGTERM when
the orchestrator dies (``PR_SET_PDEATHSIG``), so a killed ``hil run`` leaves
no node behind. :func:`announce_ready` prints the one ``ready`` line an
orchestrator waits for.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import os
import select
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path

import can

from hil.can.enums import NodeState, RigCommand
from hil.errors import ConfigError
from hil.rt.clock import RECOMMENDED_SPIN_S, MonotonicClock, seconds_to_ns
from hil.rt.loop import PeriodicLoop
from hil.rt.setup import configure_realtime
from hil.run.children import PARENT_PID_ENV
from hil.run.bus_io import batch_sender as _batch_sender, receiver as _receiver
from hil.run.process_lockstep import Stopped, run_gateway_lockstep, run_node_lockstep

__all__ = [
    "ECU_PHASE",
    "PARENT_PID_ENV",
    "RealtimeOptions",
    "announce_ready",
    "announce_done",
    "die_with_parent",
    "install_stop_handlers",
    "aligned_start_s",
    "run_node_realtime",
    "run_gateway_realtime",
    "write_stats",
    "Stopped",
    "run_node_lockstep",
    "run_gateway_lockstep",
]

log = logging.getLogger("hil.rig")

#: Phase of the ECU's loop behind the plant's, in periods (see the module docstring).
ECU_PHASE = 0.5
#: Most frames one drain takes from a bus in one cycle (a flood cannot starve the step).
MAX_DRAIN = 2000
#: Cycles between two timing datagrams (100 ms at 1 kHz).
TIMING_EVERY = 100
#: Period of the gateway's housekeeping tick [s] when none is given.
GATEWAY_TICK_S = 1e-3

_NS = 1_000_000_000
_PR_SET_PDEATHSIG = 1


# --------------------------------------------------------------------------- process hygiene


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


def install_stop_handlers() -> threading.Event:
    """SIGINT and SIGTERM set the returned event (the loop then ends after its cycle)."""
    stop = threading.Event()

    def handler(signum, frame) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    return stop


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


def _wait_fd(bus: can.BusABC) -> int | None:
    """A file descriptor to ``select`` on once ``recv(0)`` returned None, or None (poll instead)."""
    fn = getattr(bus, "wait_fileno", None)  # hil.can.embedded.EmbeddedBus
    try:
        return int(fn()) if fn is not None else int(bus.fileno())
    except (NotImplementedError, AttributeError, OSError, ValueError, TypeError):
        return None


# --------------------------------------------------------------------------- plant and ECU, real time


def run_node_realtime(
    node,
    bus: can.BusABC,
    *,
    name: str,
    options: RealtimeOptions,
    stop: threading.Event,
    n_steps: int | None = None,
    timing_to: str | None = None,
    on_ready=None,
) -> dict:
    """Drive a :class:`~hil.rig.node.RigNode` on its real-time loop until STOPPED, ``n_steps`` run steps or ``stop``.

    Parameters
    ----------
    node
        The plant or ECU object.
    bus
        Its segment.
    name
        Node name (``plant``, ``ecu``): timing topic and messages.
    options
        Real-time setup, spin and phase.
    stop
        Set by SIGINT/SIGTERM.
    n_steps
        Run steps after which the node stops by itself (the next slot sends its STOPPED
        heartbeat); ``None``: until ``RIG_CONTROL`` STOP.
    timing_to
        The logger's timing address (``hil log``'s ``ready`` line); ``None`` sends none.
    on_ready
        Called once the loop is about to start.

    Returns
    -------
    dict
        Exit statistics: the node's counters, the loop's figures, the real-time report;
        ``exit_reason`` is ``done`` (``n_steps`` run), ``stopped`` (STOP) or ``signal``.
    """
    from hil.mcaplog.timing import TimingSink

    rt = setup_realtime(options, name)
    clock = MonotonicClock(spin_s=options.spin_s)
    loop = PeriodicLoop(node.dt_s, clock, name=name, on_overrun="catch_up")
    sink = TimingSink(name, timing_to)
    recv, send_all = _receiver(bus, name), _batch_sender(bus, name)
    on_frame, step, report = node.on_frame, node.step, node.report_loop
    now_s = clock.now_s
    start_s = aligned_start_s(node.dt_s, options.phase)
    if on_ready is not None:
        on_ready()
    reason = "signal"
    try:
        for k, t_s in loop.cycles(stop_event=stop, start_s=start_s):
            now = now_s()
            for _ in range(MAX_DRAIN):
                msg = recv(0)
                if msg is None:
                    break
                on_frame(msg, now)
            report(deadline_misses=loop.deadline_misses, wake_latency_max_s=loop.last_latency_ns / _NS)
            send_all(step(k, t_s))
            if k % TIMING_EVERY == 0:
                sink.publish_loop(loop)
            if node.state == NodeState.STOPPED:
                if reason != "done":
                    reason = "stopped"
                break
            if n_steps is not None and node.running and node.run_step >= n_steps - 1:
                node.stop()  # the next slot sends the STOPPED heartbeat, then the loop ends
                reason = "done"
    finally:
        sink.publish_loop(loop)
        sink.close()
    return {
        "node": name,
        "clock": "realtime",
        "exit_reason": reason,
        "steps": node.run_step + 1,
        "n_steps": n_steps,
        "stats": node.stats,
        "loop": loop.stats().to_dict(),
        "phase": options.phase,
        "spin_s": options.spin_s,
        "realtime": rt,
        "timing": {"batches_sent": sink.batches_sent, "send_errors": sink.send_errors,
                   "cycles_dropped": sink.cycles_dropped},
    }


# --------------------------------------------------------------------------- gateway, real time


class _Bridge:
    """The gateway's service loop: receive on both buses, release what is due."""

    def __init__(self, gateway, ecu_bus: can.BusABC, plant_bus: can.BusABC, spin_s: float) -> None:
        self.gw = gateway
        self.recv = {"fwd": _receiver(ecu_bus, "gateway"), "back": _receiver(plant_bus, "gateway")}
        self.send = {"plant": _batch_sender(plant_bus, "gateway"), "ecu": _batch_sender(ecu_bus, "gateway")}
        fds = [_wait_fd(ecu_bus), _wait_fd(plant_bus)]
        self.fds = [fd for fd in fds if fd is not None]
        self.poll_s = None if len(self.fds) == 2 else 2e-4  # a bus without a descriptor is polled
        self.spin_ns = seconds_to_ns(spin_s)
        control = gateway.db.get_message_by_name("RIG_CONTROL")
        self._control, self._control_id = control, control.frame_id
        self.started = False

    def _watch_control(self, msg: can.Message, now_s: float) -> None:
        # The run's t = 0 (a delay trace's origin) is the first RIG_CONTROL START the gateway sees.
        try:
            command = self._control.decode(bytes(msg.data), decode_choices=False)["COMMAND"]
        except Exception:  # noqa: BLE001 - a bad frame is the receivers' business
            return
        if int(command) == RigCommand.START:
            self.gw.start_s = now_s
            self.started = True

    def service(self) -> None:
        """Drain both buses into the gateway, then send every due frame."""
        gw = self.gw
        for direction in ("fwd", "back"):
            recv = self.recv[direction]
            for _ in range(MAX_DRAIN):
                msg = recv(0)
                if msg is None:
                    break
                now_s = time.monotonic_ns() / _NS
                if not self.started and msg.arbitration_id == self._control_id:
                    self._watch_control(msg, now_s)
                gw.on_frame(msg, direction, now_s)
        out = gw.due(time.monotonic_ns() / _NS)
        if out:
            fwd = [m for d, m in out if d == "fwd"]
            back = [m for d, m in out if d == "back"]
            if fwd:
                self.send["plant"](fwd)
            if back:
                self.send["ecu"](back)

    def service_until(self, t_ns: int) -> None:
        """Serve frames and releases until ``t_ns`` (absolute, CLOCK_MONOTONIC)."""
        now = time.monotonic_ns
        while True:
            self.service()
            n = now()
            if n >= t_ns:
                return
            nxt = self.gw.next_release_s()
            wake = t_ns if nxt is None else min(t_ns, round(nxt * _NS))
            wait = wake - n
            if wait <= 0:
                continue
            if wait > self.spin_ns:
                timeout = (wait - self.spin_ns) / _NS
                if self.poll_s is not None:
                    timeout = min(timeout, self.poll_s)
                try:
                    select.select(self.fds, [], [], timeout)
                except InterruptedError:
                    pass
            else:
                while now() < wake:  # a release within the spin window: busy-wait for it
                    pass


class _BridgeClock:
    """A clock for the gateway's tick loop whose sleep is the bridge's service loop."""

    spin_s = 0.0

    def __init__(self, bridge: _Bridge) -> None:
        self.bridge = bridge
        self.now_ns = time.monotonic_ns

    def now_s(self) -> float:
        return time.monotonic_ns() / _NS

    def sleep_until_ns(self, t_ns: int) -> None:
        self.bridge.service_until(t_ns)

    def sleep_until(self, t_s: float) -> None:
        self.sleep_until_ns(seconds_to_ns(t_s))


def run_gateway_realtime(
    gateway,
    ecu_bus: can.BusABC,
    plant_bus: can.BusABC,
    *,
    options: RealtimeOptions,
    stop: threading.Event,
    tick_s: float = GATEWAY_TICK_S,
    timing_to: str | None = None,
    on_ready=None,
) -> dict:
    """Bridge the ECU and plant segments through a real-time :class:`~hil.rig.gateway.Gateway` until ``stop``.

    Parameters
    ----------
    gateway
        The gateway object (real time: ``step_s=None``).
    ecu_bus, plant_bus
        The two segments (fwd frames come from ``ecu_bus``, back frames from ``plant_bus``).
    options
        Real-time setup; ``spin_s`` is the busy-wait before a release.
    stop
        Set by SIGINT/SIGTERM.
    tick_s
        Housekeeping tick [s]: heartbeat every 100 ms worth of ticks, timing datagrams.
    timing_to, on_ready
        As for :func:`run_node_realtime`.

    Returns
    -------
    dict
        Exit statistics, including ``gateway.stats.summary()`` (applied delays per direction).
    """
    from hil.mcaplog.timing import TimingSink

    rt = setup_realtime(options, "gateway")
    bridge = _Bridge(gateway, ecu_bus, plant_bus, options.spin_s)
    loop = PeriodicLoop(tick_s, _BridgeClock(bridge), name="gateway", on_overrun="skip")
    sink = TimingSink("gateway", timing_to)
    status_every = max(1, round(0.1 / tick_s))
    gateway.start_s = time.monotonic_ns() / _NS
    if on_ready is not None:
        on_ready()
    worst_ns = 0
    try:
        for k, _t in loop.cycles(stop_event=stop, start_s=aligned_start_s(tick_s, 0.0)):
            worst_ns = max(worst_ns, loop.last_latency_ns)
            if k % status_every == 0:
                frames = gateway.status_frames(deadline_misses=loop.deadline_misses,
                                               wake_latency_max_s=min(worst_ns / _NS, 0.0255))
                worst_ns = 0
                bridge.send["ecu"]([frames["ecu"]])
                bridge.send["plant"]([frames["plant"]])
            if k % TIMING_EVERY == 0:
                sink.publish_loop(loop)
        bridge.service()  # what arrived during the last tick
    finally:
        sink.publish_loop(loop)
        sink.close()
    stats = gateway.stats
    return {
        "node": "gateway",
        "clock": "realtime",
        "exit_reason": "signal",
        "gateway": stats.summary(),
        "frames_lost": stats.frames_lost,
        "pending_at_exit": gateway.pending(),
        "loop": loop.stats().to_dict(),
        "spin_s": options.spin_s,
        "realtime": rt,
        "timing": {"batches_sent": sink.batches_sent, "send_errors": sink.send_errors,
                   "cycles_dropped": sink.cycles_dropped},
    }


