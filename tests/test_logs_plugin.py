"""The pytest plugin users put in their CI: registered by entry point, fixture + readable budget failures."""

from __future__ import annotations

import importlib.metadata

import pytest

from hil.logs.synth import simulate_realtime_run
from hil.pytest_plugin import HilRun, assert_budget, run_scenario

pytest_plugins = ["pytester"]

DELAY = "[delay]\nfwd_s = 0.01\n"


def test_the_plugin_is_registered_as_a_pytest11_entry_point():
    eps = {e.name: e.value for e in importlib.metadata.entry_points(group="pytest11")}
    assert eps.get("hil") == "hil.pytest_plugin"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, scenario_toml):
    # Module scope: set up before pytester's per-test snapshot of sys.modules, which would
    # otherwise unload numpy/scipy extension modules imported here (they cannot load twice).
    d = tmp_path_factory.mktemp("plugin")
    scenario = d / "s.toml"
    scenario.write_text(scenario_toml("plugin_run", tables=DELAY))
    run_scenario(scenario, mode="sim")
    simulate_realtime_run(scenario, d / "run.mcap", n_steps=300, host_probe={"wake_latency_p99_s": "0.01"})
    return scenario, d / "run.mcap"


def test_user_suite_passes_fails_with_a_table_and_skips_on_a_noisy_host(recorded, pytester):
    scenario, recorded = recorded
    pytester.makepyfile(test_user=f'''
def test_within_budget(hil_run, assert_budget):
    run = hil_run(r"{scenario}", n_steps=300)
    assert_budget(run, {{"limits": {{"max_abs_ey_m": 1.0, "frames_lost": 0, "max_abs_ey_diff_sim_m": 1e-3}}}})

def test_over_budget(hil_run, assert_budget):
    run = hil_run(r"{scenario}", n_steps=300)
    assert_budget(run, {{"name": "tight", "limits": {{"max_abs_ey_m": 1e-9, "frames_lost": 0}}}})

def test_recorded_run_on_a_noisy_host(hil_run, assert_budget):
    run = hil_run.load(r"{recorded}")
    assert_budget(run, {{"max_host_noise_p99_s": 0.001, "limits": {{"frames_lost": 0}}}})
''')
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-rs")  # a clean interpreter, as CI runs it
    result.assert_outcomes(passed=1, failed=1, skipped=1)
    result.stdout.fnmatch_lines(["*hil budget 'tight' not met by plugin_run (lockstep)*",
                                 "*metric*measured*limit*verdict*", "*max_abs_ey_m*<= 0.000 mm*FAIL*",
                                 "*frames_lost*0*<= 0*PASS*"])
    result.stdout.fnmatch_lines(["*SKIPPED*host too noisy*"])


def test_sim_mode_and_mcap_mode(tmp_path, scenario_toml):
    scenario = tmp_path / "s.toml"
    scenario.write_text(scenario_toml("plugin_run", tables=DELAY))
    sim = run_scenario(scenario, mode="sim")
    assert sim.mode == "sim" and sim.metrics["max_abs_ey_m"] > 0 and sim.path is None
    logged = run_scenario(scenario, n_steps=300, mcap=True, out_dir=tmp_path)
    assert logged.path.exists() and logged.metrics["frames_lost"] == 0
    assert (logged.report(tmp_path / "rep")).exists()
    with pytest.raises(ValueError):
        run_scenario(scenario, mode="realtime")


def test_assert_budget_message_lists_every_limit():
    run = HilRun(name="r", mode="sim", metrics={"max_abs_ey_m": 0.2, "rms_ey_m": 0.01})
    with pytest.raises(AssertionError) as info:
        assert_budget(run, {"limits": {"max_abs_ey_m": 0.1, "rms_ey_m": 0.05}})
    text = str(info.value)
    assert "max_abs_ey_m  200.000 mm" in text and "rms_ey_m" in text and "FAIL: 1 of 2 limits not met" in text
