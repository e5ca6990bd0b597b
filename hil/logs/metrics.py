"""Every figure of a run a budget can limit, defined once: :class:`RunMetrics`, computed by :func:`compute_metrics`.

One run, one :class:`RunMetrics`, from its log plus its processes' own
counters (:class:`hil.logs.analysis.RunAnalysis`). ``summary.json``
(``metrics``, and the headline keys it repeats), ``hil report``, ``hil check``
budgets and the pytest plugin all read it, so a metric has one definition.
Each field carries its unit, definition and source as metadata;
:func:`metrics_table` renders them as the table in docs/running.md, and the
budget's metric names are :func:`metric_names`.

Per-item metrics (``NAME.ITEM``: a node, a direction, a segment,
``MESSAGE@segment``) are in :attr:`RunMetrics.items`; ``NaN`` means not
measured in this run (e.g. no ``/timing`` channels in lockstep).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

__all__ = ["RunMetrics", "compute_metrics", "tracking_metrics", "metric_names", "metrics_table", "ITEM_ONLY",
           "frame_role", "jitter_groups", "CONTROL_PEERS"]

_NAN = math.nan
_PCT = ("p50", "p90", "p99", "p99_9", "max")
_LOG = "log"
_COUNTERS = "nodes' counters, else log"


def _m(unit: str, definition: str, source: str, items: str = "", family: str = ""):
    return field(default=_NAN, metadata={"unit": unit, "definition": definition, "source": source, "items": items,
                                         "family": family})


#: Bases that exist only per item (``frames.<segment>``).
ITEM_ONLY = {"frames": ("frames", "frames logged on one segment", _LOG, "`.<segment>`")}

_JIT = ("**control frames** (sent by one controller node to the other: `STEERING_CMD`, `TRACKING_STATE`, "
        "`TRACKING_AUX`, 1 ms): worst, over those messages on their sender's segment, of \\|gap − cycle time\\| "
        "of the logged receive times")
_HB = ("**heartbeats** (messages with a `NODE_STATE`: `ECU_STATUS`, `PLANT_STATUS`, 100 ms): the same, over "
       "those messages on their sender's segment")
_WAKE = ("worst node's loop wake latency (release to wake), every cycle: the node's exit statistics, "
         "else its `/timing` channel")
_DELAY = "receive time on the far segment − on the near one of the same frame (frames matched across the segments)"


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one run (see the module docstring and docs/running.md)."""

    frames_total: float = _m("frames", "frames logged, both segments", _LOG)
    duration_s: float = _m("s", "first to last logged frame", _LOG)
    steps_logged: float = _m("steps", "plant steps with a logged `TRACKING_STATE`", _LOG)
    period_jitter_p50_s: float = _m("s", _JIT, _LOG, "`.<MESSAGE>@<segment>` (p50, p99, max; any segment)", "jitter")
    period_jitter_p90_s: float = _m("s", _JIT, _LOG, family="jitter")
    period_jitter_p99_s: float = _m("s", _JIT, _LOG, family="jitter")
    period_jitter_p99_9_s: float = _m("s", _JIT, _LOG, family="jitter")
    period_jitter_max_s: float = _m("s", _JIT, _LOG, family="jitter")
    heartbeat_jitter_p50_s: float = _m("s", _HB, _LOG, family="heartbeat")
    heartbeat_jitter_p90_s: float = _m("s", _HB, _LOG, family="heartbeat")
    heartbeat_jitter_p99_s: float = _m("s", _HB, _LOG, family="heartbeat")
    heartbeat_jitter_p99_9_s: float = _m("s", _HB, _LOG, family="heartbeat")
    heartbeat_jitter_max_s: float = _m("s", _HB, _LOG, family="heartbeat")
    late_frames: float = _m("frames", "control frames after a gap longer than 1.5 cycle times, summed over those "
                            "messages", _LOG, "`.<MESSAGE>@<segment>` (any message)")
    cycles_missed: float = _m("cycles", "cycles a gap of m cycle times skipped (m − 1 each), summed over the control "
                              "frames", _LOG)
    wake_latency_p50_s: float = _m("s", _WAKE, _COUNTERS, "`.<node>` (p50, p99, max)", "wake")
    wake_latency_p90_s: float = _m("s", _WAKE, _COUNTERS, family="wake")
    wake_latency_p99_s: float = _m("s", _WAKE, _COUNTERS, family="wake")
    wake_latency_p99_9_s: float = _m("s", _WAKE, _COUNTERS, family="wake")
    wake_latency_max_s: float = _m("s", _WAKE, _COUNTERS, family="wake")
    compute_max_s: float = _m("s", "worst node's longest step (wake to end of step)", _COUNTERS)
    deadline_misses: float = _m("cycles", "cycles whose wake latency + compute time exceeded the period, summed "
                                "over the nodes",
                                _COUNTERS, "`.<node>`")
    delay_fwd_p50_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_fwd_p90_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_fwd_p99_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_fwd_p99_9_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_fwd_max_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_fwd_mean_s: float = _m("s", f"ECU → plant: {_DELAY}", _LOG, family="delay_fwd")
    delay_back_p50_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    delay_back_p90_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    delay_back_p99_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    delay_back_p99_9_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    delay_back_max_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    delay_back_mean_s: float = _m("s", f"plant → ECU: {_DELAY}", _LOG, family="delay_back")
    frames_lost: float = _m("frames", "every frame that did not arrive: the four parts below summed (never negative)",
                            "nodes' counters and log", "`.fwd`, `.back` (without the logger's drops)")
    frames_dropped_by_gateway: float = _m(
        "frames", "dropped by the gateway's loss model (intended); unknown without its counters unless the "
        "direction has no loss model", "gateway's counters", "`.fwd`, `.back`")
    frames_lost_bus: float = _m(
        "frames", "missing on a bus: alive-counter gaps of each node's frames (CRC-valid) on its own segment, plus "
        "frames the gateway released that the far segment lacks; the logger's drops taken off first",
        "log and gateway's counters", "`.fwd`, `.back`")
    frames_dropped_by_logger: float = _m("frames", "received by the logger but not written (its backlog full)",
                                         "the logger's counters in the MCAP", "`.<segment>`")
    frames_lost_unknown: float = _m(
        "frames", "held by a process when it ended or died: the gateway's frames at its exit; if it died, every "
        "frame that entered it and never reached the far segment", "gateway's counters, else log",
        "`.fwd`, `.back`")
    frames_rejected: float = _m("frames", "arrived but refused by the receiving node (not lost), by node and reason",
                                "nodes' counters, else their last heartbeat", "`.<node>`, `.<node>.<reason>`")
    max_abs_ey_m: float = _m("m", "max \\|`TRACKING_STATE.E_Y`\\| on the plant segment, the first frame of each "
                             "plant step", _LOG)
    rms_ey_m: float = _m("m", "rms of the same per-step `E_Y`", _LOG)
    max_abs_steer_rad: float = _m("rad", "max \\|`STEERING_CMD.DELTA_F`\\| on the ECU segment", _LOG)
    max_steer_rate_rad_s: float = _m("rad/s", "max \\|difference of consecutive `DELTA_F`\\| / dt", _LOG)
    sim_max_abs_ey_m: float = _m("m", "offline simulation of the run (`hil.logs.offline`): max \\|e_y\\| up to the "
                                 "last step compared", "simulator")
    max_abs_ey_diff_sim_m: float = _m("m", "max \\|rig − simulation\\| of e_y at equal plant steps",
                                      "log and simulator")
    rms_ey_diff_sim_m: float = _m("m", "rms of rig − simulation at equal plant steps", "log and simulator")
    e_y_end_m: float = _m("m", "`TRACKING_STATE.E_Y` of the last plant step logged (signed: drift shows)", _LOG)
    ey_diff_applied_max_m: float = _m(
        "m", "max \\|rig − replay\\| of `E_Y`: the run's ECU and plant objects replayed through the inputs the log "
        "shows each step used (`hil.logs.applied`); 0 up to float noise under any host load",
        "log and replay")
    steps_applied: float = _m("steps", "plant steps the replay of the applied inputs covers (the log names their "
                              "inputs)", "log and replay")
    failsafe_events: float = _m("events", "fail-safe entries of ECU and plant", _COUNTERS)
    host_noise_p99_s: float = _m("s", "the host probe's wake latency p99 before the run (`hil.host_probe`)",
                                 "MCAP, else summary.json")
    items: dict = field(default_factory=dict, metadata={"unit": "", "definition": "", "source": ""})

    def as_dict(self) -> dict[str, float]:
        """Flat ``name -> value``, per-item metrics included (the names budgets use)."""
        out = {f.name: float(getattr(self, f.name)) for f in fields(self) if f.name != "items"}
        out.update({k: float(v) for k, v in self.items.items()})
        return out

    def to_json(self) -> dict:
        """:meth:`as_dict` with ``None`` for what was not measured (JSON has no NaN)."""
        return {k: (v if math.isfinite(v) else None) for k, v in self.as_dict().items()}


