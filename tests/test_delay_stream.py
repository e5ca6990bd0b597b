"""One delay model everywhere: the offline simulator runs the gateway's own delay and loss models.

Claims: a control stream's fate (loss, delay, per-ID order, E2E sequence check) depends only on the
seed and its own frames; ``hil sim``'s simulation of a scenario equals ``run_lockstep`` of it bit for
bit (with the bus's quantization) for every delay model and every loss model.
"""

import numpy as np
import pytest

from hil.can.codec import load_dbc
from hil.delay_stream import FrameStream, StreamDelay
from hil.rig.gateway import Gateway
from hil.rig.lockstep import run_lockstep
from hil.scenario import DelaySpec, GatewayConfig, LossSpec, parse_scenario, plan_run
from hil.sim.scenario_run import plan_streams, simulate_scenario

DT = 1e-3
# Timeouts long enough that no jitter or burst below latches a fail-safe (the simulator does not model it).
NODES = {"plant": {"command_timeout_s": 0.5, "startup_timeout_s": 1.0, "max_delta_counter": 14},
         "ecu": {"input_timeout_s": 0.5, "startup_timeout_s": 1.0, "max_delta_counter": 14}}


def plan_of(gateway: dict, *, controller="cdob_pid", curvature="path", duration_s=1.5, trace_dir=None):
    sc = parse_scenario({"name": "t", "path": {"maneuver": "single_lane_change"}, "gateway": gateway,
                         "controller": {"name": controller, "curvature_source": curvature}, **NODES},
                        source=None if trace_dir is None else str(trace_dir / "s.toml"))
    return plan_run(sc, clock="lockstep", duration_s=duration_s)


def test_a_stream_releases_in_order_and_the_receiver_takes_the_newest_accepted_frame():
    st = FrameStream.simulate(DelaySpec(kind="uniform", min_s=0.0, max_s=0.02), LossSpec(), seed=3, direction="fwd",
                              frame_id=256, n_steps=2000, dt_s=DT)
    r = st.release_step
    assert np.all(np.diff(r) >= 0) and np.all(r - np.arange(r.size) <= 20) and st.held_by_order > 0
    k = np.arange(r.size)
    # newest(k) = the largest j accepted with r_j <= k
    expect = np.array([max((j for j in range(kk + 1) if r[j] <= kk), default=-1) for kk in k[:300]])
    np.testing.assert_array_equal(st.newest[:300], expect)
    assert st.rejected == 0 and st.failsafe_step is None


def test_a_stream_depends_on_its_own_frames_only():
    # the gateway's draws for STEERING_CMD do not change when other IDs' frames are interleaved
    db = load_dbc()
    cfg = GatewayConfig(fwd=DelaySpec(kind="uniform", min_s=0.0, max_s=0.05), fwd_loss=LossSpec("bernoulli", p=0.1),
                        seed=11)
    import can

    def release_steps(with_noise: bool):
        gw = Gateway(cfg, step_s=DT, db=db)
        out = []
        for k in range(500):
            if with_noise:
                gw.on_frame(can.Message(arbitration_id=1793, data=bytes(8), is_extended_id=False), "fwd", k * DT)
            gw.on_frame(can.Message(arbitration_id=256, data=bytes([k % 256]) + bytes(7), is_extended_id=False),
                        "fwd", k * DT)
            out += [(k, m.data[0]) for _, m in gw.due(k * DT, "fwd") if m.arbitration_id == 256]
        return out

    assert release_steps(False) == release_steps(True)
    st = FrameStream.simulate(cfg.fwd, cfg.fwd_loss, seed=11, direction="fwd", frame_id=256, n_steps=500, dt_s=DT)
    sim = [(r, j % 256) for r, j in sorted((int(st.release_step[j]), j) for j in range(500) if 0 <= st.release_step[j] < 500)]
    assert release_steps(False) == sim


