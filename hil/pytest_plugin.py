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
    encoded frames in simulated time, deterministic on any machine. Every
    frame is logged (:func:`hil.logs.synth.lockstep_run_mcap`) and the log
    analysed exactly as ``hil check`` does: the metrics are the run's
    :class:`~hil.logs.metrics.RunMetrics`, one definition for every
    producer. Timing metrics (jitter, wake latency, deadline misses) are not
    measured in simulated time. With ``mcap=True`` the log is kept
    (``run.path``), else it is removed after the analysis.
``"rig"``
    ``hil run``'s orchestrator (:func:`hil.run.orchestrator.run_scenario`):
    broker, logger, gateway, plant and ECU as processes, on the scenario's
    clock (or ``clock=``); then ``summary.json`` as ``hil run`` writes it
    (:func:`hil.logs.summary.summarize_run`), whose ``metrics`` are the run's.
``"sim"``
    The offline simulator only (:func:`hil.sim.scenario_run.simulate_scenario`): the
    tracking metrics of :func:`hil.logs.metrics.tracking_metrics` on the simulated trace.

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
        ``lockstep``, ``rig``, ``sim`` or ``recorded``.
    metrics : dict
        Metric name -> value (NaN: not measured), as budgets name them.
    path : Path or None
        The MCAP, when there is one.
    result : object
        The :class:`~hil.logs.analysis.RunAnalysis` (lockstep, recorded), the ``summary.json`` dict (rig)
        or the :class:`~hil.sim.closed_loop.SimResult` (sim).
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


def load_run(run) -> HilRun:
    """A recorded run (``runs/<name>/`` or a ``.mcap``), analysed as ``hil check`` does."""
    from hil.logs.analysis import analyse_run

    a = analyse_run(run)
    return HilRun(name=a.scenario_name or a.path.stem, mode="recorded", metrics=a.metrics(), path=a.path, result=a,
                  host_probe=a.host_probe)


def _sim_metrics(scen) -> HilRun:
    from hil.logs.metrics import RunMetrics, tracking_metrics
    from hil.sim.scenario_run import simulate_scenario

    sim = simulate_scenario(scen)
    _, e_y, steer = sim.trace(0)
    m = tracking_metrics(e_y, steer, scen.dt_s)
    metrics = RunMetrics(**m, sim_max_abs_ey_m=m["max_abs_ey_m"], max_abs_ey_diff_sim_m=0.0).as_dict()
    return HilRun(name=scen.name, mode="sim", metrics=metrics, result=sim)


def _rig_run(scenario, *, clock, duration_s, out_dir) -> HilRun:
    from hil.logs.summary import summarize_run
    from hil.run.orchestrator import RunOptions, run_scenario

    options = RunOptions(scenario_file=Path(scenario), out_dir=Path(out_dir if out_dir is not None else "runs"),
                         clock=clock, duration_s=duration_s, plots=False, progress=False)
    outcome = run_scenario(options)
    summary = summarize_run(outcome, plots=False)
    metrics = {k: (math.nan if v is None else float(v)) for k, v in summary["metrics"].items()}
    from hil.rt.hostprobe import read_host_probe

    return HilRun(name=summary["scenario"], mode="rig", metrics=metrics, path=outcome.run_dir / "run.mcap",
                  result=summary, host_probe=read_host_probe(None, summary))


def run_scenario(scenario, *, mode: str = "lockstep", n_steps: int | None = None, duration_s: float | None = None,
                 mcap: bool = False, out_dir=None, clock: str | None = None) -> HilRun:
    """Run a scenario in lockstep, on the rig's processes or in the offline simulator (see the module docstring)."""
    import tempfile

    from hil.logs.analysis import analyse_run
    from hil.logs.synth import lockstep_run_mcap
    from hil.scenario import load_scenario

    if mode not in ("lockstep", "rig", "sim"):
        raise ValueError(f"mode must be 'lockstep', 'rig' or 'sim', got {mode!r}")
    scen = load_scenario(scenario)
    if mode == "sim":
        return _sim_metrics(scen)
    if mode == "rig":
        return _rig_run(scenario, clock=clock, duration_s=duration_s, out_dir=out_dir)
    with tempfile.TemporaryDirectory(prefix="hil-lockstep-") as tmp:
        out = Path(out_dir if mcap and out_dir is not None else (Path.cwd() if mcap else tmp)) / f"{scen.name}.mcap"
        _, path = lockstep_run_mcap(scenario, out, n_steps=n_steps, duration_s=duration_s)
        a = analyse_run(path)
    return HilRun(name=scen.name, mode="lockstep", metrics=a.metrics(), path=path if mcap else None, result=a)


def assert_budget(run: HilRun, budget, *, junit: str | os.PathLike | None = None) -> None:
    """Fail with a readable table unless ``run`` meets ``budget`` (a TOML path, a dict, or a Budget).

    A run the budget refuses to judge (host too noisy) is skipped via
    :func:`pytest.skip`. ``junit`` also writes ``hil check``'s JUnit XML.
    """
    __tracebackhide__ = True  # pytest shows the user's call, not this helper
    from hil.logs.budget import check_budget, format_table, junit_xml, write_junit

    result = check_budget(run.metrics, budget, host_probe=run.host_probe, run=run.name)
    if junit is not None:
        write_junit(junit, junit_xml(result))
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
                 duration_s: float | None = None, mcap: bool = False, clock: str | None = None) -> HilRun:
        return run_scenario(scenario, mode=mode, n_steps=n_steps, duration_s=duration_s, mcap=mcap,
                            out_dir=self.tmp_path, clock=clock)

    @staticmethod
    def load(run) -> HilRun:
        return load_run(run)


@pytest.fixture
def hil_run(tmp_path) -> _RunFactory:
    """Run a scenario (``hil_run(path, mode="lockstep"|"rig"|"sim", mcap=False)``) or ``hil_run.load(run)``."""
    return _RunFactory(tmp_path)


@pytest.fixture(name="assert_budget")
def assert_budget_fixture():
    """:func:`assert_budget` as a fixture (no import needed)."""
    return assert_budget
