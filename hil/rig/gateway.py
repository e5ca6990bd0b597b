"""The delay gateway: forwards frames between the ECU and plant segments with a delay and loss model per direction.

Directions: ``"fwd"`` is ECU -> plant (received on the ECU segment, released
on the plant segment; the paper's input delay, Fig. 5a), ``"back"`` is plant
-> ECU. Per received frame (:meth:`Gateway.on_frame`):

1. frames of the rig's infrastructure (:data:`NOT_FORWARDED`: ``RIG_CONTROL``
   and ``RIG_SYNC``, which the orchestrator and the gateway send on both
   segments themselves, and the gateway's and logger's own heartbeats) are
   not forwarded; everything else is, valid or not, known ID or not (the
   gateway models the link; receivers do the checking). The nodes'
   heartbeats ``ECU_STATUS``/``PLANT_STATUS`` cross the link like data: a
   peer's health is learnt through the same delays and losses;
2. the direction's loss model decides whether the frame is dropped (counted
   in ``lost``; a lost frame draws no delay);
3. the delay model draws ``d`` for the receive time ``t`` (run time, for a
   trace), and the release time is ``r = t + d``, then
   ``r = max(r, r_prev)`` with ``r_prev`` the release time of the previous
   frame of the same ID in that direction: a frame never overtakes an
   earlier one of its ID (frames of different IDs may overtake each other).
   Equal release times leave in receive order.

**Second sender** (cf. panda's relay-malfunction check). On each segment the
gateway is the only sender of the other segment's node's IDs (on the plant
segment, the ECU's ``STEERING_CMD`` and ``ECU_STATUS``; on the ECU segment,
the plant's messages), and it never receives its own frames. A frame with
one of those IDs arriving *from* that segment was sent by someone else (on
SocketCAN, anyone on the interface). The gateway counts it
(``foreign_sender_frames`` of the direction, by message), latches its
``GATEWAY_STATUS`` to ``FAILSAFE`` / ``FOREIGN_SENDER`` (the orchestrator
ends the run on it) and still forwards it, so the node whose ID it is sees a
frame with its own ID and latches ``FOREIGN_SENDER`` too (:mod:`hil.rig.node`).

:meth:`Gateway.due` returns the frames whose release time has come, in
release order, and records for each the delay it *actually* applied:
``now - t`` with ``now`` the time passed to :meth:`due` (the shell passes the
time it is about to send at, so the record includes its wake-up latency).
:meth:`next_release_s` is the absolute deadline the shell sleeps until.

Time bases. Real time (``step_s=None``): times are seconds on the shell's
clock. Simulated time (``step_s = dt``, the lockstep mode): a time ``t``
maps to the integer step ``round(t / dt)`` and a delay ``d`` to
``round(d / dt)`` steps (nearest, ties to even), so release times are exact
integers: a constant delay of ``n dt`` is exactly ``n`` steps.
"""

from __future__ import annotations

import heapq
import itertools
from array import array
from dataclasses import dataclass, field

import can
import numpy as np
from cantools.database.can import Database

from hil.can.codec import E2EEncoder, load_dbc, transmit_ids
from hil.can.enums import FailsafeReason, NodeState
from hil.errors import ConfigError
from hil.delay_models import stream_generators
from hil.scenario.gateway import DIRECTIONS, GatewayConfig

__all__ = ["Gateway", "GatewayStats", "DirectionStats", "NOT_FORWARDED", "SEGMENT_OF", "delay_summary"]

#: Messages the gateway never forwards.
NOT_FORWARDED = ("RIG_CONTROL", "RIG_SYNC", "GATEWAY_STATUS", "LOGGER_STATUS")
#: The segment each direction delivers to.
SEGMENT_OF = {"fwd": "plant", "back": "ecu"}
#: The DBC node whose frames each direction carries.
SOURCE_NODE = {"fwd": "ECU", "back": "PLANT"}
_U16 = 0xFFFF


