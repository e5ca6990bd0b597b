"""Scenario files (TOML): one maneuver, one controller, one delay configuration — the whole file validated here, once.

``hil sim`` and ``hil run`` (and every process of the rig) read a scenario
through :func:`load_scenario`, so a key one accepts the other accepts too, and
an unknown key is an error in both. Example (``rig/scenarios/*.toml``)::

    name = "slc_cdob_pid_0p1"
    description = "Single lane change, modified CDOB + PID, 0.1 s input delay"
    settle_s = 3.0              # straight run-out after the path's end (s)

    [path]                      # see hil.paths.path_from_spec
    maneuver = "single_lane_change"

    [vehicle]
    speed_mps = 10.0

    [controller]
    name = "cdob_pid"           # hil.control.registry.CONTROLLER_NAMES
    rate_hz = 1000.0
    curvature_source = "path"   # path | measured
    estimate_delay = false      # predictors: estimate the loop delay online (TRACKING_AUX.CMD_AGE)
    known_delay_s = 0.1         # predictors: the round trip they are told (default: the gateway's nominal)

    [delay]                     # constant delays (hil.scenario.gateway)
    fwd_s = 0.1                 # ECU -> plant (the paper's input delay, Fig. 5a)
    back_s = 0.0                # plant -> ECU

    [steering]
    max_angle_rad = 0.5
    max_rate_rad_s = 1.0

    [controller.model]          # the controller's nominal model, [plant.vehicle] the plant's,
    [plant.vehicle]             # [plant.actuator], [plant.sensor], [disturbance]: hil.scenario.vehicle
    [gateway]                   # per-frame delay/loss models (hil.scenario.gateway)
    [rig]                       # clock, duration (hil.scenario.nodes)
    [plant]                     # plant receive checks and fail-safe (hil.scenario.nodes)
    [ecu]                       # ECU receive checks and fail-safe (hil.scenario.nodes)

The result is a frozen :class:`Scenario`; everything after this trusts it.
Derived figures of a run (duration, steps, nominal delay in steps) are
resolved from it once, by :func:`hil.scenario.plan.plan_run`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

from hil.control.limits import SteeringLimits
from hil.control.registry import CONTROLLER_NAMES, controller_info
from hil.disturbance import Disturbance
from hil.errors import ConfigError, HilError
from hil.model import TABLE1, PlantSpec, VehicleParams
from hil.scenario.gateway import MAX_DELAY_S, GatewayConfig, parse_delay_table, parse_gateway_table
from hil.scenario.nodes import EcuConfig, PlantConfig, RigConfig, parse_ecu_table, parse_plant_table, parse_rig_table
from hil.scenario.vehicle import parse_disturbance_table, parse_model_table, parse_plant_vehicle
from hil.toml_table import Table, load_toml

__all__ = ["Scenario", "load_scenario", "parse_scenario", "CURVATURE_SOURCES", "MAX_RATE_HZ"]

#: Where the controller takes the path curvature from (Sec. 2.3.2: the known disturbance).
CURVATURE_SOURCES = ("path", "measured")
#: Highest controller rate accepted (Hz): a bound on what a typo can make the processes allocate.
MAX_RATE_HZ = 20_000.0


@dataclass(frozen=True)
class Scenario:
    """A validated scenario file.

    Attributes
    ----------
    name, description
        Identifier (a plain file name: used for output folders) and free text.
    path_spec
        The ``[path]`` table, handed to :func:`hil.paths.path_from_spec`.
    speed_mps
        Constant vehicle speed the controller is designed for (m/s); the plant's may differ.
    controller
        Controller name (:data:`hil.control.registry.CONTROLLER_NAMES`).
    estimate_delay
        Whether a predictor estimates the loop delay online.
    known_delay_s
        The round-trip delay a predictor is told (s; its estimator's start); ``None``: the
        gateway models' nominal delays (:class:`~hil.scenario.plan.RunPlan`).
    model
        The controller's nominal model ``G_n`` (``[controller.model]``, Table 1 by default).
    plant_spec
        The simulated vehicle (``[plant.vehicle]``, ``.actuator``, ``.sensor``; the model by default).
    disturbance
        Unknown disturbances acting on the plant (``[disturbance]``), or ``None``.
    rate_hz
        Controller (and simulation) rate (Hz).
    curvature_source
        Where the controller takes the path curvature from (``path`` or ``measured``).
    limits
        Steering limits.
    settle_s
        Straight run-out after the path's end (s).
    gateway
        Delay and loss per direction (``[delay]`` and ``[gateway]``, one model per direction).
    rig, plant, ecu
        The rig's run, plant-node and ECU-node settings.
    source
        The file it came from, if any.
    """

    name: str
    path_spec: dict
    speed_mps: float = 10.0
    controller: str = "cdob_pid"
    rate_hz: float = 1000.0
    curvature_source: str = "path"
    limits: SteeringLimits = field(default_factory=SteeringLimits)
    settle_s: float = 3.0
    description: str = ""
    gateway: GatewayConfig = field(default_factory=GatewayConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    ecu: EcuConfig = field(default_factory=EcuConfig)
    estimate_delay: bool = False
    known_delay_s: float | None = None
    model: VehicleParams = TABLE1
    plant_spec: PlantSpec = field(default_factory=PlantSpec)
    disturbance: Disturbance | None = None
    source: str | None = None

    @property
    def plant_params(self) -> VehicleParams:
        """The simulated vehicle's Table 1 parameters."""
        return self.plant_spec.resolve(self.model, self.speed_mps)[0]

    @property
    def plant_speed_mps(self) -> float:
        """The simulated vehicle's speed (m/s)."""
        return self.plant_spec.resolve(self.model, self.speed_mps)[1]

    @property
    def dt_s(self) -> float:
        """Controller (and plant) step ``1 / rate_hz`` (s)."""
        return 1.0 / self.rate_hz

    @property
    def delay_fwd_s(self) -> float:
        """ECU -> plant delay a constant model applies, else the model's nominal (midpoint) delay (s)."""
        return self.gateway.fwd.nominal_s

    @property
    def delay_back_s(self) -> float:
        """Plant -> ECU delay a constant model applies, else the model's nominal (midpoint) delay (s)."""
        return self.gateway.back.nominal_s

    def controller_config(self, **overrides: Any):
        """The :class:`hil.control.factory.ControllerConfig` of this scenario (step and limits)."""
        from hil.control.factory import ControllerConfig

        overrides.setdefault("params", self.model)
        return ControllerConfig(dt_s=self.dt_s, limits=self.limits, **overrides)

    def build_path(self):
        """The reference path (built by :func:`hil.paths.path_from_spec`)."""
        from hil.paths import path_from_spec

        return path_from_spec(self.path_spec)


def _check_name(name: str, where: str) -> str:
    if not name or any(c in name for c in "/\\\0") or name.startswith(".") or not name.isprintable():
        raise ConfigError(f"{where}: name must be a plain file name (no '/', no leading '.'), got {name!r}")
    return name


def _controller(t: Table) -> tuple[str, float, str, bool, float | None, VehicleParams]:
    name = t.string("name", "cdob_pid")
    if name not in CONTROLLER_NAMES:
        raise ConfigError(f"{t.key_name('name')} {name!r} is not one of {', '.join(CONTROLLER_NAMES)}")
    rate = t.number("rate_hz", 1000.0, above=0.0, max=MAX_RATE_HZ)
    source = t.string("curvature_source", "path", choices=CURVATURE_SOURCES)
    estimate = t.boolean("estimate_delay", False)
    if estimate and not controller_info(name).uses_delay:
        delayed = ", ".join(n for n in CONTROLLER_NAMES if controller_info(n).uses_delay)
        raise ConfigError(f"{t.key_name('estimate_delay')}: {name} has no delay to estimate (predictors: {delayed})")
    known = t.number("known_delay_s", None, min=0.0, max=MAX_DELAY_S)
    if known is not None and not controller_info(name).uses_delay:
        raise ConfigError(f"{t.key_name('known_delay_s')}: {name} is told no delay")
    model = parse_model_table(t.table("model"))
    t.done()
    return name, rate, source, estimate, known, model


def parse_scenario(data: dict, *, source: str | None = None, default_name: str = "scenario") -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario` (every table; unknown keys are errors)."""
    where = source or "scenario"
    top = Table(data, where)
    name = _check_name(top.value("name", str, default_name), where)
    description = top.value("description", str, "")
    if not top.has("path"):
        raise ConfigError(f"{where}: missing [path] table (e.g. maneuver = \"single_lane_change\")")
    path_spec = top.value("path", dict)
    vehicle = top.table("vehicle")
    speed = vehicle.number("speed_mps", 10.0, above=0.0)
    vehicle.done()
    controller, rate, curvature_source, estimate, known, model = _controller(top.table("controller"))
    fwd_s, back_s = parse_delay_table(top.table("delay"))
    steer = top.table("steering")
    limits = SteeringLimits(
        max_angle_rad=steer.number("max_angle_rad", SteeringLimits.max_angle_rad, above=0.0),
        max_rate_rad_s=steer.number("max_rate_rad_s", SteeringLimits.max_rate_rad_s, above=0.0),
    )
    steer.done()
    settle = top.number("settle_s", 3.0, min=0.0)
    base_dir = FsPath(source).resolve().parent if source else None
    gateway = parse_gateway_table(top.raw("gateway", {}), top.table_name("gateway"), delay_fwd_s=fwd_s,
                                  delay_back_s=back_s, base_dir=base_dir)
    rig = parse_rig_table(top.raw("rig", {}), top.table_name("rig"))
    plant_table = top.table("plant")
    plant = parse_plant_table(None, table=plant_table)
    plant_spec = parse_plant_vehicle(plant_table, model)
    plant_table.done()
    ecu = parse_ecu_table(top.raw("ecu", {}), top.table_name("ecu"))
    disturbance = parse_disturbance_table(top.table("disturbance"), base_dir)
    top.done()
    return Scenario(
        name=name, description=description, path_spec=path_spec, speed_mps=speed, controller=controller,
        rate_hz=rate, curvature_source=curvature_source, limits=limits, settle_s=settle, gateway=gateway,
        rig=rig, plant=plant, ecu=ecu, estimate_delay=estimate, known_delay_s=known, model=model, plant_spec=plant_spec,
        disturbance=disturbance, source=source,
    )


def load_scenario(file: str | FsPath) -> Scenario:
    """Read and validate a scenario TOML file; every problem is a one-line :class:`ConfigError`."""
    p = FsPath(file)
    scenario = parse_scenario(load_toml(p, "scenario"), source=str(p), default_name=p.stem)
    try:
        scenario.build_path()  # validate the [path] table now, with the file name in the message
    except HilError as exc:
        raise ConfigError(f"{p}: [path]: {exc}") from None
    return scenario
