"""``report.html``: a run's timing and tracking on one page that opens without a server.

:func:`write_report` renders a :class:`~hil.logs.analysis.RunAnalysis` as PNG
plots (matplotlib, Agg) written beside ``report.html`` *and* embedded in it as
base64 ``data:`` URIs, so the HTML file alone is the whole report (mail it,
attach it to a CI job); ``report.json`` holds every figure for scripts.

Plots
-----
Every plot over time has one axis, run time since START (:mod:`hil.logs.timebase`).

``tracking.png``     e_y of the rig, of the offline simulation and of the replay of the inputs the rig
                     applied (:mod:`hil.logs.applied`), and the steering command of each.
``trajectory.png``   the reference path, the vehicle as the plant logged it, the offline simulation's.
``jitter.png``       period-jitter histograms of the control frames (the headline) and of the heartbeats.
``latency.png``      histogram of every node's wake latency (log scale).
``delay.png``        the injected delay per direction: histogram and over time.

Long traces are reduced to a min/max envelope of at most :data:`MAX_POINTS`
points per line (a plot cannot show more, and 600 000 points would take
seconds to draw).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from hil.logs.analysis import RunAnalysis
from hil.logs.jitter import histogram
from hil.logs.units import format_value  # the one unit formatter (re-exported)

__all__ = ["MAX_POINTS", "write_report", "envelope", "format_value", "jsonable"]

#: Points per plotted line at most (min/max envelope beyond).
MAX_POINTS = 4000
#: The headline table: metric -> what it is (definitions: :class:`hil.logs.metrics.RunMetrics`).
HEADLINE = {
    "period_jitter_p99_s": "control frames (1 ms), p99 of |gap − cycle|",
    "period_jitter_max_s": "control frames, max",
    "late_frames": "control frames after a gap > 1.5 cycles",
    "heartbeat_jitter_p99_s": "heartbeats (100 ms), p99 — shown apart",
    "wake_latency_p99_s": "worst node, p99",
    "wake_latency_max_s": "worst node, max",
    "deadline_misses": "all nodes",
    "delay_fwd_p50_s": "ECU → plant, as logged",
    "delay_fwd_p99_s": "",
    "delay_back_p50_s": "plant → ECU, as logged",
    "delay_back_p99_s": "",
    "frames_lost": "every cause",
    "max_abs_ey_m": "rig",
    "rms_ey_m": "rig",
    "sim_max_abs_ey_m": "offline simulation",
    "max_abs_ey_diff_sim_m": "rig − offline simulation",
    "max_abs_steer_rad": "rig",
    "max_steer_rate_rad_s": "rig",
    "failsafe_events": "ECU and plant",
    "host_noise_p99_s": "host probe before the run",
}


def envelope(x: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a trace to a min/max envelope of about ``max_points`` points (unchanged if shorter)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    n = x.size
    if n <= max_points:
        return x, y
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    lo = np.minimum.reduceat(y, edges[:-1])
    hi = np.maximum.reduceat(y, edges[:-1])
    xs = x[edges[:-1]]
    xe = x[np.maximum(edges[1:] - 1, edges[:-1])]
    return np.column_stack((xs, xe)).ravel(), np.column_stack((lo, hi)).ravel()


def jsonable(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    return obj


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def _tracking_plot(a: RunAnalysis, applied, plt) -> bytes | None:
    """e_y of the rig, the offline simulation and the replay; the steering command of each; one run-time axis."""
    tr, clock = a.tracking, a.clock
    if tr is None:
        return None
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6.2), sharex=True)
    n_rig = int(tr.steps.max()) + 1 if tr.steps.size else 0
    if tr.e_y_m.size:
        ax1.plot(*envelope(clock.of_step(tr.steps), tr.e_y_m), lw=2.2, alpha=0.55, color="C0",
                 label="rig (TRACKING_STATE.E_Y)")
    if tr.steer_rad.size:
        ax2.plot(*envelope(tr.steer_t_s, tr.steer_rad), lw=1.6, alpha=0.55, color="C0",
                 label="rig (STEERING_CMD.DELTA_F, as sent)")
    if a.sim is not None:
        n = min(a.sim.e_y_sim_m.size, int(n_rig * 1.05) + 2 if n_rig else a.sim.e_y_sim_m.size)
        k = np.arange(n)
        label = f"offline simulation (delay {a.sim.delay_fwd_s:g} s / {a.sim.delay_back_s:g} s)"
        ax1.plot(*envelope(clock.of_step(k), a.sim.e_y_sim_m[:n]), lw=0.9, ls="--", color="C1", label=label)
        if a.sim.steer_rad is not None:
            ax2.plot(*envelope(clock.of_step(k), a.sim.steer_rad[:n]), lw=0.9, ls="--", color="C1", label=label)
    if applied is not None and applied.steps:
        k = np.arange(applied.e_y_sim_m.size)
        label = "replay of the inputs the rig applied"
        ax1.plot(*envelope(clock.of_step(k), applied.e_y_sim_m), lw=0.9, ls=":", color="C3", label=label)
        if applied.steer_sim_rad is not None and applied.steer_sim_rad.size:
            m = np.arange(applied.steer_sim_rad.size)
            ax2.plot(*envelope(clock.of_step(m), applied.steer_sim_rad), lw=0.9, ls=":", color="C3", label=label)
    ax1.set_ylabel("e_y [m]")
    ax2.set_ylabel("delta_f [rad]")
    ax2.set_xlabel(f"{clock.label}; plant step k at k dt, frames at their receive time")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    ax1.set_title("tracking error and steering: rig, offline simulation, replay")
    fig.tight_layout()
    return _fig_png(fig)


def _trajectory_plot(a: RunAnalysis, plt) -> bytes | None:
    """The reference path, the vehicle as the plant logged it (VEHICLE_POSE) and the offline simulation's."""
    path = a.plan.path if a.plan is not None else None
    _, px = a.decoded.signal("VEHICLE_POSE", "X", "plant" if "plant" in a.decoded.table.segments else None)
    _, py = a.decoded.signal("VEHICLE_POSE", "Y", "plant" if "plant" in a.decoded.table.segments else None)
    if path is None and not px.size:
        return None
    fig, ax = plt.subplots(figsize=(9, 3.8))
    span_y = None
    if path is not None:
        xr, yr, _ = path.pose_at(np.linspace(0.0, path.length_m, 800))
        ax.plot(xr, yr, "k--", lw=1.2, label="reference path")
        span_y = (float(yr.min()), float(yr.max()))
        if a.sim is not None and a.sim.states is not None:
            from hil.sim.plots import vehicle_xy

            x, y = vehicle_xy(path, a.sim.states, a.plan.scenario.speed_mps, a.plan.dt_s)
            ax.plot(x, y, lw=1.0, color="C1", label="offline simulation")
    if px.size:
        ax.plot(px, py, lw=1.0, color="C0", label="rig (VEHICLE_POSE)")
    if span_y is not None:
        span = max(1.0, span_y[1] - span_y[0])
        ax.set_ylim(span_y[0] - span, span_y[1] + span)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("path and trajectory (centre of gravity)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _fig_png(fig)


def _log_histograms(ax, series: list[tuple[str, np.ndarray]], all_ns: np.ndarray) -> None:
    """One step line per ``(label, values in ns)`` on shared log-spaced bins of ``all_ns``, both axes log."""
    edges = histogram(all_ns / 1e9)[0]
    for label, v_ns in series:
        _, c = histogram(v_ns / 1e9, edges)
        ax.step(edges[1:], np.maximum(c, 0.5), where="pre", lw=1, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.5)


def _jitter_plot(a: RunAnalysis, plt) -> bytes | None:
    """Period-jitter histograms: the control frames (the headline) and the heartbeats, apart."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    from hil.logs.metrics import jitter_groups

    groups = {k: [pj for pj in v if pj.jitter.n] for k, v in jitter_groups(a).items()}
    panels = [(k, v) for k, v in groups.items() if v]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(9, 3.8), squeeze=False)
    titles = {"control": "control frames (1 ms): the headline", "heartbeat": "heartbeats (100 ms), apart"}
    for ax, (family, head) in zip(axes[0], panels):
        _log_histograms(ax, [(f"{pj.key}: p99 {format_value('x_s', pj.jitter.p99_s)}", pj.jitter_ns)
                             for pj in sorted(head, key=lambda p: -p.frames)[:8]],
                        np.concatenate([pj.jitter_ns for pj in head]))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("|gap - cycle time| [s]")
        ax.set_ylabel("frames")
        ax.set_title(f"period jitter, {titles[family]}", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.tight_layout()
    return _fig_png(fig)


def _latency_plot(a: RunAnalysis, plt) -> bytes | None:
    nodes = [t for t in a.nodes.values() if t.cycles]
    if not nodes:
        return None
    fig, ax = plt.subplots(figsize=(9, 3.8))
    _log_histograms(ax, [(f"{t.node}: p99 {format_value('x_s', t.wake_latency.p99_s)}, {t.deadline_misses} misses",
                          t.latency_ns) for t in nodes], np.concatenate([t.latency_ns for t in nodes]))
    ax.set_xlabel("wake latency [s]")
    ax.set_ylabel("cycles")
    ax.set_title("node wake latency (/timing/<node>)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _fig_png(fig)


def _delay_plot(a: RunAnalysis, plt) -> bytes | None:
    ds = [d for d in a.delays.values() if d.delay.n]
    if not ds:
        return None
    fig, axes = plt.subplots(len(ds), 2, figsize=(9, 2.8 * len(ds)), squeeze=False)
    for row, d in zip(axes, ds):
        v = d.delays_ns / 1e9
        lo, hi = float(v.min()), float(v.max())
        pad = max(hi - lo, 1e-6) * 0.05
        row[0].hist(v, bins=min(200, max(10, int(np.sqrt(v.size)))), range=(lo - pad, hi + pad), color="C0")
        row[0].set_xlabel(f"delay {d.direction} ({d.source} -> {d.destination}) [s]")
        row[0].set_ylabel("frames")
        row[0].grid(alpha=0.3)
        row[1].plot(*envelope(a.clock.of_ns(d.src_time_ns), v), lw=0.6)
        row[1].set_xlabel(f"{a.clock.label} (receive on the source segment)")
        row[1].set_ylabel("delay [s]")
        row[1].grid(alpha=0.3)
    fig.tight_layout()
    return _fig_png(fig)


def _plots(a: RunAnalysis, applied=None) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = {"tracking.png": _tracking_plot(a, applied, plt), "trajectory.png": _trajectory_plot(a, plt),
            "jitter.png": _jitter_plot(a, plt), "latency.png": _latency_plot(a, plt), "delay.png": _delay_plot(a, plt)}
    return {k: v for k, v in made.items() if v is not None}


_CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1000px;padding:0 1em;color:#222}
.wide{overflow-x:auto}table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:88%}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:right;white-space:nowrap}
th{background:#f3f3f3;white-space:normal}td:first-child,th:first-child{text-align:left}img{max-width:100%}
.defs td:last-child,.defs th:last-child{text-align:left;white-space:normal}.note{color:#a60}.small{color:#666;font-size:90%}"""


def _table(headers: list[str], rows: list[list[str]], cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in headers)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<div class='wide'><table class='{cls}'><tr>{h}</tr>{body}</table></div>"


def _html(a: RunAnalysis, images: dict[str, bytes], verdict: str | None, applied=None) -> str:
    m = a.metrics()
    f = format_value
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>hil report: {html.escape(a.scenario_name)}"
             f"</title><style>{_CSS}</style></head><body>",
             f"<h1>Run report: {html.escape(a.scenario_name or a.path.stem)}</h1>",
             f"<p class='small'>{html.escape(str(a.path))} — {sum(a.frames.values())} frames "
             f"({', '.join(f'{k} {v}' for k, v in a.frames.items())}), {a.duration_s:.3f} s; "
             f"started {html.escape(a.run_info.get('start_time', '?'))}, host "
             f"{html.escape(a.run_info.get('host', '?'))}, clock {html.escape(a.run_info.get('clock', 'real time'))}</p>"]
    if verdict:
        parts.append(f"<p><b>{html.escape(verdict)}</b></p>")
    parts.append("<h2>Headline</h2>" + _table(["metric", "value", "what"], [[k, f(k, m.get(k)), HEADLINE[k]]
                                                                           for k in HEADLINE], "defs"))
    if a.host_probe is not None:
        p = a.host_probe
        parts.append(f"<p class='small'>host probe ({p.source}): wake latency p50 {f('x_s', p.wake_latency_p50_s)}, "
                     f"p99 {f('x_s', p.wake_latency_p99_s)}, max {f('x_s', p.wake_latency_max_s)}, "
                     f"{p.stall_count} stalls, {p.rate_hz:g} Hz for {p.duration_s:g} s</p>")
    parts.append("<h2>Tracking and steering</h2>")
    if "tracking.png" in images:
        parts.append(f"<p class='small'>One time axis: {html.escape(a.clock.label)}, t = 0 at "
                     f"{html.escape(a.clock.source)} (hil.logs.timebase).</p>" + _img("tracking.png",
                                                                                          images["tracking.png"]))
    rows = []
    if a.sim is not None:
        s = a.sim
        rows += [["offline simulation", f("x_m", s.sim_max_abs_ey_m), f("x_m", s.sim_rms_ey_m),
                  f("x_m", s.max_abs_ey_diff_m), f("x_m", s.rms_ey_diff_m), str(s.steps)]]
    if applied is not None and applied.steps:
        rows += [["replay of the applied inputs", f("x_m", applied.max_abs_ey_m), "", f("x_m", applied.ey_diff_max_m),
                  "", str(applied.steps)]]
    if rows:
        parts.append(_table(["against the rig", "max |e_y|", "rms e_y", "max |rig − it|", "rms rig − it",
                             "steps compared"],
                            [["rig", f("x_m", m["max_abs_ey_m"]), f("x_m", m["rms_ey_m"]), "", "", ""]] + rows))
    if "trajectory.png" in images:
        parts.append(_img("trajectory.png", images["trajectory.png"]))
    parts.append("<h2>Period jitter</h2><p class='small'>The headline <code>period_jitter_*</code> is the control "
                 "frames' (on their sender's segment); the heartbeats' is <code>heartbeat_jitter_*</code> (a status "
                 "frame is also sent at once on a change of state, a gap far from its 100 ms).</p>")
    from hil.logs.metrics import frame_role

    rows = []
    for pj in sorted(a.messages, key=lambda p: (p.message, p.segment)):
        cols = a.decoded.messages.get(pj.message)
        role = frame_role(cols.decoder.message) if cols is not None else "other"
        j = pj.jitter
        rows.append([pj.key, role, f"{pj.period_s * 1e3:g} ms", str(pj.frames), f("x_s", j.p50_s), f("x_s", j.p90_s),
                     f("x_s", j.p99_s), f("x_s", j.p99_9_s), f("x_s", j.max_s), str(pj.late_frames),
                     str(pj.cycles_missed)])
    parts.append(_table(["message@segment", "role", "cycle", "frames", "p50", "p90", "p99", "p99.9", "max", "late",
                         "missed"], rows))
    if "jitter.png" in images:
        parts.append(_img("jitter.png", images["jitter.png"]))
    parts.append("<h2>Node wake latency</h2>")
    rows = []
    for t in a.nodes.values():
        w = t.wake_latency
        rows.append([t.node, str(t.cycles), f("x_s", w.p50_s), f("x_s", w.p90_s), f("x_s", w.p99_s),
                     f("x_s", w.p99_9_s), f("x_s", w.max_s), f("x_s", t.compute.max_s), str(t.deadline_misses),
                     str(t.slots_skipped), str(t.batches_lost)])
    parts.append(_table(["node", "cycles", "p50", "p90", "p99", "p99.9", "max", "compute max", "deadline misses",
                         "slots skipped", "batches lost"], rows) if rows else "<p>no /timing channels in this log</p>")
    if "latency.png" in images:
        parts.append(_img("latency.png", images["latency.png"]))
    parts.append("<h2>Injected delay</h2>")
    rows = []
    for d in a.delays.values():
        x = d.delay
        rows.append([f"{d.direction} ({d.source} → {d.destination})", str(d.sent), str(d.matched), str(d.lost),
                     str(d.in_flight), f("x_s", x.p50_s), f("x_s", x.p90_s), f("x_s", x.p99_s), f("x_s", x.p99_9_s),
                     f("x_s", x.max_s)])
    parts.append(_table(["direction", "sent", "arrived", "lost", "in flight", "p50", "p90", "p99", "p99.9", "max"],
                        rows) if rows else "<p>the log does not have both the ecu and the plant segment</p>")
    if "delay.png" in images:
        parts.append(_img("delay.png", images["delay.png"]))
    if a.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li class='note'>{html.escape(n)}</li>" for n in a.notes)
                     + "</ul>")
    parts.append("<p class='small'>Generated by <code>hil report</code>; definitions in docs/logs.md.</p></body></html>")
    return "\n".join(parts)


def _img(name: str, png: bytes) -> str:
    return f"<p><img alt='{html.escape(name)}' src='data:image/png;base64,{base64.b64encode(png).decode()}'></p>"


def write_report(a: RunAnalysis, out_dir: str | os.PathLike, *, verdict: str | None = None) -> Path:
    """Write ``report.html``, ``report.json`` and the PNG plots into ``out_dir``; returns the HTML's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    applied = a.applied  # the replay of the applied inputs (hil.logs.applied), None where not possible
    images = _plots(a, applied)
    for name, png in images.items():
        (out / name).write_bytes(png)
    (out / "report.json").write_text(json.dumps(jsonable(a.to_dict()), indent=2, allow_nan=False) + "\n",
                                     encoding="utf-8")
    page = out / "report.html"
    page.write_text(_html(a, images, verdict, applied), encoding="utf-8")
    return page
