"""The rig's MCAP layout: topics, JSON schemas, record encodings, attachments, metadata.

This module is the contract between ``hil log`` (the writer) and every tool
that reads a run (replay, decode, export, report). docs/mcap.md describes the
same layout in prose; a change here is a change of :data:`LAYOUT_VERSION`.

Topics
------
``/can/<segment>/raw``
    Every frame received on a segment (schema ``hil.CanFrame``).
``/can/<segment>/decoded/<MESSAGE>``
    Physical values of one DBC message on one segment (schema
    ``hil.decoded.<MESSAGE>``, generated from the DBC).
``/timing/<node>``
    Per-cycle timing of a real-time node, in batches (schema ``hil.TimingBatch``).
``/hil/logger``
    The logger's own status at every flush: frames logged and dropped so far
    (schema ``hil.LoggerStatus``), so that a file cut short by a crash still
    says what the logger had to drop.
``/tf``, ``/vehicle/pose``, ``/scene/path``, ``/scene/vehicle``
    Foxglove's own types (``foxglove.FrameTransform``, ``PoseInFrame``,
    ``SceneUpdate``, with Foxglove's JSON Schemas): the vehicle and the
    reference path for Foxglove's 3D panel (:mod:`hil.mcaplog.foxglove`).

``<segment>`` is the logical segment name given to the logger (``ecu``,
``plant``), not the bus channel (``vcan0``), so that the topics of a run do
not depend on the bus kind; the bus channel is in every frame record and the
bus spec in the channel metadata.

Every message is JSON (``message_encoding = "json"``) with a JSON Schema
(``schema encoding = "jsonschema"``, draft 2020-12) and ``log_time`` = the
receive time in integer nanoseconds since the Unix epoch.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

from cantools.database.can import Message as DbcMessage

from hil.errors import ConfigError

__all__ = [
    "LAYOUT_VERSION",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "JSON_SCHEMA_DIALECT",
    "FRAME_SCHEMA_NAME",
    "TIMING_SCHEMA_NAME",
    "STATUS_TOPIC",
    "STATUS_SCHEMA_NAME",
    "status_schema",
    "DBC_MEDIA_TYPE",
    "SCENARIO_MEDIA_TYPE",
    "RUN_METADATA",
    "SUMMARY_METADATA",
    "check_name",
    "raw_topic",
    "decoded_topic",
    "timing_topic",
    "parse_topic",
    "frame_schema",
    "decoded_schema",
    "decoded_schema_name",
    "timing_schema",
    "schema_bytes",
    "FrameEncoder",
    "DecodedEncoder",
]

#: Version of this layout, stored in the ``hil.run`` metadata (``layout_version``).
#: 2: the ``/hil/logger`` status topic, ``dropped.*``/``status`` in ``hil.summary``, and
#: ``RIG_CONTROL`` with ``FRESHNESS``/``MAC`` instead of ``SCENARIO_ID``/``RUN_ID`` (its decoded schema).
#: 3: the ``foxglove.*`` scene channels ``/tf``, ``/vehicle/pose``, ``/scene/path``, ``/scene/vehicle``
#: (:mod:`hil.mcaplog.foxglove`).
LAYOUT_VERSION = 3
#: MCAP message encoding of every channel.
MESSAGE_ENCODING = "json"
#: MCAP schema encoding of every schema.
SCHEMA_ENCODING = "jsonschema"
#: JSON Schema dialect of every schema.
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: Schema name of the raw-frame channels.
FRAME_SCHEMA_NAME = "hil.CanFrame"
#: Schema name of the timing channels.
TIMING_SCHEMA_NAME = "hil.TimingBatch"
#: Topic of the logger's status messages.
STATUS_TOPIC = "/hil/logger"
#: Schema name of the logger's status messages.
STATUS_SCHEMA_NAME = "hil.LoggerStatus"
#: Media type of the DBC attachment.
DBC_MEDIA_TYPE = "text/x-dbc"
#: Media type of the scenario attachment (IANA ``application/toml``).
SCENARIO_MEDIA_TYPE = "application/toml"
#: Name of the metadata record written when the log starts.
RUN_METADATA = "hil.run"
#: Name of the metadata record written by a clean finish.
SUMMARY_METADATA = "hil.summary"

_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_RAW_RE = re.compile(r"^/can/([A-Za-z0-9_.-]{1,64})/raw$")
_DECODED_RE = re.compile(r"^/can/([A-Za-z0-9_.-]{1,64})/decoded/([A-Za-z0-9_.-]{1,128})$")
_TIMING_RE = re.compile(r"^/timing/([A-Za-z0-9_.-]{1,64})$")


def check_name(name: str, what: str = "segment") -> str:
    """Return ``name`` if it can be a topic component, else raise.

    Raises
    ------
    ConfigError
        If ``name`` is not 1-64 of ``A-Z a-z 0-9 _ . -``.
    """
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(f"{what} name {name!r} must be 1-64 of A-Z a-z 0-9 _ . -")
    return name


def raw_topic(segment: str) -> str:
    """Topic of the raw frames of ``segment``: ``/can/<segment>/raw``."""
    return f"/can/{segment}/raw"


def decoded_topic(segment: str, message_name: str) -> str:
    """Topic of one decoded DBC message: ``/can/<segment>/decoded/<MESSAGE>``."""
    return f"/can/{segment}/decoded/{message_name}"


def timing_topic(node: str) -> str:
    """Topic of a node's timing batches: ``/timing/<node>``."""
    return f"/timing/{node}"


