"""``summary.json`` of a rig run: tracking, applied delays, timing, losses, fail-safes, the host probe.

Sources: the MCAP (through :func:`hil.logs.analysis.analyse_run`: the frames
as logged, decoded through the attached DBC), the nodes' exit statistics
(``nodes/<node>.json``, written by :mod:`hil.run.process`), the host probe,
and the offline simulator run on the same scenario.

Keys (SI units; distributions are ``{"n", "p50", "p99", "max", "mean"}``):

``max_abs_ey_m``, ``rms_ey_m``
    Of ``TRACKING_STATE.E_Y`` as logged on the plant segment, plant steps
    ``0 .. n_steps - 1`` (the first frame of each step; ``STEP`` unwrapped).
``offline``
    The offline simulation of the scenario at the same constant delays
    (gateway models: their midpoints, rounded to steps), unquantized and with
    the DBC quantizers (:func:`hil.rig.lockstep.dbc_quantizer`), and the rig's
    ``e_y`` minus each, step by step (``ey_diff_max_m``,
    ``ey_diff_quantized_max_m``; the lockstep anchor is the latter, ~1e-12).
``offline_applied``
    The oracle for "the rig is right" under any host load
    (:mod:`hil.logs.applied`): the offline simulation driven by the per-step
    delays the log shows the rig applied (which command each plant step
    integrated, which ``e_y`` each ECU step used), with the bus's quantization,
    against the rig's ``e_y`` (``ey_diff_max_m``: 0 up to float noise), over
    ``steps_compared`` steps; ``ecu_lag_steps``, ``notes``.
``delay_fwd_s``, ``delay_back_s``
    Delays the gateway *applied* (release time - receive time, its own
    clock), from its statistics; ``delay_lateness_s`` per direction: applied -
    scheduled; ``delay_requested``: the models; ``delay_logged_s``: the same
    frames matched across the segments in the log (receive to receive).
``loop_latency_s``
    Plant -> ECU -> plant: from ``TRACKING_STATE`` with ``STEP = n`` on the
    plant segment to the first ``STEERING_CMD`` carrying ``STEP = n`` there
    (broker receive times), injected delays included.
``command_age_s``
    Per plant step, the age of the steering command in force (:func:`command_age`),
    and its ``nominal`` value ``dt + fwd + back``: the effective loop delay.
``period_jitter_s``
    Per ``MESSAGE@segment``: ``|gap - cycle time|`` of the logged receive times.
``deadline_misses``, ``wake_latency_s``
    Per node (``plant``, ``ecu``, ``gateway``), from its loop (exit
    statistics, else its ``/timing`` channel).
``frames``, ``frames_lost``
    Frames logged per segment; frames lost = the gateway's loss model's drops
    + frames it still held when it stopped + frames it released that the far
    segment's log lacks (counted per direction: released minus the far
    segment's frames of the near side's senders) + alive-counter gaps on the
    senders' own segments (frames lost before the logger); ``frames_lost_detail``.
``failsafe_events``, ``failsafe``
    Fail-safe entries (count; and per node: reason, step, time).
``host_probe``
    :func:`hil.rt.hostprobe.probe_metadata` keys as numbers
    (``wake_latency_p50_s``, ``wake_latency_p99_s``, ``wake_latency_max_s``, ``stall_count``, ...).
``scenario``, ``clock``, ``bus``, ``status``, ``message``, ``n_steps``, ``duration_s``, ``realtime``, ``processes``, ``notes``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["build_summary", "summarize_run", "rig_trace", "command_age", "distribution", "NODES"]

#: The rig's looping processes.
NODES = ("plant", "ecu", "gateway")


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


def rig_trace(analysis, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, e_y_m)``: the first logged ``TRACKING_STATE`` of each plant step ``0 .. n_steps - 1``."""
    tr = analysis.tracking
    if tr is None or tr.e_y_m.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    steps = np.asarray(tr.steps, dtype=np.int64)
    keep = (steps >= 0) & (steps < n_steps)
    steps, e_y = steps[keep], np.asarray(tr.e_y_m, dtype=float)[keep]
    uniq, first = np.unique(steps, return_index=True)
    return uniq, e_y[first]


