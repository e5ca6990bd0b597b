"""Per-frame delay and loss models of the delay gateway.

A :class:`FrameDelayModel` answers "how long is a frame received at run time
``t_s`` held" (seconds); a :class:`LossModel` answers "is this frame lost".
The gateway (:mod:`hil.rig.gateway`) draws one delay and one loss decision per
frame and direction. These are per-*frame* models for the rig; the offline
simulator's :class:`hil.delay.DelayModel` is per-*step* and only ever needs the
constant case of these (a constant frame delay of ``n dt`` is the simulator's
``ConstantDelay(n dt)``, which is what the lockstep test compares).

Delay models (``[gateway].fwd`` / ``.back`` tables, see docs/rig.md):

``constant``  ``delay_s``
    Every frame is held ``delay_s``.
``uniform``   ``min_s``, ``max_s``
    Bounded uniform jitter, ``d ~ U[min_s, max_s]``.
``normal``    ``mean_s``, ``std_s``, optional ``min_s``, ``max_s``
    Truncated normal, ``d ~ N(mean_s, std_s^2)`` conditioned on
    ``min_s <= d <= max_s`` (defaults ``max(0, mean - 3 std)`` and
    ``mean + 3 std``). Sampled exactly by inverting the CDF on the truncated
    interval: ``d = mean + std * Phi^-1(Phi(a) + u (Phi(b) - Phi(a)))``,
    ``u ~ U[0, 1)``, ``a, b`` the standardized bounds.
``trace``     ``file``, optional ``interpolation`` (``"linear"`` | ``"hold"``)
    A time-varying delay from a CSV file with header ``t_s,delay_s``; the
    delay of a frame received at run time ``t`` is the trace at ``t``,
    linearly interpolated between rows or held from the last row at or
    before ``t``. Before the first row the first delay applies, after the
    last row the last delay (the trace is never extrapolated).

Loss models (``[gateway].loss`` / ``.fwd_loss`` / ``.back_loss``):

``none``
    Nothing is lost.
``bernoulli`` ``p``
    Each frame is lost independently with probability ``p``.
``gilbert_elliott`` ``p_enter``, ``p_exit``, optional ``loss_good`` (0), ``loss_bad`` (1)
    Two-state Markov chain advanced once per frame: Good -> Bad with
    probability ``p_enter``, Bad -> Good with ``p_exit``; in a state a frame
    is lost with that state's loss probability. With the defaults a burst
    (run of consecutive losses) has a geometric length of mean ``1 / p_exit``
    frames, a gap of mean ``1 / p_enter`` frames, and the long-run loss rate
    is ``p_enter / (p_enter + p_exit)``. The chain starts in Good. The chain
    transitions *before* each frame's loss draw.

Randomness: every model takes a :class:`numpy.random.Generator` and draws in
blocks (:data:`BLOCK`) for speed; the sequence of values depends only on the
generator's seed, not on when the gateway asks for them. The gateway keeps one
delay model and one loss model per *frame stream* (one arbitration ID in one
direction), each with its own generators (:func:`stream_generators`), so a
stream's delays and losses depend on the seed and on its own frames only, not
on the other IDs' traffic: the offline simulator reproduces the gateway exactly
by running the same models on the control streams alone
(:mod:`hil.delay_stream`). A Gilbert-Elliott chain therefore advances once per
frame *of its stream*: bursts hit each stream independently.
"""

from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from pathlib import Path as FsPath

import numpy as np

from hil.errors import ConfigError

__all__ = [
    "BLOCK",
    "DIRECTION_INDEX",
    "stream_generators",
    "FrameDelayModel",
    "ConstantFrameDelay",
    "UniformFrameDelay",
    "NormalFrameDelay",
    "TraceFrameDelay",
    "load_delay_trace",
    "LossModel",
    "NoLoss",
    "BernoulliLoss",
    "GilbertElliottLoss",
]

#: Random numbers drawn per refill of a model's buffer.
BLOCK = 4096

#: Gateway direction -> its index in a stream's seed (``fwd`` = ECU -> plant, ``back`` = plant -> ECU).
DIRECTION_INDEX = {"fwd": 0, "back": 1}


def stream_generators(seed: int, direction: str, frame_id: int, is_extended: bool = False
                      ) -> tuple[np.random.Generator, np.random.Generator]:
    """The delay and the loss generator of one frame stream (ID ``frame_id`` in ``direction``).

    Both come from ``SeedSequence(seed, spawn_key=(direction, extended, frame_id, purpose))``
    with ``purpose`` 0 for the delay and 1 for the loss: the one definition of the gateway's
    random streams, shared by :class:`hil.rig.gateway.Gateway` and :mod:`hil.delay_stream`.
    """
    key = (DIRECTION_INDEX[direction], int(bool(is_extended)), int(frame_id))
    return tuple(np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=key + (p,))))
                 for p in (0, 1))


