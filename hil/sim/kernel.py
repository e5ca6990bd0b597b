"""The batched simulator on the compiled kernel: :func:`hil.sim.closed_loop.simulate`'s loop, in C.

Same runs, same signal flow, same results (``tests/test_kernel.py`` proves the
traces equal the objects' for every controller, plant, disturbance, noise,
delay model, delay estimator and quantizer setting); only the stepping moves
from numpy calls on the controller objects to one C loop per run
(``_kernel.c``), whose parameters are read from those very objects
(:mod:`hil.sim.kernel_pack`), batched exactly as the objects are batched
(:func:`~hil.sim.closed_loop.batch_controllers`: a predictor's filter time
constant is its batch's).

The exogenous inputs come from the objects too (:mod:`hil.sim.kernel_inputs`):
the curvature at the plant's own station, the disturbance profiles
(:meth:`hil.disturbance.Disturbance.inputs`) and the sensor noise (the run's
seeded generator), as per-step arrays; delays as per-step delay index arrays
(``DelayModel.steps_at(k)`` for every ``k``), which covers constant,
time-varying and lossy (a lost frame is a hold: one more step of delay) links
alike.

The delay estimator runs in C (the same order statistics); when its estimate
moves, a filtered predictor's new filter -- an exact rational design -- comes
from the object's own ``set_delay_steps`` through a callback, the kernel goes
on (:class:`hil.sim.kernel_pack.Designs`, measured in docs/sweep.md).

What is recorded is the caller's choice (``record``): the state traces (the
default, as the objects), only ``e_y`` and the command, or only the metrics
(runs stepped in small blocks into reused buffers: what a sweep needs).

:func:`dispatch` is the hook :func:`~hil.sim.closed_loop.simulate` calls: it
returns ``None`` when the kernel cannot run the request (no compiled kernel, a
controller without a kernel step, an opaque quantizer function) or, for
``engine="auto"``, when the run is quantized like the bus (the rig's lockstep
anchor, which only the rig's own objects reproduce bit for bit); ``simulate``
then steps the objects.
"""

from __future__ import annotations

import ctypes
import logging
import math
import threading
import time
from collections.abc import Sequence

import numpy as np

from hil.control.factory import DELAY_CONTROLLERS, ControllerConfig
from hil.delay import ConstantDelay, DelayModel
from hil.errors import SimulationError
from hil.sim import kernel_pack as kp
from hil.sim.kernel_inputs import Inputs, step_table
from hil.sim.kernel_lib import kernel_unavailable_reason, load_kernel
from hil.sim.metrics import run_metrics

__all__ = ["ENGINES", "RECORDS", "dispatch", "simulate_kernel", "unsupported_reason", "step_table"]

log = logging.getLogger("hil.sim")

#: ``auto``: the kernel where it can, else the objects; ``kernel``: the kernel or an error; ``objects``: the objects.
ENGINES = ("auto", "kernel", "objects")
#: What a simulation keeps: ``states`` (and ``e_y``, command), ``traces`` (``e_y`` and command), ``metrics``.
RECORDS = ("states", "traces", "metrics")
#: Bytes of ``e_y`` + command traces a block of runs writes in ``record="metrics"`` (stays in cache).
BLOCK_BYTES = 1 << 21
_NOTICED: set[str] = set()
_SCRATCH = threading.local()


def _notice(reason: str) -> None:
    if reason not in _NOTICED:
        _NOTICED.add(reason)
        log.warning("hil: %s; stepping the controller objects instead (slower)", reason)


def unsupported_reason(runs, measurement_quantizer=None, command_quantizer=None) -> str | None:
    """Why the kernel cannot run these inputs (``None`` if it can); does not load the kernel."""
    for r in runs:
        if r.controller not in kp.PACKERS:
            return f"the simulator kernel has no step for controller {r.controller!r}"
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
    quantizers = (kw.get("measurement_quantizer"), kw.get("command_quantizer"))
    if engine == "auto" and any(q is not None for q in quantizers):
        # A quantized run is the rig's lockstep anchor (hil.sim.scenario_run, hil.logs.offline): only the
        # objects the rig runs reproduce it bit for bit. The bus's quantizers make the loop discontinuous,
        # and a 1e-15 difference that flips one quantum can grow without bound (docs/sweep.md).
        return None
    why = unsupported_reason(runs, *quantizers)
    if why is None and load_kernel() is None:
        why = f"compiled simulator kernel unavailable ({kernel_unavailable_reason()})"
    if why is not None:
        if engine == "kernel":
            raise SimulationError(why)
        if "opaque function" not in why:  # a hook function is a deliberate choice: no notice
            _notice(why)
        return None
    return simulate_kernel(runs, **kw)


