"""Bus specs: which python-can bus a process talks to, as one short string.

================================  ===================================================
``socketcan:vcan0``               Linux SocketCAN interface ``vcan0``.
``virtual:NAME``                  python-can's in-process ``virtual`` bus (unit tests).
``embedded:vcan0``                Channel ``vcan0`` of the embedded bus
                                  (:mod:`hil.can.embedded`); the broker address comes
                                  from ``@ADDRESS``, the ``address`` argument of
                                  :func:`open_bus` or the ``HIL_EMBEDDED_BUS``
                                  environment variable, in that order.
``embedded:vcan0@HOST:PORT``      The same with the broker address in the spec.
``embedded:vcan0@ADDR?key=FILE``  The same, authenticating with the run's secret in
                                  ``FILE`` (a 0600 key file, :mod:`hil.can.auth`);
                                  without ``?key=`` the secret comes from
                                  ``HIL_BUS_KEY_FILE`` / ``HIL_BUS_KEY_FD`` if set.
``auto:vcan0``                    SocketCAN if ``vcan0`` exists and is up, else embedded.
================================  ===================================================

The rig's default (:func:`default_bus_kind`): SocketCAN where both ``vcan0``
and ``vcan1`` exist and are up, else the embedded bus.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import can

from hil.can.embedded import EmbeddedBus, parse_address
from hil.errors import BusError, BusSpecError, ConfigError

__all__ = [
    "KINDS",
    "EMBEDDED_ADDRESS_ENV",
    "DEFAULT_CHANNELS",
    "BusSpec",
    "parse_bus_spec",
    "socketcan_available",
    "default_bus_kind",
    "resolve_bus_spec",
    "open_bus",
]

#: Bus kinds a spec may name.
KINDS = ("socketcan", "virtual", "embedded", "auto")
#: Environment variable with the embedded broker's address for child processes.
EMBEDDED_ADDRESS_ENV = "HIL_EMBEDDED_BUS"
#: The rig's segments: ECU side, plant side.
DEFAULT_CHANNELS = ("vcan0", "vcan1")

_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_IFNAMSIZ = 15  # Linux interface names are at most 15 characters
_IFF_UP = 0x1


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec.

    Attributes
    ----------
    kind
        One of :data:`KINDS`.
    channel
        Interface or segment name (``vcan0``).
    address
        Embedded broker address (``127.0.0.1:PORT`` or ``unix:PATH``), only
        for ``embedded``/``auto`` specs, ``None`` if not given in the spec.
    key_file
        Key file with the run's secret (``?key=FILE``), only for
        ``embedded``/``auto`` specs; ``None``: the environment's, if any.
    """

    kind: str
    channel: str
    address: str | None = None
    key_file: str | None = None

    def __str__(self) -> str:
        text = f"{self.kind}:{self.channel}"
        text = f"{text}@{self.address}" if self.address else text
        return f"{text}?key={self.key_file}" if self.key_file else text


def parse_bus_spec(text: str | BusSpec) -> BusSpec:
    """Parse ``KIND:CHANNEL[@ADDRESS][?key=FILE]``.

    Raises
    ------
    BusSpecError
        On a missing ``:``, an unknown kind, a bad channel name, a channel
        too long for a Linux interface (SocketCAN), an address on a kind that
        takes none, or a malformed/non-loopback address.
    """
    if isinstance(text, BusSpec):
        return text
    if not isinstance(text, str):
        raise BusSpecError(f"bus spec must be a string like 'socketcan:vcan0', got {text!r}")
    kind, sep, rest = text.strip().partition(":")
    if not sep:
        raise BusSpecError(f"bus spec {text!r} needs KIND:CHANNEL, KIND one of {', '.join(KINDS)}")
    kind = kind.lower()
    if kind not in KINDS:
        raise BusSpecError(f"bus spec {text!r}: unknown kind {kind!r}; use one of {', '.join(KINDS)}")
    rest, q, query = rest.partition("?")
    key_file = None
    if q:
        name, eq, value = query.partition("=")
        if name != "key" or not eq or not value:
            raise BusSpecError(f"bus spec {text!r}: the only option is ?key=FILE (the run's key file)")
        if kind not in ("embedded", "auto"):
            raise BusSpecError(f"bus spec {text!r}: only embedded/auto specs take ?key=FILE")
        key_file = value
    channel, at, address = rest.partition("@")
    if not _CHANNEL_RE.match(channel):
        raise BusSpecError(f"bus spec {text!r}: channel {channel!r} must be 1-64 of A-Z a-z 0-9 _ . -")
    if kind in ("socketcan", "auto") and len(channel) > _IFNAMSIZ:
        raise BusSpecError(f"bus spec {text!r}: a network interface name has at most {_IFNAMSIZ} characters")
    if at:
        if kind not in ("embedded", "auto"):
            raise BusSpecError(f"bus spec {text!r}: only embedded/auto specs take an @ADDRESS")
        try:
            parse_address(address)
        except ConfigError as exc:
            raise BusSpecError(f"bus spec {text!r}: {exc}") from None
    return BusSpec(kind=kind, channel=channel, address=address or None, key_file=key_file)


