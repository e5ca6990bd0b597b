"""The batched simulator on the compiled kernel: :func:`hil.sim.closed_loop.simulate`'s loop, in C.

Same runs, same signal flow, same results (``tests/test_kernel.py`` proves the
traces equal the objects' to 1e-12 for every controller, path, delay model and
quantizer setting); only the stepping moves from numpy calls on the controller
objects to one C loop per run (``_kernel.c``), whose parameters are read from
those very objects (:mod:`hil.sim.kernel_pack`). Delays enter as per-step
delay index arrays (``DelayModel.steps_at(k)`` for every ``k``), which covers
constant, time-varying and lossy (a lost frame is a hold: one more step of
delay) links alike.

:func:`dispatch` is the hook :func:`~hil.sim.closed_loop.simulate` calls: it
returns ``None`` when the kernel cannot run the request (no compiled kernel, a
controller without a kernel step, an opaque quantizer function), and
``simulate`` then steps the objects.
"""

from __future__ import annotations

import ctypes
import logging
import math
import time
from collections.abc import Sequence

import numpy as np

from hil.control.factory import ControllerConfig, make_controller
from hil.delay import ConstantDelay, DelayModel
from hil.errors import SimulationError
from hil.model import PathTrackingModel, PlantSpec
from hil.sim import kernel_pack as kp
from hil.sim.kernel_lib import kernel_unavailable_reason, load_kernel
from hil.sim.metrics import run_metrics

__all__ = ["ENGINES", "dispatch", "simulate_kernel", "unsupported_reason", "step_table"]

log = logging.getLogger("hil.sim")

#: ``auto``: the kernel where it can, else the objects; ``kernel``: the kernel or an error; ``objects``: the objects.
ENGINES = ("auto", "kernel", "objects")
_NOTICED: set[str] = set()


def _notice(reason: str) -> None:
    if reason not in _NOTICED:
        _NOTICED.add(reason)
        log.warning("hil: %s; stepping the controller objects instead (slower)", reason)


def unsupported_reason(runs, measurement_quantizer=None, command_quantizer=None) -> str | None:
    """Why the kernel cannot run these inputs (``None`` if it can); does not load the kernel."""
    for r in runs:
        if r.controller not in kp.PACKERS:
            return f"the simulator kernel has no step for controller {r.controller!r}"
        disturbed = getattr(r, "disturbance", None) is not None and r.disturbance.active
        if disturbed or getattr(r, "estimate_delay", False) or getattr(r, "plant", PlantSpec()) != PlantSpec():
            return "the simulator kernel has no plant other than the model, disturbance or delay estimate (issue 8)"
    for q in (measurement_quantizer, command_quantizer):
        if kp.pack_quantizer(q) is None:
            return "a quantizer is an opaque function (the kernel takes hil.quantize.UniformQuantizer)"
    return None


def dispatch(engine: str, runs: Sequence, **kw):
    """:func:`simulate_kernel` if ``engine`` allows and the kernel can; else ``None`` (step the objects)."""
    if engine not in ENGINES:
        raise SimulationError(f"unknown simulator engine {engine!r}; choose one of {', '.join(ENGINES)}")
    if engine == "objects":
        return None
    why = unsupported_reason(runs, kw.get("measurement_quantizer"), kw.get("command_quantizer"))
    if why is None and load_kernel() is None:
        why = f"compiled simulator kernel unavailable ({kernel_unavailable_reason()})"
    if why is not None:
        if engine == "kernel":
            raise SimulationError(why)
        if "opaque function" not in why:  # a hook function is a deliberate choice: no notice
            _notice(why)
        return None
    return simulate_kernel(runs, **kw)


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