def parse_topic(topic: str) -> tuple[str, str, str | None] | None:
    """Classify a topic of this layout.

    Returns
    -------
    tuple or None
        ``("raw", segment, None)``, ``("decoded", segment, message)``,
        ``("timing", node, None)``, ``("status", "logger", None)``, or
        ``None`` for a topic not in the layout.
    """
    if topic == STATUS_TOPIC:
        return "status", "logger", None
    m = _RAW_RE.match(topic)
    if m:
        return "raw", m.group(1), None
    m = _DECODED_RE.match(topic)
    if m:
        return "decoded", m.group(1), m.group(2)
    m = _TIMING_RE.match(topic)
    if m:
        return "timing", m.group(1), None
    return None


# --------------------------------------------------------------------------- schemas

_TIMESTAMP_PROPERTY = {
    "type": "number",
    "description": "Receive time [s] since the Unix epoch (python-can Message.timestamp, float64). "
    "The MCAP log_time of the message is the same instant in integer nanoseconds.",
}


def frame_schema() -> dict[str, Any]:
    """JSON Schema of a raw-frame record (``hil.CanFrame``).

    ``data`` is lowercase hex (base16), two digits per byte: readable in
    Foxglove's raw-message panel and ``mcap cat --json`` (byte ``i`` is
    characters ``2i, 2i+1``), identical to the payload text of candump ``-L``,
    and parsed by :meth:`bytes.fromhex`.
    """
    flag = {"type": "boolean"}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": FRAME_SCHEMA_NAME,
        "description": "One CAN frame as received by the hil logger on one segment.",
        "type": "object",
        "properties": {
            "timestamp": _TIMESTAMP_PROPERTY,
            "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF,
                               "description": "CAN identifier (11 or 29 bit)."},
            "is_extended_id": dict(flag, description="29-bit identifier."),
            "is_remote_frame": dict(flag, description="Remote transmission request."),
            "is_error_frame": dict(flag, description="Error frame."),
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64,
                    "description": "Data length code (classic CAN 0..8; for CAN FD the length in bytes)."},
            "data": {"type": "string", "pattern": "^([0-9a-f]{2}){0,64}$", "contentEncoding": "base16",
                     "description": "Payload, lowercase hex, two digits per byte (candump -L notation)."},
            "channel": {"type": "string", "description": "Bus channel the frame was received on (e.g. vcan0)."},
            "direction": {"enum": ["rx", "tx"],
                          "description": "rx: received from another node; tx: the logger's own bus sent it."},
            "is_fd": dict(flag, description="CAN FD frame (present only when true)."),
            "bitrate_switch": dict(flag, description="CAN FD bit-rate switch (present only when true)."),
            "error_state_indicator": dict(flag, description="CAN FD error-state indicator (present only when true)."),
        },
        "required": ["timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                     "dlc", "data", "channel", "direction"],
        "additionalProperties": False,
    }


