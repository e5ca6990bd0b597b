"""Batched offline closed-loop simulator: many runs stepped together, vectorized across runs.

Per step ``k`` (step ``dt``; signal flow of Fig. 9 with the delays of Fig. 5a):

1. the plant's output ``e_y[k]`` (plus the sensor's noise, if any) goes to the
   ECU through the plant->ECU delay (``delay_back_s``);
2. a controller with a delay estimator is first told the round trip the plant
   would echo, ``D_k = b_k + f_(k - b_k - 1)`` (:mod:`hil.control.delay_estimator`);
   then the controller (the same object the ECU process runs, here with a batch
   dimension) computes ``delta_f[k]`` from the delayed ``e_y`` and the path
   curvature it knows;
3. the command reaches the plant through the ECU->plant delay
   (``delay_fwd_s``; the paper's input delay);
4. the plant -- its own :class:`~hil.model.PlantSpec`, which need not be the
   controller's nominal model -- advances by the exact ZOH step
   (:class:`~hil.model.DiscretePlant`) with the curvature at its own station
   ``s = V_plant t`` and the unknown disturbances at ``t = k dt``, held over the step.

The controller knows the curvature at the vehicle's true station (as from
localization) but schedules its gains and nominal model on its own speed
``RunSpec.speed_mps``; a run lasts the path's length at the plant's speed plus
the run-out.

Runs are grouped by controller (name, speed, estimator): one batched controller
per group, each occupying a contiguous block of rows, so every numpy operation
acts on a view of the whole block; plants are grouped by their specification.
Delays are any :class:`~hil.delay.DelayModel`; constant ones come from the run
specifications.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.can.enums import CMD_AGE_NONE
from hil.control.factory import DELAY_CONTROLLERS, ControllerConfig, check_controller_name, make_controller
from hil.delay import ConstantDelay, DelayLine, DelayModel, check_delay_s
from hil.disturbance import Disturbance
from hil.errors import ConfigError, SimulationError
from hil.model import DiscretePlant, PathTrackingModel, PlantSpec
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
    plant
        The simulated vehicle (default: the controller's nominal model and speed).
    disturbance
        Unknown disturbances acting on the plant (:mod:`hil.disturbance`).
    known_delay_steps
        Round-trip delay a predictor controller is told (steps); ``None``: the two
        constant delays in whole steps (a scenario's plan gives its nominal delay).
        The estimate's start with ``estimate_delay``.
    estimate_delay
        Give the controller an online delay estimator (predictors only).
    """

    path: object
    controller: str = "cdob_pid"
    delay_fwd_s: float = 0.0
    delay_back_s: float = 0.0
    speed_mps: float = 10.0
    curvature_source: str = "path"
    plant: PlantSpec = field(default_factory=PlantSpec)
    disturbance: Disturbance | None = None
    known_delay_steps: int | None = None
    estimate_delay: bool = False

    def __post_init__(self) -> None:
        check_controller_name(self.controller)
        check_delay_s(self.delay_fwd_s, "ECU->plant delay")
        check_delay_s(self.delay_back_s, "plant->ECU delay")
        PathTrackingModel.at_speed(self.speed_mps)  # validates the speed
        if self.curvature_source not in ("path", "measured"):
            raise SimulationError(f"curvature_source must be 'path' or 'measured', got {self.curvature_source!r}")
        if not isinstance(self.plant, PlantSpec):
            raise ConfigError(f"run plant must be a PlantSpec, got {type(self.plant).__name__}")
        if self.disturbance is not None and not isinstance(self.disturbance, Disturbance):
            raise ConfigError(f"run disturbance must be a Disturbance, got {type(self.disturbance).__name__}")
        if self.known_delay_steps is not None and (isinstance(self.known_delay_steps, bool) or not isinstance(
                self.known_delay_steps, (int, np.integer)) or self.known_delay_steps < 0):
            raise ConfigError(f"known delay must be a non-negative whole number of steps, got {self.known_delay_steps!r}")
        if self.estimate_delay and self.controller not in DELAY_CONTROLLERS:
            raise ConfigError(f"controller {self.controller!r} has no delay parameter to estimate; "
                              f"estimate_delay needs one of {', '.join(DELAY_CONTROLLERS)}")

    @property
    def plant_speed_mps(self) -> float:
        return self.plant.speed_mps or self.speed_mps

    @property
    def duration_s(self) -> float:
        return self.path.length_m / self.plant_speed_mps


