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
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

from hil.errors import ConfigError
from hil.logs.metrics import ITEM_ONLY, metric_names
from hil.logs.units import format_value
from hil.toml_table import Table, load_toml, shown

__all__ = ["EXIT_PASS", "EXIT_FAIL", "EXIT_BAD_INPUT", "EXIT_NOT_JUDGED", "BASE_METRICS", "PER_ITEM", "Limit",
           "Budget", "MetricCheck", "BudgetResult", "load_budget", "parse_budget", "check_budget", "junit_xml",
           "junit_error_xml", "write_junit", "xml_text", "format_table"]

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


def _per_item() -> dict[str, str]:
    """Base metric -> what names its items, read from :class:`~hil.logs.metrics.RunMetrics`' own field
    descriptions (``"`.<node>` (p50, p99, max)"`` on a family's first field covers those of the family)."""
    from dataclasses import fields

    from hil.logs.metrics import ITEM_ONLY, RunMetrics

    def kind(text: str) -> str | None:
        if "@" in text:
            return "message@segment"
        if "<node>.<reason>" in text:
            return "node[.reason]"
        if "<node>" in text:
            return "node"
        if "`.fwd`" in text:
            return "direction"
        if "<segment>" in text:
            return "segment"
        return None

    out: dict[str, str] = {}
    scalar = [f for f in fields(RunMetrics) if f.name != "items"]
    for f in scalar:
        k = kind(f.metadata.get("items", ""))
        if k is None:
            continue
        fam, only = f.metadata.get("family", ""), re.search(r"\(([a-z0-9_, ]+)[;)]", f.metadata["items"])
        members = [g.name for g in scalar if fam and g.metadata.get("family") == fam] or [f.name]
        if only:
            pcts = [p.strip() for p in only.group(1).split(",")]
            members = [m for m in members if any(m.endswith(f"_{p}_s") for p in pcts)] or [f.name]
        out.update({m: k for m in members})
    out.update({name: kind(spec[-1]) for name, spec in ITEM_ONLY.items() if kind(spec[-1])})
    return out


