"""Receive-side validation of the rig's frames, in the style of opendbc's CANParser.

:class:`CanParser` keeps one :class:`MessageState` per watched message:
the last accepted values, the alive-counter reference, the time of the last
accepted frame and counts of what was rejected and why. Time is an input
(``now_s``), so the same object runs offline, in lockstep and in real time.

Checks, in order, for every frame handed to :meth:`CanParser.update`
(the first failing check names the reject reason):

``unknown_id``
    No DBC message has this arbitration ID (and ID type).
``not_data``
    A remote or error frame.
``wrong_dlc``
    Payload length differs from the DBC message length.
``bad_crc``
    E2E Profile 1 CRC8 mismatch (:mod:`hil.can.e2e`).
``bad_counter``
    Alive counter 15 (invalid in Profile 1).
``stale_counter``
    Counter equal to the last accepted one: the sender repeated a frame
    (Profile 1 status ``REPEATED``).
``counter_jump``
    Counter advanced by more than ``max_delta_counter``
    (Profile 1 ``WRONGSEQUENCE``). The frame is rejected and its counter
    becomes the new reference, so the next consecutive frame is accepted
    again.
``decode_error``
    cantools could not decode the payload.

A counter that advanced by ``2..max_delta_counter`` is accepted (Profile 1
``OKSOMELOST``) and the ``delta - 1`` missing frames are added to
:attr:`MessageState.frames_lost`. The first frame, and the first after a
timeout, is accepted whatever its counter (Profile 1 ``INITIAL``).

A message is *valid* at ``now_s`` if a frame has been accepted and the last
one is at most ``timeout_cycles`` cycle times (DBC ``GenMsgCycleTime``) old.
:meth:`CanParser.can_valid` is true when every watched message is valid.

:meth:`CanParser.update` never raises on a bad frame.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import can
from cantools.database.can import Database, Message

from hil.can import e2e
from hil.can.codec import E2ELayout, cycle_time_s, decode_payload, e2e_layout, load_dbc
from hil.errors import ConfigError, DbcError

__all__ = ["REJECT_REASONS", "MessageState", "CanParser"]

#: Every reason :class:`CanParser` may reject a frame for.
REJECT_REASONS = (
    "unknown_id",
    "not_data",
    "wrong_dlc",
    "bad_crc",
    "bad_counter",
    "stale_counter",
    "counter_jump",
    "decode_error",
)


@dataclass
class MessageState:
    """Receive state of one watched message.

    Attributes
    ----------
    name, message, layout
        DBC name, cantools message and E2E layout (``None``: unprotected).
    timeout_s
        Age after which the message is no longer valid (s); ``None`` for a
        message without cycle time (valid forever once received).
    values
        Physical values of the last accepted frame (``{}`` before one).
    last_rx_s
        ``now_s`` of the last accepted frame, ``None`` before one.
    last_timestamp_s
        Bus timestamp of the last accepted frame.
    counter
        Alive-counter reference (last accepted, or last jumped-to value).
    received, accepted, frames_lost
        Frames seen, frames accepted, frames inferred missing from counter gaps.
    rejects
        Count of rejected frames by reason.
    """

    name: str
    message: Message
    layout: E2ELayout | None
    timeout_s: float | None
    values: dict[str, float | int] = field(default_factory=dict)
    last_rx_s: float | None = None
    last_timestamp_s: float | None = None
    counter: int | None = None
    received: int = 0
    accepted: int = 0
    frames_lost: int = 0
    rejects: Counter = field(default_factory=Counter)

    def valid(self, now_s: float) -> bool:
        """Whether a frame was accepted within the timeout before ``now_s``."""
        if self.last_rx_s is None:
            return False
        return self.timeout_s is None or now_s - self.last_rx_s <= self.timeout_s

    def timed_out(self, now_s: float) -> bool:
        """Whether a frame was accepted once but not within the timeout."""
        return self.last_rx_s is not None and not self.valid(now_s)

    def reset(self) -> None:
        """Forget everything received (counts included)."""
        self.values = {}
        self.last_rx_s = self.last_timestamp_s = self.counter = None
        self.received = self.accepted = self.frames_lost = 0
        self.rejects = Counter()


class CanParser:
    """Validate and decode received frames of the rig's DBC.

    Parameters
    ----------
    db
        Database from :func:`hil.can.codec.load_dbc`; ``None`` loads the rig's.
    messages
        Names of the messages to watch; ``None`` watches every DBC message.
        Frames of DBC messages that are not watched are ignored (counted in
        :attr:`ignored`), frames of IDs not in the DBC are ``unknown_id``.
    timeout_cycles
        Timeout in cycle times, either one number for all messages or a
        mapping name -> cycles (others get 10, opendbc's choice).
    max_delta_counter
        Largest accepted alive-counter step (1..14); 1 accepts only
        consecutive frames, 2 tolerates one lost frame, etc.

    Raises
    ------
    DbcError
        On an unknown message name.
    ConfigError
        On a non-positive timeout or a ``max_delta_counter`` outside 1..14.
    """

    DEFAULT_TIMEOUT_CYCLES = 10.0

    def __init__(
        self,
        db: Database | None = None,
        messages: Iterable[str] | None = None,
        *,
        timeout_cycles: float | Mapping[str, float] = DEFAULT_TIMEOUT_CYCLES,
        max_delta_counter: int = 2,
    ) -> None:
        self.db = load_dbc() if db is None else db
        if not 1 <= int(max_delta_counter) <= e2e.COUNTER_MAX:
            raise ConfigError(f"max_delta_counter must be 1..{e2e.COUNTER_MAX}, got {max_delta_counter!r}")
        self.max_delta_counter = int(max_delta_counter)
        names = [m.name for m in self.db.messages] if messages is None else list(messages)
        per_msg = timeout_cycles if isinstance(timeout_cycles, Mapping) else {}
        default_cycles = self.DEFAULT_TIMEOUT_CYCLES if isinstance(timeout_cycles, Mapping) else timeout_cycles
        self._by_key: dict[tuple[int, bool], Message] = {
            (m.frame_id, bool(m.is_extended_frame)): m for m in self.db.messages
        }
        self.states: dict[str, MessageState] = {}
        for name in names:
            try:
                message = self.db.get_message_by_name(name)
            except KeyError:
                raise DbcError(f"no message {name!r} in the DBC") from None
            cycles = float(per_msg.get(name, default_cycles))
            if not cycles > 0:
                raise ConfigError(f"timeout for {name} must be > 0 cycle times, got {cycles!r}")
            period_s = cycle_time_s(message)
            self.states[name] = MessageState(
                name=name,
                message=message,
                layout=e2e_layout(message),
                timeout_s=None if period_s is None else cycles * period_s,
            )
        unknown = set(per_msg) - set(self.states)
        if unknown:
            raise DbcError(f"timeouts given for messages not watched: {sorted(unknown)}")
        self._watched = {(s.message.frame_id, bool(s.message.is_extended_frame)): s for s in self.states.values()}
        self.rejects: Counter = Counter()
        self.ignored = 0

    # -- opendbc-style accessors -------------------------------------------------
    @property
    def vl(self) -> dict[str, dict[str, float | int]]:
        """Last accepted values per message name (opendbc's ``vl``)."""
        return {name: st.values for name, st in self.states.items()}

    def state(self, name: str) -> MessageState:
        """The :class:`MessageState` of a watched message."""
        try:
            return self.states[name]
        except KeyError:
            raise DbcError(f"message {name!r} is not watched by this parser") from None

    def valid(self, name: str, now_s: float) -> bool:
        """Whether message ``name`` is valid at ``now_s`` (see module docs)."""
        return self.state(name).valid(now_s)

    def can_valid(self, now_s: float) -> bool:
        """Whether every watched message is valid at ``now_s``."""
        return all(st.valid(now_s) for st in self.states.values())

    def invalid_messages(self, now_s: float) -> list[str]:
        """Names of the watched messages that are not valid at ``now_s``."""
        return [name for name, st in self.states.items() if not st.valid(now_s)]

    def reject_count(self) -> int:
        """Total frames rejected so far, all reasons."""
        return sum(self.rejects.values())

    def reset(self) -> None:
        """Forget all received state and counts."""
        for st in self.states.values():
            st.reset()
        self.rejects = Counter()
        self.ignored = 0

    # -- the receive path --------------------------------------------------------
    def _reject(self, st: MessageState | None, reason: str) -> None:
        self.rejects[reason] += 1
        if st is not None:
            st.rejects[reason] += 1

    def update(self, msg: can.Message, now_s: float) -> dict[str, float | int] | None:
        """Check one received frame and, if it passes, decode and store it.

        Parameters
        ----------
        msg
            The received frame.
        now_s
            Receive time on the caller's clock (s), used for timeouts.

        Returns
        -------
        dict or None
            The decoded physical values if the frame was accepted, else ``None``.
        """
        try:
            key = (int(msg.arbitration_id), bool(msg.is_extended_id))
        except Exception:  # a malformed object: count it, never raise
            self._reject(None, "unknown_id")
            return None
        st = self._watched.get(key)
        if st is None:
            if key in self._by_key:
                self.ignored += 1
            else:
                self._reject(None, "unknown_id")
            return None
        st.received += 1
        if msg.is_remote_frame or msg.is_error_frame:
            self._reject(st, "not_data")
            return None
        data = bytes(msg.data or b"")
        if len(data) != st.message.length or (msg.dlc != len(data) and not msg.is_fd):
            self._reject(st, "wrong_dlc")
            return None
        layout = st.layout
        counter = None
        if layout is not None:
            if not layout.check(data):
                self._reject(st, "bad_crc")
                return None
            counter = layout.counter(data)
            if counter > e2e.COUNTER_MAX:
                self._reject(st, "bad_counter")
                return None
            reference = None if st.timed_out(now_s) else st.counter
            reason, lost = e2e.sequence_check(reference, counter, self.max_delta_counter)
            if reason is not None:
                if reason == "counter_jump":
                    st.counter = counter  # resynchronise on the new sequence
                self._reject(st, reason)
                return None
            st.frames_lost += lost
        try:
            values = decode_payload(st.message, data)
        except Exception:
            self._reject(st, "decode_error")
            return None
        st.counter = counter
        st.values = values
        st.last_rx_s = float(now_s)
        st.last_timestamp_s = msg.timestamp
        st.accepted += 1
        return values
