"""Claims about the filtered Smith predictor, the robust CDOB and their filter design (derivations in the docstrings)."""

import math

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly
from scipy.signal import lfilter

from hil.control.factory import ControllerConfig, make_controller
from hil.control.fsp import FilteredSmithPredictor
from hil.control.pid import PidController
from hil.control.q_filter import QFilter
from hil.control.robust_filter import (
    DeintegratedModel,
    RobustFilterSpec,
    deintegrated_model,
    matching_numerator,
    predictor_polynomials,
    robust_time_constant_s,
)
from hil.delay import DelayLine
from hil.model import TABLE1, DiscretePlant, PathTrackingModel

DT = 1e-3
V = 10.0
EPS = np.finfo(float).eps
MODEL = PathTrackingModel.at_speed(V).discretize(DT)


def _loop(controller, *, steps, fwd=0, back=0, rho=None, w=None, plant=None):
    """Step ``controller`` against the plant with integer step delays; ``w``: (steps, 3) disturbances."""
    plant = plant or DiscretePlant(TABLE1, V, DT)
    x = np.zeros(plant.n_states)
    fl, bl = DelayLine((), fwd), DelayLine((), back)
    rho = np.zeros(steps) if rho is None else rho
    ys, us, fb = [], [], []
    for k in range(steps):
        y = bl.push_and_read(x[3], back)
        u = float(controller.update(y, rho[k]))
        fb.append(float(controller.y_feedback))
        x = plant.step(x, fl.push_and_read(u, fwd), rho[k], None if w is None else w[k])
        ys.append(x[3])
        us.append(u)
    return np.array(ys), np.array(us), np.array(fb)


def _lane_change_rho(steps, start_s=0.5):
    t = np.arange(steps) * DT - start_s
    return np.where((t > 0) & (t < 2.5), 0.01 * np.sin(2 * np.pi / 2.5 * t), 0.0)


def _k0():
    """``lim s^2 G_n(s)`` (m/s^2 per rad): the double integrator's gain."""
    num, den = PathTrackingModel.at_speed(V).transfer_function()
    return num[-1] / den[-3]


# -- design -------------------------------------------------------------------------------------


@pytest.mark.parametrize("delay", [0, 1, 37, 100, 150])
@pytest.mark.parametrize("order", [3, 4])
@pytest.mark.parametrize("target", ["one", "q"])
def test_the_matched_numerator_gives_1_minus_f_zd_a_triple_zero_at_1(delay, order, target):
    q = QFilter(DT)
    n_t = np.ones(1) if target == "one" else np.asarray(q.b)
    d_f = npoly.polypow([1.0, -math.exp(-DT / 0.1)], order)
    base = npoly.polymul(n_t, d_f)
    p = npoly.polysub(base, np.concatenate([np.zeros(delay), matching_numerator(base, delay)]))
    for k in range(4):
        deriv = npoly.polyder(p, k) if k else p
        # Rounding of the k-th derivative's value: a few ulps of sum |c_i| i^k.
        scale = np.sum(np.abs(p) * np.arange(p.size, dtype=float) ** k)
        if k < 3:
            assert abs(npoly.polyval(1.0, deriv)) <= 64 * EPS * scale, k
        else:  # exactly three: the third derivative does not vanish
            assert abs(npoly.polyval(1.0, deriv)) > 1e6 * EPS * scale


@pytest.mark.parametrize("delay", [0, 100, 150])
def test_lag_weights_are_the_numerator_over_the_lag_gain(delay):
    des = predictor_polynomials(delay, 0.15, 3, DT)
    rebuilt = np.zeros(3)
    for j, t in enumerate(des.weights):
        rebuilt[: j + 1] += t * npoly.polypow([1.0, -1.0], j)
    # The direct-form N is the inexact one: its Taylor coefficients sum D_f's alternating
    # coefficients (|D_f| summed = (1 + alpha)^3 ~ 8) times the delay's binomials C(d + j - 1, j).
    scale = (1 + des.alpha) ** 3 * sum(math.comb(delay + j - 1, j) if delay else float(j == 0) for j in range(3))
    np.testing.assert_allclose(rebuilt * (1 - des.alpha) ** 3, des.n, rtol=0, atol=64 * EPS * scale)
    assert des.weights[0] == pytest.approx(1.0, abs=1e-12)  # F(1) = 1


