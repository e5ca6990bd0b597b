"""Each metric is defined once: RunMetrics' fields are the budget's names and the one table of docs/running.md."""

from __future__ import annotations

import math
from pathlib import Path

from hil.logs.analysis import analyse_run
from hil.logs.budget import BASE_METRICS, check_metric_name
from hil.logs.metrics import RunMetrics, metric_names, metrics_table
from hil.logs.synth import simulate_realtime_run

DOCS = Path(__file__).resolve().parents[1] / "docs" / "running.md"


def test_the_budget_s_metric_names_are_the_fields_of_run_metrics():
    assert tuple(BASE_METRICS) == metric_names()
    assert set(metric_names()) >= {f for f in RunMetrics.__dataclass_fields__ if f != "items"}


def test_docs_running_md_holds_the_metrics_table_as_the_code_defines_it():
    # The table is rendered from RunMetrics' field metadata (unit, definition, source): regenerate it with
    # python3 -c "from hil.logs.metrics import metrics_table; print(metrics_table())" when a metric changes.
    assert metrics_table() in DOCS.read_text(encoding="utf-8")


def test_every_metric_a_run_reports_is_a_budget_name_and_nan_means_not_measured(tmp_path, scenario_toml):
    (tmp_path / "s.toml").write_text(scenario_toml("metrics_run", tables="[delay]\nfwd_s = 0.002\n"))
    folder = tmp_path / "metrics_run"
    folder.mkdir()
    simulate_realtime_run(tmp_path / "s.toml", folder / "run.mcap", n_steps=300, timing_batch=0)
    a = analyse_run(folder, simulate=False)
    m = a.metrics()
    for name in m:
        check_metric_name(name)  # raises on a name the budget would not know
    assert math.isnan(m["wake_latency_p99_s"]) and math.isnan(m["sim_max_abs_ey_m"])  # no timing, no sim asked
    assert m["steps_logged"] == 300 and m["frames_total"] == sum(a.frames.values())
    assert a.run_metrics() is a.run_metrics()  # computed once
