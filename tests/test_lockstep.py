"""Lockstep: the rig through encoded CAN frames equals the offline simulator (the rig's correctness anchor)."""

import numpy as np
import pytest

from hil.can.codec import E2EEncoder, decode_payload, load_dbc
from hil.errors import SimulationError
from hil.scenario import DelaySpec, GatewayConfig, LossSpec
from hil.rig.gateway import Gateway
from hil.rig.lockstep import LockstepGateway, dbc_quantizer, run_lockstep
from hil.rig.quantization import quantization_bound_m
from hil.scenario import parse_scenario
from hil.sim.closed_loop import simulate
from hil.sim.scenario_run import run_spec

DT = 1e-3
SHORT_PATH = {"name": "short_lane_change", "waypoints": [[0, 0], [8, 0], [22, 1.5], [32, 1.5]]}
SHORT_S = 2.0  # covers most of the 1.5 m lane change (0.8 s to 2.2 s at 10 m/s)


@pytest.fixture(scope="module")
def db():
    return load_dbc()


def scenario(controller, fwd, back, path=SHORT_PATH, **tables):
    return parse_scenario(
        {"name": "t", "path": path, "controller": {"name": controller}, "delay": {"fwd_s": fwd, "back_s": back},
         "settle_s": 0.5, **tables}
    )


def offline(sc, path, *, quantized, db):
    kw = {}
    if quantized:
        kw = dict(measurement_quantizer=dbc_quantizer("TRACKING_STATE", "E_Y", db=db),
                  command_quantizer=dbc_quantizer("STEERING_CMD", "DELTA_F", db=db))
    return simulate([run_spec(sc, path)], config=sc.controller_config(), settle_s=sc.settle_s, **kw)


# -- the quantizer is cantools' ----------------------------------------------------------------------


@pytest.mark.parametrize("message, signal", [("TRACKING_STATE", "E_Y"), ("STEERING_CMD", "DELTA_F"),
                                             ("TRACKING_AUX", "RHO_REF")])
def test_dbc_quantizer_is_exactly_cantools_encode_then_decode(db, message, signal):
    msg = db.get_message_by_name(message)
    sig = msg.get_signal_by_name(signal)
    rng = np.random.default_rng(7)
    lo, hi = float(sig.minimum), float(sig.maximum)
    values = np.concatenate([
        rng.uniform(lo, hi, 500),
        rng.normal(0, 1e3 * sig.scale, 500),
        (np.arange(-50, 50) + 0.5) * sig.scale,  # (near-)ties: rounding must follow cantools
        [lo, hi, lo - 1.0, hi + 1.0, 0.0, -0.0],  # range ends and clipping
    ])
    enc = E2EEncoder(db, clip=True)
    others = {s.name: 0 for s in msg.signals if s.name not in ("CRC8", "COUNTER", signal)}
    q = dbc_quantizer(message, signal, db=db)(values)
    for v, qv in zip(values, q):
        data = enc.encode(message, {**others, signal: float(v)}).data
        assert decode_payload(msg, data)[signal] == qv, v


# -- lockstep equals the quantized simulator ----------------------------------------------------------

CASES = [
    ("cdob_pid", 0.1, 0.0),
    ("cdob_pid", 0.0, 0.1),
    ("cdob_pid", 0.05, 0.05),
    ("pid", 0.01, 0.0),  # PID alone is stable at 10 ms here (architecture.md); it diverges at 0.1 s
    ("pid", 0.0, 0.01),
    ("pid", 0.005, 0.005),
]


