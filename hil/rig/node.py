"""What the plant and the ECU node have in common: receive checks, state machine, fail-safe latch, heartbeat.

A node is a pure, time-injected object. The process shell (or the lockstep
runner) hands it every received frame with :meth:`RigNode.on_frame` and calls
:meth:`RigNode.step` once per period; the node never sleeps, never touches a
socket and never reads a clock.

State machine (``NODE_STATE`` of the ``*_STATUS`` heartbeat)::

    READY --start()/RIG_CONTROL START--> RUNNING --fault--> FAILSAFE
      ^                                     |
      +---------- reset()/RIG_CONTROL RESET -+
    RUNNING/FAILSAFE --stop()/RIG_CONTROL STOP--> STOPPED --reset() (no fail-safe latched)--> READY

The fail-safe **latches** for the life of the node object: once entered it
is left neither by inputs coming back (an input that failed once is not
trusted to be right again without an operator) nor by a reset or a
``RIG_CONTROL`` RESET, which are refused and counted (``resets_refused``);
only a new run, i.e. a new node object, starts clean. STOP still stops a
node in fail-safe (STOPPED, the reason kept). The first cause is kept in
``FAILSAFE_REASON`` and :attr:`NodeStats.failsafe_reason`.

Receive path (:meth:`RigNode.on_frame`): every frame goes through a
:class:`hil.can.parser.CanParser` (unknown ID, DLC, CRC, counter checks; never
raises). Rejected frames of the node's *guarded* inputs (the plant's
``STEERING_CMD``, the ECU's ``TRACKING_STATE``) count towards a streak:
``max_consecutive_rejects`` of them in a row latch the fail-safe with the
reason of the last one (:data:`REJECT_TO_REASON`). An accepted frame ends the
streak. ``RIG_CONTROL`` drives the state machine, read as a level (the requested
state, repeated every 100 ms: a repetition changes nothing). A node with a
``control_key`` (:func:`hil.can.secoc.control_key`) obeys only frames whose
SecOC MAC and freshness verify (:class:`hil.can.secoc.SecOCVerifier`); the
others are ignored and counted (``foreign_commands``, by reason in
``control_rejects``). ``RIG_SYNC`` (lockstep only) records the gateway's tick
and checks its frame count.

Second sender (cf. panda's relay-malfunction check): a frame with one of the
node's *own* transmit IDs (the DBC messages whose sender is the node) was
sent by someone else, since neither SocketCAN nor the embedded bus hands a
node its own frames (``receive_own_messages`` off). It is counted
(``foreign_sender_frames``) and latches ``FOREIGN_SENDER``; one seen before
START latches it at START.

Step numbering: the shell passes its loop slot ``k``; the node's *run step*
``n`` is ``k - k_start``, where ``k_start`` is the slot of the first
:meth:`step` after :meth:`start`. All frames carry ``n`` (``STEP``), and the
node's own time since the start is ``n dt``.
"""

from __future__ import annotations

from collections import Counter

import can
from cantools.database.can import Database

from hil.can.codec import E2EEncoder, cycle_time_s, load_dbc, transmit_ids
from hil.can.enums import FailsafeReason, NodeState, RigCommand
from hil.can.parser import CanParser
from hil.can.secoc import SecOCVerifier
from hil.errors import SimulationError
from hil.rig.node_stats import NodeStats

__all__ = ["REJECT_TO_REASON", "INFRASTRUCTURE_MESSAGES", "NodeStats", "RigNode", "TIME_TOLERANCE_S"]

#: Fail-safe reason for a streak of rejected guarded frames, by the last reject's reason.
REJECT_TO_REASON = {
    "bad_crc": FailsafeReason.BAD_CRC,
    "stale_counter": FailsafeReason.STALE_COUNTER,
    "counter_jump": FailsafeReason.COUNTER_JUMP,
    "bad_counter": FailsafeReason.COUNTER_JUMP,
    "wrong_dlc": FailsafeReason.WRONG_DLC,
    "not_data": FailsafeReason.WRONG_DLC,
    "decode_error": FailsafeReason.INTERNAL_ERROR,
}

#: Messages present on both segments that the gateway does not forward (so a
#: node does not count them against ``RIG_SYNC.FRAMES``).
INFRASTRUCTURE_MESSAGES = ("RIG_CONTROL", "RIG_SYNC", "GATEWAY_STATUS", "LOGGER_STATUS")

#: Slack on timeout comparisons of float times (s): far below a period, far above float error.
TIME_TOLERANCE_S = 1e-6

