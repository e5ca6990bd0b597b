"""What ``hil run`` does: the rig's processes started, synchronised, supervised and stopped for one run.

:func:`run_scenario` in four steps, each a function of its own:

1. **plan** (:func:`plan_rig`): the scenario validated and planned once
   (``load_scenario`` + ``plan_run``: clock, duration, steps, delays), the bus
   chosen (``auto``: SocketCAN where ``vcan0``/``vcan1`` exist, else the
   embedded bus), the run folder ``<out>/<name>/`` prepared, the host probed
   (:func:`hil.rt.probe.probe_host`, ~1 s under the nodes' scheduling:
   ``host_probe.json``, later the MCAP's ``hil.host_probe`` record);
2. **start** (:meth:`hil.run.launch.Rig.start`): the embedded broker if needed (channels
   ``vcan0`` = ECU segment, ``vcan1`` = plant segment), then as separate OS
   processes (:class:`~hil.run.children.Child`, each in its own session, told
   to die with this process) the logger (first: it records everything and
   hands its timing address to the nodes), the gateway, the plant and the ECU;
   every ``ready`` line awaited (a timeout names the process); ``RIG_CONTROL``
   START on both segments, repeated every 100 ms as a level;
3. **supervise** (:func:`supervise`): progress from ``PATH_PROGRESS``,
   fail-safes from the heartbeats, exits of the children and of the broker;
   the run ends when the plant has run its steps (lockstep: every node),
   :attr:`~hil.run.options.RunOptions.failsafe_grace_s` after a fail-safe, a
   grace after a death (so the peers' reaction is logged), on
   SIGINT/SIGTERM/SIGHUP/SIGQUIT, or when the plant makes no progress;
4. **stop** (:meth:`hil.run.launch.Rig.stop`): STOP on both segments, then the children in
   :data:`STOP_ORDER` (the gateway not before its longest delay has passed,
   the logger last and given as long as it makes progress), then the broker.

The result is a :class:`~hil.run.outcome.RunOutcome` (an enum status, the
message, the processes), also written as ``outcome.json``. This module makes
no summary, metric or report: that is the logs floor's
(:func:`hil.logs.summary.summarize_run`), which ``hil run`` calls next.
"""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from hil.errors import BusError, ConfigError
from hil.rt.stop import STOP_SIGNALS, StopFlag
from hil.run.launch import BROKER, LIVE, NODES, PRIORITIES, STOP_ORDER, Rig
from hil.run.options import RunOptions, check_run_name, prepare_run_dir
from hil.run.outcome import ProcessRecord, RunOutcome, RunStatus

__all__ = ["RunOptions", "RunOutcome", "RunStatus", "Rig", "run_scenario", "plan_rig", "supervise", "STOP_ORDER",
           "PRIORITIES", "STOP_SIGNALS"]

log = logging.getLogger("hil.run")



@dataclass
class _Verdict:
    """How the supervision ended (the typed state the supervisor updates)."""

    status: RunStatus = RunStatus.OK
    message: str = ""
    crashed: str | None = None
    crash_t_s: float | None = None
    returncode: int | None = None

    def crash(self, name: str, t_s: float, code: int | None) -> None:
        if self.crashed is None:
            self.status, self.crashed, self.crash_t_s, self.returncode = RunStatus.CRASHED, name, t_s, code


