"""``hil recover``: turn a crashed or truncated run log into a valid, indexed MCAP (like ``mcap recover``).

    hil recover runs/slc/run.mcap [-o runs/slc/run.recovered.mcap]

Keeps every complete record of the input (schemas, channels, attachments,
metadata, every message of every intact chunk and those of a chunk cut short
that decompress whole), rebuilds the chunk and message indexes, the summary
and the footer, and adds a ``hil.recovery`` metadata record. Prints one line
with what it kept and left out. Never writes over the input. What a stock
MCAP reader sees before and after: docs/mcap.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recover", help="repair a crashed/truncated MCAP into a valid indexed one",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mcap", type=Path, help="the crashed run log")
    p.add_argument("-o", "--out", type=Path, default=None,
                   help="output file (default: NAME.recovered.mcap next to the input)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default=None,
                   help="chunk compression of the output (default: the input's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.mcaplog.recover import recover

    out = args.out if args.out is not None else args.mcap.with_name(args.mcap.stem + ".recovered.mcap")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (give --force to replace it, or -o another file)")
    if out.resolve() == args.mcap.resolve():
        raise ConfigError(f"{out}: the output must not be the input")
    report = recover(args.mcap, out, compression=args.compression)
    print(f"hil recover: {report.summary_line()}", flush=True)
    return 0
