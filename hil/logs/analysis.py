"""Every figure of a run from its MCAP alone: :func:`analyse_run` -> :class:`RunAnalysis`.

What ``hil report`` shows and ``hil check`` judges. Sources, all in the MCAP:

* raw frames of both segments -> period jitter per cyclic message and segment,
  injected delay per direction (frames matched across the segments), frames lost;
* their decoded values (the attached DBC, vectorized) -> tracking error from
  ``TRACKING_STATE.E_Y`` as the plant sent it, steering from
  ``STEERING_CMD.DELTA_F`` as the ECU sent it, fail-safe entries from the
  heartbeats' ``NODE_STATE``;
* ``/timing/<node>`` -> wake latency, compute time, deadline misses per node;
* the attached scenario -> the run's plan, and the offline simulation of it
  (:func:`hil.logs.offline.offline_comparison`), compared step by step with the
  rig's ``e_y`` (``TRACKING_STATE.STEP`` is the plant step);
* the ``hil.host_probe`` record (or ``summary.json`` beside the MCAP) -> host noise.

Beside the MCAP, a run folder of ``hil run`` holds its processes' own counters
(``nodes/<node>.json``, :mod:`hil.logs.counters`) and its outcome record
(``outcome.json``: the clock and duration it ran with); the analysis reads
them too. :meth:`RunAnalysis.run_metrics` is the run's
:class:`~hil.logs.metrics.RunMetrics`, the one definition of every metric
(:mod:`hil.logs.metrics`); frames that did not arrive are accounted for by
cause in :attr:`RunAnalysis.frames_accounting` (:mod:`hil.logs.loss`); the
offline comparison is :mod:`hil.logs.offline`.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil.errors import LogError
from hil.logs.counters import NODES, LoopFigures, RunCounters
from hil.logs.decode import DecodedLog, Decoder
from hil.logs.jitter import PeriodJitter, match_delays, node_timing, period_jitter
from hil.logs.loss import DIRECTIONS, SENDER_SEGMENT, FrameAccounting, account_frames
from hil.logs.offline import SimComparison, offline_comparison
from hil.logs.timebase import run_clock, unwrap_step
from hil.rt.hostprobe import HostProbe, read_host_probe

__all__ = ["SENDER_SEGMENT", "DIRECTIONS", "TrackingStats", "SimComparison", "RunAnalysis", "resolve_run",
           "analyse_run", "unwrap_step", "per_step", "rig_trace"]

_FAILSAFE_STATE = 3  # NodeState.FAILSAFE


def per_step(steps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, values)`` with one value per step >= 0: the first logged frame of each (a repeat is ignored)."""
    steps = np.asarray(steps, dtype=np.int64)
    values = np.asarray(values, dtype=float)
    keep = steps >= 0
    uniq, first = np.unique(steps[keep], return_index=True)
    return uniq, values[keep][first]