@dataclass
class SimResult:
    """Time histories and metrics of a batch of runs.

    ``e_y_m``, ``steer_rad`` (command as sent by the controller) and ``states``
    (``[beta, r, dpsi, e_y]``) have one row per run; row ``i`` is valid for
    its first ``n_steps[i]`` columns (shorter paths are padded with a straight run-out).
    What was not recorded (``simulate(record=...)``) is ``None``.
    """

    runs: list[RunSpec]
    dt_s: float
    t_s: np.ndarray
    e_y_m: np.ndarray | None
    steer_rad: np.ndarray | None
    states: np.ndarray | None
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
    estimating: bool


@dataclass
class _Plant:
    rows: slice | np.ndarray
    plant: DiscretePlant
    disturbed: bool


def _controller_key(r: RunSpec, back_steps: int) -> tuple:
    b = back_steps if (r.controller == "rcdob_pid" and r.curvature_source == "path") else 0
    return (r.controller, r.speed_mps, r.estimate_delay, b)


def _groups(sruns: list[RunSpec], keys: list[tuple], config: ControllerConfig, known: np.ndarray) -> list[_Group]:
    """One batched controller per run of equal keys (the rows are sorted by key)."""
    groups, start, n = [], 0, len(sruns)
    while start < n:
        stop = start
        while stop < n and keys[stop] == keys[start]:
            stop += 1
        name, speed, estimate, b = keys[start]
        ctrl = make_controller(name, speed_mps=speed, config=config, known_delay_steps=known[start:stop],
                               batch_shape=(stop - start,), estimate_delay=estimate, curvature_delay_steps=b)
        groups.append(_Group(slice(start, stop), ctrl, estimate))
        start = stop
    return groups


def batch_controllers(runs: Sequence[RunSpec], config: ControllerConfig) -> tuple[list[int], list[_Group]]:
    """How :func:`simulate` batches the controllers: the row order and one batched controller per group.

    ``order[j]`` is the run in row ``j``; rows are sorted by (controller, speed, estimator,
    curvature delay) and each group's controller is built for its rows' known delays (a
    predictor's filter time constant is the batch's, from its largest delay). The compiled
    kernel reads its coefficients from these very objects.
    """
    dt = config.dt_s
    # The robust CDOB's curvature delay: the run's nominal plant->ECU delay (a delay model's
    # first step is not it: a stream has no frame yet at step 0).
    keys = [_controller_key(r, round(r.delay_back_s / dt)) for r in runs]
    order = sorted(range(len(runs)), key=lambda i: keys[i])
    sruns = [runs[i] for i in order]
    known = np.array([_known_delay_steps(r, dt) for r in sruns], dtype=np.int64)
    return order, _groups(sruns, [keys[i] for i in order], config, known)


def _plants(sruns: list[RunSpec], config: ControllerConfig) -> list[_Plant]:
    """One plant per distinct plant specification, over the rows that share it."""
    blocks: dict[tuple, list[int]] = {}
    for i, r in enumerate(sruns):
        params, speed = r.plant.resolve(config.params, r.speed_mps)
        disturbed = r.disturbance is not None and r.disturbance.active
        blocks.setdefault((params, speed, r.plant.actuator.lag_s, disturbed), []).append(i)
    out = []
    for (params, speed, lag, disturbed), rows in blocks.items():
        idx: slice | np.ndarray = np.asarray(rows)
        if rows == list(range(rows[0], rows[-1] + 1)):
            idx = slice(None) if len(blocks) == 1 else slice(rows[0], rows[-1] + 1)
        out.append(_Plant(idx, DiscretePlant(params, speed, config.dt_s, lag), disturbed))
    return out


def _exogenous(sruns: list[RunSpec], t: np.ndarray, config: ControllerConfig):
    """Curvature at each plant's station, disturbance inputs and sensor noise, per row and step."""
    n_runs = len(sruns)
    rho = np.empty((n_runs, t.size))
    w = None
    noise = None
    for i, r in enumerate(sruns):
        rho[i] = r.path.curvature_at(r.plant_speed_mps * t)
        if r.disturbance is not None and r.disturbance.active:
            w = np.zeros((n_runs, t.size, 3)) if w is None else w
            w[i] = r.disturbance.inputs(t, r.plant.resolve(config.params, r.speed_mps)[0].mass_kg)
        if r.plant.sensor.e_y_noise_std_m > 0:
            noise = np.zeros((n_runs, t.size)) if noise is None else noise
            noise[i] = r.plant.sensor.noise(t.size)
    return rho, w, noise