def test_the_deintegrated_model_is_the_second_difference_of_the_nominal_model():
    u = np.random.default_rng(1).normal(scale=0.01, size=3000)
    x, e_y = np.zeros(4), []
    for v in u:
        e_y.append(x[3])
        x = MODEL.step(x, v, 0.0)
    e_y = np.array(e_y)
    ref = e_y.copy()
    ref[1:] -= 2 * e_y[:-1]
    ref[2:] += e_y[:-2]
    dm = DeintegratedModel(MODEL)
    g = []
    for v in u:
        g.append(float(dm.output()))
        dm.push(v)
    # The reference differences e_y, which the double integrator makes ~1e4 times larger than g.
    np.testing.assert_allclose(g, ref, rtol=0, atol=16 * EPS * np.max(np.abs(e_y)))
    # The transfer-function form n / a of the rule agrees, with its own 6e4 cancellation.
    num, den = deintegrated_model(MODEL)
    np.testing.assert_allclose(lfilter(num, den, u), g, rtol=0, atol=1e6 * EPS * np.max(np.abs(g)))


@pytest.mark.parametrize("name", ["fsp_pid", "rcdob_pid"])
def test_the_predictors_refuse_a_speed_above_the_critical_one(name):
    """Above V_crit = 14.97 m/s the single-track block is unstable: no stable de-integrated model."""
    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match="critical speed") as info:
        make_controller(name, speed_mps=16.0, known_delay_steps=100)
    assert "\n" not in str(info.value)
    make_controller(name, speed_mps=14.0, known_delay_steps=100)


def test_the_time_constant_rule_grows_with_the_delay_uncertainty_and_the_delay():
    pid = make_controller("pid", speed_mps=V)
    tf = {(k, d): robust_time_constant_s(pid=pid, model=MODEL, delay_steps=d, spec=RobustFilterSpec(delay_uncertainty=k))
          for k in (0.2, 0.5) for d in (50, 100)}
    assert tf[0.2, 100] < tf[0.5, 100] and tf[0.2, 50] < tf[0.2, 100]
    given = robust_time_constant_s(pid=pid, model=MODEL, delay_steps=100, spec=RobustFilterSpec(time_constant_s=0.3))
    assert given == 0.3


@pytest.mark.parametrize("true_delay", [50, 150])
def test_the_rule_keeps_the_linear_loop_stable_for_the_delay_error_it_was_designed_for(true_delay):
    """Small gain (R5): designed for +-50 % of 100 steps, the loop without steering limits is stable at 50 and 150."""
    from hil.control.limits import SteeringLimits

    cfg = ControllerConfig(limits=SteeringLimits.none())
    c = make_controller("fsp_pid", speed_mps=V, config=cfg, known_delay_steps=100)
    steps = 15000
    y, _, _ = _loop(c, steps=steps, fwd=true_delay, rho=_lane_change_rho(steps))
    # Decaying at the end: the last second's envelope a small fraction of the peak (the slowest
    # poles of a stable loop here are ~1 rad/s, so 10 s after the maneuver it is < e^-10).
    assert np.max(np.abs(y[-1000:])) < 1e-3 * np.max(np.abs(y))


# -- filtered Smith predictor -------------------------------------------------------------------


def _reference_f(des, order, x):
    """``F x`` with ``F = N / D_f`` via unity-gain lags and differences in extended precision (scipy, numpy)."""
    ld = np.longdouble
    a = ld(des.alpha)
    s = [np.asarray(x, dtype=ld)]
    for _ in range(order):
        s.append(lfilter(np.array([1 - a]), np.array([1, -a]), s[-1]))
    sm = s[-1]
    d1 = np.diff(sm, prepend=ld(0))
    d2 = np.diff(d1, prepend=ld(0))
    t0, t1, t2 = (ld(v) for v in des.weights)
    return (t0 * sm + t1 * d1 + t2 * d2).astype(float)


def test_fsp_feeds_back_the_delay_free_output_plus_the_filtered_disturbance():
    """(F1) with G = G_n and Y = z^-d G_n U + G_rho rho: Y_fb = G_n U + F_r G_rho rho, exactly."""
    steps, d = 6000, 100
    rho = _lane_change_rho(steps)
    c = make_controller("fsp_pid", speed_mps=V, known_delay_steps=d)
    _, u, fb = _loop(c, steps=steps, fwd=d, rho=rho)
    x_u, x_rho, y_n, y_rho = np.zeros(4), np.zeros(4), [], []
    for k in range(steps):
        y_n.append(x_u[3])
        y_rho.append(x_rho[3])
        x_u, x_rho = MODEL.step(x_u, u[k], 0.0), MODEL.step(x_rho, 0.0, rho[k])
    des = predictor_polynomials(d, c.time_constant_s, c.spec.order, DT)
    y_n = np.array(y_n)
    ref = y_n + _reference_f(des, c.spec.order, np.array(y_rho))
    # Both sides carry the open-loop curvature response (metres) and cancel it. The reference's
    # rounding: ulps of it times the weights' gain on the differences (T_2 (1 - alpha)^2 ~ 5).
    # The FSP's: S U sums p_bar (~1/(1 - alpha)^3 ~ 6e6) times the de-integrated response
    # (~ the second difference of G_n U), terms ~1e3 times the result.
    ddy = np.max(np.abs(np.diff(y_n, 2)))
    bound = 1e3 * EPS * np.max(np.abs(y_rho)) + 16 * EPS * np.sum(np.abs(des.p_bar)) * ddy
    assert np.max(np.abs(fb - ref)) <= bound, (np.max(np.abs(fb - ref)), bound)


