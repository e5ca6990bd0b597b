"""The kernel's per-run inputs, from the objects the batched simulator uses: plant, curvature, disturbances, noise.

:meth:`Inputs.of` gives one run's plant record and the addresses of its
per-step arrays, made exactly as :func:`hil.sim.closed_loop.simulate` makes
them: the plant is a :class:`hil.model.DiscretePlant` of the run's
:class:`~hil.model.PlantSpec` (its own parameters and speed, the actuator lag
as a fifth state), stepped with the matrix its ``step`` multiplies; the
curvature is the path's at the plant's own station ``V_plant t``; the
disturbances are :meth:`hil.disturbance.Disturbance.inputs` at ``t = k dt``
with the plant's mass; the e_y noise is :meth:`hil.model.SensorSpec.noise`
of the run's seed for the whole padded length (the same draws in the same
order). Equal inputs are built once and shared.

:func:`step_table` turns any :class:`hil.delay.DelayModel` into per-step delay arrays.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from hil.control.factory import ControllerConfig
from hil.delay import ConstantDelay, DelayModel
from hil.errors import SimulationError
from hil.model import DiscretePlant
from hil.sim import kernel_pack as kp

__all__ = ["Inputs", "step_table"]


class Inputs:
    """Plants and per-step input arrays of the runs of one kernel call (kept alive while it runs)."""

    def __init__(self, config: ControllerConfig, t_s: np.ndarray) -> None:
        self.config, self.t = config, t_s
        self._plants: dict[tuple, kp.Plant] = {}
        self._rho: dict[tuple, np.ndarray] = {}
        self._keep: list[np.ndarray] = []

    def plant(self, run) -> tuple[kp.Plant, float]:
        """The packed plant of ``run`` and its mass (kg)."""
        params, speed = run.plant.resolve(self.config.params, run.speed_mps)
        disturbed = run.disturbance is not None and run.disturbance.active
        key = (params, speed, run.plant.actuator.lag_s, disturbed)
        if key not in self._plants:
            self._plants[key] = _packed_plant(params, speed, self.config.dt_s, run.plant.actuator.lag_s, disturbed)
        return self._plants[key], params.mass_kg

    def curvature(self, run) -> np.ndarray:
        key = (id(run.path), run.plant_speed_mps)
        if key not in self._rho:
            self._rho[key] = np.ascontiguousarray(run.path.curvature_at(run.plant_speed_mps * self.t), dtype=float)
            self._keep.append(run.path)  # the id stays this path's while the key lives
        return self._rho[key]

    def _held(self, a: np.ndarray) -> int:
        a = np.ascontiguousarray(a, dtype=float)
        self._keep.append(a)
        return a.ctypes.data

    def of(self, run) -> tuple[kp.Plant, int, int | None, int | None]:
        """``(plant, rho, noise, w)`` of ``run``: its plant record and array addresses (``None``: no input)."""
        plant, mass = self.plant(run)
        rho = self.curvature(run).ctypes.data
        noise = self._held(run.plant.sensor.noise(self.t.size)) if run.plant.sensor.e_y_noise_std_m > 0 else None
        disturbed = run.disturbance is not None and run.disturbance.active
        w = self._held(run.disturbance.inputs(self.t, mass)) if disturbed else None
        return plant, rho, noise, w


@lru_cache(maxsize=512)
def _packed_plant(params, speed_mps: float, dt_s: float, lag_s: float, disturbed: bool) -> kp.Plant:
    """The packed :class:`DiscretePlant` (its matrix exponential once per process, not once per call)."""
    return kp.pack_plant(DiscretePlant(params, speed_mps, dt_s, lag_s), disturbed)


def step_table(model: DelayModel, n_runs: int, n_steps: int) -> tuple[np.ndarray, int]:
    """Per-step delays of every run as ``(table, stride)``: ``table[i, k * stride]`` (int64).

    A :class:`~hil.delay.ConstantDelay` is one column (stride 0); any other model
    is asked ``steps_at(k)`` once for every step, in order.
    """
    if isinstance(model, ConstantDelay):
        table, stride = np.broadcast_to(model.steps_at(0), (n_runs,)).reshape(n_runs, 1), 0
    else:
        table = np.empty((n_steps, n_runs), dtype=np.int64)
        for k in range(n_steps):
            table[k] = np.broadcast_to(model.steps_at(k), (n_runs,))
        table, stride = table.T, 1
    table = np.ascontiguousarray(table, dtype=np.int64)
    if table.size and (table.min() < 0 or table.max() > model.max_steps):
        raise SimulationError(f"delay model gave steps outside 0..{model.max_steps} (its max_steps)")
    return table, stride
