"""`hil sweep`: every run validated first, rows equal to the simulator's, resumable after a kill, local = Dask."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.cli.main import main
from hil.errors import ConfigError
from hil.scenario import parse_scenario
from hil.sim.scenario_run import simulate_scenario
from hil.sweep.run import run_sweep
from hil.sweep.spec import load_sweep, parse_sweep
from hil.sweep.store import read_table

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "rig" / "sweeps" / "small.toml"


def sweep_doc(**over) -> dict:
    doc = {
        "name": "t",
        "chunk_runs": 3,
        "base": {"path": {"maneuver": "single_lane_change"}, "settle_s": 0.5},
        "axes": [{"key": "controller.name", "values": ["cdob_pid", "pid"]},
                 {"key": "delay.fwd_s", "values": [0.0, 0.01, 0.05]}],
    }
    doc.update(over)
    return doc


def test_small_sweep_rows_are_the_simulator_s_metrics_of_each_run(tmp_path):
    spec = load_sweep(SMALL)
    outcome = run_sweep(spec, tmp_path, workers=1)
    assert len(outcome.rows) == spec.n_runs == 16
    assert [r["run"] for r in outcome.rows] == list(range(16))
    for r, values in zip(outcome.rows, spec.values()):
        assert tuple(r[k] for k in spec.axis_keys) == values
        res = simulate_scenario(parse_scenario(spec.scenario_dict(values)))
        assert {k: r[k] for k in res.metrics[0].as_dict()} == res.metrics[0].as_dict()
    # the paper's finding survives the sweep: PID alone is unstable at 0.1 s, the modified CDOB is not
    by = {(r["controller.name"], r["vehicle.speed_mps"], r["delay.fwd_s"]): r["stable"] for r in outcome.rows}
    assert not by[("pid", 10.0, 0.1)] and by[("cdob_pid", 10.0, 0.1)]
    assert read_table(outcome.results_file) == outcome.rows


def test_cli_writes_the_table_and_one_figure_per_metric(tmp_path, capsys):
    assert main(["sweep", str(SMALL), "--out", str(tmp_path), "--workers", "2", "--format", "csv"]) == 0
    rows = read_table(tmp_path / "results.csv")
    assert len(rows) == 16 and isinstance(rows[0]["stable"], bool)
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["max_abs_ey_m__delay.fwd_s__vehicle.speed_mps.png", "stable__delay.fwd_s__vehicle.speed_mps.png"]
    ref = run_sweep(load_sweep(SMALL), tmp_path / "inline", workers=1, fmt="csv").rows
    assert rows == ref  # two processes give the rows one process gives


@pytest.mark.parametrize("axis, message", [
    ({"key": "delay.fwd_s", "values": [0.0, 0.0015]}, "run 1 .*0.0015.*whole number"),
    ({"key": "controller.name", "values": ["pid", "nope"]}, "run 1 .*nope"),
    ({"key": "vehicle.speed_mps", "values": [10.0, -1.0]}, "run 1 .*speed"),
    ({"key": "delay.fwd_ss", "values": [0.0]}, "run 0 .*fwd_ss"),
])
def test_every_run_is_validated_before_anything_runs(tmp_path, capsys, axis, message):
    doc = sweep_doc(axes=[axis])
    with pytest.raises(ConfigError, match=message):
        run_sweep(parse_sweep(doc), tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing ran, nothing written
    file = tmp_path / "bad.toml"
    file.write_text(_toml(doc))
    assert main(["sweep", str(file), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hil sweep: error:")


@pytest.mark.parametrize("doc, message", [
    ({"axes": []}, "at least one axis"),
    ({"mode": "random"}, "samples"),
    ({"axes": [{"key": "delay.fwd_s", "start": 0.0, "stop": 0.1}]}, "num"),
    ({"axes": [{"key": "delay.fwd_s", "values": [0.0], "start": 0.0}]}, "exactly one"),
    ({"figures": {"x": "delay.fwd_s", "y": "speed"}}, "not one of the axes"),
    ({"chunk_runs": 0}, "chunk_runs"),
    ({"colour": "red"}, "unknown key"),
])
def test_bad_sweep_files_are_one_line_errors(doc, message):
    with pytest.raises(ConfigError, match=message):
        parse_sweep(sweep_doc(**doc))


def test_random_sweeps_are_reproducible_from_their_seed():
    doc = sweep_doc(mode="random", samples=50, seed=3,
                    axes=[{"key": "controller.name", "values": ["pid", "cdob_pid"]},
                          {"key": "vehicle.speed_mps", "start": 5.0, "stop": 15.0},
                          {"key": "controller.rate_hz", "values": [500.0, 1000.0]}])
    a, b = parse_sweep(doc).values(), parse_sweep(doc).values()
    c = parse_sweep({**doc, "seed": 4}).values()
    assert a == b and a != c and len(a) == 50
    speeds = np.array([v[1] for v in a])
    assert speeds.min() >= 5.0 and speeds.max() <= 15.0 and np.ptp(speeds) > 5.0


def test_an_out_folder_of_another_sweep_is_refused(tmp_path):
    run_sweep(parse_sweep(sweep_doc(axes=[{"key": "delay.fwd_s", "values": [0.0]}])), tmp_path, workers=1)
    with pytest.raises(ConfigError, match="another sweep"):
        run_sweep(parse_sweep(sweep_doc(axes=[{"key": "delay.fwd_s", "values": [0.01]}])), tmp_path, workers=1)


def _toml(doc: dict) -> str:
    """The few TOML shapes these tests need (tomllib reads, the stdlib does not write)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    lines = [f"{k} = {val(v)}" for k, v in doc.items() if k not in ("base", "axes", "figures")]
    lines += ["[base]"] + [f"{k} = {val(v)}" for k, v in doc.get("base", {}).items()]
    for a in doc.get("axes", []):
        lines += ["[[axes]]"] + [f"{k} = {val(v)}" for k, v in a.items()]
    if "figures" in doc:
        lines += ["[figures]"] + [f"{k} = {val(v)}" for k, v in doc["figures"].items()]
    return "\n".join(lines) + "\n"