def test_fsp_rejects_a_constant_steering_bias_where_the_smith_predictor_drifts():
    """S(1) = 0 gives Y_ss = 0; the Smith predictor's S = G_n (1 - z^-d) keeps one integrator.

    Near z = 1, S ~ K0 dt^2 d / (z - 1) and u_ss = -q, so Y_fb -> 0 needs Y to ramp by
    K0 dt^2 d q per step: a slope of K0 T q (m/s) with T = d dt.
    """
    steps, d, q = 15000, 100, 0.02
    w = np.zeros((steps, 3))
    w[:, 0] = q
    y, _, _ = _loop(make_controller("fsp_pid", speed_mps=V, known_delay_steps=d), steps=steps, fwd=d, w=w)
    # Poles of the disturbance response: the PID loop's (Re s <= -2.5 rad/s) and F_r's (1/T_f);
    # 13 s after the peak the residual is below e^-30 of it.
    assert abs(y[-1]) < 1e-9 * np.max(np.abs(y))
    y_s, _, _ = _loop(make_controller("smith", speed_mps=V, known_delay_steps=d), steps=steps, fwd=d, w=w)
    slope = np.polyfit(np.arange(1000) * DT, y_s[-1000:], 1)[0]
    assert slope == pytest.approx(_k0() * d * DT * q, rel=0.01)


@pytest.mark.parametrize("column, value", [(1, 500.0), (2, 2000.0)])
def test_fsp_rejects_a_constant_yaw_moment_and_lateral_force(column, value):
    """Any constant disturbance the plant can hold with a constant steering angle: Y_ss = -S(1) u_ss / F_r(1) = 0."""
    steps, d = 12000, 100
    w = np.zeros((steps, 3))
    w[1000:, column] = value
    y, _, _ = _loop(make_controller("fsp_pid", speed_mps=V, known_delay_steps=d), steps=steps, fwd=d, w=w)
    assert np.max(np.abs(y)) > 1e-3 and abs(y[-1]) < 1e-9 * np.max(np.abs(y))


def test_a_new_delay_is_seamless_the_filter_is_as_if_designed_for_it_from_the_start():
    """With the PID's gains at zero, Y_fb = F_r Y: after set_delay_steps it equals an FSP built for that delay."""
    def fsp(d):
        pid = PidController(kp=0.0, ki=0.0, kd=0.0, dt_s=DT)
        return FilteredSmithPredictor(feedback=pid, model=MODEL, delay_steps=d,
                                      spec=RobustFilterSpec(time_constant_s=0.12), max_delay_steps=200)

    y = np.random.default_rng(4).normal(scale=0.01, size=600)
    switched, fresh = fsp(100), fsp(150)
    out_s, out_f = [], []
    for k, v in enumerate(y):
        if k == 300:
            switched.set_delay_steps(150)
        switched.update(v, 0.0)
        fresh.update(v, 0.0)
        out_s.append(float(switched.y_feedback))
        out_f.append(float(fresh.y_feedback))
    assert out_s[:300] != out_f[:300]
    assert out_s[300:] == out_f[300:]  # the same operations on the same numbers


# -- robust modified CDOB -----------------------------------------------------------------------


