"""The rig as processes: node shells, the lockstep protocol over a bus, and ``hil run`` end to end.

Fast tests drive the shells' loops (:mod:`hil.run.process`) in threads over python-can
``virtual`` buses. The ``rig``-marked tests start ``hil run`` on the embedded bus (broker,
logger, gateway, plant and ECU as separate processes, SCHED_FIFO where permitted) and judge
the run only by what it logged, against tolerances derived from figures measured in the same
run; none asserts an absolute timing.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from hil.can.codec import E2EEncoder, load_dbc
from hil.errors import RigProcessError, SimulationError
from hil.logs.analysis import unwrap_step
from hil.rig import EcuNode, Gateway, LockstepGateway, PlantNode
from hil.rig.lockstep import dbc_quantizer
from hil.rig.quantization import quantization_bound_m
from hil.run.process_lockstep import run_gateway_lockstep, run_node_lockstep
from hil.run.hygiene import ECU_PHASE, RealtimeOptions, aligned_start_s
from hil.run.process import run_node_realtime
from hil.scenario import GatewayConfig, load_scenario, plan_run, run_steps
from hil.sim.closed_loop import simulate
from hil.sim.scenario_run import run_spec

from conftest import assert_hil_check_agrees_with_summary

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "rig" / "scenarios").glob("*.toml"))
SMOKE = ROOT / "rig" / "scenarios" / "smoke.toml"


def quantized_sim(sc, specs):
    return simulate(specs, config=sc.controller_config(), settle_s=sc.settle_s,
                    measurement_quantizer=dbc_quantizer("TRACKING_STATE", "E_Y"),
                    command_quantizer=dbc_quantizer("STEERING_CMD", "DELTA_F"))


def q_ey() -> float:
    return load_dbc().get_message_by_name("TRACKING_STATE").get_signal_by_name("E_Y").scale


# -- scenario files ------------------------------------------------------------------------------------


@pytest.mark.parametrize("file", SCENARIOS, ids=lambda p: p.name)
def test_every_rig_scenario_file_validates_without_timing_warnings(file):
    sc = load_scenario(file)
    setup = plan_run(sc)
    assert sc.name == file.stem
    assert setup.warnings == ()
    assert setup.rig.clock in ("realtime", "lockstep")
    # a fail-safe timeout the host's pauses do not reach (docs/running.md): at least 0.1 s
    assert setup.plant.command_timeout_s >= 0.1 and setup.ecu.input_timeout_s >= 0.1


def test_the_paper_hil_scenarios_are_all_there():
    names = {p.stem for p in SCENARIOS}
    for path in ("slc", "dlc", "eb"):
        for ctrl in ("cdob_pid", "pid"):
            sc = load_scenario(ROOT / "rig" / "scenarios" / f"{path}_{ctrl}_0p1.toml")
            assert sc.controller == ctrl and sc.delay_fwd_s == 0.1 and sc.delay_back_s == 0.0
            assert sc.rate_hz == 1000.0
            names.discard(f"{path}_{ctrl}_0p1")
    assert "smoke" in names


def test_cli_lists_the_rig_commands_and_the_ecu_phase_default_matches():
    from hil.cli import ecu
    from hil.cli.main import COMMANDS, build_parser

    for cmd in ("run", "plant", "ecu", "gateway"):
        assert cmd in COMMANDS
    assert ecu.ECU_PHASE == ECU_PHASE
    args = build_parser().parse_args(["ecu", str(SMOKE)])
    assert args.phase == ECU_PHASE and args.bus == "auto:vcan0"
    args = build_parser().parse_args(["gateway", str(SMOKE)])
    assert args.bus == "auto:vcan0" and args.bus_plant == "auto:vcan1"


def test_aligned_start_is_on_the_host_grid_with_the_phase():
    p_ns = 1_000_000
    for now in (0, 123_456_789, 5 * p_ns, 5 * p_ns - 1):
        for phase in (0.0, ECU_PHASE):
            t0 = round(aligned_start_s(1e-3, phase, now_ns=now) * 1e9)
            assert (t0 - round(phase * p_ns)) % p_ns == 0
            assert 2 * p_ns - p_ns < t0 - now <= 2 * p_ns + round(phase * p_ns)  # lead of two periods


# -- the shells' loops in-process -------------------------------------------------------------------------


def _virtual(channel):
    return can.Bus(interface="virtual", channel=channel)


def _lockstep_threads(sc, n_steps, *, with_ecu=True, stall_s=5.0):
    """Plant, gateway (and ECU) shells in threads over virtual buses; returns results and the plant-segment frames."""
    tag = uuid.uuid4().hex
    ch_ecu, ch_plant = f"ecu-{tag}", f"plant-{tag}"
    path = sc.build_path()
    setup = plan_run(sc)
    plant = PlantNode.from_plan(plan_run(sc, path=path))
    ecu = EcuNode.from_plan(plan_run(sc, path=path))
    bridge = LockstepGateway(Gateway(setup.gateway, step_s=sc.dt_s))
    buses = {k: _virtual(ch) for k, ch in (("gw_ecu", ch_ecu), ("gw_plant", ch_plant), ("plant", ch_plant),
                                           ("ecu", ch_ecu), ("ctl_ecu", ch_ecu), ("ctl_plant", ch_plant),
                                           ("log", ch_plant))}
    stop = threading.Event()
    results, errors = {}, {}

    def target(who, fn, *a, **kw):
        def run():
            try:
                results[who] = fn(*a, **kw)
            except Exception as exc:  # noqa: BLE001 - reported by the test
                errors[who] = exc
        return threading.Thread(target=run, name=who, daemon=True)

    ready = threading.Barrier(3 if with_ecu else 2, timeout=10)
    threads = [
        target("gateway", run_gateway_lockstep, bridge, buses["gw_ecu"], buses["gw_plant"], n_steps=n_steps,
               stall_timeout_s=stall_s, stop=stop, on_ready=ready.wait),
        target("plant", run_node_lockstep, plant, buses["plant"], name="plant", n_steps=n_steps,
               stall_timeout_s=stall_s, stop=stop, on_ready=ready.wait),
    ]
    if with_ecu:
        threads.append(target("ecu", run_node_lockstep, ecu, buses["ecu"], name="ecu", n_steps=n_steps,
                              stall_timeout_s=stall_s, stop=stop, on_ready=ready.wait))
    for t in threads:
        t.start()
    time.sleep(0.2)
    enc = {"ecu": E2EEncoder(clip=True), "plant": E2EEncoder(clip=True)}
    for seg in ("plant", "ecu"):
        buses[f"ctl_{seg}"].send(enc[seg].encode("RIG_CONTROL", {"COMMAND": 1, "FRESHNESS": 0, "MAC": 0}))
    logged = []
    t_end = time.monotonic() + 120
    while any(t.is_alive() for t in threads) and time.monotonic() < t_end:
        m = buses["log"].recv(0.05)
        if m is not None:
            logged.append(m)
    stop.set()
    for t in threads:
        t.join(5)
    while (m := buses["log"].recv(0)) is not None:
        logged.append(m)
    for b in buses.values():
        b.shutdown()
    return results, errors, logged, plant


def test_the_lockstep_shells_over_a_bus_equal_the_quantized_offline_simulation():
    # Plant, gateway and ECU shells exchange every frame over python-can virtual buses in three
    # threads, as the processes do over the embedded bus. The same objects do the same arithmetic in
    # the same order as the simulator with the DBC quantizers (docs/rig.md), so the logged E_Y is the
    # quantized simulation's e_y quantized once more by the plant's encoder: equal to 1e-9 (float
    # noise of a few ulp is all that could differ; it is in fact 0).
    sc = load_scenario(SMOKE)
    sc = replace(sc, gateway=GatewayConfig.constant(0.005, 0.003))  # both delay lines and RIG_SYNC ordering
    n = 400
    results, errors, logged, plant = _lockstep_threads(sc, n)
    assert not errors, errors
    assert {r["exit_reason"] for r in results.values()} == {"done"}
    assert results["plant"]["steps"] == results["ecu"]["steps"] == results["gateway"]["steps"] == n
    db = load_dbc()
    ts = db.get_message_by_name("TRACKING_STATE")
    frames = [ts.decode(bytes(m.data)) for m in logged if m.arbitration_id == ts.frame_id]
    steps = np.array([f["STEP"] for f in frames])
    e_y = np.array([f["E_Y"] for f in frames])
    assert steps.tolist() == list(range(n))
    sim = quantized_sim(sc, [run_spec(sc)])
    np.testing.assert_allclose(e_y, dbc_quantizer("TRACKING_STATE", "E_Y")(sim.e_y_m[0, :n]), rtol=0, atol=1e-9)
    st = results["plant"]["stats"]
    assert st.failsafe_events == 0 and st.sync_mismatches == 0 and st.frames_rejected == 0


def test_a_lockstep_peer_that_does_not_answer_is_named_after_the_stall_timeout():
    sc = load_scenario(SMOKE)
    results, errors, _, _ = _lockstep_threads(sc, 50, with_ecu=False, stall_s=0.5)
    assert isinstance(errors.get("gateway"), SimulationError)
    assert "the ECU did not answer step 0" in str(errors["gateway"])
    assert isinstance(errors.get("plant"), SimulationError)
    assert "RIG_SYNC(0)" in str(errors["plant"])


def test_the_realtime_node_loop_runs_on_its_clock_until_stop():
    # The plant's shell on a virtual bus (no real-time setup: pytest stays SCHED_OTHER): START, then
    # STOP after 0.2 s of wall time. Under catch-up every slot runs, so the run steps it executed equal
    # the slots between START and STOP, within the delivery of the two frames at the node's next slot.
    sc = load_scenario(SMOKE)
    tag = uuid.uuid4().hex
    bus, peer = _virtual(f"p-{tag}"), _virtual(f"p-{tag}")
    plant = PlantNode.from_plan(plan_run(sc))
    stop = threading.Event()
    out = {}
    th = threading.Thread(target=lambda: out.update(run_node_realtime(
        plant, bus, name="plant", options=RealtimeOptions(enabled=False, spin_s=0.0), stop=stop)), daemon=True)
    th.start()
    enc = E2EEncoder(clip=True)
    time.sleep(0.1)
    peer.send(enc.encode("RIG_CONTROL", {"COMMAND": 1, "FRESHNESS": 0, "MAC": 0}))
    t0 = time.monotonic()
    time.sleep(0.2)
    peer.send(enc.encode("RIG_CONTROL", {"COMMAND": 2, "FRESHNESS": 0, "MAC": 0}))
    t1 = time.monotonic()
    th.join(10)
    stop.set()
    assert not th.is_alive()
    assert out["exit_reason"] == "stopped"
    steps = out["stats"].steps
    # the node sees each frame at the first slot after it arrives: up to one period late plus the
    # loop's worst wake latency (both ends), as it reported
    slack = 2 * (1 + math.ceil(out["loop"]["wake_latency_s"]["max"] / sc.dt_s)) + 2
    assert abs(steps - (t1 - t0) / sc.dt_s) <= slack
    received = []
    while (m := peer.recv(0)) is not None:
        received.append(m)
    status = load_dbc().get_message_by_name("PLANT_STATUS")
    last_status = [status.decode(bytes(m.data), decode_choices=False) for m in received if m.arbitration_id == status.frame_id][-1]
    assert last_status["NODE_STATE"] == 4  # STOPPED, sent in the step that saw STOP
    bus.shutdown()
    peer.shutdown()


def test_embedded_bus_send_many_keeps_order_and_wait_fileno_wakes_select_after_a_drain():
    # The two additions the shells use: one write for a step's frames (same records as send), and
    # a descriptor that is readable whenever a frame is waiting once recv(0) has drained the buffer.
    import select as _select

    from hil.can.embedded import EmbeddedBus, EmbeddedBusServer

    with EmbeddedBusServer(in_process=True) as srv:
        a = EmbeddedBus("vcan1", address=srv.address)
        b = EmbeddedBus("vcan1", address=srv.address)
        try:
            frames = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * (i % 9)), is_extended_id=i == 3)
                      for i in range(20)]
            a.send_many(frames)
            got = [b.recv(2.0) for _ in frames]
            assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got] == \
                [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in frames]
            assert b.recv(0) is None
            fd = b.wait_fileno()
            assert _select.select([fd], [], [], 0.05)[0] == []  # drained: nothing to wake for
            a.send(frames[0])
            assert _select.select([fd], [], [], 2.0)[0] == [fd]
            assert b.recv(0).arbitration_id == 0x100
        finally:
            a.shutdown()
            b.shutdown()


def test_wait_ready_names_the_process_that_did_not_come_up(tmp_path):
    from hil.run.children import Child, wait_ready

    slow = Child("ecu", [sys.executable, "-c", "import time; time.sleep(30)"], log_path=tmp_path / "ecu.log",
                 env=dict(os.environ))
    dead = Child("plant", [sys.executable, "-c", "import sys; sys.exit('hil plant: error: bad bus')"],
                 log_path=tmp_path / "plant.log", env=dict(os.environ))
    try:
        with pytest.raises(RigProcessError, match=r"plant exited with status 1 before it was ready: .*bad bus"):
            wait_ready([dead, slow], 20.0)
        with pytest.raises(RigProcessError, match=r"ecu did not come up within 0.3 s"):
            wait_ready([slow], 0.3)
    finally:
        slow.stop(int_s=2.0)
        dead.stop()
    assert slow.returncode is not None and dead.returncode == 1


def test_cli_errors_are_one_line_and_exit_2(tmp_path):
    def hil(*args):
        return subprocess.run([sys.executable, "-m", "hil.cli.main", *args], capture_output=True, text=True,
                              timeout=60, cwd=tmp_path)

    r = hil("run", "missing.toml", "--out", str(tmp_path))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "scenario file not found" in r.stderr
    r = hil("plant", str(SMOKE), "--bus", "nonsense")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "bus spec" in r.stderr
    r = hil("ecu", str(SMOKE), "--bus", "embedded:vcan0@127.0.0.1:9")  # nothing listens on port 9
    assert r.returncode == 2 and "cannot join embedded bus" in r.stderr and "Traceback" not in r.stderr


# -- hil run, end to end (separate processes on the embedded bus) ---------------------------------------------


def _proc_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _pids(stderr: str) -> dict[str, int]:
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"hil run: (\w+(?: \w+)?) pid (\d+)", stderr)}


def _where(pid: int, marker: str) -> dict:
    # state, kernel wait channel, scheduling class and the last lines of its log (if it has one in the run folder)
    out = {}
    for key, path in (("wchan", f"/proc/{pid}/wchan"), ("stat", f"/proc/{pid}/stat")):
        try:
            out[key] = Path(path).read_text()[-200:]
        except OSError as exc:
            out[key] = str(exc)
    try:
        out["sched"] = os.sched_getscheduler(pid)
    except OSError:
        pass
    for log in Path(marker).glob("*/logs/*.log"):
        out[log.name] = log.read_text(errors="replace")[-400:]
    return out


def _assert_no_strays(pids: dict, marker: str):
    # every process hil run announced is gone, and no process mentions this run's folder
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_proc_alive(p) for p in pids.values()):
        time.sleep(0.1)
    alive = {n: p for n, p in pids.items() if _proc_alive(p)}
    if alive:  # say where each one was, then clean up, so one failure does not spoil the next tests
        info = {n: _where(p, marker) for n, p in alive.items()}
        for p in alive.values():
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
        raise AssertionError(f"still running {time.monotonic() - deadline + 10:.1f} s after: {info}")
    strays = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd and "pytest" not in cmd:
                strays.append(cmd)
    assert not strays


def hil_run(tmp_path, *args, name="run", kill=None):
    """Run ``hil run``; ``kill=(process, after_s, signal)`` signals a process that long after the nodes are ready."""
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "hil.cli.main", "run", *[str(a) for a in args], "--out", str(out), "--name", name,
           "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    err_lines = []
    if kill is not None:
        target, after_s, sig = kill
        t_ready = None
        for line in p.stderr:
            err_lines.append(line)
            if " ecu pid " in line:
                t_ready = time.monotonic()
                break
        assert t_ready is not None, "".join(err_lines)
        time.sleep(after_s)
        pid = p.pid if target == "hil run" else _pids("".join(err_lines))[target]
        os.kill(pid, sig)
    stdout, stderr = p.communicate(timeout=300)
    stderr = "".join(err_lines) + stderr
    run_dir = out / name
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else None
    _assert_no_strays(_pids(stderr), str(out))
    if summary is not None:
        assert_hil_check_agrees_with_summary(run_dir)  # every run of the suite: one definition of each metric
    return p.returncode, stdout, stderr, run_dir, summary


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rt")
    return hil_run(tmp, SMOKE, "--clock", "realtime", name="smoke_rt")


@pytest.mark.rig
def test_a_realtime_run_completes_and_logs_every_step_of_every_node(realtime_run):
    from hil.mcaplog.reader import read_run

    code, stdout, stderr, run_dir, s = realtime_run
    assert code == 0, stderr
    assert s["status"] == "ok" and s["failsafe_events"] == 0 and s["frames_lost"] == 0
    for f in ("run.mcap", "summary.json", "report.md", "report.html", "trajectory.png", "tracking.png", "jitter.png"):
        assert (run_dir / f).exists(), f
    n_steps = s["n_steps"]
    db = load_dbc()
    with read_run(run_dir / "run.mcap") as log:
        assert log.complete and log.run_summary is not None
        assert set(log.segments) == {"ecu", "plant"}
        assert {"plant", "ecu", "gateway"} <= set(log.nodes)
        for seg in ("ecu", "plant"):
            assert set(log.decoded_messages(seg)) == {m.name for m in db.messages}
        assert "hil.host_probe" in log.metadata
        counts = {}
        for rec in log.decoded(message=["TRACKING_STATE", "STEERING_CMD", "VEHICLE_STATE", "PATH_PROGRESS"],
                               order="file"):
            counts[(rec.message_name, rec.segment)] = counts.get((rec.message_name, rec.segment), 0) + 1
        ts = [(r.timestamp, r.signals["STEP"]) for r in log.decoded("plant", "TRACKING_STATE", order="file")]
    t, step = np.array([x[0] for x in ts]), unwrap_step(np.array([x[1] for x in ts]))
    n = step.size
    # Catch-up runs every slot, the plant stops by itself after the run's steps, and the embedded bus
    # loses nothing: the plant's steps are exactly 0 .. n_steps - 1, each once.
    assert step.tolist() == list(range(n_steps))
    wake_max = s["wake_latency_s"]["plant"]["max"]
    # Forwarded copies: with zero back delay and the gateway stopped after the plant, every frame crossed.
    assert counts[("TRACKING_STATE", "ecu")] == n
    assert counts[("STEERING_CMD", "plant")] == counts[("STEERING_CMD", "ecu")]
    # The 10 ms frames at n mod 10 == 0 (VEHICLE_STATE) and 2 (PATH_PROGRESS).
    assert counts[("VEHICLE_STATE", "plant")] == (n - 1) // 10 + 1
    assert counts[("PATH_PROGRESS", "plant")] == (n - 3) // 10 + 1
    # Wall-clock rate: the broker's receive times of TRACKING_STATE(0) and (N-1) are (N-1) dt apart
    # within the plant's lateness at either end (wake latency + compute, as its loop measured) and a
    # host pause before the broker stamped the last one, which shows as the longest gap between frames.
    plant = json.loads((run_dir / "nodes" / "plant.json").read_text())["loop"]
    tol = 2 * (wake_max + plant["compute_s"]["max"]) + float(np.max(np.diff(t)))
    assert abs((t[-1] - t[0]) - (n - 1) * s["dt_s"]) <= tol
    # timing of every node reached the log
    assert all(s["deadline_misses"][k] is not None for k in ("plant", "ecu", "gateway"))
    assert s["host_probe"]["wake_latency_p99_s"] > 0


@pytest.mark.rig
def test_a_realtime_run_equals_the_offline_simulation_driven_by_the_delays_it_applied(realtime_run):
    """The rig is right under any host load: what differs from lockstep is *when* things happen, and the log says.

    Every ``STEERING_CMD`` names the plant step of the ``e_y`` it was computed from, and every
    ``TRACKING_AUX`` names the command the plant applied over the step it just integrated (alive
    counter and loop delay). Driven by these per-step delays, whatever pauses, catch-ups and jitter
    produced them, the offline simulator steps the same objects through the same inputs as the
    rig's processes did, with the same bus quantization: its e_y equals the rig's logged E_Y up to
    float noise (1e-9 m; in fact 0), over every step of the run. (A bound from constant-delay
    envelopes does not hold: a time-varying delay is not bounded by the constant delays it visits.)
    """
    code, stdout, stderr, run_dir, s = realtime_run
    assert code == 0, stderr
    off = s["offline_applied"]
    assert off["ey_diff_max_m"] <= 1e-9, off
    if off["steps_compared"] == s["n_steps"] == s["steps_logged"]:
        assert off["max_abs_ey_m"] == pytest.approx(s["max_abs_ey_m"], abs=q_ey() / 2)  # the log holds E_Y quantized
    else:  # only a log that lacks frames the nodes sent stops the comparison early, and it says so
        assert any("missing from" in n for n in s["notes"]), (off, s["notes"])


@pytest.mark.rig
def test_a_lockstep_run_equals_the_offline_simulation(tmp_path):
    from hil.mcaplog.reader import read_run

    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--clock", "lockstep", "--no-plots", name="ls")
    assert code == 0, stderr
    sc = load_scenario(SMOKE)
    n = run_steps(sc.build_path().length_m / sc.speed_mps + sc.settle_s, sc.dt_s)
    with read_run(run_dir / "run.mcap") as log:
        recs = [(r.signals["STEP"], r.signals["E_Y"]) for r in log.decoded("plant", "TRACKING_STATE", order="file")]
    steps = unwrap_step(np.array([r[0] for r in recs]))
    e_y = np.array([r[1] for r in recs])
    assert steps.tolist() == list(range(n))  # every step exactly once: the run stops after n steps
    # With the DBC quantizers the simulator does the rig's arithmetic (docs/rig.md); the log holds the
    # plant's e_y encoded once more: equal up to float noise (1e-9; in fact 0).
    q = quantized_sim(sc, [run_spec(sc)])
    np.testing.assert_allclose(e_y, dbc_quantizer("TRACKING_STATE", "E_Y")(q.e_y_m[0, :n]), rtol=0, atol=1e-9)
    # Against the unquantized simulation: the loop's response to the quantization errors, bounded by
    # quantization_bound_m (the steering limits are inactive here, which it checks), plus the final
    # encoding of E_Y (half a step).
    plain = simulate([run_spec(sc)], config=sc.controller_config(), settle_s=sc.settle_s)
    bound = quantization_bound_m(sc) + q_ey() / 2
    assert np.max(np.abs(e_y - plain.e_y_m[0, :n])) <= bound
    assert s["offline"]["ey_diff_quantized_max_m"] <= 1e-9
    assert s["deadline_misses"] == {"plant": None, "ecu": None, "gateway": None}  # no loops in lockstep


@pytest.mark.rig
def test_killing_the_ecu_latches_the_plant_failsafe_within_n_periods_and_fails_the_run(tmp_path):
    from hil.can.enums import FailsafeReason, NodeState
    from hil.mcaplog.reader import read_run

    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--no-plots", name="kill",
                                               kill=("ecu", 1.5, signal.SIGKILL))
    assert code == 1
    msg = stderr.strip().splitlines()[-1]
    assert re.match(r"hil run: ecu exited with status -9 at t=\d+\.\d s; plant entered fail-safe INPUT_TIMEOUT", msg)
    assert s["status"] == "crashed"
    sc = load_scenario(SMOKE)
    setup = plan_run(sc)
    N = round(setup.plant.command_timeout_s / sc.dt_s)
    with read_run(run_dir / "run.mcap") as log:
        assert log.complete and log.run_summary is not None  # the logger finished a valid file
        seq = [(r.message_name, r.signals) for r in log.decoded("plant", ["TRACKING_STATE", "STEERING_CMD",
                                                                          "PLANT_STATUS"], order="file")]
    # plant step of the last command it received: the TRACKING_STATE sent right after it
    last_cmd = max(i for i, (m, _) in enumerate(seq) if m == "STEERING_CMD")
    step_cmd = next(v["STEP"] for m, v in seq[last_cmd:] if m == "TRACKING_STATE")
    fs = next(i for i, (m, v) in enumerate(seq) if m == "PLANT_STATUS" and v["NODE_STATE"] == NodeState.FAILSAFE)
    assert seq[fs][1]["FAILSAFE_REASON"] == FailsafeReason.INPUT_TIMEOUT
    step_fs = json.loads((run_dir / "nodes" / "plant.json").read_text())["stats"]["failsafe_step"]
    # The plant's heartbeat reports it in the step it latched; that step's TRACKING_STATE follows it.
    assert next(v["STEP"] for m, v in seq[fs:] if m == "TRACKING_STATE") == step_fs % 65536
    # The rule (docs/rig.md): the command is stale once it is older than command_timeout_s on the
    # plant's clock, i.e. at the N-th or (1 us slack, the receive time within its slot) the N+1-th
    # step after the one that received it; that step's receive is its wake, up to the plant's worst
    # wake latency after its slot (and the log's attribution of the last command is +-1 step).
    wake_max = json.loads((run_dir / "nodes" / "plant.json").read_text())["loop"]["wake_latency_s"]["max"]
    age = step_fs - (step_cmd + (step_fs - step_fs % 65536))
    assert N - 1 <= age <= N + 2 + math.ceil(wake_max / sc.dt_s)


@pytest.mark.rig
def test_ctrl_c_stops_every_process_in_order_and_leaves_a_valid_log(tmp_path):
    from hil.mcaplog.reader import read_run

    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--no-plots", name="int",
                                               kill=("hil run", 1.0, signal.SIGINT))
    assert code == 130
    assert s["status"] == "interrupted"
    with read_run(run_dir / "run.mcap") as log:
        assert log.complete
    ret = {n: p["final_returncode"] for n, p in s["processes"].items()}
    assert ret == {"logger": 0, "gateway": 0, "plant": 0, "ecu": 0}  # each ended cleanly when told


@pytest.mark.rig
def test_a_killed_orchestrator_takes_its_processes_with_it(tmp_path):
    out = tmp_path / "runs"
    p = subprocess.Popen([sys.executable, "-m", "hil.cli.main", "run", str(SMOKE), "--out", str(out), "--no-plots",
                          "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in p.stderr:
        lines.append(line)
        if " ecu pid " in line:
            break
    pids = _pids("".join(lines))
    assert {"bus broker", "logger", "gateway", "plant", "ecu"} <= set(pids)
    p.kill()
    p.wait(30)
    _assert_no_strays(pids, str(out))  # the nodes get SIGTERM from the kernel, broker and logger follow


# -- honest run ends -------------------------------------------------------------------------------------------


def test_run_name_is_a_plain_name_never_a_path(tmp_path):
    # --name ../victim must not touch anything outside --out: refused before any process starts.
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "summary.json").write_text("keep me")
    out = tmp_path / "runs"
    for name in ("../victim", "a/b", "..", "."):
        r = subprocess.run([sys.executable, "-m", "hil.cli.main", "run", str(SMOKE), "--out", str(out), "--name", name,
                            "--no-progress"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "plain folder name" in r.stderr, r.stderr
    assert (victim / "summary.json").read_text() == "keep me"


def test_the_run_folder_cleanup_refuses_anything_outside_out(tmp_path):
    from hil.errors import ConfigError
    from hil.run.options import prepare_run_dir

    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "run.mcap").write_text("keep me")
    out = tmp_path / "runs"
    out.mkdir()
    (out / "link").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ConfigError, match="does not lie inside"):
        prepare_run_dir(out, "link")
    with pytest.raises(ConfigError, match="plain folder name"):
        prepare_run_dir(out, "../outside")
    assert (outside / "run.mcap").read_text() == "keep me"
    (out / "ok").mkdir()
    (out / "ok" / "run.mcap").write_text("old")
    (out / "ok" / "mine.txt").write_text("not a run file")
    assert prepare_run_dir(out, "ok") == out / "ok"
    assert not (out / "ok" / "run.mcap").exists() and (out / "ok" / "mine.txt").exists()


def test_a_child_is_waited_for_while_it_works_and_killed_when_it_does_not(tmp_path):
    # The logger's stop: after SIGINT, wait as long as it makes progress (here: a file it keeps
    # writing for ~1.5 s), kill it only after `while_busy_s` without progress.
    from hil.run.children import Child

    busy = ("import signal, time, pathlib; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "p = pathlib.Path(r'%s'); t = time.monotonic()\n"
            "while time.monotonic() - t < 30:\n"
            "    time.sleep(0.05); p.write_text(p.read_text() + 'x') if p.exists() else p.write_text('x')\n"
            "    if len(p.read_text()) > 30: break\n")
    grow = tmp_path / "grow.txt"
    c = Child("logger", [sys.executable, "-c", busy % grow], log_path=tmp_path / "a.log", env=dict(os.environ))
    time.sleep(0.3)
    assert c.stop(int_s=20.0, while_busy_s=0.5, watch=grow) == 0 and not c.killed
    stuck = ("import signal, time; [signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)]; "
             "time.sleep(60)")
    c = Child("logger", [sys.executable, "-c", stuck], log_path=tmp_path / "b.log", env=dict(os.environ))
    time.sleep(0.3)
    t0 = time.monotonic()
    assert c.stop(int_s=20.0, term_s=0.5, while_busy_s=0.5) == -signal.SIGKILL and c.killed
    assert time.monotonic() - t0 < 10


@pytest.mark.rig
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT], ids=lambda s: s.name)
def test_sighup_and_sigquit_stop_the_run_like_sigterm_with_a_summary(tmp_path, sig):
    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--no-plots", name="sig", kill=("hil run", 1.0, sig))
    assert code == 130, stderr
    assert s is not None and s["status"] == "interrupted" and s["log_complete"]
    assert {n: p["final_returncode"] for n, p in s["processes"].items()} == {"logger": 0, "gateway": 0, "plant": 0,
                                                                            "ecu": 0}


@pytest.mark.rig
def test_a_killed_broker_ends_the_run_with_one_line_and_a_summary(tmp_path):
    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--no-plots", name="broker",
                                               kill=("bus broker", 1.5, signal.SIGKILL))
    assert code == 1
    assert "Traceback" not in stderr
    assert re.match(r"hil run: the bus broker exited at t=\d+\.\d s", stderr.strip().splitlines()[-1]), stderr
    assert s is not None and s["status"] == "crashed"


@pytest.mark.rig
def test_a_logger_that_cannot_finish_makes_the_run_not_ok(tmp_path):
    # A stopped logger (SIGSTOP) neither finishes on SIGINT nor makes progress: after its idle time it
    # is killed, the end of the log is missing, and the run says so (status log_incomplete, exit 1).
    code, stdout, stderr, run_dir, s = hil_run(tmp_path, SMOKE, "--no-plots", name="logger",
                                               kill=("logger", 1.0, signal.SIGSTOP))
    assert code == 1, stderr
    assert "the logger did not finish its file" in stderr.strip().splitlines()[-1]
    outcome = json.loads((run_dir / "outcome.json").read_text())
    assert outcome["status"] == "log_incomplete" and outcome["log_complete"] is False
    assert outcome["processes"]["logger"]["killed"] is True
    assert s is not None and s["status"] == "log_incomplete"


@pytest.mark.rig
def test_the_pytest_plugin_s_rig_mode_reads_the_metrics_hil_run_writes(tmp_path):
    # hil_run(..., mode="rig") runs the orchestrator and then summary.json as hil run does; its metrics are
    # the summary's, and they equal what hil check measures on the same folder.
    from hil.pytest_plugin import assert_budget, run_scenario

    run = run_scenario(SMOKE, mode="rig", clock="lockstep", out_dir=tmp_path / "runs")
    s = json.loads((run.path.parent / "summary.json").read_text())
    assert run.mode == "rig" and s["status"] == "ok"
    assert {k: (None if math.isnan(v) else v) for k, v in run.metrics.items()} == s["metrics"]
    assert run.metrics["steps_logged"] == s["n_steps"] and run.metrics["frames_lost"] == 0
    assert_budget(run, {"limits": {"frames_lost": 0, "max_abs_ey_diff_sim_m": 1e-3}})
    assert_hil_check_agrees_with_summary(run.path.parent)
