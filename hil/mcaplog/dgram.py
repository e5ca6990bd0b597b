"""The loopback datagram sockets the logger and the live server listen on (timing batches, the live feed).

One rule for both: the embedded bus's address syntax and loopback-only check
(:func:`hil.can.wire.parse_address`), a receive buffer asked of the kernel, a
stale Unix socket file replaced, the bound address given back in the same
syntax, and the file removed again on close.
"""

from __future__ import annotations

import os
import socket

from hil.errors import ConfigError

__all__ = ["bind_dgram", "close_dgram"]


def bind_dgram(sock: socket.socket, sockaddr, *, rcvbuf_bytes: int, what: str, address: str
               ) -> tuple[str | None, str]:
    """Bind an opened datagram socket; ``(unix path or None, bound address)``.

    Raises
    ------
    ConfigError
        ``cannot bind the <what> at <address>: ...`` (the socket is closed).
    """
    unix_path = sockaddr if sock.family == socket.AF_UNIX else None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
    except OSError:
        pass
    try:
        if unix_path:
            try:
                os.unlink(unix_path)
            except FileNotFoundError:
                pass
        sock.bind(sockaddr)
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot bind the {what} at {address}: {exc}") from exc
    if unix_path:
        return unix_path, f"unix:{unix_path}"
    host, port = sock.getsockname()[:2]
    return None, f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def close_dgram(sock: socket.socket | None, unix_path: str | None) -> None:
    """Close the socket and remove its Unix socket file, if any."""
    if sock is None:
        return
    sock.close()
    if unix_path:
        try:
            os.unlink(unix_path)
        except OSError:
            pass