def decoded_schema_name(message_name: str) -> str:
    """Schema name of a decoded-message channel: ``hil.decoded.<MESSAGE>``."""
    return f"hil.decoded.{message_name}"


def _representable_range(sig) -> tuple[Any, Any] | None:
    """Smallest/largest physical value the signal's bits can carry (None for floats)."""
    if sig.is_float:
        return None
    if sig.is_signed:
        raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << sig.length) - 1
    a = sig.conversion.raw_to_scaled(raw_lo, decode_choices=False)
    b = sig.conversion.raw_to_scaled(raw_hi, decode_choices=False)
    return (a, b) if a <= b else (b, a)


def _signal_property(sig) -> dict[str, Any]:
    unit = sig.unit or ""
    parts = [f"{sig.name}" + (f" [{unit}]" if unit else " [-]")]
    if sig.comment:
        parts.append(str(sig.comment))
    if sig.minimum is not None or sig.maximum is not None:
        parts.append(f"DBC range [{sig.minimum}, {sig.maximum}]{' ' + unit if unit else ''}.")
    if sig.choices:
        parts.append("Values: " + ", ".join(f"{int(k)}={v}" for k, v in sorted(sig.choices.items())) + ".")
    is_int = not sig.is_float and isinstance(sig.conversion.raw_to_scaled(0, decode_choices=False), int)
    if sig.is_float:
        parts.append("Absent when the value is NaN or infinite (JSON has no such numbers).")
    prop: dict[str, Any] = {"type": "integer" if is_int else "number", "description": " ".join(parts)}
    if unit:
        prop["x-unit"] = unit
    rng = _representable_range(sig)
    if rng is not None:
        # The bits can carry values outside the DBC range (a faulty sender); the
        # record holds what was on the bus, so the schema bounds are the bits' range.
        prop["minimum"], prop["maximum"] = rng
    return prop


def decoded_schema(message: DbcMessage) -> dict[str, Any]:
    """JSON Schema of one DBC message's decoded records, generated from the DBC.

    Each signal is a property of ``signals`` with its unit and DBC comment in
    the description (and the unit in ``x-unit``); ``minimum``/``maximum`` are
    the range the signal's bits can represent, the DBC's declared range is
    quoted in the description.
    """
    sigs = {sig.name: _signal_property(sig) for sig in message.signals}
    cycle = f", every {message.cycle_time} ms" if message.cycle_time else ""
    desc = f"DBC message {message.name} (frame id 0x{message.frame_id:X}{cycle})."
    if message.comment:
        desc += " " + str(message.comment)
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": decoded_schema_name(message.name),
        "description": desc,
        "type": "object",
        "properties": {
            "timestamp": _TIMESTAMP_PROPERTY,
            "signals": {
                "type": "object",
                "description": "Physical values (cantools, scaling applied, enums as integers).",
                "properties": sigs,
                "required": [sig.name for sig in message.signals if not sig.is_float],
                "additionalProperties": False,
            },
            "crc_ok": {"type": "boolean",
                       "description": "E2E Profile 1 CRC8 matches; absent if the message is not E2E-protected."},
            "counter_delta": {"type": "integer", "minimum": 0, "maximum": 14,
                              "description": "(COUNTER - previous frame's COUNTER) mod 15 on this segment: 1 in "
                              "sequence, 0 repeated, k > 1 k-1 frames missing; absent for the first frame, an "
                              "invalid counter (15) or an unprotected message."},
        },
        "required": ["timestamp", "signals"],
        "additionalProperties": False,
    }


