"""What a run of the rig came to: :class:`RunOutcome`, with a :class:`RunStatus`, and its record ``outcome.json``.

The orchestrator (:func:`hil.run.orchestrator.run_scenario`) returns a
:class:`RunOutcome` and writes it into the run folder as ``outcome.json``
beside the raw artifacts (``run.mcap``, ``nodes/<node>.json``,
``host_probe.json``, ``logs/``). Everything made *of* the run --
``summary.json``, the metrics, the report -- is made on the logs floor
(:mod:`hil.logs.summary`) from those files, in process right after the run or
later from the folder alone.

Statuses and ``hil run``'s exit code (:attr:`RunStatus.exit_code`):

=================  ====  =============================================================
``ok``             0     the run ended normally (including by a fail-safe, which the message names)
``crashed``        1     a process died (the message names it), or the bus broker did
``stalled``        1     the plant made no progress
``log_incomplete`` 1     the run ended normally but the logger had to be killed: the log's end is missing
``interrupted``    130   SIGINT/SIGTERM/SIGHUP/SIGQUIT; the rig was stopped in order first
=================  ====  =============================================================
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path

__all__ = ["RunStatus", "ProcessRecord", "RunOutcome", "OUTCOME_FILE", "read_outcome"]

#: The outcome record's file name in the run folder.
OUTCOME_FILE = "outcome.json"


class RunStatus(str, Enum):
    """How a run ended (see the module docstring)."""

    OK = "ok"
    CRASHED = "crashed"
    STALLED = "stalled"
    LOG_INCOMPLETE = "log_incomplete"
    INTERRUPTED = "interrupted"

    @property
    def exit_code(self) -> int:
        """``hil run``'s exit status for this outcome."""
        return {RunStatus.OK: 0, RunStatus.INTERRUPTED: 130}.get(self, 1)


@dataclass(frozen=True)
class ProcessRecord:
    """One rig process as the orchestrator saw it.

    Attributes
    ----------
    pid
        Its process id.
    returncode
        Its exit status (``None``: it did not exit).
    exited_by_itself_at_s
        When it exited without being told to (s since START), ``None`` if it did not.
    final_returncode
        Status after the orchestrator stopped it (negative: killed by that signal).
    killed
        Whether it had to be sent SIGKILL.
    """

    pid: int | None
    returncode: int | None = None
    exited_by_itself_at_s: float | None = None
    final_returncode: int | None = None
    killed: bool = False


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: its status, one-line message, the processes, and what the orchestrator saw.

    Attributes
    ----------
    run_dir
        The run folder.
    status, message
        How it ended and the one line that says so.
    scenario_file, clock, bus, duration_s, n_steps
        What ran (the plan's figures; :attr:`plan` is the plan itself, in process only).
    wall_s
        Wall time from START to the end of supervision (s).
    processes
        Per process (``logger``, ``gateway``, ``plant``, ``ecu``, ``bus broker``): a :class:`ProcessRecord`.
    failsafe_seen
        Per node, the first fail-safe its heartbeat reported and when: ``{node: (reason, t_s)}``.
    crashed
        The process whose death ended the run, or ``None``.
    log_complete
        Whether the logger finished its file (it was not killed).
    probe_realtime
        The probe's real-time setup (policy, priority), ``{}`` without one.
    plan
        The :class:`hil.scenario.RunPlan` (not written to ``outcome.json``).
    """

    run_dir: Path
    status: RunStatus
    message: str
    scenario_file: str
    clock: str
    bus: str
    duration_s: float
    n_steps: int
    wall_s: float = 0.0
    processes: dict = field(default_factory=dict)
    failsafe_seen: dict = field(default_factory=dict)
    crashed: str | None = None
    log_complete: bool = True
    probe_realtime: dict = field(default_factory=dict)
    plan: object = field(default=None, repr=False, compare=False)

    @property
    def exit_code(self) -> int:
        return self.status.exit_code

    def to_dict(self) -> dict:
        """The JSON record (``outcome.json``)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("plan", "run_dir")}
        d["status"] = self.status.value
        d["failsafe_seen"] = {n: {"reason": r, "t_s": t} for n, (r, t) in self.failsafe_seen.items()}
        return d

    def write(self) -> Path:
        """Write ``outcome.json`` into the run folder (atomically); returns its path."""
        path = Path(self.run_dir) / OUTCOME_FILE
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
        return path

    @classmethod
    def from_dict(cls, data: dict, run_dir) -> "RunOutcome":
        procs = {n: ProcessRecord(**p) for n, p in (data.get("processes") or {}).items()}
        seen = {n: (v["reason"], v["t_s"]) for n, v in (data.get("failsafe_seen") or {}).items()}
        return cls(run_dir=Path(run_dir), status=RunStatus(data["status"]), message=data.get("message", ""),
                   scenario_file=data.get("scenario_file", ""), clock=data["clock"], bus=data.get("bus", ""),
                   duration_s=float(data["duration_s"]), n_steps=int(data["n_steps"]),
                   wall_s=float(data.get("wall_s", 0.0)), processes=procs, failsafe_seen=seen,
                   crashed=data.get("crashed"), log_complete=bool(data.get("log_complete", True)),
                   probe_realtime=dict(data.get("probe_realtime") or {}))


def read_outcome(run_dir) -> RunOutcome | None:
    """The run folder's ``outcome.json``, or ``None`` when it has none or it does not parse."""
    path = Path(run_dir) / OUTCOME_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return RunOutcome.from_dict(data, run_dir)
    except (OSError, ValueError, KeyError, TypeError):
        return None
