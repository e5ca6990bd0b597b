"""What ``hil run`` does: the rig's processes started, synchronised, supervised and stopped for one run.

Sequence (:func:`run_scenario`):

1. validate the scenario and plan the run (``load_scenario`` + ``plan_run``:
   clock, duration, steps, delays), choose the bus (``auto``: SocketCAN where ``vcan0``/``vcan1`` exist, else
   the embedded bus) and the run length;
2. probe the host (:func:`hil.rt.probe.probe_host`, ~1 s, under the nodes'
   scheduling): ``host_probe.json``, later ``summary.json`` and the MCAP's
   ``hil.host_probe`` record;
3. start the embedded broker if needed (one process, channels ``vcan0`` =
   ECU segment and ``vcan1`` = plant segment), then as separate OS processes
   (``python -m hil.cli.main ...``, each in its own session, told to die with
   this process): the logger (``hil log``, first, so it records everything
   and hands its timing address to the nodes), the gateway, the plant and the
   ECU; wait for every ``ready`` line (a timeout names the process);
4. send ``RIG_CONTROL`` START on both segments (the gateway does not forward
   it), repeated every 100 ms as a level; supervise: progress from
   ``PATH_PROGRESS``, fail-safes from the heartbeats, exits of the children;
5. end when the plant has run the scenario's steps (lockstep: when the nodes
   finished), a fail-safe latched (after :attr:`RunOptions.failsafe_grace_s`,
   so the log shows it), a process died, or on SIGINT/SIGTERM; send STOP
   (plant segment first), stop the children in order ECU, plant, gateway,
   logger last (SIGINT, then SIGTERM, then SIGKILL, with timeouts), stop the
   broker;
6. write ``summary.json`` (:mod:`hil.rig.summary`) and the plots and report
   (:mod:`hil.rig.run_report`).

The run folder ``<out>/<name>/``: ``run.mcap``, ``summary.json``,
``host_probe.json``, the report files, ``nodes/<node>.json`` (each node's exit
statistics) and ``logs/<process>.log`` (their stderr).
"""

from __future__ import annotations

import logging
import os
import secrets
import select
import shutil
import signal
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

from hil.can.enums import FailsafeReason, NodeState, RigCommand
from hil.errors import ConfigError, RigProcessError

__all__ = ["RunOptions", "RunResult", "Child", "run_scenario", "STOP_ORDER"]

log = logging.getLogger("hil.run")

#: Order in which the children are stopped (the logger last, so it records everything).
STOP_ORDER = ("ecu", "plant", "gateway", "logger")
#: SCHED_FIFO priorities with ``--rt``: gateway above the nodes (it is on every path), broker below.
PRIORITIES = {"gateway": 85, "plant": 80, "ecu": 80, "broker": 70}
_ROOT = str(Path(__file__).resolve().parents[2])


@dataclass(frozen=True)
class RunOptions:
    """How ``hil run`` runs a scenario.

    Attributes
    ----------
    scenario_file
        The scenario TOML.
    out_dir
        Parent of the run folder (``runs``).
    name
        Run folder name (default: the scenario's name).
    clock
        ``"realtime"`` or ``"lockstep"``; ``None``: the scenario's ``[rig].clock``.
    bus
        ``"auto"``, ``"embedded"`` or ``"socketcan"``.
    rt
        Real-time scheduling for the nodes, the broker and the probe.
    duration_s
        Run length (s); ``None``: ``[rig].duration_s``, else path / speed + settle.
    plots
        Write the PNG plots and the report.
    probe_s
        Length of the host timing probe (s); 0 skips it.
    cpus
        ``{process: CPU}`` to pin (``plant``, ``ecu``, ``gateway``; none by default).
    ready_timeout_s
        How long a process may take to print its ``ready`` line (s).
    failsafe_grace_s
        How long the run goes on after a fail-safe latched, so the log shows the fail-safe behaviour (s).
    crash_grace_s
        How long the run goes on after a process died, so the peers' reaction is logged (s).
    progress
        Show a progress display on stderr.
    """

    scenario_file: Path
    out_dir: Path = Path("runs")
    name: str | None = None
    clock: str | None = None
    bus: str = "auto"
    rt: bool = True
    duration_s: float | None = None
    plots: bool = True
    probe_s: float = 1.0
    cpus: dict = field(default_factory=dict)
    ready_timeout_s: float = 60.0
    failsafe_grace_s: float = 1.0
    crash_grace_s: float = 0.5
    progress: bool = True


