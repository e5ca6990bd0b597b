"""pytest plugin for users' CI: run a scenario, assert a timing/tracking budget with a readable table.

Registered as the ``hil`` pytest11 entry point, so installing ``hil`` makes
the fixture available in any test suite; nothing to import::

    # tests/test_controller_budget.py (a user's repository)
    def test_slc_within_budget(hil_run, assert_budget):
        run = hil_run("rig/scenarios/slc_cdob_pid_0p1.toml")            # lockstep, deterministic
        assert_budget(run, "rig/budgets/slc.toml")

    def test_recorded_run(hil_run, assert_budget):
        run = hil_run.load("runs/slc_cdob_pid_0p1")                     # a run made by `hil run`
        assert_budget(run, {"limits": {"period_jitter_p99_s": 5e-4, "frames_lost": 0}})

Modes of ``hil_run(scenario, mode=...)``
----------------------------------------
``"lockstep"`` (default)
    :func:`hil.rig.lockstep.run_lockstep`: plant, gateway and ECU through
    encoded frames in simulated time, deterministic on any machine. Metrics
    from the nodes' own records: tracking (:func:`hil.sim.metrics.run_metrics`
    of the true ``e_y`` and the commands), the delays the gateway applied,
    frames it lost, fail-safe entries, and the offline simulation for
    ``max_abs_ey_diff_sim_m``. Timing metrics (jitter, wake latency, deadline
    misses) are not measured in simulated time. With ``mcap=True`` the frames
    are logged and analysed exactly as ``hil check`` does.
``"sim"``
    The offline simulator only (:func:`hil.sim.closed_loop.simulate`): tracking metrics.

``hil_run.load(RUN)`` analyses a recorded run (``runs/<name>/`` or a
``.mcap``) like ``hil check``, host probe included.

``assert_budget(run, budget)`` fails the test with a table of metric /
measured / limit / verdict; a run the budget refuses to judge (host noisier
than ``max_host_noise_p99_s``) is *skipped*, not failed. As a plain function:
``from hil.pytest_plugin import assert_budget``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import pytest

__all__ = ["HilRun", "assert_budget", "run_scenario", "load_run"]


@dataclass
class HilRun:
    """A scenario run (or a recorded run) with its metrics.

    Attributes
    ----------
    name : str
    mode : str
        ``lockstep``, ``sim`` or ``recorded``.
    metrics : dict
        Metric name -> value (NaN: not measured), as budgets name them.
    path : Path or None
        The MCAP, when there is one.
    result : object
        The :class:`~hil.rig.lockstep.LockstepResult`, :class:`~hil.sim.closed_loop.SimResult`
        or :class:`~hil.logs.analysis.RunAnalysis`.
    host_probe : HostProbe or None
    """

    name: str
    mode: str
    metrics: dict
    path: Path | None = None
    result: object = field(default=None, repr=False)
    host_probe: object = None

    def report(self, out_dir) -> Path:
        """Write ``hil report``'s HTML for this run (needs an MCAP: ``mcap=True`` or a recorded run)."""
        from hil.logs.analysis import RunAnalysis, analyse_run
        from hil.logs.report import write_report

        if self.path is None:
            raise ValueError(f"run {self.name} has no MCAP; use hil_run(..., mcap=True)")
        a = self.result if isinstance(self.result, RunAnalysis) else analyse_run(self.path)
        return write_report(a, out_dir)


def _nan_metrics() -> dict:
    from hil.logs.budget import BASE_METRICS

    return {k: math.nan for k in BASE_METRICS}


def load_run(run) -> HilRun:
    """A recorded run (``runs/<name>/`` or a ``.mcap``), analysed as ``hil check`` does."""
    from hil.logs.analysis import analyse_run

    a = analyse_run(run)
    return HilRun(name=a.scenario_name or a.path.stem, mode="recorded", metrics=a.metrics(), path=a.path, result=a,
                  host_probe=a.host_probe)