def _offline(plan, steps: np.ndarray, e_y: np.ndarray) -> dict:
    from dataclasses import replace

    from hil.rig.lockstep import dbc_quantizer
    from hil.sim.closed_loop import simulate
    from hil.sim.scenario_run import run_spec

    scenario = plan.scenario
    delays = {d: plan.delay_steps(d) * plan.dt_s for d in ("fwd", "back")}
    spec = replace(run_spec(plan), delay_fwd_s=delays["fwd"], delay_back_s=delays["back"])
    kw = dict(config=scenario.controller_config(), settle_s=scenario.settle_s)
    plain = simulate([spec], **kw)
    quant = simulate([spec], measurement_quantizer=dbc_quantizer("TRACKING_STATE", "E_Y"),
                     command_quantizer=dbc_quantizer("STEERING_CMD", "DELTA_F"), **kw)
    n_sim = int(plain.n_steps[0])
    out = {"delay_fwd_s": delays["fwd"], "delay_back_s": delays["back"], "steps": n_sim,
           "max_abs_ey_m": plain.metrics[0].max_abs_ey_m, "rms_ey_m": plain.metrics[0].rms_ey_m,
           "max_abs_ey_quantized_m": quant.metrics[0].max_abs_ey_m, "stable": bool(plain.metrics[0].stable)}
    common = steps < n_sim
    if common.any():
        s = steps[common]
        d_plain = e_y[common] - plain.e_y_m[0, s]
        # The log holds E_Y as sent, i.e. quantized: compare with the quantized simulation's state quantized
        # the same way (exactly what its plant would have put on the bus).
        d_quant = e_y[common] - dbc_quantizer("TRACKING_STATE", "E_Y")(quant.e_y_m[0, s])
        out.update(steps_compared=int(s.size), ey_diff_max_m=float(np.max(np.abs(d_plain))),
                   ey_diff_rms_m=float(np.sqrt(np.mean(d_plain ** 2))),
                   ey_diff_quantized_max_m=float(np.max(np.abs(d_quant))),
                   max_abs_ey_over_compared_m=float(np.max(np.abs(plain.e_y_m[0, :int(s.max()) + 1]))))
    out["_traces"] = (plain.e_y_m[0, :n_sim], quant.e_y_m[0, :n_sim], plain.states[0, :n_sim],
                      plain.steer_rad[0, :n_sim])
    return out


def _offline_applied(plan, analysis, steps: np.ndarray, e_y: np.ndarray, notes: list) -> dict | None:
    from hil.errors import HilError
    from hil.logs.applied import compare_applied

    try:
        c = compare_applied(plan, analysis.decoded, steps, e_y)
    except HilError as exc:
        notes.append(f"no offline simulation with the applied delays: {exc}")
        return None
    notes.extend(c.applied.notes)
    return {"steps_compared": c.steps, "max_abs_ey_m": c.max_abs_ey_m, "ey_diff_max_m": c.ey_diff_max_m,
            "ecu_lag_steps": c.applied.ecu_lag_steps,
            "fwd_delay_steps": distribution(c.applied.fwd_steps[: c.applied.exact_steps]),
            "back_delay_steps": distribution(c.applied.back_steps[: c.applied.exact_steps])}


def _loop_latency(decoded) -> dict:
    """Plant -> ECU -> plant on the plant segment (see the module docstring)."""
    from hil.logs.analysis import unwrap_step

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
    from hil.logs.analysis import unwrap_step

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


def _counter_gaps(decoded) -> dict:
    """Frames missing by alive-counter gaps of each ECU/PLANT message on its sender's own segment."""
    from hil.logs.analysis import SENDER_SEGMENT

    out = {}
    for name, cols in decoded.messages.items():
        m = cols.decoder.message
        seg = next((SENDER_SEGMENT[x] for x in (m.senders or ()) if x in SENDER_SEGMENT), None)
        if seg is None or "COUNTER" not in cols.values:
            continue
        _, c = decoded.signal(name, "COUNTER", seg)
        if c.size < 2:
            continue
        d = np.mod(np.diff(np.asarray(c, dtype=np.int64)), 15)
        gaps = int(np.maximum(d - 1, 0).sum())
        if gaps:
            out[f"{name}@{seg}"] = gaps
    return out


def _forwarded_not_logged(decoded, gw: dict) -> dict:
    """Per direction: frames the gateway released minus the far segment's frames of the near side's senders."""
    from hil.logs.analysis import DIRECTIONS

    table = decoded.table
    out = {}
    for d, (_src, dst, sender) in DIRECTIONS.items():
        code = table.segment_code(dst)
        if code is None:
            continue
        n = 0
        for cols in decoded.messages.values():
            if sender in (cols.decoder.message.senders or ()):
                n += int(np.count_nonzero(table.segment[cols.rows] == code))
        out[d] = int(gw[d]["forwarded"]) - n
    return out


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


