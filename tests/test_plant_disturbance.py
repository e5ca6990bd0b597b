"""Claims about the plant that is not the model (PlantSpec, DiscretePlant) and the unknown disturbances."""

import math
from dataclasses import replace

import numpy as np
import pytest

from hil.disturbance import (
    STANDARD_GRAVITY_M_S2,
    Constant,
    Disturbance,
    Sine,
    Step,
    Trace,
    load_trace,
    profile_from_table,
)
from hil.errors import ConfigError, ModelError
from hil.model import TABLE1, ActuatorSpec, DiscretePlant, PathTrackingModel, PlantSpec, SensorSpec, VehicleParams
from hil.paths import get_path
from hil.sim.closed_loop import RunSpec, simulate

DT = 1e-3
EPS = np.finfo(float).eps
SLC = get_path("single_lane_change")


# -- the plant's model ----------------------------------------------------------------------------


def test_a_front_tyre_force_is_a_lateral_force_at_the_cg_plus_its_moment():
    """The b_fy column: C_f delta at the front axle = F_y = C_f delta at the CG + M_z = l_f C_f delta."""
    m = PathTrackingModel.at_speed(10.0)
    np.testing.assert_allclose(m.b_u, TABLE1.c_f_n_per_rad * (m.b_fy + TABLE1.l_f_m * m.b_mz), rtol=1e-15)


def test_the_actuator_lag_is_exact_under_the_zoh():
    """A held command u through tau x' = u - x: x[k] = u (1 - e^(-k dt / tau)) at the steps, exactly."""
    tau = 0.05
    plant = DiscretePlant(TABLE1, 10.0, DT, lag_s=tau)
    x = np.zeros(5)
    applied = []
    for _ in range(300):
        x = plant.step(x, 0.1, 0.0)
        applied.append(x[4])
    k = np.arange(1, 301)
    np.testing.assert_allclose(applied, 0.1 * -np.expm1(-k * DT / tau), rtol=0, atol=16 * EPS * 0.1)


def test_a_vanishing_lag_approaches_the_plant_without_one():
    """The lag delays the steering by about tau; e_y changes by O(tau) of its own size."""
    runs = [RunSpec(SLC, "cdob_pid", 0.1), RunSpec(SLC, "cdob_pid", 0.1, plant=PlantSpec(actuator=ActuatorSpec(1e-5)))]
    res = simulate(runs, settle_s=0.5)
    diff = np.max(np.abs(res.e_y_m[0] - res.e_y_m[1]))
    assert 0 < diff < 1e-2 * res.metrics[0].max_abs_ey_m


def test_a_plant_equal_to_the_nominal_model_changes_nothing():
    base = simulate([RunSpec(SLC, "cdob_pid", 0.1)], settle_s=0.5, engine="objects")
    for engine in ("objects", "kernel"):  # bit for bit on either engine (the kernel: tests/test_kernel.py)
        ref = base if engine == "objects" else simulate([RunSpec(SLC, "cdob_pid", 0.1)], settle_s=0.5, engine=engine)
        same = simulate([RunSpec(SLC, "cdob_pid", 0.1, plant=PlantSpec(params=TABLE1, speed_mps=10.0))],
                        settle_s=0.5, engine=engine)
        np.testing.assert_array_equal(ref.e_y_m, same.e_y_m)


def test_the_run_lasts_the_path_at_the_plants_speed():
    res = simulate([RunSpec(SLC, "pid", plant=PlantSpec(speed_mps=8.0))], settle_s=1.0)
    assert res.n_steps[0] == math.ceil(round((SLC.length_m / 8.0 + 1.0) / DT, 6))


def test_a_softer_plant_than_the_model_changes_the_run():
    soft = replace(TABLE1, c_f_n_per_rad=0.8 * TABLE1.c_f_n_per_rad, c_r_n_per_rad=0.8 * TABLE1.c_r_n_per_rad)
    res = simulate([RunSpec(SLC, "fsp_pid", 0.1), RunSpec(SLC, "fsp_pid", 0.1, plant=PlantSpec(params=soft))],
                   settle_s=0.5)
    assert np.max(np.abs(res.e_y_m[0] - res.e_y_m[1])) > 1e-3


@pytest.mark.parametrize("make", [
    lambda: VehicleParams(i_z_kg_m2=-3728.0),
    lambda: PlantSpec(speed_mps=-1.0),
    lambda: ActuatorSpec(lag_s=-0.01),
    lambda: ActuatorSpec(lag_s=math.nan),
    lambda: SensorSpec(e_y_noise_std_m=-1e-3),
    lambda: SensorSpec(seed=-1),
    lambda: SensorSpec(seed=1.5),
])
def test_impossible_plants_are_one_line_model_errors(make):
    with pytest.raises(ModelError) as info:
        make()
    assert "\n" not in str(info.value)


def test_sensor_noise_is_reproducible_per_seed_and_reaches_the_controller_only():
    noisy = lambda seed: RunSpec(SLC, "fsp_pid", 0.1, plant=PlantSpec(sensor=SensorSpec(1e-3, seed)))  # noqa: E731
    res = simulate([noisy(1), noisy(1), noisy(2), RunSpec(SLC, "fsp_pid", 0.1)], settle_s=0.5)
    np.testing.assert_array_equal(res.e_y_m[0], res.e_y_m[1])
    assert not np.array_equal(res.e_y_m[0], res.e_y_m[2])
    # The recorded e_y is the plant's state: no 1 mm white noise on it, only its filtered effect.
    step_noise = np.std(np.diff(res.e_y_m[0] - res.e_y_m[3]))
    assert step_noise < 1e-2 * 1e-3


