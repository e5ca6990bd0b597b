"""Timing and tracking budgets: a TOML file of limits, pass/fail per metric, JUnit XML for CI.

Budget file
-----------
::

    name = "slc nightly"                 # optional: the JUnit suite name
    max_host_noise_p99_s = 0.002         # optional: refuse to judge a run made on a noisier host

    [limits]                             # metric = upper limit, or {min = .., max = ..}
    period_jitter_p99_s = 0.0005
    wake_latency_p99_s = 0.001
    deadline_misses = 0
    frames_lost = 0
    delay_fwd_p99_s = { min = 0.095, max = 0.106 }
    max_abs_ey_m = 0.3
    "period_jitter_p99_s.TRACKING_STATE@plant" = 0.0002

A bare number is an upper limit (``measured <= limit``); a table may give
``min``, ``max`` or both, inclusive. Metric names are those of
:class:`hil.logs.metrics.RunMetrics` (docs/running.md lists them); a
name with an unknown base is a mistake in the budget (a one-line
:class:`~hil.errors.ConfigError` naming the closest metrics), a known name the
run did not measure (e.g. no ``/timing`` channels) fails its check.

Verdicts and exit codes of ``hil check`` (:attr:`BudgetResult.exit_code`)
--------------------------------------------------------------------------
=====  ==========================================================================
0      every limit holds
1      at least one limit is exceeded or a limited metric was not measured
2      bad input: unreadable run or budget, unknown metric (``hil``'s usual error exit)
3      not judged: the host was noisier than ``max_host_noise_p99_s`` allows (or the
       run has no host probe record while the budget asks for one); every check is
       reported as skipped, so CI shows "not run", not "failed"
=====  ==========================================================================
"""

from __future__ import annotations

import datetime as _dt
import difflib
import math
import os
import socket
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

from hil.errors import ConfigError
from hil.logs.metrics import metric_names

__all__ = ["EXIT_PASS", "EXIT_FAIL", "EXIT_BAD_INPUT", "EXIT_NOT_JUDGED", "BASE_METRICS", "Limit", "Budget",
           "MetricCheck", "BudgetResult", "load_budget", "parse_budget", "check_budget", "junit_xml",
           "junit_error_xml", "format_table"]

EXIT_PASS, EXIT_FAIL, EXIT_BAD_INPUT, EXIT_NOT_JUDGED = 0, 1, 2, 3

#: Metric names a budget may limit: the fields of :class:`hil.logs.metrics.RunMetrics` (the one definition);
#: ``NAME.QUALIFIER`` (a node, a direction, ``MESSAGE@segment``) is accepted for the names marked per-item there.
BASE_METRICS = metric_names()


@dataclass(frozen=True)
class Limit:
    """Bounds of one metric (inclusive; None: unbounded on that side)."""

    min: float | None = None
    max: float | None = None

    def describe(self, fmt=lambda v: f"{v:g}") -> str:
        if self.min is not None and self.max is not None:
            return f"{fmt(self.min)} .. {fmt(self.max)}"
        if self.max is not None:
            return f"<= {fmt(self.max)}"
        return f">= {fmt(self.min)}"


@dataclass(frozen=True)
class Budget:
    """A parsed budget file."""

    name: str
    limits: dict
    max_host_noise_p99_s: float | None = None
    source: str = ""


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _flatten(prefix: str, value, out: dict, where: str) -> None:
    if isinstance(value, Mapping):
        keys = set(value)
        if keys and keys <= {"min", "max"}:
            lo = _number(value["min"], f"{where}: {prefix}.min") if "min" in value else None
            hi = _number(value["max"], f"{where}: {prefix}.max") if "max" in value else None
            if lo is not None and hi is not None and lo > hi:
                raise ConfigError(f"{where}: {prefix} has min {lo:g} > max {hi:g}")
            out[prefix] = Limit(lo, hi)
            return
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out, where)
        return
    out[prefix] = Limit(max=_number(value, f"{where}: {prefix}"))