class _Block:
    """A refilling buffer of random draws (one ``fill(n)`` call per :data:`BLOCK` values)."""

    def __init__(self, fill) -> None:
        self._fill = fill
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._fill(BLOCK).tolist()
            self._i = 0
        v = self._buf[self._i]
        self._i += 1
        return v


class FrameDelayModel(ABC):
    """How long the gateway holds one frame (s)."""

    #: ``kind`` name in the ``[gateway]`` table.
    kind: str = ""

    @abstractmethod
    def sample(self, t_s: float) -> float:
        """Delay (s) of a frame received at run time ``t_s`` (s since the run start)."""

    @property
    @abstractmethod
    def bounds_s(self) -> tuple[float, float]:
        """Smallest and largest delay the model can return (s)."""

    def describe(self) -> dict:
        """The model's parameters as a plain dict (for reports)."""
        return {"kind": self.kind}


class ConstantFrameDelay(FrameDelayModel):
    """Every frame held ``delay_s`` seconds."""

    kind = "constant"

    def __init__(self, delay_s: float) -> None:
        self.delay_s = float(delay_s)

    def sample(self, t_s: float) -> float:
        return self.delay_s

    @property
    def bounds_s(self) -> tuple[float, float]:
        return (self.delay_s, self.delay_s)

    def describe(self) -> dict:
        return {"kind": self.kind, "delay_s": self.delay_s}


class UniformFrameDelay(FrameDelayModel):
    """Bounded uniform jitter ``d ~ U[min_s, max_s]``."""

    kind = "uniform"

    def __init__(self, min_s: float, max_s: float, rng: np.random.Generator) -> None:
        self.min_s, self.max_s = float(min_s), float(max_s)
        self._draw = _Block(lambda n: rng.uniform(self.min_s, self.max_s, n))

    def sample(self, t_s: float) -> float:
        return self._draw.next()

    @property
    def bounds_s(self) -> tuple[float, float]:
        return (self.min_s, self.max_s)

    def describe(self) -> dict:
        return {"kind": self.kind, "min_s": self.min_s, "max_s": self.max_s}


class NormalFrameDelay(FrameDelayModel):
    """Truncated normal jitter ``N(mean_s, std_s^2)`` on ``[min_s, max_s]`` (inverse-CDF sampling)."""

    kind = "normal"

    def __init__(self, mean_s: float, std_s: float, min_s: float, max_s: float, rng: np.random.Generator) -> None:
        self.mean_s, self.std_s = float(mean_s), float(std_s)
        self.min_s, self.max_s = float(min_s), float(max_s)
        self.a = (self.min_s - self.mean_s) / self.std_s
        self.b = (self.max_s - self.mean_s) / self.std_s
        from scipy.special import ndtr, ndtri  # ~0.15-0.2 s to import: only the runs that draw normal jitter

        lo, hi = float(ndtr(self.a)), float(ndtr(self.b))

        def fill(n: int) -> np.ndarray:
            u = rng.random(n)
            d = self.mean_s + self.std_s * ndtri(lo + u * (hi - lo))
            # ndtri of a probability within a few ulp of 0 or 1 can land a hair outside the bounds.
            return np.clip(d, self.min_s, self.max_s)

        self._draw = _Block(fill)

    def sample(self, t_s: float) -> float:
        return self._draw.next()

    @property
    def bounds_s(self) -> tuple[float, float]:
        return (self.min_s, self.max_s)

    def describe(self) -> dict:
        return {"kind": self.kind, "mean_s": self.mean_s, "std_s": self.std_s, "min_s": self.min_s, "max_s": self.max_s}


def load_delay_trace(file: str | FsPath) -> tuple[np.ndarray, np.ndarray]:
    """Read a delay trace CSV (header ``t_s,delay_s``; one row per sample).

    Returns
    -------
    t_s, delay_s : numpy.ndarray
        Strictly increasing times (s) and the delays (s, finite, >= 0) at them.

    Raises
    ------
    ConfigError
        On a missing file, a wrong header, a malformed or non-finite number,
        a negative delay, non-increasing times or an empty trace; the message
        names the file and line.
    """
    p = FsPath(file)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"delay trace file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read delay trace {p}: {exc}") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
    if not rows or [c.strip() for c in rows[0]] != ["t_s", "delay_s"]:
        raise ConfigError(f"delay trace {p}: the first line must be the header 't_s,delay_s'")
    t, d = [], []
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != 2:
            raise ConfigError(f"delay trace {p}: row {line_no} must have 2 columns, got {len(row)}")
        try:
            ti, di = float(row[0]), float(row[1])
        except ValueError:
            raise ConfigError(f"delay trace {p}: row {line_no} is not two numbers: {row!r}") from None
        if not (math.isfinite(ti) and math.isfinite(di)):
            raise ConfigError(f"delay trace {p}: row {line_no} has a non-finite number")
        if di < 0:
            raise ConfigError(f"delay trace {p}: row {line_no} has a negative delay {di!r} s")
        if t and ti <= t[-1]:
            raise ConfigError(f"delay trace {p}: times must increase strictly (row {line_no}: {ti!r} s)")
        t.append(ti)
        d.append(di)
    if not t:
        raise ConfigError(f"delay trace {p}: no data rows")
    return np.asarray(t), np.asarray(d)


