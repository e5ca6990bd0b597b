"""Claims about the online delay estimator and how the simulator feeds it."""

from dataclasses import replace

import numpy as np
import pytest

from hil.control.delay_estimator import DelayEstimator, DelayEstimatorSpec
from hil.control.factory import ControllerConfig, make_controller
from hil.control.robust_filter import RobustFilterSpec
from hil.errors import ConfigError
from hil.paths import get_path
from hil.sim.closed_loop import RunSpec, simulate

SPEC = DelayEstimatorSpec(window_steps=400, update_every_steps=50, min_samples=40, max_steps=300, hysteresis_steps=2)


def _feed(est, samples):
    changed = [est.observe(s) for s in samples]
    return changed


def test_a_constant_delay_is_found_exactly_at_the_first_update_with_enough_samples():
    est = DelayEstimator(SPEC, 100)
    changed = _feed(est, [150] * 50)
    assert changed[-1] and not any(changed[:-1]) and int(est.estimate) == 150


def test_no_estimate_before_min_samples():
    est = DelayEstimator(SPEC, 100)
    _feed(est, [-1] * 20 + [150] * 30)  # update at 50 calls with only 30 samples
    assert int(est.estimate) == 100
    _feed(est, [150] * 50)
    assert int(est.estimate) == 150


def test_order_statistics_are_the_inverted_cdf_quartiles():
    rng = np.random.default_rng(2)
    spec = replace(SPEC, hysteresis_steps=0)  # follow every change
    for _ in range(20):
        x = rng.integers(0, 300, size=spec.window_steps)
        est = DelayEstimator(spec, 0)
        _feed(est, x)
        q1, q3 = (int(np.quantile(x, q, method="inverted_cdf")) for q in (0.25, 0.75))
        want = (q1 + q3 + 1) // 2
        assert int(est.estimate) == want


def test_a_delay_switching_between_two_values_is_estimated_at_its_centre():
    est = DelayEstimator(SPEC, 0)
    _feed(est, ([80] * 100 + [120] * 100) * 4)  # a full window holds 200 of each
    assert int(est.estimate) == 100


def test_outliers_below_a_quarter_do_not_move_the_estimate():
    est = DelayEstimator(SPEC, 0)
    _feed(est, [100, 100, 100, 290] * 100)  # 25 % minus nothing: every fourth sample late
    assert int(est.estimate) == 100


def test_samples_beyond_the_bound_are_rejected_and_counted():
    est = DelayEstimator(SPEC, 100)
    _feed(est, [10_000] * 100)
    assert int(est.estimate) == 100 and int(est.rejected) == 100 and int(est.samples) == 0


def test_the_estimate_moves_only_past_the_hysteresis():
    est = DelayEstimator(SPEC, 100)
    _feed(est, [101] * 400)
    assert int(est.estimate) == 100
    _feed(est, [102] * 400)
    assert int(est.estimate) == 102


def test_runs_of_a_batch_are_estimated_independently():
    est = DelayEstimator(SPEC, np.array([100, 100, 100]), batch_shape=(3,))
    _feed(est, [np.array([50, -1, 200])] * 100)
    assert est.estimate.tolist() == [50, 100, 200]


def test_bad_configurations_are_one_line_errors():
    with pytest.raises(ConfigError, match="window_steps"):
        DelayEstimatorSpec(window_steps=0)
    with pytest.raises(ConfigError, match="outside"):
        DelayEstimator(SPEC, 1000)
    for name in ("pid", "cdob", "cdob_pid"):
        with pytest.raises(ConfigError, match="no delay parameter") as info:
            make_controller(name, speed_mps=10.0, estimate_delay=True)
        assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="no delay parameter"):
        RunSpec(get_path("single_lane_change"), "cdob_pid", 0.1, estimate_delay=True)


@pytest.mark.parametrize("name", ["smith", "fsp_pid"])
def test_the_simulator_feeds_the_round_trip_the_plant_would_echo(name):
    """D_k = b + f for constant delays: the estimate equals the true 170 steps after the first
    update (0.1 s, while the path is still straight), so the run equals one told 0.17 s."""
    p = get_path("single_lane_change")
    cfg = ControllerConfig(robust=RobustFilterSpec(time_constant_s=0.15))  # one T_f for both runs
    told = RunSpec(p, name, 0.15, 0.02, known_delay_steps=100, estimate_delay=True)
    known = RunSpec(p, name, 0.15, 0.02, known_delay_steps=170)
    res = simulate([told, known], config=cfg, settle_s=0.5)
    # The estimator switches at step 99; the path's curvature is ~1e-18 /m before 2.5 s, so what
    # the two runs differ by before the switch is rounding-level and decays.
    np.testing.assert_allclose(res.e_y_m[0], res.e_y_m[1], rtol=0, atol=1e-12)
    assert res.metrics[0].max_abs_ey_m > 0.05
