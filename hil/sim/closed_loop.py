"""Batched offline closed-loop simulator: many runs stepped together, vectorized across runs.

Per step ``k`` (step ``dt``; signal flow of Fig. 9 with the delays of Fig. 5a):

1. the plant's output ``e_y[k]`` goes to the ECU through the plant->ECU delay
   (``delay_back_s``);
2. the controller (the same object the ECU process runs, here with a batch
   dimension) computes ``delta_f[k]`` from the delayed ``e_y`` and the path
   curvature it knows;
3. the command reaches the plant through the ECU->plant delay
   (``delay_fwd_s``; the paper's input delay);
4. the plant advances by the exact ZOH discretization of Eq. (5) with the
   curvature at its own station ``s = V t``.

Runs are grouped by (controller, speed): one batched controller per group,
each occupying a contiguous block of rows, so every numpy operation acts on a
view of the whole block. Delays are any :class:`~hil.delay.DelayModel`;
constant ones come from the run specifications.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.control.factory import ControllerConfig, check_controller_name, make_controller
from hil.delay import ConstantDelay, DelayLine, DelayModel, check_delay_s
from hil.errors import SimulationError
from hil.model import PathTrackingModel
from hil.sim.metrics import RunMetrics, run_metrics

__all__ = ["RunSpec", "SimResult", "simulate"]

ProgressFn = Callable[[float], None]


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run.

    Parameters
    ----------
    path
        Reference path (a :class:`hil.paths.Path`: ``name``, ``length_m``, ``curvature_at``, ``pose_at``).
    controller
        Controller name (:data:`hil.control.factory.CONTROLLER_NAMES`).
    delay_fwd_s
        ECU -> plant delay (s): the paper's input delay (Fig. 5a).
    delay_back_s
        Plant -> ECU delay (s).
    speed_mps
        Constant vehicle speed (m/s).
    curvature_source
        ``"path"``: the controller knows the curvature at the current time from the
        path (the paper's "known disturbance"); ``"measured"``: it uses the
        curvature received with ``e_y`` (delayed like it).
    known_delay_steps
        Round-trip delay a predictor controller is told (steps); ``None``: the two
        constant delays in whole steps (a scenario's plan gives its nominal delay).
    """

    path: object
    controller: str = "cdob_pid"
    delay_fwd_s: float = 0.0
    delay_back_s: float = 0.0
    speed_mps: float = 10.0
    curvature_source: str = "path"
    known_delay_steps: int | None = None

    def __post_init__(self) -> None:
        check_controller_name(self.controller)
        check_delay_s(self.delay_fwd_s, "ECU->plant delay")
        check_delay_s(self.delay_back_s, "plant->ECU delay")
        PathTrackingModel.at_speed(self.speed_mps)  # validates the speed
        if self.curvature_source not in ("path", "measured"):
            raise SimulationError(f"curvature_source must be 'path' or 'measured', got {self.curvature_source!r}")

    @property
    def duration_s(self) -> float:
        return self.path.length_m / self.speed_mps


