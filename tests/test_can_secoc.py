"""SecOC on RIG_CONTROL, and the nodes' defences: forged, replayed and foreign frames never take a node over."""

import random

import can
import pytest

from hil.can.codec import E2EEncoder, decode_payload, load_dbc
from hil.can.enums import FailsafeReason, NodeState
from hil.can.secoc import ACCEPT_WINDOW, MAC_BITS, SecOCSigner, SecOCVerifier, control_key
from hil.paths import get_path
from hil.scenario import PlantConfig, parse_scenario, plan_run
from hil.rig.ecu import EcuNode
from hil.rig.plant import PlantNode

DB = load_dbc()
SECRET = b"0123456789abcdef0123456789abcdef"
KEY = control_key(SECRET)
MSG = DB.get_message_by_name("RIG_CONTROL")


def signed(enc, signer, command):
    frame = enc.encode("RIG_CONTROL", signer.sign({"COMMAND": command}))
    v = decode_payload(MSG, frame.data)
    return frame, v


def test_layout_has_freshness_and_a_32_bit_mac_after_the_e2e_header():
    sigs = {s.name: (s.start, s.length) for s in MSG.signals}
    assert sigs == {"CRC8": (0, 8), "COUNTER": (8, 4), "COMMAND": (12, 4), "FRESHNESS": (16, 16), "MAC": (32, 32)}
    assert MAC_BITS == 32


def test_authentic_frames_verify_in_order_and_each_only_once():
    enc, signer, ver = E2EEncoder(DB), SecOCSigner(DB, KEY), SecOCVerifier(DB, KEY)
    frames = [signed(enc, signer, c) for c in (1, 1, 2, 3, 1)]
    for frame, v in frames:
        assert ver.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) is None
    for frame, v in frames:  # replays: the freshness has moved on
        assert ver.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) == "stale_freshness"
    assert ver.rejects == {"bad_mac": 0, "stale_freshness": 5} and ver.freshness == 5 and ver.accepted == 5


def test_every_bit_flip_of_the_authenticated_fields_and_another_key_fail():
    enc, signer = E2EEncoder(DB), SecOCSigner(DB, KEY)
    frame, v = signed(enc, signer, 1)
    data = bytes(frame.data)
    for bit in range(12, 64):  # COMMAND, FRESHNESS, MAC (the E2E header is the CRC's job)
        ver = SecOCVerifier(DB, KEY)
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        fv = decode_payload(MSG, bytes(flipped))
        assert ver.verify(bytes(flipped), fv["FRESHNESS"], fv["MAC"]) is not None, bit
    other = SecOCVerifier(DB, control_key(b"another secret of the same size!"))
    assert other.verify(data, v["FRESHNESS"], v["MAC"]) == "bad_mac"
    by_id = SecOCVerifier(DB, control_key(run_id=7))
    assert by_id.verify(data, v["FRESHNESS"], v["MAC"]) == "bad_mac"


def test_a_frame_of_one_segment_replayed_on_the_other_fails_its_mac():
    # per-segment keys: the other segment's frame may be fresher than the last one here
    enc = E2EEncoder(DB)
    ecu_signer = SecOCSigner(DB, control_key(SECRET, segment="ecu"))
    plant_signer = SecOCSigner(DB, control_key(SECRET, segment="plant"))
    plant = SecOCVerifier(DB, control_key(SECRET, segment="plant"))
    frame, v = signed(enc, plant_signer, 1)
    assert plant.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) is None
    for _ in range(3):
        frame, v = signed(enc, ecu_signer, 2)  # FV 1, 2, 3 on the ECU segment: 2 and 3 are fresh here
        assert plant.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) == "bad_mac" or v["FRESHNESS"] == 1
    assert plant.accepted == 1


def test_freshness_rebuilds_across_the_16_bit_wrap_within_the_window():
    enc, signer, ver = E2EEncoder(DB), SecOCSigner(DB, KEY), SecOCVerifier(DB, KEY)
    signer.freshness = ver.freshness = 65530
    for _ in range(20):
        frame, v = signed(enc, signer, 1)
        assert ver.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) is None
    assert ver.freshness == 65550
    signer.freshness += ACCEPT_WINDOW  # a jump beyond the window is refused
    frame, v = signed(enc, signer, 1)
    assert ver.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) == "stale_freshness"


def test_random_forgeries_are_all_refused():
    rng = random.Random(3)
    ver = SecOCVerifier(DB, KEY)
    enc = E2EEncoder(DB)
    for _ in range(5000):
        frame = enc.encode("RIG_CONTROL", {"COMMAND": rng.choice([1, 2, 3]), "FRESHNESS": rng.getrandbits(16),
                                           "MAC": rng.getrandbits(32)})
        v = decode_payload(MSG, frame.data)
        assert ver.verify(bytes(frame.data), v["FRESHNESS"], v["MAC"]) is not None
    assert sum(ver.rejects.values()) == 5000 and ver.freshness == 0


def test_without_a_key_the_mac_is_zero_and_freshness_still_counts():
    signer = SecOCSigner(DB, None)
    assert signer.sign({"COMMAND": 1}) == {"COMMAND": 1, "FRESHNESS": 1, "MAC": 0}
    assert control_key() is None and control_key(SECRET) != control_key(run_id=1)
    with pytest.raises(ValueError):
        SecOCVerifier(DB, None)


# -- nodes ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def path():
    return get_path("single_lane_change")


