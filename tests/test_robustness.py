"""Claims about the robustness matrix: the gateway's delay models on the command stream, the fault set, the CSV, the CLI."""

import csv

import numpy as np

from hil.cli.main import main
from hil.paths import get_path
from hil.sim.closed_loop import RunSpec, simulate
from hil.delay_stream import StreamDelay
from hil.sim.robustness import (
    CONFIGURED_DELAY_S,
    FAULTS,
    ROBUSTNESS_COLUMNS,
    Fault,
    alternating_delay,
    goal_report,
    run_robustness,
    write_robustness_csv,
)

DT = 1e-3


def test_a_constant_gateway_delay_is_the_simulators_constant_delay():
    p = get_path("single_lane_change")
    spec = RunSpec(p, "cdob_pid", 0.1)
    n = int(np.ceil(round((spec.duration_s + 0.5) / DT, 6)))
    steps = Fault("c", "c").delay_steps(n, DT)  # the default: the configured 0.1 s, through the stream
    framed = simulate([RunSpec(p, "cdob_pid")], settle_s=0.5, delay_fwd=StreamDelay(steps), engine="objects")
    np.testing.assert_array_equal(framed.e_y_m, simulate([spec], settle_s=0.5, engine="objects").e_y_m)


def test_the_in_order_rule_holds_a_uniform_delay_near_its_maximum():
    """Frames may not overtake: the delay in force is the max over recent frames of (d_l - age), so
    U[0.05, 0.15] per frame acts as ~0.11-0.15 s."""
    uniform = next(f for f in FAULTS if f.name == "delay_uniform")
    table = uniform.delay_steps(20000, DT)[200:]
    assert table.min() >= 100 and table.max() <= 150 and np.median(table) > 130


def test_the_alternating_delay_switches_every_half_second():
    d = alternating_delay(0.08, 0.12, 0.5).build(None)
    assert [d.sample(t) for t in (0.0, 0.499, 0.5, 0.999, 1.0, 19.999)] == [0.08, 0.08, 0.12, 0.12, 0.08, 0.12]


def test_the_fault_set_is_issue_8s():
    names = [f.name for f in FAULTS]
    assert names == ["none", "steering_bias", "stiffness_0p8", "delay_alternating", "delay_uniform", "delay_0p15",
                     "yaw_moment_step"]
    assert CONFIGURED_DELAY_S == 0.1


def test_a_matrix_subset_writes_one_row_per_run(tmp_path):
    m = run_robustness(controllers=[("cdob_pid", False), ("fsp_pid", True)], faults=FAULTS[:2])
    rows = m.rows()
    assert [(r["controller"], r["estimate_delay"], r["fault"]) for r in rows] == [
        ("cdob_pid", False, "none"), ("cdob_pid", False, "steering_bias"),
        ("fsp_pid", True, "none"), ("fsp_pid", True, "steering_bias")]
    assert m.result.n_steps[0] == 20000  # 20 s runs
    write_robustness_csv(rows, tmp_path / "r.csv")
    with open(tmp_path / "r.csv", newline="") as fh:
        got = list(csv.DictReader(fh))
    assert tuple(got[0]) == ROBUSTNESS_COLUMNS and len(got) == 4
    report = {g["row"]: g for g in goal_report(rows)}
    # The modified CDOB never sees the bias (its loop is closed around the model): it runs away.
    assert not report["cdob_pid"]["meets_goals"] and report["cdob_pid"]["worst_fault"] == "steering_bias"


def test_the_cli_runs_a_subset_and_refuses_bad_selections(tmp_path, capsys):
    out = tmp_path / "rob"
    assert main(["sim", "--robustness", "--controller", "rcdob_pid", "--fault", "none", "--no-plots",
                 "--out", str(out)]) == 0
    with open(out / "robustness.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["controller"], r["estimate_delay"]) for r in rows] == [("rcdob_pid", "False"), ("rcdob_pid", "True")]
    capsys.readouterr()
    for argv, fragment in [(["--robustness", "--fault", "meteor"], "unknown fault"),
                           (["--robustness", "--controller", "lqr"], "unknown controller"),
                           (["--paper", "--fault", "none"], "--robustness"),
                           (["--paper", "--robustness"], "either --paper")]:
        assert main(["sim", *argv, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert fragment in err and "\n" not in err