def check_metric_name(name: str, where: str = "budget") -> str:
    """Return ``name`` if its base is a known metric, else raise with the closest names."""
    base = name.split(".", 1)[0]
    if base in BASE_METRICS:
        return name
    close = difflib.get_close_matches(base, BASE_METRICS, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else "; see docs/logs.md for the metric names"
    raise ConfigError(f"{where}: unknown metric {name!r}{hint}")


def parse_budget(data: Mapping, *, source: str = "budget", default_name: str = "budget") -> Budget:
    """Validate a parsed budget (a dict as from TOML).

    Raises
    ------
    ConfigError
        Unknown keys, a missing or empty ``[limits]`` table, a non-number, min > max, an unknown metric.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: a budget must be a table")
    data = dict(data)
    name = data.pop("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{source}: name must be a non-empty string")
    data.pop("description", None)
    noise = data.pop("max_host_noise_p99_s", None)
    if noise is not None:
        noise = _number(noise, f"{source}: max_host_noise_p99_s")
        if noise <= 0:
            raise ConfigError(f"{source}: max_host_noise_p99_s must be > 0 s")
    limits_raw = data.pop("limits", None)
    if data:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(sorted(data))} (metrics go in the [limits] table)")
    if not isinstance(limits_raw, Mapping) or not limits_raw:
        raise ConfigError(f"{source}: needs a [limits] table with at least one metric")
    limits: dict[str, Limit] = {}
    _flatten("", limits_raw, limits, source)
    for k in limits:
        check_metric_name(k, source)
    return Budget(name=name, limits=limits, max_host_noise_p99_s=noise, source=source)


def load_budget(budget: str | os.PathLike | Mapping | Budget) -> Budget:
    """A :class:`Budget` from a TOML file, a dict, or a Budget.

    Raises
    ------
    ConfigError
        Missing or malformed file, or an invalid budget.
    """
    if isinstance(budget, Budget):
        return budget
    if isinstance(budget, Mapping):
        return parse_budget(budget)
    p = Path(budget)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"budget file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read budget file {p}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: malformed TOML: {exc}") from None
    return parse_budget(data, source=str(p), default_name=p.stem)


@dataclass(frozen=True)
class MetricCheck:
    """One limit against the run.

    Attributes
    ----------
    name : str
    measured : float
        NaN if the run did not measure it.
    limit : Limit
    status : {"pass", "fail", "missing", "skipped"}
    message : str
        ``measured 1.2 ms > limit 1 ms`` and the like.
    """

    name: str
    measured: float
    limit: Limit
    status: str
    message: str

    @property
    def passed(self) -> bool:
        return self.status == "pass"


@dataclass
class BudgetResult:
    """All checks of a budget against one run, and the verdict."""

    budget: Budget
    checks: list
    judged: bool
    host_message: str
    run: str = ""
    time_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def failures(self) -> list:
        return [c for c in self.checks if c.status in ("fail", "missing")]

    @property
    def exit_code(self) -> int:
        if not self.judged:
            return EXIT_NOT_JUDGED
        return EXIT_FAIL if self.failures else EXIT_PASS

    def verdict(self) -> str:
        if not self.judged:
            return f"NOT JUDGED: {self.host_message}"
        n, f = len(self.checks), len(self.failures)
        return f"FAIL: {f} of {n} limits not met" if f else f"PASS: all {n} limits met"


def _fmt(name: str, v: float) -> str:
    from hil.logs.report import format_value

    return format_value(name, v)


def check_budget(metrics: Mapping[str, float], budget: Budget | Mapping | str | os.PathLike, *,
                 host_probe=None, run: str = "") -> BudgetResult:
    """Judge ``metrics`` (:meth:`RunAnalysis.metrics`) against a budget.

    Parameters
    ----------
    metrics : mapping of str to float
    budget : Budget, dict or path
    host_probe : hil.rt.hostprobe.HostProbe, optional
        The run's probe; with ``max_host_noise_p99_s`` in the budget a noisier
        (or missing) probe makes the result *not judged*.
    run : str
        Name of the run for messages and JUnit.
    """
    budget = load_budget(budget)
    judged, host_msg = True, ""
    if budget.max_host_noise_p99_s is not None:
        lim = budget.max_host_noise_p99_s
        if host_probe is None:
            judged = False
            host_msg = (f"the budget allows host noise up to p99 {_fmt('x_s', lim)} but the run has no host probe "
                        "record (hil.host_probe); cannot tell how noisy the host was")
        elif not host_probe.wake_latency_p99_s <= lim:
            judged = False
            host_msg = (f"host too noisy: probe wake latency p99 {_fmt('x_s', host_probe.wake_latency_p99_s)} > "
                        f"{_fmt('x_s', lim)} allowed by the budget; the run says nothing about the controller")
        else:
            host_msg = (f"host probe p99 {_fmt('x_s', host_probe.wake_latency_p99_s)} <= {_fmt('x_s', lim)}")
    checks = []
    for name, limit in budget.limits.items():
        v = metrics.get(name, math.nan)
        v = math.nan if v is None else float(v)
        lim_text = limit.describe(lambda x: _fmt(name, x))
        if not judged:
            checks.append(MetricCheck(name, v, limit, "skipped", host_msg))
        elif not math.isfinite(v):
            checks.append(MetricCheck(name, v, limit, "missing", f"{name} was not measured in this run "
                                      f"(limit {lim_text})"))
        elif limit.max is not None and v > limit.max:
            checks.append(MetricCheck(name, v, limit, "fail",
                                      f"measured {_fmt(name, v)} > limit {_fmt(name, limit.max)}"))
        elif limit.min is not None and v < limit.min:
            checks.append(MetricCheck(name, v, limit, "fail",
                                      f"measured {_fmt(name, v)} < limit {_fmt(name, limit.min)}"))
        else:
            checks.append(MetricCheck(name, v, limit, "pass", f"measured {_fmt(name, v)}, limit {lim_text}"))
    return BudgetResult(budget=budget, checks=checks, judged=judged, host_message=host_msg, run=run)


def format_table(result: BudgetResult) -> str:
    """A fixed-width table: metric | measured | limit | verdict (and the verdict line)."""
    rows = [("metric", "measured", "limit", "verdict")]
    for c in result.checks:
        meas = "—" if not math.isfinite(c.measured) else _fmt(c.name, c.measured)
        rows.append((c.name, meas, c.limit.describe(lambda x, n=c.name: _fmt(n, x)), c.status.upper()))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(x.ljust(w[i]) for i, x in enumerate(r)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w[i] for i in range(4)))
    if result.host_message and result.judged:
        lines.append(result.host_message)
    lines.append(result.verdict())
    return "\n".join(lines)


def junit_xml(result: BudgetResult, *, classname: str | None = None) -> str:
    """JUnit XML of a result: one ``<testcase>`` per metric, a ``<failure>`` with measured vs limit.

    The layout is the common JUnit schema CI systems read (Jenkins, GitLab, GitHub
    test reporters): ``<testsuites><testsuite ...><properties/><testcase/>...
    <system-out/></testsuite></testsuites>``. A metric not measured is a failure
    of type ``NotMeasured``; a run not judged has every testcase ``<skipped>``.
    """
    n = len(result.checks)
    fails = sum(1 for c in result.checks if c.status in ("fail", "missing"))
    skipped = sum(1 for c in result.checks if c.status == "skipped")
    t = f"{result.time_s:.3f}"
    root = ET.Element("testsuites", name="hil check", tests=str(n), failures=str(fails), errors="0",
                      skipped=str(skipped), time=t)
    suite = ET.SubElement(root, "testsuite", name=result.budget.name, tests=str(n), failures=str(fails),
                          errors="0", skipped=str(skipped), time=t,
                          timestamp=_dt.datetime.now().replace(microsecond=0).isoformat(),
                          hostname=socket.gethostname())
    props = ET.SubElement(suite, "properties")
    for k, v in (("run", result.run), ("budget", result.budget.source), ("verdict", result.verdict()),
                 ("exit_code", str(result.exit_code)), ("host", result.host_message)):
        ET.SubElement(props, "property", name=k, value=str(v))
    cls = classname or f"hil.check.{result.budget.name}"
    for c in result.checks:
        case = ET.SubElement(suite, "testcase", name=c.name, classname=cls, time="0")
        if c.status == "fail":
            el = ET.SubElement(case, "failure", message=c.message, type="BudgetExceeded")
            el.text = f"{c.name}: {c.message}"
        elif c.status == "missing":
            el = ET.SubElement(case, "failure", message=c.message, type="NotMeasured")
            el.text = c.message
        elif c.status == "skipped":
            ET.SubElement(case, "skipped", message=c.message)
    out = ET.SubElement(suite, "system-out")
    out.text = format_table(result)
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def junit_error_xml(message: str, *, run: str = "", budget: str = "") -> str:
    """JUnit XML for a check that could not run (bad input): one ``<testcase>`` with an ``<error>``."""
    root = ET.Element("testsuites", name="hil check", tests="1", failures="0", errors="1", skipped="0", time="0")
    suite = ET.SubElement(root, "testsuite", name=Path(budget).stem if budget else "budget", tests="1",
                          failures="0", errors="1", skipped="0", time="0",
                          timestamp=_dt.datetime.now().replace(microsecond=0).isoformat(),
                          hostname=socket.gethostname())
    props = ET.SubElement(suite, "properties")
    for k, v in (("run", run), ("budget", budget), ("exit_code", str(EXIT_BAD_INPUT))):
        ET.SubElement(props, "property", name=k, value=v)
    case = ET.SubElement(suite, "testcase", name="hil check", classname="hil.check", time="0")
    el = ET.SubElement(case, "error", message=message, type="BadInput")
    el.text = message
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
