"""The SocketCAN tier: the rig on real ``vcan0``/``vcan1`` with kernel timestamps, and can-utils interop.

Every test here is marked ``socketcan``. On this project's machines (no CAN in the kernel) the
tier runs inside the throwaway VM: ``tests/test_vm_tier.py`` boots ``rig/vm`` once and runs::

    rig/vm -- python3 -m pytest -m socketcan -p no:cacheprovider tests/test_socketcan_tier.py

On a Linux host with ``rig/vcan-up`` done it runs as it is (``tests/conftest.py`` skips it only
where there is no SocketCAN, never inside the VM).

The guest emulates its CPU (TCG): Python runs ~18x slower and every process spends 20-40 s
importing numpy/scipy/cantools, so the tier starts few processes: two ``hil run`` invocations
(lockstep, and real time at a reduced rate derived in the guest), each with its logger, gateway, plant and ECU
processes, called in this pytest process (the orchestrator is ``hil.cli.main.main``, the real
CLI); everything else drives the node objects in-process over SocketCAN, and can-utils'
``candump``/``canplayer``/``cansend`` are C programs. docs/socketcan.md has the measured
timings.

Claims (one per test):

* python-can's socketcan ``msg.timestamp`` is the kernel's receive stamp, taken when the frame
  crossed the bus, not when Python read it, and the MCAP keeps it bit for bit;
* frames ``cansend`` puts on the plant's segment with a stale counter or a bad CRC are rejected
  and counted by the plant (three in a row latch its fail-safe);
* lockstep over SocketCAN in the VM gives the same ``e_y`` trace, bit for bit, as the offline
  simulation with the DBC quantizers and as lockstep on the embedded bus;
* a real-time run completes at a rate the emulated CPU sustains, derived from a step cost measured
  in the same guest session (every step, no fail-safe, no frame lost);
* the gateway process delays frames between the segments by the configured constant delay,
  measured from kernel stamps: never early, and late by less than one period for most frames;
* ``candump -L`` of a rig run decodes with ``hil decode`` to exactly the MCAP's values, with the
  same kernel stamps to the microsecond;
* ``canplayer`` replaying ``hil export --to candump`` files drives a fresh plant and ECU to the
  recorded ``e_y`` and steering traces exactly.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil.can.bus import open_bus
from hil.can.codec import E2EEncoder, load_dbc
from hil.can.enums import FailsafeReason, NodeState
from hil.rig import EcuNode, PlantNode
from hil.rig.lockstep import dbc_quantizer
from hil.scenario import load_scenario
from hil.scenario import plan_run
from hil.sim.scenario_run import run_spec

from conftest import assert_hil_check_agrees_with_summary

pytestmark = pytest.mark.socketcan

#: Environment variable naming a JSON file with the embedded-bus lockstep trace of
#: :data:`LOCKSTEP_TOML` (written on the host by tests/test_vm_tier.py); without it the tier
#: runs the embedded-bus lockstep itself.
EMBEDDED_REFERENCE_ENV = "HIL_SOCKETCAN_EMBEDDED_REFERENCE"

#: Lockstep scenario: PID at 100 Hz (1.5 s = 150 steps) with a delay in each direction (2 and 1
#: steps), so both delay lines and the RIG_SYNC ordering are exercised. The modified CDOB needs
#: >= ~640 Hz for its Q-filter (cut-off 1000 rad/s below half the Nyquist frequency), which in
#: lockstep costs steps, not rate; PID keeps the run short. stall_timeout_s is a wall-clock
#: deadlock guard, far above the emulated guest's pauses (seconds under host load).
LOCKSTEP_TOML = """\
name = "socketcan_lockstep"
description = "SocketCAN tier: short lane change, PID at 100 Hz, 20 ms fwd / 10 ms back delay, lockstep"
settle_s = 0.0

[path]
name = "short_lane_change"
waypoints = [[0, 0], [8, 0], [22, 1.5], [32, 1.5]]

[vehicle]
speed_mps = 10.0

[controller]
name = "pid"
rate_hz = 100.0

[delay]
fwd_s = 0.02
back_s = 0.01

[rig]
clock = "lockstep"
duration_s = 1.5
stall_timeout_s = 60.0
"""

#: Real-time scenario at a rate the emulated CPU sustains. Measured in the guest (per-process CPU
#: from /proc, docs/socketcan.md): the logger, gateway, plant, ECU and this orchestrator together
#: need ~0.4 emulated CPUs idle plus a cost per step that grew with the rig (ACTUATOR_STATE,
#: TRACKING_AUX, authenticated RIG_CONTROL); 25 Hz saturated the guest's two CPUs, 10 Hz now falls
#: behind step by step, 5 Hz keeps up on a host that leaves qemu its two cores, and under a CPU hog on the host the guest runs several
#: times slower. So the period is not fixed: :func:`realtime_run` measures the step cost in the same
#: guest session (:func:`step_cost_s`) and starts from the shortest of :data:`REALTIME_PERIODS_S` that
#: it allows. At these rates the rig's controllers (designed for 1 kHz) are unstable at 10 m/s; the
#: Smith predictor, whose known delay is the gateway's round trip, at 1 m per step with 0.2 s each way
#: stays bounded at each period of the ladder (offline max |e_y| 0.35-0.40 m with the DBC's
#: quantization, a small limit cycle at 0.2 s; between 0.25 and 0.6 s it diverges). The timeouts follow docs/rig.md's rule (delay spread + one period) plus the guest's
#: pauses: 5 periods (1 s at 5 Hz) covers the 0.2-0.8 s stalls measured in the VM under host load;
#: the start-up allows at least 5 s for a freshly started process paging its code in over 9p.
REALTIME_PERIODS_S = (0.2, 0.8, 1.6, 3.2)
#: Steps of a real-time run (30 at 5 Hz: 6 s, 30 m of the 32 m path).
REALTIME_STEPS = 30


def realtime_toml(period_s: float) -> str:
    """The tier's real-time scenario at one period of :data:`REALTIME_PERIODS_S` [s]."""
    timeout_s, startup_s = 5 * period_s, max(5.0, 5 * period_s)
    return f"""\
name = "socketcan_realtime"
description = "SocketCAN tier: short lane change at 1 m per step, Smith predictor every {period_s:g} s, 0.2 s delay each way, real time"
settle_s = 0.0

[path]
name = "short_lane_change"
waypoints = [[0, 0], [8, 0], [22, 1.5], [32, 1.5]]

[vehicle]
speed_mps = {round(1.0 / period_s, 9)!r}

[controller]
name = "smith"
rate_hz = {round(1.0 / period_s, 9)!r}

[delay]
fwd_s = 0.2
back_s = 0.2

[rig]
clock = "realtime"
duration_s = {round(REALTIME_STEPS * period_s, 9)!r}

[plant]
command_timeout_s = {timeout_s!r}
startup_timeout_s = {startup_s!r}

[ecu]
input_timeout_s = {timeout_s!r}
startup_timeout_s = {startup_s!r}
"""


