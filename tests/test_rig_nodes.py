"""Plant and ECU nodes: frame timing, ZOH, step numbering, receive checks, latched fail-safe, config tables."""

import math

import can
import numpy as np
import pytest

from hil.can.codec import E2EEncoder, decode_payload, load_dbc
from hil.can.secoc import SecOCSigner, control_key
from hil.can.enums import ControllerMode, FailsafeReason, NodeState
from hil.control.factory import ControllerConfig, make_controller
from hil.errors import ConfigError, SimulationError
from hil.model import PathTrackingModel
from hil.paths import get_path
from hil.scenario import EcuConfig, PlantConfig, parse_ecu_table, parse_plant_table, parse_rig_table, plan_run
from hil.rig.ecu import EcuNode
from hil.rig.plant import PlantNode
from hil.scenario import parse_scenario

DT = 1e-3
V = 10.0


@pytest.fixture(scope="module")
def db():
    return load_dbc()


@pytest.fixture(scope="module")
def path():
    return get_path("single_lane_change")


def decode(db, msg):
    m = db.get_message_by_frame_id(msg.arbitration_id)
    return m.name, decode_payload(m, msg.data)


def names(db, frames):
    return [db.get_message_by_frame_id(f.arbitration_id).name for f in frames]


def by_name(db, frames, name):
    return [decode(db, f)[1] for f in frames if db.get_message_by_frame_id(f.arbitration_id).name == name]


def steering(enc, delta, step=0, mode="MCDOB_PID", counter=None):
    return enc.encode("STEERING_CMD", {"MODE": mode, "DELTA_F": delta, "DELTA_F_RATE": 0.0, "STEP": step}, counter)


def tracking(enc, e_y, step, counter=None):
    return enc.encode("TRACKING_STATE", {"E_Y": e_y, "DPSI_P": 0.0, "STEP": step}, counter)


def make_plant(path, db, **kw):
    p = PlantNode(path=path, speed_mps=V, dt_s=DT, db=db, **kw)
    p.start()
    return p


def make_ecu(path, db, controller="cdob_pid", **kw):
    e = EcuNode(controller=controller, path=path, speed_mps=V, controller_config=ControllerConfig(dt_s=DT), db=db, **kw)
    e.start()
    return e


# -- plant: frame timing and numbering ---------------------------------------------------------


def test_plant_publishes_tracking_frames_every_step_and_the_others_at_their_cycle_times(path, db):
    plant = make_plant(path, db, config=PlantConfig(startup_timeout_s=5.0))
    counts = {}
    for k in range(1000):
        frames = plant.step(k, k * DT)
        got = names(db, frames)
        assert got[-2:] == ["TRACKING_STATE", "TRACKING_AUX"]  # last: they end the plant's step
        if "PLANT_STATUS" in got:
            assert got[0] == "PLANT_STATUS"
        ts, ta = by_name(db, frames, "TRACKING_STATE")[0], by_name(db, frames, "TRACKING_AUX")[0]
        assert ts["STEP"] == ta["STEP"] == k
        assert (ta["CMD_AGE"], ta["CMD_SEQ"]) == (511, 0)  # no command yet
        for n in got:
            counts[n] = counts.get(n, 0) + 1
    # DBC GenMsgCycleTime: 1 ms, 1 ms, 10 ms x 4, 100 ms.
    assert counts == {"TRACKING_STATE": 1000, "TRACKING_AUX": 1000, "VEHICLE_STATE": 100, "VEHICLE_POSE": 100,
                      "PATH_PROGRESS": 100, "ACTUATOR_STATE": 100, "PLANT_STATUS": 10}


