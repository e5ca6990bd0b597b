"""Plots and a readable report for a run folder (``hil run`` writes them after the run).

Files (PNG via matplotlib, Agg):

``tracking.png``, ``trajectory.png``, ``jitter.png``, ``latency.png``, ``delay.png``, ``report.html``, ``report.json``
    From ``hil report``'s renderer (:func:`hil.logs.report.write_report`), the same
    files ``hil report`` writes: ``e_y`` and the steering of the rig, the offline
    simulation and the replay of the applied inputs on one run-time axis; the path
    and the trajectories (the plant's ``VEHICLE_POSE``, the simulation's); the
    period jitter of the control frames and of the heartbeats; the nodes' wake
    latency; the delay per direction.
``report.md``
    The headline figures of ``summary.json`` as tables, the plots, the notes.

If the renderer fails (e.g. a log recovered after a crash that it cannot
read), ``report.md`` says so and the run keeps its ``summary.json``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

__all__ = ["write_run_report", "markdown_report"]

log = logging.getLogger("hil.run")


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
        row(f"period jitter {key} (control frame)", (s.get("period_jitter_s") or {}).get(key))
    for key in ("PLANT_STATUS@plant", "ECU_STATUS@ecu"):
        row(f"period jitter {key} (heartbeat)", (s.get("period_jitter_s") or {}).get(key))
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


def write_run_report(run_dir, summary: dict) -> list[Path]:
    """Write the plots and ``report.md`` (and ``report.html`` through ``hil report``'s renderer) into ``run_dir``."""
    from hil.errors import HilError

    out = Path(run_dir)
    files: list[Path] = []
    notes = list(summary.get("notes", []))
    analysis = summary.get("_traces", {}).get("analysis")
    if analysis is not None:
        try:
            from hil.logs.report import write_report

            verdict = summary.get("message") or None
            files.append(write_report(analysis, out, verdict=verdict))
            files += sorted(out.glob("*.png"))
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
