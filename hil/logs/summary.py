"""``summary.json`` of a rig run: what ``hil run`` writes after the run, from the run folder alone.

Made on the logs floor from what the run left (:mod:`hil.run.orchestrator`):
``run.mcap``, the processes' counters (``nodes/<node>.json``), the host
probe (``host_probe.json``) and the outcome (``outcome.json`` or the
:class:`~hil.run.outcome.RunOutcome` itself), through
:func:`hil.logs.analysis.analyse_run` with the run's plan. Every metric --
``metrics``, and the headline keys below that repeat one -- is the run's
:class:`~hil.logs.metrics.RunMetrics`, the very figures ``hil check`` judges
(docs/running.md has the table).

Keys (SI units; distributions are ``{"n", "p50", "p99", "max", "mean"}``):

``metrics``
    Every :class:`~hil.logs.metrics.RunMetrics` figure by its budget name (``null``: not measured).
``steps_logged``, ``max_abs_ey_m``, ``rms_ey_m``, ``max_abs_steer_rad``, ``frames_lost``, ``failsafe_events``
    The metrics of those names.
``offline``
    The offline simulation of the run's plan (:mod:`hil.logs.offline`), unquantized and with the
    DBC quantizers, and the rig's ``e_y`` minus each, step by step (``ey_diff_max_m``,
    ``ey_diff_quantized_max_m``; 0 in lockstep).
``offline_applied``
    The oracle for "the rig is right" under any host load
    (:mod:`hil.logs.applied`): the offline simulation driven by the per-step
    delays the log shows the rig applied (which command each plant step
    integrated, which ``e_y`` each ECU step used), with the bus's quantization,
    against the rig's ``e_y`` (``ey_diff_max_m``: 0 up to float noise), over
    ``steps_compared`` steps; ``ecu_lag_steps``, ``notes``.
``delay_fwd_s``, ``delay_back_s``
    Delays the gateway *applied* (release time - receive time, its own
    clock), from its counters; ``delay_lateness_s`` per direction: applied -
    scheduled; ``delay_requested``: the models; ``delay_logged_s``: the same
    frames matched across the segments in the log (receive to receive; the ``delay_*`` metrics).
``loop_latency_s``
    Plant -> ECU -> plant: from ``TRACKING_STATE`` with ``STEP = n`` on the
    plant segment to the first ``STEERING_CMD`` carrying ``STEP = n`` there
    (broker receive times), injected delays included.
``command_age_s``
    Per plant step, the age of the steering command in force (:func:`command_age`),
    and its ``nominal`` value ``dt + fwd + back`` (:attr:`hil.scenario.RunPlan.nominal_command_age_s`).
``period_jitter_s``
    Per ``MESSAGE@segment``: ``|gap - cycle time|`` of the logged receive times.
``deadline_misses``, ``wake_latency_s``
    Per node (``plant``, ``ecu``, ``gateway``): the ``deadline_misses.<node>`` and
    ``wake_latency_*_s.<node>`` metrics (exit statistics, else the ``/timing`` channel); ``null`` without a loop.
``frames``, ``frames_lost_detail``, ``frames_rejected``
    Frames logged per segment; every frame that did not arrive by cause
    (:mod:`hil.logs.loss`: loss model, bus, logger, unknown); frames refused per node and reason.
``failsafe``
    Per fail-safe: node, reason, step, time.
``host_probe``
    The ``hil.host_probe`` record's keys as numbers (``wake_latency_p99_s``, ``stall_count``, ...).
``status``, ``message``, ``processes``, ``log_complete``
    From the outcome: :class:`~hil.run.outcome.RunStatus`, its one line, each process's pid and return codes,
    whether the logger finished its file.
``scenario``, ``clock``, ``bus``, ``n_steps``, ``duration_s``, ``realtime``, ``notes``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from hil.logs.analysis import unwrap_step
from hil.logs.counters import NODES

__all__ = ["build_summary", "summarize_run", "command_age", "distribution", "SUMMARY_FILE"]

#: The summary's file name in the run folder.
SUMMARY_FILE = "summary.json"
_HEADLINE = ("steps_logged", "max_abs_ey_m", "rms_ey_m", "max_abs_steer_rad", "frames_lost", "failsafe_events")


def distribution(values) -> dict:
    """``{"n", "p50", "p99", "max", "mean"}`` of a sample (``None`` values when empty)."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean())}


