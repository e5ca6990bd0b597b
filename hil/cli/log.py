"""``hil log``: record every frame of the rig's segments (and the nodes' timing) to MCAP.

    hil log --bus ecu=embedded:vcan0@127.0.0.1:5000 --bus plant=embedded:vcan1@127.0.0.1:5000 \\
            --out runs/x/run.mcap --scenario rig/scenarios/slc.toml

Prints one line ``ready timing=HOST:PORT`` on stdout once it listens on every
bus (an orchestrator waits for the word ``ready``; nodes send their loop timing
to the address, see hil.mcaplog.timing), stops on SIGINT/SIGTERM/SIGHUP/SIGQUIT
or after ``--duration``, finishes a valid file and prints a one-line summary.
It runs at real-time priority where permitted (``--rt``, SCHED_FIFO
``--priority``, below the nodes and the broker). If it cannot keep up, it
drops frames beyond ``--max-backlog`` and counts them (the summary line, the
MCAP, ``--stats-out``). Exit status: 0 every received frame logged; 1 a bus
failed; 3 frames were dropped (the file is complete and says how many); 2 bad
arguments. Layout: docs/mcap.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.errors import BusError, ConfigError
from hil.rt.stop import install_stop_handlers

#: Segments logged when no --bus is given: the rig's topology (docs/mcap.md).
DEFAULT_BUSES = ("ecu=auto:vcan0", "plant=auto:vcan1")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="record the CAN segments and node timing to an MCAP file",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bus", action="append", metavar="SEGMENT=SPEC", default=None,
                   help="a segment to record, e.g. ecu=socketcan:vcan0, plant=embedded:vcan1@127.0.0.1:PORT, "
                        f"x=virtual:NAME (repeatable; default {' '.join(DEFAULT_BUSES)})")
    p.add_argument("--out", type=Path, default=Path("run.mcap"), help="output MCAP file (default run.mcap)")
    p.add_argument("--dbc", type=Path, default=None, help="DBC to decode with and attach (default the rig's)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario TOML to attach")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--timing", default="127.0.0.1:0", metavar="ADDRESS",
                   help="where nodes send timing datagrams: 127.0.0.1:PORT (0 = free port) or unix:PATH")
    p.add_argument("--no-timing", action="store_true", help="do not listen for timing")
    p.add_argument("--flush-interval", type=float, default=1.0, metavar="S",
                   help="close a chunk at least every S seconds: what a crash can lose (default 1.0)")
    p.add_argument("--chunk-size", type=int, default=1 << 20, metavar="BYTES", help="chunk size (default 1 MiB)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--fsync", action="store_true", help="fsync on every flush (survives a machine crash)")
    p.add_argument("--max-backlog", type=int, default=None, metavar="FRAMES",
                   help="frames that may wait to be written before new ones are dropped and counted "
                        "(default 200000, about 30 s of the rig)")
    p.add_argument("--rt", action=argparse.BooleanOptionalAction, default=True,
                   help="SCHED_FIFO at --priority where permitted (a warning where not; default on)")
    p.add_argument("--priority", type=int, default=60, metavar="P",
                   help="SCHED_FIFO priority with --rt (default 60: below the nodes' 80-85 and the broker's 70)")
    p.add_argument("--stats-out", type=Path, default=None, metavar="FILE",
                   help="write the logger's counters (status, frames and drops per segment, backlog) as JSON")
    p.add_argument("--live-to", default=None, metavar="ADDRESS",
                   help="also send every message but the raw frames to hil live at ADDRESS (its ready line's "
                        "feed=...; datagrams, never blocking; see hil live)")
    p.add_argument("--no-scene", action="store_true",
                   help="do not write the foxglove.* scene channels (vehicle pose, reference path)")
    p.add_argument("--metadata", action="append", metavar="NAME=FILE.json", default=[],
                   help="add a metadata record NAME from a JSON object file (values as strings; repeatable), "
                        "e.g. hil.host_probe=host_probe.json as hil run does")
    p.set_defaults(func=run)


def read_metadata(items: list[str]) -> dict[str, dict[str, str]]:
    """``["NAME=FILE.json", ...]`` -> ``{NAME: {key: str(value)}}``; raises ConfigError on a bad item or file."""
    import json

    out = {}
    for item in items:
        name, sep, file = item.partition("=")
        if not sep or not name or not file:
            raise ConfigError(f"--metadata {item!r}: expected NAME=FILE.json")
        try:
            data = json.loads(Path(file).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--metadata {name}: cannot read {file}: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"--metadata {name}: {file} must hold a JSON object")
        out[name] = {str(k): str(v) for k, v in data.items()}
    return out


def parse_buses(items: list[str] | None) -> dict[str, str]:
    """``["ecu=SPEC", ...]`` -> ``{"ecu": "SPEC"}``, checking names and specs.

    Raises
    ------
    ConfigError
        On a missing ``=``, a bad or repeated segment name, or a bad spec.
    """
    from hil.can.bus import parse_bus_spec
    from hil.mcaplog.layout import check_name

    out: dict[str, str] = {}
    for item in items or DEFAULT_BUSES:
        seg, sep, spec = item.partition("=")
        if not sep or not spec:
            raise ConfigError(f"--bus {item!r}: expected SEGMENT=SPEC, e.g. ecu=socketcan:vcan0")
        check_name(seg, "segment")
        if seg in out:
            raise ConfigError(f"--bus: segment {seg!r} given twice")
        out[seg] = str(parse_bus_spec(spec))
    return out


def run(args: argparse.Namespace) -> int:
    from hil.can.bus import open_bus
    from hil.mcaplog.recorder import DEFAULT_MAX_BACKLOG, FrameLogger
    from hil.mcaplog.timing import TimingReceiver
    from hil.mcaplog.writer import RunLogWriter

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
    max_backlog = DEFAULT_MAX_BACKLOG if args.max_backlog is None else args.max_backlog
    if max_backlog < 1:
        raise ConfigError(f"--max-backlog must be >= 1 frame, got {max_backlog}")
    if args.rt and not 1 <= args.priority <= 99:
        raise ConfigError(f"--priority must be 1..99, got {args.priority}")
    specs = parse_buses(args.bus)
    metadata = read_metadata(args.metadata)
    stop = install_stop_handlers()  # a lock-free flag: a burst of signals never deadlocks the logger's wait
    if args.rt:  # before the receive threads start: they inherit the policy
        from hil.rt.setup import configure_realtime

        configure_realtime(priority=args.priority, lock_memory=False, freeze_gc=False, pm_qos_latency_us=None)

    buses = {}
    timing = None
    writer = None
    live = None
    try:
        for seg, spec in specs.items():
            try:
                buses[seg] = open_bus(spec)
            except BusError as exc:
                raise BusError(f"segment {seg}: {exc}") from exc
        if not args.no_timing:
            timing = TimingReceiver(args.timing)
        if args.out.parent and not args.out.parent.exists():
            args.out.parent.mkdir(parents=True, exist_ok=True)
        if args.live_to:
            from hil.mcaplog.live import LiveFeed

            live = LiveFeed(args.live_to)
        writer = RunLogWriter(args.out, dbc=args.dbc, segments=specs, chunk_size=args.chunk_size,
                              compression=args.compression, flush_interval_s=args.flush_interval,
                              scenario=args.scenario, fsync=args.fsync, scene=not args.no_scene, live=live,
                              run_info={"timing_address": timing.address if timing else "",
                                        "live_feed": args.live_to or ""})
        for name, data in metadata.items():
            writer.add_metadata(name, data)

        def ready() -> None:
            line = "ready" + (f" timing={timing.address}" if timing else "")
            print(line, flush=True)

        flog = FrameLogger(writer, buses, timing=timing, max_backlog=max_backlog)
        stats = flog.run(stop_event=stop, duration_s=args.duration, on_ready=ready)
        if stop.is_set():
            stats.stop_reason = "signal"
        stats = writer.finish()
    finally:
        if writer is not None and not writer.finished:
            writer.finish("error")
        if timing is not None:
            timing.close()
        if live is not None:
            live.close()
        for bus in buses.values():
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing is best effort at exit
                pass
    if args.stats_out is not None:
        write_stats(args.stats_out, dict(stats.to_dict(), **({"live": live.stats()} if live is not None else {})))
    if live is not None:
        ls = live.stats()
        print(f"hil log: live feed: {ls['messages_sent']} messages in {ls['datagrams_sent']} datagrams, "
              f"{ls['messages_dropped']} not sent ({ls['send_errors']} send errors)", file=sys.stderr, flush=True)
    try:
        print(f"hil log: {stats.summary_line(args.out)}", flush=True)
    except BrokenPipeError:
        pass
    if stats.bus_errors:
        print(f"hil log: error: bus failed: {', '.join(f'{s}: {e}' for s, e in stats.bus_errors.items())}",
              file=sys.stderr)
        return 1
    if stats.dropped_total:
        print(f"hil log: error: dropped {stats.dropped_total} frames it could not write in time "
              f"({', '.join(f'{s} {n}' for s, n in stats.dropped.items())}); the log is complete otherwise",
              file=sys.stderr)
        return 3
    return 0


def write_stats(path: Path, data: dict) -> None:
    """Write ``data`` as JSON to ``path`` (its folder created), atomically."""
    import json
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
