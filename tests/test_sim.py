"""Claims about the offline simulator and the paper's findings it reproduces (Sec. 3.1)."""

import numpy as np
import pytest

from hil.control.factory import ControllerConfig
from hil.control.gains import default_schedule
from hil.control.limits import SteeringLimits
from hil.control.param_space import delay_margin_s
from hil.delay import DelayModel
from hil.errors import ConfigError, SimulationError
from hil.model import PathTrackingModel
from hil.paths import get_path
from hil.sim.closed_loop import RunSpec, simulate
from hil.sim.paper import PAPER_DELAYS_S, PAPER_PATHS, run_paper_matrix, split_delay

DT = 1e-3


@pytest.fixture(scope="module")
def input_matrix():
    """The paper matrix with the delay on the plant input (Fig. 5a)."""
    return run_paper_matrix(delay_at="input")


def _by(matrix, path, controller):
    rows = [r for r in matrix.rows() if r["path"] == path and r["controller"] == controller]
    return sorted(rows, key=lambda r: r["delay_s"])


def test_batched_runs_equal_runs_simulated_alone():
    p = get_path("double_lane_change")
    specs = [RunSpec(p, "cdob_pid", 0.1, 0.0), RunSpec(p, "pid", 0.01, 0.0), RunSpec(p, "smith", 0.05, 0.05)]
    together = simulate(specs)
    for i, s in enumerate(specs):
        alone = simulate([s])
        # Same operations on the same numbers; only BLAS summation order may differ.
        np.testing.assert_allclose(together.e_y_m[i], alone.e_y_m[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("path", PAPER_PATHS)
def test_delay_on_the_measurement_path_only_reproduces_the_delay_free_response(path):
    m = run_paper_matrix(delay_at="output", paths=(path,), controllers=("cdob_pid",))
    base = m.result.e_y_m[0]
    assert m.labels[0][1] == 0.0
    for i, (_, delay) in enumerate(m.labels[1:], start=1):
        # Issue claim: within 1 mm of the delay-free e_y for every delay up to 0.3 s.
        assert np.max(np.abs(m.result.e_y_m[i] - base)) < 1e-3, (path, delay)


@pytest.mark.parametrize("path", PAPER_PATHS)
def test_pid_alone_loses_stability_by_50_ms(input_matrix, path):
    rows = _by(input_matrix, path, "pid")
    assert rows[0]["stable"] and rows[0]["delay_s"] == 0.0
    first_unstable = min(r["delay_s"] for r in rows if not r["stable"])
    assert first_unstable <= 0.05


@pytest.mark.parametrize("path", PAPER_PATHS)
def test_modified_cdob_stays_bounded_and_error_grows_with_input_delay(input_matrix, path):
    rows = _by(input_matrix, path, "cdob_pid")
    assert [r["delay_s"] for r in rows] == list(PAPER_DELAYS_S)
    assert all(r["stable"] for r in rows)
    errors = [r["max_abs_ey_m"] for r in rows]
    # Fig. 13a: "error values increase with increases in time delay".
    assert all(b >= a for a, b in zip(errors, errors[1:])), errors


def test_delay_margin_agrees_with_where_the_simulation_first_diverges():
    """The linear loop (no steering limits) diverges at the delay margin PM / w_c.

    The margin is computed for the continuous loop with the derivative filter;
    the discrete loop adds the zero-order hold's half step of delay, so it
    should diverge at DM - dt/2. The sweep resolves 1 ms and the remaining
    discretization effects (backward-Euler derivative and integral) are below
    one step, so the first divergent delay lies within 1 ms + dt of DM - dt/2.
    """
    model = PathTrackingModel.at_speed(10.0)
    dm = delay_margin_s(model, default_schedule().gains_at(10.0), derivative_filter_rad_s=1000.0).delay_margin_s
    assert 0.01 < dm < 0.05
    step = 0.001
    delays = np.round(np.arange(dm - 0.006, dm + 0.006, step) / DT) * DT
    p = get_path("single_lane_change")
    res = simulate([RunSpec(p, "pid", float(d), 0.0) for d in delays],
                   config=ControllerConfig(limits=SteeringLimits.none()), settle_s=10.0, divergence_bound_m=1e9)
    stable = np.array([m.stable for m in res.metrics])
    assert stable[0] and not stable[-1]
    first = delays[np.argmin(stable)]
    assert np.all(stable[delays < first]) and not np.any(stable[delays >= first])
    assert abs(first - (dm - DT / 2)) <= step + DT


def test_smith_predictor_with_the_delay_known_matches_cdob_on_input_delay(input_matrix):
    p = get_path("single_lane_change")
    res = simulate([RunSpec(p, "smith", 0.1, 0.0), RunSpec(p, "cdob_pid", 0.1, 0.0)])
    # Both make the loop see the delay-free output (exactly for Smith, up to (1 - Q) for the
    # CDOB), so the real plant gets the same commands T late: e_y agrees to a fraction of a mm.
    assert np.max(np.abs(res.e_y_m[0] - res.e_y_m[1])) < 1e-3
    assert res.metrics[0].stable


class _Steps(DelayModel):
    """A user delay model: steps as a function of k."""

    def __init__(self, fn, max_steps):
        self.fn, self._max = fn, max_steps

    def steps_at(self, k):
        return np.array([self.fn(k)])

    @property
    def max_steps(self):
        return self._max


def test_a_user_delay_model_plugs_in_and_equals_the_built_in_constant():
    p = get_path("single_lane_change")
    custom = simulate([RunSpec(p, "cdob_pid")], delay_fwd=_Steps(lambda k: 100, 100))
    builtin = simulate([RunSpec(p, "cdob_pid", 0.1, 0.0)])
    np.testing.assert_array_equal(custom.e_y_m, builtin.e_y_m)


def test_a_growing_input_delay_leaves_an_uncorrected_heading_error():
    """Finding (the paper's future work asks about time-varying delay).

    While the input delay grows, the plant holds command samples longer than the
    ECU sent them, so it integrates more steering than commanded; the modified
    CDOB feeds back only its model at low frequency, so the resulting heading
    error is never corrected and e_y ramps at a constant slope once the delay
    stops changing (here after 5 s; the maneuver ends at 11 s).
    """
    p = get_path("single_lane_change")
    res = simulate([RunSpec(p, "cdob_pid")], delay_fwd=_Steps(lambda k: min(k // 100, 50), 50))
    n = res.n_steps[0]
    e = res.e_y_m[0, :n]
    tail = e[-3000:]
    slope_a = np.polyfit(np.arange(1500) * DT, tail[:1500], 1)[0]
    slope_b = np.polyfit(np.arange(1500) * DT, tail[1500:], 1)[0]
    # A pure ramp has equal slopes in both halves; the loop's transients (Re s <= -2.5 rad/s)
    # have decayed by e^-7 three seconds after the path's end, so 1 % separates ramp from decay.
    assert abs(slope_a) > 1e-3 and slope_b == pytest.approx(slope_a, rel=0.01)
    assert not res.metrics[0].stable


def test_bad_runs_are_refused():
    p = get_path("single_lane_change")
    with pytest.raises(ConfigError):
        RunSpec(p, "pid", -0.1)
    with pytest.raises(ConfigError):
        RunSpec(p, "pid", float("nan"))
    with pytest.raises(ConfigError):
        RunSpec(p, "pid", speed_mps=0.0)
    with pytest.raises(ConfigError):
        RunSpec(p, "nope")
    with pytest.raises(SimulationError):
        simulate([])
    with pytest.raises(ConfigError):
        split_delay(0.1, "sideways")


def test_progress_is_reported_up_to_completion():
    seen = []
    simulate([RunSpec(get_path("single_lane_change"))], progress=seen.append, engine="objects")
    assert seen[0] == 0.0 and seen[-1] == 1.0 and len(seen) > 10 and seen == sorted(seen)