#: Rig processes need 30-110 s to start in the guest (imports under emulation; measured), far
#: beyond hil run's 60 s default; the outer rig/vm --timeout bounds the whole tier anyway.
READY_TIMEOUT_S = 600.0
#: Float64 epoch seconds resolve 2**-22 s = 0.24 us today; two stamps and the MCAP's integer
#: nanoseconds stay below 1 us.
STAMP_RESOLUTION_S = 1e-6

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- helpers


def write_scenarios(folder: Path) -> dict[str, Path]:
    """Write the tier's lockstep scenario into ``folder``; ``{"lockstep": path}`` (the real-time one is
    written per attempt by :func:`realtime_run`, at the period it runs at)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for kind, text in (("lockstep", LOCKSTEP_TOML),):
        out[kind] = folder / f"socketcan_{kind}.toml"
        out[kind].write_text(text, encoding="utf-8")
    return out


def scenario_digest(text: str = LOCKSTEP_TOML) -> str:
    """SHA-256 of a scenario text (ties a reference trace to the scenario it was made from)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def hil(*argv) -> int:
    """Run a ``hil`` command in this process (the CLI's ``main``); returns its exit status."""
    from hil.cli.main import main

    return main([str(a) for a in argv])


def hil_run(scenario: Path, out: Path, *, bus: str, extra: tuple = ()) -> tuple[int, Path, float]:
    """``hil run`` of a scenario: ``(exit status, run folder, wall seconds)``.

    No host probe, plots or progress (they cost minutes under emulation and are not what the
    tier checks); ``--no-rt``: SCHED_FIFO processes busy-waiting before their deadlines on the
    guest's two emulated CPUs starve the logger and each other.
    """
    t0 = time.monotonic()
    code = hil("run", scenario, "--bus", bus, "--out", out, "--no-plots", "--probe-s", "0", "--no-progress",
               "--no-rt", "--ready-timeout", READY_TIMEOUT_S, *extra)
    name = load_scenario(scenario).name
    wall = time.monotonic() - t0
    if (out / name / "summary.json").exists():
        assert_hil_check_agrees_with_summary(out / name)  # every run of the suite: one definition of each metric
    return code, out / name, wall


def tracking_trace(mcap: Path) -> tuple[list[int], list[float]]:
    """``(STEP, E_Y)`` of every ``TRACKING_STATE`` the plant sent, as logged on its segment."""
    from hil.mcaplog.reader import read_run

    with read_run(mcap) as log:
        rows = [(int(d.signals["STEP"]), float(d.signals["E_Y"])) for d in log.decoded("plant", "TRACKING_STATE",
                                                                                         order="file")]
    return [s for s, _ in rows], [e for _, e in rows]


def steering_trace(mcap: Path) -> tuple[list[int], list[float]]:
    """``(STEP, DELTA_F)`` of every ``STEERING_CMD`` the ECU sent, as logged on its segment."""
    from hil.mcaplog.reader import read_run

    with read_run(mcap) as log:
        rows = [(int(d.signals["STEP"]), float(d.signals["DELTA_F"])) for d in log.decoded("ecu", "STEERING_CMD",
                                                                                           order="file")]
    return [s for s, _ in rows], [u for _, u in rows]


def lockstep_reference(scenario: Path, out: Path, *, bus: str) -> dict:
    """Run the lockstep scenario with ``hil run --bus BUS`` and return its ``e_y`` trace as a JSON-ready dict."""
    code, run_dir, wall = hil_run(scenario, out, bus=bus)
    assert code == 0, f"hil run --bus {bus} (lockstep) exited {code}; logs in {run_dir / 'logs'}"
    steps, e_y = tracking_trace(run_dir / "run.mcap")
    return {"scenario_sha256": scenario_digest(scenario.read_text(encoding="utf-8")), "bus": bus,
            "host": socket.gethostname(), "hil_vm": os.environ.get("HIL_VM", ""), "wall_s": wall,
            "steps": steps, "e_y_m": e_y}


def _socketcan(channel: str, *, rcvbuf: int | None = None) -> can.BusABC:
    bus = open_bus(f"socketcan:{channel}")
    if rcvbuf is not None:
        # Root in the guest: force a receive buffer beyond net.core.rmem_max, so a node that falls
        # behind a replay queues its frames instead of the kernel dropping them.
        bus.socket.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), rcvbuf)
    return bus


def _recv_until(bus: can.BusABC, frame_id: int, sink, *, timeout_s: float = 10.0) -> None:
    """Hand every received frame to ``sink`` up to and including the first with ``frame_id``."""
    t_end = time.monotonic() + timeout_s
    while True:
        msg = bus.recv(max(0.0, t_end - time.monotonic()))
        assert msg is not None, f"no frame 0x{frame_id:03X} within {timeout_s} s"
        sink(msg)
        if msg.arbitration_id == frame_id:
            return


