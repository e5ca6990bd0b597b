"""Steps 2 and 4 of a run (:mod:`hil.run.orchestrator`): the rig's processes started in order, and stopped in order.

:class:`Rig` holds what runs: the embedded broker (if the bus is embedded),
the logger, gateway, plant and ECU (:class:`~hil.run.children.Child`), and the
orchestrator's :class:`~hil.run.monitor.Monitor`.

Start (:meth:`Rig.start`): the run's secret (``HIL_BUS_KEY_FILE`` if the user
set one, else a new 0600 key file in the run folder, removed at the end),
inherited by every child through ``HIL_BUS_KEY_FILE``: the broker admits only
clients that prove they hold it, and ``RIG_CONTROL`` is MAC'd with keys derived
from it (:mod:`hil.can.auth`, :mod:`hil.can.secoc`); the broker (SCHED_FIFO :data:`PRIORITIES` with
``--rt``, pinned with ``--cpu broker=N``), the logger first (it records
everything and hands its timing address to the nodes), the gateway (on both
segments before the nodes send their first heartbeat), plant and ECU; every
``ready`` line awaited; then ``RIG_CONTROL`` START just after the ECU's slot.

Stop (:meth:`Rig.stop`): STOP on both segments, then :data:`STOP_ORDER`: ECU
and plant (they end on STOP by themselves), the gateway not before its
longest delay has passed (the frames it holds reach the log), the logger last
and given as long as it keeps making progress (CPU time, file size;
:meth:`~hil.run.children.Child.stop`), then the broker.
"""

from __future__ import annotations

import logging
import os
import secrets
import sys
import time
from pathlib import Path

from hil.can.enums import RigCommand
from hil.errors import BusError
from hil.run.children import Child, child_env, hil_argv, wait_ready
from hil.run.options import RunOptions

__all__ = ["Rig", "STOP_ORDER", "PRIORITIES", "NODES", "BROKER", "LIVE"]

log = logging.getLogger("hil.run")

#: Order in which the children are stopped (the logger last, so it records everything; then the live server).
STOP_ORDER = ("ecu", "plant", "gateway", "logger", "live")
#: SCHED_FIFO priorities with ``--rt``: gateway above the nodes (it is on every path), broker below.
PRIORITIES = {"gateway": 85, "plant": 80, "ecu": 80, "broker": 70}
#: The looping node processes, in start order.
NODES = ("gateway", "plant", "ecu")
#: The embedded bus broker's name in messages.
BROKER = "bus broker"
#: The live server's process name (``hil run --live``, :mod:`hil.run.live`).
LIVE = "live"


