"""Plots and a readable report for a run folder (``hil run`` writes them after the run).

Files (PNG via matplotlib, Agg):

``trajectory.png``
    The reference path, the vehicle's centre of gravity as the plant logged it
    (``VEHICLE_POSE`` on the plant segment, 100 Hz) and the offline
    simulation's (:func:`hil.sim.plots.vehicle_xy`).
``tracking.png``, ``jitter.png``, ``latency.png``, ``delay.png``, ``report.html``, ``report.json``
    From ``hil report``'s renderer (:func:`hil.logs.report.write_report`):
    ``e_y`` against the offline simulation and the steering command; the
    period-jitter histogram; the nodes' wake latency; the delay per direction.
``report.md``
    The headline figures of ``summary.json`` as tables, the plots, the notes.

If the renderer fails (e.g. a log recovered after a crash that it cannot
read), ``report.md`` says so and the run keeps its ``summary.json``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

__all__ = ["write_run_report", "plot_trajectory", "markdown_report"]

log = logging.getLogger("hil.run")


def plot_trajectory(path, summary: dict, out: Path, *, speed_mps: float, dt_s: float) -> Path | None:
    """``trajectory.png``: reference path, the logged vehicle position and the offline one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.sim.plots import vehicle_xy

    tr = summary.get("_traces", {})
    fig, ax = plt.subplots(figsize=(9, 3.8))
    s = np.linspace(0.0, path.length_m, 800)
    xr, yr, _ = path.pose_at(s)
    ax.plot(xr, yr, "k--", lw=1.2, label="reference path")
    off = tr.get("offline")
    if off is not None:
        x, y = vehicle_xy(path, off[2], speed_mps, dt_s)
        ax.plot(x, y, lw=1.0, color="C1", label="offline simulation")
    px, py = tr.get("pose_x_m"), tr.get("pose_y_m")
    if px is not None and len(px):
        ax.plot(px, py, lw=1.0, color="C0", label="rig (VEHICLE_POSE)")
    span = max(1.0, float(np.ptp(yr)))
    ax.set_ylim(float(yr.min()) - span, float(yr.max()) + span)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{summary['scenario']}: path and trajectory ({summary['clock']}, {summary['bus']})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    file = out / "trajectory.png"
    fig.savefig(file, dpi=110)
    plt.close(fig)
    return file


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        if unit == "s":
            return f"{v * 1e3:.3f} ms" if abs(v) < 1 else f"{v:.3f} s"
        return f"{v:.4g}{(' ' + unit) if unit else ''}"
    return f"{v}{(' ' + unit) if unit else ''}"


def markdown_report(summary: dict, images: list[str], notes: list[str]) -> str:
    """``report.md``: the headline figures as tables."""
    s = summary
    off = s.get("offline") or {}
    lines = [f"# Run `{s['scenario']}`", "",
             f"{s['controller']} on the rig, {s['clock']} clock, {s['bus']} bus, {s['rate_hz']:g} Hz, "
             f"{s['n_steps']} steps ({s['duration_s']:.3f} s); status **{s['status']}**"
             + (f": {s['message']}" if s.get("message") else "") + ".", "",
             "## Tracking", "", "| | rig | offline sim (same delay) |", "|---|---|---|",
             f"| max \\|e_y\\| | {_fmt(s.get('max_abs_ey_m'), 'm')} | {_fmt(off.get('max_abs_ey_m'), 'm')} |",
             f"| rms e_y | {_fmt(s.get('rms_ey_m'), 'm')} | {_fmt(off.get('rms_ey_m'), 'm')} |",
             f"| max \\|rig − sim\\| (sim with DBC quantizers) | {_fmt(off.get('ey_diff_quantized_max_m'), 'm')} | |",
             f"| max \\|rig − sim\\| (unquantized sim) | {_fmt(off.get('ey_diff_max_m'), 'm')} | |", "",
             "## Timing", "", "| figure | n | p50 | p99 | max |", "|---|---|---|---|---|"]

    def row(label, d):
        if d:
            lines.append(f"| {label} | {d.get('n', '')} | {_fmt(d.get('p50'), 's')} | {_fmt(d.get('p99'), 's')} | "
                         f"{_fmt(d.get('max'), 's')} |")

    row("delay fwd (ECU → plant), applied", s.get("delay_fwd_s"))
    row("delay back (plant → ECU), applied", s.get("delay_back_s"))
    for d, v in (s.get("delay_lateness_s") or {}).items():
        row(f"delay {d}: applied − scheduled", v)
    row("loop latency plant → ECU → plant", s.get("loop_latency_s"))
    for n, v in (s.get("wake_latency_s") or {}).items():
        row(f"wake latency {n}", v)
    for key in ("TRACKING_STATE@plant", "STEERING_CMD@ecu", "TRACKING_STATE@ecu", "STEERING_CMD@plant"):
        row(f"period jitter {key}", (s.get("period_jitter_s") or {}).get(key))
    hp = s.get("host_probe") or {}
    lines += ["", "## Counters", "", "| | |", "|---|---|",
              f"| deadline misses | {', '.join(f'{k} {v}' for k, v in (s.get('deadline_misses') or {}).items())} |",
              f"| frames logged | {', '.join(f'{k} {v}' for k, v in (s.get('frames') or {}).items())} |",
              f"| frames lost | {s.get('frames_lost')} |",
              f"| fail-safe events | {s.get('failsafe_events')} "
              + "".join(f"({e['node']}: {e['reason']} at step {e['step']})" for e in s.get("failsafe", [])) + " |",
              f"| host probe (wake latency p50 / p99 / max, stalls) | {_fmt(hp.get('wake_latency_p50_s'), 's')} / "
              f"{_fmt(hp.get('wake_latency_p99_s'), 's')} / {_fmt(hp.get('wake_latency_max_s'), 's')}, "
              f"{hp.get('stall_count', '–')} |", ""]
    if images:
        lines += ["## Plots", ""] + [f"![{Path(i).stem}]({i})" for i in images] + [""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    lines += ["Every figure is in `summary.json`; `report.html` (if present) opens without a server."]
    return "\n".join(lines) + "\n"


def write_run_report(run_dir, summary: dict, *, scenario, path=None) -> list[Path]:
    """Write the plots and ``report.md`` (and ``report.html`` through ``hil report``'s renderer) into ``run_dir``."""
    from hil.errors import HilError

    out = Path(run_dir)
    path = scenario.build_path() if path is None else path
    files: list[Path] = []
    notes = list(summary.get("notes", []))
    try:
        f = plot_trajectory(path, summary, out, speed_mps=scenario.speed_mps, dt_s=scenario.dt_s)
        if f is not None:
            files.append(f)
    except (HilError, ValueError) as exc:
        notes.append(f"no trajectory plot: {exc}")
    analysis = summary.get("_traces", {}).get("analysis")
    if analysis is not None:
        try:
            from hil.logs.report import write_report

            verdict = summary.get("message") or None
            files.append(write_report(analysis, out, verdict=verdict))
            files += sorted(p for p in out.glob("*.png") if p.name != "trajectory.png")
        except (HilError, ImportError, ValueError, OSError) as exc:
            log.warning("hil run: report renderer failed: %s", exc)
            notes.append(f"report.html not written: {exc}")
    else:
        notes.append("no report.html: the log could not be analysed")
    images = [p.name for p in files if p.suffix == ".png"]
    md = out / "report.md"
    md.write_text(markdown_report(summary, images, notes), encoding="utf-8")
    files.append(md)
    return files
