"""``python -m hil.can.broker_cli``: run an embedded-bus broker until stdin closes.

How :class:`~hil.can.server.EmbeddedBusServer` runs it, and how to run one by
hand (``python -m hil.can.embedded`` is the same)::

    HIL_BUS_KEY_FILE=run.key python -m hil.can.broker_cli --address 127.0.0.1:54701

Prints ``READY <address> auth=hmac-sha256|open`` once it listens; a line
``stats`` on stdin prints ``STATS <json>``; at EOF it stops and prints its
final ``STATS`` line. Without a key (``--key-fd``, ``--key-file``,
``HIL_BUS_KEY_FILE``, ``HIL_BUS_KEY_FD``) it is open and says so on stderr,
unless ``--open`` asks for that on purpose.
"""

from __future__ import annotations

import argparse
import json
import sys

from hil.errors import BusError, ConfigError


def main(argv: list[str] | None = None) -> int:
    from hil.can import auth
    from hil.can.broker import DEFAULT_HELLO_TIMEOUT_S, DEFAULT_MAX_QUEUE_BYTES, DEFAULT_MAX_REJECTS, serve

    ap = argparse.ArgumentParser(prog="python -m hil.can.broker_cli", description=__doc__.splitlines()[0])
    ap.add_argument("--address", default="127.0.0.1:0", help="HOST:PORT (loopback only) or unix:PATH")
    ap.add_argument("--max-queue-bytes", type=int, default=DEFAULT_MAX_QUEUE_BYTES)
    ap.add_argument("--max-rejects", type=int, default=DEFAULT_MAX_REJECTS,
                    help="invalid records after which a client is cut off")
    ap.add_argument("--hello-timeout", type=float, default=DEFAULT_HELLO_TIMEOUT_S, metavar="S")
    key = ap.add_mutually_exclusive_group()
    key.add_argument("--key-fd", type=int, default=None, help="read the run's secret from this inherited descriptor")
    key.add_argument("--key-file", default=None, help="read the run's secret from this 0600 file")
    key.add_argument("--open", action="store_true", help="no authentication, on purpose (no notice)")
    args = ap.parse_args(argv)

    def ready(address: str) -> None:
        sys.stdout.write(f"READY {address} auth={'hmac-sha256' if secret else 'open'}\n")
        sys.stdout.flush()

    def stats(d: dict) -> None:
        try:
            sys.stdout.write("STATS " + json.dumps(d, separators=(",", ":")) + "\n")
            sys.stdout.flush()
        except (OSError, ValueError):
            pass

    try:
        if args.open:
            secret = None
        elif args.key_fd is not None:
            secret = auth.read_key_fd(args.key_fd)
        else:
            secret = auth.load_secret(args.key_file)
            if secret is None:
                print(f"embedded bus broker: open, any local process can join (set {auth.KEY_FILE_ENV})",
                      file=sys.stderr)
        serve(args.address, sys.stdin.fileno(), key=secret, max_queue_bytes=args.max_queue_bytes,
              max_rejects=args.max_rejects, hello_timeout_s=args.hello_timeout, on_ready=ready, on_stats=stats)
    except (ConfigError, BusError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