def rig_trace(analysis, n_steps: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, e_y_m)``: the per-step ``E_Y`` of a :class:`RunAnalysis`, the steps below ``n_steps``."""
    tr = analysis.tracking
    if tr is None or tr.e_y_m.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    keep = tr.steps < n_steps if n_steps is not None else np.ones(tr.steps.size, dtype=bool)
    return tr.steps[keep], tr.e_y_m[keep]


@dataclass
class TrackingStats:
    """Tracking error and steering of the run (as sent on the bus).

    Attributes
    ----------
    max_abs_ey_m, rms_ey_m : float
        Of the per-step ``e_y`` (:func:`hil.logs.metrics.tracking_metrics`).
    max_abs_steer_rad, max_steer_rate_rad_s : float
        Of ``STEERING_CMD.DELTA_F`` on the ECU's segment (rate: step differences / dt).
    steps : ndarray
        The plant steps logged (unwrapped ``STEP``, each once, increasing).
    e_y_m : ndarray
        ``TRACKING_STATE.E_Y`` on the plant's segment: the first frame of each of those steps.
    steer_rad : ndarray
    steer_t_s : ndarray
        Receive time of the commands in run time [s] (:mod:`hil.logs.timebase`).
    """

    max_abs_ey_m: float
    rms_ey_m: float
    max_abs_steer_rad: float
    max_steer_rate_rad_s: float
    steps: np.ndarray = field(repr=False)
    e_y_m: np.ndarray = field(repr=False)
    steer_rad: np.ndarray = field(repr=False)
    steer_t_s: np.ndarray = field(repr=False)


@dataclass
class RunAnalysis:
    """All the figures of one run (see the module docstring)."""

    path: Path
    run_dir: Path
    run_info: dict
    scenario_name: str
    frames: dict
    duration_s: float
    dt_s: float
    messages: list
    nodes: dict
    delays: dict
    tracking: TrackingStats | None
    sim: SimComparison | None
    failsafe_events: dict
    host_probe: HostProbe | None
    summary_json: dict | None
    notes: list
    decoded: DecodedLog = field(repr=False)
    counters: RunCounters = field(default_factory=RunCounters, repr=False)
    loops: dict = field(default_factory=dict)
    frames_accounting: FrameAccounting = field(default_factory=FrameAccounting)
    plan: object = field(default=None, repr=False)
    clock: object = field(default=None, repr=False)  #: hil.logs.timebase.RunClock (the run-time axis)
    applied: object = field(default=None, repr=False)  #: hil.logs.applied.AppliedComparison (the replay)
    _metrics: object = field(default=None, repr=False, compare=False)

    def headline_jitter(self) -> list[PeriodJitter]:
        """The message/segment pairs the headline jitter metrics cover (senders' own segments)."""
        return [pj for pj in self.messages if pj.segment == self._sender_segment(pj.message)]

    def _sender_segment(self, message: str) -> str | None:
        cols = self.decoded.messages.get(message)
        for s in (cols.decoder.message.senders or ()) if cols is not None else ():
            if s in SENDER_SEGMENT:
                return SENDER_SEGMENT[s]
        return None

    def failsafe_entries(self) -> dict[str, int]:
        """Fail-safe entries per node (plant, ECU): the node's own count, else its heartbeats' in the log."""
        out = {}
        for node in ("plant", "ecu"):
            st = self.counters.node_stats(node)
            if st is not None and "failsafe_events" in st:
                out[node] = int(st["failsafe_events"])
            elif node in self.failsafe_events:
                out[node] = self.failsafe_events[node]
        return out

    def run_metrics(self):
        """The run's :class:`~hil.logs.metrics.RunMetrics` (computed once)."""
        if self._metrics is None:
            from hil.logs.metrics import compute_metrics

            self._metrics = compute_metrics(self)
        return self._metrics

    def metrics(self) -> dict[str, float]:
        """Flat ``name -> value`` of every figure a budget can limit (NaN: not measured in this run)."""
        return self.run_metrics().as_dict()

    def to_dict(self) -> dict:
        """JSON-ready summary (``report.json``)."""
        return {
            "path": str(self.path), "scenario": self.scenario_name, "frames": self.frames,
            "duration_s": self.duration_s, "dt_s": self.dt_s,
            "metrics": {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                        for k, v in self.metrics().items()},
            "messages": [pj.to_dict() for pj in self.messages],
            "nodes": {k: t.to_dict() for k, t in self.nodes.items()},
            "delays": {k: d.to_dict() for k, d in self.delays.items()},
            "failsafe_events": self.failsafe_events,
            "host_probe": self.host_probe.to_dict() if self.host_probe else None,
            "notes": self.notes,
        }


def resolve_run(run: str | os.PathLike) -> tuple[Path, Path, dict | None]:
    """``runs/<name>/`` or a ``.mcap`` -> ``(mcap, run folder, summary.json or None)``.

    Raises
    ------
    LogError
        No such file, or a folder without ``run.mcap``; a ``summary.json`` that is not JSON.
    """
    p = Path(run)
    if p.is_dir():
        mcap = p / "run.mcap"
        if not mcap.exists():
            cands = sorted(p.glob("*.mcap"))
            if len(cands) != 1:
                raise LogError(f"{p}: no run.mcap in the folder")
            mcap = cands[0]
        folder = p
    elif p.exists():
        mcap, folder = p, p.parent
    else:
        raise LogError(f"cannot open {p}: no such file or folder")
    summary = None
    sj = folder / "summary.json"
    if sj.exists() and mcap.name == "run.mcap":
        try:
            summary = json.loads(sj.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise LogError(f"{sj}: not readable JSON ({exc})") from None
        if not isinstance(summary, dict):
            summary = None
    return mcap, folder, summary


def _scenario(text: str | None):
    if not text:
        return None, "no scenario attached"
    from hil.errors import HilError
    from hil.scenario import parse_scenario

    try:
        return parse_scenario(tomllib.loads(text), source="the attached scenario"), ""
    except (tomllib.TOMLDecodeError, HilError) as exc:
        return None, f"the attached scenario does not load ({str(exc).splitlines()[0][:160]})"


def _plan_of(scenario, outcome):
    """The run's plan: the attached scenario with the clock and duration it ran with (``outcome.json``)."""
    from hil.errors import HilError
    from hil.scenario import plan_run

    if scenario is None:
        return None, "no scenario attached"
    try:
        if outcome is not None:
            return plan_run(scenario, clock=outcome.clock, duration_s=outcome.duration_s), ""
        return plan_run(scenario), ""
    except HilError as exc:
        return None, f"the run cannot be planned ({str(exc).splitlines()[0][:160]})"


def _tracking(decoded, table, dt: float, clock) -> TrackingStats | None:
    """One ``e_y`` per plant step (the first frame of each) on the plant segment, the commands on the ECU's."""
    from hil.logs.metrics import tracking_metrics

    seg_p = "plant" if "plant" in table.segments else None
    seg_e = "ecu" if "ecu" in table.segments else None
    _, e_y = decoded.signal("TRACKING_STATE", "E_Y", seg_p)
    _, step = decoded.signal("TRACKING_STATE", "STEP", seg_p)
    t_cmd, steer = decoded.signal("STEERING_CMD", "DELTA_F", seg_e)
    if not (e_y.size or steer.size):
        return None
    steps, e_y = per_step(unwrap_step(step), e_y)
    steer = np.asarray(steer, dtype=float)
    m = tracking_metrics(e_y, steer, dt)
    return TrackingStats(**m, steps=steps, e_y_m=e_y, steer_rad=steer, steer_t_s=clock.of_ns(t_cmd))


def _period_jitter(decoded, table) -> list[PeriodJitter]:
    """Every cyclic DBC message on every segment it was seen on."""
    out = []
    for name, cols in decoded.messages.items():
        msg = cols.decoder.message
        if not msg.cycle_time:
            continue
        for code, seg in enumerate(table.segments):
            rows = cols.rows[table.segment[cols.rows] == code]
            if rows.size >= 3:
                out.append(period_jitter(np.sort(table.time_ns[rows]), msg.cycle_time / 1000.0, message=name,
                                         segment=seg))
    return out


def _delays(decoded, table) -> dict:
    """The injected delay per direction: the senders' frames matched across the segments."""
    out = {}
    for d, (src, dst, sender) in DIRECTIONS.items():
        if src in table.segments and dst in table.segments:
            ids = [c.decoder.frame_id for c in decoded.messages.values()
                   if sender in (c.decoder.message.senders or ()) and not c.decoder.is_extended]
            if ids:
                out[d] = match_delays(table, src, dst, ids, direction=d)
    return out


def _heartbeat_failsafes(decoded, table) -> dict[str, int]:
    """Fail-safe entries per node, from its heartbeats' ``NODE_STATE`` on its own segment."""
    out = {}
    for node, status, seg in (("ecu", "ECU_STATUS", "ecu"), ("plant", "PLANT_STATUS", "plant")):
        _, state = decoded.signal(status, "NODE_STATE", seg if seg in table.segments else None)
        if state.size:
            s = np.asarray(state) == _FAILSAFE_STATE
            out[node] = int(np.count_nonzero(s[1:] & ~s[:-1]) + int(s[0]))
    return out


def _loops(counters: RunCounters, timing: dict) -> dict[str, LoopFigures]:
    """Each node's loop figures: its exit statistics (every cycle), else its ``/timing`` channel."""
    out = {}
    for node in sorted(set(NODES) | set(timing)):
        fig = counters.loop(node)
        t = timing.get(node)
        if fig is None and t is not None and t.cycles:
            fig = LoopFigures(node=node, cycles=t.cycles, deadline_misses=t.deadline_misses,
                              wake_latency=t.wake_latency, compute=t.compute, source=f"/timing/{node}")
        if fig is not None:
            out[node] = fig
    return out


def analyse_run(run, *, simulate: bool = True, dbc=None, table=None, plan=None) -> RunAnalysis:
    """Analyse a run (``runs/<name>/`` folder or a ``run.mcap``).

    Parameters
    ----------
    run : str or Path
    simulate : bool
        Compare with the offline simulation of the run (its plan).
    dbc : path or cantools Database, optional
        Decode with this DBC instead of the attached one.
    table : FrameTable, optional
        The run's frames if already read (saves reading them again).
    plan : hil.scenario.RunPlan, optional
        The run's plan if known (``hil run`` passes its own); else the attached scenario planned with the
        clock and duration of the folder's ``outcome.json`` (or the scenario's own).

    Raises
    ------
    LogError
        Unreadable, not MCAP, or no frames at all.
    """
    from hil.logs.decode import dbc_for
    from hil.logs.readers import McapLogReader
    from hil.run.outcome import read_outcome

    mcap, folder, summary = resolve_run(run)
    notes: list[str] = []
    with McapLogReader(mcap) as reader:
        db = dbc_for(reader, dbc)
        if table is None:
            table = reader.table(exact_timestamps=False)
        run_log = reader.run
        run_info = run_log.run_info
        timing = {n: node_timing(n, list(run_log.timing(n))) for n in run_log.nodes}
        scen_text = run_log.scenario_text
        metadata = dict(run_log.metadata)
        in_folder = mcap.name == "run.mcap"
        counters = RunCounters.read(folder if in_folder else None, run_log)
        notes += reader.stats.notes(mcap)
    if len(table) == 0:
        raise LogError(f"{mcap}: no CAN frames in the log")
    decoded = Decoder(db).decode_table(table)
    notes += decoded.skipped_lines()
    frames = {s: int(np.count_nonzero(table.segment == i)) for i, s in enumerate(table.segments)}
    t_first = int(table.time_ns.min())
    duration_s = (int(table.time_ns.max()) - t_first) / 1e9
    scenario, why = _scenario(scen_text)
    outcome = read_outcome(folder) if in_folder else None
    if plan is None:
        plan, why_plan = _plan_of(scenario, outcome)
        why = why or why_plan
    if plan is not None:
        scenario = plan.scenario
    dt = scenario.dt_s if scenario is not None else None
    if dt is None:
        ts = decoded.messages.get("TRACKING_STATE")
        dt = ts.decoder.message.cycle_time / 1000.0 if ts is not None and ts.decoder.message.cycle_time else 1e-3
    delays = _delays(decoded, table)
    clock = run_clock(decoded, dt)
    tracking = _tracking(decoded, table, dt, clock)
    sim = applied = None
    if simulate:
        sim, why = _simulate(plan, tracking, why)
        if sim is None:
            notes.append(f"no offline comparison: {why}")
        applied = _replay(plan, decoded, tracking, notes)
    loss_models = {d: plan.gateway.loss(d).kind for d in DIRECTIONS} if plan is not None else None
    gateway_ran = outcome is not None and "gateway" in outcome.processes
    accounting = account_frames(decoded, db, counters, delays, loss_models=loss_models, gateway_ran=gateway_ran)
    notes += accounting.notes
    probe = read_host_probe(metadata, summary)
    return RunAnalysis(
        path=mcap, run_dir=folder, run_info=run_info,
        scenario_name=scenario.name if scenario is not None else run_info.get("scenario", ""),
        frames=frames, duration_s=duration_s, dt_s=dt, messages=_period_jitter(decoded, table), nodes=timing,
        delays=delays, tracking=tracking, sim=sim, failsafe_events=_heartbeat_failsafes(decoded, table),
        host_probe=probe, summary_json=summary, notes=notes, decoded=decoded, counters=counters,
        loops=_loops(counters, timing), frames_accounting=accounting, plan=plan, clock=clock, applied=applied,
    )


def _replay(plan, decoded, tracking: TrackingStats | None, notes: list):
    """The rig's objects replayed through the inputs the log names (:mod:`hil.logs.applied`), or ``None``."""
    from hil.errors import HilError
    from hil.logs.applied import compare_applied

    if plan is None or tracking is None or tracking.e_y_m.size == 0:
        return None
    try:
        c = compare_applied(plan, decoded, tracking.steps, tracking.e_y_m)
    except HilError as exc:
        notes.append(f"no replay of the applied inputs: {str(exc).splitlines()[0][:160]}")
        return None
    notes.extend(c.applied.notes)
    return c


def _simulate(plan, tracking: TrackingStats | None, why: str) -> tuple[SimComparison | None, str]:
    from hil.errors import HilError

    if plan is None:
        return None, why or "no scenario attached"
    if tracking is None or tracking.e_y_m.size == 0:
        return None, "no TRACKING_STATE frames"
    try:
        return offline_comparison(plan, tracking.steps, tracking.e_y_m)
    except HilError as exc:
        return None, f"offline simulation not possible: {str(exc).splitlines()[0][:160]}"