class Rig:
    """The processes of one run: broker, logger, gateway, plant, ECU, and the orchestrator's :class:`Monitor`."""

    def __init__(self, options: RunOptions, plan, kind: str, run_dir: Path, *, probe: bool) -> None:
        self.options, self.plan, self.kind, self.run_dir, self.probe = options, plan, kind, run_dir, probe
        self.children: dict[str, Child] = {}
        self.server = None
        self.monitor = None
        self.bus_lost = False
        self.specs: dict[str, str] = {}
        self.env = child_env()
        self.t_start: float | None = None
        self.secret: bytes | None = None
        self._own_key: Path | None = None

    @property
    def mcap(self) -> Path:
        return self.run_dir / "run.mcap"

    def _make_secret(self) -> None:
        """The run's secret: the user's ``HIL_BUS_KEY_FILE``, else a new key file only this run knows."""
        from hil.can.auth import KEY_FILE_ENV, load_secret, write_key_file

        if self.env.get(KEY_FILE_ENV):
            self.secret = load_secret(environ=self.env)
            return
        self._own_key = self.run_dir / ".bus.key"
        self._own_key.unlink(missing_ok=True)
        self.secret = write_key_file(self._own_key)
        self.env[KEY_FILE_ENV] = str(self._own_key)

    def _start_broker(self) -> None:
        from hil.can.embedded import EmbeddedBusServer

        self.server = EmbeddedBusServer(key=self.secret).start()
        print(f"hil run: {BROKER} pid {self.server.pid} at {self.server.address}", file=sys.stderr, flush=True)
        self.specs = {"ecu": f"embedded:vcan0@{self.server.address}", "plant": f"embedded:vcan1@{self.server.address}"}
        if self.options.rt:
            try:
                os.sched_setscheduler(self.server.pid, os.SCHED_FIFO, os.sched_param(PRIORITIES["broker"]))
            except (OSError, AttributeError) as exc:
                log.warning("hil run: broker stays SCHED_OTHER: %s", exc)
        if "broker" in self.options.cpus:
            try:
                os.sched_setaffinity(self.server.pid, {int(self.options.cpus["broker"])})
            except OSError as exc:
                log.warning("hil run: broker not pinned: %s", exc)

    def _spawn(self, name: str, argv: list) -> Child:
        self.children[name] = Child(name, hil_argv(*argv), log_path=self.run_dir / "logs" / f"{name}.log",
                                    env=self.env)
        return self.children[name]

    def _node_argv(self, node: str, run_id: int, timing_to: str) -> list:
        o, scenario = self.options, self.options.scenario_file
        argv = {"gateway": ["gateway", scenario, "--bus", self.specs["ecu"], "--bus-plant", self.specs["plant"]],
                "plant": ["plant", scenario, "--bus", self.specs["plant"]],
                "ecu": ["ecu", scenario, "--bus", self.specs["ecu"]]}[node]
        argv += ["--clock", self.plan.clock, "--run-id", run_id, "--duration", repr(self.plan.duration_s),
                 "--rt" if o.rt else "--no-rt", "--priority", PRIORITIES[node],
                 "--stats-out", self.run_dir / "nodes" / f"{node}.json"]
        if timing_to:
            argv += ["--timing-to", timing_to]
        if node in o.cpus:
            argv += ["--cpu", o.cpus[node]]
        return argv

    def start(self, abort) -> bool:
        """Step 2: every process up and START sent; False if ``abort()`` became true while starting.

        Raises
        ------
        RigProcessError
            A process did not come up (the run folder holds its log).
        """
        from hil.rt.hostprobe import HOST_PROBE_METADATA

        self._make_secret()
        if self.kind == "embedded":
            self._start_broker()
        else:
            self.specs = {"ecu": "socketcan:vcan0", "plant": "socketcan:vcan1"}
        logger = ["log", "--bus", f"ecu={self.specs['ecu']}", "--bus", f"plant={self.specs['plant']}",
                  "--out", self.mcap, "--scenario", self.options.scenario_file]
        if self.probe:
            logger += ["--metadata", f"{HOST_PROBE_METADATA}={self.run_dir / 'host_probe.json'}"]
        timeout = self.options.ready_timeout_s
        if self.options.live is not None:  # before the logger: it sends its feed from its first message on
            if not wait_ready([self._spawn(LIVE, ["live", "--listen", self.options.live])], timeout, abort=abort):
                return False
            info = self.children[LIVE].ready_info()
            logger += ["--live-to", info["feed"]]
            print(f"hil run: live: {info['ws']} (Foxglove: Open connection -> Foxglove WebSocket; layout "
                  "docs/foxglove/hil-layout.json)", file=sys.stderr, flush=True)
        if not wait_ready([self._spawn("logger", logger)], timeout, abort=abort):
            return False
        timing_to = self.children["logger"].ready_info().get("timing", "")
        run_id = secrets.randbits(32)
        for node in NODES:
            self._spawn(node, self._node_argv(node, run_id, timing_to))
            if node == "gateway" and not wait_ready([self.children[node]], timeout, abort=abort):
                return False  # the gateway is on both segments before the nodes send their first heartbeat
        if not wait_ready([self.children[n] for n in ("plant", "ecu")], timeout, abort=abort):
            return False
        self._open_monitor(run_id)  # first: the ready lines below are printed just before START goes out
        for c in self.children.values():
            print(f"hil run: {c.name} pid {c.pid} ready", file=sys.stderr, flush=True)
        return True

    def _open_monitor(self, run_id: int) -> None:
        from hil.can.bus import open_bus
        from hil.can.codec import load_dbc
        from hil.run.monitor import Monitor
        from hil.run.hygiene import ECU_PHASE

        from hil.can.auth import KEY_FILE_ENV

        key = self.env.get(KEY_FILE_ENV) if self.kind == "embedded" else None  # this process holds the key too
        buses = {seg: open_bus(f"{spec}?key={key}" if key else spec) for seg, spec in self.specs.items()}
        self.monitor = Monitor(buses, load_dbc(), run_id=run_id, secret=self.secret, n_steps=self.plan.n_steps)
        if self.plan.clock == "realtime":
            # START just after the ECU's slot: it reaches the plant before the plant's next slot and the
            # ECU before its own next one, so the ECU's run step n is the plant's step n + ECU_PHASE.
            _wait_phase(self.plan.dt_s, ECU_PHASE + 0.05)
        self.t_start = time.monotonic()
        self.monitor.t_start = self.t_start
        self.monitor.send_control(RigCommand.START)

    def _send_stop(self) -> None:
        if self.monitor is None or self.bus_lost:
            return
        try:
            for _ in range(2):
                self.monitor.send_control(RigCommand.STOP)
                self.monitor.poll(0.02)
        except BusError as exc:  # the bus may be gone; the children are still stopped
            self.bus_lost = True
            log.warning("hil run: %s", exc)

    def _drain_while(self, child: Child, seconds: float) -> None:
        """Keep reading the buses for up to ``seconds`` while ``child`` is running (it may be finishing)."""
        t_end = time.monotonic() + seconds
        while child.returncode is None and time.monotonic() < t_end:
            if self.monitor is None or self.bus_lost:
                time.sleep(0.02)
                continue
            try:
                self.monitor.poll(0.02)
            except BusError:
                self.bus_lost = True

    def stop(self) -> dict[str, int]:
        """Step 4: STOP, then the children in :data:`STOP_ORDER`, then the broker; the exit statuses."""
        info = {}
        t_stop = time.monotonic()
        drain_s = self.plan.gateway.max_delay_s + 0.05  # the gateway's held frames reach the far segment
        self._send_stop()
        for name in STOP_ORDER:
            c = self.children.get(name)
            if c is None:
                continue
            if name in ("ecu", "plant"):
                self._drain_while(c, 2.0)  # real-time nodes end on STOP by themselves
            elif name == "gateway":
                self._drain_while(c, max(0.0, t_stop + drain_s - time.monotonic()))
            if name == "logger":
                info[name] = c.stop(int_s=self.options.logger_max_s, while_busy_s=self.options.logger_idle_s,
                                    watch=self.mcap)
            else:
                info[name] = c.stop(int_s=5.0)
        if self.monitor is not None:
            self.monitor.close()
        if self.server is not None:
            self.server.stop()
        if self._own_key is not None:
            self._own_key.unlink(missing_ok=True)  # the secret dies with the run
        return info


def _wait_phase(period_s: float, phase: float) -> None:
    """Return when the host's period grid is at ``phase`` (fraction of a period) of a period."""
    p = round(period_s * 1e9)
    now = time.monotonic_ns()
    target = (now // p) * p + round(phase * p)
    if target <= now:
        target += p
    while time.monotonic_ns() < target:
        pass
