"""``hil decode``: a log's frames as physical signals with units: CSV (default), JSON lines or Parquet.

    hil decode runs/slc/run.mcap --out signals.csv
    hil decode capture.log --dbc dbc/hil.dbc --jsonl --out signals.jsonl
    hil decode run.mcap --segment plant --message TRACKING_STATE,TRACKING_AUX
    hil decode capture.log --to parquet --out signals.parquet

One row per decoded frame, in log order: timestamp_s, segment, channel, id,
message, then one column per signal with its unit (``E_Y [m]``). Reads the
rig's MCAP and candump -L .log, .asc, .blf, .trc, a chunk at a time (constant
memory). The DBC defaults to the one attached to the MCAP, else the rig's.
Frames of IDs the DBC lacks and damaged records are counted per reason on
stderr at the end, not fatal. ``hil decode ... | head`` stops quietly.
Layout: docs/logs.md.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("decode", help="decode a log's frames to physical signals (CSV, JSON lines, Parquet)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", type=Path, help="log file: .mcap, .log (candump -L), .asc, .blf, .trc")
    p.add_argument("--dbc", type=Path, default=None, help="DBC (default: the MCAP's attached DBC, else the rig's)")
    p.add_argument("--out", type=Path, default=None, help="output file (default stdout; needed for Parquet)")
    p.add_argument("--to", default=None, choices=("csv", "jsonl", "parquet"), help="output format (default csv)")
    p.add_argument("--jsonl", action="store_true", help="JSON lines (the same as --to jsonl)")
    p.add_argument("--segment", action="append", default=None, metavar="NAME",
                   help="only this segment (repeatable; ecu, plant, or a channel name)")
    p.add_argument("--message", default=None, metavar="NAME[,NAME...]", help="only these DBC messages")
    p.add_argument("--format", default=None, choices=("mcap", "candump", "asc", "blf", "trc"),
                   help="log format (default: from the suffix, else the content)")
    p.add_argument("--channel-map", default=None, metavar="CH=SEG,...",
                   help="bus channel -> segment for non-MCAP logs (default vcan0=ecu,vcan1=plant)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.errors import ConfigError
    from hil.logs.stream import decode_log

    to = "jsonl" if args.jsonl else (args.to or "csv")
    if args.jsonl and args.to not in (None, "jsonl"):
        raise ConfigError(f"--jsonl and --to {args.to} contradict each other")
    if to == "parquet" and args.out is None:
        raise ConfigError("--to parquet needs --out FILE.parquet (Parquet is not written to a terminal)")
    messages = [m.strip() for m in args.message.split(",") if m.strip()] if args.message else None
    kw = dict(dbc=args.dbc, to=to, segments=args.segment, messages=messages, format=args.format,
              channel_map=args.channel_map)
    if args.out is None:
        try:
            summary = decode_log(args.log, getattr(sys.stdout, "buffer", sys.stdout), **kw)
            sys.stdout.flush()
        except BrokenPipeError:
            return _broken_pipe()
        where = "stdout"
    else:
        tmp = args.out.with_name(args.out.name + ".part")
        try:
            if to == "parquet":
                summary = decode_log(args.log, tmp, **kw)
            else:
                with open(tmp, "wb") as fh:
                    summary = decode_log(args.log, fh, **kw)
            tmp.replace(args.out)
        finally:
            tmp.unlink(missing_ok=True)
        where = str(args.out)
    for note in summary.notes:
        print(f"hil decode: {note}", file=sys.stderr)
    print(summary.line(args.log, where), file=sys.stderr)
    return 0


def _broken_pipe() -> int:
    """The reader of stdout went away (``| head``): stop quietly, as coreutils do (exit 128 + SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
    except (OSError, ValueError):
        pass
    return 141
