"""SecOC-style authentication of ``RIG_CONTROL``: a truncated MAC over the payload and a freshness value.

Modelled on AUTOSAR SecOC (Secure Onboard Communication) profiles, which
carry a truncated freshness value and a truncated MAC in the secured PDU
(profile 1: 8-bit FV + 24-bit CMAC; here: 16-bit FV + 32-bit HMAC, the room
``RIG_CONTROL`` has once ``SCENARIO_ID``/``RUN_ID`` are gone — a per-run key
already binds a frame to its run).

Layout (``RIG_CONTROL``, 8 bytes): ``CRC8`` 0|8, ``COUNTER`` 8|4 (E2E
Profile 1), ``COMMAND`` 12|4, ``FRESHNESS`` 16|16, ``MAC`` 32|32.

MAC
    ``MAC = HMAC-SHA256(K, DataID_be16 | authentic | FV_be64)[:4]`` read as a
    big-endian uint32, with ``K = derive_key(secret, "secoc")``
    (:mod:`hil.can.auth`), ``DataID`` the message's ``HilE2EDataID``,
    (``derive_key(secret, "secoc " + segment)`` per segment), ``authentic`` the 8-byte payload with the ``CRC8``, ``COUNTER``,
    ``FRESHNESS`` and ``MAC`` bits zeroed (so the MAC covers every other
    signal, whatever the layout), and ``FV`` the full 64-bit freshness value.
    32 bits: a forger's chance per frame is 2^-32 (one success expected in
    about 136 years at one forged frame per millisecond).
Freshness
    The sender counts the ``RIG_CONTROL`` frames it sends on each segment:
    ``FV = 1, 2, ...`` (64 bits, never wrapping in a run), and sends its low
    16 bits. Each segment has its own key (``control_key(..., segment=)``), so a
    frame of one segment replayed on the other fails its MAC. A receiver keeps the last full value it accepted, ``L``
    (0 at the start), rebuilds the received one as the smallest value above
    ``L`` with those low bits, and accepts the frame only if that value is at
    most :data:`ACCEPT_WINDOW` above ``L`` and the MAC matches; then ``L``
    becomes it. A replayed frame rebuilds to ``L + 65536``-ish and fails the
    window (``stale_freshness``); a forged one fails the MAC (``bad_mac``).
    The window allows frames lost in between (the orchestrator sends about 10
    per second per segment).
No key
    The sender puts ``MAC = 0`` (and still counts ``FRESHNESS``); a node
    without a key accepts any ``RIG_CONTROL`` (hand use, docker compose).

:func:`control_key` also gives a *non-secret* key from a run id, which binds
frames to their run as the old ``RUN_ID`` did (a command of another run is
refused) without authenticating anything: whoever can read a process's
command line knows the id. A run secret always wins over it.
"""

from __future__ import annotations

import hashlib
import hmac

from cantools.database.can import Database

from hil.can.auth import derive_key
from hil.can.codec import e2e_layout, encode_payload

__all__ = ["MAC_BITS", "FRESHNESS_BITS", "ACCEPT_WINDOW", "SECURED_MESSAGES", "REJECT_REASONS", "control_key",
           "SecOCSigner", "SecOCVerifier"]

#: Length of the transmitted (truncated) MAC [bits].
MAC_BITS = 32
#: Length of the transmitted (truncated) freshness value [bits].
FRESHNESS_BITS = 16
#: Largest advance of the full freshness value a receiver accepts [frames].
ACCEPT_WINDOW = 1024
#: Messages that carry FRESHNESS and MAC.
SECURED_MESSAGES = ("RIG_CONTROL",)
#: Why a verifier refuses a frame.
REJECT_REASONS = ("bad_mac", "stale_freshness")
_FV_MOD = 1 << FRESHNESS_BITS


def control_key(secret: bytes | None = None, run_id: int | None = None, segment: str | None = None) -> bytes | None:
    """The MAC key of ``RIG_CONTROL``: from the run's secret, else (binding only) from a run id, else ``None``.

    ``segment`` (``"ecu"``, ``"plant"``) gives each segment its own key, so that a frame sent on one
    segment cannot be replayed on the other (where its freshness could still be new).
    """
    purpose = "secoc" if segment is None else f"secoc {segment}"
    if secret:
        return derive_key(secret, purpose)
    if run_id is not None:
        return derive_key(b"hil run id " + int(run_id).to_bytes(8, "big", signed=False), purpose)
    return None


