"""Scenario files: the whole TOML validated once (:mod:`~hil.scenario.spec`), and a run planned once (:mod:`~hil.scenario.plan`).

Modules
-------
spec
    :class:`Scenario`, :func:`load_scenario`, :func:`parse_scenario`: every table of the file.
gateway
    ``[delay]`` and ``[gateway]``: :class:`DelaySpec`, :class:`LossSpec`, :class:`GatewayConfig`.
nodes
    ``[rig]``, ``[plant]``, ``[ecu]``: :class:`RigConfig`, :class:`PlantConfig`, :class:`EcuConfig`.
plan
    :class:`RunPlan` and :func:`plan_run`: duration, steps, nominal delay steps, warnings.
"""

from hil.scenario.gateway import DelaySpec, GatewayConfig, LossSpec, parse_delay_spec, parse_gateway_table, parse_loss_spec
from hil.scenario.nodes import EcuConfig, PlantConfig, RigConfig, parse_ecu_table, parse_plant_table, parse_rig_table
from hil.scenario.plan import RunPlan, plan_run, run_steps, timing_warnings
from hil.scenario.spec import Scenario, load_scenario, parse_scenario

__all__ = [
    "Scenario", "load_scenario", "parse_scenario",
    "RunPlan", "plan_run", "run_steps", "timing_warnings",
    "DelaySpec", "LossSpec", "GatewayConfig", "parse_delay_spec", "parse_loss_spec", "parse_gateway_table",
    "RigConfig", "PlantConfig", "EcuConfig", "parse_rig_table", "parse_plant_table", "parse_ecu_table",
]