def test_a_counter_jump_after_a_burst_is_rejected_as_the_receiver_would():
    # a Gilbert-Elliott burst longer than max_delta_counter - 1 frames: the frame after it is rejected
    st = FrameStream.simulate(DelaySpec.constant(0.0), LossSpec("gilbert_elliott", p_enter=0.05, p_exit=0.2), seed=1,
                              direction="back", frame_id=272, n_steps=3000, dt_s=DT, max_delta_counter=2)
    delivered = np.flatnonzero(st.release_step >= 0)
    gaps = np.diff(delivered)
    assert st.rejected == np.count_nonzero((gaps % 15 == 0) | (gaps % 15 > 2)) > 0
    assert not st.accepted[delivered[1:][(gaps % 15 > 2) | (gaps % 15 == 0)]].any()


def test_a_stream_delay_is_a_delay_model():
    d = StreamDelay(np.array([[1, 2, 3], [0, 0, 5]]))
    assert d.max_steps == 5 and list(d.steps_at(1)) == [2, 0] and list(d.steps_at(99)) == [3, 5]


@pytest.mark.parametrize(
    "gateway",
    [
        {"fwd": {"kind": "constant", "delay_s": 0.1}},
        {"fwd": {"kind": "uniform", "min_s": 0.05, "max_s": 0.15}, "seed": 5},
        {"fwd": {"kind": "normal", "mean_s": 0.06, "std_s": 0.02}, "back": {"kind": "uniform", "min_s": 0, "max_s": 0.01}},
        {"fwd": {"kind": "trace", "file": "d.csv"}},
        {"fwd": {"kind": "trace", "file": "d.csv", "interpolation": "hold"}, "back": {"kind": "constant", "delay_s": 0.01}},
        {"fwd": {"kind": "uniform", "min_s": 0.0, "max_s": 0.03}, "loss": {"kind": "bernoulli", "p": 0.05}, "seed": 2},
        {"back": {"kind": "constant", "delay_s": 0.02},
         "back_loss": {"kind": "gilbert_elliott", "p_enter": 0.01, "p_exit": 0.3}},
    ],
    ids=["constant", "uniform", "normal", "trace", "trace-hold", "bernoulli", "gilbert-elliott"],
)
@pytest.mark.parametrize("controller", ["cdob_pid", "smith"])
def test_hil_sim_equals_lockstep_for_every_delay_and_loss_model(tmp_path, gateway, controller):
    (tmp_path / "d.csv").write_text("t_s,delay_s\n0,0.08\n0.5,0.12\n1.0,0.08\n1.5,0.12\n")
    plan = plan_of(gateway, controller=controller, trace_dir=tmp_path)
    lock = run_lockstep(plan)
    assert lock.plant.failsafe_reason == lock.ecu.failsafe_reason == "NONE"
    streams = plan_streams(plan)
    assert streams.notes(plan) == []
    sim = simulate_scenario(plan, quantized=True, streams=streams)
    n = plan.n_steps
    assert sim.e_y_m.shape[1] == n and lock.e_y_m.size == n
    # The same objects do the same float operations in the same order: equal to the last bit (1e-9 m is the goal's bound).
    assert np.max(np.abs(sim.e_y_m[0] - lock.e_y_m)) <= 1e-9
    assert np.max(np.abs(sim.steer_rad[0] - lock.steer_rad)) <= 1e-9


def test_measured_curvature_crosses_its_own_stream(tmp_path):
    plan = plan_of({"back": {"kind": "uniform", "min_s": 0.0, "max_s": 0.02}, "seed": 9}, curvature="measured")
    lock = run_lockstep(plan)
    sim = simulate_scenario(plan, quantized=True)
    assert np.max(np.abs(sim.e_y_m[0] - lock.e_y_m)) <= 1e-9


def test_the_simulation_says_where_the_rig_would_latch_a_fail_safe():
    sc = parse_scenario({"name": "t", "path": {"maneuver": "single_lane_change"},
                         "gateway": {"fwd": {"kind": "uniform", "min_s": 0.0, "max_s": 0.1}}})
    plan = plan_run(sc, clock="lockstep", duration_s=1.0)
    notes = plan_streams(plan).notes(plan)
    lock = run_lockstep(plan)
    assert lock.plant.failsafe_reason != "NONE" and len(notes) == 1 and "STEERING_CMD" in notes[0]
    # the step named is the step the plant latched at (both apply the 20 ms command timeout)
    assert f"step {lock.plant.failsafe_step}" in notes[0]
