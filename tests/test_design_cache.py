"""The precomputed default design (hil.control.design_cache) is what the live design computes."""

import numpy as np

from hil.control import design_cache
from hil.control.d_region import DesignSpec
from hil.control.gains import GainSchedule, default_schedule, design_schedule
from hil.control.q_filter import TABLE2, ButterworthSpec, QFilter, discretize_q
from hil.model import TABLE1, VehicleParams


def test_the_cached_gain_schedule_is_the_live_design():
    live = design_schedule(TABLE1, DesignSpec()).to_dict()
    cached = design_cache.GAIN_SCHEDULES[design_cache.schedule_key(TABLE1, DesignSpec())]
    assert cached["speeds_mps"] == live["speeds_mps"] and cached["sigma_scale"] == live["sigma_scale"]
    for k in ("kp", "ki", "kd"):
        # Brent/bisection results to their tolerance; bit-for-bit on the machine that wrote the cache
        np.testing.assert_allclose(cached[k], live[k], rtol=1e-12, atol=0)
    assert default_schedule() == GainSchedule.from_dict(cached)


def test_the_cached_q_filter_is_the_live_discretization():
    b, a = discretize_q(TABLE2, 1e-3)
    cb, ca = design_cache.Q_FILTERS[design_cache.q_filter_key(TABLE2, 1e-3)]
    np.testing.assert_allclose(cb, b, rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(ca, a, rtol=1e-14, atol=1e-17)
    assert sum(cb) == sum(ca) or abs(sum(cb) - sum(ca)) < 1e-15  # unity DC gain kept


def test_any_other_input_is_computed_live():
    other = ButterworthSpec(passband_rad_s=900.0)
    assert design_cache.q_filter_key(other, 1e-3) not in design_cache.Q_FILTERS
    q = QFilter(1e-3, other)
    b, a = discretize_q(other, 1e-3)
    np.testing.assert_array_equal(q.b, b)
    np.testing.assert_array_equal(QFilter(5e-4).b, discretize_q(TABLE2, 5e-4)[0])
    heavy = VehicleParams(mass_kg=2500.0)
    assert design_cache.schedule_key(heavy, DesignSpec()) not in design_cache.GAIN_SCHEDULES