_U16 = 0xFFFF


class RigNode:
    """Base of :class:`~hil.rig.plant.PlantNode` and :class:`~hil.rig.ecu.EcuNode`.

    Parameters
    ----------
    dt_s
        Node period (s).
    inputs
        Messages the node consumes (besides ``RIG_CONTROL`` and ``RIG_SYNC``).
    guarded
        The subset of ``inputs`` whose rejects feed the streak rule and whose
        freshness the node watches.
    input_timeout_s, startup_timeout_s
        Freshness rule for the guarded inputs (see the subclasses).
    max_consecutive_rejects, max_delta_counter
        Streak rule and the parser's counter tolerance.
    db
        The DBC (``None`` loads the rig's).
    control_key
        Obey only ``RIG_CONTROL`` frames with a valid MAC under this key
        (:func:`hil.can.secoc.control_key`); ``None`` obeys any.
    """

    NODE = "NODE"
    STATUS_MESSAGE = ""

    def __init__(
        self,
        *,
        dt_s: float,
        inputs: tuple[str, ...],
        guarded: tuple[str, ...],
        input_timeout_s: float,
        startup_timeout_s: float,
        max_consecutive_rejects: int,
        max_delta_counter: int,
        db: Database | None = None,
        control_key: bytes | None = None,
    ) -> None:
        self.db = load_dbc() if db is None else db
        self.dt_s = float(dt_s)
        self._secoc = SecOCVerifier(self.db, control_key) if control_key else None
        self.input_timeout_s = float(input_timeout_s)
        self.startup_timeout_s = float(startup_timeout_s)
        self.max_consecutive_rejects = int(max_consecutive_rejects)
        self.encoder = E2EEncoder(self.db, clip=True)
        watched = list(inputs) + ["RIG_CONTROL", "RIG_SYNC"]
        timeouts = {}
        for name in inputs:
            period = cycle_time_s(self.db.get_message_by_name(name))
            if period:
                timeouts[name] = self.input_timeout_s / period
        self.parser = CanParser(self.db, watched, timeout_cycles=timeouts, max_delta_counter=max_delta_counter)
        self._name_of = {st.message.frame_id: name for name, st in self.parser.states.items()}
        self._guarded = {self.db.get_message_by_name(n).frame_id: n for n in guarded}
        self._id_control = self.db.get_message_by_name("RIG_CONTROL").frame_id
        self._id_sync = self.db.get_message_by_name("RIG_SYNC").frame_id
        self._not_counted = {self.db.get_message_by_name(n).frame_id for n in INFRASTRUCTURE_MESSAGES}
        self._own = transmit_ids(self.db, self.NODE)
        self._foreign_sender: Counter = Counter()
        self._foreign_pending_s: float | None = None
        self._resets_refused = 0
        status = self.db.get_message_by_name(self.STATUS_MESSAGE)
        self._status_every = max(1, round(cycle_time_s(status) / self.dt_s))
        self._calls = 0
        self._frames_sent = 0
        self._deadline_misses = 0
        self._wake_latency_max_s = 0.0
        self._foreign_commands = 0
        self._skipped = 0
        self._sync_ticks = 0
        self._sync_mismatches = 0
        self._failsafe_events = 0
        self._rx_since_sync = 0
        self.synced_step: int | None = None
        self._reset_common()

    # -- state machine ------------------------------------------------------------------
    def _reset_common(self) -> None:
        self.state = NodeState.READY
        self.failsafe_reason = FailsafeReason.NONE
        self.failsafe_step: int | None = None
        self.failsafe_time_s: float | None = None
        self._k0: int | None = None
        self._t0_s: float | None = None
        self._n = -1
        self._streak = 0
        self._status_now = False
        self._rx_s: dict[str, float | None] = {name: None for name in self._guarded.values()}
        self._reset_node()

    def _reset_node(self) -> None:
        """Subclass hook: back to the initial dynamic state."""

    @property
    def failsafe_latched(self) -> bool:
        """Whether a fail-safe has latched in this node object (for good: only a new node clears it)."""
        return self._failsafe_events > 0

    def reset(self) -> bool:
        """Back to READY at the start of the scenario, unless a fail-safe has latched; returns whether it did.

        A reset never clears a latched fail-safe: it is refused and counted
        (``resets_refused``), the state and the first reason stay. Counters of
        the run (frames, rejects, fail-safe events) are kept; the alive
        counters of the node's own frames continue (as a real ECU's do).
        """
        if self.failsafe_latched:
            self._resets_refused += 1
            return False
        self._reset_common()
        self._status_now = True
        return True

    def start(self) -> bool:
        """READY -> RUNNING (the next :meth:`step` is run step 0). Returns whether it started."""
        if self.state != NodeState.READY:
            return False
        self.state = NodeState.RUNNING
        self._status_now = True
        if self._foreign_pending_s is not None:  # a second sender was on the bus before START
            self.enter_failsafe(FailsafeReason.FOREIGN_SENDER, self._foreign_pending_s)
        return True

    def stop(self) -> None:
        """RUNNING/FAILSAFE -> STOPPED: the node stops stepping its model/controller."""
        if self.state in (NodeState.RUNNING, NodeState.FAILSAFE):
            self.state = NodeState.STOPPED
            self._status_now = True

    @property
    def running(self) -> bool:
        """Whether the node steps its model/controller (RUNNING or FAILSAFE)."""
        return self.state in (NodeState.RUNNING, NodeState.FAILSAFE)

    @property
    def run_step(self) -> int:
        """The last run step executed (-1 before the first)."""
        return self._n

    def enter_failsafe(self, reason: FailsafeReason, now_s: float) -> None:
        """Latch the fail-safe (only from RUNNING; the first cause is kept)."""
        if self.state != NodeState.RUNNING:
            return
        self.state = NodeState.FAILSAFE
        self.failsafe_reason = FailsafeReason(reason)
        self.failsafe_step = self._n
        self.failsafe_time_s = float(now_s)
        self._failsafe_events += 1
        self._status_now = True

    def report_loop(self, *, deadline_misses: int | None = None, wake_latency_max_s: float | None = None) -> None:
        """Loop figures for the next heartbeat (from :class:`hil.rt.PeriodicLoop`).

        ``wake_latency_max_s`` is the largest wake latency since the previous
        heartbeat; it is reset to 0 after each heartbeat is built.
        """
        if deadline_misses is not None:
            self._deadline_misses = int(deadline_misses)
        if wake_latency_max_s is not None:
            self._wake_latency_max_s = max(self._wake_latency_max_s, float(wake_latency_max_s))

    # -- receive path -------------------------------------------------------------------
    def on_frame(self, msg: can.Message, now_s: float) -> None:
        """Consume one received frame (never raises on a bad frame).

        Parameters
        ----------
        msg
            The frame as received.
        now_s
            Receive time on the node's clock (s); in lockstep, the current step's time.
        """
        try:
            fid = int(msg.arbitration_id)
        except Exception:
            fid = -1
        own = self._own.get(fid)
        if own is not None and not msg.is_extended_id:
            self._on_foreign_sender(own, now_s)
            return
        if fid == self._id_control and self._secoc is not None and not msg.is_extended_id \
                and len(msg.data) == self._secoc.length and self._secoc.verify_frame(bytes(msg.data)):
            # SecOC before E2E, as in AUTOSAR (SecOC below COM): a refused frame never reaches the
            # parser, so a forgery cannot disturb the alive-counter check of the authentic frames.
            self._foreign_commands += 1
            return
        if fid not in self._not_counted:
            self._rx_since_sync += 1
        guarded = self._guarded.get(fid)
        if guarded is not None:
            st = self.parser.states[guarded]
            before = dict(st.rejects)
        values = self.parser.update(msg, now_s)
        if values is None:
            if guarded is not None:
                new = [r for r, c in st.rejects.items() if c != before.get(r, 0)]
                if new:
                    self._streak += 1
                    if self._streak >= self.max_consecutive_rejects:
                        self.enter_failsafe(REJECT_TO_REASON.get(new[-1], FailsafeReason.INTERNAL_ERROR), now_s)
            return
        if fid == self._id_control:
            self._on_rig_control(values)
            return
        if fid == self._id_sync:
            self._on_sync(values, now_s)
            return
        if guarded is not None:
            self._streak = 0
            self._rx_s[guarded] = float(now_s)
        self._accept(self._name_of[fid], values, now_s)

    def _accept(self, name: str, values: dict, now_s: float) -> None:
        """Subclass hook: an accepted input frame."""

    def _on_foreign_sender(self, name: str, now_s: float) -> None:
        self._foreign_sender[name] += 1
        if self.state == NodeState.RUNNING:
            self.enter_failsafe(FailsafeReason.FOREIGN_SENDER, now_s)
        elif self.state == NodeState.READY and self._foreign_pending_s is None:
            self._foreign_pending_s = float(now_s)

    def _on_rig_control(self, values: dict) -> None:
        # COMMAND is the requested rig state, repeated every 100 ms: act on it only where it
        # changes the node's state (START from READY, STOP from RUNNING/FAILSAFE, RESET from
        # anything but READY), so the repetitions are no-ops.
        command = int(values["COMMAND"])
        if command == RigCommand.START:
            self.start()
        elif command == RigCommand.STOP:
            self.stop()
        elif command == RigCommand.RESET and self.state != NodeState.READY:
            self.reset()

    def _on_sync(self, values: dict, now_s: float) -> None:
        self._sync_ticks += 1
        if int(values["FRAMES"]) != self._rx_since_sync & _U16:
            self._sync_mismatches += 1
            self.enter_failsafe(FailsafeReason.BUS_ERROR, now_s)
        self._rx_since_sync = 0
        self.synced_step = int(values["STEP"])

    def _check_freshness(self, now_s: float) -> None:
        """Latch INPUT_TIMEOUT if a guarded input is stale (or never came within the startup timeout)."""
        if self.state != NodeState.RUNNING:
            return
        for rx in self._rx_s.values():
            if rx is None:
                stale = now_s - self._t0_s > self.startup_timeout_s + TIME_TOLERANCE_S
            else:
                stale = now_s - rx > self.input_timeout_s + TIME_TOLERANCE_S
            if stale:
                self.enter_failsafe(FailsafeReason.INPUT_TIMEOUT, now_s)
                return

    # -- period -------------------------------------------------------------------------
    def step(self, k: int, now_s: float) -> list[can.Message]:
        """One period: the node's work for loop slot ``k`` at time ``now_s``.

        Parameters
        ----------
        k
            The shell's loop slot (increasing; gaps are counted as skipped slots).
        now_s
            The period's time on the node's clock (s).

        Returns
        -------
        list of can.Message
            Frames to send, in order (the heartbeat, when due, first).
        """
        self._calls += 1
        frames: list[can.Message] = []
        if self.running:
            if self._k0 is None:
                self._k0, self._t0_s = int(k), float(now_s)
            n = int(k) - self._k0
            if n <= self._n:
                raise SimulationError(f"{self.NODE}: loop slot {k} does not follow slot {self._k0 + self._n}")
            if self._n >= 0 and n > self._n + 1:
                self._skipped += n - self._n - 1
            self._n = n
            frames = self._run_step(n, float(now_s))
        if self._status_now or (self._calls - 1) % self._status_every == 0:
            frames.insert(0, self._status_frame())
            self._status_now = False
        self._frames_sent += len(frames)
        return frames

    def _run_step(self, n: int, now_s: float) -> list[can.Message]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _status_frame(self) -> can.Message:
        frame = self.encoder.encode(
            self.STATUS_MESSAGE,
            {
                "NODE_STATE": int(self.state),
                "FAILSAFE_REASON": int(self.failsafe_reason),
                "DEADLINE_MISSES": min(self._deadline_misses, _U16),
                "FRAMES_REJECTED": min(self.parser.reject_count(), _U16),
                "WAKE_LATENCY_MAX": self._wake_latency_max_s,
            },
        )
        self._wake_latency_max_s = 0.0
        return frame

    # -- stats --------------------------------------------------------------------------
    def _base_stats(self, cls=NodeStats, **extra) -> NodeStats:
        p = self.parser
        rejects = Counter(p.rejects)
        return cls(
            name=self.NODE,
            state=self.state.name,
            steps=self._n + 1,
            skipped_steps=self._skipped,
            frames_received=sum(st.received for st in p.states.values()) + rejects["unknown_id"] + p.ignored,
            frames_accepted=sum(st.accepted for st in p.states.values()),
            frames_rejected=p.reject_count(),
            frames_ignored=p.ignored,
            rejects=dict(rejects),
            frames_lost=sum(st.frames_lost for st in p.states.values()),
            frames_sent=self._frames_sent,
            failsafe_events=self._failsafe_events,
            failsafe_reason=self.failsafe_reason.name,
            failsafe_step=self.failsafe_step,
            failsafe_time_s=self.failsafe_time_s,
            deadline_misses=self._deadline_misses,
            sync_ticks=self._sync_ticks,
            sync_mismatches=self._sync_mismatches,
            foreign_commands=self._foreign_commands,
            control_rejects=dict(self._secoc.rejects) if self._secoc is not None else {},
            control_accepted=self._secoc.accepted if self._secoc is not None else 0,
            foreign_sender_frames=dict(self._foreign_sender),
            resets_refused=self._resets_refused,
            **extra,
        )
