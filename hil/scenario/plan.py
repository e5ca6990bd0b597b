"""A run planned once: every figure derived from a scenario, resolved in one place and passed down.

:func:`plan_run` turns a validated :class:`~hil.scenario.spec.Scenario` (and
the few choices made on the command line: clock, duration) into a frozen
:class:`RunPlan`. The offline simulator, the lockstep runner, every rig
process, the orchestrator, resim and the log analysis take their derived
figures from it and from nowhere else:

``duration_s``
    ``--duration``, else ``[rig].duration_s``, else path length / the plant's speed + ``settle_s``
    (the run the offline simulator runs);
``n_steps``
    ``ceil(duration / dt)`` (:func:`run_steps`);
``delay_steps(direction)``
    the nominal delay of a direction in whole steps, ``round(nominal_s / dt)``
    with the model's nominal delay the midpoint of its bounds
    (:attr:`hil.scenario.gateway.DelaySpec.nominal_s`); ``round_trip_delay_steps``
    is what a predictor controller is told.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.errors import ConfigError
from hil.scenario.gateway import DIRECTIONS, GatewayConfig
from hil.scenario.nodes import CLOCKS, MAX_DURATION_S, EcuConfig, PlantConfig, RigConfig
from hil.scenario.spec import Scenario

__all__ = ["RunPlan", "plan_run", "run_steps", "natural_duration_s", "timing_warnings", "MAX_STEPS"]

#: Most steps a run may have: bounds what a typo (a tiny speed, a huge rate) asks the processes to allocate.
MAX_STEPS = 10_000_000


def natural_duration_s(path_length_m: float, speed_mps: float, settle_s: float) -> float:
    """A run's length without ``[rig].duration_s`` or ``--duration``: the path at speed, then ``settle_s`` (s)."""
    return path_length_m / speed_mps + settle_s


def run_steps(duration_s: float, dt_s: float) -> int:
    """Steps of a run of ``duration_s``: ``ceil(duration / dt)`` (a duration within 1e-6 of a step is that step)."""
    return math.ceil(round(duration_s / dt_s, 6))


@dataclass(frozen=True)
class RunPlan:
    """One run of a scenario with every derived figure resolved (see the module docstring).

    Attributes
    ----------
    scenario
        The validated scenario.
    path
        Its reference path, built once.
    clock
        ``"realtime"`` or ``"lockstep"``.
    duration_s, n_steps
        Run length (s) and steps.
    fwd_delay_steps, back_delay_steps
        Nominal ECU -> plant and plant -> ECU delays in whole steps.
    warnings
        Legal but suspicious settings (:func:`timing_warnings`), one line each.
    """

    scenario: Scenario
    path: object
    clock: str
    duration_s: float
    n_steps: int
    fwd_delay_steps: int
    back_delay_steps: int
    warnings: tuple[str, ...] = ()

    @property
    def dt_s(self) -> float:
        return self.scenario.dt_s

    @property
    def gateway(self) -> GatewayConfig:
        return self.scenario.gateway

    @property
    def rig(self) -> RigConfig:
        return self.scenario.rig

    @property
    def plant(self) -> PlantConfig:
        return self.scenario.plant

    @property
    def ecu(self) -> EcuConfig:
        return self.scenario.ecu

    def delay_steps(self, direction: str) -> int:
        """Nominal delay of ``direction`` (``"fwd"``/``"back"``) in whole steps."""
        return self.fwd_delay_steps if direction == "fwd" else self.back_delay_steps

    @property
    def round_trip_delay_steps(self) -> int:
        """What a predictor controller is told (steps): ``[controller].known_delay_s``, else ``fwd + back``."""
        known = self.scenario.known_delay_s
        return self.fwd_delay_steps + self.back_delay_steps if known is None else round(known / self.dt_s)

    @property
    def nominal_command_age_s(self) -> float:
        """How old the command in force at a plant step is when the loop keeps its timing (s).

        ``dt + fwd + back`` with the directions' nominal delays: one step of the zero-order hold plus the
        round trip (what ``summary.json``'s ``command_age_s.nominal`` compares the measured ages with).
        """
        return self.dt_s + self.gateway.fwd.nominal_s + self.gateway.back.nominal_s

    @property
    def startup_s(self) -> float:
        """The longer of the two nodes' startup timeouts (s): how long a run may take to get going."""
        return max(self.plant.startup_timeout_s, self.ecu.startup_timeout_s)