def delay_summary(values_s) -> dict:
    """``{"n", "p50", "p99", "max", "mean"}`` of delays in seconds (``None`` values for none)."""
    a = np.asarray(values_s, dtype=float)
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean())}


@dataclass
class DirectionStats:
    """What happened to the frames of one direction.

    Attributes
    ----------
    received
        Frames handed to :meth:`Gateway.on_frame`.
    not_forwarded
        Infrastructure frames (:data:`NOT_FORWARDED`).
    lost
        Frames dropped by the loss model.
    forwarded
        Frames released by :meth:`Gateway.due`.
    held_by_order
        Frames whose release was pushed back to keep per-ID order.
    foreign_sender_frames
        Frames received with an ID only the gateway sends on that segment (a second sender), by
        message name; forwarded all the same.
    max_queue
        Largest number of frames waiting at once.
    sampled_s, scheduled_s, applied_s
        Per forwarded frame: the model's delay draw, the delay scheduled
        (after the per-ID order rule), and the delay actually applied
        (``due`` time - receive time), s.
    """

    received: int = 0
    not_forwarded: int = 0
    lost: int = 0
    forwarded: int = 0
    held_by_order: int = 0
    foreign_sender_frames: dict = field(default_factory=dict)
    max_queue: int = 0
    sampled_s: array = field(default_factory=lambda: array("d"))
    scheduled_s: array = field(default_factory=lambda: array("d"))
    applied_s: array = field(default_factory=lambda: array("d"))

    def summary(self) -> dict:
        """Counts and ``applied``/``late`` delay summaries (``late`` = applied - scheduled)."""
        late = np.asarray(self.applied_s) - np.asarray(self.scheduled_s)
        return {
            "received": self.received,
            "forwarded": self.forwarded,
            "lost": self.lost,
            "not_forwarded": self.not_forwarded,
            "held_by_order": self.held_by_order,
            "foreign_sender_frames": dict(self.foreign_sender_frames),
            "max_queue": self.max_queue,
            "applied_s": delay_summary(self.applied_s),
            "late_s": delay_summary(late),
        }


@dataclass
class GatewayStats:
    """Per-direction :class:`DirectionStats` and the configuration they came from."""

    fwd: DirectionStats
    back: DirectionStats
    models: dict

    def direction(self, d: str) -> DirectionStats:
        return self.fwd if d == "fwd" else self.back

    @property
    def frames_lost(self) -> int:
        return self.fwd.lost + self.back.lost

    def summary(self) -> dict:
        return {"fwd": self.fwd.summary(), "back": self.back.summary(), "models": self.models}


class _Direction:
    """One direction: its models' specs, the per-stream models (built on first use), queue and counters."""

    def __init__(self, name: str, spec_delay, spec_loss, seed: int) -> None:
        self.name = name
        self.spec_delay, self.spec_loss, self.seed = spec_delay, spec_loss, seed
        self.streams: dict = {}
        self.heap: list = []
        self.last_release: dict = {}
        self.stats = DirectionStats()
        self.released_since_sync = 0

    def stream(self, key_id: tuple[int, bool]):
        """``(delay model, loss model)`` of the frame stream ``(frame_id, extended)``."""
        models = self.streams.get(key_id)
        if models is None:
            rng_delay, rng_loss = stream_generators(self.seed, self.name, *key_id)
            models = self.streams[key_id] = (self.spec_delay.build(rng_delay), self.spec_loss.build(rng_loss))
        return models

    def describe(self) -> dict:
        rng = np.random.default_rng(0)  # a model's description does not depend on its draws
        return {"delay": self.spec_delay.build(rng).describe(), "loss": self.spec_loss.build(rng).describe()}


