"""Garbage, oversize and forged frames injected at the broker during a real ``hil run``: nothing dies, nothing forged is obeyed.

A real-time ``hil run`` on the embedded bus with the run's secret in
``HIL_BUS_KEY_FILE`` (authenticated broker, RIG_CONTROL MAC-keyed nodes)
while injector processes hit its broker with ``--frames`` frames in all,
spread over the run:

``unauthenticated``
    Connections without the key (open hello, and the challenge-response
    without an answer), each followed by ``--per-connection`` well-formed
    frames with the rig's IDs (steering commands, RIG_CONTROL STOP/RESET):
    refused at admission, none forwarded.
``garbage``
    A client holding the key (a buggy or compromised process) sending invalid
    records (oversize up to 255 bytes, classic > 8, DLC mismatch, reserved
    flags, 11-bit IDs > 0x7FF), ``--per-connection`` per connection (below the
    cut-off) and a few connections past the cut-off: every one counted by
    reason at the broker, none forwarded.
``forged``
    A client holding the bus key but not the MAC key's frames: RIG_CONTROL
    STOP/RESET with random freshness/MAC and a valid E2E CRC, and replays of
    the authentic RIG_CONTROL frames it hears, on both segments: forwarded
    by the broker (they are valid CAN frames), refused by the nodes (counted in
    ``control_rejects``).

Then it checks: the run's exit status and ``status`` (no process died), the
broker's counters (from its stats line on ``hil run``'s stderr) against what
was sent, and the nodes' refusals against the forged frames they received.

    python benchmarks/bench_forgery.py [--frames 1000000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import random
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.can import auth  # noqa: E402
from hil.can import wire as W  # noqa: E402

SCENARIO = ROOT / "rig" / "scenarios" / "dlc_cdob_pid_0p1.toml"


def _injector_priority() -> None:
    """SCHED_FIFO 50 where permitted (below the rig's 60-85): the injection happens during the run, not after it."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except (OSError, AttributeError):
        pass


def _connect(address: str) -> socket.socket:
    family, addr = W.parse_address(address)
    s = socket.socket(family, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(addr)
    return s


def _rec(arb: int, data: bytes, flags: int = 0, dlc: int | None = None) -> bytes:
    return W.HEADER.pack(0.0, arb, flags, len(data) if dlc is None else dlc, len(data)) + data


def unauthenticated(address: str, n_frames: int, per_conn: int, out) -> None:
    from hil.can.codec import E2EEncoder, load_dbc

    _injector_priority()
    enc = E2EEncoder(load_dbc())
    frames = [enc.encode("STEERING_CMD", {"MODE": 1, "DELTA_F": 0.3, "DELTA_F_RATE": 0.0, "STEP": i}) for i in range(50)]
    frames += [enc.encode("RIG_CONTROL", {"COMMAND": 3, "FRESHNESS": i, "MAC": 0}) for i in range(50)]
    payload = b"".join(_rec(m.arbitration_id, bytes(m.data)) for m in frames)
    sent = conns = 0
    t_start = time.monotonic()
    while sent < n_frames:
        k = min(per_conn, n_frames - sent)
        blob = (payload * (k // len(frames) + 1))[: k * (W.HEADER_SIZE + 8)]
        try:
            s = _connect(address)
            if conns % 2:
                s.sendall(b"HILCAN1 vcan1 0\n" + blob)
            else:
                s.sendall(b"HILCAN2 vcan1 0 " + os.urandom(16).hex().encode() + b"\n" + blob)
            s.recv(256)
            s.close()
        except OSError:
            pass
        sent += k
        conns += 1
    out.put(("unauthenticated", {"elapsed_s": time.monotonic() - t_start, "frames": sent, "connections": conns}))


def garbage(address: str, key_file: str, n_frames: int, per_conn: int, cut_conns: int, max_rejects: int,
            out) -> None:
    from hil.can.embedded import EmbeddedBus

    _injector_priority()
    rng = random.Random(5)
    kinds = {
        "oversize": lambda: _rec(0x100, bytes(rng.randint(65, 255)), dlc=8),
        "classic_length": lambda: _rec(0x100, bytes(rng.randint(9, 64)), dlc=8),
        "dlc_mismatch": lambda: _rec(0x110, bytes(8), dlc=rng.choice([0, 3, 7, 15])),
        "bad_flags": lambda: _rec(0x100, bytes(8), flags=0x40 | rng.getrandbits(6)),
        "bad_id": lambda: _rec(0x800 + rng.getrandbits(10), bytes(8)),
    }
    sent = {k: 0 for k in kinds}
    pool_names = [rng.choice(list(kinds)) for _ in range(max_rejects + 50)]
    pool = [kinds[n]() for n in pool_names]  # built once: the injection is limited by the sockets, not Python
    total = conns = 0
    t_start = time.monotonic()
    for c in range(10**9):
        if total >= n_frames:
            break
        over = c < cut_conns
        k = max_rejects + 50 if over else min(per_conn, n_frames - total)
        try:
            bus = EmbeddedBus("vcan0" if c % 2 else "vcan1", address=address, key_file=key_file)
        except Exception:  # noqa: BLE001 - the run (and its broker) ended first
            break
        sock = bus._sock  # the benchmark writes raw records on an admitted connection on purpose
        off = rng.randrange(0, 50)
        names = (pool_names[off:] + pool_names[:off])[:k]
        blob = b"".join((pool[off:] + pool[:off])[:k])
        try:
            sock.sendall(blob)
            sock.shutdown(socket.SHUT_WR)  # EOF after the records: the broker reads them all, then closes
            sock.settimeout(10)
            while sock.recv(65536):  # what the broker forwards to us meanwhile (the run's frames)
                pass
        except OSError:
            pass
        counted = names[:max_rejects] if over else names
        for n in counted:
            sent[n] += 1
        total += len(counted)
        conns += 1
        bus.shutdown()
    out.put(("garbage", {"elapsed_s": time.monotonic() - t_start, "ended_before_the_run": total >= n_frames,
                         "frames": total, "by_reason": sent, "connections": conns, "cut_off_connections": cut_conns}))


def forged(address: str, key_file: str, n_frames: int, seconds: float, out) -> None:
    from hil.can.codec import E2EEncoder, load_dbc
    from hil.can.embedded import EmbeddedBus

    _injector_priority()
    db = load_dbc()
    rng = random.Random(9)
    buses = {seg: EmbeddedBus(seg, address=address, key_file=key_file) for seg in ("vcan0", "vcan1")}
    encs = {seg: E2EEncoder(db) for seg in buses}
    pool = {seg: [encs[seg].encode("RIG_CONTROL", {"COMMAND": rng.choice([2, 3]), "FRESHNESS": rng.getrandbits(16),
                                                   "MAC": rng.getrandbits(32)}) for _ in range(3000)]
            for seg in buses}
    heard = []
    errors: list = []
    sent = {"vcan0": 0, "vcan1": 0}
    replays = 0
    t0 = time.monotonic()
    i = 0
    t_listen = time.monotonic() + 3.0  # hear some authentic RIG_CONTROL to replay, then only send
    while time.monotonic() < t_listen and len(heard) < 4:
        for bus in buses.values():
            msg = bus.recv(0.01)
            if msg is not None and msg.arbitration_id == 0x010:
                heard.append(msg)
    t0 = time.monotonic()
    while i < n_frames:
        seg = "vcan1" if (i // 200) % 2 else "vcan0"
        bus = buses[seg]
        batch = []
        for _ in range(200):
            if heard and rng.random() < 0.1:
                batch.append(rng.choice(heard))
                replays += 1
            else:
                batch.append(rng.choice(pool[seg]))
        try:
            bus.send_many(batch)
        except Exception as exc:  # noqa: BLE001 - note it, join again (the run may have ended: then stop)
            errors.append(str(exc)[:200])
            try:
                buses[seg] = EmbeddedBus(seg, address=address, key_file=key_file)
            except Exception:  # noqa: BLE001 - the broker is gone: the run ended
                break
            continue
        sent[seg] += len(batch)
        i += len(batch)
        due = t0 + seconds * i / n_frames
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    for b in buses.values():
        b.shutdown()
    out.put(("forged", {"elapsed_s": time.monotonic() - t0, "frames": i, "by_segment": sent, "replays": replays,
                        "heard_authentic": len(heard), "ended_before_the_run": i >= n_frames,
                        "send_errors": errors[:5], "send_error_count": len(errors)}))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="frames injected in all")
    ap.add_argument("--per-connection", type=int, default=900)
    ap.add_argument("--seconds", type=float, default=20.0, help="spread the forged frames over this long")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-forgery-"))
    key = tmp / "run.key"
    auth.write_key_file(key)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               **{auth.KEY_FILE_ENV: str(key)})
    # the paper's double lane change at 4 m/s instead of 10: a ~40 s run that the injection fits in
    scenario = tmp / "dlc_4mps.toml"
    scenario.write_text(SCENARIO.read_text().replace("speed_mps = 10.0", "speed_mps = 4.0"))
    cmd = [sys.executable, "-m", "hil.cli.main", "run", str(scenario), "--out", str(tmp), "--name", "forgery",
           "--no-plots", "--no-progress"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=tmp)
    address, lines = None, []
    while address is None:
        line = proc.stderr.readline()
        if not line:
            raise SystemExit(f"hil run ended before its broker came up: {''.join(lines)}")
        lines.append(line)
        m = re.search(r"bus broker pid \d+ at (\S+)", line)
        if m:
            address = m.group(1)
    while not any("ecu pid" in ln and "ready" in ln for ln in lines):
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
    n = args.frames
    share = {"unauthenticated": int(n * 0.3), "garbage": int(n * 0.4)}
    share["forged"] = n - share["unauthenticated"] - share["garbage"]
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    t0 = time.monotonic()
    procs = [ctx.Process(target=unauthenticated, args=(address, share["unauthenticated"], args.per_connection, q)),
             ctx.Process(target=garbage, args=(address, str(key), share["garbage"], args.per_connection, 5, 1000, q)),
             ctx.Process(target=forged, args=(address, str(key), share["forged"], args.seconds, q))]
    for p in procs:
        p.start()
    results = {}
    for _ in procs:
        try:
            name, r = q.get(timeout=300)
        except Exception:  # noqa: BLE001 - an injector died: report what there is
            break
        results[name] = r
    for p in procs:
        p.join(30)
    inject_s = time.monotonic() - t0
    stdout, stderr = proc.communicate(timeout=600)
    stderr = "".join(lines) + stderr
    run_dir = tmp / "forgery"
    summary = json.loads((run_dir / "summary.json").read_text())
    nodes = {n: json.loads((run_dir / "nodes" / f"{n}.json").read_text()) for n in ("plant", "ecu")}
    broker = None
    for line in stderr.splitlines():
        m = re.search(r"embedded bus broker stopped: (\{.*\})", line)
        if m:
            broker = json.loads(m.group(1))
    node_rejects = {n: d.get("stats", {}).get("control_rejects") for n, d in nodes.items()}
    node_foreign = {n: d.get("stats", {}).get("foreign_commands") for n, d in nodes.items()}
    node_accepted = {n: d.get("stats", {}).get("control_accepted") for n, d in nodes.items()}
    gw = json.loads((run_dir / "nodes" / "gateway.json").read_text()).get("gateway", {})
    # RIG_CONTROL frames on each segment that were not the forger's: the orchestrator's authentic ones
    # (the gateway sees every RIG_CONTROL of both segments; not_forwarded counts nothing else it receives)
    forged_seg = results.get("forged", {}).get("by_segment", {})
    authentic = {"ecu": gw.get("fwd", {}).get("not_forwarded", 0) - forged_seg.get("vcan0", 0),
                 "plant": gw.get("back", {}).get("not_forwarded", 0) - forged_seg.get("vcan1", 0)}
    out = {
        "frames_injected": sum(r["frames"] for r in results.values()), "inject_seconds": inject_s,
        "injectors": results, "run_exit_code": proc.returncode, "run_status": summary.get("status"),
        "run_wall_s": summary.get("wall_s"), "run_message": summary.get("message"),
        "max_abs_ey_m": summary.get("max_abs_ey_m"), "failsafe": summary.get("failsafe"),
        "logger_dropped": summary.get("logger", {}).get("dropped") if isinstance(summary.get("logger"), dict) else None,
        "processes": summary.get("processes"), "broker": broker,
        "node_control_rejects": node_rejects, "node_foreign_commands": node_foreign,
        "node_control_accepted": node_accepted, "authentic_rig_control_seen_by_the_gateway": authentic,
        "node_exit_reasons": {n: d.get("exit_reason") for n, d in nodes.items()},
        "node_failsafe": {n: d.get("stats", {}).get("failsafe_reason") for n, d in nodes.items()},
        "stderr_tail": stderr.strip().splitlines()[-5:],
    }
    print(json.dumps({k: v for k, v in out.items() if k != "processes"}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
