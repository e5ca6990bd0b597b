"""One plant, one controller, one bus: ``hil sim`` equals ``hil run --clock lockstep`` under every fault and controller.

The plant node integrates the scenario's plant (``[plant.vehicle]``, actuator lag, disturbances, sensor
noise) with the same :class:`hil.model.DiscretePlant` and inputs as the simulator; the ECU runs every
registered controller with the plan's nominal delay, and a predictor with ``estimate_delay`` observes the
``CMD_AGE`` the plant reports in ``TRACKING_AUX`` exactly as the simulator feeds it. So the two runs do the
same arithmetic in the same order: equal to float noise (the goal's bound, 1e-9 m), step for step.
"""

import numpy as np
import pytest

from hil.control.registry import CONTROLLER_NAMES, controller_info
from hil.rig.lockstep import run_lockstep
from hil.scenario import parse_scenario, plan_run
from hil.sim.scenario_run import plan_streams, simulate_scenario

BASE = {"name": "f", "settle_s": 0.5, "path": {"name": "short", "waypoints": [[0, 0], [8, 0], [22, 1.5], [32, 1.5]]},
        "plant": {"command_timeout_s": 0.5, "startup_timeout_s": 1.0},
        "ecu": {"input_timeout_s": 0.5, "startup_timeout_s": 1.0}}

FAULTS = {
    "steering_bias": {"disturbance": {"steering_offset_rad": {"kind": "constant", "value": 0.02}}},
    "stiffness_0p8": {"plant": {"vehicle": {"c_f_n_per_rad": 156000.0, "c_r_n_per_rad": 40000.0}}},
    "plant_speed": {"plant": {"vehicle": {"speed_mps": 11.0}}},
    "actuator_lag": {"plant": {"actuator": {"lag_s": 0.05}}},
    "sensor_noise": {"plant": {"sensor": {"e_y_noise_std_m": 0.002, "seed": 3}}},
    "yaw_moment_step": {"disturbance": {"yaw_moment_n_m": {"kind": "step", "t_s": 1.0, "value": 500.0}}},
    "crosswind_sine": {"disturbance": {"lateral_force_n": {"kind": "sine", "amplitude": 400.0, "frequency_hz": 0.5}}},
    "bank_trace": {"disturbance": {"bank_angle_rad": {"kind": "trace", "file": "bank.csv"}}},
    "model_not_table1": {"controller": {"model": {"mass_kg": 2100.0}}},
}


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _equal_runs(tmp_path, tables: dict, duration_s: float = 1.5):
    (tmp_path / "bank.csv").write_text("t_s,value\n0,0\n1,0.05\n2,0\n")
    sc = parse_scenario(_merge(BASE, tables), source=str(tmp_path / "f.toml"))
    plan = plan_run(sc, clock="lockstep", duration_s=duration_s)
    lock = run_lockstep(plan)
    streams = plan_streams(plan)
    assert lock.plant.failsafe_reason == lock.ecu.failsafe_reason == "NONE" and streams.notes(plan) == []
    sim = simulate_scenario(plan, quantized=True, streams=streams)
    assert sim.e_y_m.shape[1] == lock.e_y_m.size == plan.n_steps
    return np.max(np.abs(sim.e_y_m[0] - lock.e_y_m)), np.max(np.abs(sim.steer_rad[0] - lock.steer_rad)), lock


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_every_fault_kind_is_the_same_run_offline_and_in_lockstep(tmp_path, fault):
    tables = _merge({"controller": {"name": "fsp_pid", "estimate_delay": True},
                     "gateway": {"fwd": {"kind": "uniform", "min_s": 0.01, "max_s": 0.04}, "seed": 1}}, FAULTS[fault])
    d_ey, d_u, lock = _equal_runs(tmp_path, tables)
    assert d_ey <= 1e-9 and d_u <= 1e-9, (d_ey, d_u)
    assert np.max(np.abs(lock.e_y_m)) > 1e-3  # the run did something worth comparing


ROWS = [(c, False) for c in CONTROLLER_NAMES] + [(c, True) for c in CONTROLLER_NAMES if controller_info(c).uses_delay]


@pytest.mark.parametrize("controller, estimate", ROWS, ids=[f"{c}{'+est' if e else ''}" for c, e in ROWS])
def test_every_controller_is_the_same_run_offline_and_in_lockstep(tmp_path, controller, estimate):
    tables = _merge({"controller": {"name": controller, "estimate_delay": estimate},
                     "gateway": {"fwd": {"kind": "uniform", "min_s": 0.01, "max_s": 0.03},
                                 "back": {"kind": "constant", "delay_s": 0.005}, "seed": 2}},
                    FAULTS["steering_bias"])
    d_ey, d_u, _ = _equal_runs(tmp_path, tables)
    assert d_ey <= 1e-9 and d_u <= 1e-9, (d_ey, d_u)


def test_the_ecu_estimates_the_delay_the_plant_reports():
    # Told 10 steps, fed TRACKING_AUX frames whose CMD_AGE says 30: the predictor's delay moves to 30 once
    # the estimator has its samples (min_samples, at its update period); a repeated frame is observed once.
    from hil.can.codec import E2EEncoder, load_dbc
    from hil.control.delay_estimator import DelayEstimatorSpec
    from hil.rig.ecu import EcuNode

    db = load_dbc()
    sc = parse_scenario(_merge(BASE, {"controller": {"name": "fsp_pid", "estimate_delay": True},
                                      "delay": {"fwd_s": 0.01}}))
    ecu = EcuNode.from_plan(plan_run(sc, clock="lockstep", duration_s=1.5), db=db)
    spec = DelayEstimatorSpec()
    assert ecu.controller.delay_steps == 10
    enc = E2EEncoder(db)
    ecu.start()
    for k in range(spec.update_every_steps * 2):
        ecu.on_frame(enc.encode("TRACKING_STATE", {"E_Y": 0.0, "DPSI_P": 0.0, "STEP": k}), k * 1e-3)
        if k % 2 == 0:  # every other step only: the ECU observes each frame once, not each step
            ecu.on_frame(enc.encode("TRACKING_AUX", {"RHO_REF": 0.0, "CMD_SEQ": k % 128, "CMD_AGE": 30, "STEP": k}),
                         k * 1e-3)
        ecu.step(k, k * 1e-3)
    assert ecu.controller.delay_estimator.samples == spec.update_every_steps  # one sample per frame
    assert ecu.controller.delay_steps == 30
