"""The per-step delays a run applied, read back from its log, drive an offline run equal to the rig's.

The real-time rig's version of this claim is ``tests/test_rig_run.py::test_a_realtime_run_equals_...``;
here the runs are synthetic real-time runs (the rig's node objects on simulated wall clocks with wake
jitter and a jittering gateway, ``hil.logs.synth``), so the claim is checked fast and deterministically,
including time-varying delays the constant-delay simulator cannot reproduce.
"""

import numpy as np
import pytest

from hil.logs.analysis import analyse_run
from hil.logs.applied import applied_inputs, compare_applied
from hil.logs.synth import simulate_realtime_run
from hil.logs.analysis import rig_trace
from hil.scenario import DelaySpec, GatewayConfig, load_scenario, plan_run

SCENARIO = "rig/scenarios/smoke.toml"


def _oracle(tmp_path, **kw):
    out = tmp_path / "run.mcap"
    simulate_realtime_run(SCENARIO, out, **kw)
    plan = plan_run(load_scenario(SCENARIO))
    a = analyse_run(out, simulate=False)
    steps, ey = rig_trace(a, plan.n_steps)
    return plan, a, steps, ey, compare_applied(plan, a.decoded, steps, ey)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"plant_wake_max_s": 4e-4, "ecu_wake_max_s": 9e-4, "seed": 3},
        {"gateway": GatewayConfig(fwd=DelaySpec(kind="uniform", min_s=0.005, max_s=0.03),
                                  back=DelaySpec(kind="uniform", min_s=0.0, max_s=0.004), seed=4),
         "ecu_wake_max_s": 5e-4},
    ],
    ids=["quiet", "wake-jitter", "jittering-links"],
)
def test_the_offline_run_driven_by_the_applied_delays_equals_the_rig(tmp_path, kw):
    plan, a, steps, ey, c = _oracle(tmp_path, duration_s=1.5, **kw)
    assert c.applied.notes == () and c.steps == steps.size
    assert c.ey_diff_max_m <= 1e-9, c.ey_diff_max_m
    # the delays really varied where the links jitter: a constant-delay simulation would not do
    f = c.applied.fwd_steps()[20:c.applied.exact_steps]
    if "gateway" in kw:
        assert f.max() - f.min() >= 10


def test_the_reconstructed_delays_are_the_gateways(tmp_path):
    # constant links, 20 ms forward: once commands flow, plant interval k integrates the ECU's command
    # of step k - 20, which answered e_y[k - 20] (the ECU runs half a step after the plant)
    plan, a, steps, ey, c = _oracle(tmp_path, duration_s=0.5, gateway=GatewayConfig.constant(0.02, 0.0))
    ap = c.applied
    assert c.ecu_lag_steps == 0 and ap.exact_steps == steps.size - 1
    assert set(ap.fwd_steps()[20:ap.exact_steps]) == {20} and set(ap.back_steps()[:ap.exact_steps]) == {0}
    assert np.array_equal(ap.fwd_steps()[:20], np.arange(20) + 1)  # nothing applied yet: the initial 0
    assert c.ey_diff_max_m <= 1e-9


def test_a_log_missing_a_command_stops_the_comparison_and_says_why(tmp_path):
    plan, a, steps, ey, _ = _oracle(tmp_path, duration_s=0.5)
    table = a.decoded.table
    rows = a.decoded.rows_of("STEERING_CMD", "ecu")
    drop = int(rows[200])
    keep = np.ones(table.time_ns.size, dtype=bool)
    keep[drop] = False
    from hil.logs.decode import Decoder
    from hil.can.codec import load_dbc

    dec = Decoder(load_dbc()).decode_table(table.take(np.flatnonzero(keep)))
    ap = applied_inputs(dec, plan.n_steps)
    assert 150 < ap.exact_steps < plan.n_steps and any("missing from" in n for n in ap.notes)
