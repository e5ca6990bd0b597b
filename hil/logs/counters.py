"""The counters a run's processes kept themselves, read back: the nodes' exit statistics and the logger's drop counts.

The log (``run.mcap``) says what crossed the buses; these say what the
processes saw and did: the frames each node rejected and why, the frames the
gateway's loss model dropped and those it still held when it stopped, each
loop's timing over every cycle, the frames the logger received but could not
write. :class:`RunCounters` holds them for :mod:`hil.logs.metrics` and
:mod:`hil.logs.summary`.

Sources
-------
``nodes/<node>.json``
    Each node process's exit statistics (:func:`hil.run.hygiene.write_stats`):
    ``stats`` (plant, ECU: :class:`hil.rig.node.NodeStats`), ``loop``
    (real time: :class:`hil.rt.stats.LoopStats`), ``gateway`` (the gateway's
    per-direction counts and delays), ``pending_at_exit`` (frames it still held).
    Missing when the process was killed (or for a log made outside ``hil run``).
the MCAP's ``hil.summary`` metadata / ``/hil/logger`` status
    The logger's frames dropped per segment (``dropped.<segment>``), written
    when it finishes (or, for a log cut short, its last status message).
    A logger that records no drop counts is taken to have dropped none, with a note.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from hil.rt.stats import Distribution

__all__ = ["NODES", "RunCounters", "LoopFigures", "read_node_stats", "logger_drops", "distribution_from_dict"]

#: The rig's node processes, as named in ``nodes/<node>.json``.
NODES = ("plant", "ecu", "gateway")
_DIST_KEYS = ("n", "mean", "min", "p50", "p90", "p99", "p99_9", "max")


def _read_json(p: Path) -> dict | None:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def distribution_from_dict(d: dict | None) -> Distribution | None:
    """A :class:`Distribution` from its :meth:`~hil.rt.stats.Distribution.to_dict` form (``None`` values -> NaN)."""
    if not isinstance(d, dict) or "n" not in d:
        return None

    def num(k):
        v = d.get(k)
        return math.nan if v is None else float(v)

    return Distribution(n=int(d["n"]), mean_s=num("mean"), min_s=num("min"), p50_s=num("p50"), p90_s=num("p90"),
                        p99_s=num("p99"), p99_9_s=num("p99_9"), max_s=num("max"))


def read_node_stats(run_dir) -> dict[str, dict | None]:
    """``{node: nodes/<node>.json as a dict, or None}`` for the run folder ``run_dir``."""
    return {n: _read_json(Path(run_dir) / "nodes" / f"{n}.json") for n in NODES}


def logger_drops(run_log) -> tuple[dict[str, int] | None, str]:
    """Frames the logger dropped per segment, from a :class:`~hil.mcaplog.reader.RunLog` (``(None, note)``: unrecorded).

    The ``hil.summary`` record (written when the logger finishes) wins; a log
    cut short has only the logger's last ``/hil/logger`` status (its counts at
    its last flush).
    """
    summary = run_log.run_summary if run_log is not None else None
    if summary:
        drops = {k.split(".", 1)[1]: int(v) for k, v in summary.items() if k.startswith("dropped.")}
        if drops or "dropped_total" in summary:
            return drops, ""
    status_of = getattr(run_log, "logger_status", None)
    status = status_of() if callable(status_of) else None
    if isinstance(status, dict) and isinstance(status.get("dropped"), dict):
        return ({str(k): int(v) for k, v in status["dropped"].items()},
                "the logger did not finish its file: its drop counts are those of its last flush")
    return None, "the log does not record the logger's dropped frames (taken as 0)"


@dataclass(frozen=True)
class LoopFigures:
    """One node's loop timing, from its exit statistics (every cycle) or else its ``/timing`` channel in the log.

    Attributes
    ----------
    node : str
    cycles, deadline_misses : int
    wake_latency, compute : Distribution
        [s].
    source : str
        ``"nodes/<node>.json"`` or ``"/timing/<node>"``.
    """

    node: str
    cycles: int
    deadline_misses: int
    wake_latency: Distribution
    compute: Distribution
    source: str


@dataclass
class RunCounters:
    """What the run's processes counted (see the module docstring).

    Attributes
    ----------
    nodes : dict
        ``{node: exit statistics or None}``.
    logger_dropped : dict or None
        Frames the logger dropped per segment (``None``: not recorded).
    notes : list of str
        What could not be read.
    """

    nodes: dict = field(default_factory=dict)
    logger_dropped: dict | None = None
    notes: list = field(default_factory=list)

    @classmethod
    def read(cls, run_dir, run_log=None) -> "RunCounters":
        """The counters of the run folder ``run_dir`` (``None``: no folder, the log alone) and its log."""
        nodes = read_node_stats(run_dir) if run_dir is not None else {n: None for n in NODES}
        drops, note = logger_drops(run_log)
        return cls(nodes=nodes, logger_dropped=drops, notes=[note] if note else [])

    def node(self, name: str) -> dict:
        return self.nodes.get(name) or {}

    @property
    def gateway(self) -> dict | None:
        """The gateway's per-direction counts (``{"fwd": {"lost", "forwarded", ...}, ...}``), None if unknown."""
        return self.node("gateway").get("gateway")

    def held_at_gateway_exit(self, direction: str) -> int | None:
        """Frames of ``direction`` the gateway held past their release when it stopped (None if unknown)."""
        by_dir = self.node("gateway").get("pending_at_exit_by_direction")
        if isinstance(by_dir, dict) and direction in by_dir:
            return int(by_dir[direction])
        return None

    def node_stats(self, name: str) -> dict | None:
        """The node's :class:`~hil.rig.node.NodeStats` as a dict (plant, ECU), None if unknown."""
        st = self.node(name).get("stats")
        return st if isinstance(st, dict) else None

    def rejects(self, name: str) -> dict[str, int] | None:
        """Frames the node rejected, per reason (None if unknown)."""
        st = self.node_stats(name)
        if st is None:
            return None
        return {str(k): int(v) for k, v in (st.get("rejects") or {}).items() if int(v)}

    def loop(self, name: str) -> LoopFigures | None:
        """The node's loop figures from its exit statistics (None: none, e.g. lockstep or a killed process)."""
        loop = self.node(name).get("loop")
        if not isinstance(loop, dict) or not loop.get("cycles"):
            return None
        wake = distribution_from_dict(loop.get("wake_latency_s"))
        compute = distribution_from_dict(loop.get("compute_s"))
        if wake is None or compute is None:
            return None
        return LoopFigures(node=name, cycles=int(loop["cycles"]), deadline_misses=int(loop["deadline_misses"]),
                           wake_latency=wake, compute=compute, source=f"nodes/{name}.json")