def test_tracking_aux_names_the_applied_command_and_its_loop_delay(path, db):
    # Lockstep order: the plant publishes step n, the ECU answers e_y[n] with STEP = n, the gateway
    # releases it d steps later after the plant's step n + d, and the plant applies it over
    # [n + d, n + d + 1]: at step n + d + 1, CMD_AGE = (n + d + 1 - 1) - n = d, the loop's round trip.
    plant = make_plant(path, db, config=PlantConfig(startup_timeout_s=5.0))
    enc = E2EEncoder(db)
    d, pending = 7, {}
    for n in range(60):
        frames = plant.step(n, n * DT)
        aux = by_name(db, frames, "TRACKING_AUX")[0]
        if n > d:
            k = n - 1 - d  # the command applied over [n-1, n] answered step k
            assert aux["CMD_AGE"] == d and aux["CMD_SEQ"] == k % 128  # the k-th command the plant accepted
            assert plant.delta_applied_rad == pytest.approx(1e-3 * k, abs=1e-5)
            for act in by_name(db, frames, "ACTUATOR_STATE"):
                assert act["DELTA_APPLIED"] == pytest.approx(1e-3 * k, abs=1e-5) and act["STEP"] == n
        else:
            assert aux["CMD_AGE"] == 511 and aux["CMD_SEQ"] == 0
        pending.setdefault(n + d, []).append(
            enc.encode("STEERING_CMD", {"MODE": 2, "DELTA_F": 1e-3 * n, "DELTA_F_RATE": 0.0, "STEP": n}))
        for m in pending.pop(n, []):
            plant.on_frame(m, n * DT)


def test_plant_step_wraps_at_16_bits_and_skipped_slots_are_integrated(path, db):
    plant = make_plant(path, db, config=PlantConfig(startup_timeout_s=100.0))
    plant.step(1000, 0.0)  # loop slot 1000 is run step 0
    ts = by_name(db, plant.step(1000 + 65535, 65.535), "TRACKING_STATE")[0]
    assert ts["STEP"] == 65535
    assert plant.stats.skipped_steps == 65534 and plant.run_step == 65535
    assert by_name(db, plant.step(1000 + 65536, 65.536), "TRACKING_STATE")[0]["STEP"] == 0
    with pytest.raises(SimulationError):
        plant.step(1000 + 65536, 65.536)


def test_plant_integrates_the_exact_zoh_model_with_the_latest_valid_command(path, db):
    # x[n] = A x[n-1] + B_u u + B_rho rho[n-1], u = the last command accepted before step n (0 before any);
    # the quantized command is what the plant applies, so reproduce it from the decoded frame.
    plant = make_plant(path, db)
    enc = E2EEncoder(db)
    model = PathTrackingModel.at_speed(V).discretize(DT)
    x = np.zeros(4)
    u = 0.0
    rng = np.random.default_rng(0)
    for k in range(300):
        if k > 0:
            x = model.step(x, u, path.curvature_at(V * (k - 1) * DT))
        frames = plant.step(k, k * DT)
        np.testing.assert_array_equal(plant.x, x)
        ts = by_name(db, frames, "TRACKING_STATE")[0]
        assert abs(ts["E_Y"] - x[3]) <= 1e-5 + 1e-12  # half an E_Y step (2e-5 m)
        if k % 3 != 2:  # every third step nothing comes: the ZOH holds
            msg = steering(enc, rng.uniform(-0.02, 0.02), step=k)
            plant.on_frame(msg, k * DT)
            u = decode(db, msg)[1]["DELTA_F"]
    st = plant.stats
    assert st.commands_accepted == 200 and st.command_holds == 99 and st.failsafe_events == 0


# -- plant: fail-safe ----------------------------------------------------------------------------


def feed_then_stop(plant, enc, db, feed_steps, total_steps, delta=0.01):
    """Lockstep-like: after step k the command for step k+1 arrives (stamped t_k), up to feed_steps."""
    outs = []
    for k in range(total_steps):
        outs.append(plant.step(k, k * DT))
        if k < feed_steps:
            plant.on_frame(steering(enc, delta, step=k), k * DT)
    return outs


