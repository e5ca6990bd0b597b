"""Every figure of a run from its MCAP alone: :func:`analyse_run` -> :class:`RunAnalysis`.

What ``hil report`` shows and ``hil check`` judges. Sources, all in the MCAP:

* raw frames of both segments -> period jitter per cyclic message and segment,
  injected delay per direction (frames matched across the segments), frames lost;
* their decoded values (the attached DBC, vectorized) -> tracking error from
  ``TRACKING_STATE.E_Y`` as the plant sent it, steering from
  ``STEERING_CMD.DELTA_F`` as the ECU sent it, fail-safe entries from the
  heartbeats' ``NODE_STATE``;
* ``/timing/<node>`` -> wake latency, compute time, deadline misses per node;
* the attached scenario -> the offline simulation of the same scenario
  (:func:`hil.sim.closed_loop.simulate`), compared step by step with the rig's
  ``e_y`` (``TRACKING_STATE.STEP`` is the plant step); with a delay *model* on the
  gateway the simulation uses a constant delay at the model's midpoint
  ``(min + max) / 2``, rounded to whole steps, and it covers the scenario's own
  length (path / speed + settle), not a longer ``[rig].duration_s``;
* the ``hil.host_probe`` record (or ``summary.json`` beside the MCAP) -> host noise.

Headline metrics (:meth:`RunAnalysis.metrics`, the names budgets use) take the
worst case over the rig's nodes and over each cyclic message *on the segment
of its sender* (the DBC's transmitter: ECU -> ``ecu``, PLANT -> ``plant``);
the jitter a message has on the far segment is the gateway's delay jitter,
reported per message (``period_jitter_p99_s.TRACKING_STATE@ecu``) but not in
the headline.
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
from hil.logs.decode import DecodedLog, Decoder
from hil.rt.hostprobe import HostProbe, read_host_probe
from hil.logs.jitter import DelayMatch, NodeTiming, PeriodJitter, match_delays, node_timing, period_jitter

__all__ = ["SENDER_SEGMENT", "DIRECTIONS", "TrackingStats", "SimComparison", "RunAnalysis", "resolve_run",
           "analyse_run", "unwrap_step"]

#: DBC transmitter -> the segment it sits on.
SENDER_SEGMENT = {"ECU": "ecu", "PLANT": "plant"}
#: Gateway directions: (source segment, destination segment, transmitter).
DIRECTIONS = {"fwd": ("ecu", "plant", "ECU"), "back": ("plant", "ecu", "PLANT")}
_PCT = ("p50", "p90", "p99", "p99_9", "max")
_FAILSAFE_STATE = 3  # NodeState.FAILSAFE


def unwrap_step(step: np.ndarray, bits: int = 16) -> np.ndarray:
    """Undo the ``2**bits`` wrap of a ``STEP`` signal (a step back by more than half the range is a wrap)."""
    s = np.asarray(step, dtype=np.int64)
    if s.size == 0:
        return s
    half = 1 << (bits - 1)
    d = np.diff(s)
    wraps = np.concatenate(([0], np.cumsum(d < -half) - np.cumsum(d > half)))
    return s + wraps * (1 << bits)


@dataclass
class TrackingStats:
    """Tracking error and steering of the run (as sent on the bus).

    Attributes
    ----------
    max_abs_ey_m, rms_ey_m : float
        Of ``TRACKING_STATE.E_Y`` on the plant's segment.
    max_abs_steer_rad, max_steer_rate_rad_s : float
        Of ``STEERING_CMD.DELTA_F`` on the ECU's segment (rate: step differences / dt).
    steps : ndarray
        Plant steps of the ``e_y`` samples (unwrapped ``STEP``).
    e_y_m, steer_rad : ndarray
    steer_t_s : ndarray
        Receive time of the commands [s since the first frame].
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
class SimComparison:
    """The rig's ``e_y`` against the offline simulation of its scenario.

    Attributes
    ----------
    delay_fwd_s, delay_back_s : float
        Constant delays the simulation used [s].
    steps : int
        Plant steps compared.
    sim_max_abs_ey_m, sim_rms_ey_m : float
        Of the simulation over those steps.
    max_abs_ey_diff_m, rms_ey_diff_m : float
        Of rig minus simulation at equal steps.
    t_s, e_y_sim_m : ndarray
        The simulation's trace.
    """

    delay_fwd_s: float
    delay_back_s: float
    steps: int
    sim_max_abs_ey_m: float
    sim_rms_ey_m: float
    max_abs_ey_diff_m: float
    rms_ey_diff_m: float
    t_s: np.ndarray = field(repr=False)
    e_y_sim_m: np.ndarray = field(repr=False)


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

    def headline_jitter(self) -> list[PeriodJitter]:
        """The message/segment pairs the headline jitter metrics cover (senders' own segments)."""
        return [pj for pj in self.messages if pj.segment == self._sender_segment(pj.message)]

    def _sender_segment(self, message: str) -> str | None:
        cols = self.decoded.messages.get(message)
        for s in (cols.decoder.message.senders or ()) if cols is not None else ():
            if s in SENDER_SEGMENT:
                return SENDER_SEGMENT[s]
        return None

    def metrics(self) -> dict[str, float]:
        """Flat ``name -> value`` of every figure a budget can limit (NaN: not measured in this run)."""
        nan = math.nan
        m: dict[str, float] = {"frames_total": float(sum(self.frames.values())), "duration_s": self.duration_s}
        for seg, n in self.frames.items():
            m[f"frames.{seg}"] = float(n)
        head = self.headline_jitter()
        for p in _PCT:
            vals = [getattr(pj.jitter, f"{p}_s") for pj in head if pj.jitter.n]
            m[f"period_jitter_{p}_s"] = max(vals) if vals else nan
        m["late_frames"] = float(sum(pj.late_frames for pj in head)) if head else nan
        m["cycles_missed"] = float(sum(pj.cycles_missed for pj in head)) if head else nan
        for pj in self.messages:
            for p in ("p50", "p99", "max"):
                m[f"period_jitter_{p}_s.{pj.key}"] = getattr(pj.jitter, f"{p}_s")
            m[f"late_frames.{pj.key}"] = float(pj.late_frames)
        nodes = [t for t in self.nodes.values() if t.cycles]
        for p in _PCT:
            vals = [getattr(t.wake_latency, f"{p}_s") for t in nodes]
            m[f"wake_latency_{p}_s"] = max(vals) if vals else nan
        m["compute_max_s"] = max((t.compute.max_s for t in nodes), default=nan)
        m["deadline_misses"] = float(sum(t.deadline_misses for t in nodes)) if nodes else nan
        for t in nodes:
            m[f"deadline_misses.{t.node}"] = float(t.deadline_misses)
            for p in ("p50", "p99", "max"):
                m[f"wake_latency_{p}_s.{t.node}"] = getattr(t.wake_latency, f"{p}_s")
        lost = []
        for d, dm in self.delays.items():
            for p in _PCT:
                m[f"delay_{d}_{p}_s"] = getattr(dm.delay, f"{p}_s")
            m[f"delay_{d}_mean_s"] = dm.delay.mean_s
            m[f"frames_lost.{d}"] = float(dm.lost)
            lost.append(dm.lost)
        m["frames_lost"] = float(sum(lost)) if lost else nan
        tr = self.tracking
        for k in ("max_abs_ey_m", "rms_ey_m", "max_abs_steer_rad", "max_steer_rate_rad_s"):
            m[k] = getattr(tr, k) if tr is not None else nan
        sim = self.sim
        m["sim_max_abs_ey_m"] = sim.sim_max_abs_ey_m if sim else nan
        m["max_abs_ey_diff_sim_m"] = sim.max_abs_ey_diff_m if sim else nan
        m["rms_ey_diff_sim_m"] = sim.rms_ey_diff_m if sim else nan
        m["failsafe_events"] = float(sum(self.failsafe_events.values())) if self.failsafe_events else nan
        m["host_noise_p99_s"] = self.host_probe.wake_latency_p99_s if self.host_probe else nan
        return m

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


