"""``hil live``: serve a run while it runs to Foxglove (WebSocket on a loopback address), fed by ``hil log --live-to``.

    hil live --listen 127.0.0.1:8765 &               # prints: ready feed=127.0.0.1:PORT ws=ws://127.0.0.1:8765
    hil log --bus ... --out run.mcap --live-to 127.0.0.1:PORT

``hil run --live`` starts both for you. In Foxglove: Open connection -> Foxglove
WebSocket -> ws://127.0.0.1:8765, then import docs/foxglove/hil-layout.json.
The topics, schemas and messages are the run's MCAP's (all but the raw frames).
Runs at normal priority, ``nice`` 10, until SIGINT/SIGTERM. Needs the
``foxglove-sdk`` package (``pip install 'hil[live]'``). See docs/mcap.md.
"""

from __future__ import annotations

import argparse
import os
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    from hil.run.live import DEFAULT_LISTEN

    p = sub.add_parser("live", help="serve a running log to Foxglove over WebSocket (loopback)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", default=DEFAULT_LISTEN, metavar="HOST:PORT",
                   help=f"WebSocket address, loopback only (default {DEFAULT_LISTEN}; port 0: a free one)")
    p.add_argument("--feed", default="127.0.0.1:0", metavar="ADDRESS",
                   help="where hil log sends its live feed: 127.0.0.1:PORT (0: a free port) or unix:PATH")
    p.add_argument("--nice", type=int, default=10, metavar="N",
                   help="raise the process's nice value by N (default 10: below everything of the rig)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.mcaplog.live import FeedReceiver
    from hil.rt.stop import install_stop_handlers
    from hil.run.live import LiveServer

    stop = install_stop_handlers()
    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass
    feed = FeedReceiver(args.feed)
    try:
        server = LiveServer(feed, args.listen)
    except BaseException:
        feed.close()
        raise
    try:
        server.serve(stop, on_ready=lambda: print(f"ready feed={feed.address} ws={server.url}", flush=True))
    finally:
        st = server.stats()
        server.close()
    print(f"hil live: served {st['messages']} messages on {st['channels']} channels "
          f"({st['feed_malformed']} malformed datagrams)", file=sys.stderr, flush=True)
    return 0