def _scratch(n_runs: int, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """This thread's reused ``e_y`` and command buffers for a block of runs (grown, never shrunk)."""
    have = getattr(_SCRATCH, "buf", None)
    if have is None or have.shape[1] < n_runs or have.shape[2] < n_steps:
        have = np.empty((2, max(n_runs, 1 if have is None else have.shape[1]),
                         max(n_steps, 0 if have is None else have.shape[2])))
        _SCRATCH.buf = have
    return have[0, :n_runs, :n_steps], have[1, :n_runs, :n_steps]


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
    record: str = "states",
    timings: dict | None = None,
):
    """:func:`hil.sim.closed_loop.simulate` on the compiled kernel (same parameters, same :class:`SimResult`).

    ``timings``, if given, receives ``c_s`` (the wall time inside the C loop, the design
    callbacks included), ``pack_s`` (building and packing the objects and inputs), ``designs``
    and ``design_s`` (the filters the delay estimates asked for, and their time): benchmarks.
    """
    from hil.sim.closed_loop import SimResult

    lib = load_kernel()
    if lib is None:
        raise SimulationError(f"compiled simulator kernel unavailable ({kernel_unavailable_reason()})")
    runs = list(runs)
    if not runs:
        raise SimulationError("no runs to simulate")
    if record not in RECORDS:
        raise SimulationError(f"unknown record {record!r}; choose one of {', '.join(RECORDS)}")
    why = unsupported_reason(runs, measurement_quantizer, command_quantizer)
    if why:
        raise SimulationError(why)
    p0 = time.perf_counter()
    dt = config.dt_s
    n_steps = np.array([math.ceil(round((r.duration_s + settle_s) / dt, 6)) for r in runs], dtype=np.int64)
    t = np.arange(int(n_steps.max())) * dt
    fwd = delay_fwd or ConstantDelay([r.delay_fwd_s for r in runs], dt, "ECU->plant delay")
    back = delay_back or ConstantDelay([r.delay_back_s for r in runs], dt, "plant->ECU delay")
    batch = _Batch(runs, config, t, fwd, back, delay_rho)
    qm, qc = kp.pack_quantizer(measurement_quantizer), kp.pack_quantizer(command_quantizer)
    if lib.lib.hil_kernel_sizeof_run() != ctypes.sizeof(kp.Run):
        raise SimulationError("compiled kernel and hil.sim.kernel_pack disagree on the run record layout")
    pack_s = time.perf_counter() - p0

    n_runs, n_max = len(runs), t.size
    states = np.empty((n_runs, n_max, 4)) if record == "states" else None
    e_y = states[:, :, 3] if states is not None else (np.empty((n_runs, n_max)) if record == "traces" else None)
    steer = np.empty((n_runs, n_max)) if record != "metrics" else None

    def metrics_of(ys, us, first: int) -> list:
        return [run_metrics(ys[b, : n_steps[first + b]], us[b, : n_steps[first + b]], dt,
                            divergence_bound_m=divergence_bound_m) for b in range(len(ys))]

    metrics: list = []
    if record == "metrics":  # blocks of runs into this thread's reused buffers, each block's metrics at once
        block = max(1, BLOCK_BYTES // (16 * n_max))
        for start, count in _blocks(n_runs, block, progress):
            ys, us = _scratch(count, n_max)
            batch.run(lib, start, [(None, ys[b], us[b]) for b in range(count)], qm, qc)
            metrics += metrics_of(ys, us, start)
    else:
        rows = [(None if states is None else states[i], None if states is not None else e_y[i], steer[i])
                for i in range(n_runs)]
        block = max(1, n_runs // 50) if progress is not None else n_runs
        for start, count in _blocks(n_runs, block, progress):
            batch.run(lib, start, rows[start:start + count], qm, qc)
        metrics = metrics_of(e_y, steer, 0)
    if timings is not None:
        timings.update(c_s=batch.c_s, pack_s=pack_s, designs=batch.designs.calls, design_s=batch.designs.seconds)
    return SimResult(runs=runs, dt_s=dt, t_s=t, e_y_m=e_y, steer_rad=steer, states=states, n_steps=n_steps,
                     metrics=metrics, engine="kernel")


def _blocks(n_runs: int, block: int, progress):
    """``(start, count)`` of each block of runs, reporting progress about 50 times (and 1.0 at the end)."""
    step = max(block, n_runs // 50)
    next_report = 0
    for start in range(0, n_runs, block):
        if progress is not None and start >= next_report:
            progress(start / n_runs)
            next_report = start + step
        yield start, min(block, n_runs - start)
    if progress is not None:
        progress(1.0)


class _Batch:
    """The run records of one kernel call and everything they point into (alive while the C loop runs).

    Controllers are packed from the objects :func:`~hil.sim.closed_loop.batch_controllers` builds,
    row by row (a group shares gains and model; only a predictor's delay differs between rows).
    """

    def __init__(self, runs: list, config: ControllerConfig, t: np.ndarray, fwd: DelayModel, back: DelayModel,
                 delay_rho: DelayModel | None) -> None:
        from hil.sim.closed_loop import batch_controllers

        n_runs, n_max = len(runs), t.size
        rho_model = back if delay_rho is None else delay_rho
        self.tables = [step_table(fwd, n_runs, n_max), step_table(back, n_runs, n_max)]
        self.tables.append(self.tables[1] if delay_rho is None else step_table(delay_rho, n_runs, n_max))
        maxima = (fwd.max_steps, back.max_steps, rho_model.max_steps)
        self.designs, self.inputs = kp.Designs(), Inputs(config, t)
        self.recs = (kp.Run * n_runs)()
        self.c_s = 0.0
        order, groups = batch_controllers(runs, config)
        for g in groups:
            name = runs[order[g.rows.start]].controller
            shared = None if name in DELAY_CONTROLLERS else kp.pack_controller(name, g.controller, 0, self.designs)
            for j in range(g.rows.start, g.rows.stop):
                i = order[j]
                rec = self.recs[i]
                rec.ctrl = (shared if shared is not None
                            else kp.pack_controller(name, g.controller, j - g.rows.start, self.designs))
                rec.id = i
                self.designs.bind(i, g.controller)
                self._fill(rec, runs[i], i, maxima)

    def _fill(self, rec, run, i: int, maxima: tuple[int, int, int]) -> None:
        (fwd, fs), (back, bs), (rho, rs) = self.tables
        rec.plant, rec.rho, rec.noise, rec.w = self.inputs.of(run)
        rec.fwd, rec.fwd_stride, rec.fwd_max = fwd[i].ctypes.data, fs, maxima[0]
        rec.back, rec.back_stride, rec.back_max = back[i].ctypes.data, bs, maxima[1]
        rec.measured_rho = int(run.curvature_source == "measured")
        rec.rho_delay, rec.rho_stride, rec.rho_max = rho[i].ctypes.data, rs, maxima[2]

    def run(self, lib, start: int, rows: list, qm, qc) -> None:
        """Step runs ``start .. start + len(rows)``, recording into ``rows[b] = (states, e_y, steer)``."""
        for b, arrays in enumerate(rows):
            rec = self.recs[start + b]
            rec.states, rec.e_y, rec.steer = (None if a is None else a.ctypes.data for a in arrays)
        base = ctypes.addressof(self.recs) + start * ctypes.sizeof(kp.Run)
        c0 = time.perf_counter()
        rc = lib.lib.hil_kernel_run(base, len(rows), self.inputs.t.size, ctypes.byref(qm), ctypes.byref(qc),
                                    self.designs.callback)
        self.c_s += time.perf_counter() - c0
        if rc:
            if self.designs.error is not None:
                raise self.designs.error
            raise SimulationError(f"simulator kernel failed: {kp.ERRORS.get(rc, f'code {rc}')}")