#: Metrics with per-item values, and what names an item (``frames_lost.fwd``, ``deadline_misses.ecu``):
#: as :class:`~hil.logs.metrics.RunMetrics` describes its fields.
PER_ITEM = _per_item()
#: Metrics that exist only per item.
ONLY_PER_ITEM = frozenset(ITEM_ONLY)
_QUALIFIER = {
    "message@segment": (re.compile(r"^[A-Za-z_][A-Za-z0-9_]*@[^\s@.]+$"), "MESSAGE@segment, e.g. TRACKING_STATE@plant"),
    "node": (re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$"), "a node name, e.g. ecu"),
    "node[.reason]": (re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*(\.[A-Za-z0-9_-]+)?$"), "a node, or node.reason"),
    "direction": (re.compile(r"^(fwd|back)$"), "fwd or back"),
    "segment": (re.compile(r"^[^\s@.]+$"), "a segment name, e.g. plant"),
}
_RANGE_KEYS = ("min", "max")


def _limit(parent: Table, key: str) -> Limit:
    """``parent[key]``: a number (upper limit) or a ``{min, max}`` table (inclusive), checked."""
    if not isinstance(parent.data.get(key), dict):
        return Limit(max=parent.number(key))
    rng = parent.table(key, inline=True)
    lo, hi = rng.number("min", None), rng.number("max", None)
    rng.done()
    if lo is None and hi is None:
        raise rng.fail("a range needs min, max or both, e.g. { min = 0.095, max = 0.106 }")
    if lo is not None and hi is not None and lo > hi:
        raise rng.fail(f"min {lo:g} > max {hi:g}")
    return Limit(lo, hi)


def _qualifier(base: str, item: str, where: str) -> str:
    kind = PER_ITEM.get(base)
    if kind is None:
        per = ", ".join(sorted(PER_ITEM))
        raise ConfigError(f"{where}: {base} has no per-item values (only {per} do)")
    pattern, what = _QUALIFIER[kind]
    if not pattern.match(item):
        raise ConfigError(f"{where}: {shown(item)} does not name an item of {base} ({what})")
    return f"{base}.{item}"


def _limits(table: Table) -> dict:
    """``[limits]`` -> ``{metric: Limit}``: every name known, every value a limit (one-line errors)."""
    out: dict[str, Limit] = {}
    for key in list(table.data):
        base, dot, item = str(key).partition(".")
        check_metric_name(base, table.where)
        value = table.data[key]
        if dot:
            out[_qualifier(base, item, table.key_name(key))] = _limit(table, key)
        elif isinstance(value, dict) and value and not set(value) & set(_RANGE_KEYS) and base in PER_ITEM:
            items = table.table(key, inline=True)  # period_jitter_p99_s = { "TRACKING_STATE@plant" = 2e-4 }
            for sub in list(items.data):
                out[_qualifier(base, str(sub), items.key_name(sub))] = _limit(items, sub)
            items.done()
        elif base in ONLY_PER_ITEM:
            raise table.fail(f"{base} is per item only ({base}.<{PER_ITEM[base]}>)")
        else:
            out[key] = _limit(table, key)
    table.done()
    return out


def check_metric_name(name: str, where: str = "budget") -> str:
    """Return ``name`` if its base is a known metric, else raise with the closest names."""
    base = name.split(".", 1)[0]
    if base in BASE_METRICS:
        return name
    close = difflib.get_close_matches(base, BASE_METRICS, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else "; see docs/logs.md for the metric names"
    raise ConfigError(f"{where}: unknown metric {shown(name)}{hint}")


def parse_budget(data: Mapping, *, source: str = "budget", default_name: str = "budget") -> Budget:
    """Validate a parsed budget (a dict as from TOML), with the project's one TOML validator.

    Raises
    ------
    ConfigError
        Unknown keys, a missing or empty ``[limits]`` table, an empty or misspelt range, a
        non-number, min > max, an unknown metric or item (one line each).
    """
    t = Table(dict(data) if isinstance(data, Mapping) else data, source)
    name = t.string("name", default_name)
    t.value("description", str, "")
    noise = t.number("max_host_noise_p99_s", None, above=0.0)
    if not t.has("limits"):
        t.done()  # metrics outside [limits] are the likelier mistake: name them
    limits = t.table("limits", required=True)
    t.done()
    if not limits.data:
        raise limits.fail("needs at least one metric")
    return Budget(name=name, limits=_limits(limits), max_host_noise_p99_s=noise, source=source)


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
    return parse_budget(load_toml(p, "budget"), source=str(p), default_name=p.stem)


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


_XML_BAD = re.compile("[^\t\n\r\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def xml_text(text) -> str:
    """``text`` with every character XML 1.0 forbids (control characters, lone surrogates) written as ``\\xNN``."""
    return _XML_BAD.sub(lambda m: f"\\x{ord(m.group()):02x}", str(text))


def _el(parent, tag: str, text: str | None = None, **attrs) -> ET.Element:
    el = ET.SubElement(parent, tag, {k: xml_text(v) for k, v in attrs.items()})
    if text is not None:
        el.text = xml_text(text)
    return el


def _root(suite_name: str, n: int, fails: int, errors: int, skipped: int, time_s: str):
    # <testsuites> carries no "skipped" (Jenkins' junit-10.xsd has none); <testsuite> does.
    root = ET.Element("testsuites", {"name": "hil check", "tests": str(n), "failures": str(fails),
                                     "errors": str(errors), "time": time_s})
    suite = _el(root, "testsuite", name=suite_name, tests=str(n), failures=str(fails), errors=str(errors),
                skipped=str(skipped), time=time_s, timestamp=_dt.datetime.now().replace(microsecond=0).isoformat(),
                hostname=socket.gethostname())
    return root, suite


def _xml(root) -> str:
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def junit_xml(result: BudgetResult, *, classname: str | None = None) -> str:
    """JUnit XML of a result: one ``<testcase>`` per metric, a ``<failure>`` with measured vs limit.

    Valid against Jenkins' ``junit-10.xsd`` (``tests/data/junit-10.xsd``), which GitLab and GitHub
    test reporters read too: ``<testsuites><testsuite ...><properties/><testcase/>...
    <system-out/></testsuite></testsuites>``. A metric not measured is a failure of type
    ``NotMeasured``; a run not judged has every testcase ``<skipped>``. Every name and text is
    XML-escaped, and characters XML cannot hold (control characters) are written as ``\\xNN``.
    """
    n = len(result.checks)
    fails = sum(1 for c in result.checks if c.status in ("fail", "missing"))
    skipped = sum(1 for c in result.checks if c.status == "skipped")
    root, suite = _root(result.budget.name, n, fails, 0, skipped, f"{max(result.time_s, 0.0):.3f}")
    props = _el(suite, "properties")
    for k, v in (("run", result.run), ("budget", result.budget.source), ("verdict", result.verdict()),
                 ("exit_code", str(result.exit_code)), ("host", result.host_message)):
        _el(props, "property", name=k, value=str(v))
    cls = classname or f"hil.check.{result.budget.name}"
    for c in result.checks:
        case = _el(suite, "testcase", name=c.name, classname=cls, time="0")
        if c.status == "fail":
            _el(case, "failure", f"{c.name}: {c.message}", message=c.message, type="BudgetExceeded")
        elif c.status == "missing":
            _el(case, "failure", c.message, message=c.message, type="NotMeasured")
        elif c.status == "skipped":
            _el(case, "skipped", message=c.message)
    _el(suite, "system-out", format_table(result))
    return _xml(root)


def junit_error_xml(message: str, *, run: str = "", budget: str = "") -> str:
    """JUnit XML for a check that could not run (bad input): one ``<testcase>`` with an ``<error>``."""
    root, suite = _root(Path(budget).stem if budget else "budget", 1, 0, 1, 0, "0")
    props = _el(suite, "properties")
    for k, v in (("run", run), ("budget", budget), ("exit_code", str(EXIT_BAD_INPUT))):
        _el(props, "property", name=k, value=v)
    case = _el(suite, "testcase", name="hil check", classname="hil.check", time="0")
    _el(case, "error", message, message=message, type="BadInput")
    return _xml(root)


def write_junit(path: str | os.PathLike, xml: str) -> Path:
    """Write JUnit XML to ``path``, creating missing folders (``out/hil-check.xml`` in a fresh checkout)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(xml, encoding="utf-8")
    return p