def test_a_killed_sweep_resumes_where_it_stopped_and_loses_no_finished_run(tmp_path):
    # The objects engine makes each one-run chunk take a good fraction of a second, so the kill
    # lands mid-sweep; the claim holds for either engine (the store does not know which ran).
    doc = sweep_doc(chunk_runs=1, engine="objects",
                    axes=[{"key": "controller.name", "values": ["cdob_pid", "pid"]},
                          {"key": "delay.fwd_s", "values": [0.0, 0.01, 0.02, 0.05, 0.1]}])
    file = tmp_path / "resume.toml"
    file.write_text(_toml(doc))
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "hil.cli.main", "sweep", str(file), "--out", str(out), "--workers", "1",
           "--no-plots"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list((out / "chunks").glob("*.parquet"))) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, "the sweep ended before it could be interrupted"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done_before = {p.name: p.read_bytes() for p in (out / "chunks").glob("*.parquet")}
    assert 3 <= len(done_before) < 10 and not (out / "results.parquet").exists()
    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(done_before)} of 10 chunks found done" in resumed.stdout
    for name, data in done_before.items():  # finished chunks were kept, not recomputed
        assert (out / "chunks" / name).read_bytes() == data
    whole = run_sweep(parse_sweep(doc, source=str(file)), tmp_path / "whole", workers=1)
    assert read_table(out / "results.parquet") == whole.rows


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "rig" / "sweeps").glob("*.toml")))
def test_every_shipped_sweep_file_validates_every_run(name):
    spec = load_sweep(ROOT / "rig" / "sweeps" / name)
    from hil.sweep.spec import check_runnable

    assert len(check_runnable(spec)) == spec.n_runs > 0


def test_the_mismatch_map_shows_the_paper_controller_s_offset_and_the_predictor_without_one():
    # Claim (docs/robustness.md): with the plant's C_f 20 % off the model the modified CDOB ends off
    # the path (its loop is closed around the nominal model), the filtered Smith predictor ends on it.
    # Corners of rig/sweeps/slc_mismatch.toml, run as scenarios; "on the path" = below 1 mm, three
    # orders under the modified CDOB's offset (0.22-0.28 m) and far above the predictor's (< 1e-5 m).
    spec = load_sweep(ROOT / "rig" / "sweeps" / "slc_mismatch.toml")
    corners = [v for v in spec.values() if v[1] == 0.1 and v[2] in (156000.0, 234000.0)
               and v[0] in ("cdob_pid", "fsp_pid")]
    assert len(corners) == 4
    for v in corners:
        end = simulate_scenario(parse_scenario(spec.scenario_dict(v))).metrics[0].as_dict()["e_y_end_m"]
        if v[0] == "cdob_pid":
            assert abs(end) > 0.1, (v, end)
        else:
            assert abs(end) < 1e-3, (v, end)