def timing_warnings(plant: PlantConfig, ecu: EcuConfig, gateway: GatewayConfig, dt_s: float) -> list[str]:
    """Legal but suspicious timing combinations (see :class:`RunPlan`).

    A frame stream crossing a delay with spread ``max - min`` can have gaps of
    up to ``spread + dt`` (per-ID order holds later frames back, but an early
    frame followed by a late one leaves a hole), so a receiver's timeout below
    that fires without a fault. The first frame arrives after the largest
    delay, so the startup timeout must exceed it.
    """
    out = []
    for who, timeout, startup, d in (
        ("[plant].command_timeout_s", plant.command_timeout_s, plant.startup_timeout_s, "fwd"),
        ("[ecu].input_timeout_s", ecu.input_timeout_s, ecu.startup_timeout_s, "back"),
    ):
        lo, hi = gateway.delay(d).bounds_s
        if timeout < (hi - lo) + dt_s:
            out.append(
                f"{who} = {timeout:g} s is shorter than the {d} delay spread + one period "
                f"({hi - lo + dt_s:g} s): the fail-safe can fire without a fault"
            )
        if startup <= hi:
            who_s = who.split(".")[0] + ".startup_timeout_s"
            out.append(f"{who_s} = {startup:g} s does not exceed the largest {d} delay ({hi:g} s)")
    return out


def plan_run(scenario: Scenario, *, clock: str | None = None, duration_s: float | None = None,
             path=None) -> RunPlan:
    """Resolve a run of ``scenario`` (see the module docstring).

    Parameters
    ----------
    scenario
        The validated scenario.
    clock
        ``"realtime"``/``"lockstep"``; ``None``: ``[rig].clock``.
    duration_s
        Run length (s); ``None``: ``[rig].duration_s``, else path / speed + settle.
    path
        The scenario's path if already built (it is built otherwise).

    Raises
    ------
    ConfigError
        An unknown clock, a non-positive or too long duration, more than
        :data:`MAX_STEPS` steps, or a delay that does not fit in the run.
    """
    where = scenario.source or scenario.name
    clock = clock or scenario.rig.clock
    if clock not in CLOCKS:
        raise ConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    if duration_s is not None and not (isinstance(duration_s, (int, float)) and 0 < duration_s <= MAX_DURATION_S):
        raise ConfigError(f"duration must be > 0 and <= {MAX_DURATION_S:g} s, got {duration_s!r}")
    path = scenario.build_path() if path is None else path
    speed = scenario.plant_speed_mps
    duration = duration_s or scenario.rig.duration_s or natural_duration_s(path.length_m, speed, scenario.settle_s)
    if not duration <= MAX_DURATION_S:
        raise ConfigError(f"{where}: the run would last {duration:.4g} s (path {path.length_m:.4g} m at "
                          f"{speed:g} m/s); at most {MAX_DURATION_S:g} s")
    n_steps = run_steps(duration, scenario.dt_s)
    if n_steps > MAX_STEPS:
        raise ConfigError(f"{where}: {n_steps} steps ({duration:.4g} s at {scenario.rate_hz:g} Hz); "
                          f"at most {MAX_STEPS} per run")
    longest = scenario.gateway.max_delay_s
    if longest >= duration:
        raise ConfigError(f"{where}: a delay of up to {longest:g} s does not fit in a {duration:.4g} s run")
    steps = {d: round(scenario.gateway.delay(d).nominal_s / scenario.dt_s) for d in DIRECTIONS}
    warnings = timing_warnings(scenario.plant, scenario.ecu, scenario.gateway, scenario.dt_s)
    return RunPlan(scenario=scenario, path=path, clock=clock, duration_s=float(duration), n_steps=n_steps,
                   fwd_delay_steps=steps["fwd"], back_delay_steps=steps["back"], warnings=tuple(warnings))