def plant_node(path, key=KEY, **kw):
    return PlantNode(path=path, speed_mps=10.0, db=DB, control_key=key, **kw)


def test_a_forged_or_replayed_rig_control_changes_nothing_and_is_counted(path):
    plant = plant_node(path)
    rig, forger = E2EEncoder(DB), E2EEncoder(DB)
    signer, fake = SecOCSigner(DB, KEY), SecOCSigner(DB, control_key(b"the forger's guess at the secret"))
    plant.step(0, 0.0)
    start, _ = signed(rig, signer, "START")
    plant.on_frame(signed(forger, fake, "START")[0], 0.001)
    assert plant.state == NodeState.READY
    plant.on_frame(start, 0.002)
    assert plant.state == NodeState.RUNNING
    plant.on_frame(signed(forger, fake, "STOP")[0], 0.003)
    stop = can.Message(arbitration_id=start.arbitration_id, is_extended_id=False, data=bytes(start.data))
    plant.on_frame(stop, 0.004)  # the START replayed
    assert plant.state == NodeState.RUNNING
    st = plant.stats
    assert st.foreign_commands == 3 and st.control_rejects == {"bad_mac": 2, "stale_freshness": 1}
    # refused before the E2E check: the forgeries did not disturb the authentic alive counters
    assert st.frames_rejected == 0 and st.frames_accepted == 1


def test_a_reset_never_clears_a_latched_failsafe_forged_or_authentic(path):
    plant = plant_node(path, config=PlantConfig(startup_timeout_s=0.02))
    rig, signer = E2EEncoder(DB), SecOCSigner(DB, KEY)
    plant.on_frame(signed(rig, signer, "START")[0], 0.0)
    for k in range(30):
        plant.step(k, k * 1e-3)
    assert plant.state == NodeState.FAILSAFE and plant.failsafe_reason == FailsafeReason.INPUT_TIMEOUT
    plant.on_frame(signed(rig, signer, "RESET")[0], 0.05)  # authentic RESET: refused
    plant.on_frame(signed(rig, signer, "START")[0], 0.06)
    assert plant.state == NodeState.FAILSAFE and plant.stats.resets_refused == 1
    plant.on_frame(signed(rig, signer, "STOP")[0], 0.07)
    plant.on_frame(signed(rig, signer, "RESET")[0], 0.08)
    plant.on_frame(signed(rig, signer, "START")[0], 0.09)
    st = plant.stats
    assert plant.state == NodeState.STOPPED and st.failsafe_reason == "INPUT_TIMEOUT" and st.resets_refused == 2
    fresh = plant_node(path)  # a new run: a new node object
    assert fresh.state == NodeState.READY and fresh.failsafe_reason == FailsafeReason.NONE


def test_a_second_sender_of_a_nodes_own_ids_latches_foreign_sender(path):
    # SocketCAN and the embedded bus never hand a node its own frames, so one with its own ID is someone else's.
    plant = plant_node(path, key=None)
    other = E2EEncoder(DB)
    plant.on_frame(other.encode("TRACKING_STATE", {"E_Y": 0.0, "DPSI_P": 0.0, "STEP": 0}), 0.0)
    assert plant.state == NodeState.READY  # counted now, latched at START
    assert plant.start() and plant.state == NodeState.FAILSAFE
    assert plant.failsafe_reason == FailsafeReason.FOREIGN_SENDER
    st = plant.stats
    assert st.foreign_sender_frames == {"TRACKING_STATE": 1} and st.frames_received == 0

    ecu = EcuNode.from_plan(plan_run(parse_scenario({"name": "t", "path": {"maneuver": "single_lane_change"}})), db=DB)
    ecu.start()
    ecu.step(0, 0.0)
    fake = E2EEncoder(DB).encode("STEERING_CMD", {"MODE": 1, "DELTA_F": 0.3, "DELTA_F_RATE": 0.0, "STEP": 0})
    ecu.on_frame(fake, 0.001)
    assert ecu.state == NodeState.FAILSAFE and ecu.failsafe_reason == FailsafeReason.FOREIGN_SENDER
    assert ecu.stats.foreign_sender_frames == {"STEERING_CMD": 1}



def test_a_forged_steering_command_on_the_plant_segment_latches_the_gateway_and_reaches_the_ecu_as_its_own():
    # On SocketCAN anyone on the plant segment can send STEERING_CMD, which there only the gateway sends.
    from hil.rig.gateway import Gateway
    from hil.scenario import GatewayConfig

    plan = plan_run(parse_scenario({"name": "t", "path": {"maneuver": "single_lane_change"}}))
    gw = Gateway(GatewayConfig.constant(fwd_s=0.0, back_s=0.05), db=DB)
    ecu = EcuNode.from_plan(plan, db=DB)
    ecu.start()
    ecu.step(0, 0.0)
    fake = E2EEncoder(DB).encode("STEERING_CMD", {"MODE": 1, "DELTA_F": 0.3, "DELTA_F_RATE": 0.0, "STEP": 0})
    assert gw.on_frame(fake, "back", 0.001)
    assert gw.foreign_sender_s == 0.001 and gw.stats.back.foreign_sender_frames == {"STEERING_CMD": 1}
    assert ecu.state == NodeState.RUNNING
    for _, msg in gw.due(gw.next_release_s()):  # one back delay later, on the ECU segment
        ecu.on_frame(msg, 0.051)
    assert ecu.state == NodeState.FAILSAFE and ecu.failsafe_reason == FailsafeReason.FOREIGN_SENDER