# -- disturbances ------------------------------------------------------------------------------


def test_profiles_are_evaluated_at_the_step_times():
    t = np.array([0.0, 0.5, 1.0, 1.5])
    assert Constant(2.0).values_at(t).tolist() == [2.0] * 4
    assert Step(1.0, 5.0, before=1.0).values_at(t).tolist() == [1.0, 1.0, 5.0, 5.0]
    np.testing.assert_allclose(Sine(2.0, 0.5, start_s=0.5).values_at(t), [0.0, 0.0, 2.0, 0.0], atol=1e-15)
    tr = Trace((0.0, 1.0), (0.0, 10.0))
    assert tr.values_at(np.array([-1.0, 0.25, 2.0])).tolist() == [0.0, 2.5, 10.0]
    assert replace(tr, interpolation="hold").values_at(np.array([0.25, 0.99, 1.0])).tolist() == [0.0, 0.0, 10.0]


def test_a_steering_offset_disturbance_is_an_offset_of_the_applied_angle():
    plant = DiscretePlant(TABLE1, 10.0, DT)
    x = np.random.default_rng(0).normal(size=(4, 4))
    a = plant.step(x, np.full(4, 0.01) + 0.02, 0.003)
    b = plant.step(x, np.full(4, 0.01), 0.003, np.tile([0.02, 0.0, 0.0], (4, 1)))
    np.testing.assert_allclose(a, b, rtol=0, atol=4 * EPS * np.max(np.abs(a)))


def test_a_bank_angle_is_the_lateral_force_of_gravity():
    phi = 0.03
    bank = Disturbance(bank_angle_rad=Constant(phi))
    force = Disturbance(lateral_force_n=Constant(TABLE1.mass_kg * STANDARD_GRAVITY_M_S2 * math.sin(phi)))
    res = simulate([RunSpec(SLC, "fsp_pid", 0.1, disturbance=bank), RunSpec(SLC, "fsp_pid", 0.1, disturbance=force)],
                   settle_s=5.0)
    np.testing.assert_array_equal(res.e_y_m[0], res.e_y_m[1])
    # 5 s after the maneuver (loop poles Re s <= -2.5 rad/s, F_r's at -1/T_f: transients below
    # e^-12) the controller holds the steering that balances the force with
    # r = 0: a11 beta + b1 u + F / (M V) = 0, a21 beta + b2 u = 0 (Eq. 1).
    m = PathTrackingModel.at_speed(10.0)
    f = TABLE1.mass_kg * STANDARD_GRAVITY_M_S2 * math.sin(phi)
    beta, u_ss = np.linalg.solve(np.array([[m.a[0, 0], m.b_u[0]], [m.a[1, 0], m.b_u[1]]]), [-m.b_fy[0] * f, 0.0])
    assert res.steer_rad[0, res.n_steps[0] - 1] == pytest.approx(u_ss, rel=1e-6)


def test_the_bank_uses_the_plants_mass_not_the_models():
    heavy = replace(TABLE1, mass_kg=2 * TABLE1.mass_kg)
    d = Disturbance(bank_angle_rad=Constant(0.01))
    res = simulate([RunSpec(SLC, "pid", disturbance=d, plant=PlantSpec(params=heavy)),
                    RunSpec(SLC, "pid", disturbance=Disturbance(lateral_force_n=Constant(
                        heavy.mass_kg * STANDARD_GRAVITY_M_S2 * math.sin(0.01))), plant=PlantSpec(params=heavy))],
                   settle_s=0.1)
    np.testing.assert_array_equal(res.e_y_m[0], res.e_y_m[1])


def test_trace_files_and_tables_give_one_line_errors(tmp_path):
    good = tmp_path / "good.csv"
    good.write_text("t_s,value\n0,0\n1,2\n")
    assert load_trace(good).values_at(np.array([0.5])).tolist() == [1.0]
    cases = {
        "missing.csv": None,
        "header.csv": "time,value\n0,1\n",
        "back.csv": "t_s,value\n0,1\n2,1\n1,1\n",
        "text.csv": "t_s,value\n0,x\n",
    }
    for name, text in cases.items():
        f = tmp_path / name
        if text is not None:
            f.write_text(text)
        with pytest.raises(ConfigError) as info:
            load_trace(f)
        assert "\n" not in str(info.value) and name in str(info.value)
    assert "row 3" in _error(lambda: load_trace(tmp_path / "back.csv"))
    assert profile_from_table({"kind": "trace", "file": "good.csv"}, "w", tmp_path).values_at(np.array([1.0])) == 2.0
    assert isinstance(profile_from_table({"kind": "step", "t_s": 12.0, "value": 500.0}, "w"), Step)
    # the project's one TOML dialect (hil.toml_table): the same mistake reads the same as everywhere
    for bad, fragment in [({"kind": "ramp"}, "kind must be one of"), ({"kind": "step", "value": 1.0}, "needs t_s"),
                          ({"kind": "constant", "value": 1.0, "x": 2}, "unknown key(s) x"),
                          ({"kind": "constant", "value": "a"}, "must be a number"), ("3", "must be a table")]:
        assert fragment in _error(lambda: profile_from_table(bad, "[disturbance.yaw_moment_n_m]"))


def _error(fn) -> str:
    with pytest.raises(ConfigError) as info:
        fn()
    msg = str(info.value)
    assert "\n" not in msg
    return msg
