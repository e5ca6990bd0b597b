"""``hil run``: one scenario on the rig — plant, ECU, delay gateway and logger as separate processes.

    hil run rig/scenarios/slc_cdob_pid_0p1.toml                  # real time, embedded bus here
    hil run rig/scenarios/slc_cdob_pid_0p1.toml --clock lockstep # deterministic, equals the simulator

Starts the embedded bus where SocketCAN is missing, then the logger, gateway,
plant and ECU; probes the host's timing; sends START; shows the progress;
stops everything cleanly at the end, on a fail-safe, when a process dies or
on Ctrl-C (or SIGTERM, SIGHUP, SIGQUIT); writes ``<out>/<name>/`` with
``run.mcap``, ``outcome.json``, ``summary.json``, plots and
``report.md``/``report.html``. Exit status 0, 1 if a process died, the bus
broker died, the run stalled or the logger had to be killed (the message
says which), 130 when interrupted. See docs/running.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.errors import ConfigError
from hil.run.options import PIN_TARGETS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a scenario on the rig (plant, ECU, gateway, logger processes)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", type=Path, help="scenario TOML file (rig/scenarios/*.toml)")
    p.add_argument("--out", type=Path, default=Path("runs"), help="parent of the run folder (default runs/)")
    p.add_argument("--name", default=None,
                   help="run folder name inside --out, a plain name, not a path (default: the scenario's name)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default=None,
                   help="real time, or lockstep in simulated time (default: the scenario's [rig].clock)")
    p.add_argument("--bus", choices=("auto", "embedded", "socketcan"), default="auto",
                   help="auto: SocketCAN where vcan0/vcan1 exist, else the embedded bus (default)")
    p.add_argument("--rt", action=argparse.BooleanOptionalAction, default=True,
                   help="SCHED_FIFO etc. for the nodes where permitted (default on)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run length (default [rig].duration_s, else path length / speed + settle_s)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots and the report")
    p.add_argument("--probe-s", type=float, default=1.0, metavar="S",
                   help="length of the host timing probe before the run (default 1; 0 skips it)")
    p.add_argument("--cpu", action="append", default=[], metavar="NODE=N",
                   help="pin a process (plant, ecu, gateway, broker) to CPU N (repeatable; default no pinning)")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p.add_argument("--live", nargs="?", const="127.0.0.1:8765", default=None, metavar="ADDR",
                   help="serve the run while it runs to Foxglove over WebSocket at ADDR, loopback only (default "
                        "127.0.0.1:8765; hil live, needs foxglove-sdk: pip install 'hil[live]'); the log and the "
                        "real-time loops never wait for it (docs/mcap.md)")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                   help="how long each process may take to start and print its ready line (default 60; "
                        "raise it where start-up is slow, e.g. in rig/vm's emulated guest)")
    p.set_defaults(func=run)


def parse_cpus(items: list[str]) -> dict[str, int]:
    """``["plant=1", ...]`` -> ``{"plant": 1}``."""
    out = {}
    for item in items:
        node, sep, cpu = item.partition("=")
        if not sep or node not in PIN_TARGETS or not cpu.isdigit():
            raise ConfigError(f"--cpu {item!r}: expected NODE=N with NODE plant, ecu, gateway or broker")
        out[node] = int(cpu)
    return out


def run(args: argparse.Namespace) -> int:
    from hil.logs.summary import summarize_run
    from hil.run.orchestrator import RunOptions, run_scenario

    options = RunOptions(scenario_file=args.scenario, out_dir=args.out, name=args.name, clock=args.clock,
                         bus=args.bus, rt=args.rt, duration_s=args.duration, plots=not args.no_plots,
                         probe_s=args.probe_s, cpus=parse_cpus(args.cpu), progress=not args.no_progress,
                         ready_timeout_s=args.ready_timeout, live=args.live)
    outcome = run_scenario(options)
    s = summarize_run(outcome, plots=options.plots)
    ey = s.get("max_abs_ey_m")
    off = (s.get("offline") or {}).get("max_abs_ey_m")
    line = (f"hil run: {s['scenario']} ({s['clock']}, {s['bus']}): max |e_y| "
            f"{'-' if ey is None else f'{ey:.4f}'} m (offline {'-' if off is None else f'{off:.4f}'} m), "
            f"{s['steps_logged']} of {s['n_steps']} steps, deadline misses "
            + ", ".join(f"{k} {v}" for k, v in s["deadline_misses"].items())
            + f", frames lost {s['frames_lost']}, fail-safe events {s['failsafe_events']}")
    print(line)
    print(f"hil run: wrote {outcome.run_dir}/ (run.mcap, summary.json, report.md)")
    if outcome.message:
        print(f"hil run: {outcome.message}", file=sys.stderr if outcome.exit_code else sys.stdout)
    return outcome.exit_code