def metric_names() -> tuple[str, ...]:
    """Every base metric name a budget may limit (``NAME`` or ``NAME.ITEM``)."""
    return tuple(f.name for f in fields(RunMetrics) if f.name != "items") + tuple(ITEM_ONLY)


def metrics_table() -> str:
    """The metrics as a Markdown table (name, unit, definition, source, per item), one row per family."""
    rows, seen = [], set()
    scalar = [f for f in fields(RunMetrics) if f.name != "items"]
    for f in scalar:
        fam = f.metadata["family"]
        if fam and fam in seen:
            continue
        if fam:
            seen.add(fam)
            names = [g.name for g in scalar if g.metadata["family"] == fam]
            items = next((g.metadata["items"] for g in scalar if g.metadata["family"] == fam and g.metadata["items"]),
                         "")
            stem = names[0].rsplit("_", 2)[0]
            label = f"`{stem}_{{{','.join(n[len(stem) + 1:].removesuffix('_s') for n in names)}}}_s`"
        else:
            label, items = f"`{f.name}`", f.metadata["items"]
        md = f.metadata
        rows.append(f"| {label} | {md['unit']} | {md['definition']} | {md['source']} | {items} |")
    for name, (unit, definition, source, items) in ITEM_ONLY.items():
        rows.append(f"| `{name}` | {unit} | {definition} | {source} | {items} |")
    return "\n".join(["| metric | unit | definition | source | per item |", "| --- | --- | --- | --- | --- |", *rows])