def test_plant_failsafe_latches_after_N_periods_without_a_command_and_ramps_to_zero(path, db):
    # N = command_timeout_s / dt = 20. The last command arrives after step 49 and is applied at
    # step 50; steps 51..70 get none: the 20th of them (70) is the first whose command is older
    # than 20 ms (21 ms), where the fail-safe latches.
    plant = make_plant(path, db)
    enc = E2EEncoder(db)
    applied = []
    outs = []
    for k in range(120):
        outs.append(plant.step(k, k * DT))
        applied.append(plant.delta_applied_rad)
        if k < 50:
            plant.on_frame(steering(enc, 0.01, step=k), k * DT)
    st = plant.stats
    assert st.failsafe_events == 1 and st.failsafe_reason == "INPUT_TIMEOUT" and st.failsafe_step == 70
    status = by_name(db, outs[70], "PLANT_STATUS")  # reported in the very step it latched
    assert status and status[0]["NODE_STATE"] == NodeState.FAILSAFE
    assert status[0]["FAILSAFE_REASON"] == FailsafeReason.INPUT_TIMEOUT
    assert not by_name(db, outs[69], "PLANT_STATUS") or by_name(db, outs[69], "PLANT_STATUS")[0]["NODE_STATE"] == 2
    # held 0.01 rad (quantized) until 69, then ramps at max_rate * dt = 1e-3 rad per step to 0.
    q = decode(db, steering(enc, 0.01))[1]["DELTA_F"]
    assert applied[51:70] == [q] * 19
    ramp = np.asarray(applied[70:90])
    expect = np.maximum(q - 1e-3 * np.arange(1, 21), 0.0)
    np.testing.assert_allclose(ramp, expect, atol=1e-15)
    assert applied[-1] == 0.0
    # latched: commands coming back change nothing
    for k in range(120, 140):
        plant.on_frame(steering(enc, 0.02, step=k), k * DT)
        plant.step(k, k * DT)
    assert plant.state == NodeState.FAILSAFE and plant.delta_applied_rad == 0.0
    # a reset never clears it (only a new node object, i.e. a new run, does): refused and counted
    assert not plant.reset()
    assert plant.state == NodeState.FAILSAFE and plant.failsafe_reason == FailsafeReason.INPUT_TIMEOUT
    assert not plant.start() and plant.stats.failsafe_events == 1 and plant.stats.resets_refused == 1
    assert plant.stats.failsafe_reason == "INPUT_TIMEOUT"


def test_plant_without_any_command_latches_after_the_startup_timeout(path, db):
    plant = make_plant(path, db, config=PlantConfig(startup_timeout_s=0.3))
    for k in range(400):
        plant.step(k, k * DT)
    # stale when now - t0 > 0.3 s: step 301 (0.301 s)
    assert plant.stats.failsafe_step == 301 and plant.stats.failsafe_reason == "INPUT_TIMEOUT"


def corrupt_crc(msg):
    data = bytearray(msg.data)
    data[0] ^= 0x5A
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(data), dlc=8)


def test_bad_frames_are_counted_by_reason_and_rejected_never_a_crash(path, db):
    plant = make_plant(path, db)
    enc = E2EEncoder(db)
    last = steering(enc, 0.005)
    plant.on_frame(last, 0.0)
    bad = [
        lambda last: corrupt_crc(steering(enc, 0.005)),  # uses up a counter value: the next good one is +2, fine
        lambda last: last,  # the previous frame again: stale counter
        lambda last: can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(last.data[:7]), dlc=7),
        lambda last: can.Message(arbitration_id=0x5AA, is_extended_id=False, data=bytes(8), dlc=8),
        # a 29-bit ID: not in the DBC
        lambda last: can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8), dlc=8),
        lambda last: can.Message(arbitration_id=0x100, is_remote_frame=True, is_extended_id=False, dlc=8),
        lambda last: can.Message(arbitration_id=0x100, is_error_frame=True, is_extended_id=False),
        lambda last: object(),  # not even a message
    ]
    for make in bad:
        plant.on_frame(make(last), 0.0)
        last = steering(enc, 0.005)
        plant.on_frame(last, 0.0)  # a good frame in between: no streak
    st = plant.stats
    assert st.rejects == {"bad_crc": 1, "stale_counter": 1, "wrong_dlc": 1, "unknown_id": 3, "not_data": 2}
    assert st.frames_rejected == 8 and st.failsafe_events == 0 and st.commands_accepted == 9
    assert st.frames_lost == 1  # the counter value the corrupted frame used
    status = by_name(db, plant.step(0, 0.0), "PLANT_STATUS")  # the first step's heartbeat reports the count
    assert status[0]["FRAMES_REJECTED"] == 8 and status[0]["NODE_STATE"] == NodeState.RUNNING