def _simulate(scenario, steps: np.ndarray, e_y: np.ndarray) -> tuple[SimComparison | None, str]:
    from dataclasses import replace

    from hil.errors import HilError
    from hil.scenario import plan_run
    from hil.sim.closed_loop import simulate
    from hil.sim.scenario_run import run_spec

    try:
        plan = plan_run(scenario)
        delays = {d: plan.delay_steps(d) * plan.dt_s for d in ("fwd", "back")}
        spec = replace(run_spec(plan), delay_fwd_s=delays["fwd"], delay_back_s=delays["back"])
        res = simulate([spec], config=scenario.controller_config(), settle_s=scenario.settle_s)
    except HilError as exc:
        return None, f"offline simulation not possible: {str(exc).splitlines()[0][:160]}"
    t_sim, ey_sim, _ = res.trace(0)
    keep = (steps >= 0) & (steps < ey_sim.size)
    if not keep.any():
        return None, "no plant step of the run falls inside the simulation"
    diff = e_y[keep] - ey_sim[steps[keep]]
    covered = ey_sim[: int(steps[keep].max()) + 1]
    return SimComparison(
        delay_fwd_s=delays["fwd"], delay_back_s=delays["back"], steps=int(keep.sum()),
        sim_max_abs_ey_m=float(np.max(np.abs(covered))), sim_rms_ey_m=float(np.sqrt(np.mean(covered ** 2))),
        max_abs_ey_diff_m=float(np.max(np.abs(diff))), rms_ey_diff_m=float(np.sqrt(np.mean(diff ** 2))),
        t_s=t_sim, e_y_sim_m=ey_sim,
    ), ""


