"""The ``hil`` command: dispatches to one module per subcommand.

Every :class:`~hil.errors.HilError` (and a malformed input the libraries let
through as ``ValueError``/``OSError``) ends as one line on stderr and exit
status 2; ``--debug`` re-raises it so the traceback shows.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from hil import __version__
from hil.errors import HilError

#: Subcommand modules under ``hil.cli``, in the order ``hil --help`` lists them.
COMMANDS: tuple[str, ...] = ("sim", "sweep", "design", "run", "plant", "ecu", "gateway", "log", "live", "decode", "export",
                             "replay", "doctor", "report", "check", "resim", "recover")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        module = importlib.import_module(f"hil.cli.{name}")
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s" if args.debug else "%(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except (HilError, ValueError, OSError) as exc:
        if args.debug:
            raise
        kind = "" if isinstance(exc, HilError) else f"{type(exc).__name__}: "
        print(f"hil {args.command}: error: {kind}{exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
