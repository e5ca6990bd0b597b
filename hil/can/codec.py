"""DBC loading and E2E-protected encoding of the rig's frames.

All bit packing goes through cantools. The only byte-level work here is the
E2E Profile 1 CRC (:mod:`hil.can.e2e`), computed over the payload cantools
packed with the CRC signal set to zero (Profile 1 excludes the CRC byte, so
its content does not matter) and written into that byte (Profile 1's CRC is
one whole unsigned byte, scale 1, so the byte *is* the signal's raw value:
what a second cantools pass would pack). The range check is done once here
(:func:`_prepare`, cantools' rule: the DBC range widened by 1e-6 of a bit,
raw values named in the value table exempt), so cantools packs without its
own checks -- one pass instead of two checked ones, a quarter of the cost
(the nodes encode every frame of every step; under the qemu guest that was
most of a 10 Hz period).

One DBC file: ``hil/data/hil.dbc`` is the file (package data, so an
installed package finds it) and ``dbc/hil.dbc`` in the repository is a
symbolic link to it.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
from cantools.database.can import Database, Message

from hil.can import e2e
from hil.errors import DbcError
from hil.quantize import UniformQuantizer

__all__ = [
    "dbc_quantizer",
    "CRC_SIGNAL",
    "COUNTER_SIGNAL",
    "DATA_ID_ATTRIBUTE",
    "E2ELayout",
    "E2EEncoder",
    "default_dbc_path",
    "load_dbc",
    "e2e_layout",
    "cycle_time_s",
    "transmit_ids",
    "quantization_step",
    "encode_payload",
    "decode_payload",
]

#: Name of the CRC8 signal in every protected message.
CRC_SIGNAL = "CRC8"
#: Name of the alive-counter signal in every protected message.
COUNTER_SIGNAL = "COUNTER"
#: Message attribute holding the 16-bit E2E Data ID.
DATA_ID_ATTRIBUTE = "HilE2EDataID"


def default_dbc_path() -> Path:
    """Path of the DBC shipped with the package (``hil/data/hil.dbc``)."""
    return Path(__file__).resolve().parent.parent / "data" / "hil.dbc"


def load_dbc(path: str | Path | None = None) -> Database:
    """Load and check a DBC file.

    Parameters
    ----------
    path
        DBC file; ``None`` loads the rig's own (:func:`default_dbc_path`).

    Returns
    -------
    cantools.database.can.Database
        The database, loaded with cantools' strict checks (no overlapping
        signals, signals inside the frame).

    Raises
    ------
    DbcError
        If the file is missing or unreadable, or a message that carries a
        CRC8/COUNTER pair has them in a layout Profile 1 does not allow.
    """
    path = default_dbc_path() if path is None else Path(path)
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except FileNotFoundError as exc:
        raise DbcError(f"DBC file not found: {path}") from exc
    except Exception as exc:  # cantools raises a variety of parse errors
        raise DbcError(f"cannot load DBC {path}: {exc}") from exc
    for message in db.messages:
        e2e_layout(message)  # validates
    return db


@dataclass(frozen=True)
class E2ELayout:
    """Where a message's E2E Profile 1 header sits.

    Attributes
    ----------
    data_id
        16-bit Data ID (attribute ``HilE2EDataID``), never transmitted.
    crc_offset_bits
        Bit offset of the CRC byte (multiple of 8).
    counter_offset_bits
        Bit offset of the 4-bit alive counter (multiple of 4).
    mode
        Data ID inclusion mode; always ``BOTH`` in the rig.
    """

    data_id: int
    crc_offset_bits: int
    counter_offset_bits: int
    mode: e2e.DataIdMode = e2e.DataIdMode.BOTH

    def crc(self, data: bytes) -> int:
        """Profile 1 CRC that ``data`` (the whole payload) must carry."""
        return e2e.p01_crc(
            data,
            self.data_id,
            crc_offset_bits=self.crc_offset_bits,
            counter_offset_bits=self.counter_offset_bits,
            mode=self.mode,
        )

    def check(self, data: bytes) -> bool:
        """Whether the payload's CRC byte is right (never raises)."""
        return e2e.p01_check(
            data,
            self.data_id,
            crc_offset_bits=self.crc_offset_bits,
            counter_offset_bits=self.counter_offset_bits,
            mode=self.mode,
        )

    def counter(self, data: bytes) -> int:
        """The alive counter carried by ``data`` (0..15; 15 is invalid)."""
        byte = data[self.counter_offset_bits // 8]
        return (byte >> 4) & 0x0F if self.counter_offset_bits % 8 else byte & 0x0F


def e2e_layout(message: Message) -> E2ELayout | None:
    """The E2E layout of ``message``, or ``None`` if it is not protected.

    A message is protected when it has both a ``CRC8`` and a ``COUNTER``
    signal. Profile 1 requires the CRC to be a whole byte, the counter a
    nibble, both unsigned with scale 1, little-endian, and a Data ID.

    Raises
    ------
    DbcError
        If only one of the two signals exists or their layout breaks Profile 1.
    """
    names = {s.name for s in message.signals}
    if CRC_SIGNAL not in names and COUNTER_SIGNAL not in names:
        return None
    if not {CRC_SIGNAL, COUNTER_SIGNAL} <= names:
        raise DbcError(f"message {message.name}: E2E needs both {CRC_SIGNAL} and {COUNTER_SIGNAL}")
    crc = message.get_signal_by_name(CRC_SIGNAL)
    ctr = message.get_signal_by_name(COUNTER_SIGNAL)
    for sig, width, align in ((crc, 8, 8), (ctr, 4, 4)):
        if (
            sig.length != width
            or sig.start % align
            or sig.is_signed
            or sig.scale != 1
            or sig.offset != 0
            or sig.byte_order != "little_endian"
        ):
            raise DbcError(
                f"message {message.name}: signal {sig.name} must be an unsigned little-endian "
                f"{width}-bit field at a multiple of {align} bits with scale 1"
            )
    attr = message.dbc.attributes.get(DATA_ID_ATTRIBUTE) if message.dbc else None
    data_id = int(attr.value) if attr is not None else 0
    if not 0 < data_id <= 0xFFFF:
        raise DbcError(f"message {message.name}: E2E-protected but attribute {DATA_ID_ATTRIBUTE} is missing or 0")
    if message.length * 8 < max(crc.start + 8, ctr.start + 4):
        raise DbcError(f"message {message.name}: E2E header does not fit in {message.length} bytes")
    return E2ELayout(data_id=data_id, crc_offset_bits=crc.start, counter_offset_bits=ctr.start)


def cycle_time_s(message: Message) -> float | None:
    """The message's ``GenMsgCycleTime`` in seconds, ``None`` if not cyclic."""
    if not message.cycle_time:
        return None
    return message.cycle_time / 1000.0


def transmit_ids(db: Database, node: str) -> dict[int, str]:
    """``{frame ID: message name}`` of the standard-ID messages the DBC says ``node`` sends.

    What a rig node alone puts on its segment (and the gateway alone forwards onto the other):
    a frame with one of these IDs from anyone else is a second sender (:mod:`hil.rig.node`,
    :mod:`hil.rig.gateway`).
    """
    return {m.frame_id: m.name for m in db.messages if node in (m.senders or ()) and not m.is_extended_frame}


def quantization_step(message: Message, signal_name: str) -> float:
    """Physical value of one bit of a signal (``|scale|``, in the signal's unit)."""
    return abs(float(message.get_signal_by_name(signal_name).scale))


@dataclass(frozen=True)
class _SignalRule:
    """How one signal's value is checked before packing (from the DBC, once per message)."""

    name: str
    lo: float | None
    hi: float | None
    tol: float
    choice_names: frozenset
    signal: Any


@dataclass(frozen=True)
class _EncodePlan:
    """What encoding a message needs, derived from the DBC once (:func:`_plan`)."""

    rules: tuple
    expected: frozenset
    layout: E2ELayout | None


_PLANS: "weakref.WeakKeyDictionary[Message, _EncodePlan]" = weakref.WeakKeyDictionary()


def _plan(message: Message) -> _EncodePlan:
    plan = _PLANS.get(message)
    if plan is None:
        managed = {CRC_SIGNAL, COUNTER_SIGNAL}
        rules = tuple(
            _SignalRule(sig.name, None if sig.minimum is None else float(sig.minimum),
                        None if sig.maximum is None else float(sig.maximum), abs(float(sig.scale)) * 1e-6,
                        frozenset(str(v) for v in sig.choices.values()) if sig.choices else frozenset(), sig)
            for sig in message.signals if sig.name not in managed)
        plan = _EncodePlan(rules, frozenset(r.name for r in rules), e2e_layout(message))
        _PLANS[message] = plan
    return plan


def _out_of_range(message: Message, rule: _SignalRule, value: float) -> bool:
    # cantools' strict rule: outside [min, max] widened by 1e-6 of a bit, unless the raw value is a named choice
    if (rule.lo is None or value >= rule.lo - rule.tol) and (rule.hi is None or value <= rule.hi + rule.tol):
        return False
    choices = rule.signal.conversion.choices
    return not (choices and rule.signal.conversion.numeric_scaled_to_raw(value) in choices)


def _prepare(message: Message, signals: Mapping[str, Any], clip: bool, plan: _EncodePlan | None = None
             ) -> dict[str, Any]:
    plan = _plan(message) if plan is None else plan
    if len(signals) != len(plan.expected) or not plan.expected.issuperset(signals):
        given = set(signals)
        parts = []
        if plan.expected - given:
            parts.append(f"missing {sorted(plan.expected - given)}")
        if given - plan.expected:
            parts.append(f"unknown or E2E-managed {sorted(given - plan.expected)}")
        raise DbcError(f"message {message.name}: " + ", ".join(parts))
    values: dict[str, Any] = {}
    for rule in plan.rules:
        value = signals[rule.name]
        if isinstance(value, str):
            if value not in rule.choice_names:
                raise DbcError(f"message {message.name}: signal {rule.name} has no value named {value!r}")
            values[rule.name] = value
            continue
        try:
            value = float(value)
        except (TypeError, ValueError) as exc:
            raise DbcError(f"message {message.name}: signal {rule.name} value {value!r} is not a number") from exc
        if not math.isfinite(value):
            raise DbcError(f"message {message.name}: signal {rule.name} value {value!r} is not finite")
        if clip:
            if rule.lo is not None:
                value = max(value, rule.lo)
            if rule.hi is not None:
                value = min(value, rule.hi)
        elif _out_of_range(message, rule, value):
            raise DbcError(f"cannot encode {message.name}: signal {rule.name} value {value} outside "
                           f"[{rule.lo}, {rule.hi}]")
        values[rule.name] = value
    return values


def encode_payload(
    message: Message, signals: Mapping[str, Any], counter: int = 0, *, clip: bool = False
) -> bytes:
    """Pack one frame's payload with cantools and fill its E2E header.

    Parameters
    ----------
    message
        The cantools message.
    signals
        Physical values of every signal except ``CRC8`` and ``COUNTER``;
        enum signals take their integer or their DBC name.
    counter
        Alive counter 0..14 (ignored for an unprotected message).
    clip
        Clip values to the DBC range instead of raising.

    Returns
    -------
    bytes
        The payload, ``message.length`` bytes.

    Raises
    ------
    DbcError
        On a missing or unknown signal, a non-finite value, a value outside
        the DBC range (without ``clip``) or a counter outside 0..14.
    """
    plan = _plan(message)
    values = _prepare(message, signals, clip, plan)
    layout = plan.layout
    try:
        if layout is None:
            return bytes(message.encode(values, strict=False))
        if not 0 <= int(counter) <= e2e.COUNTER_MAX or int(counter) != counter:
            raise DbcError(f"message {message.name}: alive counter {counter!r} outside 0..{e2e.COUNTER_MAX}")
        values[COUNTER_SIGNAL] = int(counter)
        values[CRC_SIGNAL] = 0
        data = bytearray(message.encode(values, strict=False))
        data[layout.crc_offset_bits // 8] = layout.crc(bytes(data))
        return bytes(data)
    except cantools.database.errors.EncodeError as exc:
        raise DbcError(f"cannot encode {message.name}: {exc}") from exc


def decode_payload(message: Message, data: bytes) -> dict[str, float | int]:
    """Decode a payload to physical values (enums as their integers).

    Raises
    ------
    cantools.database.errors.DecodeError
        If ``data`` does not fit the message (the receive path,
        :class:`hil.can.parser.CanParser`, catches and counts this).
    """
    return dict(message.decode(bytes(data), decode_choices=False, scaling=True))


class E2EEncoder:
    """Encodes the rig's frames and keeps one alive counter per message.

    Parameters
    ----------
    db
        Database from :func:`load_dbc`; ``None`` loads the rig's DBC.
    clip
        Default for :meth:`encode`'s ``clip``.

    Examples
    --------
    >>> enc = E2EEncoder()
    >>> frame = enc.encode("STEERING_CMD", {"MODE": "MCDOB_PID", "DELTA_F": 0.01,
    ...                                     "DELTA_F_RATE": 0.0, "STEP": 7})
    >>> frame.arbitration_id, len(frame.data)
    (256, 8)
    """

    def __init__(self, db: Database | None = None, *, clip: bool = False) -> None:
        self.db = load_dbc() if db is None else db
        self.clip = clip
        self._counters: dict[str, int] = {}

    def reset(self) -> None:
        """Restart every alive counter at 0."""
        self._counters.clear()

    def next_counter(self, msg_name: str) -> int:
        """The counter the next :meth:`encode` of ``msg_name`` will use."""
        return self._counters.get(msg_name, 0)

    def message(self, msg_name: str) -> Message:
        """The cantools message called ``msg_name``.

        Raises
        ------
        DbcError
            If the DBC has no such message.
        """
        try:
            return self.db.get_message_by_name(msg_name)
        except KeyError:
            raise DbcError(f"no message {msg_name!r} in the DBC") from None

    def encode(
        self,
        msg_name: str,
        signals: Mapping[str, Any],
        counter: int | None = None,
        *,
        clip: bool | None = None,
        timestamp_s: float = 0.0,
    ) -> can.Message:
        """Encode one frame as a :class:`can.Message`.

        Parameters
        ----------
        msg_name
            DBC message name, e.g. ``"STEERING_CMD"``.
        signals
            Physical values of every signal except ``CRC8``/``COUNTER``.
        counter
            Alive counter to use; ``None`` uses this encoder's counter for
            the message and advances it (0, 1, ..., 14, 0, ...).
        clip
            Clip to the DBC ranges instead of raising; ``None`` uses the
            encoder default.
        timestamp_s
            Timestamp to put on the message (buses set their own on receive).

        Raises
        ------
        DbcError
            See :func:`encode_payload`.
        """
        message = self.message(msg_name)
        use_counter = self._counters.get(msg_name, 0) if counter is None else counter
        data = encode_payload(message, signals, use_counter, clip=self.clip if clip is None else clip)
        if counter is None:
            self._counters[msg_name] = e2e.counter_next(use_counter)
        return can.Message(
            arbitration_id=message.frame_id,
            is_extended_id=message.is_extended_frame,
            data=data,
            dlc=len(data),
            timestamp=timestamp_s,
        )


def dbc_quantizer(message: str, signal: str, *, db: Database | None = None, clip: bool = True) -> Callable:
    """What a signal's trip through the bus does to a value: cantools' encode + decode, vectorized.

    cantools encodes ``raw = round((v - offset) / scale)`` (Python's
    ``round``: nearest, ties to even, as :func:`numpy.round`) and decodes
    ``raw * scale + offset``; with ``clip`` (the nodes' encoders clip) the
    value is first clipped to the signal's DBC range. The returned function
    does exactly these float operations on arrays.

    Parameters
    ----------
    message, signal
        DBC message and signal names, e.g. ``("TRACKING_STATE", "E_Y")``.
    db
        The DBC (``None`` loads the rig's).
    clip
        Clip to the DBC range first.
    """
    db = load_dbc() if db is None else db
    sig = db.get_message_by_name(message).get_signal_by_name(signal)
    # Data, not a closure: the compiled simulator kernel (hil.sim.kernel) applies the same float operations.
    return UniformQuantizer(scale=sig.scale, offset=sig.offset, lo=float(sig.minimum), hi=float(sig.maximum),
                            clip=clip, label=f"{message}.{signal}")
