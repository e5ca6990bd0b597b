"""Bus senders and receivers of the node processes: bus errors become one-line :class:`BusError`."""

from __future__ import annotations

import can

from hil.errors import BusError

__all__ = ["sender", "batch_sender", "receiver"]


def sender(bus: can.BusABC, name: str):
    send = bus.send

    def send_frame(msg: can.Message) -> None:
        try:
            send(msg)
        except (can.CanError, OSError) as exc:
            raise BusError(f"{name}: sending on {bus.channel_info}: {exc}") from exc

    return send_frame


def batch_sender(bus: can.BusABC, name: str):
    """``send_all(frames)``: one write for all of them where the bus can (the embedded bus), else one by one."""
    many = getattr(bus, "send_many", None)
    if many is None:
        one = sender(bus, name)

        def send_all(frames) -> None:
            for f in frames:
                one(f)

        return send_all

    def send_all(frames) -> None:
        try:
            many(frames)
        except (can.CanError, OSError) as exc:
            raise BusError(f"{name}: sending on {bus.channel_info}: {exc}") from exc

    return send_all


def receiver(bus: can.BusABC, name: str):
    recv = bus.recv

    def recv_frame(timeout: float | None) -> can.Message | None:
        try:
            return recv(timeout)
        except (can.CanError, OSError) as exc:
            raise BusError(f"{name}: receiving on {bus.channel_info}: {exc}") from exc

    return recv_frame