def run_scenario(scenario, *, mode: str = "lockstep", n_steps: int | None = None, duration_s: float | None = None,
                 mcap: bool = False, out_dir=None) -> HilRun:
    """Run a scenario TOML in lockstep or in the offline simulator (see the module docstring)."""
    import numpy as np

    from hil.scenario import load_scenario
    from hil.sim.metrics import run_metrics
    from hil.sim.scenario_run import simulate_scenario

    scen = load_scenario(scenario)
    m = _nan_metrics()
    if mode not in ("lockstep", "sim"):
        raise ValueError(f"mode must be 'lockstep' or 'sim', got {mode!r}")
    if mode == "sim" or not mcap:
        sim = simulate_scenario(scen)
        _, ey_sim, _ = sim.trace(0)
    if mode == "sim":
        rm = sim.metrics[0]
        m.update({k: float(getattr(rm, k)) for k in ("max_abs_ey_m", "rms_ey_m", "max_abs_steer_rad",
                                                     "max_steer_rate_rad_s")})
        m["sim_max_abs_ey_m"] = rm.max_abs_ey_m
        m["max_abs_ey_diff_sim_m"] = 0.0
        return HilRun(name=scen.name, mode="sim", metrics=m, result=sim)
    if mcap:
        from hil.logs.analysis import analyse_run
        from hil.logs.synth import lockstep_run_mcap

        out = Path(out_dir if out_dir is not None else ".") / f"{scen.name}.mcap"
        res, path = lockstep_run_mcap(scenario, out, n_steps=n_steps, duration_s=duration_s)
        a = analyse_run(path)
        return HilRun(name=scen.name, mode="lockstep", metrics=a.metrics(), path=path, result=a)
    from hil.rig.lockstep import run_lockstep

    res = run_lockstep(scen, n_steps=n_steps, duration_s=duration_s)
    rm = run_metrics(res.e_y_m, res.steer_rad, res.dt_s, divergence_bound_m=1.0)
    m.update({k: float(getattr(rm, k)) for k in ("max_abs_ey_m", "rms_ey_m", "max_abs_steer_rad",
                                                 "max_steer_rate_rad_s")})
    n = min(res.e_y_m.size, ey_sim.size)
    m["sim_max_abs_ey_m"] = float(np.max(np.abs(ey_sim[:n]))) if n else math.nan
    m["max_abs_ey_diff_sim_m"] = float(np.max(np.abs(res.e_y_m[:n] - ey_sim[:n]))) if n else math.nan
    gw = res.gateway
    for d in ("fwd", "back"):
        st = gw.direction(d)
        a = np.asarray(st.applied_s, dtype=float)
        if a.size:
            for p, q in (("p50", 50), ("p90", 90), ("p99", 99), ("p99_9", 99.9)):
                m[f"delay_{d}_{p}_s"] = float(np.percentile(a, q))
            m[f"delay_{d}_max_s"] = float(a.max())
            m[f"delay_{d}_mean_s"] = float(a.mean())
        m[f"frames_lost.{d}"] = float(st.lost)
    m["frames_lost"] = float(gw.frames_lost)
    m["failsafe_events"] = float(res.plant.failsafe_events + res.ecu.failsafe_events)
    m["frames_total"] = float(sum(sum(c.values()) for c in res.frame_counts.values()))
    m["duration_s"] = res.n_steps * res.dt_s
    return HilRun(name=scen.name, mode="lockstep", metrics=m, result=res)


def assert_budget(run: HilRun, budget, *, junit: str | os.PathLike | None = None) -> None:
    """Fail with a readable table unless ``run`` meets ``budget`` (a TOML path, a dict, or a Budget).

    A run the budget refuses to judge (host too noisy) is skipped via
    :func:`pytest.skip`. ``junit`` also writes ``hil check``'s JUnit XML.
    """
    __tracebackhide__ = True  # pytest shows the user's call, not this helper
    from hil.logs.budget import check_budget, format_table, junit_xml

    result = check_budget(run.metrics, budget, host_probe=run.host_probe, run=run.name)
    if junit is not None:
        Path(junit).write_text(junit_xml(result), encoding="utf-8")
    if not result.judged:
        pytest.skip(f"hil budget {result.budget.name!r} for {run.name}: {result.verdict()}")
    if result.failures:
        raise AssertionError(f"hil budget {result.budget.name!r} not met by {run.name} ({run.mode}):\n"
                             + format_table(result))


class _RunFactory:
    """The ``hil_run`` fixture: call it with a scenario, or ``.load(run)`` a recorded run."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path

    def __call__(self, scenario, *, mode: str = "lockstep", n_steps: int | None = None,
                 duration_s: float | None = None, mcap: bool = False) -> HilRun:
        return run_scenario(scenario, mode=mode, n_steps=n_steps, duration_s=duration_s, mcap=mcap,
                            out_dir=self.tmp_path)

    @staticmethod
    def load(run) -> HilRun:
        return load_run(run)


@pytest.fixture
def hil_run(tmp_path) -> _RunFactory:
    """Run a scenario (``hil_run(path, mode="lockstep"|"sim", mcap=False)``) or ``hil_run.load(run)``."""
    return _RunFactory(tmp_path)


@pytest.fixture(name="assert_budget")
def assert_budget_fixture():
    """:func:`assert_budget` as a fixture (no import needed)."""
    return assert_budget