def counter_jumps(enc):
    return [steering(enc, 0.0, counter=c) for c in (0, 5, 10, 0)]


@pytest.mark.parametrize(
    "make_bad, reason",
    [
        (lambda enc, first: [corrupt_crc(steering(enc, 0.0)) for _ in range(3)], "BAD_CRC"),
        (lambda enc, first: [first] * 3, "STALE_COUNTER"),
        (lambda enc, first: counter_jumps(enc)[1:], "COUNTER_JUMP"),
        (lambda enc, first: [can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(first.data[:6]),
                                         dlc=6)] * 3, "WRONG_DLC"),
    ],
)
def test_three_rejected_commands_in_a_row_latch_the_failsafe_with_their_reason(path, db, make_bad, reason):
    plant = make_plant(path, db)
    enc = E2EEncoder(db)
    first = steering(enc, 0.0, counter=0)
    plant.step(0, 0.0)
    plant.on_frame(first, 0.0)
    bad = make_bad(enc, first)
    for m in bad[:2]:
        plant.on_frame(m, 0.0)
    assert plant.state == NodeState.RUNNING  # two in a row are tolerated
    plant.on_frame(bad[2], 0.0)
    assert plant.state == NodeState.FAILSAFE and plant.failsafe_reason.name == reason
    status = by_name(db, plant.step(1, DT), "PLANT_STATUS")[0]
    assert status["NODE_STATE"] == NodeState.FAILSAFE and FailsafeReason(status["FAILSAFE_REASON"]).name == reason


def test_tracking_limit_latches_the_failsafe(path, db):
    plant = make_plant(path, db, config=PlantConfig(tracking_limit_m=1e-3))
    enc = E2EEncoder(db)
    for k in range(500):
        plant.step(k, k * DT)
        plant.on_frame(steering(enc, 0.05, step=k), k * DT)
        if plant.state == NodeState.FAILSAFE:
            break
    assert plant.failsafe_reason == FailsafeReason.TRACKING_LIMIT and abs(plant.e_y_m) > 1e-3


def test_commands_beyond_the_angle_limit_are_applied_and_counted(path, db):
    plant = make_plant(path, db)
    enc = E2EEncoder(db)
    plant.step(0, 0.0)
    plant.on_frame(steering(enc, 0.6), 0.0)
    plant.step(1, DT)
    assert plant.stats.limit_violations == 1 and plant.delta_applied_rad == pytest.approx(0.6)


def test_plant_pose_offsets_the_cg_along_the_path_normal(path, db):
    plant = make_plant(path, db)
    plant.step(0, 0.0)
    xp, yp, hp = (float(v) for v in path.pose_at(0.0))
    assert plant.pose(0) == pytest.approx((xp, yp, hp))
    plant.x = np.array([0.0, 0.0, 0.01, 0.5])  # e_y at the preview point, heading error
    x, y, psi = plant.pose(0)
    y_cg = 0.5 - plant.preview_distance_m * 0.01
    assert (x, y) == pytest.approx((xp - y_cg * math.sin(hp), yp + y_cg * math.cos(hp)))
    assert psi == pytest.approx(hp + 0.01)


# -- state machine: RIG_CONTROL, RIG_SYNC ---------------------------------------------------------


_SIGNERS: dict = {}


def control(enc, command, run_id=7):
    """A RIG_CONTROL frame signed for run ``run_id`` (one freshness counter per run and encoder)."""
    signer = _SIGNERS.setdefault((id(enc), run_id), SecOCSigner(enc.db, control_key(run_id=run_id)))
    return enc.encode("RIG_CONTROL", signer.sign({"COMMAND": command}))


