"""``report.html``: a run's timing and tracking on one page that opens without a server.

:func:`write_report` renders a :class:`~hil.logs.analysis.RunAnalysis` as PNG
plots (matplotlib, Agg) written beside ``report.html`` *and* embedded in it as
base64 ``data:`` URIs, so the HTML file alone is the whole report (mail it,
attach it to a CI job); ``report.json`` holds every figure for scripts.

Plots
-----
``tracking.png``   e_y of the rig against the offline simulation, and the steering command.
``jitter.png``     histogram of the period jitter of the cyclic messages on their senders' segments.
``latency.png``    histogram of every node's wake latency (log scale).
``delay.png``      the injected delay per direction: histogram and over time.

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


def _plots(a: RunAnalysis) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: dict[str, bytes] = {}
    tr = a.tracking
    if tr is not None:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=False)
        if tr.e_y_m.size:
            t = tr.steps * a.dt_s
            ax1.plot(*envelope(t, tr.e_y_m), lw=0.9, label="rig (TRACKING_STATE.E_Y)")
        if a.sim is not None:
            n = min(a.sim.t_s.size, a.sim.e_y_sim_m.size)
            if tr.steps.size:  # the simulation over the rig's steps (and a little beyond)
                n = min(n, int(tr.steps.max() * 1.05) + 2)
            ax1.plot(*envelope(a.sim.t_s[:n], a.sim.e_y_sim_m[:n]), lw=0.9, ls="--",
                     label=f"offline sim (delay {a.sim.delay_fwd_s:g} s / {a.sim.delay_back_s:g} s)")
        ax1.set_ylabel("e_y [m]")
        ax1.set_xlabel("plant time k dt [s]")
        ax1.grid(alpha=0.3)
        ax1.legend(loc="best", fontsize=8)
        if tr.steer_rad.size:
            ax2.plot(*envelope(tr.steer_t_s, tr.steer_rad), lw=0.9, color="C2")
        ax2.set_ylabel("delta_f [rad]")
        ax2.set_xlabel("receive time since the first frame [s]")
        ax2.grid(alpha=0.3)
        fig.tight_layout()
        out["tracking.png"] = _fig_png(fig)
    head = [pj for pj in a.headline_jitter() if pj.jitter.n]
    if head:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        allv = np.concatenate([pj.jitter_ns for pj in head]) / 1e9
        edges = histogram(allv)[0]
        for pj in sorted(head, key=lambda p: -p.frames)[:8]:
            _, c = histogram(pj.jitter_ns / 1e9, edges)
            ax.step(edges[1:], np.maximum(c, 0.5), where="pre", lw=1, label=f"{pj.key} ({pj.frames})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(bottom=0.5)
        ax.set_xlabel("|gap - cycle time| [s]")
        ax.set_ylabel("frames")
        ax.set_title("period jitter on the senders' segments")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        fig.tight_layout()
        out["jitter.png"] = _fig_png(fig)
    nodes = [t for t in a.nodes.values() if t.cycles]
    if nodes:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        allv = np.concatenate([t.latency_ns for t in nodes]) / 1e9
        edges = histogram(allv)[0]
        for t in nodes:
            _, c = histogram(t.latency_ns / 1e9, edges)
            ax.step(edges[1:], np.maximum(c, 0.5), where="pre", lw=1,
                    label=f"{t.node}: p99 {format_value('x_s', t.wake_latency.p99_s)}, {t.deadline_misses} misses")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(bottom=0.5)
        ax.set_xlabel("wake latency [s]")
        ax.set_ylabel("cycles")
        ax.set_title("node wake latency (/timing/<node>)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        fig.tight_layout()
        out["latency.png"] = _fig_png(fig)
    ds = [d for d in a.delays.values() if d.delay.n]
    if ds:
        fig, axes = plt.subplots(len(ds), 2, figsize=(9, 2.8 * len(ds)), squeeze=False)
        t_first = int(a.decoded.table.time_ns.min())
        for row, d in zip(axes, ds):
            v = d.delays_ns / 1e9
            lo, hi = float(v.min()), float(v.max())
            pad = max(hi - lo, 1e-6) * 0.05
            row[0].hist(v, bins=min(200, max(10, int(np.sqrt(v.size)))), range=(lo - pad, hi + pad), color="C0")
            row[0].set_xlabel(f"delay {d.direction} ({d.source} -> {d.destination}) [s]")
            row[0].set_ylabel("frames")
            row[0].grid(alpha=0.3)
            row[1].plot(*envelope((d.src_time_ns - t_first) / 1e9, v), lw=0.6)
            row[1].set_xlabel("receive time on the source segment [s]")
            row[1].set_ylabel("delay [s]")
            row[1].grid(alpha=0.3)
        fig.tight_layout()
        out["delay.png"] = _fig_png(fig)
    return out


_CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1000px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}img{max-width:100%}
.note{color:#a60}.small{color:#666;font-size:90%}"""