class TraceFrameDelay(FrameDelayModel):
    """A time-varying delay ``d(t)`` from samples ``(t_s, delay_s)``.

    Parameters
    ----------
    t_s, delay_s
        Strictly increasing sample times (s, run time) and delays (s).
    interpolation
        ``"linear"``: straight lines between samples; ``"hold"``: the delay
        of the last sample at or before ``t`` (a step function).
    source
        Where the samples came from (for reports).
    """

    kind = "trace"

    def __init__(self, t_s: np.ndarray, delay_s: np.ndarray, interpolation: str = "linear", source: str = "") -> None:
        if interpolation not in ("linear", "hold"):
            raise ConfigError(f"trace interpolation must be 'linear' or 'hold', got {interpolation!r}")
        self.t_s = np.asarray(t_s, dtype=float)
        self.delay_s = np.asarray(delay_s, dtype=float)
        self.interpolation = interpolation
        self.source = source
        self._t = self.t_s.tolist()
        self._d = self.delay_s.tolist()

    def sample(self, t_s: float) -> float:
        t, d = self._t, self._d
        if t_s <= t[0]:
            return d[0]
        if t_s >= t[-1]:
            return d[-1]
        i = int(np.searchsorted(self.t_s, t_s, side="right")) - 1  # t[i] <= t_s < t[i+1]
        if self.interpolation == "hold":
            return d[i]
        w = (t_s - t[i]) / (t[i + 1] - t[i])
        return d[i] + w * (d[i + 1] - d[i])

    @property
    def bounds_s(self) -> tuple[float, float]:
        return (float(self.delay_s.min()), float(self.delay_s.max()))

    def describe(self) -> dict:
        return {"kind": self.kind, "file": self.source, "interpolation": self.interpolation, "samples": len(self._t)}


class LossModel(ABC):
    """Whether the gateway drops a frame."""

    kind: str = ""

    @abstractmethod
    def lost(self) -> bool:
        """Decide for the next frame (advances the model's state)."""

    @property
    @abstractmethod
    def mean_loss_rate(self) -> float:
        """Long-run fraction of frames lost."""

    def describe(self) -> dict:
        return {"kind": self.kind}


class NoLoss(LossModel):
    """Nothing is lost."""

    kind = "none"

    def lost(self) -> bool:
        return False

    @property
    def mean_loss_rate(self) -> float:
        return 0.0


class BernoulliLoss(LossModel):
    """Each frame lost independently with probability ``p``."""

    kind = "bernoulli"

    def __init__(self, p: float, rng: np.random.Generator) -> None:
        self.p = float(p)
        self._u = _Block(rng.random)

    def lost(self) -> bool:
        return self._u.next() < self.p

    @property
    def mean_loss_rate(self) -> float:
        return self.p

    def describe(self) -> dict:
        return {"kind": self.kind, "p": self.p}


class GilbertElliottLoss(LossModel):
    """Two-state (Good/Bad) Markov burst-loss model, one transition per frame.

    Parameters
    ----------
    p_enter, p_exit
        Per-frame transition probabilities Good -> Bad and Bad -> Good.
    loss_good, loss_bad
        Loss probability of a frame in the Good and in the Bad state.
    rng
        Random generator.
    """

    kind = "gilbert_elliott"

    def __init__(
        self, p_enter: float, p_exit: float, rng: np.random.Generator, loss_good: float = 0.0, loss_bad: float = 1.0
    ) -> None:
        self.p_enter, self.p_exit = float(p_enter), float(p_exit)
        self.loss_good, self.loss_bad = float(loss_good), float(loss_bad)
        self.bad = False
        self._u = _Block(rng.random)

    def lost(self) -> bool:
        u = self._u.next
        if self.bad:
            if u() < self.p_exit:
                self.bad = False
        elif u() < self.p_enter:
            self.bad = True
        return u() < (self.loss_bad if self.bad else self.loss_good)

    @property
    def mean_loss_rate(self) -> float:
        total = self.p_enter + self.p_exit
        pi_bad = self.p_enter / total if total > 0 else 0.0
        return pi_bad * self.loss_bad + (1.0 - pi_bad) * self.loss_good

    def describe(self) -> dict:
        return {
            "kind": self.kind,
            "p_enter": self.p_enter,
            "p_exit": self.p_exit,
            "loss_good": self.loss_good,
            "loss_bad": self.loss_bad,
        }