def _known_delay_steps(run: RunSpec, dt_s: float) -> int:
    """The round trip a predictor in ``run`` is told (steps)."""
    if run.known_delay_steps is not None:
        return int(run.known_delay_steps)
    return round(run.delay_fwd_s / dt_s) + round(run.delay_back_s / dt_s)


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
    record: str = "states",
) -> SimResult:
    """Simulate all ``runs`` at once on the step ``config.dt_s``.

    Parameters
    ----------
    runs
        The runs; results keep their order.
    config
        Controller configuration (step, gains, limits, Q filter, nominal vehicle).
    settle_s
        Straight run-out simulated after each path's end (s); the verdict looks
        at its end (:func:`hil.sim.metrics.run_metrics`).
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
        the objects to rounding) where it covers the request, else the objects -- and the
        objects for a quantized run (the rig's lockstep anchor: bit for bit);
        ``"kernel"``: the kernel or a :class:`SimulationError`; ``"objects"``: step the objects.
    controller_start_step
        Step at which the controllers are first stepped (before it the commands are 0): a
        real-time ECU that started after the plant (:mod:`hil.logs.applied`). The objects step it.
    record
        What the result keeps: ``"states"`` (default: ``states``, ``e_y_m``, ``steer_rad``),
        ``"traces"`` (``e_y_m`` and ``steer_rad``; ``states`` is ``None``) or ``"metrics"``
        (only ``metrics``; the kernel then steps the runs in small blocks into reused buffers).
    """
    from hil.sim.kernel import dispatch

    if controller_start_step:
        engine = "objects" if engine == "auto" else engine
        if engine == "kernel":
            raise SimulationError("the kernel starts the controllers at step 0")

    if record not in ("states", "traces", "metrics"):
        raise SimulationError(f"unknown record {record!r}; choose one of states, traces, metrics")
    fast = dispatch(engine, runs, config=config, settle_s=settle_s, divergence_bound_m=divergence_bound_m,
                    delay_fwd=delay_fwd, delay_back=delay_back, delay_rho=delay_rho,
                    measurement_quantizer=measurement_quantizer,
                    command_quantizer=command_quantizer, progress=progress, record=record)
    if fast is not None:
        return fast
    runs = list(runs)
    if not runs:
        raise SimulationError("no runs to simulate")
    dt = config.dt_s
    n_runs = len(runs)
    order, groups = batch_controllers(runs, config)
    inverse = np.argsort(order)
    sruns = [runs[i] for i in order]

    n_steps = np.array([math.ceil(round((r.duration_s + settle_s) / dt, 6)) for r in sruns], dtype=np.int64)
    t = np.arange(int(n_steps.max())) * dt
    fwd = delay_fwd or ConstantDelay([r.delay_fwd_s for r in sruns], dt, "ECU->plant delay")
    back = delay_back or ConstantDelay([r.delay_back_s for r in sruns], dt, "plant->ECU delay")
    fwd = _Reordered(fwd, order) if delay_fwd is not None else fwd
    back = _Reordered(back, order) if delay_back is not None else back
    rho_delay = back if delay_rho is None else _Reordered(delay_rho, order)
    plants = _plants(sruns, config)
    rho, w, noise = _exogenous(sruns, t, config)
    measured = np.array([r.curvature_source == "measured" for r in sruns])
    states, steer = _loop(groups, plants, rho, w, noise, measured, (fwd, back, rho_delay),
                          measurement_quantizer, command_quantizer, progress, controller_start_step)

    states, steer, n_steps = states[inverse], steer[inverse], n_steps[inverse]
    e_y = states[:, :, 3]
    result = SimResult(runs=runs, dt_s=dt, t_s=t, e_y_m=e_y, steer_rad=steer, states=states, n_steps=n_steps)
    result.metrics = [
        run_metrics(e_y[i, : n_steps[i]], steer[i, : n_steps[i]], dt, divergence_bound_m=divergence_bound_m)
        for i in range(n_runs)
    ]
    if record != "states":  # what the kernel would have kept
        result.states = None
        if record == "metrics":
            result.e_y_m = result.steer_rad = None
    return result


