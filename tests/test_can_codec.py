"""The DBC and the E2E codec: layout rules, round trips across every signal's range."""

import math
import os
import random
from pathlib import Path

import pytest

from hil.can import e2e
from hil.can.codec import (
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    E2EEncoder,
    cycle_time_s,
    decode_payload,
    default_dbc_path,
    e2e_layout,
    encode_payload,
    load_dbc,
    quantization_step,
)
from hil.can.enums import ControllerMode, FailsafeReason, NodeState, RigCommand
from hil.errors import DbcError

REPO = Path(__file__).resolve().parent.parent
NODES = {"ECU", "PLANT", "GATEWAY", "LOGGER", "RIG"}
REQUIRED = {
    "STEERING_CMD": ({"DELTA_F", "DELTA_F_RATE", "MODE", "STEP"}, 1),
    "TRACKING_STATE": ({"E_Y", "DPSI_P", "STEP"}, 1),
    "TRACKING_AUX": ({"RHO_REF", "CMD_SEQ", "CMD_AGE", "STEP"}, 1),
    "ACTUATOR_STATE": ({"DELTA_APPLIED", "V", "STEP"}, 10),
    "VEHICLE_STATE": ({"BETA", "R", "PSI"}, 10),
    "VEHICLE_POSE": ({"X", "Y"}, 10),
    "PATH_PROGRESS": ({"S", "STEP", "PATH_DONE"}, 10),
    "RIG_CONTROL": ({"COMMAND", "FRESHNESS", "MAC"}, 100),
    "ECU_STATUS": ({"NODE_STATE", "FAILSAFE_REASON", "DEADLINE_MISSES"}, 100),
    "PLANT_STATUS": ({"NODE_STATE", "FAILSAFE_REASON", "DEADLINE_MISSES"}, 100),
    "GATEWAY_STATUS": ({"NODE_STATE", "FAILSAFE_REASON", "DEADLINE_MISSES"}, 100),
}


@pytest.fixture(scope="module")
def db():
    return load_dbc()


def test_repo_dbc_is_the_package_dbc():
    # One source: dbc/hil.dbc is a link to the package data file.
    assert (REPO / "dbc" / "hil.dbc").resolve() == default_dbc_path()
    assert os.path.islink(REPO / "dbc" / "hil.dbc")


def test_load_dbc_from_repo_path_equals_default(db):
    other = load_dbc(REPO / "dbc" / "hil.dbc")
    assert [m.name for m in other.messages] == [m.name for m in db.messages]


def test_missing_dbc_is_a_dbc_error(tmp_path):
    with pytest.raises(DbcError, match="not found"):
        load_dbc(tmp_path / "nope.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc")
    with pytest.raises(DbcError):
        load_dbc(bad)


def test_required_messages_signals_and_cycle_times(db):
    for name, (signals, cycle_ms) in REQUIRED.items():
        msg = db.get_message_by_name(name)
        assert signals <= {s.name for s in msg.signals}, name
        assert msg.cycle_time == cycle_ms, name


def test_every_frame_is_classic_8_byte_11_bit_commented_e2e_protected(db):
    assert {n.name for n in db.nodes} == NODES
    ids = [m.frame_id for m in db.messages]
    assert len(set(ids)) == len(ids)
    for msg in db.messages:
        assert not msg.is_extended_frame and 0 <= msg.frame_id <= 0x7FF, msg.name
        assert msg.length == 8 and not msg.is_fd, msg.name
        assert msg.comment, msg.name
        assert set(msg.senders) <= NODES and len(msg.senders) == 1, msg.name
        assert cycle_time_s(msg) is not None, msg.name
        layout = e2e_layout(msg)
        assert layout is not None and layout.crc_offset_bits == 0 and layout.counter_offset_bits == 8
        for sig in msg.signals:
            assert sig.comment, f"{msg.name}.{sig.name} lacks a comment"
            assert set(sig.receivers) <= NODES
            if sig.scale != 1:
                assert sig.unit, f"{msg.name}.{sig.name} has a scale but no unit"


def test_dbc_ranges_are_representable(db):
    # A DBC range wider than the raw field would make encoding of its ends overflow.
    for msg in db.messages:
        for sig in msg.signals:
            raw_min = -(2 ** (sig.length - 1)) if sig.is_signed else 0
            raw_max = 2 ** (sig.length - 1) - 1 if sig.is_signed else 2**sig.length - 1
            lo, hi = raw_min * sig.scale + sig.offset, raw_max * sig.scale + sig.offset
            tol = abs(sig.scale) * 1e-6
            assert sig.minimum >= lo - tol and sig.maximum <= hi + tol, f"{msg.name}.{sig.name}"


