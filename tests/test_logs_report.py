"""``hil report`` on a run with known injected jitter, delay and loss measures them; the HTML stands alone.

The run is deterministic: hil.logs.synth drives the rig's plant, ECU and
gateway objects in simulated time (fixed seeds) and logs them with
RunLogWriter, so the truth (delays the gateway applied, wake latencies
injected, frames lost) is known exactly.
"""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from hil.can.codec import load_dbc, quantization_step
from hil.cli.main import main
from hil.logs.analysis import analyse_run
from hil.rt.hostprobe import HOST_PROBE_METADATA, read_host_probe
from hil.logs.report import envelope, write_report
from hil.logs.synth import simulate_realtime_run
from hil.rt.stats import Distribution

GATEWAY = """[gateway]
seed = 11
fwd = { kind = "uniform", min_s = 0.005, max_s = 0.015 }
back = { kind = "constant", delay_s = 0.0005 }
back_loss = { kind = "bernoulli", p = 0.02 }
"""
N = 1200
PLANT_WAKE_MAX_S, ECU_WAKE_MAX_S = 200e-6, 300e-6
# Timestamps are t0 + t with t0 = 1000 s: a float resolves 1.1e-13 s there, and the MCAP
# log time is that float rounded to whole ns (+-0.5 ns). A delay or gap is a difference of
# two such times: within 1 ns of the truth, and so are its percentiles (order statistics of
# samples that each moved by at most 1 ns move by at most 1 ns; interpolation preserves it).
TOL_S = 1e-9


@pytest.fixture(scope="module")
def run(tmp_path_factory, scenario_toml):
    d = tmp_path_factory.mktemp("report")
    (d / "s.toml").write_text(scenario_toml("report_jitter", tables=GATEWAY))
    folder = d / "runs" / "report_jitter"
    folder.mkdir(parents=True)
    probe = {"wake_latency_p50_s": "5e-05", "wake_latency_p99_s": "0.0004", "wake_latency_max_s": "0.02",
             "rate_hz": "1000.0", "duration_s": "1.0", "stall_count": "3"}
    syn = simulate_realtime_run(d / "s.toml", folder / "run.mcap", n_steps=N, seed=5,
                                plant_wake_max_s=PLANT_WAKE_MAX_S, ecu_wake_max_s=ECU_WAKE_MAX_S, host_probe=probe)
    return syn, folder


def test_injected_delay_per_direction_is_measured(run):
    syn, folder = run
    a = analyse_run(folder)
    m = a.metrics()
    for d in ("fwd", "back"):
        truth = Distribution.from_ns(np.rint(np.asarray(syn.gateway.direction(d).applied_s) * 1e9))
        got = a.delays[d]
        assert got.matched == truth.n
        for p in ("p50", "p90", "p99", "p99_9", "max"):
            assert m[f"delay_{d}_{p}_s"] == pytest.approx(getattr(truth, f"{p}_s"), abs=TOL_S), (d, p)
    # the uniform model's bounds hold for the applied delays (after the per-ID order rule, <= max)
    assert 0.005 - TOL_S <= a.delays["fwd"].delay.min_s and a.delays["fwd"].delay.max_s <= 0.015 + TOL_S


def test_frames_lost_by_the_gateway_are_counted(run):
    syn, folder = run
    m = analyse_run(folder).metrics()
    assert syn.gateway.back.lost > 0
    assert m["frames_lost.back"] == syn.gateway.back.lost
    assert m["frames_lost.fwd"] == 0 == syn.gateway.fwd.lost
    assert m["frames_lost"] == syn.gateway.frames_lost


def test_period_jitter_and_wake_latency_equal_the_injected_ones(run):
    syn, folder = run
    a = analyse_run(folder)
    (pj,) = [x for x in a.messages if x.key == "TRACKING_STATE@plant"]
    truth = Distribution.from_ns(np.abs(np.diff(syn.plant_send_ns) - 1_000_000))
    for p in ("p50", "p90", "p99", "p99_9", "max"):
        assert getattr(pj.jitter, f"{p}_s") == pytest.approx(getattr(truth, f"{p}_s"), abs=TOL_S)
    for node, wake in (("plant", syn.plant_wake_ns), ("ecu", syn.ecu_wake_ns)):
        assert a.nodes[node].wake_latency == Distribution.from_ns(wake)  # the timing batches carry them exactly
        assert a.nodes[node].deadline_misses == 0 and a.nodes[node].cycles == N
    # The headline is the worst sender: the ECU's wakes are drawn from the wider interval.
    assert a.metrics()["wake_latency_max_s"] == max(syn.plant_wake_ns.max(), syn.ecu_wake_ns.max()) / 1e9


def test_tracking_is_compared_with_the_offline_simulation(run):
    syn, folder = run
    a = analyse_run(folder)
    assert a.sim is not None and a.sim.steps == N
    # the rig's e_y as sent is the plant's true e_y within half a DBC bit
    q = quantization_step(load_dbc().get_message_by_name("TRACKING_STATE"), "E_Y")
    assert np.max(np.abs(a.tracking.e_y_m - syn.e_y_m)) <= q / 2 + 1e-12
    assert a.metrics()["max_abs_ey_m"] == pytest.approx(np.max(np.abs(syn.e_y_m)), abs=q / 2 + 1e-12)