def test_rig_control_drives_the_state_machine_and_foreign_runs_are_ignored(path, db):
    plant = PlantNode(path=path, speed_mps=V, db=db, control_key=control_key(run_id=7))
    rig = E2EEncoder(db)
    assert names(db, plant.step(0, 0.0)) == ["PLANT_STATUS"]  # READY: heartbeat only, nothing integrates
    plant.on_frame(control(rig, "START", run_id=8), 0.0)
    assert plant.state == NodeState.READY and plant.stats.foreign_commands == 1
    assert plant.stats.control_rejects["bad_mac"] == 1
    plant.on_frame(control(rig, "START"), 0.0)
    assert plant.state == NodeState.RUNNING
    frames = plant.step(5, 0.005)  # first running slot: run step 0
    assert by_name(db, frames, "TRACKING_STATE")[0]["STEP"] == 0
    assert by_name(db, frames, "PLANT_STATUS")[0]["NODE_STATE"] == NodeState.RUNNING
    plant.on_frame(control(rig, "STOP"), 0.006)
    assert plant.state == NodeState.STOPPED and names(db, plant.step(6, 0.006)) == ["PLANT_STATUS"]
    plant.on_frame(control(rig, "RESET"), 0.007)
    assert plant.state == NodeState.READY and plant.run_step == -1 and not plant.x.any()
    # the orchestrator repeats its command every 100 ms: repetitions change nothing
    plant.on_frame(control(rig, "START"), 0.1)
    plant.step(7, 0.1)
    plant.on_frame(control(rig, "START"), 0.2)
    assert plant.state == NodeState.RUNNING and plant.run_step == 0
    plant.on_frame(control(rig, "STOP"), 0.3)
    plant.on_frame(control(rig, "RESET"), 0.4)
    plant.on_frame(control(rig, "RESET"), 0.5)
    assert plant.state == NodeState.READY


def test_rig_sync_frame_count_is_checked(path, db):
    plant = make_plant(path, db)
    gw = E2EEncoder(db)
    enc = E2EEncoder(db)
    plant.step(0, 0.0)
    plant.on_frame(steering(enc, 0.0), 0.0)
    plant.on_frame(gw.encode("RIG_SYNC", {"STEP": 0, "FRAMES": 1}), 0.0)
    assert plant.synced_step == 0 and plant.state == NodeState.RUNNING
    plant.on_frame(gw.encode("RIG_SYNC", {"STEP": 1, "FRAMES": 1}), 0.0)  # announced 1, got 0
    assert plant.stats.sync_mismatches == 1 and plant.failsafe_reason == FailsafeReason.BUS_ERROR


# -- ECU ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("controller", ["cdob_pid", "pid", "cdob", "smith"])
def test_ecu_command_equals_make_controller_on_the_same_inputs(path, db, controller):
    # The same object does the same arithmetic: bit-for-bit equal to a controller from the factory
    # fed the decoded (quantized) e_y and the path curvature at s = V n dt.
    ecu = make_ecu(path, db, controller=controller, known_delay_steps=3)
    ref = make_controller(controller, speed_mps=V, config=ControllerConfig(dt_s=DT), known_delay_steps=3)
    enc = E2EEncoder(db)
    rng = np.random.default_rng(1)
    e_y = 0.0
    for k in range(400):
        if k % 4:  # every fourth step no input: held
            msg = tracking(enc, rng.normal(0, 0.02), step=k)
            ecu.on_frame(msg, k * DT)
            e_y = decode(db, msg)[1]["E_Y"]
        frames = ecu.step(k, k * DT)
        u = float(ref.update(e_y, path.curvature_at(V * (k * DT))))
        assert ecu.command_rad == u
        cmd = by_name(db, frames, "STEERING_CMD")[0]
        assert cmd["MODE"] == {"cdob_pid": 2, "pid": 1, "cdob": 3, "smith": 4}[controller]
        assert abs(cmd["DELTA_F"] - u) <= 5e-6 + 1e-12  # half a DELTA_F step
    # 100 steps without input, of which step 0 comes before the first input (not a hold)
    assert ecu.stats.input_holds == 99 and ecu.stats.failsafe_events == 0