def test_quantization_meets_the_rig_resolution_targets(db):
    # The lockstep comparison with the offline simulator is "within the DBC quantization";
    # these are the resolutions docs/can.md promises.
    q = lambda m, s: quantization_step(db.get_message_by_name(m), s)  # noqa: E731
    assert q("STEERING_CMD", "DELTA_F") <= 1e-5
    # E_Y: one bit through the PID's filtered derivative, k_d q / (tau + dt), must stay below the
    # steering-rate limit over one step: q <= rate dt (tau + dt) / k_d = 1e-3 * 2e-3 / 0.194 = 1e-5 m;
    # the DBC keeps a 10x margin.
    assert q("TRACKING_STATE", "E_Y") <= 1e-6
    assert q("TRACKING_AUX", "RHO_REF") <= 1e-6
    steer = db.get_message_by_name("STEERING_CMD").get_signal_by_name("DELTA_F")
    assert steer.minimum <= -0.6 and steer.maximum >= 0.6
    ey = db.get_message_by_name("TRACKING_STATE").get_signal_by_name("E_Y")
    assert ey.minimum <= -8 and ey.maximum >= 8  # the plant's tracking limit (fail-safe) is 8 m


def test_cyclic_frame_rate_fits_the_bus_throughput_goal(db):
    # Every segment carries at most all cyclic frames; the embedded bus is benchmarked for
    # >= 4,000 frames/s with zero loss (a 500 kbit/s bus at full load), which must cover it.
    rate_hz = sum(1.0 / cycle_time_s(m) for m in db.messages)
    assert rate_hz <= 4000.0, rate_hz


def _test_points(sig, rng, n_random=25):
    """Physical test values of a signal: both ends, zero if inside, and random values."""
    lo, hi = float(sig.minimum), float(sig.maximum)
    pts = [lo, hi] + [rng.uniform(lo, hi) for _ in range(n_random)]
    if lo < 0 < hi:
        pts.append(0.0)
    return pts


