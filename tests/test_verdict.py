"""Claims about the run verdict (stable / limit_cycle / unstable) and the columns it feeds."""

import csv

import numpy as np
import pytest

from hil.sim.closed_loop import RunSpec, simulate
from hil.sim.metrics import FLOOR_M, run_metrics, verdict
from hil.sim.paper import CSV_COLUMNS, split_delay, write_results_csv

DT = 1e-3
T = np.arange(6000) * DT


@pytest.mark.parametrize("signal, expected", [
    (0.1 * np.exp(-2.5 * T) * np.sin(40 * T), "stable"),           # the design region's slowest decay
    (0.05 + 0.1 * np.exp(-3.0 * T), "stable"),                      # settling onto an offset
    (np.full(T.size, 0.3), "stable"),                               # settled offset (e_y_end_m shows it)
    (0.1 * np.exp(-0.3 * T), "stable"),                             # slow, monotone convergence (tau 3.3 s)
    (2.3e-3 * np.sin(2 * np.pi * T / 0.075), "limit_cycle"),        # a rate-limited cycle's size and period
    (1e-3 * np.sin(10 * T) * np.exp(-0.1 * T), "limit_cycle"),      # barely decaying oscillation
    (1e-3 * np.sin(40 * T) * np.exp(1.0 * T), "unstable"),          # growing oscillation
    (0.02 * T, "unstable"),                                         # a ramp: drift
    (1e-7 * np.sin(40 * T), "stable"),                              # below the floor
])
def test_synthetic_ends_get_the_documented_verdict(signal, expected):
    assert verdict(signal, DT, divergence_bound_m=1.0) == expected


def test_non_finite_or_diverged_runs_are_unstable():
    e = np.zeros(100)
    e[50] = np.nan
    assert verdict(e, DT, divergence_bound_m=1.0) == "unstable"
    assert verdict(np.full(100, 2.0), DT, divergence_bound_m=1.0) == "unstable"
    m = run_metrics(np.zeros(10), np.array([0.0] * 9 + [np.inf]), DT, divergence_bound_m=1.0)
    assert m.verdict == "unstable" and not m.stable


def test_the_pid_limit_cycle_at_10_ms_on_both_paths_is_a_limit_cycle():
    """Issue 8: the 2.3 mm rate-limited cycle of PID alone (DLC, 0.01 s on both paths) was labelled stable."""
    from hil.paths import get_path

    fwd, back = split_delay(0.01, "both")
    res = simulate([RunSpec(get_path("double_lane_change"), "pid", fwd, back)])
    m = res.metrics[0]
    tail = res.e_y_m[0, res.n_steps[0] - 1000: res.n_steps[0]]
    assert m.verdict == "limit_cycle" and not m.stable
    assert 1e-3 < np.ptp(tail) / 2 < 5e-3  # millimetres, not decaying
    assert m.e_y_end_m == res.e_y_m[0, res.n_steps[0] - 1]


def test_results_csv_has_the_verdict_and_the_signed_end(tmp_path):
    m = run_metrics(0.01 * np.exp(-3 * T) - 0.002, np.zeros(T.size), DT, divergence_bound_m=1.0)
    row = {"path": "p", "controller": "pid", "delay_s": 0.0, **m.as_dict()}
    write_results_csv([row], tmp_path / "results.csv")
    with open(tmp_path / "results.csv", newline="") as fh:
        got = list(csv.DictReader(fh))
    assert tuple(got[0]) == CSV_COLUMNS
    assert got[0]["verdict"] == "stable" and got[0]["stable"] == "True"
    assert float(got[0]["e_y_end_m"]) == pytest.approx(-0.002, abs=1e-5)
    assert FLOOR_M < 1e-3