def timing_schema() -> dict[str, Any]:
    """JSON Schema of a timing batch (``hil.TimingBatch``).

    One record holds consecutive cycles of one node's real-time loop as
    columns. Cycle ``i`` was released at ``t_ns + (slot[i] - slot[0]) *
    period_ns`` and missed its deadline iff ``wake_latency_ns[i] +
    compute_ns[i] > period_ns``.
    """
    int_array = {"type": "array", "items": {"type": "integer"}}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": TIMING_SCHEMA_NAME,
        "description": "Per-cycle timing of a real-time node (hil.rt.PeriodicLoop), in batches.",
        "type": "object",
        "properties": {
            "node": {"type": "string", "description": "Node name (plant, ecu, gateway)."},
            "t_ns": {"type": "integer", "description": "Release time of the first cycle of the batch [ns since the "
                     "Unix epoch]; the MCAP log_time."},
            "period_ns": {"type": "integer", "minimum": 1, "description": "Scheduled period [ns]."},
            "seq": {"type": "integer", "minimum": 0,
                    "description": "Batch number from this sender (0, 1, ...); a gap means lost batches."},
            "slot": dict(int_array, description="Schedule slot k of each cycle (consecutive unless skipped)."),
            "wake_latency_ns": dict(int_array, description="Wake time - release time of each cycle [ns]."),
            "compute_ns": dict(int_array, description="Step end - wake time of each cycle [ns]."),
            "cycles": {"type": "integer", "minimum": 0, "description": "Cycles in this batch (array length)."},
            "deadline_misses": {"type": "integer", "minimum": 0,
                                "description": "Cycles of this batch that ended after the next release."},
            "wake_latency_max_s": {"type": "number",
                                   "description": "Largest wake latency of the batch [s] (absent if no cycle)."},
            "compute_max_s": {"type": "number",
                              "description": "Largest compute time of the batch [s] (absent if no cycle)."},
            "dropped_cycles": {"type": "integer", "minimum": 0,
                               "description": "Cycles before this batch the sender could not deliver."},
        },
        "required": ["node", "t_ns", "period_ns", "seq", "slot", "wake_latency_ns", "compute_ns", "cycles",
                     "deadline_misses", "dropped_cycles"],
        "additionalProperties": False,
    }


def status_schema() -> dict[str, Any]:
    """JSON Schema of the logger's status message (``hil.LoggerStatus``), written at every flush."""
    counts = {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": STATUS_SCHEMA_NAME,
        "description": "The hil logger's counters when it flushed the chunk holding this message.",
        "type": "object",
        "properties": {
            "timestamp": {"type": "number", "description": "Time of the flush [s since the Unix epoch]."},
            "status": {"enum": ["ok", "dropped", "bus_error"],
                       "description": "ok: every frame received so far is logged; dropped: some were dropped "
                                      "(counted in dropped); bus_error: a bus failed."},
            "frames": dict(counts, description="Frames logged so far, per segment."),
            "dropped": dict(counts, description="Frames received but dropped so far (backlog full), per segment."),
            "backlog": {"type": "integer", "minimum": 0, "description": "Frames waiting to be written now."},
            "max_backlog": {"type": "integer", "minimum": 0, "description": "Most frames ever waiting."},
            "flushes": {"type": "integer", "minimum": 0, "description": "Flushes so far (this one included)."},
        },
        "required": ["timestamp", "status", "frames", "dropped", "backlog", "max_backlog", "flushes"],
        "additionalProperties": False,
    }


def schema_bytes(schema: Mapping[str, Any]) -> bytes:
    """A schema as the bytes stored in the MCAP Schema record (UTF-8 JSON)."""
    return json.dumps(schema, separators=(",", ":"), ensure_ascii=False).encode()


# --------------------------------------------------------------------------- encoders

_BOOL = ("false", "true")