@dataclass
class SimResult:
    """Time histories and metrics of a batch of runs.

    ``e_y_m``, ``steer_rad`` (command as sent by the controller) and ``states``
    (``[beta, r, dpsi, e_y]``) have one row per run; row ``i`` is valid for
    its first ``n_steps[i]`` columns (shorter paths are padded with a straight run-out).
    """

    runs: list[RunSpec]
    dt_s: float
    t_s: np.ndarray
    e_y_m: np.ndarray
    steer_rad: np.ndarray
    states: np.ndarray
    n_steps: np.ndarray
    metrics: list[RunMetrics] = field(default_factory=list)
    engine: str = "objects"  # what stepped the loop: "objects" or "kernel" (hil.sim.kernel)

    def trace(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(t_s, e_y_m, steer_rad)`` of run ``i`` over its own duration."""
        n = self.n_steps[i]
        return self.t_s[:n], self.e_y_m[i, :n], self.steer_rad[i, :n]


@dataclass
class _Group:
    rows: slice
    controller: object


def simulate(
    runs: Sequence[RunSpec],
    *,
    config: ControllerConfig = ControllerConfig(),
    settle_s: float = 3.0,
    divergence_bound_m: float = 1.0,
    delay_fwd: DelayModel | None = None,
    delay_back: DelayModel | None = None,
    delay_rho: DelayModel | None = None,
    measurement_quantizer: Callable[[np.ndarray], np.ndarray] | None = None,
    command_quantizer: Callable[[np.ndarray], np.ndarray] | None = None,
    progress: ProgressFn | None = None,
    engine: str = "auto",
    controller_start_step: int = 0,
) -> SimResult:
    """Simulate all ``runs`` at once on the step ``config.dt_s``.

    Parameters
    ----------
    runs
        The runs; results keep their order.
    config
        Controller configuration (step, gains, limits, Q filter, vehicle).
    settle_s
        Straight run-out simulated after each path's end (s); the stability
        verdict looks at its last second (:func:`hil.sim.metrics.run_metrics`).
    divergence_bound_m
        A run whose ``|e_y|`` exceeds this is reported unstable (m).
    delay_fwd, delay_back
        Delay models overriding the runs' constant delays (batch shape ``(len(runs),)``),
        e.g. the gateway's per-frame models (:mod:`hil.delay_stream`).
    delay_rho
        Delay of the measured curvature (``curvature_source = "measured"``; default: ``delay_back``).
    measurement_quantizer, command_quantizer
        Applied to ``e_y`` before the ECU sees it and to the command before the
        plant applies it, e.g. the DBC's scale (``hil.can.codec``), so the offline
        loop reproduces what crosses a real bus (the rig's lockstep anchor).
    progress
        Called with the completed fraction (0..1) about 50 times (the kernel: after each of up to
        50 chunks of runs).
    engine
        ``"auto"`` (default): the compiled kernel (:mod:`hil.sim.kernel`, equal to
        the objects to 1e-12) where it covers the request, else the objects;
        ``"kernel"``: the kernel or a :class:`SimulationError`; ``"objects"``: step the objects.
    controller_start_step
        Step at which the controllers are first stepped (before it the commands are 0): a
        real-time ECU that started after the plant (:mod:`hil.logs.applied`). The objects step it.
    """
    from hil.sim.kernel import dispatch

    if controller_start_step:
        engine = "objects" if engine == "auto" else engine
        if engine == "kernel":
            raise SimulationError("the kernel starts the controllers at step 0")

    fast = dispatch(engine, runs, config=config, settle_s=settle_s, divergence_bound_m=divergence_bound_m,
                    delay_fwd=delay_fwd, delay_back=delay_back, delay_rho=delay_rho,
                    measurement_quantizer=measurement_quantizer,
                    command_quantizer=command_quantizer, progress=progress)
    if fast is not None:
        return fast
    runs = list(runs)
    if not runs:
        raise SimulationError("no runs to simulate")
    dt = config.dt_s
    n_runs = len(runs)
    order = sorted(range(n_runs), key=lambda i: (runs[i].controller, runs[i].speed_mps))
    inverse = np.argsort(order)
    sruns = [runs[i] for i in order]

    n_steps = np.array([math.ceil(round((r.duration_s + settle_s) / dt, 6)) for r in sruns], dtype=np.int64)
    n_max = int(n_steps.max())
    t = np.arange(n_max) * dt
    speeds = np.array([r.speed_mps for r in sruns])
    rho = np.empty((n_runs, n_max))
    for i, r in enumerate(sruns):
        rho[i] = r.path.curvature_at(speeds[i] * t)

    fwd = delay_fwd or ConstantDelay([r.delay_fwd_s for r in sruns], dt, "ECU->plant delay")
    back = delay_back or ConstantDelay([r.delay_back_s for r in sruns], dt, "plant->ECU delay")
    if delay_fwd is not None or delay_back is not None:  # user models are in the caller's order
        fwd = _Reordered(fwd, order) if delay_fwd is not None else fwd
        back = _Reordered(back, order) if delay_back is not None else back
    rho_delay = back if delay_rho is None else _Reordered(delay_rho, order)
    fwd_line = DelayLine((n_runs,), fwd.max_steps)
    back_line = DelayLine((n_runs,), back.max_steps)
    rho_line = DelayLine((n_runs,), rho_delay.max_steps)
    measured_rho = np.array([r.curvature_source == "measured" for r in sruns])

    groups: list[_Group] = []
    start = 0
    while start < n_runs:
        key = (sruns[start].controller, sruns[start].speed_mps)
        stop = start
        while stop < n_runs and (sruns[stop].controller, sruns[stop].speed_mps) == key:
            stop += 1
        known = np.array([_known_delay_steps(r, dt) for r in sruns[start:stop]], dtype=np.int64)
        ctrl = make_controller(
            key[0], speed_mps=key[1], config=config, known_delay_steps=known, batch_shape=(stop - start,)
        )
        groups.append(_Group(slice(start, stop), ctrl))
        start = stop
    # One plant block per speed (runs are sorted by controller, then speed; merge equal speeds
    # that are contiguous, which they are when every run shares one speed).
    plants: list[tuple[slice, object]] = []
    for g in groups:
        v = sruns[g.rows.start].speed_mps
        if plants and sruns[plants[-1][0].start].speed_mps == v and plants[-1][0].stop == g.rows.start:
            plants[-1] = (slice(plants[-1][0].start, g.rows.stop), plants[-1][1])
        else:
            plants.append((g.rows, PathTrackingModel.at_speed(v, config.params).discretize(dt)))

    if len(plants) == 1:
        plants = [(slice(None), plants[0][1])]  # a plain view of every row
    x = np.zeros((n_runs, 4))
    u = np.zeros(n_runs)
    states = np.empty((n_runs, n_max, 4))
    steer = np.empty((n_runs, n_max))
    report_every = max(1, n_max // 50)
    any_measured = bool(measured_rho.any())
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n_max):
            states[:, k] = x
            rho_k = rho[:, k]
            y_sent = x[:, 3] if measurement_quantizer is None else measurement_quantizer(x[:, 3])
            y_meas = back_line.push_and_read(y_sent, back.steps_at(k))
            rho_ctrl = rho_k
            if any_measured:
                rho_ctrl = np.where(measured_rho, rho_line.push_and_read(rho_k, rho_delay.steps_at(k)), rho_k)
            if k >= controller_start_step:
                for g in groups:
                    u[g.rows] = g.controller.update(y_meas[g.rows], rho_ctrl[g.rows])
            steer[:, k] = u
            u_sent = u if command_quantizer is None else command_quantizer(u)
            u_plant = fwd_line.push_and_read(u_sent, fwd.steps_at(k))
            for r, plant in plants:
                x[r] = plant.step(x[r], u_plant[r], rho_k[r])
            if progress is not None and k % report_every == 0:
                progress(k / n_max)
    if progress is not None:
        progress(1.0)

    states = states[inverse]
    steer = steer[inverse]
    n_steps = n_steps[inverse]
    e_y = states[:, :, 3]
    result = SimResult(runs=runs, dt_s=dt, t_s=t, e_y_m=e_y, steer_rad=steer, states=states, n_steps=n_steps)
    result.metrics = [
        run_metrics(e_y[i, : n_steps[i]], steer[i, : n_steps[i]], dt, divergence_bound_m=divergence_bound_m)
        for i in range(n_runs)
    ]
    return result


def _known_delay_steps(run: RunSpec, dt_s: float) -> int:
    """The round trip a predictor in ``run`` is told (steps)."""
    if run.known_delay_steps is not None:
        return int(run.known_delay_steps)
    return round(run.delay_fwd_s / dt_s) + round(run.delay_back_s / dt_s)


class _Reordered(DelayModel):
    """A caller-ordered delay model seen in the simulator's grouped row order."""

    def __init__(self, inner: DelayModel, order: list[int]) -> None:
        self.inner = inner
        self.order = np.asarray(order)

    def steps_at(self, k: int) -> np.ndarray:
        return np.broadcast_to(self.inner.steps_at(k), (len(self.order),))[self.order]

    @property
    def max_steps(self) -> int:
        return self.inner.max_steps
