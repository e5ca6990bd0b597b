"""The compiled kernel is the controller objects: the same traces for every controller, plant, fault and delay.

One source of truth: :mod:`hil.sim.kernel` reads every coefficient from the
objects :func:`hil.sim.closed_loop.batch_controllers` builds (batched as the
simulator batches them) and repeats their arithmetic in their order, so the
only freedom left is the order inside numpy's sums and small matmuls
(einsum's SIMD lanes, OpenBLAS's FMA chains) against the kernel's plain sums:
a few ulp of the largest term per step. Where the terms are of the size of the
result and the loop damps rounding the traces agree to 1e-12 (~1e-14 m in
practice); where the loop integrates rounding, or a step's terms dwarf its
result (the filtered predictors' feedback sums terms of ~10 m into 5 cm), the
bound is that rounding accumulated over every step (:func:`tolerance`).
"""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly
from scipy.signal import lfilter

from hil.control.factory import CONTROLLER_NAMES, DELAY_CONTROLLERS, ControllerConfig
from hil.control.robust_filter import RobustFilterSpec, deintegrated_model
from hil.delay import DelayModel
from hil.disturbance import Constant, Disturbance, Sine, Step
from hil.errors import ConfigError, SimulationError
from hil.model import TABLE1, ActuatorSpec, DiscretePlant, PlantSpec, SensorSpec
from hil.paths import get_path
from hil.rig.lockstep import dbc_quantizer
from hil.sim import kernel_lib, kernel_pack
from hil.sim.closed_loop import RunSpec, batch_controllers, simulate
from hil.sim.paper import PAPER_PATHS

DT = 1e-3
TOL = 1e-12
EPS = np.finfo(float).eps
SETTLE_S = 1.0
SLC = get_path("single_lane_change")
#: A delay (s) inside every controller's stable range: PID alone keeps its 19.7 ms margin (docs/design.md).
DELAY_S = {"pid": 0.01}
DEFAULT_DELAY_S = 0.1
#: Range of the time-varying delays (steps): a Smith predictor told the first value stays well damped.
VARYING_STEPS = 10
FILTERED = ("fsp_pid", "rcdob_pid")


class StepArray(DelayModel):
    """Per-step delays given by hand: ``steps[i, k]`` for run ``i`` at step ``k`` (held after the end)."""

    def __init__(self, steps: np.ndarray) -> None:
        self.steps = np.asarray(steps, dtype=np.int64)

    def steps_at(self, k: int) -> np.ndarray:
        return self.steps[:, min(k, self.steps.shape[1] - 1)]

    @property
    def max_steps(self) -> int:
        return int(self.steps.max())


def varying_steps(rng, n: int, top: int, base: int = 0) -> np.ndarray:
    """A delay that jumps to a new whole number of steps in ``base..base + top`` every 10-200 steps (both ways)."""
    out = np.empty(n, dtype=np.int64)
    k = 0
    while k < n:
        run = int(rng.integers(10, 200))
        out[k:k + run] = base + rng.integers(0, top + 1)
        k += run
    return out


def lossy_steps(rng, n: int, base: int, p: float = 0.05, max_hold: int = 5) -> np.ndarray:
    """A constant delay ``base`` with Bernoulli losses: a lost frame is held over, one more step per loss in a row."""
    lost = rng.random(n) < p
    out = np.full(n, base, dtype=np.int64)
    run = 0
    for k in range(n):
        run = min(run + 1, max_hold) if lost[k] else 0
        out[k] = base + run
    return out