class FrameEncoder:
    """Encodes :class:`can.Message` objects as ``hil.CanFrame`` JSON bytes.

    A precomputed %-template instead of :func:`json.dumps` (about 5x faster,
    see docs/mcap.md); the output is checked against :func:`frame_schema`
    and :func:`json.loads` in tests/test_mcaplog.py.
    """

    _TEMPLATE = ('{"timestamp":%r,"arbitration_id":%d,"is_extended_id":%s,"is_remote_frame":%s,'
                 '"is_error_frame":%s,"dlc":%d,"data":"%s","channel":%s,"direction":"%s"%s}')

    def __init__(self) -> None:
        self._channels: dict[Any, str] = {}

    def encode(self, msg, timestamp_s: float, channel: Any) -> bytes:
        """JSON bytes of one frame.

        Parameters
        ----------
        msg
            The :class:`can.Message`.
        timestamp_s
            Receive time [s] to record (the caller replaces a missing bus timestamp).
        channel
            Bus channel to record (``msg.channel`` or the segment's channel).
        """
        ch = self._channels.get(channel)
        if ch is None:
            ch = self._channels[channel] = json.dumps("" if channel is None else str(channel))
        fd = ""
        if msg.is_fd:
            fd = ',"is_fd":true'
            if msg.bitrate_switch:
                fd += ',"bitrate_switch":true'
            if msg.error_state_indicator:
                fd += ',"error_state_indicator":true'
        return (self._TEMPLATE % (
            float(timestamp_s), msg.arbitration_id, _BOOL[bool(msg.is_extended_id)], _BOOL[bool(msg.is_remote_frame)],
            _BOOL[bool(msg.is_error_frame)], msg.dlc, bytes(msg.data or b"").hex(), ch,
            "rx" if msg.is_rx else "tx", fd,
        )).encode()


class DecodedEncoder:
    """Encodes one DBC message's decoded values as JSON bytes (precomputed template).

    Parameters
    ----------
    message
        The cantools message; the template lists its signals in DBC order.

    Notes
    -----
    Integer-coded signals decode to finite numbers, whose ``repr`` is valid
    JSON. IEEE-float signals can carry NaN or infinities, which JSON cannot:
    such a value is left out (those signals are not ``required``). Optional
    fields are left out rather than ``null`` so that every property has one
    plain JSON type (simplest for Foxglove and other schema consumers).
    """

    def __init__(self, message: DbcMessage) -> None:
        self.names = [s.name for s in message.signals]
        self._floats = [s.name for s in message.signals if s.is_float]
        for n in self.names:
            if not _IDENT_RE.match(n):
                raise ConfigError(f"DBC message {message.name}: signal name {n!r} is not an identifier")
        self._template = ('{"timestamp":%(@ts)r,"signals":{'
                          + ",".join(f'"{n}":%({n})r' for n in self.names) + '}%(@e2e)s}')

    def encode(self, timestamp_s: float, values: Mapping[str, Any], crc_ok: bool | None,
               counter_delta: int | None) -> bytes:
        """JSON bytes of one decoded record (``values``: signal name -> physical value)."""
        d = dict(values)
        d["@ts"] = float(timestamp_s)
        if crc_ok is None:
            d["@e2e"] = ""
        elif counter_delta is None:
            d["@e2e"] = _CRC_ONLY[crc_ok]
        else:
            d["@e2e"] = f'{_CRC_ONLY[crc_ok]},"counter_delta":{int(counter_delta)}'
        if self._floats and not all(math.isfinite(d[n]) for n in self._floats):
            return _encode_dropping_nonfinite(d, self.names, self._floats)
        return (self._template % d).encode()


_CRC_ONLY = (',"crc_ok":false', ',"crc_ok":true')


def _encode_dropping_nonfinite(d: dict, names: list[str], floats: list[str]) -> bytes:
    bad = {n for n in floats if not math.isfinite(d[n])}
    sig = ",".join(f'"{n}":{d[n]!r}' for n in names if n not in bad)
    return ('{"timestamp":%r,"signals":{%s}%s}' % (d["@ts"], sig, d["@e2e"])).encode()


_IDENT_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
