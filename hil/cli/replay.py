"""``hil replay``: put a recorded log back on a bus with its original timing.

    hil replay capture.log --bus socketcan:vcan0                 # a candump -L file, unchanged
    hil replay runs/slc/run.mcap --segment plant --id 0x110,0x111 --bus virtual:test
    hil replay runs/slc/run.mcap --bus ecu=embedded:vcan0@127.0.0.1:5000 --bus plant=embedded:vcan1@127.0.0.1:5000
    hil replay capture.asc --bus socketcan:vcan0 --rate 2 --loop

Deadlines are absolute: frame i of pass L goes out at T0 + L P + (t_i - t_0) / rate
(no drift). At the end it prints the timing error it achieved (send time minus
deadline: p50, p99, max). A run's MCAP has two segments and the frames the
gateway forwarded are on both: choose one with --segment, or give one
--bus SEGMENT=SPEC per segment. Other logs go out whole on a bare --bus
(like canplayer with one target). See docs/logs.md.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from hil.errors import ConfigError
from hil.rt.stop import StopFlag


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="put a recorded log back on a bus with its original timing",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="log file: .mcap, .log (candump -L), .asc, .blf, .trc")
    p.add_argument("--bus", action="append", required=True, metavar="[SEGMENT=]SPEC",
                   help="bus spec (socketcan:vcan0, virtual:NAME, embedded:vcan0@HOST:PORT); "
                        "SEGMENT=SPEC sends one segment's frames there (repeatable)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; default 1)")
    p.add_argument("--loop", type=int, nargs="?", const=0, default=1, metavar="N",
                   help="repeat N passes (--loop alone: until Ctrl-C)")
    p.add_argument("--id", dest="ids", default=None, metavar="ID[,ID...]", help="only these CAN ids (0x110,0x111)")
    p.add_argument("--segment", action="append", default=None, metavar="NAME",
                   help="only this segment (repeatable; ecu, plant, or a channel name)")
    p.add_argument("--spin-us", type=float, default=None, metavar="US",
                   help="busy-wait before each deadline [us] (default 100; 0 only sleeps)")
    p.add_argument("--priority", type=int, default=None, metavar="N",
                   help="run the replay thread SCHED_FIFO at priority N (1..99; needs root/CAP_SYS_NICE), "
                        "with mlockall and the GC frozen; refused steps are warned about, not fatal")
    p.add_argument("--cpu", type=int, default=None, metavar="N", help="pin the replay thread to CPU N")
    p.add_argument("--format", default=None, choices=("mcap", "candump", "asc", "blf", "trc"))
    p.add_argument("--channel-map", default=None, metavar="CH=SEG,...",
                   help="bus channel -> segment for non-MCAP logs (default vcan0=ecu,vcan1=plant)")
    p.add_argument("--report", type=Path, default=None, metavar="FILE.json", help="write the timing report as JSON")
    p.set_defaults(func=run)


def parse_bus_args(items: list[str]) -> tuple[str | None, dict[str, str]]:
    """``["socketcan:vcan0"]`` -> ``("socketcan:vcan0", {})``; ``["ecu=SPEC", ...]`` -> ``(None, {"ecu": SPEC})``.

    Raises
    ------
    ConfigError
        A bare spec mixed with SEGMENT=SPEC items, a repeated segment, or a bad spec.
    """
    from hil.can.bus import parse_bus_spec

    bare, per = None, {}
    for item in items:
        seg, sep, spec = item.partition("=")
        if sep and ":" not in seg:
            if not seg or seg in per:
                raise ConfigError(f"--bus {item!r}: empty or repeated segment name")
            parse_bus_spec(spec)
            per[seg] = spec
        else:
            parse_bus_spec(item)
            if bare is not None:
                raise ConfigError("give one bare --bus SPEC, or --bus SEGMENT=SPEC per segment")
            bare = item
    if bare is not None and per:
        raise ConfigError("give one bare --bus SPEC, or --bus SEGMENT=SPEC per segment, not both")
    return bare, per


def run(args: argparse.Namespace) -> int:
    from hil.can.bus import open_bus
    from hil.logs.readers import no_frames_error, open_log, parse_ids
    from hil.logs.replay import REPLAY_SPIN_S, Replayer, frames_for_replay
    from hil.rt.clock import MAX_SPIN_S, MonotonicClock

    bare, per = parse_bus_args(args.bus)
    ids = parse_ids(args.ids)
    spin_s = REPLAY_SPIN_S if args.spin_us is None else args.spin_us * 1e-6
    if not 0 <= spin_s <= MAX_SPIN_S:
        raise ConfigError(f"--spin-us must be within 0..{MAX_SPIN_S * 1e6:g}")
    if args.loop < 0:
        raise ConfigError("--loop N needs N >= 0")
    with open_log(args.log, format=args.format, channel_map=args.channel_map) as reader:
        if bare is not None:
            frames = frames_for_replay(reader, segments=args.segment, ids=ids)
        else:
            frames = frames_for_replay(reader, segments=args.segment, ids=ids, bus_of=lambda s: s if s in per else None)
        notes = reader.stats.notes(args.log)
        stats = reader.stats
        is_mcap = reader.format == "mcap"
    if not frames:
        raise no_frames_error(args.log, stats, filtered=bool(args.segment or ids or per))
    for note in notes:
        print(f"hil replay: {note}", file=sys.stderr)
    if bare is not None and args.segment is None and is_mcap:
        segs = sorted({f.segment for f in frames})
        if len(segs) > 1:
            raise ConfigError(f"{args.log} has segments {', '.join(segs)} (frames the gateway forwarded are on "
                              "both): choose one with --segment, or map each: --bus SEGMENT=SPEC")
    buses = {}
    try:
        if bare is not None:
            bus = open_bus(bare)
            buses = {"": bus}
        else:
            for seg, spec in per.items():
                buses[seg] = open_bus(spec)
        stop = StopFlag()
        old = signal.signal(signal.SIGINT, stop.on_signal)
        rt = None
        try:
            replayer = Replayer(frames, buses, rate=args.rate, clock=MonotonicClock(spin_s=spin_s))
            if args.priority is not None or args.cpu is not None:
                from hil.rt.setup import configure_realtime

                rt = configure_realtime(priority=args.priority, cpu=args.cpu)
                for w in rt.warnings:
                    print(f"hil replay: warning: {w}", file=sys.stderr)
            report = replayer.run(loops=args.loop, stop_event=stop)
        finally:
            if rt is not None:
                rt.restore()
            signal.signal(signal.SIGINT, old)
    finally:
        for b in buses.values():
            b.shutdown()
    print(report.summary_line())
    if args.report is not None:
        args.report.write_text(json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8")
    return 0
