"""The real-time driving loop of the gateway process: event driven between two buses, on absolute deadlines.

:func:`run_gateway_realtime` sleeps in ``select`` on both buses until the
earlier of the next loop deadline (a 1 kHz housekeeping tick: heartbeat every
100 ms, timing) and ``gateway.next_release_s()``, both absolute times on
``CLOCK_MONOTONIC``; on a frame it schedules it at once
(``on_frame(msg, direction, now)``), on a due release it sends (``due(now)``
with ``now`` read just before sending, so the applied delays include the
wake-up latency). The tick is a :class:`~hil.rt.loop.PeriodicLoop`
(``skip``) whose clock's *sleep* is this service loop (:class:`_BridgeClock`),
so the tick's wake latency, deadline misses and timing datagrams are those of
any other node.
"""

from __future__ import annotations

import select
import time

import can

from hil.can.enums import RigCommand
from hil.rt.clock import seconds_to_ns
from hil.rt.loop import PeriodicLoop, StopEvent
from hil.run.bus_io import batch_sender, receiver
from hil.run.hygiene import RealtimeOptions, aligned_start_s, setup_realtime, wait_fd
from hil.run.process import MAX_DRAIN, TIMING_EVERY

__all__ = ["run_gateway_realtime", "held_at_exit", "GATEWAY_TICK_S"]

#: Period of the gateway's housekeeping tick [s] when none is given.
GATEWAY_TICK_S = 1e-3

_NS = 1_000_000_000


def held_at_exit(gateway, now_s: float | None = None) -> dict:
    """What a gateway still holds when it stops, for its exit statistics.

    ``pending_at_exit``: every frame still queued; ``pending_at_exit_by_direction``: those already due at
    ``now_s`` (the time it stopped; default now) -- held past their release, never delivered: lost;
    ``in_flight_at_exit_by_direction``: those not due yet (the run ended before their release).
    """
    now_s = time.monotonic_ns() / _NS if now_s is None else now_s
    due = {d: gateway.pending(d, due_by_s=now_s) for d in ("fwd", "back")}
    return {"pending_at_exit": gateway.pending(), "pending_at_exit_by_direction": due,
            "in_flight_at_exit_by_direction": {d: gateway.pending(d) - due[d] for d in ("fwd", "back")}}


class _Bridge:
    """The gateway's service loop: receive on both buses, release what is due."""

    def __init__(self, gateway, ecu_bus: can.BusABC, plant_bus: can.BusABC, spin_s: float) -> None:
        self.gw = gateway
        self.recv = {"fwd": receiver(ecu_bus, "gateway"), "back": receiver(plant_bus, "gateway")}
        self.send = {"plant": batch_sender(plant_bus, "gateway"), "ecu": batch_sender(ecu_bus, "gateway")}
        fds = [wait_fd(ecu_bus), wait_fd(plant_bus)]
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
    stop: StopEvent,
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
        Set by the stop signals (:func:`hil.rt.stop.install_stop_handlers`).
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
        **held_at_exit(gateway),
        "loop": loop.stats().to_dict(),
        "spin_s": options.spin_s,
        "realtime": rt,
        "timing": {"batches_sent": sink.batches_sent, "send_errors": sink.send_errors,
                   "cycles_dropped": sink.cycles_dropped},
    }