def _loop(groups, plants, rho, w, noise, measured, delays, measurement_quantizer, command_quantizer, progress,
          start_step=0):
    """The per-step loop of :func:`simulate` over rows in group order; ``delays = (fwd, back, rho)``."""
    fwd, back, rho_delay = delays
    n_runs, n_max = rho.shape
    width = max(p.plant.n_states for p in plants)
    fwd_line = DelayLine((n_runs,), fwd.max_steps)
    back_line = DelayLine((n_runs,), back.max_steps)
    rho_line = DelayLine((n_runs,), rho_delay.max_steps)
    estimating = any(g.estimating for g in groups)
    if estimating:  # what the plant reports in TRACKING_AUX (CMD_AGE) and the newest one the ECU observed
        echo_hist = np.zeros((n_runs, n_max), dtype=np.int64)
        age = np.full((n_runs, n_max + 1), -1, dtype=np.int64)
        observed = np.full(n_runs, -1, dtype=np.int64)
    rows = np.arange(n_runs)
    any_measured = bool(measured.any())
    x = np.zeros((n_runs, width))
    u = np.zeros(n_runs)
    states = np.empty((n_runs, n_max, 4))
    steer = np.empty((n_runs, n_max))
    report_every = max(1, n_max // 50)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n_max):
            states[:, k] = x[:, :4]
            rho_k = rho[:, k]
            b_k = back.steps_at(k)
            y_sent = x[:, 3] if noise is None else x[:, 3] + noise[:, k]
            y_sent = y_sent if measurement_quantizer is None else measurement_quantizer(y_sent)
            y_meas = back_line.push_and_read(y_sent, b_k)
            rho_ctrl = rho_k
            if any_measured:
                rho_ctrl = np.where(measured, rho_line.push_and_read(rho_k, rho_delay.steps_at(k)), rho_k)
            f_k = fwd.steps_at(k)
            if estimating:
                loop_delay = _observed_loop_delay(k, f_k, b_k, rho_delay.steps_at(k), echo_hist, age, observed, rows)
            for g in groups if k >= start_step else ():
                if g.estimating:
                    g.controller.observe_loop_delay(loop_delay[g.rows])
                u[g.rows] = g.controller.update(y_meas[g.rows], rho_ctrl[g.rows])
            steer[:, k] = u
            u_sent = u if command_quantizer is None else command_quantizer(u)
            u_plant = fwd_line.push_and_read(u_sent, f_k)
            for p in plants:
                r, n = p.rows, p.plant.n_states
                xs = x[r] if n == width else x[r, :n]
                new = p.plant.step(xs, u_plant[r], rho_k[r], w[r, k] if p.disturbed else None)
                if n == width:
                    x[r] = new
                else:
                    x[r, :n] = new
            if progress is not None and k % report_every == 0:
                progress(k / n_max)
    if progress is not None:
        progress(1.0)
    return states, steer


def _observed_loop_delay(k, f_k, b_k, aux_k, echo_hist, age, observed, rows) -> np.ndarray:
    """The loop delay the ECU observes at step ``k`` (``-1``: nothing new), exactly as the rig's ECU does.

    The ECU's command of step ``m`` names the plant step of the ``e_y`` it used,
    ``echo(m) = m - b(m)`` (``STEERING_CMD.STEP``; 0 before its first input, as the ECU sends).
    The plant reports at step ``n``, in ``TRACKING_AUX.CMD_AGE``, the loop delay of the command it
    applied over ``[n-1, n]``, the ECU's command of step ``m = (n - 1) - f(n-1)``:
    ``CMD_AGE(n) = (n - 1) - echo(m)`` (none before a first command, or from :data:`CMD_AGE_NONE`
    steps on). The ECU observes the ``CMD_AGE`` of the newest ``TRACKING_AUX`` it has received,
    once, when a newer one has arrived (``aux_k``: that stream's delay at ``k``).
    """
    echo_hist[:, k] = np.maximum(k - b_k, 0)
    m = k - f_k  # the command the plant applies over [k, k+1]; reported at step n = k + 1
    reported = np.where(m >= 0, k - echo_hist[rows, np.maximum(m, 0)], -1)
    age[:, k + 1] = np.where(reported < CMD_AGE_NONE, reported, -1)
    n_aux = k - aux_k
    new = (n_aux > observed) & (n_aux >= 0)
    out = np.where(new, age[rows, np.maximum(n_aux, 0)], -1)
    observed[:] = np.where(new, n_aux, observed)
    return out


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