class _StopSignals:
    """SIGINT, SIGTERM, SIGHUP and SIGQUIT set a flag (the rig is then stopped in order) for the ``with`` block.

    The handlers only set a :class:`~hil.rt.stop.StopFlag` (nothing that takes a lock or writes a stream,
    which a second signal inside the first handler could deadlock or break); the warning is logged by the
    first look at :attr:`flag` after the signal.
    """

    def __init__(self) -> None:
        self._stop = StopFlag()
        self._said = False
        self._old: dict = {}

    @property
    def flag(self) -> bool:
        """Whether a stop signal arrived (says which, once)."""
        if self._stop.is_set() and not self._said:
            self._said = True
            log.warning("hil run: %s; stopping the rig", signal.Signals(self._stop.signum).name)
        return self._stop.is_set()

    def __enter__(self) -> "_StopSignals":
        self._old = {s: signal.signal(s, self._stop.on_signal) for s in STOP_SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- 1. plan


def _resolve_bus(kind: str) -> str:
    from hil.can.bus import DEFAULT_CHANNELS, default_bus_kind, socketcan_available

    if kind == "auto":
        return default_bus_kind()
    if kind == "socketcan":
        missing = [ch for ch in DEFAULT_CHANNELS if not socketcan_available(ch)]
        if missing:
            raise ConfigError(f"--bus socketcan: {', '.join(missing)} not available (rig/vcan-up, or run in rig/vm)")
    return kind


def _probe_host(options: RunOptions, plan, run_dir: Path) -> dict:
    """The host timing probe under the nodes' scheduling, written to ``host_probe.json``; its real-time setup."""
    from hil.rt.hostprobe import probe_metadata
    from hil.rt.probe import probe_host
    from hil.rt.setup import configure_realtime
    from hil.run.hygiene import write_stats

    rt = configure_realtime(priority=PRIORITIES["plant"], lock_memory=False, freeze_gc=False) if options.rt else None
    try:
        report = probe_host(rate_hz=1000.0, duration_s=options.probe_s)
    finally:
        if rt is not None:
            rt.restore()
    write_stats(run_dir / "host_probe.json", probe_metadata(report))
    timeout = min(plan.plant.command_timeout_s, plan.ecu.input_timeout_s)
    if plan.clock == "realtime" and report.wake_latency.max_s > 0.5 * timeout:
        log.warning("hil run: the host stalled for %.0f ms during its timing probe, more than half the fail-safe "
                    "timeout (%.0f ms): a longer stall latches INPUT_TIMEOUT without a fault (docs/running.md)",
                    report.wake_latency.max_s * 1e3, timeout * 1e3)
    return rt.to_dict() if rt is not None else {}


def plan_rig(options: RunOptions):
    """Step 1: ``(plan, bus kind, run folder)``; the folder prepared (an earlier run's files removed).

    Raises
    ------
    ConfigError
        Invalid scenario, options or run name.
    """
    from hil.scenario import load_scenario, plan_run

    plan = plan_run(load_scenario(options.scenario_file), clock=options.clock, duration_s=options.duration_s)
    for w in plan.warnings:
        log.warning("hil run: %s", w)
    kind = _resolve_bus(options.bus)
    name = options.name or check_run_name(plan.scenario.name, "the scenario's name (the default --name)")
    return plan, kind, prepare_run_dir(Path(options.out_dir), name)


# --------------------------------------------------------------------------- 3. supervise


#: After a node's death, how much longer than its grace the run waits for a fail-safe to show on the bus [s]:
#: the dead node's last frames and the survivors' heartbeats can queue behind a loaded host for tenths of a
#: second (a CI run under a CPU hog stopped the rig 60 ms after the dead ECU's last command reached the plant,
#: before the plant's command timeout could latch).
CRASH_FAILSAFE_WAIT_S = 5.0
#: When the bus is lost, how long the run waits for the broker's process to have exited before it
#: blames the bus rather than the broker [s]: the broker's sockets close before its exit can be reaped
#: (a CI run under a CPU hog saw the lost bus first and named the bus).
BROKER_EXIT_WAIT_S = 2.0


def _ends_now(now: float, end_at: float | None, verdict: "_Verdict", rig: Rig) -> bool:
    """Whether the run ends at ``now``: ``end_at`` passed and, after a node's death, a fail-safe is seen (or waited for long enough)."""
    if end_at is None or now < end_at:
        return False
    waiting = (verdict.crashed in NODES and not rig.monitor.failsafe and not rig.bus_lost
               and now < end_at + CRASH_FAILSAFE_WAIT_S)
    return not waiting


def _crash_grace_s(options: RunOptions, plan) -> float:
    """After a death, long enough for the plant's fail-safe to latch and be logged.

    The last command still crossing the gateway (its longest fwd delay), then the plant's command timeout,
    then a margin for the heartbeat to reach the log.
    """
    return max(options.crash_grace_s, plan.gateway.fwd.bounds_s[1] + plan.plant.command_timeout_s + 0.25)


def _watch_processes(rig: Rig, verdict: _Verdict, t: float) -> bool:
    """Record exits since the last look; True if one of them is a death (a node that did not finish, the broker)."""
    died = False
    for c in rig.children.values():
        c.poll_lines()
        code = c.returncode
        if code is None or c.exit_t_s is not None:
            continue
        c.exit_t_s = t
        c.poll_lines()
        if c.name == LIVE:  # a viewer's server: the run and its log go on without it
            log.warning("hil run: the live server exited with status %s at t=%.1f s (%s); the run goes on",
                        code, t, c.stderr_tail() or "no message")
            continue
        if not (code == 0 and c.name in NODES and c.done):
            died = True
            if rig.server is not None and not rig.server.running:
                verdict.crash(BROKER, t, None)  # the root cause: the processes lost their bus
            verdict.crash(c.name, t, code)
    if rig.server is not None and not rig.server.running:
        verdict.crash(BROKER, t, None)
        died = True
    return died


def _poll_monitor(rig: Rig, verdict: _Verdict, t: float) -> bool:
    """Read the buses; True if the bus is lost (the run then ends at once)."""
    try:
        rig.monitor.poll(0.01)
        return False
    except BusError as exc:
        rig.bus_lost = True
        broker_dead = rig.server is not None and rig.server.exited_within(BROKER_EXIT_WAIT_S)
        verdict.crash(BROKER if broker_dead else "bus", t, None)
        if not broker_dead and verdict.crashed == "bus":
            verdict.message = str(exc)
        return True


def supervise(rig: Rig, options: RunOptions, stop: _StopSignals) -> _Verdict:
    """Step 3: run until done, a fail-safe (plus grace), a death (plus grace), the bus lost, or a stop signal."""
    from hil.run.progress import Progress

    plan, monitor, verdict = rig.plan, rig.monitor, _Verdict()
    progress = Progress(f"hil run {plan.scenario.name} ({plan.clock}, {rig.kind})") if options.progress else None
    finishers = NODES if plan.clock == "lockstep" else ("plant",)
    limit_s = plan.duration_s * (1.0 if plan.clock == "realtime" else 50.0) + plan.startup_s + 30.0
    end_at, last_shown = None, 0.0
    while True:
        if _poll_monitor(rig, verdict, time.monotonic() - rig.t_start):
            break
        # the clock read after the poll: draining a backlog of frames can take a second on a loaded host,
        # and a death seen after it must get its whole grace (CI under a hog ended a run 60 ms after the
        # dead ECU's last command, the grace counted from a clock read before the poll)
        now = time.monotonic()
        t = now - rig.t_start
        if _watch_processes(rig, verdict, t) and end_at is None:
            end_at = now + _crash_grace_s(options, plan)
        if stop.flag:
            verdict.status, verdict.message = RunStatus.INTERRUPTED, f"interrupted at t={t:.1f} s"
            break
        if verdict.crashed is None and all(rig.children[n].done for n in finishers):
            break  # the nodes stop by themselves after the run's steps and say "done"
        if monitor.failsafe and end_at is None:
            end_at = now + options.failsafe_grace_s
        if _ends_now(now, end_at, verdict, rig):
            break
        if t > limit_s or (monitor.step < 0 and t > plan.startup_s + 10.0 and verdict.crashed is None):
            verdict.status = RunStatus.STALLED
            verdict.message = f"the plant made no progress (step {monitor.step} of {plan.n_steps} after {t:.1f} s)"
            break
        if progress is not None and now - last_shown >= 0.25:
            progress(max(0, monitor.step) / max(1, plan.n_steps))
            last_shown = now
    if progress is not None and verdict.status == RunStatus.OK:
        progress(min(1.0, max(0, monitor.step + 1) / max(1, plan.n_steps)))
    _compose_message(rig, verdict)
    return verdict


def _compose_message(rig: Rig, verdict: _Verdict) -> None:
    """The run's one line: the death (and its last log line), the fail-safes, an interrupt or a stall."""
    fs = rig.monitor.failsafe_text() if rig.monitor is not None else ""
    if verdict.crashed == BROKER:
        verdict.message = f"the {BROKER} exited at t={verdict.crash_t_s:.1f} s" + (f"; {fs}" if fs else "")
    elif verdict.crashed == "bus":
        verdict.message = f"{verdict.message} at t={verdict.crash_t_s:.1f} s" + (f"; {fs}" if fs else "")
    elif verdict.crashed is not None:
        c = rig.children[verdict.crashed]
        why = c.stderr_tail()
        code = verdict.returncode
        verdict.message = (f"{c.name} exited with status {code} at t={verdict.crash_t_s:.1f} s"
                           + (f" ({why})" if why and code is not None and code > 0 else "") + (f"; {fs}" if fs else ""))
    elif verdict.status == RunStatus.OK and fs:
        verdict.message = f"run ended by a fail-safe: {fs}"
    elif verdict.status != RunStatus.OK and fs:
        verdict.message += f"; {fs}"


# --------------------------------------------------------------------------- the run


def _outcome(rig: Rig, verdict: _Verdict, stop_info: dict, probe_realtime: dict) -> RunOutcome:
    """The :class:`RunOutcome`: the logger killed turns an ``ok`` run into ``log_incomplete``."""
    procs = {n: ProcessRecord(pid=c.pid, returncode=c.proc.returncode,
                              exited_by_itself_at_s=c.exit_t_s, final_returncode=stop_info.get(n),
                              killed=c.killed) for n, c in rig.children.items()}
    logger = rig.children.get("logger")
    log_complete = logger is not None and not logger.killed and (logger.returncode or 0) >= 0
    status, message = verdict.status, verdict.message
    if logger is not None and not log_complete:
        why = (f"the logger did not finish its file within {rig.options.logger_max_s:g} s "
               f"({rig.options.logger_idle_s:g} s without progress) and was killed: the end of run.mcap is missing")
        message = f"{message}; {why}" if message else why
        if status == RunStatus.OK:
            status = RunStatus.LOG_INCOMPLETE
    wall = time.monotonic() - rig.t_start if rig.t_start is not None else 0.0
    plan = rig.plan
    return RunOutcome(run_dir=rig.run_dir, status=status, message=message, scenario_file=str(rig.options.scenario_file),
                      clock=plan.clock, bus=rig.kind, duration_s=plan.duration_s, n_steps=plan.n_steps, wall_s=wall,
                      processes=procs, failsafe_seen=dict(rig.monitor.failsafe) if rig.monitor else {},
                      crashed=verdict.crashed, log_complete=log_complete, probe_realtime=probe_realtime, plan=plan)


def run_scenario(options: RunOptions) -> RunOutcome:
    """Run one scenario on the rig (see the module docstring); never leaves a child process behind.

    Returns the :class:`RunOutcome`, also written as ``outcome.json`` in the run folder.

    Raises
    ------
    ConfigError
        Invalid scenario or options.
    RigProcessError
        A process did not come up (the run folder then holds its log).
    """
    plan, kind, run_dir = plan_rig(options)
    probe_rt = _probe_host(options, plan, run_dir) if options.probe_s > 0 else {}
    rig = Rig(options, plan, kind, run_dir, probe=options.probe_s > 0)
    with _StopSignals() as stop:
        verdict = _Verdict()
        try:
            if rig.start(abort=lambda: stop.flag):
                verdict = supervise(rig, options, stop)
            else:
                verdict = _Verdict(status=RunStatus.INTERRUPTED, message="interrupted while starting")
        finally:
            stop_info = rig.stop()
    outcome = _outcome(rig, verdict, stop_info, probe_rt)
    outcome.write()
    return outcome