def test_every_message_round_trips_across_its_range(db):
    # cantools rounds to the nearest raw value, so the decoded value is within half a
    # quantization step of the input; 1e-9 relative slack covers float rounding of scale*raw.
    rng = random.Random(2024)
    for msg in db.messages:
        free = [s for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        columns = {s.name: _test_points(s, rng) for s in free}
        n = max(len(v) for v in columns.values())
        for i in range(n):
            values = {name: pts[i % len(pts)] for name, pts in columns.items()}
            for s in free:
                if s.scale == 1 and s.offset == 0:
                    values[s.name] = round(values[s.name])
            counter = i % e2e.COUNTER_MODULO
            data = encode_payload(msg, values, counter)
            assert len(data) == msg.length
            out = decode_payload(msg, data)
            assert out[COUNTER_SIGNAL] == counter
            assert e2e_layout(msg).check(data)
            for s in free:
                tol = abs(s.scale) / 2 * (1 + 1e-9) + 1e-12
                assert abs(out[s.name] - values[s.name]) <= tol, (msg.name, s.name, values[s.name], out[s.name])


def test_encoder_counts_0_to_14_and_wraps(db):
    enc = E2EEncoder(db)
    sig = {"NODE_STATE": NodeState.RUNNING, "FAILSAFE_REASON": 0, "DEADLINE_MISSES": 0,
           "FRAMES_REJECTED": 0, "WAKE_LATENCY_MAX": 0.0}
    seen = [decode_payload(enc.message("ECU_STATUS"), enc.encode("ECU_STATUS", sig).data)["COUNTER"]
            for _ in range(32)]
    assert seen == [i % 15 for i in range(32)]
    assert enc.next_counter("ECU_STATUS") == 32 % 15
    enc.reset()
    assert enc.next_counter("ECU_STATUS") == 0


def test_explicit_counter_does_not_advance_the_encoder(db):
    enc = E2EEncoder(db)
    sig = {"COMMAND": "START", "FRESHNESS": 3, "MAC": 99}
    frame = enc.encode("RIG_CONTROL", sig, counter=7)
    assert decode_payload(enc.message("RIG_CONTROL"), frame.data)["COUNTER"] == 7
    assert enc.next_counter("RIG_CONTROL") == 0
    assert frame.arbitration_id == 0x010 and not frame.is_extended_id and frame.dlc == 8


def test_enum_names_and_ints_encode_alike(db):
    enc = E2EEncoder(db)
    base = {"DELTA_F": 0.01, "DELTA_F_RATE": 0.0, "STEP": 5}
    a = enc.encode("STEERING_CMD", {**base, "MODE": "MCDOB_PID"}, counter=1).data
    b = enc.encode("STEERING_CMD", {**base, "MODE": ControllerMode.MCDOB_PID}, counter=1).data
    assert a == b


@pytest.mark.parametrize(
    "signals, match",
    [
        ({"MODE": 1, "DELTA_F": 0.7, "DELTA_F_RATE": 0.0, "STEP": 0}, "DELTA_F"),
        ({"MODE": 1, "DELTA_F": math.nan, "DELTA_F_RATE": 0.0, "STEP": 0}, "not finite"),
        ({"MODE": 1, "DELTA_F": 0.1, "STEP": 0}, "missing"),
        ({"MODE": 1, "DELTA_F": 0.1, "DELTA_F_RATE": 0.0, "STEP": 0, "FOO": 1}, "unknown"),
        ({"MODE": 1, "DELTA_F": 0.1, "DELTA_F_RATE": 0.0, "STEP": 0, "CRC8": 1}, "E2E-managed"),
        ({"MODE": "TURBO", "DELTA_F": 0.1, "DELTA_F_RATE": 0.0, "STEP": 0}, "TURBO"),
        ({"MODE": 1, "DELTA_F": "x", "DELTA_F_RATE": 0.0, "STEP": 0}, "no value named"),
    ],
)
def test_bad_values_raise_dbc_error(db, signals, match):
    with pytest.raises(DbcError, match=match):
        E2EEncoder(db).encode("STEERING_CMD", signals)


def test_bad_counter_and_unknown_message_raise_dbc_error(db):
    enc = E2EEncoder(db)
    sig = {"COMMAND": 0, "FRESHNESS": 0, "MAC": 0}
    for bad in (15, -1, 1.5):
        with pytest.raises(DbcError, match="counter"):
            enc.encode("RIG_CONTROL", sig, counter=bad)
    with pytest.raises(DbcError, match="NOPE"):
        enc.encode("NOPE", sig)


def test_clip_saturates_at_the_dbc_range(db):
    enc = E2EEncoder(db, clip=True)
    sig = {"MODE": 1, "DELTA_F": 5.0, "DELTA_F_RATE": -9.0, "STEP": 0}
    out = decode_payload(enc.message("STEERING_CMD"), enc.encode("STEERING_CMD", sig).data)
    delta = enc.message("STEERING_CMD").get_signal_by_name("DELTA_F")
    rate = enc.message("STEERING_CMD").get_signal_by_name("DELTA_F_RATE")
    assert out["DELTA_F"] == pytest.approx(delta.maximum, abs=delta.scale / 2)
    assert out["DELTA_F_RATE"] == pytest.approx(rate.minimum, abs=rate.scale / 2)


@pytest.mark.parametrize(
    "enum_cls, message, signal",
    [
        (RigCommand, "RIG_CONTROL", "COMMAND"),
        (ControllerMode, "STEERING_CMD", "MODE"),
        (NodeState, "ECU_STATUS", "NODE_STATE"),
        (NodeState, "PLANT_STATUS", "NODE_STATE"),
        (NodeState, "GATEWAY_STATUS", "NODE_STATE"),
        (NodeState, "LOGGER_STATUS", "NODE_STATE"),
        (FailsafeReason, "ECU_STATUS", "FAILSAFE_REASON"),
        (FailsafeReason, "PLANT_STATUS", "FAILSAFE_REASON"),
        (FailsafeReason, "GATEWAY_STATUS", "FAILSAFE_REASON"),
        (FailsafeReason, "LOGGER_STATUS", "FAILSAFE_REASON"),
    ],
)
def test_python_enums_equal_the_dbc_value_tables(db, enum_cls, message, signal):
    choices = db.get_message_by_name(message).get_signal_by_name(signal).choices
    assert {int(k): str(v) for k, v in choices.items()} == {int(e): e.name for e in enum_cls}


def test_the_applied_command_sentinels_are_the_dbcs(db):
    from hil.can.enums import CMD_AGE_NONE, CMD_SEQ_MODULO

    aux = db.get_message_by_name("TRACKING_AUX")
    assert aux.get_signal_by_name("CMD_AGE").maximum == CMD_AGE_NONE
    assert aux.get_signal_by_name("CMD_SEQ").maximum + 1 == CMD_SEQ_MODULO


def test_one_checked_pass_packs_what_cantools_strict_two_pass_packing_does(db):
    # encode_payload checks ranges itself and packs once, writing the CRC into its byte (Profile 1:
    # one whole unsigned byte, so the byte is the raw value). Claim: byte for byte what cantools'
    # own strict packing gives (CRC over the payload with CRC = 0, then packed as a signal), and
    # refused exactly where cantools' strict check refuses -- at and just past the range edges too.
    import cantools

    def reference(msg, values, counter):
        v = dict(values)
        layout = e2e_layout(msg)
        v[COUNTER_SIGNAL], v[CRC_SIGNAL] = counter, 0
        v[CRC_SIGNAL] = layout.crc(bytes(msg.encode(v, strict=True)))
        return bytes(msg.encode(v, strict=True))

    rng = random.Random(7)
    for msg in db.messages:
        free = [s for s in msg.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        for _ in range(400):
            values = {}
            for s in free:
                bit, r = abs(s.scale), rng.random()
                if s.choices and r < 0.25:
                    values[s.name] = str(rng.choice(list(s.choices.values())))
                elif r < 0.4:
                    values[s.name] = s.minimum - bit * rng.choice([1e-7, 1e-3, 1.0])
                elif r < 0.55:
                    values[s.name] = s.maximum + bit * rng.choice([1e-7, 1e-3, 1.0])
                else:
                    values[s.name] = rng.uniform(s.minimum, s.maximum)
            counter = rng.randrange(e2e.COUNTER_MODULO)
            try:
                want = reference(msg, values, counter)
            except cantools.database.errors.EncodeError:
                want = None
            if want is None:
                with pytest.raises(DbcError):
                    encode_payload(msg, values, counter)
            else:
                assert encode_payload(msg, values, counter) == want, (msg.name, values)
