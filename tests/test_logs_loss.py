"""One definition of loss (hil.logs.loss): every frame that did not arrive, by cause, never negative.

Each case is a deterministic synthetic real-time run (hil.logs.synth: the rig's node and
gateway objects, their real frames, a logger on both segments) with a known fault, so the truth
is known: what the gateway's model dropped, what a foreign sender injected, what the gateway held
when it died, what the logger did not write. The figures the issue found wrong are each one case:
a burst of unknown-ID frames counted as lost, rejected injected frames opening counter gaps, a dead
gateway's frames counted as none, frames missing from the log counted as bus loss.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from hil.can.codec import E2EEncoder, load_dbc
from hil.logs.analysis import analyse_run
from hil.logs.counters import RunCounters
from hil.logs.loss import account_frames
from hil.logs.synth import simulate_realtime_run
from hil.run.outcome import ProcessRecord, RunOutcome, RunStatus

N = 600
DELAY = "[delay]\nfwd_s = 0.005\n"
PARTS = ("frames_dropped_by_gateway", "frames_lost_bus", "frames_dropped_by_logger", "frames_lost_unknown")


def _run(tmp_path, scenario_toml, name="run", *, tables=DELAY, **kw):
    folder = tmp_path / name
    folder.mkdir()
    (tmp_path / f"{name}.toml").write_text(scenario_toml("loss_run", tables=tables))
    syn = simulate_realtime_run(tmp_path / f"{name}.toml", folder / "run.mcap", n_steps=N, **kw)
    return syn, folder


def _never_negative(m: dict) -> None:
    for k, v in m.items():
        if k.startswith("frames") and math.isfinite(v):
            assert v >= 0, (k, v)


def _parts_sum(m: dict) -> float:
    return sum(m[k] for k in PARTS if math.isfinite(m[k]))


def test_a_clean_run_loses_nothing_and_its_parts_sum_to_it(tmp_path, scenario_toml):
    syn, folder = _run(tmp_path, scenario_toml, counters=True)
    m = analyse_run(folder, simulate=False).metrics()
    _never_negative(m)
    assert m["frames_lost"] == 0 == _parts_sum(m)
    assert m["frames_rejected"] == 0 and m["frames_dropped_by_gateway"] == 0


def test_the_loss_model_s_drops_are_counted_as_intended_and_nothing_else(tmp_path, scenario_toml):
    tables = '[gateway]\nseed = 3\nback_loss = { kind = "bernoulli", p = 0.05 }\n'
    syn, folder = _run(tmp_path, scenario_toml, tables=tables, counters=True)
    m = analyse_run(folder, simulate=False).metrics()
    assert syn.gateway.back.lost > 0
    assert m["frames_dropped_by_gateway.back"] == syn.gateway.back.lost
    assert m["frames_lost_bus"] == 0 and m["frames_lost_unknown"] == 0
    assert m["frames_lost"] == syn.gateway.frames_lost == _parts_sum(m)


def test_a_burst_of_unknown_id_frames_is_not_loss(tmp_path, scenario_toml):
    # 3000 frames of an ID the DBC lacks on the ECU segment: the gateway forwards them to the plant
    # segment (it models the link, the receivers check), both nodes reject them. Nothing is lost.
    burst = [(0.1 + i * 5e-5, "ecu", can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))
             for i in range(3000)]
    syn, folder = _run(tmp_path, scenario_toml, inject=burst, counters=True)
    m = analyse_run(folder, simulate=False).metrics()
    _never_negative(m)
    assert m["frames_lost"] == 0
    assert m["frames_rejected.plant.unknown_id"] == syn.plant.rejects["unknown_id"] == 3000
    assert m["frames_rejected.ecu.unknown_id"] == 3000
    assert m["frames_rejected"] == syn.plant.frames_rejected + syn.ecu.frames_rejected


def _bad_crc_commands(n: int) -> list:
    enc = E2EEncoder(load_dbc(), clip=True)
    out = []
    for i in range(n):
        msg = enc.encode("STEERING_CMD", {"DELTA_F": 0.0, "DELTA_F_RATE": 0.0, "MODE": 1, "STEP": 0})
        data = bytearray(msg.data)
        data[0] ^= 0x01  # the CRC byte no longer matches
        out.append((0.05 + i * 0.01, "ecu", can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                                        is_extended_id=False)))
    return out


def test_rejected_injected_frames_open_no_counter_gap(tmp_path, scenario_toml):
    # 53 forged STEERING_CMDs with a bad CRC among the ECU's own: their counters interleave with the
    # real ones on both segments, but only CRC-valid frames count for gaps. They are rejects, not losses.
    syn, folder = _run(tmp_path, scenario_toml, inject=_bad_crc_commands(53), counters=True)
    a = analyse_run(folder, simulate=False)
    m = a.metrics()
    _never_negative(m)
    assert syn.plant.rejects["bad_crc"] == 53
    assert m["frames_rejected.plant.bad_crc"] == 53
    assert m["frames_lost"] == 0 and m["frames_lost_bus"] == 0
    assert a.frames_accounting.detail["counter_gaps"] == {}


def test_a_gateway_that_dies_holding_frames_leaves_them_unknown(tmp_path, scenario_toml):
    # The gateway dies 0.3 s into the run holding the 5 ms of commands in flight, and writes no
    # counters; the outcome record says it was one of the run's processes. Every ECU frame that never
    # reached the plant segment is unknown (not 0, not in flight).
    syn, folder = _run(tmp_path, scenario_toml, gateway_dies_at_s=0.3, counters=True)
    RunOutcome(run_dir=folder, status=RunStatus.CRASHED, message="gateway exited with status -9",
               scenario_file=str(tmp_path / "run.toml"), clock="realtime", bus="embedded", duration_s=N * 1e-3,
               n_steps=N, processes={"gateway": ProcessRecord(pid=1, returncode=-9)}, crashed="gateway").write()
    a = analyse_run(folder, simulate=False)
    m = a.metrics()
    _never_negative(m)
    assert syn.held_at_end > 0
    table = a.decoded.table
    db = load_dbc()
    ecu_ids = {msg.frame_id for msg in db.messages if "ECU" in (msg.senders or ())}
    ecu_frames = np.isin(table.arbitration_id, list(ecu_ids))
    sent = int(np.count_nonzero(ecu_frames & table.on_segment("ecu")))
    arrived = int(np.count_nonzero(ecu_frames & table.on_segment("plant")))
    assert m["frames_lost_unknown.fwd"] == sent - arrived >= syn.held_at_end // 2
    assert m["frames_dropped_by_gateway.fwd"] == 0  # no loss model: the unknown frames are not its drops
    assert m["frames_lost"] == _parts_sum(m) > 0


def test_frames_the_logger_dropped_are_not_bus_loss(tmp_path, scenario_toml):
    # The logger drops every plant-segment frame between 0.2 s and 0.21 s: the log has counter gaps there.
    window = lambda seg, msg, t: seg == "plant" and 0.2 <= t < 0.21  # noqa: E731
    syn, folder = _run(tmp_path, scenario_toml, omit_from_log=window, counters=True)
    a = analyse_run(folder, simulate=False)
    dropped = syn.omitted["plant"]
    assert dropped > 0
    told = RunCounters(nodes=a.counters.nodes, logger_dropped={"plant": dropped, "ecu": 0})
    acc = account_frames(a.decoded, load_dbc(), told, a.delays, loss_models={"fwd": "none", "back": "none"})
    assert acc.dropped_by_logger == {"plant": dropped, "ecu": 0}
    assert acc.lost_on_bus == {"fwd": 0, "back": 0}
    assert acc.frames_lost == dropped
    # A logger that records no drops: the same gaps are then all the log can see, counted as lost on the bus.
    untold = RunCounters(nodes=a.counters.nodes, logger_dropped=None)
    acc = account_frames(a.decoded, load_dbc(), untold, a.delays, loss_models={"fwd": "none", "back": "none"})
    assert acc.dropped_by_logger == {"ecu": 0, "plant": 0}
    assert 0 < acc.frames_lost <= dropped


@pytest.mark.parametrize("fault", ["clean", "burst", "bad_crc", "dead_gateway"])
def test_summary_of_a_run_folder_states_the_same_losses_as_hil_check(tmp_path, scenario_toml, fault):
    from conftest import assert_hil_check_agrees_with_summary
    from hil.logs.summary import build_summary
    from hil.scenario import load_scenario, plan_run

    kw = {"clean": {}, "burst": {"inject": [(0.1, "ecu", can.Message(arbitration_id=0x7AB, data=b"x"))] * 50},
          "bad_crc": {"inject": _bad_crc_commands(20)}, "dead_gateway": {"gateway_dies_at_s": 0.3}}[fault]
    syn, folder = _run(tmp_path, scenario_toml, counters=True, **kw)
    plan = plan_run(load_scenario(tmp_path / "run.toml"), clock="realtime")
    procs = {"gateway": ProcessRecord(pid=1, returncode=-9 if fault == "dead_gateway" else 0)}
    outcome = RunOutcome(run_dir=folder, status=RunStatus.OK, message="", scenario_file=str(tmp_path / "run.toml"),
                         clock="realtime", bus="embedded", duration_s=plan.duration_s, n_steps=plan.n_steps,
                         processes=procs, plan=plan)
    outcome.write()
    s = build_summary(outcome)
    assert s["frames_lost"] == s["metrics"]["frames_lost"]
    assert s["frames_rejected"] == {n: dict(r) for n, r in s["frames_lost_detail"]["rejected"].items()}
    assert_hil_check_agrees_with_summary(folder)