def simulate_kernel(
    runs: Sequence,
    *,
    config: ControllerConfig = ControllerConfig(),
    settle_s: float = 3.0,
    divergence_bound_m: float = 1.0,
    delay_fwd: DelayModel | None = None,
    delay_back: DelayModel | None = None,
    delay_rho: DelayModel | None = None,
    measurement_quantizer=None,
    command_quantizer=None,
    progress=None,
    timings: dict | None = None,
):
    """:func:`hil.sim.closed_loop.simulate` on the compiled kernel (same parameters, same :class:`SimResult`).

    ``timings``, if given, receives ``c_s``: the wall time spent inside the C loop (benchmarks).
    """
    from hil.sim.closed_loop import SimResult, _known_delay_steps

    lib = load_kernel()
    if lib is None:
        raise SimulationError(f"compiled simulator kernel unavailable ({kernel_unavailable_reason()})")
    runs = list(runs)
    if not runs:
        raise SimulationError("no runs to simulate")
    why = unsupported_reason(runs, measurement_quantizer, command_quantizer)
    if why:
        raise SimulationError(why)
    dt = config.dt_s
    n_runs = len(runs)
    n_steps = np.array([math.ceil(round((r.duration_s + settle_s) / dt, 6)) for r in runs], dtype=np.int64)
    n_max = int(n_steps.max())
    t = np.arange(n_max) * dt

    fwd = delay_fwd or ConstantDelay([r.delay_fwd_s for r in runs], dt, "ECU->plant delay")
    back = delay_back or ConstantDelay([r.delay_back_s for r in runs], dt, "plant->ECU delay")
    rho_model = back if delay_rho is None else delay_rho
    fwd_tab, fwd_stride = step_table(fwd, n_runs, n_max)
    back_tab, back_stride = step_table(back, n_runs, n_max)
    rho_tab, rho_stride = (back_tab, back_stride) if delay_rho is None else step_table(delay_rho, n_runs, n_max)
    known = [_known_delay_steps(r, dt) for r in runs]  # the predictor's round trip, as the objects are told

    rho_cache: dict = {}
    plant_cache: dict = {}
    ctrl_cache: dict = {}
    recs = (kp.Run * n_runs)()
    states = np.empty((n_runs, n_max, 4))
    steer = np.empty((n_runs, n_max))
    for i, r in enumerate(runs):
        v = r.speed_mps
        key = (id(r.path), v)
        if key not in rho_cache:
            rho_cache[key] = np.ascontiguousarray(r.path.curvature_at(v * t), dtype=float)
        if v not in plant_cache:
            plant_cache[v] = kp.pack_lti4(PathTrackingModel.at_speed(v, config.params).discretize(dt))
        ckey = (r.controller, v)
        if ckey not in ctrl_cache:
            obj = make_controller(r.controller, speed_mps=v, config=config)
            ctrl_cache[ckey] = kp.pack_controller(r.controller, obj)
        rec = recs[i]
        rec.plant = plant_cache[v]
        rec.ctrl = ctrl_cache[ckey]
        rec.ctrl.smith_steps = int(known[i])  # the one per-run number of a controller: what Smith is told
        rec.rho = rho_cache[key].ctypes.data
        rec.fwd, rec.fwd_stride, rec.fwd_max = fwd_tab[i].ctypes.data, fwd_stride, fwd.max_steps
        rec.back, rec.back_stride, rec.back_max = back_tab[i].ctypes.data, back_stride, back.max_steps
        rec.measured_rho = int(r.curvature_source == "measured")
        rec.rho_delay, rec.rho_stride, rec.rho_max = rho_tab[i].ctypes.data, rho_stride, rho_model.max_steps
        rec.states = states[i].ctypes.data
        rec.steer = steer[i].ctypes.data
    qm, qc = kp.pack_quantizer(measurement_quantizer), kp.pack_quantizer(command_quantizer)
    size = ctypes.sizeof(kp.Run)
    if lib.lib.hil_kernel_sizeof_run() != size:
        raise SimulationError("compiled kernel and hil.sim.kernel_pack disagree on the run record layout")
    chunk = max(1, n_runs // 50) if progress is not None else n_runs
    base = ctypes.addressof(recs)
    c0 = time.perf_counter()
    for start in range(0, n_runs, chunk):
        if progress is not None:
            progress(start / n_runs)
        count = min(chunk, n_runs - start)
        rc = lib.lib.hil_kernel_run(base + start * size, count, n_max, ctypes.byref(qm), ctypes.byref(qc))
        if rc:
            raise SimulationError(f"simulator kernel failed (code {rc})")
    if timings is not None:
        timings["c_s"] = time.perf_counter() - c0
    if progress is not None:
        progress(1.0)

    e_y = states[:, :, 3]
    result = SimResult(runs=runs, dt_s=dt, t_s=t, e_y_m=e_y, steer_rad=steer, states=states, n_steps=n_steps,
                       engine="kernel")
    result.metrics = [
        run_metrics(e_y[i, : n_steps[i]], steer[i, : n_steps[i]], dt, divergence_bound_m=divergence_bound_m)
        for i in range(n_runs)
    ]
    return result
