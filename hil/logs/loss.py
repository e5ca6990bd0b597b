"""One definition of loss: every frame that did not arrive, by cause, never negative (:func:`account_frames`).

A frame of the rig travels from its sender's segment through the gateway
to the far segment (directions: ``fwd`` = ECU -> plant, ``back`` = plant ->
ECU); the logger is on both segments. :class:`FrameAccounting` separates:

``dropped_by_gateway[d]``
    Dropped by the gateway's loss model: intended. From the gateway's
    counters; without them 0 if the direction has no loss model, else unknown (NaN).
``rejected[node][reason]``
    Frames that arrived and the node refused (bad CRC, stale counter, unknown
    ID, ...): not lost, counted apart. From the node's counters; without
    them the last ``FRAMES_REJECTED`` its heartbeat reported (reason
    ``unspecified``; the signal saturates at 65,535).
``lost_on_bus[d]``
    Frames that went missing on a bus: alive-counter gaps of the sender's
    messages on its own segment (over frames whose E2E CRC is right, so
    injected garbage cannot open gaps; a repeated counter is a duplicate),
    plus the frames the gateway released that the far segment does not show
    (every frame on it that is neither the far node's own nor the rig's
    infrastructure came through the gateway, unknown IDs included). The
    frames the logger dropped on a segment are taken off that segment's
    missing frames first (own part, then far part), so frames missing from
    the log only are not bus loss; where it dropped any, these figures are
    lower bounds.
``dropped_by_logger[segment]``
    Frames the logger received but could not write (its own counters; 0 with a note where the log records none).
``unknown[d]``
    Frames a process ended or died holding, whose fate no counter tells: the
    frames the gateway still held past their release time when it stopped
    (those not yet due -- a lockstep run's last steps -- are in flight, not
    lost); or, when the gateway died
    without its counters, every frame of ``d`` that entered it by the log and
    never reached the far segment (loss-model drops included, as they cannot
    be told apart). For a log alone (no run folder) frames still within the
    largest delay at the end of the log are in flight, not lost.

``frames_lost`` = the sum of everything that did not arrive:
``dropped_by_gateway + lost_on_bus + dropped_by_logger + unknown`` (NaN parts count 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FrameAccounting", "account_frames", "SENDER_SEGMENT", "DIRECTIONS", "INFRASTRUCTURE"]

#: DBC transmitter -> the segment it sits on.
SENDER_SEGMENT = {"ECU": "ecu", "PLANT": "plant"}
#: Gateway directions: (source segment, destination segment, transmitter).
DIRECTIONS = {"fwd": ("ecu", "plant", "ECU"), "back": ("plant", "ecu", "PLANT")}
#: Messages the gateway never forwards (:data:`hil.rig.gateway.NOT_FORWARDED`): on a segment they are not its.
INFRASTRUCTURE = ("RIG_CONTROL", "RIG_SYNC", "GATEWAY_STATUS", "LOGGER_STATUS")
_COUNTER_MOD = 15  # E2E Profile 1 alive counter 0..14 (15 is invalid)


@dataclass
class FrameAccounting:
    """Frames that did not arrive, by cause (see the module docstring); all counts >= 0."""

    dropped_by_gateway: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)
    lost_on_bus: dict = field(default_factory=dict)
    dropped_by_logger: dict = field(default_factory=dict)
    unknown: dict = field(default_factory=dict)
    detail: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @staticmethod
    def _sum(d: dict) -> float:
        vals = [float(v) for v in d.values()]
        return float(sum(v for v in vals if math.isfinite(v))) if vals else 0.0

    def lost_in(self, direction: str) -> float:
        """Frames of ``direction`` that did not arrive (loss model, bus, unknown; logger drops are per segment)."""
        parts = (self.dropped_by_gateway.get(direction, 0), self.lost_on_bus.get(direction, 0),
                 self.unknown.get(direction, 0))
        return float(sum(float(p) for p in parts if math.isfinite(float(p))))

    @property
    def frames_lost(self) -> float:
        """Everything that did not arrive: both directions and the logger's drops."""
        return sum(self.lost_in(d) for d in DIRECTIONS) + self._sum(self.dropped_by_logger)

    @property
    def frames_rejected(self) -> float:
        return float(sum(sum(r.values()) for r in self.rejected.values()))

    def to_dict(self) -> dict:
        """JSON-ready (``summary.json`` ``frames_lost_detail``; unknown model drops as None)."""
        def clean(d):
            return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

        return {"dropped_by_gateway": clean(self.dropped_by_gateway), "lost_on_bus": dict(self.lost_on_bus),
                "dropped_by_logger": dict(self.dropped_by_logger), "unknown": dict(self.unknown),
                "rejected": {n: dict(r) for n, r in self.rejected.items()}, "detail": self.detail}


def _sender_segment(message) -> str | None:
    return next((SENDER_SEGMENT[s] for s in (message.senders or ()) if s in SENDER_SEGMENT), None)


def _gaps(counters: np.ndarray) -> int:
    """Frames missing between consecutive alive counters (a repeat is a duplicate; 15 is invalid and skipped)."""
    c = np.asarray(counters, dtype=np.int64)
    c = c[c < _COUNTER_MOD]
    if c.size < 2:
        return 0
    d = np.mod(np.diff(c), _COUNTER_MOD)
    return int(np.maximum(d - 1, 0).sum())