class Candump:
    """``candump -L`` of the given interfaces into a file, as a context manager.

    Line-buffered (``stdbuf -oL``) so the start can be confirmed: a marker frame with an ID the
    DBC lacks (the rig's decoders count it as unknown and leave it out) is sent on every interface
    and awaited in the file before the block runs, and an end marker after it, so every frame the
    block caused is in the file. SIGINT at the end lets candump exit cleanly.
    """

    MARKER_ID = 0x7A5
    #: Receive buffer of candump's sockets (``-r``; SO_RCVBUFFORCE as root, as in the guest), like the
    #: nodes' sockets in these tests: with the default (~200 kB, a few hundred frames) candump, which
    #: is not real-time, lost 86 of 150 replayed TRACKING_STATE frames mid-run under a host CPU hog
    #: while the nodes, with 4 MiB, lost none.
    RCVBUF_BYTES = 1 << 22

    def __init__(self, path: Path, interfaces=("vcan0", "vcan1")) -> None:
        self.path = Path(path)
        self.interfaces = tuple(interfaces)

    def __enter__(self) -> "Candump":
        self._fh = open(self.path, "w", encoding="ascii")
        argv = ["candump", "-L", "-r", str(self.RCVBUF_BYTES), *self.interfaces]
        if shutil.which("stdbuf"):
            argv = ["stdbuf", "-oL", *argv]
        self.proc = subprocess.Popen(argv, stdout=self._fh, stderr=subprocess.PIPE)
        t_end = time.monotonic() + 30.0
        pending = set(self.interfaces)
        while pending:
            assert self.proc.poll() is None, f"candump exited: {self.proc.stderr.read().decode()}"
            assert time.monotonic() < t_end, f"candump did not log its start markers on {sorted(pending)}"
            for ifc in pending:
                subprocess.run(["cansend", ifc, f"{self.MARKER_ID:03X}#00"], check=True)
            time.sleep(0.2)
            text = self.path.read_text(encoding="ascii")
            pending = {ifc for ifc in pending if f" {ifc} {self.MARKER_ID:03X}#" not in text}
        return self

    def __exit__(self, *exc) -> None:
        # An end marker on every interface, awaited in the file, before SIGINT: candump reads each
        # interface's frames in order, so once it wrote the marker it wrote every frame before it.
        # (Under a CPU hog on the host, candump stopped at once missed the last 8 of 150 replayed
        # frames, still queued in its sockets.)
        t_end = time.monotonic() + 30.0
        pending = set(self.interfaces) if self.proc.poll() is None else set()
        for ifc in pending:
            subprocess.run(["cansend", ifc, f"{self.MARKER_ID:03X}#01"], check=False)
        while pending and time.monotonic() < t_end and self.proc.poll() is None:
            time.sleep(0.1)
            text = self.path.read_text(encoding="ascii")
            pending = {ifc for ifc in pending if f" {ifc} {self.MARKER_ID:03X}#01" not in text}
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._fh.close()