def build_summary(outcome, *, write: bool = True) -> dict:
    """Assemble (and write) ``summary.json`` for a finished run; see the module docstring.

    Parameters
    ----------
    outcome : hil.run.outcome.RunOutcome
        What the orchestrator returned (or :func:`hil.run.outcome.read_outcome` of the folder); its
        ``plan`` is used when present, else the run is planned again from its scenario file.

    Returns the summary; its ``"_traces"`` entry (not written) holds the
    arrays the plots need.
    """
    from hil.errors import HilError
    from hil.logs.analysis import analyse_run

    run_dir = Path(outcome.run_dir)
    plan = outcome.plan if outcome.plan is not None else _replan(outcome)
    scenario, clock, n_steps, duration_s = plan.scenario, plan.clock, plan.n_steps, plan.duration_s
    nodes = {n: _read_json(run_dir / "nodes" / f"{n}.json") for n in NODES}
    notes: list[str] = []
    s: dict = {
        "scenario": scenario.name, "scenario_file": scenario.source, "controller": scenario.controller,
        "clock": clock, "bus": outcome.bus, "rate_hz": scenario.rate_hz, "dt_s": scenario.dt_s,
        "duration_s": duration_s, "n_steps": n_steps, "wall_s": outcome.wall_s, "status": outcome.status.value,
        "message": outcome.message,
    }
    monitor_failsafe = outcome.failsafe_seen
    traces: dict = {}
    analysis = None
    try:
        analysis = analyse_run(run_dir, simulate=False)
        notes += analysis.notes
    except HilError as exc:
        notes.append(f"no analysis of the log: {exc}")
    steps, e_y = (rig_trace(analysis, n_steps) if analysis is not None else (np.zeros(0, np.int64), np.zeros(0)))
    s["steps_logged"] = int(steps.size)
    s["max_abs_ey_m"] = float(np.max(np.abs(e_y))) if e_y.size else None
    s["rms_ey_m"] = float(np.sqrt(np.mean(e_y ** 2))) if e_y.size else None
    tr = analysis.tracking if analysis is not None else None
    s["max_abs_steer_rad"] = tr.max_abs_steer_rad if tr is not None and math.isfinite(tr.max_abs_steer_rad) else None
    traces.update(steps=steps, e_y_m=e_y)
    if tr is not None:
        traces.update(steer_t_s=tr.steer_t_s, steer_rad=tr.steer_rad)
    if analysis is not None:
        _, px = analysis.decoded.signal("VEHICLE_POSE", "X", "plant")
        _, py = analysis.decoded.signal("VEHICLE_POSE", "Y", "plant")
        traces.update(pose_x_m=px, pose_y_m=py, analysis=analysis)
    try:
        off = _offline(plan, steps, e_y)
        traces["offline"] = off.pop("_traces")
        s["offline"] = off
        if analysis is not None and "ey_diff_max_m" in off:
            from hil.logs.analysis import SimComparison

            ey_plain = traces["offline"][0]
            analysis.sim = SimComparison(
                delay_fwd_s=off["delay_fwd_s"], delay_back_s=off["delay_back_s"], steps=off["steps_compared"],
                sim_max_abs_ey_m=off["max_abs_ey_over_compared_m"], sim_rms_ey_m=off["rms_ey_m"],
                max_abs_ey_diff_m=off["ey_diff_max_m"], rms_ey_diff_m=off["ey_diff_rms_m"],
                t_s=np.arange(ey_plain.size) * scenario.dt_s, e_y_sim_m=ey_plain)
    except HilError as exc:
        s["offline"] = None
        notes.append(f"no offline simulation: {exc}")

    s["offline_applied"] = _offline_applied(plan, analysis, steps, e_y, notes) if analysis is not None else None
    gw = (nodes.get("gateway") or {}).get("gateway")
    for d in ("fwd", "back"):
        s[f"delay_{d}_s"] = {k: gw[d]["applied_s"][k] for k in ("n", "p50", "p99", "max", "mean")} if gw else None
    s["delay_lateness_s"] = {d: gw[d]["late_s"] for d in ("fwd", "back")} if gw else None
    s["delay_requested"] = gw["models"] if gw else {d: {"delay": plan.gateway.delay(d).kind} for d in ("fwd", "back")}
    if gw is None:
        notes.append("no gateway statistics (nodes/gateway.json): applied delays unknown")
    if analysis is not None:
        s["delay_logged_s"] = {d: _dist(m.delay) for d, m in analysis.delays.items()}
        s["loop_latency_s"] = _loop_latency(analysis.decoded)
        age_steps, age = command_age(analysis.decoded, scenario.dt_s)
        keep = (age_steps >= 0) & (age_steps < n_steps)
        nominal = plan.dt_s + sum(plan.gateway.delay(d).nominal_s for d in ("fwd", "back"))
        s["command_age_s"] = {**distribution(age[keep]), "nominal": nominal}
        s["period_jitter_s"] = {pj.key: {**_dist(pj.jitter), "late_frames": pj.late_frames,
                                         "cycles_missed": pj.cycles_missed} for pj in analysis.messages}
        s["frames"] = analysis.frames
    else:
        s.update(delay_logged_s=None, loop_latency_s=None, command_age_s=None, period_jitter_s={}, frames={})

    s["deadline_misses"], s["wake_latency_s"], s["realtime"] = {}, {}, {}
    for n in NODES:
        loop = (nodes.get(n) or {}).get("loop")
        timing = analysis.nodes.get(n) if analysis is not None else None
        if loop:
            s["deadline_misses"][n] = int(loop["deadline_misses"])
            w = loop["wake_latency_s"]
            s["wake_latency_s"][n] = {"n": w["n"], "p50": w["p50"], "p99": w["p99"], "max": w["max"]}
        elif timing is not None and timing.cycles:
            s["deadline_misses"][n] = timing.deadline_misses
            s["wake_latency_s"][n] = _dist(timing.wake_latency)
        else:
            s["deadline_misses"][n] = None
        rt = (nodes.get(n) or {}).get("realtime")
        if rt:
            s["realtime"][n] = {k: rt.get(k) for k in ("sched_policy", "priority", "affinity", "memory_locked",
                                                       "gc_frozen", "warnings")}

    gw_node = nodes.get("gateway") or {}
    detail = {"gateway_model": {d: gw[d]["lost"] for d in ("fwd", "back")} if gw else None,
              "held_at_gateway_exit": gw_node.get("pending_at_exit")}
    lost = 0
    if gw:
        lost += sum(detail["gateway_model"].values()) + int(gw_node.get("pending_at_exit") or 0)
    if analysis is not None:
        detail["counter_gaps"] = _counter_gaps(analysis.decoded)
        lost += sum(detail["counter_gaps"].values())
        if gw:
            detail["forwarded_not_logged"] = _forwarded_not_logged(analysis.decoded, gw)
            lost += sum(detail["forwarded_not_logged"].values())
        else:  # no gateway statistics (it crashed): frames matched across the segments in the log
            detail["unmatched_in_log"] = {d: m.lost for d, m in analysis.delays.items()}
            lost += sum(detail["unmatched_in_log"].values())
    s["frames_lost"], s["frames_lost_detail"] = int(lost), detail

    events = []
    for n in ("plant", "ecu"):
        st = (nodes.get(n) or {}).get("stats")
        if st:
            if st.get("failsafe_events"):
                step = st["failsafe_step"]
                events.append({"node": n, "reason": st["failsafe_reason"], "step": step,
                               "t_s": None if step is None else step * scenario.dt_s, "source": "node"})
        elif analysis is not None and analysis.failsafe_events.get(n):
            events.append({"node": n, "reason": (monitor_failsafe or {}).get(n, ("unknown",))[0], "step": None,
                           "t_s": None, "source": "log"})
    s["failsafe_events"] = len(events)
    s["failsafe"] = events

    s["host_probe"] = _host_probe(run_dir, outcome.probe_realtime)
    s["processes"] = {n: {"pid": p.pid, "returncode": p.returncode, "exited_by_itself_at_s": p.exited_by_itself_at_s,
                          "final_returncode": p.final_returncode, "killed": p.killed}
                      for n, p in outcome.processes.items()}
    s["log_complete"] = outcome.log_complete
    s["notes"] = notes
    if write:
        (run_dir / "summary.json").write_text(json.dumps(_clean(s), indent=2, allow_nan=False) + "\n",
                                              encoding="utf-8")
    s["_traces"] = traces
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

        plan = outcome.plan if outcome.plan is not None else _replan(outcome)
        write_run_report(outcome.run_dir, summary, scenario=plan.scenario, path=plan.path)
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
