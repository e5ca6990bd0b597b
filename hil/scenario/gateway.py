"""The scenario's delay and loss: ``[delay]`` (constant) and ``[gateway]`` (per-frame models), validated once.

TOML (every key optional; defaults shown)::

    [delay]                       # constant delays: shorthand for constant [gateway] models
    fwd_s = 0.1                   # ECU -> plant (the paper's input delay, Fig. 5a)
    back_s = 0.0                  # plant -> ECU

    [gateway]
    seed = 0                                       # numpy SeedSequence entropy
    fwd  = {kind = "constant", delay_s = 0.1}      # ECU -> plant; default: [delay].fwd_s
    back = {kind = "uniform", min_s = 0.0, max_s = 0.002}   # plant -> ECU; default: [delay].back_s
    loss = {kind = "bernoulli", p = 0.01}          # both directions (default none)
    back_loss = {kind = "gilbert_elliott", p_enter = 0.001, p_exit = 0.25}  # per direction, overrides loss

Delay kinds: ``constant`` (``delay_s``), ``uniform`` (``min_s``, ``max_s``),
``normal`` (``mean_s``, ``std_s``, optional ``min_s``, ``max_s``), ``trace``
(``file`` relative to the scenario file, optional ``interpolation`` =
``linear`` | ``hold``). Loss kinds: ``none``, ``bernoulli`` (``p``),
``gilbert_elliott`` (``p_enter``, ``p_exit``, optional ``loss_good`` = 0,
``loss_bad`` = 1). See :mod:`hil.delay_models` and docs/rig.md.

A direction's delay is given in one place: ``[delay].<d>_s`` or
``[gateway].<d>``, not both (a constant gateway delay equal to it is allowed).
Both become the one :class:`DelaySpec` of that direction that the offline
simulator and the rig's gateway run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np

from hil.delay_models import (
    BernoulliLoss,
    ConstantFrameDelay,
    FrameDelayModel,
    GilbertElliottLoss,
    LossModel,
    NoLoss,
    NormalFrameDelay,
    TraceFrameDelay,
    UniformFrameDelay,
    load_delay_trace,
)
from hil.errors import ConfigError
from hil.toml_table import MISSING, Table

__all__ = [
    "DELAY_KINDS",
    "LOSS_KINDS",
    "DIRECTIONS",
    "MAX_DELAY_S",
    "DelaySpec",
    "LossSpec",
    "GatewayConfig",
    "parse_delay_spec",
    "parse_loss_spec",
    "parse_gateway_table",
]

#: ``kind`` values of a delay table.
DELAY_KINDS = ("constant", "uniform", "normal", "trace")
#: ``kind`` values of a loss table.
LOSS_KINDS = ("none", "bernoulli", "gilbert_elliott")
#: Gateway directions: ``fwd`` = ECU -> plant (the paper's input delay), ``back`` = plant -> ECU.
DIRECTIONS = ("fwd", "back")
#: Largest delay a model may produce (s): a sanity bound on the gateway's queue
#: (about 3,400 frames/s cross it, so 60 s is ~200,000 queued frames).
MAX_DELAY_S = 60.0


@dataclass(frozen=True)
class DelaySpec:
    """A validated delay table; :meth:`build` makes the model.

    Attributes
    ----------
    kind
        One of :data:`DELAY_KINDS`.
    delay_s
        ``constant``: the delay (s).
    min_s, max_s
        ``uniform``/``normal``: the bounds (s).
    mean_s, std_s
        ``normal``: mean and standard deviation before truncation (s).
    file, interpolation, trace_t_s, trace_delay_s
        ``trace``: source file, ``linear``/``hold`` and the samples (s).
    """

    kind: str = "constant"
    delay_s: float = 0.0
    min_s: float | None = None
    max_s: float | None = None
    mean_s: float | None = None
    std_s: float | None = None
    file: str | None = None
    interpolation: str = "linear"
    trace_t_s: tuple[float, ...] = ()
    trace_delay_s: tuple[float, ...] = ()

    @classmethod
    def constant(cls, delay_s: float) -> DelaySpec:
        return cls(kind="constant", delay_s=float(delay_s))

    @property
    def bounds_s(self) -> tuple[float, float]:
        """Smallest and largest delay (s)."""
        if self.kind == "constant":
            return (self.delay_s, self.delay_s)
        if self.kind == "trace":
            return (min(self.trace_delay_s), max(self.trace_delay_s))
        return (float(self.min_s), float(self.max_s))

    @property
    def nominal_s(self) -> float:
        """The delay a controller that must be told one is told (s): the midpoint of :attr:`bounds_s`."""
        lo, hi = self.bounds_s
        return (lo + hi) / 2.0

    @property
    def is_constant(self) -> bool:
        lo, hi = self.bounds_s
        return lo == hi

    def build(self, rng: np.random.Generator) -> FrameDelayModel:
        """The :class:`~hil.delay_models.FrameDelayModel` of this spec."""
        if self.kind == "constant":
            return ConstantFrameDelay(self.delay_s)
        if self.kind == "uniform":
            return UniformFrameDelay(self.min_s, self.max_s, rng)
        if self.kind == "normal":
            return NormalFrameDelay(self.mean_s, self.std_s, self.min_s, self.max_s, rng)
        return TraceFrameDelay(
            np.asarray(self.trace_t_s), np.asarray(self.trace_delay_s), self.interpolation, source=self.file or ""
        )


@dataclass(frozen=True)
class LossSpec:
    """A validated loss table; :meth:`build` makes the model."""

    kind: str = "none"
    p: float = 0.0
    p_enter: float = 0.0
    p_exit: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def build(self, rng: np.random.Generator) -> LossModel:
        """The :class:`~hil.delay_models.LossModel` of this spec."""
        if self.kind == "none":
            return NoLoss()
        if self.kind == "bernoulli":
            return BernoulliLoss(self.p, rng)
        return GilbertElliottLoss(self.p_enter, self.p_exit, rng, loss_good=self.loss_good, loss_bad=self.loss_bad)


def _trace_spec(t: Table, base_dir: FsPath | None) -> DelaySpec:
    name = t.string("file", None)
    if name is None:
        raise ConfigError(f"{t.where} needs file = \"trace.csv\" (columns t_s,delay_s)")
    interpolation = t.string("interpolation", "linear", choices=("linear", "hold"))
    path = FsPath(name)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    try:
        ts, ds = load_delay_trace(path)
    except ConfigError as exc:
        raise ConfigError(f"{t.where}: {exc}") from None
    if ds.max() > MAX_DELAY_S:
        raise ConfigError(f"{t.where}: trace delays must be <= {MAX_DELAY_S:g} s")
    return DelaySpec(kind="trace", file=str(path), interpolation=interpolation,
                     trace_t_s=tuple(ts.tolist()), trace_delay_s=tuple(ds.tolist()))


def parse_delay_spec(data, where: str, *, base_dir: FsPath | None = None) -> DelaySpec:
    """Validate one delay table (``{kind = ..., ...}``) into a :class:`DelaySpec`.

    Parameters
    ----------
    data
        The raw TOML table.
    where
        Prefix for messages, e.g. ``"scenario.toml: [gateway].fwd"``.
    base_dir
        Directory a relative trace ``file`` is resolved against (the scenario
        file's); ``None`` uses the working directory.
    """
    t = Table(data, where)
    if not t.has("kind"):
        raise ConfigError(f"{where} needs kind = one of {', '.join(DELAY_KINDS)}")
    kind = t.string("kind", choices=DELAY_KINDS)
    bound = dict(min=0.0, max=MAX_DELAY_S)
    if kind == "constant":
        spec = DelaySpec(kind=kind, delay_s=t.number("delay_s", MISSING, **bound))
    elif kind == "uniform":
        lo, hi = t.number("min_s", MISSING, **bound), t.number("max_s", MISSING, **bound)
        if lo > hi:
            raise t.fail(f"min_s ({lo:g}) must not exceed max_s ({hi:g})")
        spec = DelaySpec(kind=kind, min_s=lo, max_s=hi)
    elif kind == "normal":
        mean = t.number("mean_s", MISSING, **bound)
        std = t.number("std_s", MISSING, above=0.0)
        lo = t.number("min_s", max(0.0, mean - 3.0 * std), **bound)
        hi = t.number("max_s", mean + 3.0 * std, min=0.0)
        if hi > MAX_DELAY_S:
            raise t.fail(f"max_s ({hi:g}) must be <= {MAX_DELAY_S:g}")
        if not lo < hi:
            raise t.fail(f"min_s ({lo:g}) must be below max_s ({hi:g})")
        spec = DelaySpec(kind=kind, mean_s=mean, std_s=std, min_s=lo, max_s=hi)
    else:
        spec = _trace_spec(t, base_dir)
    t.done()
    return spec


def parse_loss_spec(data, where: str) -> LossSpec:
    """Validate one loss table (``{kind = ..., ...}``) into a :class:`LossSpec`."""
    t = Table(data, where)
    if not t.has("kind"):
        raise ConfigError(f"{where} needs kind = one of {', '.join(LOSS_KINDS)}")
    kind = t.string("kind", choices=LOSS_KINDS)
    prob = dict(min=0.0, max=1.0)
    if kind == "none":
        spec = LossSpec()
    elif kind == "bernoulli":
        spec = LossSpec(kind=kind, p=t.number("p", MISSING, **prob))
    else:
        spec = LossSpec(
            kind=kind,
            p_enter=t.number("p_enter", MISSING, **prob),
            p_exit=t.number("p_exit", MISSING, above=0.0, max=1.0),
            loss_good=t.number("loss_good", 0.0, **prob),
            loss_bad=t.number("loss_bad", 1.0, **prob),
        )
    t.done()
    return spec


@dataclass(frozen=True)
class GatewayConfig:
    """Delay and loss model per direction and the seed.

    ``fwd`` is ECU -> plant (the paper's input delay, Fig. 5a), ``back`` is plant -> ECU.
    """

    fwd: DelaySpec = field(default_factory=DelaySpec)
    back: DelaySpec = field(default_factory=DelaySpec)
    fwd_loss: LossSpec = field(default_factory=LossSpec)
    back_loss: LossSpec = field(default_factory=LossSpec)
    seed: int = 0

    @classmethod
    def constant(cls, fwd_s: float = 0.0, back_s: float = 0.0, *, seed: int = 0) -> GatewayConfig:
        """Constant delays, no loss (what the scenario's ``[delay]`` table means)."""
        return cls(fwd=DelaySpec.constant(fwd_s), back=DelaySpec.constant(back_s), seed=seed)

    def delay(self, direction: str) -> DelaySpec:
        return self.fwd if direction == "fwd" else self.back

    def loss(self, direction: str) -> LossSpec:
        return self.fwd_loss if direction == "fwd" else self.back_loss

    @property
    def max_delay_s(self) -> float:
        """The largest delay either direction can apply (s)."""
        return max(self.fwd.bounds_s[1], self.back.bounds_s[1])


def parse_gateway_table(
    data,
    where: str = "[gateway]",
    *,
    delay_fwd_s: float = 0.0,
    delay_back_s: float = 0.0,
    base_dir: FsPath | None = None,
) -> GatewayConfig:
    """Validate the ``[gateway]`` table.

    Parameters
    ----------
    data
        The raw table (``{}`` when absent).
    where
        Message prefix.
    delay_fwd_s, delay_back_s
        The scenario's constant ``[delay]`` values: the default models, and a
        direction that has both must agree (see the module docstring).
    base_dir
        Directory relative trace files are resolved against.
    """
    t = Table(data, where)
    seed = t.integer("seed", 0, min=0, max=2**63 - 1)
    specs: dict[str, DelaySpec] = {}
    for d, default in (("fwd", delay_fwd_s), ("back", delay_back_s)):
        if t.has(d):
            spec = parse_delay_spec(t.raw(d), t.key_name(d), base_dir=base_dir)
            if default and not (spec.kind == "constant" and spec.delay_s == default):
                raise ConfigError(
                    f"{where}.{d} and [delay].{d}_s = {default:g} both set the {d} delay; "
                    f"give it in one place (set [delay].{d}_s = 0 to use the gateway model)"
                )
            specs[d] = spec
        else:
            specs[d] = DelaySpec.constant(default)
    both = parse_loss_spec(t.raw("loss"), t.key_name("loss")) if t.has("loss") else LossSpec()
    losses = {}
    for d in DIRECTIONS:
        key = f"{d}_loss"
        losses[d] = parse_loss_spec(t.raw(key), t.key_name(key)) if t.has(key) else both
    t.done()
    return GatewayConfig(
        fwd=specs["fwd"], back=specs["back"], fwd_loss=losses["fwd"], back_loss=losses["back"], seed=seed
    )


def parse_delay_table(t: Table) -> tuple[float, float]:
    """The ``[delay]`` table: constant ``(fwd_s, back_s)`` (s)."""
    fwd = t.number("fwd_s", 0.0, min=0.0, max=MAX_DELAY_S)
    back = t.number("back_s", 0.0, min=0.0, max=MAX_DELAY_S)
    t.done()
    return fwd, back