def _decode_csv(log: Path, out: Path) -> dict[str, list[list[str]]]:
    """``hil decode LOG`` to CSV, rows per segment in receive order (header row under key ``""``)."""
    assert hil("decode", log, "--out", out) == 0
    with open(out, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    by_segment: dict[str, list[list[str]]] = {"": [rows[0]]}
    for row in rows[1:]:
        by_segment.setdefault(row[1], []).append(row)
    return by_segment


#: A freeze probe's loop: sleep 10 ms at SCHED_FIFO 99 and keep the longest oversleep [s] (pure Python,
#: no imports beyond the standard library, so it starts in a second under emulation).
_FREEZE_PROBE = """
import json, os, signal, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
except (OSError, AttributeError):
    pass
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
worst, late, n = 0.0, [], 0
print("ready", flush=True)
while not stop:
    t = time.monotonic()
    time.sleep(0.01)
    over = time.monotonic() - t - 0.01
    n += 1
    worst = max(worst, over)
    if over > 0.05:
        late.append(round(over, 3))
json.dump({"cycles": n, "oversleep_max_s": worst, "oversleeps_over_50ms_s": late[:50]}, open(sys.argv[1], "w"))
"""


class FreezeProbe:
    """Measures, during a block, how long the guest as a whole stood still (context manager).

    A loop at SCHED_FIFO 99 sleeping 10 ms wakes within a few ms however busy the rig keeps the
    guest's CPUs (it preempts every node); an oversleep of tenths of seconds means the whole VM
    did not run -- the host did not give qemu its CPUs -- which no rig could ride out. The rig's
    real-time checks hold for a run the host did not freeze; :func:`realtime_run` repeats a frozen
    run and the checks print what the probe saw.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.result: dict = {}

    def __enter__(self) -> "FreezeProbe":
        self.proc = subprocess.Popen([sys.executable, "-c", _FREEZE_PROBE, str(self.path)], stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "ready"
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(30)
        self.result = json.loads(self.path.read_text()) if self.path.exists() else {}


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("socketcan")


@pytest.fixture(scope="module")
def scenarios(work) -> dict[str, Path]:
    return write_scenarios(work / "scenarios")


@pytest.fixture(scope="module")
def db():
    return load_dbc()


@pytest.fixture(scope="module")
def lockstep_run(work, scenarios) -> dict:
    """``hil run --bus socketcan --clock lockstep`` with ``candump -L vcan0 vcan1`` running alongside."""
    dump = work / "lockstep.candump.log"
    with Candump(dump):
        code, run_dir, wall = hil_run(scenarios["lockstep"], work / "runs", bus="socketcan")
    print(f"\nhil run lockstep over SocketCAN: {wall:.1f} s wall, exit {code}")
    return {"code": code, "run_dir": run_dir, "mcap": run_dir / "run.mcap", "candump": dump, "wall_s": wall}


#: The guest may not stand still longer than half a period during the real-time run (the lateness
#: the checks allow, docs/socketcan.md); a run the host froze longer is repeated at the same period.
FREEZE_LIMIT_PERIODS = 0.5
#: Real-time attempts in all: the first at the period the probe allows, each run that did not keep
#: up repeated one period longer (a frozen one at the same period).
REALTIME_ATTEMPTS = 4
#: Steps of the in-process probe (after as many again to warm up).
PROBE_STEPS = 20
#: A real-time period must be at least this many times the probe's in-process step cost. The rig
#: runs the same objects in five processes on two emulated CPUs, with the logger and the
#: orchestrator's monitor decoding every frame again and ~0.4 CPUs spent idle (docs/socketcan.md);
#: measured in the guest with a CPU hog on the host: a probe of 5.8 ms went with a 0.2 s run that
#: kept up (median period 189 ms, lateness p50 30 ms). A factor too small costs one more attempt.
STEP_COST_FACTOR = 25.0


def step_cost_s(scenario: Path) -> float:
    """Wall time of one step of the rig's node objects (plant, ECU, gateway), in this process, now [s].

    :func:`hil.rig.lockstep.run_lockstep` of the real-time scenario for :data:`PROBE_STEPS` steps
    (encoded frames both ways, as the processes exchange them), after a warm-up of as many: what the
    guest's CPU gives the rig in this session, however busy the host keeps qemu.
    """
    from hil.rig.lockstep import run_lockstep

    plan = plan_run(load_scenario(scenario), clock="lockstep")
    run_lockstep(plan, n_steps=PROBE_STEPS)
    r = run_lockstep(plan, n_steps=PROBE_STEPS)
    return r.wall_s / r.n_steps


def first_period_index(cost_s: float) -> int:
    """Index of the shortest period of :data:`REALTIME_PERIODS_S` at least STEP_COST_FACTOR step costs long."""
    fits = [i for i, p in enumerate(REALTIME_PERIODS_S) if p >= STEP_COST_FACTOR * cost_s]
    return fits[0] if fits else len(REALTIME_PERIODS_S) - 1


def plant_lateness(mcap: Path, dt_s: float) -> np.ndarray:
    """Each plant step's lateness beyond the least late one [s], from its TRACKING_STATE stamps (see the test)."""
    from hil.mcaplog.reader import read_run

    with read_run(mcap) as log:
        t = np.array([d.timestamp for d in log.decoded("plant", "TRACKING_STATE", order="file")])
    r_k = t - dt_s * np.arange(t.size)
    return r_k - r_k.min() if t.size else r_k


def _kept_up(code: int, run_dir: Path, dt_s: float) -> bool:
    # the test's own criterion (all steps, no fail-safe, median lateness below half a period)
    f = run_dir / "summary.json"
    if code != 0 or not f.exists():
        return False
    s = json.loads(f.read_text())
    if s.get("status") != "ok" or s.get("failsafe_events") or s.get("steps_logged") != s.get("n_steps"):
        return False
    late = plant_lateness(run_dir / "run.mcap", dt_s)
    return late.size > 0 and float(np.median(late)) < 0.5 * dt_s


@pytest.fixture(scope="module")
def realtime_run(work) -> dict:
    """``hil run --bus socketcan`` in real time, at a period derived in this session, with candump and a freeze probe.

    This shared host lends qemu its cores unevenly (docs/socketcan.md): the same guest kept 5 Hz in
    one session and fell behind in the next, and under a CPU hog on the host it runs several times
    slower. So the period comes from what the guest gives now: :func:`step_cost_s` measures the node
    objects' step right before, and the run starts at the shortest period of
    :data:`REALTIME_PERIODS_S` that is STEP_COST_FACTOR such steps long. A run that did not keep up by
    the test's own criterion is repeated one period longer, one the host froze (probe: the guest stood
    still for more than half a period) at the same period, REALTIME_ATTEMPTS in all; every attempt is
    printed, and the tests judge the last, so a rig that keeps up at no period still fails.
    """
    folder = work / "realtime"
    folder.mkdir(exist_ok=True)
    probe_scenario = folder / "probe.toml"
    probe_scenario.write_text(realtime_toml(REALTIME_PERIODS_S[0]), encoding="utf-8")
    cost = step_cost_s(probe_scenario)
    index = first_period_index(cost)
    print(f"\nstep cost of the node objects in the guest now: {1e3 * cost:.1f} ms; the real-time run starts at "
          f"{REALTIME_PERIODS_S[index]:g} s per step (>= {STEP_COST_FACTOR:g} step costs)")
    attempts = []
    for attempt in range(REALTIME_ATTEMPTS):
        period = REALTIME_PERIODS_S[index]
        scenario = folder / f"socketcan_realtime_{attempt}.toml"
        scenario.write_text(realtime_toml(period), encoding="utf-8")
        dump = work / f"realtime.candump{attempt}.log"
        with Candump(dump), FreezeProbe(work / f"freeze{attempt}.json") as probe:
            code, run_dir, wall = hil_run(scenario, work / f"runs{attempt}", bus="socketcan")
        froze = probe.result.get("oversleep_max_s", 0.0)
        kept_up = _kept_up(code, run_dir, period)
        attempts.append({"period_s": period, "froze_s": round(froze, 3), "kept_up": kept_up})
        print(f"hil run real time ({period:g} s per step) over SocketCAN, attempt {attempt + 1}: {wall:.1f} s wall, "
              f"exit {code}, kept up: {kept_up}; the guest stood still for up to {froze:.3f} s "
              f"(freeze probe: {probe.result})")
        if froze > FREEZE_LIMIT_PERIODS * period:
            continue
        if kept_up:
            break
        index = min(index + 1, len(REALTIME_PERIODS_S) - 1)
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    return {"code": code, "run_dir": run_dir, "mcap": run_dir / "run.mcap", "candump": dump, "wall_s": wall,
            "summary": summary, "scenario": scenario, "step_cost_s": cost, "attempts": attempts}


# --------------------------------------------------------------------------- node objects in-process


def test_node_objects_exchange_frames_over_socketcan_with_kernel_receive_stamps_in_the_log(scenarios, db, work):
    # Plant and ECU objects step in lockstep on vcan1 through two python-can socketcan buses (no
    # gateway: both on one segment); a third socket bound before the first send is read only
    # HOLD_S after the last one. A kernel receive stamp (SO_TIMESTAMPNS) lies inside the window
    # around its frame's send() (vcan delivers during the send system call), i.e. at least HOLD_S
    # before the log read it; a user-space stamp would be the read time. Bounds: the window itself,
    # widened by the float stamp resolution; no timing tolerance is needed.
    from hil.mcaplog.reader import read_run
    from hil.mcaplog.writer import RunLogWriter

    hold_s, n_steps = 0.5, 20
    sc = load_scenario(scenarios["lockstep"])
    setup = plan_run(sc)
    path = sc.build_path()
    plant = PlantNode.from_plan(setup, db=db)
    ecu = EcuNode.from_plan(setup, db=db)
    id_aux = db.get_message_by_name("TRACKING_AUX").frame_id
    id_cmd = db.get_message_by_name("STEERING_CMD").frame_id
    log_bus = _socketcan("vcan1", rcvbuf=1 << 22)
    plant_bus, ecu_bus = _socketcan("vcan1"), _socketcan("vcan1")
    sent = []  # (t_before_send, t_after_send, frame)

    def send(bus, frames):
        for m in frames:
            before = time.time()
            bus.send(m)
            sent.append((before, time.time(), m))

    try:
        plant.start()
        ecu.start()
        for k in range(n_steps):
            now = k * sc.dt_s
            send(plant_bus, plant.step(k, now))
            _recv_until(ecu_bus, id_aux, lambda m: ecu.on_frame(m, now))
            send(ecu_bus, ecu.step(k, now))
            _recv_until(plant_bus, id_cmd, lambda m: plant.on_frame(m, now))
        time.sleep(hold_s)
        t_read = time.time()
        mcap = work / "node_objects.mcap"
        with RunLogWriter(mcap, dbc=db, segments={"plant": "socketcan:vcan1"}) as writer:
            received = []
            while (m := log_bus.recv(0.5)) is not None:
                received.append(m)
                writer.write_frame("plant", m)
    finally:
        for b in (log_bus, plant_bus, ecu_bus):
            b.shutdown()

    assert [(m.arbitration_id, bytes(m.data)) for m in received] == \
           [(m.arbitration_id, bytes(m.data)) for _, _, m in sent]
    for (before, after, _), m in zip(sent, received):
        assert before - STAMP_RESOLUTION_S <= m.timestamp <= after + STAMP_RESOLUTION_S
        assert m.timestamp < t_read - hold_s
    # the exchange itself: every command and every tracking state accepted, nothing rejected
    assert plant.stats.commands_accepted == n_steps and ecu.stats.inputs_accepted == n_steps
    assert plant.stats.frames_rejected == 0 and ecu.stats.frames_rejected == 0
    assert plant.stats.failsafe_events == 0 and ecu.stats.failsafe_events == 0
    # the MCAP keeps the kernel stamps bit for bit
    with read_run(mcap) as log:
        assert [m.timestamp for m in log.frames("plant", order="file")] == [m.timestamp for m in received]


def test_cansend_bad_crc_and_stale_counter_are_rejected_and_counted_by_the_plant(scenarios, db):
    # Frames from can-utils' cansend on the plant's segment, fed to a PlantNode as its shell does.
    # Valid A, A again (same alive counter: stale), B with its CRC byte inverted (bad CRC), valid B:
    # two rejects, two accepted commands, no fail-safe (2 < max_consecutive_rejects = 3); then three
    # corrupt frames in a row latch the fail-safe BAD_CRC; the heartbeat reports the rejects. The
    # corrupt frame is packed by cantools from the valid frame's raw signals with CRC8 ^ 0xFF.
    sc = load_scenario(scenarios["lockstep"])
    setup = plan_run(sc)
    plant = PlantNode.from_plan(setup, db=db)
    cmd = db.get_message_by_name("STEERING_CMD")
    enc = E2EEncoder(db, clip=True)

    def command(step: int) -> bytes:
        return bytes(enc.encode("STEERING_CMD", {"MODE": 1, "DELTA_F": 0.01 * step, "DELTA_F_RATE": 0.0,
                                                 "STEP": step}).data)

    def bad_crc(data: bytes) -> bytes:
        raw = cmd.decode(data, decode_choices=False, scaling=False)
        raw["CRC8"] ^= 0xFF
        return bytes(cmd.encode(raw, scaling=False))

    rx = _socketcan("vcan1")
    frames = []
    try:
        plant.start()
        assert plant.step(0, 0.0)  # run step 0 (and the first heartbeat)

        def cansend(data: bytes) -> None:
            subprocess.run(["cansend", "vcan1", f"{cmd.frame_id:03X}#{data.hex().upper()}"], check=True)
            msg = rx.recv(10.0)
            assert msg is not None and msg.arbitration_id == cmd.frame_id and bytes(msg.data) == data
            frames.append(msg)
            plant.on_frame(msg, 0.001 * len(frames))  # within the 20 ms command timeout

        a, b = command(1), command(2)
        for data in (a, a, bad_crc(b), b):
            cansend(data)
        st = plant.stats
        assert st.commands_accepted == 2
        assert st.rejects == {"stale_counter": 1, "bad_crc": 1}
        assert st.failsafe_events == 0 and plant.command_rad == pytest.approx(0.02)
        for step in (3, 4, 5):
            cansend(bad_crc(command(step)))
        st = plant.stats
        assert st.rejects == {"stale_counter": 1, "bad_crc": 4}
        assert st.failsafe_events == 1 and st.failsafe_reason == "BAD_CRC"
        # the state change sends PLANT_STATUS at once, with the reject count
        out = plant.step(1, 0.009)
        status = [m for m in out if m.arbitration_id == db.get_message_by_name("PLANT_STATUS").frame_id]
        assert status, "no PLANT_STATUS after the fail-safe"
        values = db.get_message_by_name("PLANT_STATUS").decode(bytes(status[0].data), decode_choices=False)
        assert values["FRAMES_REJECTED"] == 5
        assert values["FAILSAFE_REASON"] == int(FailsafeReason.BAD_CRC) and values["NODE_STATE"] == int(NodeState.FAILSAFE)
    finally:
        rx.shutdown()


# --------------------------------------------------------------------------- lockstep over SocketCAN


@pytest.fixture(scope="module")
def embedded_reference(work, scenarios) -> dict:
    """The lockstep trace of the same scenario on the embedded bus.

    Made on the host by tests/test_vm_tier.py before the boot and passed in a file
    (:data:`EMBEDDED_REFERENCE_ENV`): cheaper than here, and a second platform. Without it (the
    tier run by hand) the embedded bus is started here, in the guest.
    """
    file = os.environ.get(EMBEDDED_REFERENCE_ENV)
    if file:
        ref = json.loads(Path(file).read_text(encoding="utf-8"))
        assert ref["scenario_sha256"] == scenario_digest(), f"{file} was made from another scenario"
        return ref
    return lockstep_reference(scenarios["lockstep"], work / "embedded", bus="embedded")


def test_lockstep_over_socketcan_gives_the_offline_and_the_embedded_bus_e_y_trace_bit_for_bit(
        lockstep_run, embedded_reference, scenarios, db):
    # Lockstep is deterministic and runs the simulator's objects in the simulator's order
    # (docs/rig.md): the only difference to the offline simulation is the bus's quantization of
    # E_Y and DELTA_F, which the simulator reproduces with the DBC quantizers; the plant's encoder
    # then quantizes the true e_y once more. So the logged E_Y equals the quantized simulation's e_y
    # quantized once, exactly (not "within a tolerance": a floating-point difference of a few ulp
    # could flip a rounding only within ~1e-16 m of a quantization boundary, odds ~1e-8 per run).
    # The embedded bus carries the same bytes, so its trace is equal too.
    from hil.sim.closed_loop import simulate

    assert lockstep_run["code"] == 0, f"hil run exited {lockstep_run['code']}; logs in {lockstep_run['run_dir']}"
    sc = load_scenario(scenarios["lockstep"])
    n = round(1.5 / sc.dt_s)
    steps, e_y = tracking_trace(lockstep_run["mcap"])
    assert steps == list(range(n))
    q_ey = dbc_quantizer("TRACKING_STATE", "E_Y", db=db)
    sim = simulate([run_spec(sc)], config=sc.controller_config(), settle_s=sc.settle_s,
                   measurement_quantizer=q_ey, command_quantizer=dbc_quantizer("STEERING_CMD", "DELTA_F", db=db))
    offline = q_ey(sim.e_y_m[0, :n])
    assert np.array_equal(np.array(e_y), offline), \
        f"max |difference| {np.max(np.abs(np.array(e_y) - offline)):.3g} m"
    assert embedded_reference["steps"] == steps
    assert embedded_reference["e_y_m"] == e_y, f"embedded trace from {embedded_reference['host']} differs"
    assert max(abs(v) for v in e_y) > 0.01  # the lane change was tracked (1e4 E_Y steps), not a zero trace
    summary = json.loads((lockstep_run["run_dir"] / "summary.json").read_text())
    assert summary["bus"] == "socketcan" and summary["steps_logged"] == n and summary["failsafe_events"] == 0


@pytest.mark.parametrize("run", ["lockstep_run", "realtime_run"])
def test_candump_of_a_rig_run_decodes_like_the_rigs_own_mcap(run, request, work):
    # candump -L and the rig's logger read the same frames off the same interfaces. Both stamp with
    # the kernel's receive time of one and the same skb (vcan hands one skb to every socket):
    # candump prints it truncated to microseconds, so 0 <= t_mcap - t_candump < 1 us (+ the float
    # resolution of both). The decoded values go through the same DBC and must be identical
    # strings. The two sockets may see two frames sent at the same moment from the guest's two CPUs
    # in either order (each CPU delivers its own frame to every socket), so the rows are compared as
    # multisets, and identical rows (a counter wraps every 15 frames) are paired in time order.
    r = request.getfixturevalue(run)
    assert r["code"] == 0, f"hil run exited {r['code']}; logs in {r['run_dir']}"
    ours = _decode_csv(r["mcap"], work / f"{run}.mcap.csv")
    theirs = _decode_csv(r["candump"], work / f"{run}.candump.csv")
    assert ours[""] == theirs[""]  # same columns
    assert set(ours) == set(theirs) == {"", "ecu", "plant"}
    for segment in ("ecu", "plant"):
        a = sorted((row[1:], float(row[0])) for row in ours[segment])
        b = sorted((row[1:], float(row[0])) for row in theirs[segment])
        assert len(a) == len(b), f"{segment}: {len(a)} frames in the MCAP, {len(b)} in candump's log"
        assert [x for x, _ in a] == [y for y, _ in b]
        dt = np.array([t for _, t in a]) - np.array([t for _, t in b])
        assert dt.min() >= -STAMP_RESOLUTION_S and dt.max() < 1e-6 + STAMP_RESOLUTION_S, (dt.min(), dt.max())


def test_canplayer_replay_of_exported_segments_drives_a_plant_and_an_ecu_to_the_recorded_traces(
        lockstep_run, scenarios, db, work):
    # hil export writes each segment of the lockstep run as a candump file with the *inputs* of
    # that segment's node only (the ECU segment without the ECU's own frames, the plant segment
    # without the plant's); canplayer plays them, merged in time order, with the recorded timing.
    # A fresh PlantNode on vcan1 and EcuNode on vcan0, each driven by the lockstep shell of
    # hil plant / hil ecu (hil.run.process.run_node_lockstep), step on the replayed RIG_SYNC ticks.
    # Deterministic nodes fed the same frames answer with the same frames: every TRACKING_STATE the
    # replayed plant sends and every STEERING_CMD of the replayed ECU decode to exactly the
    # recorded rows (values, counters and CRCs), captured by a second candump.
    from hil.run.process_lockstep import run_node_lockstep

    assert lockstep_run["code"] == 0
    sc = load_scenario(scenarios["lockstep"])
    setup = plan_run(sc)
    n = round(setup.rig.duration_s / sc.dt_s)
    logs = {}
    for segment, own in (("ecu", "ECU"), ("plant", "PLANT")):
        ids = ",".join(f"0x{m.frame_id:03X}" for m in db.messages if own not in (m.senders or ()))
        logs[segment] = work / f"replay_{segment}.log"
        assert hil("export", lockstep_run["mcap"], "--to", "candump", "--segment", segment, "--id", ids,
                   "--out", logs[segment]) == 0
    lines = [ln for f in logs.values() for ln in f.read_text().splitlines() if ln.strip()]
    lines.sort(key=lambda ln: float(ln[1:ln.index(")")]))  # stable: per-interface order kept
    merged = work / "replay.log"
    merged.write_text("\n".join(lines) + "\n")

    path = sc.build_path()
    nodes = {"plant": PlantNode.from_plan(setup, db=db),
             "ecu": EcuNode.from_plan(setup, db=db)}
    capture = work / "replay.candump.log"
    results, errors = {}, {}
    stop = threading.Event()
    with Candump(capture):  # before the nodes' sockets exist: its start markers must not reach them
        buses = {"plant": _socketcan("vcan1", rcvbuf=1 << 22), "ecu": _socketcan("vcan0", rcvbuf=1 << 22)}
        ready = threading.Barrier(3, timeout=60)

        def drive(name):
            try:
                results[name] = run_node_lockstep(nodes[name], buses[name], name=name, n_steps=n,
                                                  stall_timeout_s=60.0, stop=stop, on_ready=ready.wait)
            except Exception as exc:  # noqa: BLE001 - reported below
                errors[name] = exc

        threads = [threading.Thread(target=drive, args=(name,), daemon=True) for name in nodes]
        for t in threads:
            t.start()
        try:
            ready.wait()
            player = subprocess.run(["canplayer", "-I", str(merged)], capture_output=True, text=True, timeout=600)
            assert player.returncode == 0, player.stderr
            for t in threads:
                t.join(120)
        finally:
            stop.set()
            for b in buses.values():
                b.shutdown()
    assert not errors, errors
    assert {r["exit_reason"] for r in results.values()} == {"done"}, results
    for node in nodes.values():
        st = node.stats
        assert st.frames_rejected == 0 and st.sync_mismatches == 0 and st.failsafe_events == 0 and st.steps == n
    recorded = _decode_csv(lockstep_run["mcap"], work / "recorded.csv")
    replayed = _decode_csv(capture, work / "replayed.csv")
    for segment, message in (("plant", "TRACKING_STATE"), ("ecu", "STEERING_CMD")):
        a = [row[1:] for row in recorded[segment] if row[4] == message]
        b = [row[1:] for row in replayed[segment] if row[4] == message]
        assert len(a) == n and a == b, f"{message}: replayed {len(b)} frames, recorded {len(a)}; first " \
                                       f"difference at {next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), None)}"


# --------------------------------------------------------------------------- real time at a reduced rate


def test_a_realtime_run_completes_at_a_rate_the_emulated_cpu_sustains(realtime_run):
    # "Completes at a rate the emulated CPU sustains": every step, no fail-safe, no frame lost, and
    # the loop keeps up. The plant's loop releases step k at t0 + k dt (absolute deadlines) and its
    # TRACKING_STATE(k) is stamped at t0 + k dt + l_k, l_k >= 0 its wake-up and compute latency, so
    # r_k = t_k - k dt - min_j r_j = l_k - min_j l_j is each step's lateness beyond the least late
    # one (t0 unknown). A loop that does not sustain its rate falls further behind step by step
    # (at 25 Hz in the guest it did, by 0.1-0.4 s); one that does stays within its jitter: the
    # median lateness must stay below half a period, and the median period (dt + l_k - l_(k-1))
    # within [dt/2, 3 dt/2].
    r = realtime_run
    assert r["code"] == 0, f"hil run exited {r['code']}; logs in {r['run_dir']}"
    s = r["summary"]
    sc = load_scenario(r["scenario"])
    n = REALTIME_STEPS
    assert s["bus"] == "socketcan" and s["clock"] == "realtime" and s["status"] == "ok"
    assert s["n_steps"] == n and s["steps_logged"] == n
    assert s["failsafe_events"] == 0 and s["frames_lost"] == 0
    late = plant_lateness(r["mcap"], sc.dt_s)
    assert late.size == n
    period = sc.dt_s + np.median(np.diff(late))
    assert np.median(late) < 0.5 * sc.dt_s, (np.median(late), late.max())
    assert 0.5 * sc.dt_s <= period <= 1.5 * sc.dt_s, period
    # Whatever the guest's timing did, the rig computed what its own objects compute when replayed
    # through the inputs the log says each step applied (hil.logs.applied): the oracle under any load.
    off = s["offline_applied"]
    assert off["steps_compared"] == n and off["ey_diff_max_m"] <= 1e-9, off
    print(f"\nreal time at {sc.dt_s:g} s per step in the guest (step cost {1e3 * r['step_cost_s']:.1f} ms): "
          f"median period {1e3 * period:.2f} ms, lateness beyond the least late step p50 "
          f"{1e3 * np.median(late):.1f} ms, max {1e3 * late.max():.1f} ms, deadline misses "
          f"{s['deadline_misses']}, max |e_y| {s['max_abs_ey_m']:.3f} m, wall {r['wall_s']:.0f} s; attempts "
          f"(period, freeze probe, kept up): {r['attempts']}")


def test_the_gateway_process_bridges_the_segments_with_the_configured_constant_delay(realtime_run):
    # Delay per frame = its kernel stamp on the far segment - its stamp on the near one (frames
    # matched by payload, as hil report does; for TRACKING_STATE also by STEP). The gateway reads
    # its clock after the kernel stamped the frame and releases at that reading + d, and the far
    # segment stamps after the send: never early, so delay >= d - the stamp resolution (CLOCK_REALTIME
    # and CLOCK_MONOTONIC run at one rate in the guest: no NTP). It wakes on every frame and every
    # release deadline, so a frame is late only by its wake-up and send latency; more than one period
    # (the rate the run sustains, previous test) for the median frame would mean it did not keep up.
    from hil.logs.analysis import analyse_run
    from hil.mcaplog.reader import read_run

    r = realtime_run
    assert r["code"] == 0
    sc = load_scenario(r["scenario"])
    a = analyse_run(r["mcap"], simulate=False)
    figures = {}
    for direction, d in (("fwd", sc.delay_fwd_s), ("back", sc.delay_back_s)):
        dm = a.delays[direction]
        delays = dm.delays_ns / 1e9
        assert dm.lost == 0 and dm.matched >= 0.9 * dm.sent and delays.size == dm.matched
        assert delays.min() >= d - STAMP_RESOLUTION_S, (direction, delays.min())
        assert np.median(delays) <= d + sc.dt_s, (direction, np.median(delays))
        figures[direction] = (dm.matched, np.median(delays), np.percentile(delays, 99), delays.max())
    with read_run(r["mcap"]) as log:
        at = {seg: {int(x.signals["STEP"]): x.timestamp for x in log.decoded(seg, "TRACKING_STATE")}
              for seg in ("plant", "ecu")}
    back = np.array([at["ecu"][k] - t for k, t in at["plant"].items() if k in at["ecu"]])
    assert back.size >= 0.9 * len(at["plant"])
    assert back.min() >= sc.delay_back_s - STAMP_RESOLUTION_S and np.median(back) <= sc.delay_back_s + sc.dt_s
    print("\ngateway delays from kernel stamps (matched, p50, p99, max in ms): "
          + "; ".join(f"{k} {n} {1e3 * p50:.2f} {1e3 * p99:.2f} {1e3 * mx:.2f}" for k, (n, p50, p99, mx)
                      in figures.items()))


# --------------------------------------------------------------------------- docker-compose's commands


class _Process:
    """One rig process started from a compose service's command; collects its stdout lines."""

    def __init__(self, name: str, argv: list[str], log: Path) -> None:
        self.name, self.lines, self.ready = name, [], threading.Event()
        self._err = open(log, "wb")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, text=True, cwd=ROOT)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("ready"):
                self.ready.set()

    def stop(self, sig=signal.SIGINT, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
        finally:
            self._reader.join(5)
            self._err.close()


def test_docker_compose_service_commands_run_the_rig_on_vcan_and_give_the_hil_run_trace(lockstep_run, scenarios,
                                                                                        work):
    # Docker does not run here, but its services' commands do: each service's command from
    # docker-compose.yml, with the compose defaults, HIL_SCENARIO = the tier's lockstep scenario and
    # the bind mounts mapped to host paths (/scenarios, /runs, /compose), started as its own process
    # on vcan0/vcan1 as the containers would be (network_mode: host); the start service's command
    # (hil replay of docker/start.log) once all four printed "ready"; the nodes end after the
    # scenario's steps; SIGINT (the services' stop_signal) ends gateway and logger. Lockstep is
    # deterministic, so the compose-started rig logs the very e_y trace hil run logged.
    import yaml

    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text(encoding="utf-8"))
    mounts = {"/scenarios": scenarios["lockstep"].parent, "/runs": work / "compose_runs", "/compose": ROOT / "docker"}
    env = {"HIL_SCENARIO": scenarios["lockstep"].name, "HIL_RUN": "compose"}

    def argv(service: str) -> list[str]:
        words = []
        for w in compose["services"][service]["command"]:
            w = re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m.group(1), m.group(2)), w)
            for dst, src in mounts.items():
                if w.startswith(dst + "/"):
                    w = str(src) + w[len(dst):]
            words.append(w)
        assert words[0] == "hil" and "$" not in " ".join(words), words
        return [sys.executable, "-m", "hil.cli.main", *words[1:]]

    (work / "compose_runs" / "compose").mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    procs = {name: _Process(name, argv(name), work / f"compose_{name}.log") for name in ("logger", "gateway", "plant",
                                                                                      "ecu")}
    try:
        for p in procs.values():
            assert p.ready.wait(READY_TIMEOUT_S), f"{p.name} not ready: {(work / f'compose_{p.name}.log').read_text()}"
        t_ready = time.monotonic() - t0
        start = argv("start")
        assert hil(*start[3:]) == 0
        for name in ("plant", "ecu", "gateway"):
            assert procs[name].proc.wait(300) == 0, f"{name}: {(work / f'compose_{name}.log').read_text()}"
    finally:
        codes = {name: p.stop() for name, p in procs.items()}
    assert codes == {"logger": 0, "gateway": 0, "plant": 0, "ecu": 0}, codes
    mcap = work / "compose_runs" / "compose" / "run.mcap"
    assert tracking_trace(mcap) == tracking_trace(lockstep_run["mcap"])
    assert steering_trace(mcap) == steering_trace(lockstep_run["mcap"])
    nodes = {n: json.loads((work / "compose_runs" / "compose" / "nodes" / f"{n}.json").read_text())
             for n in ("plant", "ecu", "gateway")}
    assert all(d["exit_reason"] == "done" for d in nodes.values()), {n: d["exit_reason"] for n, d in nodes.items()}
    print(f"\ncompose commands in the guest: ready after {t_ready:.0f} s, run {time.monotonic() - t0 - t_ready:.0f} s")