class _Secured:
    def __init__(self, db: Database, name: str, key: bytes | None) -> None:
        self.message = db.get_message_by_name(name)
        layout = e2e_layout(self.message)
        self.data_id = (layout.data_id if layout is not None else self.message.frame_id).to_bytes(2, "big")
        self.key = key
        self.length = self.message.length
        protected = {"CRC8", "COUNTER", "FRESHNESS", "MAC"}
        ones = {s.name: (1 << s.length) - 1 for s in self.message.signals if s.name in protected}
        zeros = {s.name: 0 for s in self.message.signals if s.name not in protected}
        mask_bytes = self.message.encode({**ones, **zeros}, scaling=False, strict=False)
        self._keep = ~int.from_bytes(mask_bytes, "little") & ((1 << (8 * self.length)) - 1)

    def authentic(self, payload: bytes) -> bytes:
        """The payload with the E2E header, FRESHNESS and MAC bits zeroed."""
        return (int.from_bytes(payload, "little") & self._keep).to_bytes(self.length, "little")

    def mac(self, payload: bytes, fv: int) -> int:
        digest = hmac.new(self.key, self.data_id + self.authentic(payload) + fv.to_bytes(8, "big"),
                          hashlib.sha256).digest()
        return int.from_bytes(digest[: MAC_BITS // 8], "big")


class SecOCSigner(_Secured):
    """The sender's side: fills ``FRESHNESS`` and ``MAC`` of one message's frames.

    Parameters
    ----------
    db
        The DBC.
    key
        From :func:`control_key`; ``None``: ``MAC = 0``.
    name
        The secured message.

    Examples
    --------
    >>> signer = SecOCSigner(db, control_key(secret))                      # doctest: +SKIP
    >>> frame = encoder.encode("RIG_CONTROL", signer.sign({"COMMAND": 1}))   # doctest: +SKIP
    """

    def __init__(self, db: Database, key: bytes | None, name: str = "RIG_CONTROL") -> None:
        super().__init__(db, name, key)
        self.freshness = 0  # the last full value sent

    def sign(self, signals: dict) -> dict:
        """``signals`` plus ``FRESHNESS`` (low bits of the next value) and ``MAC``."""
        self.freshness += 1
        fv = self.freshness
        out = dict(signals, FRESHNESS=fv % _FV_MOD, MAC=0)
        if self.key is not None:
            out["MAC"] = self.mac(encode_payload(self.message, out, 0), fv)
        return out


class SecOCVerifier(_Secured):
    """The receiver's side: checks ``MAC`` and ``FRESHNESS`` of one message's frames.

    Parameters
    ----------
    db, key, name
        As :class:`SecOCSigner` (``key`` must not be None).
    window
        :data:`ACCEPT_WINDOW`.

    Attributes
    ----------
    freshness
        The last full freshness value accepted.
    rejects
        Refused frames by reason (:data:`REJECT_REASONS`).
    """

    def __init__(self, db: Database, key: bytes, name: str = "RIG_CONTROL", *, window: int = ACCEPT_WINDOW) -> None:
        if not key:
            raise ValueError("a SecOC verifier needs a key")
        super().__init__(db, name, key)
        self.window = int(window)
        self.freshness = 0
        self.rejects = {r: 0 for r in REJECT_REASONS}
        #: Frames that verified.
        self.accepted = 0

    def verify_frame(self, payload: bytes) -> str | None:
        """:meth:`verify` on a received payload (its ``FRESHNESS`` and ``MAC`` read from it); ``bad_mac`` if it does not decode."""
        try:
            v = self.message.decode(bytes(payload), decode_choices=False, scaling=False)
        except Exception:  # cantools raises assorted errors on bad payloads
            self.rejects["bad_mac"] += 1
            return "bad_mac"
        return self.verify(payload, v["FRESHNESS"], v["MAC"])

    def verify(self, payload: bytes, freshness_bits: int, mac: int) -> str | None:
        """``None`` and advance the freshness if the frame is authentic and fresh, else the reason (counted).

        ``payload`` is the received data; ``freshness_bits``, ``mac`` its decoded signals.
        """
        last = self.freshness
        fv = (last - last % _FV_MOD) + int(freshness_bits) % _FV_MOD
        if fv <= last:
            fv += _FV_MOD
        if fv - last > self.window:
            reason = "stale_freshness"
        elif len(payload) != self.length or not hmac.compare_digest(
                self.mac(bytes(payload), fv).to_bytes(4, "big"), int(mac).to_bytes(4, "big")):
            reason = "bad_mac"
        else:
            self.freshness = fv
            self.accepted += 1
            return None
        self.rejects[reason] += 1
        return reason