def test_host_probe_record_is_read_back(run):
    _, folder = run
    a = analyse_run(folder)
    assert a.host_probe is not None and a.host_probe.source == "mcap"
    assert a.host_probe.wake_latency_p99_s == 4e-4 and a.host_probe.stall_count == 3
    assert read_host_probe({}, {"host_probe": {"wake_latency_s": {"p99": 0.001, "p50": 1e-5}}}).wake_latency_p99_s == 1e-3
    assert read_host_probe({HOST_PROBE_METADATA: {"rate_hz": "1"}}, None) is None


def test_html_report_is_self_contained(run, tmp_path):
    _, folder = run
    page = write_report(analyse_run(folder), tmp_path / "rep")
    html = page.read_text(encoding="utf-8")
    uris = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", html)
    assert len(uris) == 5  # tracking, trajectory, jitter, latency, delay
    for u in uris:
        assert base64.b64decode(u)[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r"""(src|href)\s*=\s*['"](?!data:)""", html)  # nothing to fetch: opens without a server
    assert "TRACKING_STATE@plant" in html and "injected delay" in html.lower()
    assert "alt='trajectory.png'" in html and "replay of the applied inputs" in html
    assert "heartbeat_jitter_p99_s" in html and "run time since START" in html
    for name in ("tracking.png", "trajectory.png", "jitter.png", "latency.png", "delay.png", "report.json"):
        assert (tmp_path / "rep" / name).stat().st_size > 0


def test_cli_report_writes_into_the_run_folder(run, capsys):
    syn, folder = run
    assert main(["report", str(folder), "--no-sim"]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and (folder / "report.html").exists()
    data = json.loads((folder / "report.json").read_text())
    assert data["metrics"]["frames_lost"] == syn.gateway.frames_lost
    assert data["metrics"]["sim_max_abs_ey_m"] is None  # --no-sim


def test_report_on_bad_input_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "run.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 50)
    assert main(["report", str(bad)]) == 2
    assert main(["report", str(tmp_path / "nothing")]) == 2
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 3


def test_envelope_keeps_extremes_and_bounds_points():
    x = np.arange(100_000, dtype=float)
    y = np.sin(x / 1000.0)
    y[54_321] = 5.0
    ex, ey = envelope(x, y, max_points=1000)
    assert ex.size <= 1000 and ey.max() == 5.0 and ey.min() == y.min()


def test_the_headline_jitter_is_the_control_frames_and_the_heartbeats_are_apart(run):
    from hil.logs.metrics import frame_role

    _, folder = run
    a = analyse_run(folder)
    m = a.metrics()
    roles = {msg.name: frame_role(msg) for msg in load_dbc().messages}
    assert {n for n, r in roles.items() if r == "control"} == {"STEERING_CMD", "TRACKING_STATE", "TRACKING_AUX"}
    assert {n for n, r in roles.items() if r == "heartbeat"} == {"ECU_STATUS", "PLANT_STATUS", "GATEWAY_STATUS",
                                                                  "LOGGER_STATUS"}
    by_key = {pj.key: pj for pj in a.messages}
    control = [by_key[k] for k in ("STEERING_CMD@ecu", "TRACKING_STATE@plant", "TRACKING_AUX@plant")]
    heart = [by_key[k] for k in ("ECU_STATUS@ecu", "PLANT_STATUS@plant") if k in by_key]
    assert heart, sorted(by_key)
    for p in ("p50", "p90", "p99", "p99_9", "max"):
        assert m[f"period_jitter_{p}_s"] == max(getattr(pj.jitter, f"{p}_s") for pj in control)
        assert m[f"heartbeat_jitter_{p}_s"] == max(getattr(pj.jitter, f"{p}_s") for pj in heart)
    # the 10 ms telemetry is in neither headline, only per message
    assert m["late_frames"] == sum(pj.late_frames for pj in control)
    assert "period_jitter_p99_s.VEHICLE_STATE@plant" in m


def test_every_plot_has_one_run_time_axis_frames_and_steps_agree_on_it(run):
    syn, folder = run
    a = analyse_run(folder)
    clock = a.clock
    assert clock.source == "TRACKING_STATE of plant step 0"
    t, step = a.decoded.signal("TRACKING_STATE", "STEP", "plant")
    # A frame of plant step k is at k dt on the axis, late by its own wake latency (injected, < PLANT_WAKE_MAX_S)
    # minus step 0's: the plant's schedule is the axis, the receive times lie on it within that latency.
    lag = clock.of_ns(t) - clock.of_step(step)
    truth = (syn.plant_wake_ns[step] - syn.plant_wake_ns[0]) / 1e9
    assert np.max(np.abs(lag - truth)) <= 2e-9
    assert np.max(np.abs(lag)) <= PLANT_WAKE_MAX_S
    # The ECU's commands (steering plot) are on the same axis: ECU step m half a period after plant step m.
    t_cmd, _ = a.decoded.signal("STEERING_CMD", "DELTA_F", "ecu")
    assert np.array_equal(a.tracking.steer_t_s, clock.of_ns(t_cmd))
    m = np.arange(t_cmd.size)
    ecu_lag = a.tracking.steer_t_s - clock.of_step(m)
    assert np.all(ecu_lag >= 0) and np.all(ecu_lag <= 1e-3 + ECU_WAKE_MAX_S + PLANT_WAKE_MAX_S)