def test_ecu_step_is_its_run_step_and_command_step_is_the_input_step(path, db):
    # STEERING_CMD.STEP is the TRACKING_STATE.STEP of the e_y used (DBC definition); 0 before any.
    ecu = make_ecu(path, db)
    enc = E2EEncoder(db)
    d = 5
    prev = 0.0
    for k in range(200):
        if k >= d:
            ecu.on_frame(tracking(enc, 0.001, step=k - d), (500 + k) * DT)
        frames = ecu.step(500 + k, (500 + k) * DT)  # the shell's slot 500 is run step 0
        assert names(db, frames)[-1] == "STEERING_CMD"
        cmd = by_name(db, frames, "STEERING_CMD")[0]
        assert cmd["STEP"] == (k - d if k >= d else 0)
        # the rate is (u[n] - u[n-1]) / dt, to within the DELTA_F_RATE step (1e-4 rad/s) / 2
        assert abs(cmd["DELTA_F_RATE"] - (ecu.command_rad - prev) / DT) <= 5e-5 + 1e-9
        prev = ecu.command_rad
    assert ecu.run_step == 199


def test_ecu_freshness_watch_latches_and_ramps_the_command_to_zero(path, db):
    ecu = make_ecu(path, db, controller="pid")
    enc = E2EEncoder(db)
    outs = []
    for k in range(100):
        if k < 30:
            ecu.on_frame(tracking(enc, -0.05, step=k), k * DT)  # steer left hard-ish
        outs.append(ecu.step(k, k * DT))
    # input last accepted at t_29; stale when older than 20 ms: step 50 (21 ms)
    assert ecu.stats.failsafe_step == 50 and ecu.stats.failsafe_reason == "INPUT_TIMEOUT"
    status = by_name(db, outs[50], "ECU_STATUS")[0]
    assert status["NODE_STATE"] == NodeState.FAILSAFE and status["FAILSAFE_REASON"] == FailsafeReason.INPUT_TIMEOUT
    cmds = [by_name(db, o, "STEERING_CMD")[0] for o in outs]
    assert all(c["MODE"] == ControllerMode.FAILSAFE for c in cmds[50:])
    assert cmds[49]["MODE"] == ControllerMode.PID
    u49 = cmds[49]["DELTA_F"]
    assert u49 > 0.002
    for j, c in enumerate(cmds[50:60], start=1):  # ramp at 1 rad/s: 1e-3 rad per step
        assert c["DELTA_F"] == pytest.approx(max(u49 - 1e-3 * j, 0.0), abs=1e-5)
    assert cmds[-1]["DELTA_F"] == 0.0


def test_ecu_runs_on_zero_error_until_the_first_input_within_the_startup_timeout(path, db):
    ecu = make_ecu(path, db, config=EcuConfig(startup_timeout_s=0.1))
    ref = make_controller("cdob_pid", speed_mps=V, config=ControllerConfig(dt_s=DT))
    for k in range(150):
        frames = ecu.step(k, k * DT)
        if k <= 100:
            assert ecu.state == NodeState.RUNNING
            # the curvature at the ECU's station s = V (k dt), computed in that order as the ECU does
            assert ecu.command_rad == float(ref.update(0.0, path.curvature_at(V * (k * DT))))
    assert ecu.stats.failsafe_step == 101
    assert by_name(db, frames, "STEERING_CMD")[0]["MODE"] == ControllerMode.FAILSAFE


def test_ecu_measured_curvature_uses_rho_ref_and_watches_it(path, db):
    ecu = make_ecu(path, db, controller="cdob_pid", curvature_source="measured")
    ref = make_controller("cdob_pid", speed_mps=V, config=ControllerConfig(dt_s=DT))
    enc = E2EEncoder(db)
    for k in range(60):
        ecu.on_frame(tracking(enc, 0.0, step=k), k * DT)
        if k < 20:
            aux = enc.encode("TRACKING_AUX", {"RHO_REF": 0.01, "CMD_SEQ": 0, "CMD_AGE": 511, "STEP": k})
            ecu.on_frame(aux, k * DT)
        ecu.step(k, k * DT)
        if k < 20:
            assert ecu.command_rad == float(ref.update(0.0, 0.01))
    # TRACKING_AUX stopped after step 19: it is the stale input (21 ms at step 40)
    assert ecu.stats.failsafe_step == 40 and ecu.failsafe_reason == FailsafeReason.INPUT_TIMEOUT