@dataclass
class RunResult:
    """What a run produced: the folder, the summary, the exit status and its one-line message."""

    run_dir: Path
    summary: dict
    exit_code: int
    message: str


class Child:
    """One rig process: started in its own session, stderr to a log file, stdout read for status lines."""

    def __init__(self, name: str, argv: list[str], *, log_path: Path, env: dict) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log_path, "wb")
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._log,
                                         env=env, start_new_session=True)
        except OSError as exc:
            self._log.close()
            raise RigProcessError(f"cannot start {name}: {exc}") from exc
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._buf = b""
        self.lines: list[str] = []
        self.ready_line: str | None = None
        self.stop_requested = False
        self.exit_t_s: float | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll_lines(self) -> None:
        """Read what the child printed (never blocks)."""
        try:
            data = os.read(self.proc.stdout.fileno(), 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            return
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        for raw in lines:
            line = raw.decode("utf-8", "replace").strip()
            self.lines.append(line)
            if self.ready_line is None and line.split(" ", 1)[0] == "ready":
                self.ready_line = line

    @property
    def done(self) -> bool:
        """Whether the child printed its ``done`` line (a node that ran all its steps)."""
        return any(line.split(" ", 1)[0] == "done" for line in self.lines)

    def ready_info(self) -> dict:
        """``key=value`` words of the ready line."""
        words = (self.ready_line or "").split()[1:]
        return dict(w.split("=", 1) for w in words if "=" in w)

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def stderr_tail(self, n: int = 1) -> str:
        """The last ``n`` non-empty lines of its stderr log."""
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        lines = [ln for ln in text.splitlines() if ln.strip()]
        return " | ".join(lines[-n:])

    def stop(self, *, wait_first_s: float = 0.0, int_s: float = 5.0, term_s: float = 3.0) -> int:
        """Wait ``wait_first_s`` for a voluntary exit, then SIGINT, SIGTERM, SIGKILL; returns the status."""
        self.stop_requested = True
        for sig, timeout in ((None, wait_first_s), (signal.SIGINT, int_s), (signal.SIGTERM, term_s),
                             (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            if sig is not None:
                try:
                    os.kill(self.proc.pid, sig)
                except ProcessLookupError:
                    break
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                if sig is not None:
                    log.warning("hil run: %s did not stop on %s within %.0f s", self.name, sig.name, timeout)
        self.poll_lines()
        self.close()
        return self.proc.wait()

    def close(self) -> None:
        if not self._log.closed:
            self._log.close()
        if self.proc.stdout and not self.proc.stdout.closed and self.proc.poll() is not None:
            self.proc.stdout.close()


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = _ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    from hil.rig.process import PARENT_PID_ENV

    env[PARENT_PID_ENV] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _hil(*args) -> list[str]:
    return [sys.executable, "-m", "hil.cli.main", *[str(a) for a in args]]


def wait_ready(children: list[Child], timeout_s: float) -> None:
    """Block until every child printed its ``ready`` line.

    Raises
    ------
    RigProcessError
        A child exited first, or did not come up within ``timeout_s`` (the message names it).
    """
    t_end = time.monotonic() + timeout_s
    while True:
        pending = [c for c in children if c.ready_line is None]
        if not pending:
            return
        for c in pending:
            c.poll_lines()
            code = c.returncode
            if c.ready_line is None and code is not None:
                c.poll_lines()
                if c.ready_line is None:
                    why = c.stderr_tail() or "no message"
                    raise RigProcessError(f"{c.name} exited with status {code} before it was ready: {why} "
                                          f"(log: {c.log_path})")
        if time.monotonic() > t_end:
            names = ", ".join(c.name for c in pending)
            raise RigProcessError(f"{names} did not come up within {timeout_s:g} s "
                                  f"(no ready line; logs in {pending[0].log_path.parent})")
        fds = [c.proc.stdout.fileno() for c in pending if c.proc.stdout and not c.proc.stdout.closed]
        select.select(fds, [], [], 0.05)


def _probe(options: RunOptions) -> tuple:
    """The host timing probe under the nodes' scheduling; ``(report, realtime dict)``."""
    from hil.rt.probe import probe_host
    from hil.rt.setup import configure_realtime

    rt = None
    if options.rt:
        rt = configure_realtime(priority=PRIORITIES["plant"], lock_memory=False, freeze_gc=False)
    try:
        report = probe_host(rate_hz=1000.0, duration_s=options.probe_s)
    finally:
        if rt is not None:
            rt.restore()
    return report, (rt.to_dict() if rt is not None else {})


def _resolve_bus(kind: str) -> str:
    from hil.can.bus import DEFAULT_CHANNELS, default_bus_kind, socketcan_available

    if kind not in ("auto", "embedded", "socketcan"):
        raise ConfigError(f"--bus must be auto, embedded or socketcan, got {kind!r}")
    if kind == "auto":
        return default_bus_kind()
    if kind == "socketcan":
        missing = [ch for ch in DEFAULT_CHANNELS if not socketcan_available(ch)]
        if missing:
            raise ConfigError(f"--bus socketcan: {', '.join(missing)} not available (rig/vcan-up, or run in rig/vm)")
    return kind


def _prepare_run_dir(path: Path) -> None:
    """Create the run folder; remove what an earlier run of the same name left there."""
    path.mkdir(parents=True, exist_ok=True)
    for sub in ("nodes", "logs"):
        shutil.rmtree(path / sub, ignore_errors=True)
    for pattern in ("run.mcap", "summary.json", "host_probe.json", "report.*", "*.png"):
        for f in path.glob(pattern):
            f.unlink()


def _wait_phase(period_s: float, phase: float) -> None:
    """Return when the host's period grid is at ``phase`` (fraction of a period) of a period."""
    p = round(period_s * 1e9)
    now = time.monotonic_ns()
    target = (now // p) * p + round(phase * p)
    if target <= now:
        target += p
    while time.monotonic_ns() < target:
        pass


class _Monitor:
    """Reads the plant segment for progress and fail-safes; drains the ECU segment; sends RIG_CONTROL."""

    def __init__(self, buses: dict, db, *, run_id: int, scenario_id: int, n_steps: int) -> None:
        from hil.can.auth import load_secret
        from hil.can.codec import E2EEncoder
        from hil.can.secoc import SecOCSigner, control_key

        self.buses = buses
        self.db = db
        self.encoders = {seg: E2EEncoder(db, clip=True) for seg in buses}
        secret = load_secret()  # the nodes' keys (hil.cli.plant): one per segment
        self.signers = {seg: SecOCSigner(db, control_key(secret, run_id, segment=seg)) for seg in buses}
        self.run_id, self.scenario_id, self.n_steps = run_id, scenario_id, n_steps
        self.ids = {db.get_message_by_name(n).frame_id: db.get_message_by_name(n)
                    for n in ("PATH_PROGRESS", "PLANT_STATUS", "ECU_STATUS", "GATEWAY_STATUS")}
        self.step = -1
        self._step16 = None
        self.path_done_step: int | None = None
        self.state: dict[str, int] = {}
        self.failsafe: dict[str, tuple[str, float]] = {}  # node -> (reason, t since START)
        self.t_start: float | None = None
        self.command = RigCommand.IDLE
        self._next_control = 0.0

    def send_control(self, command: RigCommand, *, order=("plant", "ecu")) -> None:
        from hil.errors import BusError

        self.command = command
        for seg in order:
            frame = self.encoders[seg].encode("RIG_CONTROL", self.signers[seg].sign({"COMMAND": int(command)}))
            try:
                self.buses[seg].send(frame)
            except Exception as exc:  # noqa: BLE001 - the broker gone is reported by the caller
                raise BusError(f"hil run: cannot send RIG_CONTROL on the {seg} segment: {exc}") from exc
        self._next_control = time.monotonic() + 0.1

    def poll(self, timeout_s: float) -> None:
        """Take the frames waiting (up to ``timeout_s`` for the first), repeat RIG_CONTROL when due."""
        from hil.can.codec import decode_payload

        plant, ecu = self.buses["plant"], self.buses["ecu"]
        msg = plant.recv(timeout_s)
        for _ in range(20000):
            if msg is None:
                break
            m = self.ids.get(msg.arbitration_id)
            if m is not None and len(msg.data) == m.length:
                try:
                    self._handle(m.name, decode_payload(m, bytes(msg.data)))
                except Exception:  # noqa: BLE001 - a bad frame is counted by the nodes, not here
                    pass
            msg = plant.recv(0)
        for _ in range(20000):
            if ecu.recv(0) is None:
                break
        if self.command != RigCommand.IDLE and time.monotonic() >= self._next_control:
            self.send_control(self.command)

    def _handle(self, name: str, v: dict) -> None:
        now = time.monotonic()
        if name == "PATH_PROGRESS":
            s16 = int(v["STEP"])
            if self._step16 is None:
                self.step = s16
            else:
                self.step += (s16 - self._step16) % 65536
            self._step16 = s16
            if int(v["PATH_DONE"]) and self.path_done_step is None:
                self.path_done_step = self.step
            return
        node = {"PLANT_STATUS": "plant", "ECU_STATUS": "ecu", "GATEWAY_STATUS": "gateway"}[name]
        state = int(v["NODE_STATE"])
        self.state[node] = state
        if state == NodeState.FAILSAFE and node not in self.failsafe:
            t = now - self.t_start if self.t_start is not None else 0.0
            self.failsafe[node] = (FailsafeReason(int(v["FAILSAFE_REASON"])).name, t)

    def close(self) -> None:
        for bus in self.buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass


def run_scenario(options: RunOptions) -> RunResult:
    """Run one scenario on the rig (see the module docstring); never leaves a child process behind.

    Raises
    ------
    ConfigError
        Invalid scenario or options.
    RigProcessError
        A process did not come up (the run folder then holds its log).
    """
    from hil.rig.process import write_stats
    from hil.scenario import load_scenario, plan_run

    plan = plan_run(load_scenario(options.scenario_file), clock=options.clock, duration_s=options.duration_s)
    scenario, clock, duration, n_steps = plan.scenario, plan.clock, plan.duration_s, plan.n_steps
    for w in plan.warnings:
        log.warning("hil run: %s", w)
    path = plan.path
    kind = _resolve_bus(options.bus)
    for node, cpu in options.cpus.items():
        if node not in ("plant", "ecu", "gateway", "broker") or not 0 <= int(cpu) < (os.cpu_count() or 1):
            raise ConfigError(f"cannot pin {node} to CPU {cpu}")
    run_dir = Path(options.out_dir) / (options.name or scenario.name)
    _prepare_run_dir(run_dir)
    mcap = run_dir / "run.mcap"

    probe, probe_rt = (None, {})
    if options.probe_s > 0:
        probe, probe_rt = _probe(options)
        from hil.logs.hostprobe import probe_metadata

        write_stats(run_dir / "host_probe.json", probe_metadata(probe))
        timeout = min(plan.plant.command_timeout_s, plan.ecu.input_timeout_s)
        if clock == "realtime" and probe.wake_latency.max_s > 0.5 * timeout:
            log.warning("hil run: the host stalled for %.0f ms during its timing probe, more than half the fail-safe "
                        "timeout (%.0f ms): a longer stall latches INPUT_TIMEOUT without a fault (docs/running.md)",
                        probe.wake_latency.max_s * 1e3, timeout * 1e3)

    interrupted = {"flag": False}

    def on_signal(signum, frame) -> None:
        if not interrupted["flag"]:
            log.warning("hil run: interrupted; stopping the rig")
        interrupted["flag"] = True

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    children: dict[str, Child] = {}
    server = None
    monitor = None
    env = _child_env()
    outcome = {"status": "ok", "message": "", "crashed": None}
    t_start = None
    try:
        if kind == "embedded":
            from hil.can.embedded import EmbeddedBusServer

            server = EmbeddedBusServer().start()
            print(f"hil run: bus broker pid {server.pid} at {server.address}", file=sys.stderr, flush=True)
            specs = {"ecu": f"embedded:vcan0@{server.address}", "plant": f"embedded:vcan1@{server.address}"}
            if options.rt:
                try:
                    os.sched_setscheduler(server.pid, os.SCHED_FIFO, os.sched_param(PRIORITIES["broker"]))
                except (OSError, AttributeError) as exc:
                    log.warning("hil run: broker stays SCHED_OTHER: %s", exc)
            if "broker" in options.cpus:
                try:
                    os.sched_setaffinity(server.pid, {int(options.cpus["broker"])})
                except OSError as exc:
                    log.warning("hil run: broker not pinned: %s", exc)
        else:
            specs = {"ecu": "socketcan:vcan0", "plant": "socketcan:vcan1"}
        logger_argv = _hil("log", "--bus", f"ecu={specs['ecu']}", "--bus", f"plant={specs['plant']}",
                           "--out", mcap, "--scenario", options.scenario_file)
        if probe is not None:
            from hil.logs.hostprobe import HOST_PROBE_METADATA

            logger_argv += ["--metadata", f"{HOST_PROBE_METADATA}={run_dir / 'host_probe.json'}"]
        children["logger"] = Child("logger", logger_argv, log_path=run_dir / "logs" / "logger.log", env=env)
        wait_ready([children["logger"]], options.ready_timeout_s)
        timing_to = children["logger"].ready_info().get("timing", "")
        run_id = secrets.randbits(32)
        common = ["--clock", clock, "--run-id", run_id, "--duration", repr(duration), "--rt" if options.rt else "--no-rt"]
        if timing_to:
            common += ["--timing-to", timing_to]
        for node, argv in (
            ("gateway", ["gateway", options.scenario_file, "--bus", specs["ecu"], "--bus-plant", specs["plant"]]),
            ("plant", ["plant", options.scenario_file, "--bus", specs["plant"]]),
            ("ecu", ["ecu", options.scenario_file, "--bus", specs["ecu"]]),
        ):
            extra = ["--priority", PRIORITIES[node], "--stats-out", run_dir / "nodes" / f"{node}.json"]
            if node in options.cpus:
                extra += ["--cpu", options.cpus[node]]
            children[node] = Child(node, _hil(*argv, *common, *extra), log_path=run_dir / "logs" / f"{node}.log",
                                   env=env)
            if node == "gateway":  # on both segments before the nodes send their first heartbeat
                wait_ready([children[node]], options.ready_timeout_s)
        wait_ready([children[n] for n in ("plant", "ecu")], options.ready_timeout_s)
        for c in children.values():
            print(f"hil run: {c.name} pid {c.pid} ready", file=sys.stderr, flush=True)

        from hil.can.bus import open_bus
        from hil.can.codec import load_dbc

        monitor = _Monitor({seg: open_bus(spec) for seg, spec in specs.items()}, load_dbc(), run_id=run_id,
                           scenario_id=zlib.crc32(scenario.name.encode()) & 0xFFFF, n_steps=n_steps)
        if clock == "realtime":
            from hil.rig.process import ECU_PHASE

            # Send START just after the ECU's slot: it reaches the plant before the plant's next slot and
            # the ECU before its own next one, so the ECU's run step n is the plant's step n + ECU_PHASE.
            _wait_phase(scenario.dt_s, ECU_PHASE + 0.05)
        t_start = time.monotonic()
        monitor.t_start = t_start
        monitor.send_control(RigCommand.START)
        # After a death, wait long enough for the plant's fail-safe to latch and be logged: the last
        # command still crossing the gateway, then the command timeout.
        grace = max(options.crash_grace_s, plan.gateway.fwd.bounds_s[1] + plan.plant.command_timeout_s + 0.25)
        options = replace(options, crash_grace_s=grace)
        _supervise(monitor, children, options, clock=clock, n_steps=n_steps, dt_s=scenario.dt_s,
                   startup_s=plan.startup_s,
                   interrupted=interrupted, outcome=outcome, label=f"{scenario.name} ({clock}, {kind})")
    finally:
        drain_s = plan.gateway.max_delay_s + 0.05
        stop_info = _shutdown(monitor, children, server, drain_s=drain_s)
        for s, h in old_handlers.items():
            signal.signal(s, h)
    from hil.rig.summary import build_summary

    elapsed = time.monotonic() - t_start if t_start is not None else 0.0
    summary = build_summary(
        run_dir, plan=plan, bus=kind, probe=probe, probe_realtime=probe_rt, wall_s=elapsed,
        processes={n: {"pid": c.pid, "returncode": c.proc.returncode, "exited_by_itself_at_s": c.exit_t_s}
                   for n, c in children.items()},
        outcome=outcome, monitor_failsafe=monitor.failsafe if monitor else {}, stop_info=stop_info,
    )
    if options.plots:
        from hil.rig.run_report import write_run_report

        write_run_report(run_dir, summary, scenario=scenario, path=path)
    code = {"ok": 0, "interrupted": 130}.get(outcome["status"], 1)
    return RunResult(run_dir=run_dir, summary=summary, exit_code=code, message=outcome["message"])


def _supervise(monitor: _Monitor, children: dict, options: RunOptions, *, clock: str, n_steps: int, dt_s: float,
               startup_s: float, interrupted: dict, outcome: dict, label: str) -> None:
    """Run until done, a fail-safe (plus grace), a dead process (plus grace), or an interrupt."""
    from hil.cli.progress import Progress

    progress = Progress(f"hil run {label}") if options.progress else None
    nodes = ("gateway", "plant", "ecu")
    limit_s = (n_steps * dt_s * (1.0 if clock == "realtime" else 50.0)) + startup_s + 30.0
    end_at = None
    last_shown = 0.0
    while True:
        now = time.monotonic()
        t = now - monitor.t_start
        monitor.poll(0.01)
        for c in children.values():
            c.poll_lines()
            code = c.returncode
            if code is None or c.exit_t_s is not None:
                continue
            c.exit_t_s = t
            c.poll_lines()
            finished = code == 0 and c.name in nodes and c.done
            if not finished and outcome["crashed"] is None:
                outcome["crashed"] = c.name
                outcome["status"] = "crashed"
                outcome["crash_t_s"] = t
                outcome["returncode"] = code
                end_at = now + options.crash_grace_s
        if interrupted["flag"]:
            outcome.update(status="interrupted", message=f"interrupted at t={t:.1f} s")
            break
        # the nodes stop by themselves after the run's steps and say "done" (lockstep: the gateway too)
        if outcome["crashed"] is None and all(children[n].done for n in (nodes if clock == "lockstep" else ("plant",))):
            break
        if monitor.failsafe and end_at is None:
            end_at = now + options.failsafe_grace_s
        if end_at is not None and now >= end_at:
            break
        if t > limit_s or (monitor.step < 0 and t > startup_s + 10.0 and outcome["crashed"] is None):
            outcome.update(status="stalled", message=f"the plant made no progress (step {monitor.step} of {n_steps} "
                                                     f"after {t:.1f} s)")
            break
        if progress is not None and now - last_shown >= 0.25:
            progress(max(0, monitor.step) / max(1, n_steps))
            last_shown = now
    if progress is not None and outcome["status"] == "ok":
        progress(min(1.0, max(0, monitor.step + 1) / max(1, n_steps)))
    fs = "; ".join(f"{n} entered fail-safe {r} at t={ft:.1f} s" for n, (r, ft) in monitor.failsafe.items())
    if outcome["crashed"] is not None:
        c = children[outcome["crashed"]]
        why = c.stderr_tail()
        outcome["message"] = (f"{c.name} exited with status {outcome['returncode']} at t={outcome['crash_t_s']:.1f} s"
                              + (f" ({why})" if why and outcome["returncode"] > 0 else "") + (f"; {fs}" if fs else ""))
    elif outcome["status"] == "ok" and fs:
        outcome["message"] = f"run ended by a fail-safe: {fs}"
    elif outcome["status"] != "ok" and fs:
        outcome["message"] += f"; {fs}"
    outcome["failsafe"] = fs


def _shutdown(monitor: _Monitor | None, children: dict, server, *, drain_s: float = 0.0) -> dict:
    """STOP on both segments, then the children in :data:`STOP_ORDER`, then the broker; returns exit statuses.

    The gateway is stopped no earlier than ``drain_s`` (its longest delay plus a margin) after STOP, so the
    frames it still holds reach the far segment (and the log) first.
    """
    info = {}
    t_stop = time.monotonic()
    if monitor is not None:
        try:
            for _ in range(2):
                monitor.send_control(RigCommand.STOP)
                monitor.poll(0.02)
        except Exception as exc:  # noqa: BLE001 - the bus may be gone; the children are still stopped
            log.warning("hil run: %s", exc)
    for name in STOP_ORDER:
        c = children.get(name)
        if c is None:
            continue
        voluntary = 2.0 if name in ("ecu", "plant") else 0.0  # real-time nodes end on STOP by themselves
        if name == "gateway":
            voluntary = max(0.0, t_stop + drain_s - time.monotonic())
        if monitor is not None:
            t_end = time.monotonic() + voluntary
            while c.returncode is None and time.monotonic() < t_end:
                monitor.poll(0.02)  # keep draining our buses while the nodes finish
            voluntary = 0.0
        info[name] = c.stop(wait_first_s=voluntary, int_s=10.0 if name == "logger" else 5.0)
    if monitor is not None:
        monitor.close()
    if server is not None:
        server.stop()
    return info