def tracking_metrics(e_y_m, steer_rad, dt_s: float) -> dict[str, float]:
    """``max_abs_ey_m``, ``rms_ey_m`` of a per-step ``e_y`` trace; ``max_abs_steer_rad``, ``max_steer_rate_rad_s``."""
    import numpy as np

    e_y = np.asarray(e_y_m, dtype=float)
    u = np.asarray(steer_rad, dtype=float)
    return {"max_abs_ey_m": float(np.max(np.abs(e_y))) if e_y.size else _NAN,
            "rms_ey_m": float(np.sqrt(np.mean(e_y ** 2))) if e_y.size else _NAN,
            "max_abs_steer_rad": float(np.max(np.abs(u))) if u.size else _NAN,
            "max_steer_rate_rad_s": float(np.max(np.abs(np.diff(u))) / dt_s) if u.size > 1 else _NAN}


#: The two controller nodes (DBC node names): a control frame goes from one to the other.
CONTROL_PEERS = {"ECU": "PLANT", "PLANT": "ECU"}


def frame_role(message) -> str:
    """What a DBC message is to the jitter metrics: ``"control"``, ``"heartbeat"`` or ``"other"`` (one definition).

    ``heartbeat``: a node status frame (it has a ``NODE_STATE`` signal). ``control``: sent by one
    controller node and received by the other (:data:`CONTROL_PEERS`): in the rig's DBC
    ``STEERING_CMD``, ``TRACKING_STATE``, ``TRACKING_AUX``, every control period. The rest (the
    10 ms telemetry, ``RIG_CONTROL``) has per-message jitter items only.
    """
    if any(sig.name == "NODE_STATE" for sig in message.signals):
        return "heartbeat"
    receivers = set(message.receivers or ())
    if any(CONTROL_PEERS.get(s) in receivers for s in message.senders or ()):
        return "control"
    return "other"


def jitter_groups(a) -> dict[str, list]:
    """The period-jitter entries each jitter family covers: ``{"control": [...], "heartbeat": [...]}``.

    Of :meth:`hil.logs.analysis.RunAnalysis.headline_jitter` (the cyclic messages on their sender's
    segment), by :func:`frame_role`.
    """
    out: dict[str, list] = {"control": [], "heartbeat": []}
    for pj in a.headline_jitter():
        cols = a.decoded.messages.get(pj.message)
        role = frame_role(cols.decoder.message) if cols is not None else "other"
        if role in out:
            out[role].append(pj)
    return out


def _jitter(a, v: dict, items: dict) -> None:
    groups = jitter_groups(a)
    for family, name in (("control", "period_jitter"), ("heartbeat", "heartbeat_jitter")):
        for p in _PCT:
            vals = [getattr(pj.jitter, f"{p}_s") for pj in groups[family] if pj.jitter.n]
            v[f"{name}_{p}_s"] = max(vals) if vals else _NAN
    head = groups["control"]
    v["late_frames"] = float(sum(pj.late_frames for pj in head)) if head else _NAN
    v["cycles_missed"] = float(sum(pj.cycles_missed for pj in head)) if head else _NAN
    for pj in a.messages:
        for p in ("p50", "p99", "max"):
            items[f"period_jitter_{p}_s.{pj.key}"] = getattr(pj.jitter, f"{p}_s")
        items[f"late_frames.{pj.key}"] = float(pj.late_frames)