def _dist(d) -> dict:
    """A :class:`hil.rt.stats.Distribution` in the summary's shape."""
    out = {"n": d.n}
    for k in ("p50", "p99", "max", "mean"):
        v = getattr(d, f"{k}_s")
        out[k] = float(v) if v is not None and math.isfinite(v) else None
    return out


def _read_json(p: Path) -> dict | None:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _loop_latency(decoded) -> dict:
    """Plant -> ECU -> plant on the plant segment (see the module docstring)."""
    t_x, s_x = decoded.signal("TRACKING_STATE", "STEP", "plant")
    t_u, s_u = decoded.signal("STEERING_CMD", "STEP", "plant")
    if t_x.size == 0 or t_u.size == 0:
        return distribution([])
    sx, su = unwrap_step(s_x), unwrap_step(s_u)
    sx_u, ix = np.unique(sx, return_index=True)  # first send of each plant step
    su_u, iu = np.unique(su, return_index=True)  # first command answering each step
    common, a, b = np.intersect1d(sx_u, su_u, return_indices=True)
    if common.size == 0:
        return distribution([])
    lat = (t_u[iu[b]] - t_x[ix[a]]) / 1e9
    return distribution(lat[lat >= 0])


def command_age(decoded, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, age_s)``: per plant step ``n``, how old the command in force is, ``(n - STEP) dt``.

    The command in force at step ``n`` is taken as the last ``STEERING_CMD`` the
    plant segment carried before the plant's ``TRACKING_STATE(n)`` (the log's
    order on that segment is the broker's); its ``STEP`` is the plant step of
    the ``e_y`` it was computed from. In lockstep and whenever the loop keeps
    its timing this is ``dt + fwd + back`` (one step for the ZOH); a frame that
    arrived between the plant's receive and its send is attributed one step
    early, so single steps may read one ``dt`` short.
    """
    table = decoded.table
    code = table.segment_code("plant")
    ts, cm = decoded.messages.get("TRACKING_STATE"), decoded.messages.get("STEERING_CMD")
    if code is None or ts is None or cm is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    ts_keep, cm_keep = table.segment[ts.rows] == code, table.segment[cm.rows] == code
    ts_rows, ts_step = ts.rows[ts_keep], unwrap_step(ts.values["STEP"][ts_keep])
    cm_rows, cm_step = cm.rows[cm_keep], unwrap_step(cm.values["STEP"][cm_keep])
    if ts_rows.size == 0 or cm_rows.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    j = np.searchsorted(cm_rows, ts_rows) - 1
    have = j >= 0
    return ts_step[have], (ts_step[have] - cm_step[j[have]]) * dt_s


def _host_probe(run_dir: Path, realtime: dict) -> dict | None:
    """``host_probe.json`` (the ``hil.host_probe`` record's strings) as numbers, with the probe's scheduling."""
    rec = _read_json(run_dir / "host_probe.json")
    if not rec:
        return None
    out = {}
    for k, v in rec.items():
        try:
            out[k] = int(v) if str(v).lstrip("-").isdigit() else float(v)
        except (TypeError, ValueError):
            out[k] = v
    out["realtime"] = {k: (realtime or {}).get(k) for k in ("sched_policy", "priority")}
    return out


def _header(outcome, plan) -> dict:
    sc = plan.scenario
    return {"scenario": sc.name, "scenario_file": sc.source, "controller": sc.controller, "clock": plan.clock,
            "bus": outcome.bus, "rate_hz": sc.rate_hz, "dt_s": sc.dt_s, "duration_s": plan.duration_s,
            "n_steps": plan.n_steps, "wall_s": outcome.wall_s, "status": outcome.status.value,
            "message": outcome.message}


def _offline_applied(analysis) -> dict | None:
    """``summary.json``'s view of the replay of the applied inputs (:attr:`RunAnalysis.applied`)."""
    c = analysis.applied if analysis is not None else None
    if c is None:
        return None
    return {"steps_compared": c.steps, "max_abs_ey_m": c.max_abs_ey_m, "ey_diff_max_m": c.ey_diff_max_m,
            "ecu_lag_steps": c.ecu_lag_steps,
            "fwd_delay_steps": distribution(c.applied.fwd_steps()[: c.applied.exact_steps]),
            "back_delay_steps": distribution(c.applied.back_steps()[: c.applied.exact_steps])}

def _gateway_delays(s: dict, analysis, plan, notes: list) -> None:
    gw = analysis.counters.gateway if analysis is not None else None
    for d in ("fwd", "back"):
        s[f"delay_{d}_s"] = {k: gw[d]["applied_s"][k] for k in ("n", "p50", "p99", "max", "mean")} if gw else None
    s["delay_lateness_s"] = {d: gw[d]["late_s"] for d in ("fwd", "back")} if gw else None
    s["delay_requested"] = (gw or {}).get("models") or {d: {"delay": plan.gateway.delay(d).kind}
                                                        for d in ("fwd", "back")}
    if gw is None:
        notes.append("no gateway statistics (nodes/gateway.json): applied delays unknown")


def _log_figures(s: dict, analysis, plan) -> None:
    """The figures read from the log only (not metrics): delays as logged, loop latency, command age, jitter."""
    if analysis is None:
        s.update(delay_logged_s=None, loop_latency_s=None, command_age_s=None, period_jitter_s={}, frames={})
        return
    s["delay_logged_s"] = {d: _dist(m.delay) for d, m in analysis.delays.items()}
    s["loop_latency_s"] = _loop_latency(analysis.decoded)
    age_steps, age = command_age(analysis.decoded, plan.dt_s)
    keep = (age_steps >= 0) & (age_steps < plan.n_steps)
    s["command_age_s"] = {**distribution(age[keep]), "nominal": plan.nominal_command_age_s}
    s["period_jitter_s"] = {pj.key: {**_dist(pj.jitter), "late_frames": pj.late_frames,
                                     "cycles_missed": pj.cycles_missed} for pj in analysis.messages}
    s["frames"] = analysis.frames


def _nodes(s: dict, analysis, metrics: dict) -> None:
    """Per node: deadline misses and wake latency (the metrics' items), real-time setup."""
    s["deadline_misses"], s["wake_latency_s"], s["realtime"] = {}, {}, {}
    for n in NODES:
        v = metrics.get(f"deadline_misses.{n}")
        s["deadline_misses"][n] = int(v) if v is not None and math.isfinite(v) else None
        loop = analysis.loops.get(n) if analysis is not None else None
        if loop is not None:
            w = loop.wake_latency
            s["wake_latency_s"][n] = {"n": w.n, "p50": w.p50_s, "p99": w.p99_s, "max": w.max_s}
        rt = analysis.counters.node(n).get("realtime") if analysis is not None else None
        if rt:
            s["realtime"][n] = {k: rt.get(k) for k in ("sched_policy", "priority", "affinity", "memory_locked",
                                                       "gc_frozen", "warnings")}


def _failsafes(analysis, dt_s: float, seen: dict) -> list[dict]:
    """Per node that entered its fail-safe: reason, step and time from its counters, else from the log."""
    events = []
    for n in ("plant", "ecu"):
        st = analysis.counters.node_stats(n) if analysis is not None else None
        if st:
            if st.get("failsafe_events"):
                step = st["failsafe_step"]
                events.append({"node": n, "reason": st["failsafe_reason"], "step": step,
                               "t_s": None if step is None else step * dt_s, "source": "node"})
        elif analysis is not None and analysis.failsafe_events.get(n):
            events.append({"node": n, "reason": (seen or {}).get(n, ("unknown",))[0], "step": None, "t_s": None,
                           "source": "log"})
    return events


def _traces(analysis) -> dict:
    """The arrays the plots need (``summary["_traces"]``, not written)."""
    if analysis is None:
        return {"steps": np.zeros(0, np.int64), "e_y_m": np.zeros(0)}
    tr = analysis.tracking
    out = {"analysis": analysis, "steps": tr.steps if tr else np.zeros(0, np.int64),
           "e_y_m": tr.e_y_m if tr else np.zeros(0)}
    if tr is not None:
        out.update(steer_t_s=tr.steer_t_s, steer_rad=tr.steer_rad)
    return out


def build_summary(outcome, *, write: bool = True) -> dict:
    """Assemble (and write) ``summary.json`` for a finished run; see the module docstring.

    Parameters
    ----------
    outcome : hil.run.outcome.RunOutcome
        What the orchestrator returned (or :func:`hil.run.outcome.read_outcome` of the folder); its
        ``plan`` is used when present, else the run is planned again from its scenario file.

    Returns the summary; its ``"_traces"`` entry (not written) holds the arrays the plots need.
    """
    from hil.errors import HilError
    from hil.logs.analysis import analyse_run

    run_dir = Path(outcome.run_dir)
    plan = outcome.plan if outcome.plan is not None else _replan(outcome)
    s = _header(outcome, plan)
    notes: list[str] = []
    analysis = None
    try:
        analysis = analyse_run(run_dir, simulate=True, plan=plan)
        notes += analysis.notes
    except HilError as exc:
        notes.append(f"no analysis of the log: {exc}")
    metrics = analysis.run_metrics().to_json() if analysis is not None else {}
    for key in _HEADLINE:
        v = metrics.get(key)
        s[key] = (int(v) if key in ("steps_logged", "frames_lost", "failsafe_events") else v) if v is not None else None
    if s["steps_logged"] is None:
        s["steps_logged"] = 0
    sim = analysis.sim if analysis is not None else None
    s["offline"] = sim.summary_dict() if sim is not None else None
    s["offline_applied"] = _offline_applied(analysis)
    _gateway_delays(s, analysis, plan, notes)
    _log_figures(s, analysis, plan)
    _nodes(s, analysis, metrics)
    acc = analysis.frames_accounting if analysis is not None else None
    s["frames_lost_detail"] = acc.to_dict() if acc is not None else None
    s["frames_rejected"] = {n: dict(r) for n, r in acc.rejected.items()} if acc is not None else None
    s["failsafe"] = _failsafes(analysis, plan.dt_s, outcome.failsafe_seen)
    s["host_probe"] = _host_probe(run_dir, outcome.probe_realtime)
    s["processes"] = {n: {"pid": p.pid, "returncode": p.returncode, "exited_by_itself_at_s": p.exited_by_itself_at_s,
                          "final_returncode": p.final_returncode, "killed": p.killed}
                      for n, p in outcome.processes.items()}
    s["log_complete"] = outcome.log_complete
    s["metrics"] = metrics
    s["notes"] = notes
    if write:
        (run_dir / SUMMARY_FILE).write_text(json.dumps(_clean(s), indent=2, allow_nan=False) + "\n",
                                            encoding="utf-8")
    s["_traces"] = _traces(analysis)
    return s


def _replan(outcome):
    """The plan of a run read back from its folder: its scenario file, clock and duration."""
    from hil.scenario import load_scenario, plan_run

    return plan_run(load_scenario(outcome.scenario_file), clock=outcome.clock, duration_s=outcome.duration_s)


def summarize_run(outcome, *, plots: bool = True) -> dict:
    """What ``hil run`` (and the pytest plugin) do after a run: ``summary.json``, then the plots and the report."""
    summary = build_summary(outcome)
    if plots:
        from hil.logs.run_report import write_run_report

        write_run_report(outcome.run_dir, summary)
    return summary


def _clean(x):
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x
