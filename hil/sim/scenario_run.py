"""A scenario in the offline simulator: the :class:`~hil.sim.closed_loop.RunSpec` of a scenario or run plan.

The one place a scenario file becomes simulator input, so ``hil sim``, the
rig's offline comparison, the pytest plugin's ``sim`` mode and the lockstep
checks simulate exactly the same run.
"""

from __future__ import annotations

from hil.scenario import RunPlan, Scenario
from hil.sim.closed_loop import RunSpec, SimResult, simulate

__all__ = ["run_spec", "simulate_scenario"]


def _scenario(scenario_or_plan) -> Scenario:
    return scenario_or_plan.scenario if isinstance(scenario_or_plan, RunPlan) else scenario_or_plan


def run_spec(scenario_or_plan, path=None) -> RunSpec:
    """The simulator's run of a :class:`~hil.scenario.Scenario` (or :class:`~hil.scenario.RunPlan`).

    ``path`` is the scenario's path if already built (a plan's own is used otherwise).
    """
    sc = _scenario(scenario_or_plan)
    if path is None:
        path = scenario_or_plan.path if isinstance(scenario_or_plan, RunPlan) else sc.build_path()
    return RunSpec(path=path, controller=sc.controller, delay_fwd_s=sc.delay_fwd_s, delay_back_s=sc.delay_back_s,
                   speed_mps=sc.speed_mps, curvature_source=sc.curvature_source)


def simulate_scenario(scenario_or_plan, *, path=None, **kw) -> SimResult:
    """Simulate one scenario offline (``kw`` go to :func:`~hil.sim.closed_loop.simulate`)."""
    sc = _scenario(scenario_or_plan)
    kw.setdefault("config", sc.controller_config())
    kw.setdefault("settle_s", sc.settle_s)
    return simulate([run_spec(scenario_or_plan, path)], **kw)