def _table(headers: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(x)}</th>" for x in headers)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _html(a: RunAnalysis, images: dict[str, bytes], verdict: str | None) -> str:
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
    head = ["period_jitter_p99_s", "period_jitter_max_s", "late_frames", "wake_latency_p99_s", "wake_latency_max_s",
            "deadline_misses", "delay_fwd_p50_s", "delay_fwd_p99_s", "delay_back_p50_s", "delay_back_p99_s",
            "frames_lost", "max_abs_ey_m", "rms_ey_m", "sim_max_abs_ey_m", "max_abs_ey_diff_sim_m",
            "max_abs_steer_rad", "max_steer_rate_rad_s", "failsafe_events", "host_noise_p99_s"]
    parts.append("<h2>Headline</h2>" + _table(["metric", "value"], [[k, f(k, m.get(k))] for k in head]))
    if a.host_probe is not None:
        p = a.host_probe
        parts.append(f"<p class='small'>host probe ({p.source}): wake latency p50 {f('x_s', p.wake_latency_p50_s)}, "
                     f"p99 {f('x_s', p.wake_latency_p99_s)}, max {f('x_s', p.wake_latency_max_s)}, "
                     f"{p.stall_count} stalls, {p.rate_hz:g} Hz for {p.duration_s:g} s</p>")
    for name in ("tracking.png",):
        if name in images:
            parts.append("<h2>Tracking and steering</h2>" + _img(name, images[name]))
    if a.sim is not None:
        s = a.sim
        parts.append(_table(["", "rig", "offline sim", "rig - sim"], [
            ["max |e_y|", f("x_m", m["max_abs_ey_m"]), f("x_m", s.sim_max_abs_ey_m), f("x_m", s.max_abs_ey_diff_m)],
            ["rms e_y", f("x_m", m["rms_ey_m"]), f("x_m", s.sim_rms_ey_m), f("x_m", s.rms_ey_diff_m)],
            ["steps compared", "", "", str(s.steps)]]))
    parts.append("<h2>Period jitter</h2>")
    rows = []
    for pj in sorted(a.messages, key=lambda p: (p.message, p.segment)):
        j = pj.jitter
        rows.append([pj.key, f"{pj.period_s * 1e3:g} ms", str(pj.frames), f("x_s", j.p50_s), f("x_s", j.p90_s),
                     f("x_s", j.p99_s), f("x_s", j.p99_9_s), f("x_s", j.max_s), str(pj.late_frames),
                     str(pj.cycles_missed)])
    parts.append(_table(["message@segment", "cycle", "frames", "p50", "p90", "p99", "p99.9", "max", "late", "missed"],
                        rows))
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
    images = _plots(a)
    for name, png in images.items():
        (out / name).write_bytes(png)
    (out / "report.json").write_text(json.dumps(jsonable(a.to_dict()), indent=2, allow_nan=False) + "\n",
                                     encoding="utf-8")
    page = out / "report.html"
    page.write_text(_html(a, images, verdict), encoding="utf-8")
    return page
