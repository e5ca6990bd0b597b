"""The scenario's vehicles: the controller's nominal model and the plant, which need not be the same.

TOML (every key optional; defaults: Table 1 for the model, the model for the plant)::

    [vehicle]
    speed_mps = 10.0               # the speed the controller is scheduled and modelled for

    [controller.model]             # the nominal model G_n of the controller (Table 1 keys)
    c_f_n_per_rad = 195000.0
    c_r_n_per_rad = 50000.0
    l_f_m = 1.3008
    l_r_m = 1.5453
    mass_kg = 1997.6
    i_z_kg_m2 = 3728.0
    preview_gain_s = 0.5

    [plant.vehicle]                # the simulated vehicle: any key above, and its own speed_mps
    c_f_n_per_rad = 156000.0       # e.g. C_f x 0.8: the plant is not the model

    [plant.actuator]
    lag_s = 0.0                    # first-order steering lag (s)

    [plant.sensor]
    e_y_noise_std_m = 0.0          # white noise on the e_y the plant sends (m), seeded
    seed = 0

    [disturbance]                  # unknown inputs acting on the plant only (hil.disturbance)
    steering_offset_rad = {kind = "constant", value = 0.02}
    yaw_moment_n_m = {kind = "step", t_s = 12.0, value = 500.0}
    lateral_force_n = {kind = "sine", amplitude = 400.0, frequency_hz = 0.2}
    bank_angle_rad = {kind = "trace", file = "bank.csv"}      # t_s,value; relative to the scenario
"""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path as FsPath

from hil.disturbance import Disturbance, profile_from_table
from hil.errors import ConfigError, ModelError
from hil.model import TABLE1, ActuatorSpec, PlantSpec, SensorSpec, VehicleParams
from hil.toml_table import Table

__all__ = ["VEHICLE_KEYS", "DISTURBANCE_KEYS", "parse_model_table", "parse_plant_vehicle", "parse_disturbance_table"]

#: The Table 1 keys of a vehicle table.
VEHICLE_KEYS = tuple(f.name for f in fields(VehicleParams))
#: The inputs a ``[disturbance]`` table may set.
DISTURBANCE_KEYS = ("steering_offset_rad", "yaw_moment_n_m", "lateral_force_n", "bank_angle_rad")


def _params(t: Table, base: VehicleParams) -> VehicleParams:
    kw = {k: t.number(k, above=0.0) for k in VEHICLE_KEYS if t.has(k)}
    try:
        return replace(base, **kw) if kw else base
    except ModelError as exc:
        raise ConfigError(f"{t.where}: {exc}") from None


def parse_model_table(t: Table) -> VehicleParams:
    """``[controller.model]``: the controller's nominal Table 1 parameters."""
    params = _params(t, TABLE1)
    t.done()
    return params


def parse_plant_vehicle(t: Table, nominal: VehicleParams) -> PlantSpec:
    """``[plant.vehicle]``, ``[plant.actuator]``, ``[plant.sensor]`` of the ``[plant]`` table ``t`` (not finished)."""
    vehicle = t.table("vehicle")
    params = _params(vehicle, nominal)
    speed = vehicle.number("speed_mps", None, above=0.0)
    vehicle.done()
    actuator = t.table("actuator")
    lag = actuator.number("lag_s", 0.0, min=0.0)
    actuator.done()
    sensor = t.table("sensor")
    noise = sensor.number("e_y_noise_std_m", 0.0, min=0.0)
    seed = sensor.integer("seed", 0, min=0, max=2**63 - 1)
    sensor.done()
    try:
        return PlantSpec(params=None if params == nominal else params, speed_mps=speed,
                         actuator=ActuatorSpec(lag_s=lag), sensor=SensorSpec(e_y_noise_std_m=noise, seed=seed))
    except ModelError as exc:
        raise ConfigError(f"{t.where}: {exc}") from None


def parse_disturbance_table(t: Table, base_dir: FsPath | None) -> Disturbance | None:
    """``[disturbance]``: one profile per disturbed input (``None`` when the table is empty)."""
    profiles = {k: profile_from_table(t.raw(k), t.key_name(k), base_dir) for k in DISTURBANCE_KEYS if t.has(k)}
    t.done()
    return Disturbance(**profiles) if profiles else None