class Gateway:
    """Delay/loss bridge between the ECU and plant segments (pure, time-injected).

    Parameters
    ----------
    config
        Delay and loss per direction, seed (:class:`hil.scenario.GatewayConfig`).
    step_s
        ``None`` for real time (seconds); the step ``dt`` for simulated time
        (lockstep), see the module docstring.
    start_s
        Run start on the time base of ``now_s`` (a delay trace's ``t = 0``).
    db
        The DBC (``None`` loads the rig's).

    Notes
    -----
    Random streams: each frame stream (one ID in one direction) has its own delay and loss
    model with its own generators (:func:`hil.delay_models.stream_generators`), created at its
    first frame; so a stream's delays do not change when a loss model is added or when other
    IDs' traffic changes, and the run is reproducible from the seed alone. The offline
    simulator runs the same models on the control streams (:mod:`hil.delay_stream`).
    """

    def __init__(
        self,
        config: GatewayConfig = GatewayConfig(),
        *,
        step_s: float | None = None,
        start_s: float = 0.0,
        db: Database | None = None,
    ) -> None:
        if step_s is not None and not (isinstance(step_s, (int, float)) and step_s > 0):
            raise ConfigError(f"gateway step_s must be a positive number of seconds or None, got {step_s!r}")
        self.config = config
        self.step_s = None if step_s is None else float(step_s)
        self.start_s = float(start_s)
        self.db = load_dbc() if db is None else db
        self._dirs = {d: _Direction(d, config.delay(d), config.loss(d), config.seed) for d in DIRECTIONS}
        self._not_forwarded = {self.db.get_message_by_name(n).frame_id for n in NOT_FORWARDED}
        # per direction: the IDs the gateway alone sends onto the segment that direction comes from
        self._foreign = {d: transmit_ids(self.db, SOURCE_NODE[o]) for d, o in (("fwd", "back"), ("back", "fwd"))}
        #: When the gateway first saw a second sender (its time base), or None.
        self.foreign_sender_s: float | None = None
        self._seq = itertools.count()
        # One encoder per segment: each segment carries its own alive-counter sequence.
        self._encoders = {seg: E2EEncoder(self.db, clip=True) for seg in SEGMENT_OF.values()}

    # -- time base ------------------------------------------------------------------------
    def _key(self, t_s: float):
        return t_s if self.step_s is None else round(t_s / self.step_s)

    def _seconds(self, key) -> float:
        return key if self.step_s is None else key * self.step_s

    def _dir(self, direction: str) -> _Direction:
        try:
            return self._dirs[direction]
        except KeyError:
            raise ConfigError(f"gateway direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}") from None

    # -- forwarding -----------------------------------------------------------------------
    def on_frame(self, msg: can.Message, direction: str, now_s: float) -> bool:
        """Schedule a received frame.

        Parameters
        ----------
        msg
            The frame as received.
        direction
            ``"fwd"`` (came from the ECU segment) or ``"back"`` (from the plant segment).
        now_s
            Receive time (s).

        Returns
        -------
        bool
            Whether the frame was scheduled (False: infrastructure or lost).
        """
        d = self._dir(direction)
        st = d.stats
        st.received += 1
        try:
            fid = int(msg.arbitration_id)
            key_id = (fid, bool(msg.is_extended_id))
        except Exception:
            fid, key_id = -1, (-1, False)
        if fid in self._not_forwarded and not key_id[1]:
            st.not_forwarded += 1
            return False
        foreign = None if key_id[1] else self._foreign[d.name].get(fid)
        if foreign is not None:
            st.foreign_sender_frames[foreign] = st.foreign_sender_frames.get(foreign, 0) + 1
            if self.foreign_sender_s is None:
                self.foreign_sender_s = float(now_s)
        delay, loss = d.stream(key_id)
        if loss.lost():
            st.lost += 1
            return False
        sampled = delay.sample(now_s - self.start_s)
        t0 = self._key(now_s)
        release = t0 + (sampled if self.step_s is None else round(sampled / self.step_s))
        prev = d.last_release.get(key_id)
        if prev is not None and release < prev:
            release = prev
            st.held_by_order += 1
        d.last_release[key_id] = release
        heapq.heappush(d.heap, (release, next(self._seq), msg, t0, sampled))
        if len(d.heap) > st.max_queue:
            st.max_queue = len(d.heap)
        return True

    def due(self, now_s: float, direction: str | None = None) -> list[tuple[str, can.Message]]:
        """Release every frame whose release time is at or before ``now_s``.

        Parameters
        ----------
        now_s
            The time the frames are sent at (s); recorded as their release.
        direction
            Only this direction (``None``: both, fwd first).

        Returns
        -------
        list of (direction, can.Message)
            In release order within each direction.
        """
        now = self._key(now_s)
        out = []
        for name in DIRECTIONS if direction is None else (direction,):
            d = self._dir(name)
            heap, st = d.heap, d.stats
            while heap and heap[0][0] <= now:
                release, _, msg, t0, sampled = heapq.heappop(heap)
                out.append((name, msg))
                st.forwarded += 1
                st.sampled_s.append(sampled)
                st.scheduled_s.append(self._seconds(release - t0))
                st.applied_s.append(self._seconds(now - t0))
                d.released_since_sync += 1
        return out

    def next_release_s(self, direction: str | None = None) -> float | None:
        """Absolute time (s) of the earliest pending release, ``None`` if nothing waits."""
        names = DIRECTIONS if direction is None else (direction,)
        heads = [self._dir(n).heap[0][0] for n in names if self._dir(n).heap]
        return self._seconds(min(heads)) if heads else None

    def pending(self, direction: str | None = None, *, due_by_s: float | None = None) -> int:
        """Frames waiting for release; with ``due_by_s``, only those whose release time is at or before it."""
        names = DIRECTIONS if direction is None else (direction,)
        if due_by_s is None:
            return sum(len(self._dir(n).heap) for n in names)
        by = self._key(due_by_s)
        return sum(sum(1 for entry in self._dir(n).heap if entry[0] <= by) for n in names)

    # -- frames of its own ----------------------------------------------------------------
    def sync_frame(self, direction: str, k: int) -> can.Message:
        """The lockstep ``RIG_SYNC`` closing step ``k`` on the segment ``direction`` delivers to.

        ``FRAMES`` is the number of frames :meth:`due` released in that
        direction since the previous ``RIG_SYNC`` there.
        """
        d = self._dir(direction)
        frames = d.released_since_sync & _U16
        d.released_since_sync = 0
        return self._encoders[SEGMENT_OF[direction]].encode("RIG_SYNC", {"STEP": int(k) & 0xFFFFFFFF, "FRAMES": frames})

    def status_frames(
        self,
        *,
        state: NodeState = NodeState.RUNNING,
        reason: FailsafeReason = FailsafeReason.NONE,
        deadline_misses: int = 0,
        wake_latency_max_s: float = 0.0,
    ) -> dict[str, can.Message]:
        """The ``GATEWAY_STATUS`` heartbeat for each segment (``{"ecu": msg, "plant": msg}``).

        Once a second sender was seen (:attr:`foreign_sender_s`) the state is ``FAILSAFE`` with
        reason ``FOREIGN_SENDER``, whatever ``state`` and ``reason`` say (a latch, as in the nodes).
        """
        if self.foreign_sender_s is not None:
            state, reason = NodeState.FAILSAFE, FailsafeReason.FOREIGN_SENDER
        values = {
            "NODE_STATE": int(state),
            "FAILSAFE_REASON": int(reason),
            "DEADLINE_MISSES": min(int(deadline_misses), _U16),
            "FRAMES_REJECTED": 0,
            "WAKE_LATENCY_MAX": float(wake_latency_max_s),
        }
        return {seg: enc.encode("GATEWAY_STATUS", values) for seg, enc in self._encoders.items()}

    # -- reporting ------------------------------------------------------------------------
    @property
    def stats(self) -> GatewayStats:
        """The live per-direction statistics."""
        return GatewayStats(
            fwd=self._dirs["fwd"].stats,
            back=self._dirs["back"].stats,
            models={
                n: d.describe() for n, d in self._dirs.items()
            } | {"seed": self.config.seed, "step_s": self.step_s},
        )
