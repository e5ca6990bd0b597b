"""The run's secret: where a process finds it, the keys derived from it, the broker's challenge-response.

The secret
----------
One secret per run (``hil run`` makes it; by hand: :func:`write_key_file`),
at least 16 bytes, found by :func:`load_secret` in this order:

1. a key file named in the bus spec (``embedded:vcan0@127.0.0.1:5000?key=/run/x/bus.key``);
2. the file named by ``HIL_BUS_KEY_FILE`` (:data:`KEY_FILE_ENV`);
3. the descriptor number in ``HIL_BUS_KEY_FD`` (:data:`KEY_FD_ENV`), a pipe
   or file inherited from the parent (read once per process, then cached).

A key file must be a regular file owned by the user, readable by nobody
else (mode 0600 or 0400, as ssh requires of private keys); its content, with
a trailing newline removed, is the secret (:func:`write_key_file` writes 32
random bytes as 64 hex digits). No secret anywhere: the bus stays open, as
before (hand use), and the broker says so.

Derived keys
------------
Each use has its own key, ``derive_key(secret, purpose) = HMAC-SHA256(secret,
"hil-v1 " + purpose)`` (one HMAC block, a KDF in the style of HKDF-Expand):
``"bus-auth"`` for the broker handshake, ``"secoc"`` for the MAC on
``RIG_CONTROL`` (:mod:`hil.can.secoc`). A key never authenticates two things.

Broker handshake (HMAC-SHA256 challenge-response, mutual)
----------------------------------------------------------
::

    client -> broker   HILCAN2 <channel> <receive_own 0|1> <nc>\\n         nc: 16 random bytes, hex
    broker -> client   AUTH <nb> <broker_proof>\\n                        (or OPEN\\n: no key, joined)
    client -> broker   PROOF <client_proof>\\n
    broker -> client   OK\\n                                              (or DENIED\\n, then close)

``broker_proof = HMAC(K, "broker" | nc | nb | channel)`` and ``client_proof
= HMAC(K, "client" | nc | nb | channel | receive_own)`` with ``K =
derive_key(secret, "bus-auth")``, compared in constant time. Fresh nonces on
both sides: a recorded handshake cannot be replayed, and a client with a key
refuses a broker that cannot prove it holds the key too (or is open).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from hil.errors import ConfigError

__all__ = ["KEY_FILE_ENV", "KEY_FD_ENV", "MIN_SECRET_BYTES", "NONCE_BYTES", "read_key_file", "write_key_file",
           "read_key_fd", "load_secret", "derive_key", "broker_proof", "client_proof", "verify"]

#: Environment variable naming the run's key file.
KEY_FILE_ENV = "HIL_BUS_KEY_FILE"
#: Environment variable naming an inherited descriptor that holds the run's secret.
KEY_FD_ENV = "HIL_BUS_KEY_FD"
#: Shortest secret accepted [bytes].
MIN_SECRET_BYTES = 16
#: Length of each handshake nonce [bytes].
NONCE_BYTES = 16
_fd_cache: dict[int, bytes] = {}


def _checked_secret(data: bytes, where: str) -> bytes:
    data = data[:-1] if data.endswith(b"\n") else data
    data = data[:-1] if data.endswith(b"\r") else data
    if len(data) < MIN_SECRET_BYTES:
        raise ConfigError(f"{where}: the secret has {len(data)} bytes, at least {MIN_SECRET_BYTES} needed")
    return data


def read_key_file(path: str | os.PathLike) -> bytes:
    """The secret in a key file (see the module docs).

    Raises
    ------
    ConfigError
        Missing or unreadable, not a regular file, not owned by this user,
        readable or writable by group or others, or shorter than 16 bytes.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError as exc:
        raise ConfigError(f"bus key file {p}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"bus key file {p} is not a regular file")
        if st.st_uid != os.geteuid():
            raise ConfigError(f"bus key file {p} is not owned by this user (uid {os.geteuid()})")
        if st.st_mode & 0o077:
            raise ConfigError(f"bus key file {p} has mode {stat.S_IMODE(st.st_mode):04o}: group and others must "
                              f"have no access (chmod 600 {p})")
        data = b""
        while len(data) <= 4096:
            part = os.read(fd, 4097 - len(data))
            if not part:
                break
            data += part
    finally:
        os.close(fd)
    if len(data) > 4096:
        raise ConfigError(f"bus key file {p} is larger than 4096 bytes; is it a key?")
    return _checked_secret(data, f"bus key file {p}")


def write_key_file(path: str | os.PathLike, secret: bytes | None = None) -> bytes:
    """Create a new key file (mode 0600, never overwriting one) and return its secret.

    ``secret`` defaults to 32 random bytes, written as 64 hex digits and a newline.

    Raises
    ------
    ConfigError
        If the file exists or cannot be created.
    """
    secret = secrets.token_hex(32).encode() if secret is None else _checked_secret(bytes(secret), "secret")
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise ConfigError(f"cannot create bus key file {p}: {exc.strerror or exc}") from None
    try:
        os.write(fd, secret + b"\n")
    finally:
        os.close(fd)
    return secret


def read_key_fd(fd: int) -> bytes:
    """The secret held by an inherited descriptor (read to its end once; cached for the process)."""
    if fd in _fd_cache:
        return _fd_cache[fd]
    chunks, size = [], 0
    try:
        if stat.S_ISREG(os.fstat(fd).st_mode):
            os.lseek(fd, 0, os.SEEK_SET)
        while size <= 4096:
            part = os.read(fd, 4097 - size)
            if not part:
                break
            chunks.append(part)
            size += len(part)
    except OSError as exc:
        raise ConfigError(f"{KEY_FD_ENV}={fd}: cannot read the secret: {exc.strerror or exc}") from None
    _fd_cache[fd] = _checked_secret(b"".join(chunks)[:4097], f"{KEY_FD_ENV}={fd}")
    return _fd_cache[fd]


def load_secret(key_file: str | os.PathLike | None = None, *, environ=None) -> bytes | None:
    """The run's secret: ``key_file``, else ``HIL_BUS_KEY_FILE``, else ``HIL_BUS_KEY_FD``, else ``None``.

    Raises
    ------
    ConfigError
        A named file or descriptor that does not hold a valid secret (never
        silently ignored: a process told to authenticate must not run open).
    """
    env = os.environ if environ is None else environ
    if key_file:
        return read_key_file(key_file)
    if env.get(KEY_FILE_ENV):
        return read_key_file(env[KEY_FILE_ENV])
    fd_text = env.get(KEY_FD_ENV)
    if fd_text:
        if not fd_text.isdigit():
            raise ConfigError(f"{KEY_FD_ENV}={fd_text!r} is not a descriptor number")
        return read_key_fd(int(fd_text))
    return None


def derive_key(secret: bytes, purpose: str) -> bytes:
    """``HMAC-SHA256(secret, "hil-v1 " + purpose)``: the key of one use of the secret."""
    return hmac.new(secret, b"hil-v1 " + purpose.encode(), hashlib.sha256).digest()


def broker_proof(key: bytes, nc: bytes, nb: bytes, channel: str) -> bytes:
    """The broker's answer to the client's nonce (``key`` = ``derive_key(secret, "bus-auth")``)."""
    return hmac.new(key, b"broker|" + nc + nb + channel.encode(), hashlib.sha256).digest()


def client_proof(key: bytes, nc: bytes, nb: bytes, channel: str, receive_own: bool) -> bytes:
    """The client's answer to the broker's nonce."""
    return hmac.new(key, b"client|" + nc + nb + channel.encode() + (b"1" if receive_own else b"0"),
                    hashlib.sha256).digest()


def verify(expected: bytes, got_hex: str) -> bool:
    """Constant-time comparison of a proof with its hex text as received."""
    try:
        got = bytes.fromhex(got_hex)
    except ValueError:
        return False
    return hmac.compare_digest(expected, got)