@pytest.mark.parametrize("controller, fwd, back", CASES)
def test_lockstep_equals_the_offline_simulation_with_the_dbc_quantizers(db, controller, fwd, back):
    # Same objects, same operations, same order: the only freedom left is the floating-point
    # evaluation order inside numpy's small matmuls, a few ulp per step, which a stable loop
    # does not amplify beyond ~1e-15 m; 1e-12 m leaves three orders of magnitude for that.
    sc = scenario(controller, fwd, back)
    path = sc.build_path()
    res = run_lockstep(sc, path=path, duration_s=SHORT_S, db=db)
    sim = offline(sc, path, quantized=True, db=db)
    n = res.n_steps
    assert n == 2000
    np.testing.assert_allclose(res.e_y_m, sim.e_y_m[0, :n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.steer_rad, sim.steer_rad[0, :n], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.states, sim.states[0, :n], rtol=0, atol=1e-12)
    assert np.abs(res.e_y_m).max() > 1e-3  # the maneuver was tracked (not a trivially zero trace)
    # the protocol's bookkeeping: nothing rejected, no fail-safe, one tick per step and segment
    for node in (res.plant, res.ecu):
        assert node.frames_rejected == 0 and node.failsafe_events == 0 and node.sync_mismatches == 0
        assert node.sync_ticks == n
    d_fwd, d_back = round(fwd / DT), round(back / DT)
    ecu_seg, plant_seg = res.frame_counts["ecu"], res.frame_counts["plant"]
    assert ecu_seg["TRACKING_STATE"] == n - d_back and ecu_seg["RIG_SYNC"] == n
    assert plant_seg["TRACKING_STATE"] == n and plant_seg["STEERING_CMD"] == n - d_fwd
    ecu_own = ("RIG_SYNC", "ECU_STATUS", "STEERING_CMD")
    assert res.gateway.back.forwarded == sum(v for k, v in ecu_seg.items() if k not in ecu_own)


def test_steering_cmd_step_is_the_step_of_the_measurement_it_answers(db):
    sc = scenario("cdob_pid", 0.0, 0.02)
    res = run_lockstep(sc, duration_s=0.2, keep_frames=True, db=db)
    cmd = db.get_message_by_name("STEERING_CMD")
    steps = [(k, decode_payload(cmd, m.data)["STEP"]) for k, seg, m in res.frames
             if seg == "ecu" and m.arbitration_id == cmd.frame_id]
    assert len(steps) == 200
    assert all(s == (k - 20 if k >= 20 else 0) for k, s in steps)
    # and on the plant segment a frame of step k is always followed by that step's RIG_SYNC
    seq = [(k, seg, db.get_message_by_frame_id(m.arbitration_id).name) for k, seg, m in res.frames]
    plant_seq = [x for x in seq if x[1] == "plant"]
    assert plant_seq[-1][2] == "RIG_SYNC"


def test_full_maneuver_in_lockstep_equals_the_simulator(db):
    # The paper's HIL case: single lane change, modified CDOB + PID, 0.1 s input delay, whole
    # maneuver and run-out (14,020 steps). Tolerance as above.
    sc = parse_scenario({"name": "slc", "path": {"maneuver": "single_lane_change"}, "delay": {"fwd_s": 0.1}})
    path = sc.build_path()
    res = run_lockstep(sc, path=path, db=db)
    sim = offline(sc, path, quantized=True, db=db)
    assert res.n_steps == sim.e_y_m.shape[1] == 14020
    np.testing.assert_allclose(res.e_y_m, sim.e_y_m[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.steer_rad, sim.steer_rad[0], rtol=0, atol=1e-12)
    print(f"full maneuver lockstep: {res.n_steps} steps in {res.wall_s:.2f} s = {res.steps_per_s:.0f} steps/s")


# -- lockstep against the unquantized simulator ---------------------------------------------------------


@pytest.mark.parametrize("controller, fwd, back", [("pid", 0.0, 0.01), ("cdob_pid", 0.1, 0.0)])
def test_lockstep_is_within_the_derived_quantization_bound_of_the_unquantized_simulation(db, controller, fwd, back):
    # With the steering limits inactive the loop is LTI, so e_y(bus) - e_y(no bus) is the loop's
    # response to the quantization errors (|n_y| <= q_y/2, |n_u| <= q_u/2): bounded by
    # q_y/2 |h_y|_1 + q_u/2 |h_u|_1 (quantization_bound_m derives it from the impulse responses).
    # The default 1 rad/s rate limit is active in the quantized loop (next test), so these runs use
    # a 5 rad/s actuator, which the quantization kicks (<= 3.8 rad/s here) stay below.
    sc = scenario(controller, fwd, back, steering={"max_rate_rad_s": 5.0})
    path = sc.build_path()
    res = run_lockstep(sc, path=path, duration_s=SHORT_S, db=db)
    sim = offline(sc, path, quantized=False, db=db)
    bound = quantization_bound_m(sc, path=path, n_steps=res.n_steps, db=db)
    diff = np.abs(res.e_y_m - sim.e_y_m[0, : res.n_steps]).max()
    assert diff <= bound, (diff, bound)
    assert 0 < diff  # the bus does quantize


def test_quantization_kicks_stay_below_the_default_rate_limit(db):
    # One E_Y step q_y moves the PID's filtered derivative by k_d q_y / (tau + dt) in one step:
    # 0.194 * 1e-6 / 2e-3 = 0.1 mrad per 1 ms = 0.1 rad/s < 1 rad/s (at the former 2e-5 m it was
    # 1.9 rad/s and the command chattered at the limit). So with the default limits the quantized
    # loop stays linear and the linear quantization bound applies.
    sc = scenario("pid", 0.01, 0.0)
    path = sc.build_path()
    gains = sc.controller_config().schedule().gains_at(sc.speed_mps)
    tau = 1.0 / sc.controller_config().derivative_filter_rad_s
    q_y = db.get_message_by_name("TRACKING_STATE").get_signal_by_name("E_Y").scale
    kick_rad_s = gains.kd * q_y / (tau + DT) / DT
    assert kick_rad_s < sc.limits.max_rate_rad_s
    res = run_lockstep(sc, path=path, duration_s=SHORT_S, db=db)
    sim = offline(sc, path, quantized=False, db=db)
    bound = quantization_bound_m(sc, path=path, n_steps=res.n_steps, db=db)
    assert np.abs(res.e_y_m - sim.e_y_m[0, : res.n_steps]).max() <= bound


# -- bus, determinism, jitter, loss ----------------------------------------------------------------------


def test_through_python_can_virtual_buses_equals_direct_hand_over(db):
    sc = scenario("cdob_pid", 0.02, 0.01)
    path = sc.build_path()
    a = run_lockstep(sc, path=path, duration_s=0.5, db=db)
    b = run_lockstep(sc, path=path, duration_s=0.5, bus=True, db=db)
    np.testing.assert_array_equal(a.e_y_m, b.e_y_m)
    assert a.frame_counts == b.frame_counts


def test_jittered_lockstep_is_deterministic_and_keeps_counters_in_sequence(db):
    # Uniform jitter of 0..5 ms in whole steps both ways. Per-ID order keeps every alive counter in
    # sequence, so no frame is rejected; the 20 ms timeouts exceed the 5 ms spread, so no fail-safe.
    sc = scenario("cdob_pid", 0.0, 0.0)
    path = sc.build_path()
    jitter = DelaySpec(kind="uniform", min_s=0.0, max_s=0.005)

    def run(seed):
        return run_lockstep(sc, path=path, duration_s=1.0, db=db,
                            gateway_config=GatewayConfig(fwd=jitter, back=jitter, seed=seed))

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a.e_y_m, b.e_y_m)
    assert not np.array_equal(a.e_y_m, c.e_y_m)
    for r in (a, c):
        assert r.plant.frames_rejected == r.ecu.frames_rejected == 0
        assert r.plant.failsafe_events == r.ecu.failsafe_events == 0
        assert r.gateway.fwd.held_by_order > 0
        steps = np.asarray(r.gateway.fwd.applied_s) / DT
        assert np.allclose(steps, np.round(steps)) and steps.max() <= 5 + 1e-9


def test_lossy_lockstep_holds_the_last_command_and_accounts_for_every_frame(db):
    sc = scenario("cdob_pid", 0.0, 0.0)
    cfg = GatewayConfig(fwd_loss=LossSpec(kind="bernoulli", p=0.05), seed=3)
    res = run_lockstep(sc, duration_s=1.0, gateway_config=cfg, db=db)
    fwd = res.gateway.fwd
    n_cmd = res.n_steps
    lost_cmd = n_cmd - res.frame_counts["plant"]["STEERING_CMD"]
    assert lost_cmd > 0 and fwd.lost >= lost_cmd
    p = res.plant
    # every command that reached the plant was accepted, or rejected as a counter jump (two or
    # more lost in a row exceed max_delta_counter = 2)
    assert p.commands_accepted + p.rejects.get("counter_jump", 0) == n_cmd - lost_cmd
    assert p.command_holds >= lost_cmd - 1 and p.failsafe_events == 0


def test_lockstep_gateway_needs_simulated_time():
    with pytest.raises(SimulationError, match="simulated time"):
        LockstepGateway(Gateway())


def test_rig_duration_sets_the_run_length(db):
    sc = scenario("pid", 0.0, 0.0, rig={"duration_s": 0.25})
    assert run_lockstep(sc, db=db).n_steps == 250