def test_ecu_rejected_tracking_frames_in_a_row_latch_bad_crc(path, db):
    ecu = make_ecu(path, db)
    enc = E2EEncoder(db)
    ecu.step(0, 0.0)
    for _ in range(3):
        ecu.on_frame(corrupt_crc(tracking(enc, 0.0, 0)), 0.0)
    assert ecu.failsafe_reason == FailsafeReason.BAD_CRC and ecu.stats.rejects == {"bad_crc": 3}


def test_ecu_heartbeat_every_100_ms(path, db):
    ecu = make_ecu(path, db, config=EcuConfig(startup_timeout_s=5.0))
    n = sum(names(db, ecu.step(k, k * DT)).count("ECU_STATUS") for k in range(1000))
    assert n == 10


def test_from_scenario_reads_the_tables(db):
    sc = parse_scenario({"name": "s", "path": {"maneuver": "single_lane_change"}, "controller": {"name": "smith"},
                         "delay": {"fwd_s": 0.05, "back_s": 0.02}, "plant": {"command_timeout_s": 0.05},
                         "ecu": {"input_timeout_s": 0.04, "startup_timeout_s": 0.5}})
    plant = PlantNode.from_plan(plan_run(sc), db=db)
    ecu = EcuNode.from_plan(plan_run(sc), db=db)
    assert plant.config.command_timeout_s == 0.05
    assert plant.n_steps == math.ceil(round((plant.path.length_m / 10 + 3) / DT, 6))
    assert ecu.config.input_timeout_s == 0.04 and ecu.controller.delay_steps == 70


# -- [plant] / [ecu] / [rig] tables -----------------------------------------------------------------


@pytest.mark.parametrize(
    "parse, table, match",
    [
        (parse_plant_table, {"command_timeout_s": 0}, r"\[plant\].command_timeout_s must be > 0"),
        (parse_plant_table, {"command_timeout_s": "fast"}, r"must be a number"),
        (parse_plant_table, {"max_consecutive_rejects": 0}, r"max_consecutive_rejects must be within 1..1000"),
        (parse_plant_table, {"max_delta_counter": 15}, r"max_delta_counter must be within 1..14"),
        (parse_plant_table, {"startup_timeout_s": 0.01}, r"startup_timeout_s must not be shorter"),
        (parse_plant_table, {"timeout": 1}, r"\[plant\]: unknown key\(s\) timeout"),
        (parse_ecu_table, {"input_timeout_s": -1}, r"\[ecu\].input_timeout_s must be > 0"),
        (parse_ecu_table, {"tracking_limit_m": 1}, r"unknown key\(s\) tracking_limit_m"),
        (parse_rig_table, {"clock": "wall"}, r"\[rig\].clock must be one of realtime, lockstep"),
        (parse_rig_table, {"duration_s": 0}, r"duration_s must be > 0"),
    ],
)
def test_node_tables_reject_bad_values_with_the_key_named(parse, table, match):
    with pytest.raises(ConfigError, match=match):
        parse(table)


def test_config_dataclasses_validate_too():
    with pytest.raises(ConfigError, match="max_delta_counter"):
        PlantConfig(max_delta_counter=0)
    with pytest.raises(ConfigError, match="startup_timeout_s"):
        EcuConfig(input_timeout_s=2.0, startup_timeout_s=1.0)


def test_rig_setup_warns_about_a_timeout_below_the_jitter_spread():
    sc = parse_scenario({"name": "s", "path": {"maneuver": "single_lane_change"},
                         "gateway": {"fwd": {"kind": "uniform", "min_s": 0.0, "max_s": 0.05}}})
    setup = plan_run(sc)
    assert any("[plant].command_timeout_s" in w for w in setup.warnings)
    assert not any("[ecu]" in w for w in setup.warnings)
    assert plan_run(parse_scenario({"name": "s", "path": {"maneuver": "single_lane_change"}})).warnings == ()
