"""The compiled kernel is the controller objects: same traces to 1e-12, every controller, path, delay model, quantizer.

One source of truth: :mod:`hil.sim.kernel` reads every coefficient from the
objects :func:`hil.control.factory.make_controller` builds and repeats their
arithmetic in their order, so the only freedom left is the order inside numpy's
small matmuls (OpenBLAS's FMA chains against the kernel's plain sums), a few
ulp per step, which a loop that does not amplify rounding keeps below ~1e-14 m.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from hil.control.factory import CONTROLLER_NAMES
from hil.delay import DelayModel
from hil.errors import SimulationError
from hil.paths import get_path
from hil.rig.lockstep import dbc_quantizer
from hil.sim import kernel_lib, kernel_pack
from hil.sim.closed_loop import RunSpec, simulate
from hil.sim.paper import PAPER_PATHS

DT = 1e-3
TOL = 1e-12
SETTLE_S = 1.0
#: A delay (s) inside every controller's stable range: PID alone keeps its 19.7 ms margin (docs/design.md).
DELAY_S = {"pid": 0.01}
DEFAULT_DELAY_S = 0.1
#: Range of the time-varying delays (steps): a Smith predictor told the first value stays well damped.
VARYING_STEPS = 10
#: Controllers the kernel does not step yet (they run on the objects): issue 8's, to be added
#: to hil/sim/kernel_pack.py and _kernel.c by the kernel's owners.
PENDING_KERNEL_STEPS = {"fsp_pid", "rcdob_pid"}
#: The controllers the kernel steps.
KERNEL_CONTROLLERS = tuple(n for n in CONTROLLER_NAMES if n not in PENDING_KERNEL_STEPS)

class StepArray(DelayModel):
    """Per-step delays given by hand: ``steps[i, k]`` for run ``i`` at step ``k`` (held after the end)."""

    def __init__(self, steps: np.ndarray) -> None:
        self.steps = np.asarray(steps, dtype=np.int64)

    def steps_at(self, k: int) -> np.ndarray:
        return self.steps[:, min(k, self.steps.shape[1] - 1)]

    @property
    def max_steps(self) -> int:
        return int(self.steps.max())


def varying_steps(rng, n: int, top: int) -> np.ndarray:
    """A delay that jumps to a new whole number of steps in ``0..top`` every 10-200 steps (both ways)."""
    out = np.empty(n, dtype=np.int64)
    k = 0
    while k < n:
        run = int(rng.integers(10, 200))
        out[k:k + run] = rng.integers(0, top + 1)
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


DBC_E_Y = dbc_quantizer("TRACKING_STATE", "E_Y")
DBC_DELTA_F = dbc_quantizer("STEERING_CMD", "DELTA_F")


def tolerance_m(metrics, n_steps: int, peak: float) -> float:
    """1e-12 for a run the loop keeps (it damps rounding); for a run it does not keep (a drift, a ramp),
    rounding is integrated instead of damped: at most a few ulp of the peak per step, over every step."""
    return TOL if metrics.stable else max(TOL, n_steps * 4 * np.finfo(float).eps * peak)


def assert_same(fast, objects):
    assert fast.states.shape == objects.states.shape
    np.testing.assert_array_equal(fast.n_steps, objects.n_steps)
    for i, m in enumerate(objects.metrics):
        peak = float(np.abs(objects.states[i]).max()) + float(np.abs(objects.steer_rad[i]).max())
        tol = tolerance_m(m, objects.states.shape[1], peak)
        spec = objects.runs[i]
        what = f"run {i}: {spec.path.name} {spec.controller} {spec.delay_fwd_s}/{spec.delay_back_s} s, tol {tol:.2g}"
        np.testing.assert_allclose(fast.states[i], objects.states[i], rtol=0, atol=tol, err_msg=what)
        np.testing.assert_allclose(fast.steer_rad[i], objects.steer_rad[i], rtol=0, atol=tol, err_msg=what)
        assert fast.metrics[i].stable == m.stable, what
        assert fast.metrics[i].max_abs_ey_m == pytest.approx(m.max_abs_ey_m, rel=0, abs=tol), what


def test_every_controller_the_factory_knows_has_a_kernel_step():
    # A controller added to the factory without its kernel step makes `hil sim` fall back to the
    # (50x slower) objects; this is the reminder to add it (hil/sim/kernel_pack.py, _kernel.c).
    assert set(KERNEL_CONTROLLERS) <= set(kernel_pack.PACKERS)
    assert not PENDING_KERNEL_STEPS & set(kernel_pack.PACKERS)  # added: drop it from the pending set


@pytest.mark.parametrize("quantized", [False, True], ids=["exact", "dbc-quantized"])
@pytest.mark.parametrize("controller", KERNEL_CONTROLLERS)
def test_kernel_equals_the_objects(controller, quantized):
    runs, fwd, back = batch(controller)
    kw = dict(settle_s=SETTLE_S, delay_fwd=fwd, delay_back=back)
    if quantized:
        kw.update(measurement_quantizer=DBC_E_Y, command_quantizer=DBC_DELTA_F)
    objects = simulate(runs, engine="objects", **kw)
    fast = simulate(runs, engine="kernel", **kw)
    assert_same(fast, objects)
    assert np.abs(objects.e_y_m).max() > 1e-3  # the maneuvers were tracked


def test_kernel_equals_the_objects_with_the_constant_delays_of_the_run_specs():
    p = get_path("double_lane_change")
    runs = [RunSpec(p, c, f, b) for c in KERNEL_CONTROLLERS for f, b in [(0.0, 0.0), (0.01, 0.0), (0.0, 0.01)]]
    runs.append(RunSpec(p, "cdob_pid", 0.1, 0.0, speed_mps=15.0))
    assert_same(simulate(runs, engine="kernel"), simulate(runs, engine="objects"))


def test_past_the_delay_margin_the_kernel_agrees_as_long_as_the_objects_agree_with_themselves():
    """PID alone at 50 ms is past its 19.7 ms margin: rounding differences grow until the rate
    limit's switching decides them. Two object runs that differ only in BLAS's summation order
    (batched vs alone) part after some step k*; up to k* the kernel equals both to 1e-12, and the
    verdict agrees.
    """
    p = get_path("single_lane_change")
    spec = RunSpec(p, "pid", 0.05, 0.0)
    batched = simulate([spec, RunSpec(p, "pid", 0.0, 0.0)], engine="objects")
    alone = simulate([spec], engine="objects")
    fast = simulate([spec], engine="kernel")
    apart = np.abs(batched.e_y_m[0] - alone.e_y_m[0]) > TOL
    k_star = int(np.argmax(apart)) if apart.any() else alone.e_y_m.shape[1]
    assert k_star > 1000  # the first second at least is deterministic
    for ref in (batched, alone):
        np.testing.assert_allclose(fast.e_y_m[0, :k_star], ref.e_y_m[0, :k_star], rtol=0, atol=TOL)
    assert fast.metrics[0].stable is alone.metrics[0].stable is False


def test_engine_kernel_refuses_what_it_cannot_run_and_auto_falls_back():
    p = get_path("single_lane_change")
    runs = [RunSpec(p, "pid", 0.01)]
    hook = lambda v: np.asarray(v, dtype=float)  # noqa: E731 - an opaque quantizer function
    with pytest.raises(SimulationError, match="opaque"):
        simulate(runs, engine="kernel", measurement_quantizer=hook)
    assert_same(simulate(runs, measurement_quantizer=hook), simulate(runs, engine="kernel"))
    with pytest.raises(SimulationError, match="engine"):
        simulate(runs, engine="gpu")


def test_a_delay_model_beyond_its_own_max_steps_is_refused():
    p = get_path("single_lane_change")
    bad = StepArray(np.array([[0, 5, 9]]))
    bad_max = type("Bad", (StepArray,), {"max_steps": property(lambda self: 3)})(bad.steps)
    with pytest.raises(SimulationError, match="max_steps"):
        simulate([RunSpec(p, "pid")], engine="kernel", delay_fwd=bad_max)


def test_without_the_compiled_kernel_the_simulator_says_so_in_one_line_and_steps_the_objects():
    code = ("import numpy as np; from hil.sim.closed_loop import simulate, RunSpec; from hil.paths import get_path;"
            "r = simulate([RunSpec(get_path('single_lane_change'), 'cdob_pid', 0.1)], settle_s=0.5);"
            "print(repr(float(np.abs(r.e_y_m).max())))")
    env = {**os.environ, "HIL_NO_KERNEL": "1"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    notice = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(notice) == 1 and "kernel unavailable" in notice[0] and "objects" in notice[0], proc.stderr
    ref = simulate([RunSpec(get_path("single_lane_change"), "cdob_pid", 0.1)], settle_s=0.5, engine="kernel")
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
    seen = []
    p = get_path("single_lane_change")
    simulate([RunSpec(p, "pid", 0.001 * i) for i in range(60)], progress=seen.append, engine="kernel")
    assert seen[0] == 0.0 and seen[-1] == 1.0 and len(seen) > 10 and seen == sorted(seen)