def _loops(a, v: dict, items: dict) -> None:
    loops = list(a.loops.values())
    for p in _PCT:
        vals = [getattr(t.wake_latency, f"{p}_s") for t in loops]
        v[f"wake_latency_{p}_s"] = max(vals) if vals else _NAN
    v["compute_max_s"] = max((t.compute.max_s for t in loops), default=_NAN)
    v["deadline_misses"] = float(sum(t.deadline_misses for t in loops)) if loops else _NAN
    for t in loops:
        items[f"deadline_misses.{t.node}"] = float(t.deadline_misses)
        for p in ("p50", "p99", "max"):
            items[f"wake_latency_{p}_s.{t.node}"] = getattr(t.wake_latency, f"{p}_s")


def _delays(a, v: dict) -> None:
    for d in ("fwd", "back"):
        dm = a.delays.get(d)
        for p in (*_PCT, "mean"):
            v[f"delay_{d}_{p}_s"] = getattr(dm.delay, f"{p}_s") if dm is not None else _NAN


def _frames(a, v: dict, items: dict) -> None:
    acc = a.frames_accounting
    v["frames_total"] = float(sum(a.frames.values()))
    for seg, n in a.frames.items():
        items[f"frames.{seg}"] = float(n)
    v["frames_lost"] = acc.frames_lost
    v["frames_dropped_by_gateway"] = acc._sum(acc.dropped_by_gateway) if all(
        math.isfinite(float(x)) for x in acc.dropped_by_gateway.values()) else _NAN
    v["frames_lost_bus"] = acc._sum(acc.lost_on_bus)
    v["frames_dropped_by_logger"] = acc._sum(acc.dropped_by_logger)
    v["frames_lost_unknown"] = acc._sum(acc.unknown)
    v["frames_rejected"] = acc.frames_rejected
    for d in ("fwd", "back"):
        items[f"frames_lost.{d}"] = acc.lost_in(d)
        items[f"frames_dropped_by_gateway.{d}"] = float(acc.dropped_by_gateway.get(d, _NAN))
        items[f"frames_lost_bus.{d}"] = float(acc.lost_on_bus.get(d, 0))
        items[f"frames_lost_unknown.{d}"] = float(acc.unknown.get(d, 0))
    for seg, n in acc.dropped_by_logger.items():
        items[f"frames_dropped_by_logger.{seg}"] = float(n)
    for node, reasons in acc.rejected.items():
        items[f"frames_rejected.{node}"] = float(sum(reasons.values()))
        for reason, n in reasons.items():
            items[f"frames_rejected.{node}.{reason}"] = float(n)


def compute_metrics(a) -> RunMetrics:
    """The :class:`RunMetrics` of a :class:`hil.logs.analysis.RunAnalysis`."""
    v: dict[str, float] = {"duration_s": a.duration_s}
    items: dict[str, float] = {}
    _frames(a, v, items)
    _jitter(a, v, items)
    _loops(a, v, items)
    _delays(a, v)
    tr = a.tracking
    v["steps_logged"] = float(tr.steps.size) if tr is not None else 0.0
    v.update(tracking_metrics(tr.e_y_m, tr.steer_rad, a.dt_s) if tr is not None else {})
    sim = a.sim
    v["sim_max_abs_ey_m"] = sim.sim_max_abs_ey_m if sim else _NAN
    v["max_abs_ey_diff_sim_m"] = sim.max_abs_ey_diff_m if sim else _NAN
    v["rms_ey_diff_sim_m"] = sim.rms_ey_diff_m if sim else _NAN
    v["e_y_end_m"] = float(tr.e_y_m[-1]) if tr is not None and tr.e_y_m.size else _NAN
    rep = a.applied
    v["ey_diff_applied_max_m"] = rep.ey_diff_max_m if rep is not None and rep.steps else _NAN
    v["steps_applied"] = float(rep.steps) if rep is not None else _NAN
    events = a.failsafe_entries()
    v["failsafe_events"] = float(sum(events.values())) if events else _NAN
    v["host_noise_p99_s"] = a.host_probe.wake_latency_p99_s if a.host_probe else _NAN
    return RunMetrics(**v, items=items)
