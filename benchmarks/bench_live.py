"""Does ``hil run --live`` disturb the rig? Real-time runs with and without it, side by side in one session.

Each round runs the same scenario twice with ``hil run`` (real time, embedded bus,
SCHED_FIFO), once plain and once with ``--live 127.0.0.1:0`` and a WebSocket
client (``websockets``, subprotocol ``foxglove.sdk.v1``) subscribed to *every*
advertised channel for the whole run — the most a viewer can ask of the live
server. The order alternates (A B, B A, ...) so a drift of the shared host's
load does not favour one mode. Per run: the plant's and the ECU's wake latency
(p50/p99/max over every cycle, their exit statistics) and deadline misses, the
gateway's deadline misses, frames lost, the host probe's p99 just before the
run, the CPU time of the logger and of the live server (sampled from
``/proc`` while they run), and the messages the client received.

Usage::

    python benchmarks/bench_live.py [--rounds 3] [--scenario rig/scenarios/slc_cdob_pid_0p1.toml]
                                    [--json benchmarks/results/bench_live.json]

Figures go to docs/benchmarks.md ("Foxglove live"); timings are never asserted in tests.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TICK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICK
    except (OSError, IndexError, ValueError):
        return None


class Client:
    """A Foxglove WebSocket client subscribed to every channel; counts the messages."""

    def __init__(self, url: str) -> None:
        self.url, self.messages, self.channels, self.error, self.closed = url, 0, 0, None, False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self.thread.start()

    async def _main(self) -> None:
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], proxy=None,
                                          max_size=None) as ws:
                n = 0
                while not self.stop.is_set():
                    try:
                        m = await asyncio.wait_for(ws.recv(), 0.2)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d["op"] == "advertise":
                            subs = []
                            for c in d["channels"]:
                                n += 1
                                subs.append({"id": n, "channelId": c["id"]})
                            self.channels += len(subs)
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        elif d["op"] == "status" and (u := re.search(r"Unknown channel ID: (\d+)", d["message"])):
                            # foxglove-sdk 0.30 may refuse a channel it has just advertised: ask again
                            n += 1
                            await asyncio.sleep(0.05)
                            await ws.send(json.dumps({"op": "subscribe",
                                                      "subscriptions": [{"id": n, "channelId": int(u.group(1))}]}))
                    elif m[0] == 1:
                        struct.unpack_from("<IQ", m, 1)
                        self.messages += 1
        except websockets.exceptions.ConnectionClosedOK:  # hil live closes at the end of the run
            self.closed = True
        except Exception as exc:  # noqa: BLE001 - reported in the results
            self.error = repr(exc)


def one_run(scenario: Path, out: Path, name: str, live: bool) -> dict:
    cmd = [sys.executable, "-m", "hil.cli.main", "run", str(scenario), "--out", str(out), "--name", name,
           "--no-plots", "--no-progress"] + (["--live", "127.0.0.1:0"] if live else [])
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    pids: dict[str, int] = {}
    cpu: dict[str, float] = {}
    client = None
    err = []

    def sample() -> None:
        for k, pid in pids.items():
            v = _cpu_s(pid)
            if v is not None:
                cpu[k] = v

    for line in p.stderr:
        err.append(line)
        m = re.search(r"hil run: (logger|live) pid (\d+) ready", line)
        if m:
            pids[m.group(1)] = int(m.group(2))
        m = re.search(r"hil run: live: (ws://\S+)", line)
        if m:
            client = Client(m.group(1))
        if " ecu pid " in line:
            break
    sampler_stop = threading.Event()

    def sampler() -> None:
        while not sampler_stop.is_set():
            sample()
            time.sleep(0.25)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    stdout, stderr = p.communicate(timeout=600)
    sampler_stop.set()
    th.join(5)
    if client is not None:
        client.stop.set()
        client.thread.join(10)
    s = json.loads((out / name / "summary.json").read_text())
    w = s["wake_latency_s"]
    return {"mode": "live" if live else "plain", "status": s["status"], "exit": p.returncode,
            "steps": s["steps_logged"], "frames_lost": s["frames_lost"], "max_abs_ey_m": s["max_abs_ey_m"],
            "host_probe_p99_s": (s.get("host_probe") or {}).get("wake_latency_p99_s"),
            "deadline_misses": s["deadline_misses"],
            "wake_p50_s": {n: w[n]["p50"] for n in ("plant", "ecu") if w.get(n)},
            "wake_p99_s": {n: w[n]["p99"] for n in ("plant", "ecu") if w.get(n)},
            "wake_max_s": {n: w[n]["max"] for n in ("plant", "ecu") if w.get(n)},
            "cpu_s": cpu, "client_messages": client.messages if client else None,
            "client_channels": client.channels if client else None,
            "client_error": client.error if client else None, "client_closed": client.closed if client else None, "loadavg_1min": os.getloadavg()[0],
            "frames": s.get("frames")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenario", type=Path, default=ROOT / "rig" / "scenarios" / "slc_cdob_pid_0p1.toml")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    runs = []
    try:
        for r in range(args.rounds):
            order = (False, True) if r % 2 == 0 else (True, False)
            for live in order:
                res = one_run(args.scenario, tmp, f"r{r}_{'live' if live else 'plain'}", live)
                runs.append(res)
                print(json.dumps({k: v for k, v in res.items() if k != "frames"}), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary = {}
    for mode in ("plain", "live"):
        rs = [x for x in runs if x["mode"] == mode]
        summary[mode] = {
            f"{n}_wake_p99_ms_median": statistics.median(x["wake_p99_s"][n] for x in rs) * 1e3 for n in ("plant", "ecu")}
        summary[mode].update({f"{n}_deadline_misses_median": statistics.median(x["deadline_misses"][n] for x in rs)
                              for n in ("plant", "ecu", "gateway")})
        summary[mode]["host_probe_p99_ms_median"] = statistics.median(x["host_probe_p99_s"] for x in rs) * 1e3
        summary[mode]["logger_cpu_s_median"] = statistics.median(x["cpu_s"].get("logger", float("nan")) for x in rs)
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"scenario": str(args.scenario), "runs": runs, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
