"""The counters of one rig node (:class:`NodeStats`): what :attr:`hil.rig.node.RigNode.stats` returns."""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["NodeStats"]


@dataclass
class NodeStats:
    """Counters of one node (a snapshot; see :attr:`RigNode.stats`).

    Attributes
    ----------
    name, state
        Node name (``PLANT``/``ECU``) and its current state name.
    steps, skipped_steps
        Run steps executed; loop slots skipped between two :meth:`RigNode.step` calls.
    frames_received, frames_accepted, frames_rejected, frames_ignored
        Frames handed to :meth:`RigNode.on_frame`; accepted by the parser;
        rejected (all reasons); of DBC messages the node does not watch.
    rejects
        Rejected frames by :data:`hil.can.parser.REJECT_REASONS` reason.
    frames_lost
        Frames of watched messages inferred missing from alive-counter gaps.
    frames_sent
        Frames returned by :meth:`RigNode.step`.
    failsafe_events, failsafe_reason, failsafe_step, failsafe_time_s
        Fail-safe entries (0 or 1 per run: it latches), the first cause
        (name), the run step and the ``now_s`` at which it was entered.
    deadline_misses
        As last reported by the shell's loop (:meth:`RigNode.report_loop`).
    sync_ticks, sync_mismatches
        ``RIG_SYNC`` frames accepted; of them, how many announced a frame
        count different from what arrived (a frame lost on the bus).
    foreign_commands
        ``RIG_CONTROL`` frames ignored because their MAC or freshness failed
        (a forgery, a replay, or a command of another run).
    control_rejects
        The same by reason (:data:`hil.can.secoc.REJECT_REASONS`).
    control_accepted
        ``RIG_CONTROL`` frames whose MAC and freshness verified (0 without a key).
    foreign_sender_frames
        Frames with the node's own transmit IDs that it did not send, by message name.
    resets_refused
        Resets (``reset()`` or ``RIG_CONTROL`` RESET) refused because a fail-safe had latched.
    """

    name: str
    state: str
    steps: int = 0
    skipped_steps: int = 0
    frames_received: int = 0
    frames_accepted: int = 0
    frames_rejected: int = 0
    frames_ignored: int = 0
    rejects: dict = field(default_factory=dict)
    frames_lost: int = 0
    frames_sent: int = 0
    failsafe_events: int = 0
    failsafe_reason: str = "NONE"
    failsafe_step: int | None = None
    failsafe_time_s: float | None = None
    deadline_misses: int = 0
    sync_ticks: int = 0
    sync_mismatches: int = 0
    foreign_commands: int = 0
    control_rejects: dict = field(default_factory=dict)
    control_accepted: int = 0
    foreign_sender_frames: dict = field(default_factory=dict)
    resets_refused: int = 0
