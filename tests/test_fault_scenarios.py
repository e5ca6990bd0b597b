"""The robustness matrix's faults ship as scenario files: the same runs, offline or on the rig.

Claim: ``rig/scenarios/faults/<fault>.toml`` simulated by ``hil sim`` (the scenario validator, the plan,
the gateway's own delay models) is the matrix's run of that fault for its controller
(``hil.sim.robustness``), metric for metric -- so the table in docs/robustness.md is what a user gets from
the files, and ``hil run`` of a file puts exactly that run on the rig.
"""

from pathlib import Path

import numpy as np
import pytest

from hil.scenario import load_scenario, plan_run
from hil.sim.robustness import FAULTS, run_robustness
from hil.sim.scenario_run import simulate_scenario

FOLDER = Path(__file__).resolve().parents[1] / "rig" / "scenarios" / "faults"


def test_there_is_one_file_per_fault():
    assert sorted(p.stem for p in FOLDER.glob("*.toml")) == sorted(f.name for f in FAULTS)


@pytest.fixture(scope="module")
def matrix_rows():
    sc = load_scenario(FOLDER / "none.toml")
    rows = run_robustness(controllers=[(sc.controller, sc.estimate_delay)]).rows()
    return {r["fault"]: r for r in rows}


@pytest.mark.slow
@pytest.mark.parametrize("fault", [f.name for f in FAULTS])
def test_each_fault_file_is_the_matrix_run(fault, matrix_rows):
    plan = plan_run(load_scenario(FOLDER / f"{fault}.toml"))
    m = simulate_scenario(plan).metrics[0].as_dict()
    row = matrix_rows[fault]
    for key in ("max_abs_ey_m", "e_y_end_m", "rms_ey_m", "max_abs_steer_rad"):
        assert m[key] == pytest.approx(row[key], rel=1e-9, abs=1e-12), key
    assert m["verdict"] == row["verdict"]
