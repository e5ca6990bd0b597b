"""The embedded bus's wire format: records, their validity rule, the hello lines, broker addresses.

One record per CAN frame, in both directions, little-endian::

    float64 timestamp_s | uint32 arbitration_id | uint8 flags | uint8 dlc | uint8 n | n data bytes

``flags``: bit 0 extended ID, 1 remote, 2 error, 3 FD, 4 bit-rate switch,
5 error-state indicator; bits 6 and 7 are reserved (0). The sender writes
timestamp 0; the broker stamps its receive time (``time.time()``).

A record is **valid** (:func:`check_record`) when it is a frame a CAN
controller could put on the bus:

=================  ==========================================================
reason             rejected when
=================  ==========================================================
``oversize``       ``n > 64`` (no CAN frame carries more)
``bad_flags``      a reserved bit set; BRS or ESI without FD; a remote FD frame
``bad_id``         an 11-bit ID above 0x7FF, a 29-bit ID above 0x1FFFFFFF
``classic_length`` a classic (non-FD) frame with ``n > 8``
``fd_length``      an FD frame whose ``n`` is not one of 0..8, 12, 16, 20, 24, 32, 48, 64
``dlc_mismatch``   ``dlc != n`` for a data frame; ``n != 0`` or ``dlc > 8`` for a remote frame
=================  ==========================================================

The broker drops and counts invalid records (never forwards them); the
client drops and counts any it receives (a broker of an older version).
Records are length-prefixed, so an invalid record never desynchronises the
stream: whatever bytes a client sends, the broker reads them as a sequence
of records and rejects the invalid ones.
"""

from __future__ import annotations

import ipaddress
import re
import socket
import struct

from hil.errors import ConfigError

__all__ = ["HEADER", "HEADER_SIZE", "FLAG_BITS", "REJECT_REASONS", "FD_LENGTHS", "CHANNEL_RE",
           "HELLO_V1", "HELLO_V2", "check_record", "pack_flags", "parse_address"]

#: Record header: timestamp, arbitration id, flags, dlc, data length.
HEADER = struct.Struct("<dIBBB")
HEADER_SIZE = HEADER.size
TIMESTAMP = struct.Struct("<d")
F_EXT, F_RTR, F_ERR, F_FD, F_BRS, F_ESI = (1 << i for i in range(6))
#: Every defined flag bit.
FLAG_BITS = F_EXT | F_RTR | F_ERR | F_FD | F_BRS | F_ESI
#: Data lengths a CAN FD frame can have.
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
#: Why :func:`check_record` rejects a record, in the order it checks.
REJECT_REASONS = ("oversize", "bad_flags", "bad_id", "classic_length", "fd_length", "dlc_mismatch")
#: Channel (segment) names.
CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
#: Open hello (no authentication): ``HILCAN1 <channel> <receive_own 0|1>\n`` -> ``OK\n``.
HELLO_V1 = "HILCAN1"
#: Hello of the challenge-response handshake (:mod:`hil.can.auth`).
HELLO_V2 = "HILCAN2"


def check_record(arbitration_id: int, flags: int, dlc: int, n: int) -> str | None:
    """The reason a record is invalid (one of :data:`REJECT_REASONS`), or ``None`` if it is a valid frame."""
    if n > 64:
        return "oversize"
    fd = flags & F_FD
    if flags & ~FLAG_BITS or (not fd and flags & (F_BRS | F_ESI)) or (fd and flags & F_RTR):
        return "bad_flags"
    if arbitration_id > (0x1FFFFFFF if flags & F_EXT else 0x7FF):
        return "bad_id"
    if not fd and n > 8:
        return "classic_length"
    if fd and n not in FD_LENGTHS:
        return "fd_length"
    if flags & F_RTR:
        if n or dlc > 8:
            return "dlc_mismatch"
    elif dlc != n:
        return "dlc_mismatch"
    return None


def pack_flags(msg) -> int:
    """The ``flags`` byte of a :class:`can.Message`."""
    return ((F_EXT if msg.is_extended_id else 0) | (F_RTR if msg.is_remote_frame else 0)
            | (F_ERR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
            | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0))


def parse_address(address: str) -> tuple[int, object]:
    """Split a broker address into a socket family and a socket address.

    Parameters
    ----------
    address
        ``"HOST:PORT"`` with a loopback host (``127.0.0.1``, ``localhost``,
        ``[::1]``) or ``"unix:PATH"``.

    Returns
    -------
    tuple
        ``(family, sockaddr)`` for :func:`socket.socket` / ``connect``.

    Raises
    ------
    ConfigError
        On a malformed address or a host that is not a loopback address.
    """
    if address.startswith("unix:"):
        path = address[len("unix:") :]
        if not path:
            raise ConfigError("embedded bus address 'unix:' needs a socket path")
        return socket.AF_UNIX, path
    host, sep, port_text = address.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"embedded bus address {address!r} is not HOST:PORT or unix:PATH")
    host = host.strip("[]")
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"embedded bus host {host!r} is not an IP address") from None
    if not ip.is_loopback:
        raise ConfigError(f"embedded bus host {host} is not a loopback address; the bus stays on this machine")
    family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
    return family, (host, int(port_text))