def _own_segment_gaps(decoded) -> dict[str, dict[str, int]]:
    """Per direction, ``{MESSAGE@segment: gaps}`` of each node's messages on the node's own segment.

    Counted over the frames whose E2E CRC is right when the raw sequence has gaps (only then is the
    CRC checked, frame by frame, with the codec's check: injected or corrupted frames open no gap).
    """
    from hil.can.codec import e2e_layout

    table = decoded.table
    out: dict[str, dict[str, int]] = {d: {} for d in DIRECTIONS}
    for name, cols in decoded.messages.items():
        m = cols.decoder.message
        seg = _sender_segment(m)
        code = table.segment_code(seg) if seg is not None else None
        if code is None or "COUNTER" not in cols.values:
            continue
        on_seg = table.segment[cols.rows] == code
        counters = np.asarray(cols.values["COUNTER"])[on_seg]
        gaps = _gaps(counters)
        layout = e2e_layout(m)
        if gaps and layout is not None:
            rows = cols.rows[on_seg]
            valid = np.fromiter((layout.check(table.data(int(i))) for i in rows), dtype=bool, count=rows.size)
            gaps = _gaps(counters[valid])
        if gaps:
            direction = "fwd" if seg == "ecu" else "back"
            out[direction][f"{name}@{seg}"] = gaps
    return out


def _arrived_from_gateway(decoded, db, direction: str) -> int:
    """Frames on ``direction``'s far segment that came through the gateway (not the far node's, not infrastructure)."""
    table = decoded.table
    _src, dst, _sender = DIRECTIONS[direction]
    code = table.segment_code(dst)
    if code is None:
        return 0
    far_node = next(k for k, v in SENDER_SEGMENT.items() if v == dst)
    not_through = set()
    for m in db.messages:
        if m.name in INFRASTRUCTURE or far_node in (m.senders or ()):
            not_through.add((int(m.frame_id), bool(m.is_extended_frame)))
    on = table.segment == code
    key = table.arbitration_id.astype(np.int64) * 2 + table.is_extended_id.astype(np.int64)
    excluded = np.array([fid * 2 + int(ext) for fid, ext in not_through], dtype=np.int64)
    return int(np.count_nonzero(on & ~np.isin(key, excluded)))


def _heartbeat_rejects(decoded, node: str) -> dict[str, int]:
    status = {"plant": "PLANT_STATUS", "ecu": "ECU_STATUS"}[node]
    _, rej = decoded.signal(status, "FRAMES_REJECTED", node)
    return {"unspecified": int(rej[-1])} if rej.size and int(rej[-1]) else {}


def _take_logger_drops(own: dict, far: dict, dropped: dict) -> None:
    """Take each segment's logger drops off its missing frames, own part first, then far part (in place)."""
    for seg, n in dropped.items():
        left = int(n)
        for part, direction in ((own, "fwd" if seg == "ecu" else "back"), (far, "back" if seg == "ecu" else "fwd")):
            take = min(left, part.get(direction, 0))
            part[direction] = part.get(direction, 0) - take
            left -= take


def account_frames(decoded, db, counters, delays: dict, *, loss_models: dict | None = None,
                   gateway_ran: bool = False) -> FrameAccounting:
    """Account for every frame of a run (see the module docstring).

    Parameters
    ----------
    decoded : hil.logs.decode.DecodedLog
        The run's frames, decoded.
    db : cantools Database
        The DBC the log was decoded with.
    counters : hil.logs.counters.RunCounters
        The processes' own counters.
    delays : dict
        ``{direction: hil.logs.jitter.DelayMatch}``: the frames matched across the segments.
    loss_models : dict, optional
        ``{direction: loss model kind}`` of the run's scenario (``"none"``: the model drops nothing).
    gateway_ran : bool
        The gateway was one of the run's processes (a run folder of ``hil run``): without its
        counters it died, and what it held is unknown rather than in flight.
    """
    acc = FrameAccounting()
    gw = counters.gateway
    own = _own_segment_gaps(decoded)
    own_n = {d: sum(v.values()) for d, v in own.items()}
    far: dict[str, int] = {}
    for d in DIRECTIONS:
        if gw is not None and d in gw:
            acc.dropped_by_gateway[d] = int(gw[d].get("lost", 0))
            released = int(gw[d].get("forwarded", 0))
            far[d] = max(0, released - _arrived_from_gateway(decoded, db, d))
            held = counters.held_at_gateway_exit(d)
            acc.unknown[d] = int(held or 0)
        else:
            kind = (loss_models or {}).get(d)
            acc.dropped_by_gateway[d] = 0 if kind == "none" else math.nan
            m = delays.get(d)
            acc.unknown[d] = (m.lost + (m.in_flight if gateway_ran else 0)) if m is not None else 0
    if gw is None:
        acc.notes.append("no gateway counters (nodes/gateway.json): frames that entered the gateway and did not "
                         "reach the far segment are counted as unknown" + (" (it died)" if gateway_ran else ""))
    dropped = counters.logger_dropped
    acc.dropped_by_logger = ({str(k): int(v) for k, v in dropped.items()} if dropped is not None
                             else {seg: 0 for seg in decoded.table.segments})
    raw_own, raw_far = dict(own_n), dict(far)
    _take_logger_drops(own_n, far, acc.dropped_by_logger)
    for d in DIRECTIONS:
        acc.lost_on_bus[d] = int(own_n.get(d, 0) + far.get(d, 0))
    if any(acc.dropped_by_logger.values()):
        acc.notes.append("the logger dropped frames: the bus-loss figures are lower bounds")
    for node in ("plant", "ecu"):
        r = counters.rejects(node)
        acc.rejected[node] = r if r is not None else _heartbeat_rejects(decoded, node)
    acc.detail = {"counter_gaps": {k: v for d in DIRECTIONS for k, v in own[d].items()},
                  "released_not_on_far_segment": raw_far, "counter_gaps_by_direction": raw_own}
    acc.notes += counters.notes
    return acc
