"""What one periodic frame stream lives through on the gateway, in simulated steps: the offline simulator's view of the bus.

A control stream (the ECU's ``STEERING_CMD``, the plant's ``TRACKING_STATE``
or ``TRACKING_AUX``) sends frame ``j`` at step ``j`` (``j = 0, 1, ...``). The
rig's gateway (:class:`hil.rig.gateway.Gateway`, simulated time) and this
module treat it alike, with the same models built from the same
:class:`~hil.scenario.DelaySpec`/:class:`~hil.scenario.LossSpec` and the same
generators (:func:`hil.delay_models.stream_generators`):

1. the stream's loss model decides, frame by frame, whether frame ``j`` is lost;
2. a kept frame draws its delay ``d_j = model.sample(j dt)`` and is released at
   step ``r_j = j + round(d_j / dt)``, but never before the previous kept frame
   of the stream (``r_j = max(r_j, r_prev)``: per-ID order);
3. the receiver checks each released frame's alive counter with the E2E
   Profile 1 sequence rule (:func:`hil.can.e2e.sequence_check`; counter
   ``(c0 + j) mod 15``), rejecting repetitions and jumps beyond
   ``max_delta_counter``;
4. at step ``k`` the receiver uses the newest frame accepted with ``r_j <= k``
   (lockstep order: frames released at ``k`` are consumed before the
   receiver's step ``k``; nothing yet: the signal's initial value 0).

So the receiver's input at step ``k`` is the sender's signal delayed by
``k - newest(k)`` steps: a :class:`~hil.delay.DelayModel`
(:class:`StreamDelay`) for the simulator's delay lines. The rig's nodes also
watch their inputs' age; where a stream's newest accepted frame gets older
than the receiver's timeout, or too many frames in a row are rejected, the
rig latches a fail-safe that the simulator does not model: :class:`FrameStream`
reports the first step at which that would happen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.can.e2e import COUNTER_MODULO, sequence_check
from hil.delay import DelayModel
from hil.delay_models import stream_generators
from hil.errors import ConfigError

__all__ = ["FrameStream", "StreamDelay", "stream_delay"]


@dataclass(frozen=True)
class FrameStream:
    """The fate of every frame of one stream and the receiver's newest accepted frame per step.

    Attributes
    ----------
    release_step
        Step each frame is released at (``-1``: lost), shape ``(n,)``.
    accepted
        Whether the receiver accepted each frame.
    newest
        Newest accepted frame index at each receiver step (``-1``: none yet), shape ``(n,)``.
    lost, held_by_order, rejected
        Frames lost by the loss model, held back by per-ID order, rejected by the sequence check.
    failsafe_step
        First receiver step at which the rig's node would latch a fail-safe on this
        stream (its newest accepted frame older than ``timeout_steps``, or
        ``max_consecutive_rejects`` rejects in a row); ``None``: never.
    """

    release_step: np.ndarray
    accepted: np.ndarray
    newest: np.ndarray
    lost: int
    held_by_order: int
    rejected: int
    failsafe_step: int | None

    @classmethod
    def simulate(cls, delay_spec, loss_spec, *, seed: int, direction: str, frame_id: int, n_steps: int,
                 dt_s: float, is_extended: bool = False, counter0: int = 0, max_delta_counter: int = 2,
                 timeout_steps: int | None = None, startup_steps: int | None = None,
                 max_consecutive_rejects: int = 3) -> FrameStream:
        """Run the stream's frames ``0 .. n_steps - 1`` through the gateway's models (module docstring)."""
        if n_steps < 0 or not dt_s > 0:
            raise ConfigError(f"a frame stream needs n_steps >= 0 and dt_s > 0, got {n_steps}, {dt_s}")
        rng_delay, rng_loss = stream_generators(seed, direction, frame_id, is_extended)
        delay, loss = delay_spec.build(rng_delay), loss_spec.build(rng_loss)
        release = np.full(n_steps, -1, dtype=np.int64)
        prev, held, n_lost = None, 0, 0
        for j in range(n_steps):
            if loss.lost():
                n_lost += 1
                continue
            r = j + round(delay.sample(j * dt_s) / dt_s)
            if prev is not None and r < prev:
                r, held = prev, held + 1
            release[j] = prev = r
        accepted, rejected = cls._sequence(release, counter0, max_delta_counter)
        newest = cls._newest(release, accepted, n_steps)
        fs = cls._failsafe(newest, release, accepted, timeout_steps, startup_steps, max_consecutive_rejects)
        return cls(release_step=release, accepted=accepted, newest=newest, lost=n_lost, held_by_order=held,
                   rejected=rejected, failsafe_step=fs)

    @staticmethod
    def _sequence(release: np.ndarray, counter0: int, max_delta: int) -> tuple[np.ndarray, int]:
        accepted = np.zeros(release.size, dtype=bool)
        reference, rejected = None, 0
        for j in np.flatnonzero(release >= 0):  # release order = frame order (per-ID order)
            counter = (counter0 + int(j)) % COUNTER_MODULO
            reason, _ = sequence_check(reference, counter, max_delta)
            if reason is None:
                accepted[j] = True
            else:
                rejected += 1
            if reason != "stale_counter":
                reference = counter
        return accepted, rejected

    @staticmethod
    def _newest(release: np.ndarray, accepted: np.ndarray, n_steps: int) -> np.ndarray:
        newest = np.full(n_steps, -1, dtype=np.int64)
        j = np.flatnonzero(accepted)
        r = release[j]
        keep = r < n_steps
        newest_at = np.full(n_steps, -1, dtype=np.int64)
        # several frames released at one step: the last one (the newest) wins
        np.maximum.at(newest_at, r[keep], j[keep])
        np.maximum.accumulate(newest_at, out=newest)
        return newest

    @staticmethod
    def _failsafe(newest, release, accepted, timeout_steps, startup_steps, max_rejects) -> int | None:
        steps = []
        k = np.arange(newest.size)
        if timeout_steps is not None:
            last = np.full(newest.size, -1, dtype=np.int64)  # step the newest accepted frame arrived at
            have = newest >= 0
            last[have] = release[newest[have]]
            stale = have & (k - last > timeout_steps)
            if startup_steps is not None:
                stale |= ~have & (k > startup_steps)
            if stale.any():
                steps.append(int(np.argmax(stale)))
        delivered = np.flatnonzero(release >= 0)
        run = 0
        for j in delivered:
            run = 0 if accepted[j] else run + 1
            if run >= max_rejects:
                steps.append(int(release[j]))
                break
        return min(steps) if steps else None

    def delay_steps(self) -> np.ndarray:
        """The receiver's input delay per step, ``k - newest(k)`` (``k + 1`` before the first frame)."""
        return np.arange(self.newest.size) - self.newest


class StreamDelay(DelayModel):
    """Per-step delays of a batch of runs from their streams' :meth:`FrameStream.delay_steps`.

    Parameters
    ----------
    steps
        ``(n_runs, n_steps)`` delays in steps (or ``(n_steps,)`` for one run); beyond the last
        step the last delay holds.
    """

    def __init__(self, steps: np.ndarray) -> None:
        steps = np.atleast_2d(np.asarray(steps, dtype=np.int64))
        if steps.size and steps.min() < 0:
            raise ConfigError("a stream delay cannot be negative")
        self._steps = steps

    def steps_at(self, k: int) -> np.ndarray:
        return self._steps[:, min(k, self._steps.shape[1] - 1)]

    @property
    def max_steps(self) -> int:
        return int(self._steps.max(initial=0))


def stream_delay(streams: list[FrameStream]) -> StreamDelay:
    """The :class:`StreamDelay` of one stream per run (all of one length)."""
    return StreamDelay(np.stack([s.delay_steps() for s in streams]))