def batch(controller: str, seed: int = 0):
    """Runs and per-step delay tables for one controller over every paper path and every delay kind."""
    d = round(DELAY_S.get(controller, DEFAULT_DELAY_S) / DT)
    rng = np.random.default_rng(seed)
    runs, fwd, back = [], [], []
    n = 20_000  # longer than any run below
    for name in PAPER_PATHS:
        p = get_path(name)
        for f, b, source in [(0, 0, "path"), (d, 0, "path"), (0, d, "path"), (d // 2, d - d // 2, "path"),
                             (0, d, "measured")]:
            runs.append(RunSpec(p, controller, f * DT, b * DT, curvature_source=source))
            fwd.append(np.full(n, f))
            back.append(np.full(n, b))
        runs.append(RunSpec(p, controller))  # time-varying both ways
        fwd.append(varying_steps(rng, n, VARYING_STEPS))
        back.append(varying_steps(rng, n, VARYING_STEPS))
        runs.append(RunSpec(p, controller))  # lossy both ways
        fwd.append(lossy_steps(rng, n, VARYING_STEPS // 2))
        back.append(lossy_steps(rng, n, 0))
    return runs, StepArray(np.array(fwd)), StepArray(np.array(back))


_SOFT = dataclasses.replace(TABLE1, c_f_n_per_rad=0.8 * TABLE1.c_f_n_per_rad, c_r_n_per_rad=0.8 * TABLE1.c_r_n_per_rad)
#: The plant side and the estimator, one case each (issue 8's faults and more): RunSpec keywords.
FAULTS = {
    "model": {},
    "plant_not_model": dict(plant=PlantSpec(params=_SOFT, speed_mps=10.5)),
    "actuator_lag": dict(plant=PlantSpec(actuator=ActuatorSpec(lag_s=0.05))),
    # 0.1 mm: the loop stays off its rate limit, where rounding decides the switching (2 mm makes two
    # object runs that differ in batch size part by millimetres: not a property the kernel can match)
    "noise": dict(plant=PlantSpec(sensor=SensorSpec(e_y_noise_std_m=1e-4, seed=3))),
    "steering_offset": dict(disturbance=Disturbance(steering_offset_rad=Constant(0.02))),
    "yaw_moment": dict(disturbance=Disturbance(yaw_moment_n_m=Step(6.0, 500.0))),
    "lateral_force": dict(disturbance=Disturbance(lateral_force_n=Sine(300.0, 0.5, start_s=2.0))),
    "bank": dict(disturbance=Disturbance(bank_angle_rad=Step(3.0, 0.03))),
    "estimator": dict(estimate_delay=True),
}


def fault_batch(controller: str, seed: int = 1):
    """SLC runs of one controller under every fault of :data:`FAULTS`, a time-varying and a lossy link."""
    d = round(DELAY_S.get(controller, DEFAULT_DELAY_S) / DT)
    rng = np.random.default_rng(seed)
    n = 20_000
    runs, fwd, back = [], [], []
    for name, kw in FAULTS.items():
        if name == "estimator" and controller not in DELAY_CONTROLLERS:
            continue
        runs.append(RunSpec(SLC, controller, d * DT, 0.0, known_delay_steps=d, **kw))
        fwd.append(np.full(n, d))
        back.append(np.zeros(n, dtype=np.int64))
    for est in (False, True) if controller in DELAY_CONTROLLERS else (False,):
        runs.append(RunSpec(SLC, controller, d * DT, 0.0, known_delay_steps=d, estimate_delay=est))
        fwd.append(varying_steps(rng, n, VARYING_STEPS, base=max(0, d - VARYING_STEPS // 2)))
        back.append(varying_steps(rng, n, 3))
        runs.append(RunSpec(SLC, controller, d * DT, 0.0, known_delay_steps=d, estimate_delay=est))
        fwd.append(lossy_steps(rng, n, d))
        back.append(lossy_steps(rng, n, 0))
    return runs, StepArray(np.array(fwd)), StepArray(np.array(back))


DBC_E_Y = dbc_quantizer("TRACKING_STATE", "E_Y")
DBC_DELTA_F = dbc_quantizer("STEERING_CMD", "DELTA_F")


def tolerance(metrics, n_steps: int, peak: float, terms: float = 0.0) -> float:
    """1e-12 for a run the loop keeps (it damps rounding) whose steps add terms no larger than the run's peak.

    Otherwise rounding is integrated, not damped: at most a few ulp per step of the largest magnitude
    a step handles -- the run's peak, or the terms of a filtered predictor's feedback sum (``terms``),
    whose rounding the command carries into the loop every step -- over every step.
    """
    if metrics.stable and terms <= peak:
        return TOL
    return max(TOL, n_steps * 4 * EPS * (peak + terms))


def _lag(alpha: float, m: int, x: np.ndarray) -> np.ndarray:
    """``(s_m, D1, D2)`` of :class:`hil.control.lti.NormalizedLag` as transfer functions (magnitudes)."""
    s = lfilter([(1 - alpha) ** m], npoly.polypow([1.0, -alpha], m), x)
    d1 = np.diff(s, prepend=0.0)
    return np.stack([s, d1, np.diff(d1, prepend=0.0)])


def feedback_terms(runs, result, config, delays=()) -> np.ndarray:
    """Per run, the absolute sum of the terms of a filtered predictor's feedback (0 for the others).

    ``Y_fb`` sums ``p_bar . H^m G_de U / D_q`` (``p_bar ~ 1 / (1 - alpha)^m ~ 1e7``), the weighted lags of
    ``Y`` and, in the robust CDOB, ``Y - Q Y`` and the curvature models (metres of open-loop drift each):
    the magnitudes two summation orders round. From the run's command, ``e_y`` (with its sensor noise)
    and curvature through the same filters (``lfilter``: magnitudes only), with the filter of every delay
    an estimator could reach (``delays``: the per-step delay tables).
    """
    order, groups = batch_controllers(runs, config)
    out = np.zeros(len(runs))
    for g in groups:
        ctrl = g.controller
        if runs[order[g.rows.start]].controller not in FILTERED:
            continue
        rcdob = hasattr(ctrl, "target")
        a, m = ctrl.alpha, ctrl.spec.order
        d_q = ctrl.target[1] if rcdob else np.ones(1)
        num, den = deintegrated_model(ctrl.model)
        initial = np.ravel(ctrl.delay_steps).copy()
        for j in range(g.rows.start, g.rows.stop):
            i, r = order[j], runs[order[j]]
            n = result.n_steps[i]
            reach = {int(initial[j - g.rows.start])}
            if r.estimate_delay and delays:
                lo, hi = (sum(int(f(d.steps[i])) for d in delays) for f in (np.min, np.max))
                reach |= set(range(lo, hi + 1))  # the round trips b_k + f_j it can see
            reach = {d for d in reach if d >= getattr(ctrl, "curvature_delay_steps", 0)}
            filters = []
            for d in sorted(reach):  # the kernel's own copy of the objects: changing their delay is harmless
                ctrl.set_delay_steps(np.full(ctrl.batch_shape, d))
                filters.append((np.abs(ctrl.p_bar[0]), np.abs(ctrl.weights[0])))
            u, y = result.steer_rad[i, :n], result.e_y_m[i, :n] + r.plant.sensor.noise(n)
            t = np.abs(_lag(a, m, lfilter(num, np.convolve(den, d_q), u))[0])
            lag_y = np.abs(_lag(a, m, lfilter([1.0], d_q, y))).max(axis=1)
            s = max(np.convolve(t, p)[:n].max() + w @ lag_y for p, w in filters)
            if rcdob:
                qb, qa = ctrl.target
                rho = r.path.curvature_at(r.plant_speed_mps * DT * np.arange(n))
                nr, dr = deintegrated_model(ctrl.model, "rho")
                g_rho = np.convolve(dr, [1.0, -2.0, 1.0])  # G_rho = n_rho / (a (1 - w)^2)
                lag_rho = _lag(a, m, lfilter([1.0], d_q, rho))
                g_l = np.abs([lfilter(nr, g_rho, x) for x in lag_rho]).max(axis=1)
                s += np.abs(y).max() + np.abs(lfilter(qb, qa, y)).max()
                s += np.abs(lfilter(nr, g_rho, lfilter(qb, qa, rho))).max() + max(w @ g_l for _, w in filters)
            out[i] = s
    return out


def assert_same(fast, objects, terms=None):
    assert fast.states.shape == objects.states.shape
    np.testing.assert_array_equal(fast.n_steps, objects.n_steps)
    for i, m in enumerate(objects.metrics):
        peak = float(np.abs(objects.states[i]).max()) + float(np.abs(objects.steer_rad[i]).max())
        tol = tolerance(m, objects.states.shape[1], peak, 0.0 if terms is None else terms[i])
        spec = objects.runs[i]
        what = (f"run {i}: {spec.path.name} {spec.controller} {spec.delay_fwd_s}/{spec.delay_back_s} s "
                f"{spec.plant} {spec.disturbance} est={spec.estimate_delay}, tol {tol:.2g}")
        np.testing.assert_allclose(fast.states[i], objects.states[i], rtol=0, atol=tol, err_msg=what)
        np.testing.assert_allclose(fast.steer_rad[i], objects.steer_rad[i], rtol=0, atol=tol, err_msg=what)
        assert fast.metrics[i].verdict == m.verdict, what
        assert fast.metrics[i].max_abs_ey_m == pytest.approx(m.max_abs_ey_m, rel=0, abs=tol), what


def test_every_controller_the_factory_knows_has_a_kernel_step():
    # A controller added to the factory without its kernel step makes `hil sim` fall back to the
    # (20-50x slower) objects; this is the reminder to add it (hil/sim/kernel_pack.py, _kernel.c).
    assert set(CONTROLLER_NAMES) <= set(kernel_pack.PACKERS)
    assert set(kernel_pack.PACKERS) == set(kernel_pack.KIND)


@pytest.mark.parametrize("quantized", [False, True], ids=["exact", "dbc-quantized"])
@pytest.mark.parametrize("controller", CONTROLLER_NAMES)
def test_kernel_equals_the_objects(controller, quantized):
    runs, fwd, back = batch(controller)
    kw = dict(settle_s=SETTLE_S, delay_fwd=fwd, delay_back=back)
    if quantized:
        kw.update(measurement_quantizer=DBC_E_Y, command_quantizer=DBC_DELTA_F)
    objects = simulate(runs, engine="objects", **kw)
    fast = simulate(runs, engine="kernel", **kw)
    assert_same(fast, objects, feedback_terms(runs, objects, ControllerConfig()))
    assert np.abs(objects.e_y_m).max() > 1e-3  # the maneuvers were tracked


@pytest.mark.parametrize("controller", CONTROLLER_NAMES)
def test_kernel_equals_the_objects_for_every_plant_fault_disturbance_noise_and_the_estimator(controller):
    runs, fwd, back = fault_batch(controller)
    kw = dict(settle_s=SETTLE_S, delay_fwd=fwd, delay_back=back)
    objects = simulate(runs, engine="objects", **kw)
    fast = simulate(runs, engine="kernel", **kw)
    assert_same(fast, objects, feedback_terms(runs, objects, ControllerConfig(), (fwd, back)))
    ends = {round(m.e_y_end_m, 9) for m in objects.metrics}
    assert len(ends) > len(runs) // 2  # the faults changed the runs


@pytest.mark.parametrize("controller", FILTERED)
def test_with_a_better_conditioned_filter_the_predictors_are_the_objects_to_1e_12(controller):
    """A faster robustness filter (T_f = 50 ms: |p_bar| ~ 3e5 instead of 1e7) makes the feedback's terms
    small, and the kernel then equals the objects to 1e-12 in every state and command, estimator, plant
    and disturbances included: what remains at the default design is the conditioning of its sums."""
    config = ControllerConfig(robust=RobustFilterSpec(time_constant_s=0.05))
    cases = ({}, dict(estimate_delay=True), dict(plant=PlantSpec(params=_SOFT)), FAULTS["yaw_moment"], FAULTS["bank"])
    runs = [RunSpec(SLC, controller, f, b, known_delay_steps=100, **kw) for f, b in [(0.1, 0.0), (0.05, 0.05)]
            for kw in cases]
    objects = simulate(runs, engine="objects", config=config, settle_s=SETTLE_S)
    fast = simulate(runs, engine="kernel", config=config, settle_s=SETTLE_S)
    assert all(m.stable for m in objects.metrics)
    np.testing.assert_allclose(fast.states, objects.states, rtol=0, atol=TOL)
    np.testing.assert_allclose(fast.steer_rad, objects.steer_rad, rtol=0, atol=TOL)


def test_a_delay_estimate_the_predictor_refuses_fails_the_same_way_on_both_engines():
    # rcdob_pid needs d >= b (the curvature delay); a round trip that collapses to 0 drags the
    # estimate below b = 50 steps: the object's own set_delay_steps refuses it, in the kernel too.
    n = 20_000
    runs = [RunSpec(SLC, "rcdob_pid", 0.0, 0.05, known_delay_steps=50, estimate_delay=True)]
    fwd = StepArray(np.zeros((1, n), dtype=np.int64))
    back = StepArray(np.where(np.arange(n) < 2000, 50, 0)[None, :])
    for engine in ("objects", "kernel"):
        with pytest.raises(ConfigError, match="robust CDOB delay must lie in"):
            simulate(runs, engine=engine, settle_s=SETTLE_S, delay_fwd=fwd, delay_back=back)


def test_the_kernel_asks_for_a_new_filter_only_when_the_estimate_moves():
    from hil.sim.kernel import simulate_kernel

    n = 20_000
    trip = np.where(np.arange(n) < 5000, 100, 140)  # one jump of the round trip
    runs = [RunSpec(SLC, c, 0.1, 0.0, estimate_delay=True) for c in ("fsp_pid", "rcdob_pid", "smith")]
    tim: dict = {}
    simulate_kernel(runs, settle_s=SETTLE_S, delay_fwd=StepArray(np.tile(trip, (3, 1))), timings=tim)
    # the midhinge walks from 100 to 140 as the window fills: a few redesigns per predictor, not one per step
    assert 2 <= tim["designs"] <= 2 * 20


def test_the_packed_plant_is_the_matrix_the_plant_steps_with():
    rng = np.random.default_rng(0)
    for lag in (0.0, 0.05):
        plant = DiscretePlant(_SOFT, 12.0, DT, lag)
        x, u, rho, w = rng.normal(size=plant.n_states), 0.01, 0.002, rng.normal(size=3)
        for disturbed in (False, True):
            m = plant.step_matrix(disturbed)
            z = np.concatenate([x, [u, rho], w if disturbed else []])
            np.testing.assert_array_equal(plant.step(x, u, rho, w if disturbed else None), z @ m)
            packed = kernel_pack.pack_plant(plant, disturbed)
            n = plant.n_states
            a = np.array(packed.a).reshape(5, 5)[:n, :n]
            np.testing.assert_array_equal(a, m[:n].T)
            assert packed.n == n and packed.n_w == (3 if disturbed else 0)


def test_the_initial_filters_are_the_objects_rows():
    config = ControllerConfig()
    runs = [RunSpec(SLC, "fsp_pid", d, 0.0) for d in (0.05, 0.08, 0.1)]
    _, (group,) = batch_controllers(runs, config)
    weights, p_bar = group.controller.weights, group.controller.p_bar
    designs = kernel_pack.Designs()
    for row in range(3):
        w, p = designs.design(group.controller, designs.initial_delay(group.controller, row))
        np.testing.assert_array_equal(w, weights[row])
        np.testing.assert_array_equal(p, p_bar[row, : p.size])
        assert not p_bar[row, p.size:].any()  # only the batch's zero padding is left out


@pytest.mark.parametrize("record", ["traces", "metrics"])
def test_recording_less_changes_nothing_else(record):
    runs, fwd, back = fault_batch("cdob_pid")
    kw = dict(settle_s=SETTLE_S, delay_fwd=fwd, delay_back=back)
    full = simulate(runs, engine="kernel", **kw)
    for engine in ("kernel", "objects"):
        less = simulate(runs, engine=engine, record=record, **kw)
        assert less.states is None and (less.e_y_m is None) == (record == "metrics")
        if engine == "kernel":
            assert less.metrics == full.metrics  # the same C loop: bit for bit
            if record == "traces":
                np.testing.assert_array_equal(less.e_y_m, full.e_y_m)
                np.testing.assert_array_equal(less.steer_rad, full.steer_rad)
    with pytest.raises(SimulationError, match="record"):
        simulate(runs[:1], record="everything")


def test_kernel_equals_the_objects_with_the_constant_delays_of_the_run_specs():
    p = get_path("double_lane_change")
    runs = [RunSpec(p, c, f, b) for c in CONTROLLER_NAMES for f, b in [(0.0, 0.0), (0.01, 0.0), (0.0, 0.01)]]
    runs.append(RunSpec(p, "cdob_pid", 0.1, 0.0, speed_mps=15.0))
    objects = simulate(runs, engine="objects")
    assert_same(simulate(runs, engine="kernel"), objects, feedback_terms(runs, objects, ControllerConfig()))


def test_past_the_delay_margin_the_kernel_agrees_as_long_as_the_objects_agree_with_themselves():
    """PID alone at 50 ms is past its 19.7 ms margin: rounding differences grow until the rate
    limit's switching decides them. Two object runs that differ only in BLAS's summation order
    (batched vs alone) part after some step k*; up to k* the kernel equals both to 1e-12, and the
    verdict agrees.
    """
    spec = RunSpec(SLC, "pid", 0.05, 0.0)
    batched = simulate([spec, RunSpec(SLC, "pid", 0.0, 0.0)], engine="objects")
    alone = simulate([spec], engine="objects")
    fast = simulate([spec], engine="kernel")
    apart = np.abs(batched.e_y_m[0] - alone.e_y_m[0]) > TOL
    k_star = int(np.argmax(apart)) if apart.any() else alone.e_y_m.shape[1]
    assert k_star > 1000  # the first second at least is deterministic
    for ref in (batched, alone):
        np.testing.assert_allclose(fast.e_y_m[0, :k_star], ref.e_y_m[0, :k_star], rtol=0, atol=TOL)
    assert fast.metrics[0].stable is alone.metrics[0].stable is False


def test_engine_kernel_refuses_what_it_cannot_run_and_auto_falls_back():
    runs = [RunSpec(SLC, "pid", 0.01)]
    hook = lambda v: np.asarray(v, dtype=float)  # noqa: E731 - an opaque quantizer function
    with pytest.raises(SimulationError, match="opaque"):
        simulate(runs, engine="kernel", measurement_quantizer=hook)
    assert_same(simulate(runs, measurement_quantizer=hook), simulate(runs, engine="kernel"))
    with pytest.raises(SimulationError, match="engine"):
        simulate(runs, engine="gpu")


def test_a_quantized_run_is_the_rigs_lockstep_anchor_and_auto_steps_the_objects_for_it():
    # The DBC's quantizers make the loop discontinuous: a 1e-15 difference that flips one quantum of
    # DELTA_F (1e-5 rad) can grow, so only the rig's own objects reproduce a lockstep run bit for bit.
    runs = [RunSpec(SLC, "fsp_pid", 0.02, 0.0, estimate_delay=True), RunSpec(SLC, "cdob_pid", 0.1)]
    kw = dict(settle_s=SETTLE_S, measurement_quantizer=DBC_E_Y, command_quantizer=DBC_DELTA_F)
    auto, objects = simulate(runs, **kw), simulate(runs, engine="objects", **kw)
    assert auto.engine == "objects"
    np.testing.assert_array_equal(auto.states, objects.states)
    assert simulate(runs, engine="kernel", **kw).engine == "kernel"  # still there when asked for


def test_a_delay_model_beyond_its_own_max_steps_is_refused():
    bad = StepArray(np.array([[0, 5, 9]]))
    bad_max = type("Bad", (StepArray,), {"max_steps": property(lambda self: 3)})(bad.steps)
    with pytest.raises(SimulationError, match="max_steps"):
        simulate([RunSpec(SLC, "pid")], engine="kernel", delay_fwd=bad_max)


def test_without_the_compiled_kernel_the_simulator_says_so_in_one_line_and_steps_the_objects():
    code = ("import numpy as np; from hil.sim.closed_loop import simulate, RunSpec; from hil.paths import get_path;"
            "r = simulate([RunSpec(get_path('single_lane_change'), 'cdob_pid', 0.1)], settle_s=0.5);"
            "print(repr(float(np.abs(r.e_y_m).max())))")
    env = {**os.environ, "HIL_NO_KERNEL": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    notice = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(notice) == 1 and "kernel unavailable" in notice[0] and "objects" in notice[0], proc.stderr
    ref = simulate([RunSpec(SLC, "cdob_pid", 0.1)], settle_s=0.5, engine="kernel")
    assert float(proc.stdout) == pytest.approx(float(np.abs(ref.e_y_m).max()), rel=0, abs=TOL)


def test_the_kernel_builds_from_source_with_the_system_compiler(tmp_path):
    digest = kernel_lib._source_hash()
    target = tmp_path / "kernel.so"
    assert kernel_lib._build(target, digest) is None
    lib = kernel_lib._open(target, digest)
    assert lib is not None and lib.hil_kernel_abi() == kernel_lib.ABI
    # a binary built from other source is refused
    assert kernel_lib._open(target, "0" * 64) is None


def test_kernel_progress_is_reported_up_to_completion():
    for record in ("states", "metrics"):
        seen = []
        simulate([RunSpec(SLC, "pid", 0.001 * i) for i in range(60)], progress=seen.append, engine="kernel",
                 record=record)
        assert seen[0] == 0.0 and seen[-1] == 1.0 and len(seen) > 3 and seen == sorted(seen)