def socketcan_available(channel: str) -> bool:
    """Whether SocketCAN interface ``channel`` exists, is up and can be bound.

    Never raises: a kernel without ``AF_CAN`` (like this project's build
    machines) simply gives ``False``.
    """
    if not hasattr(socket, "AF_CAN") or not _CHANNEL_RE.match(channel) or len(channel) > _IFNAMSIZ:
        return False
    flags = Path("/sys/class/net") / channel / "flags"
    try:
        if not int(flags.read_text().strip(), 16) & _IFF_UP:
            return False
    except (OSError, ValueError):
        return False
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        sock.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        sock.close()


def default_bus_kind(channels: Sequence[str] = DEFAULT_CHANNELS) -> str:
    """``"socketcan"`` if every channel is an available SocketCAN interface, else ``"embedded"``."""
    return "socketcan" if all(socketcan_available(ch) for ch in channels) else "embedded"


def resolve_bus_spec(spec: str | BusSpec) -> BusSpec:
    """Replace an ``auto`` spec by ``socketcan`` or ``embedded`` on this machine."""
    spec = parse_bus_spec(spec)
    if spec.kind != "auto":
        return spec
    if socketcan_available(spec.channel):
        return BusSpec("socketcan", spec.channel)
    return BusSpec("embedded", spec.channel, spec.address, spec.key_file)


def open_bus(spec: str | BusSpec, *, address: str | None = None, receive_own_messages: bool = False,
             **kwargs) -> can.BusABC:
    """Open the python-can bus a spec names.

    Parameters
    ----------
    spec
        Bus spec (see the module docs) or a :class:`BusSpec`.
    address
        Embedded broker address if the spec has none (else ``HIL_EMBEDDED_BUS``).
    receive_own_messages
        Also receive this bus's own frames.
    **kwargs
        Passed on to the python-can bus (e.g. ``can_filters``).

    Returns
    -------
    can.BusABC

    Raises
    ------
    BusSpecError
        On a malformed spec.
    BusError
        If the bus cannot be opened (no such SocketCAN interface, no broker).
    """
    spec = resolve_bus_spec(spec)
    if spec.kind == "virtual":
        return can.Bus(interface="virtual", channel=spec.channel, receive_own_messages=receive_own_messages,
                       **kwargs)
    if spec.kind == "socketcan":
        try:
            return can.Bus(interface="socketcan", channel=spec.channel,
                           receive_own_messages=receive_own_messages, **kwargs)
        except (OSError, can.CanError, ImportError) as exc:
            raise BusError(f"cannot open SocketCAN {spec.channel}: {exc}") from exc
    where = spec.address or address or os.environ.get(EMBEDDED_ADDRESS_ENV)
    if not where:
        raise BusError(
            f"embedded bus {spec.channel}: no broker address (give embedded:{spec.channel}@HOST:PORT, "
            f"address=..., or set {EMBEDDED_ADDRESS_ENV}; hil run starts the broker)"
        )
    try:
        parse_address(where)
    except ConfigError as exc:
        raise BusSpecError(str(exc)) from None
    return EmbeddedBus(spec.channel, address=where, receive_own_messages=receive_own_messages,
                       key_file=spec.key_file, **kwargs)
