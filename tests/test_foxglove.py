"""A run's MCAP opens in Foxglove with no set-up: ``foxglove.*`` channels with Foxglove's own schemas, and a layout.

The log is the rig's plant, ECU and gateway objects in simulated time logged by
``RunLogWriter`` (hil.logs.synth), so every pose the plant sent is known.
Claims: the foxglove channels carry Foxglove's published JSON Schemas byte for
byte in content, every message validates against them, ``/tf`` is exactly the
plant's ``VEHICLE_POSE`` with the latest ``VEHICLE_STATE`` yaw, the path line
strip lies on the scenario's path, the vendored schemas name only fields of the
``foxglove-sdk`` descriptors of the same types, and every topic and message path
of ``docs/foxglove/hil-layout.json`` exists in such a log.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import jsonschema
import mcap.reader
import numpy as np
import pytest

from hil.mcaplog import foxglove as F
from hil.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "foxglove" / "hil-layout.json"
N_STEPS = 400


@pytest.fixture(scope="module")
def log(tmp_path_factory, scenario_toml):
    from hil.logs.synth import simulate_realtime_run

    d = tmp_path_factory.mktemp("fox")
    (d / "s.toml").write_text(scenario_toml("fox_scene"))
    simulate_realtime_run(d / "s.toml", d / "run.mcap", n_steps=N_STEPS, seed=3)
    with open(d / "run.mcap", "rb") as fh:
        reader = mcap.reader.make_reader(fh)
        summary = reader.get_summary()
        msgs = [(ch.topic, sc.name, m.log_time, m.data) for sc, ch, m in reader.iter_messages(log_time_order=False)]
    return d, summary, msgs


def _by_topic(msgs, topic):
    return [(t, json.loads(data)) for top, _, t, data in msgs if top == topic]


def test_foxglove_channels_carry_the_official_schemas_and_every_message_validates(log):
    _, summary, msgs = log
    channels = {c.topic: c for c in summary.channels.values()}
    for topic, name in F.TOPICS.items():
        ch = channels[topic]
        schema = summary.schemas[ch.schema_id]
        assert (schema.name, schema.encoding, ch.message_encoding) == (name, "jsonschema", "json")
        assert json.loads(schema.data) == F.official_schema(name)
        assert json.loads((F.SCHEMA_DIR / f"{name.removeprefix('foxglove.')}.json").read_text()) == json.loads(
            schema.data)
    validators = {n: jsonschema.Draft202012Validator(F.official_schema(n)) for n in set(F.TOPICS.values())}
    for v in validators.values():
        v.check_schema(v.schema)
    counts = {t: 0 for t in F.TOPICS}
    for topic, name, _, data in msgs:
        if topic in F.TOPICS:
            validators[name].validate(json.loads(data))
            counts[topic] += 1
    assert counts[F.PATH_TOPIC] == 1 and counts[F.VEHICLE_TOPIC] == 1  # written once, at the start
    assert counts[F.TF_TOPIC] == counts[F.POSE_TOPIC] > 0


def test_tf_is_the_plant_pose_with_the_latest_yaw(log):
    _, _, msgs = log
    poses = _by_topic(msgs, "/can/plant/decoded/VEHICLE_POSE")
    states = _by_topic(msgs, "/can/plant/decoded/VEHICLE_STATE")
    tfs = _by_topic(msgs, F.TF_TOPIC)
    assert len(tfs) == len(poses) == N_STEPS // 10  # one VEHICLE_POSE per 10 ms on the plant segment
    state_t = np.array([t for t, _ in states])
    for (t_pose, pose), (t_tf, tf) in zip(poses, tfs):
        assert t_tf == t_pose and tf["timestamp"] == {"sec": t_pose // 10**9, "nsec": t_pose % 10**9}
        assert (tf["parent_frame_id"], tf["child_frame_id"]) == (F.WORLD_FRAME, F.VEHICLE_FRAME)
        assert tf["translation"] == {"x": pose["signals"]["X"], "y": pose["signals"]["Y"], "z": 0.0}
        before = np.flatnonzero(state_t <= t_pose)
        psi = states[before[-1]][1]["signals"]["PSI"] if before.size else 0.0
        q = tf["rotation"]
        assert q["x"] == q["y"] == 0.0
        assert q["z"] == pytest.approx(math.sin(psi / 2), abs=1e-15)
        assert q["w"] == pytest.approx(math.cos(psi / 2), abs=1e-15)


def test_path_strip_lies_on_the_scenario_path_and_the_vehicle_is_locked_to_its_frame(log):
    d, _, msgs = log
    path = load_scenario(d / "s.toml").build_path()
    ((_, scene),) = _by_topic(msgs, F.PATH_TOPIC)
    (ent,) = scene["entities"]
    assert ent["frame_id"] == F.WORLD_FRAME and ent["lifetime"] == {"sec": 0, "nsec": 0}
    (line,) = ent["lines"]
    pts = np.array([[p["x"], p["y"]] for p in line["points"]])
    x, y, _ = path.pose_at(np.linspace(0.0, path.length_m, len(pts)))
    assert np.array_equal(pts, np.column_stack((x, y)))
    assert np.hypot(*(pts[-1] - pts[0])) <= path.length_m  # a path, not noise
    ((_, veh),) = _by_topic(msgs, F.VEHICLE_TOPIC)
    (ent,) = veh["entities"]
    assert ent["frame_id"] == F.VEHICLE_FRAME and ent["frame_locked"] is True
    assert len(ent["cubes"]) == 1 and len(ent["arrows"]) == 1


def _field_names(schema) -> set[str]:
    """Every property name, except inside times and durations (google.protobuf.Timestamp/Duration in protobuf)."""
    out = set()
    if isinstance(schema, dict):
        for k, v in (schema.get("properties") or {}).items():
            out.add(k)
            if v.get("title") not in ("time", "duration"):
                out |= _field_names(v)
        if "items" in schema:
            out |= _field_names(schema["items"])
    return out


def test_the_vendored_schemas_name_only_fields_of_the_foxglove_sdk_types():
    """The SDK ships these types as protobuf descriptors only: every JSON field must be one of theirs."""
    messages = pytest.importorskip("foxglove.messages", reason="foxglove-sdk is in the test extra")
    for name in set(F.TOPICS.values()):
        descriptor = bytes(getattr(messages, name.removeprefix("foxglove.")).get_schema().data)
        for field in _field_names(F.official_schema(name)):
            # a protobuf FieldDescriptorProto carries its name as field 1 (tag 0x0a) and its JSON name as field 10
            assert b"\x0a" + bytes([len(field)]) + field.encode() in descriptor, (name, field)


def _layout_paths(layout) -> list[str]:
    out = []
    for cfg in layout["configById"].values():
        out += [p["value"] for p in cfg.get("paths", [])]
        if cfg.get("topicPath"):
            out.append(cfg["topicPath"])
    return out


def _resolve(schema: dict, fields: list[str]) -> dict | None:
    for f in fields:
        props = schema.get("properties") or {}
        if f not in props:
            return None
        schema = props[f]
    return schema


def test_the_layout_references_topics_and_fields_that_exist(log):
    _, summary, _ = log
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    channels = {c.topic: c for c in summary.channels.values()}
    paths = _layout_paths(layout)
    assert len(paths) >= 8
    for p in paths:
        m = re.fullmatch(r"(/[A-Za-z0-9_/]+)((?:\.[A-Za-z0-9_]+)*)", p)
        assert m, p
        topic, fields = m.group(1), [f for f in m.group(2).split(".") if f]
        assert topic in channels, f"layout path {p}: no topic {topic} in a run's log"
        schema = json.loads(summary.schemas[channels[topic].schema_id].data)
        leaf = _resolve(schema, fields)
        assert leaf is not None, f"layout path {p}: {'.'.join(fields)} is not a field of {topic}"
        if fields:  # plotted and state paths end at a number
            assert leaf.get("type") in ("number", "integer"), p
    three_d = [cfg for key, cfg in layout["configById"].items() if key.startswith("3D!")]
    assert three_d and set(three_d[0]["topics"]) <= set(F.TOPICS) and three_d[0]["followTf"] == F.VEHICLE_FRAME
    # every panel of the layout tree is configured, and every configured panel is in the tree
    tree = json.dumps(layout["layout"])
    assert set(re.findall(r'"([A-Za-z0-9]+![A-Za-z0-9]+)"', tree)) == set(layout["configById"])