def analyse_run(run, *, simulate: bool = True, dbc=None, table=None) -> RunAnalysis:
    """Analyse a run (``runs/<name>/`` folder or a ``run.mcap``).

    Parameters
    ----------
    run : str or Path
    simulate : bool
        Compare with the offline simulation of the attached scenario.
    dbc : path or cantools Database, optional
        Decode with this DBC instead of the attached one.
    table : FrameTable, optional
        The run's frames if already read (saves reading them again).

    Raises
    ------
    LogError
        Unreadable, not MCAP, or no frames at all.
    """
    from hil.logs.decode import dbc_for
    from hil.logs.readers import McapLogReader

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
        notes += reader.stats.notes(mcap)
    if len(table) == 0:
        raise LogError(f"{mcap}: no CAN frames in the log")
    decoded = Decoder(db).decode_table(table)
    notes += decoded.skipped_lines()
    frames = {s: int(np.count_nonzero(table.segment == i)) for i, s in enumerate(table.segments)}
    t_first = int(table.time_ns.min())
    duration_s = (int(table.time_ns.max()) - t_first) / 1e9
    scenario, why = _scenario(scen_text)
    dt = scenario.dt_s if scenario is not None else None

    # Period jitter: every cyclic DBC message on every segment it was seen on.
    messages = []
    for name, cols in decoded.messages.items():
        msg = cols.decoder.message
        if not msg.cycle_time:
            continue
        for code, seg in enumerate(table.segments):
            rows = cols.rows[table.segment[cols.rows] == code]
            if rows.size >= 3:
                messages.append(period_jitter(np.sort(table.time_ns[rows]), msg.cycle_time / 1000.0,
                                              message=name, segment=seg))
    # Injected delay per direction.
    delays = {}
    for d, (src, dst, sender) in DIRECTIONS.items():
        if src in table.segments and dst in table.segments:
            ids = [c.decoder.frame_id for c in decoded.messages.values()
                   if sender in (c.decoder.message.senders or ()) and not c.decoder.is_extended]
            if ids:
                delays[d] = match_delays(table, src, dst, ids, direction=d)
    # Tracking and steering, from the senders' segments.
    tracking = None
    seg_p = "plant" if "plant" in table.segments else None
    seg_e = "ecu" if "ecu" in table.segments else None
    _, e_y = decoded.signal("TRACKING_STATE", "E_Y", seg_p)
    _, step = decoded.signal("TRACKING_STATE", "STEP", seg_p)
    t_cmd, steer = decoded.signal("STEERING_CMD", "DELTA_F", seg_e)
    if dt is None:
        ts = decoded.messages.get("TRACKING_STATE")
        dt = ts.decoder.message.cycle_time / 1000.0 if ts is not None and ts.decoder.message.cycle_time else 1e-3
    steps = unwrap_step(step)
    if e_y.size or steer.size:
        e_y = np.asarray(e_y, dtype=float)
        steer = np.asarray(steer, dtype=float)
        tracking = TrackingStats(
            max_abs_ey_m=float(np.max(np.abs(e_y))) if e_y.size else math.nan,
            rms_ey_m=float(np.sqrt(np.mean(e_y ** 2))) if e_y.size else math.nan,
            max_abs_steer_rad=float(np.max(np.abs(steer))) if steer.size else math.nan,
            max_steer_rate_rad_s=float(np.max(np.abs(np.diff(steer))) / dt) if steer.size > 1 else math.nan,
            steps=steps, e_y_m=e_y, steer_rad=steer, steer_t_s=(t_cmd - t_first) / 1e9,
        )
    sim = None
    if simulate:
        if scenario is None:
            notes.append(f"no offline comparison: {why}")
        elif e_y.size == 0:
            notes.append("no offline comparison: no TRACKING_STATE frames")
        else:
            sim, why = _simulate(scenario, steps, e_y)
            if sim is None:
                notes.append(f"no offline comparison: {why}")
    # Fail-safe entries, from the nodes' heartbeats on their own segments.
    failsafe = {}
    for node, status, seg in (("ecu", "ECU_STATUS", "ecu"), ("plant", "PLANT_STATUS", "plant")):
        _, state = decoded.signal(status, "NODE_STATE", seg if seg in table.segments else None)
        if state.size:
            s = np.asarray(state) == _FAILSAFE_STATE
            failsafe[node] = int(np.count_nonzero(s[1:] & ~s[:-1]) + int(s[0]))
    probe = read_host_probe(metadata, summary)
    return RunAnalysis(
        path=mcap, run_dir=folder, run_info=run_info,
        scenario_name=scenario.name if scenario is not None else run_info.get("scenario", ""),
        frames=frames, duration_s=duration_s, dt_s=dt, messages=messages, nodes=timing, delays=delays,
        tracking=tracking, sim=sim, failsafe_events=failsafe, host_probe=probe, summary_json=summary,
        notes=notes, decoded=decoded,
    )