@pytest.mark.parametrize("fwd, back", [(100, 0), (0, 100), (50, 50)])
def test_the_robust_cdob_reduces_to_the_modified_cdob_when_the_plant_is_the_model(fwd, back):
    """(C1): E = Y - Ym = 0 identically, so the feedback and the commands are the modified CDOB's."""
    steps = 6000
    rho = _lane_change_rho(steps)
    y0, u0, fb0 = _loop(make_controller("cdob_pid", speed_mps=V), steps=steps, fwd=fwd, back=back, rho=rho)
    r = make_controller("rcdob_pid", speed_mps=V, known_delay_steps=fwd + back, curvature_delay_steps=back)
    y1, u1, fb1 = _loop(r, steps=steps, fwd=fwd, back=back, rho=rho)
    # Rounding of the largest intermediate, the curvature models' open-loop response |G_rho rho|
    # (metres), a few hundred ulps of it in Y_fb; the PID's derivative gain k_d / (tau + dt) ~ 100
    # carries that into u, and the plant integrates u into e_y.
    x, g_rho = np.zeros(4), []
    for k in range(steps):
        g_rho.append(abs(x[3]))
        x = MODEL.step(x, 0.0, rho[k])
    bound_fb = 1e3 * EPS * max(g_rho)
    assert np.max(np.abs(fb1 - fb0)) <= bound_fb
    assert np.max(np.abs(u1 - u0)) <= 100 * bound_fb
    assert np.max(np.abs(y1 - y0)) <= 100 * bound_fb


def test_the_modified_cdob_leaves_a_steering_bias_to_the_open_loop_plant():
    """Where the paper's method breaks: Y_fb = Q Yh + (1 - Q) Y is the model's output below 1000 rad/s,
    so a bias q is not rejected; e_y is the plant's open-loop response, q (K0 t^2 / 2 + K1 t + ...),
    with G_n(s) = K0 / s^2 + K1 / s + ... (259.9 m after 20 s; the matrix measures 259.8 m)."""
    num, den = PathTrackingModel.at_speed(V).transfer_function()
    k0 = num[-1] / den[-3]
    k1 = (num[-2] * den[-3] - num[-1] * den[-4]) / den[-3] ** 2
    steps, q = 10000, 0.02
    w = np.zeros((steps, 3))
    w[:, 0] = q
    y, _, _ = _loop(make_controller("cdob_pid", speed_mps=V), steps=steps, fwd=100, w=w)
    t = steps * DT
    # The neglected terms: the constant of the expansion and the feedback through 1 - Q (~1e-3 s
    # of group delay), both O(1/t) relative to the leading terms here.
    assert y[-1] == pytest.approx(q * (k0 * t**2 / 2 + k1 * t), rel=1e-2)


def test_the_robust_cdob_rejects_a_steering_bias_the_modified_cdob_never_sees():
    steps, d = 15000, 100
    w = np.zeros((steps, 3))
    w[:, 0] = 0.02
    y_m, _, _ = _loop(make_controller("cdob_pid", speed_mps=V), steps=steps, fwd=d, w=w)
    y_r, _, _ = _loop(make_controller("rcdob_pid", speed_mps=V, known_delay_steps=d), steps=steps, fwd=d, w=w)
    # The modified CDOB's loop is closed around its model: the bias integrates twice into e_y.
    assert abs(y_m[-1]) > 10.0
    assert abs(y_r[-1]) < 1e-9 * np.max(np.abs(y_r))


# -- batches and resets -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["fsp_pid", "rcdob_pid"])
def test_batched_predictors_with_different_delays_equal_individual_ones(name):
    rng = np.random.default_rng(3)
    e = rng.normal(scale=0.01, size=(400, 3))
    rho = rng.normal(scale=0.01, size=(400, 3))
    delays = np.array([60, 100, 140])
    cfg = ControllerConfig(robust=RobustFilterSpec(time_constant_s=0.15))
    batch = make_controller(name, speed_mps=V, config=cfg, known_delay_steps=delays, batch_shape=(3,))
    out = np.array([batch.update(e[k], rho[k]) for k in range(400)])
    for j in range(3):
        one = make_controller(name, speed_mps=V, config=cfg, known_delay_steps=int(delays[j]))
        single = [float(one.update(e[k, j], rho[k, j])) for k in range(400)]
        # Batched numerators are summed by einsum, single ones by matmul: rounding only, of the
        # FIR's terms (~1e3 times the feedback, ~|e|), through the PID's derivative gain (~100).
        np.testing.assert_allclose(out[:, j], single, rtol=0, atol=1e5 * EPS * np.max(np.abs(e)))


@pytest.mark.parametrize("name", ["smith", "fsp_pid", "rcdob_pid"])
def test_reset_restores_the_initial_behaviour_and_the_configured_delay(name):
    c = make_controller(name, speed_mps=V, known_delay_steps=100, estimate_delay=True)

    def run():
        out = []
        for k in range(300):
            c.observe_loop_delay(140)
            out.append(float(c.update(0.001 * math.sin(0.01 * k), 0.001)))
        return out, int(c.delay_steps.max())

    first, est = run()
    assert est == 140
    c.reset()
    assert int(c.delay_steps.max()) == 100
    assert run() == (first, est)
